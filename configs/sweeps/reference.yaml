# The reference VLA (trained here, shipped in policies/spatialvla/reference/): every decoding method against greedy
# on the four Bridge tasks × SIMPLER's 24 setups × three seeds, and the zero-shot / fine-tuned pair.
#   python -m simpler_scale.sweep configs/sweeps/reference.yaml --batch-size 4
#   python -m simpler_scale.compare DIR/spatialvla_reference-zero-shot_greedy DIR/spatialvla_reference-fine-tuned_greedy
name: reference
tasks: all
episodes: "0:24"
seeds: [0, 1, 2]
set: {}
runs:
  - {policy: spatialvla, checkpoint: reference, methods: [greedy, sampling, topk, topp, scale, scale-decoding,
                                                          scale-visual]}
  - {policy: spatialvla, checkpoint: reference-zero-shot, methods: [greedy, scale]}
  - {policy: spatialvla, checkpoint: reference-fine-tuned, methods: [greedy, scale]}
