# Run settings shared by every backbone; a backbone's YAML and then --config / --set / the CLI flags override them.
# Every value is validated (simpler_scale/evaluation/config.py) before any env or model is built.
method: greedy              # a decoding method (--method); see docs/method.md's method table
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

# A backbone's YAML (configs/<policy>.yaml) sets these where its policy has them:
checkpoint_aliases: {}      # alias -> checkpoint, for --checkpoint ALIAS
policy_options: {}          # passed to the policy's load()
largest_vocab_slice: null   # the widest vocabulary slice a sampled position sees, which bounds decoding.eps;
                            # null: the policy emits no tokens (the scripted expert) and takes --method greedy only

# The method parameters have no values here: each default is written once, as the decoding methods' own
# (simpler_scale/core/methods.py with controller.py and uncertainty.py), and a backbone's YAML repeats one only where
# the backbone differs. Every layer may override them, and a run's config.yaml records them all. The keys and their
# ranges (validated for every method, used or not):
#   decoding: sampled_positions (>= 1, or null: every position), eps (> 0, eps * (|V| - 1) < 1)
#   scale:    T0 (> 0), alpha (in [0, 1]), kappa (>= 1), sensitivity (>= 0)
#   methods:  sampling.temperature, topk.k, topk.temperature, topp.p, topp.temperature (temperature > 0, k >= 1,
#             0 < p <= 1)
