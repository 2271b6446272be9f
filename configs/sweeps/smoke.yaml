# A one-minute offline check of the whole sweep pipeline: the untrained tiny models (random weights, no files),
# one task, two episodes, greedy and SCALE. Success rates are 0 %; the point is the folders, tables and resume.
#   python -m simpler_scale.sweep configs/sweeps/smoke.yaml
name: smoke
tasks: [carrot]
episodes: "0:2"
seeds: [0]
set: {}
runs:
  - {policy: spatialvla, checkpoint: tiny, methods: [greedy, scale]}
  - {policy: pi0fast,    checkpoint: tiny, methods: [greedy, scale]}
