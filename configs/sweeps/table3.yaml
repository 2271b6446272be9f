# The SCALE paper's Table 3 protocol on SIMPLER-WidowX: the four Bridge tasks, SIMPLER's 24 setups each, three seeds,
# every decoding method against greedy, for zero-shot and Bridge-fine-tuned SpatialVLA and a Bridge pi0-FAST.
# The paper's hyper-parameters come from configs/<policy>.yaml; `set` overrides them for every run.
#   python -m simpler_scale.sweep configs/sweeps/table3.yaml --executor ray --workers 4 --batch-size 8
# pi0-FAST: no Bridge checkpoint is published in a PyTorch (LeRobot) layout; replace the placeholder path below
# with your LeRobot pi0_fast folder (or hub id) before running, or delete that entry.
name: table3
tasks: all
episodes: "0:24"
seeds: [0, 1, 2]
set: {}
runs:
  - {policy: spatialvla, checkpoint: zero-shot,  methods: [greedy, sampling, topk, topp, scale]}
  - {policy: spatialvla, checkpoint: fine-tuned, methods: [greedy, sampling, topk, topp, scale]}
  - {policy: pi0fast,    checkpoint: /models/pi0fast-bridge, methods: [greedy, sampling, topk, topp, scale]}
