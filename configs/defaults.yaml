# Run settings shared by every backbone; a backbone's YAML and then --config / --set / the CLI flags override them.
# Every value is validated (simpler_scale/evaluation/config.py) before any env or model is built.
method: greedy              # a decoding method (--method); see the README's method table
tasks: [spoon, carrot, cube, eggplant]   # short names or env ids, each once; "all"
episodes: "0:24"            # SIMPLER's 24 setups per task; "all" covers eggplant's 64
seeds: [0]                  # unique integers >= 0; one episode per seed
device: cpu                 # cpu, cuda or cuda:N
dtype: null                 # null = the checkpoint's own dtype; float32 / bfloat16 / float16
record: false

env:
  sim_backend: cpu          # cpu, gpu or cuda (gpu / cuda need a CUDA machine)
  render_backend: cpu
  max_steps: null           # null = each task's SIMPLER limit (60; eggplant 120); fewer = shorter episodes, for smoke
                            # runs only (a different benchmark: part of the config hash)

# How the run executes, not what it computes: not part of the config hash, so a resume may change them.
batch_size: 1               # episodes of one task played in lock-step (>= 1)
executor: local             # local or ray
workers: 1                  # policy replicas (>= 1)
ray_address: null           # a Ray cluster address; null = start a local one

# The paper's baseline decoding hyper-parameters (validated for every method, used or not):
# temperature > 0, k >= 1, 0 < p <= 1.
methods:
  sampling: {temperature: 1.0}
  topk: {k: 40, temperature: 0.7}
  topp: {p: 0.9, temperature: 1.0}
