# The one reference checkpoint that succeeds (reference-carrot, trained on carrot alone): every decoding method
# against greedy on SIMPLER's 24 carrot setups × three seeds. ~55 min on 2 CPU cores at B = 8 (README, item 14).
#   python -m simpler_scale.sweep configs/sweeps/reference-carrot.yaml --batch-size 8
name: reference-carrot
tasks: [carrot]
episodes: "0:24"
seeds: [0, 1, 2]
set: {}
runs:
  - {policy: spatialvla, checkpoint: reference-carrot, methods: [greedy, sampling, topk, topp, scale, scale-decoding,
                                                                 scale-visual]}
