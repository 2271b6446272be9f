# The SCALE paper's Table 3 protocol on SIMPLER-WidowX: the four Bridge tasks, SIMPLER's 24 setups each, three seeds,
# every decoding method against greedy, for zero-shot and Bridge-fine-tuned SpatialVLA, a Bridge pi0-FAST and zero-shot
# OpenVLA-7B (with the SCALE authors' OpenVLA T0 = 1, configs/openvla.yaml).
# The paper's hyper-parameters come from configs/<policy>.yaml; `set` overrides them for every run.
#   python -m simpler_scale.sweep configs/sweeps/table3.yaml --executor ray --workers 4 --batch-size 8
# pi0-FAST: the public Bridge fine-tune is an openpi (JAX/orbax) checkpoint, loaded directly (needs the `openpi`
# extra; the Hub download fetches its params/ and assets/ only) or, converted once with `python -m
# simpler_scale.convert openpi`, from the LeRobot folder that writes (replace the id with that folder).
name: table3
tasks: all
episodes: "0:24"
seeds: [0, 1, 2]
set: {}
runs:
  - {policy: spatialvla, checkpoint: zero-shot,  methods: [greedy, sampling, topk, topp, scale]}
  - {policy: spatialvla, checkpoint: fine-tuned, methods: [greedy, sampling, topk, topp, scale]}
  - {policy: pi0fast,    checkpoint: HaomingSong/openpi0-fast-bridge-fft, methods: [greedy, sampling, topk, topp, scale]}
  - {policy: openvla,    checkpoint: zero-shot,  methods: [greedy, sampling, topk, topp, scale]}
