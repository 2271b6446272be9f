# The shipped imitation-carrot checkpoint (trained here on carrot alone; checkpoints/): every decoding method against
# greedy on SIMPLER's 24 carrot setups × three seeds. ~55 min on 2 CPU cores at B = 8 (docs/imitation/record.md, 14).
#   python -m simpler_scale.sweep configs/sweeps/imitation-carrot.yaml --batch-size 8
name: imitation-carrot
tasks: [carrot]
episodes: "0:24"
seeds: [0, 1, 2]
set: {}
runs:
  - {policy: spatialvla, checkpoint: imitation-carrot, methods: [greedy, sampling, topk, topp, scale, scale-decoding,
                                                                 scale-visual]}
