# A policy served by `python -m simpler_scale.serve` (or any openpi websocket server): --checkpoint ws://HOST:PORT.
# The server's backbone fills every method parameter a run leaves at the core's default (its YAML's sampled_positions,
# SCALE's alpha, ...), so `--method scale` here decodes as `--policy <served backbone> --method scale` does in-process.
policy: remote
checkpoint: null
# Passed to policies.remote.load: api_key_env (the variable holding the server's API key), connect_timeout (s, default
# 30), reply_timeout (s, default 300).
policy_options: {}
# The largest vocabulary slice of the served backbones (SpatialVLA's 4096 translation ids); it bounds decoding.eps.
largest_vocab_slice: 4096
