# SpatialVLA on SIMPLER-WidowX, with the SCALE paper's hyper-parameters.
policy: spatialvla
checkpoint: IPEC-COMMUNITY/spatialvla-4b-224-pt   # zero-shot; fine-tuned: --checkpoint fine-tuned
checkpoint_aliases:
  zero-shot: IPEC-COMMUNITY/spatialvla-4b-224-pt
  fine-tuned: IPEC-COMMUNITY/spatialvla-4b-224-sft-bridge
policy_options: {}          # passed to policies.spatialvla.load (e.g. unnorm_key)
# The largest vocabulary slice a sampled position sees: its translation block (4096 ids in the tiny and the real checkpoints). It bounds decoding.eps: eps * (|V| - 1) < 1.
largest_vocab_slice: 4096

decoding:
  # A SpatialVLA call generates 4 steps x [translation, rotation, gripper]; the sampling methods draw the
  # first 3 tokens (the step executed now), the other 9 stay greedy; u_t is the mean over those 3.
  sampled_positions: 3

# SCALE's hyper-parameters (T0, alpha, kappa, sensitivity) and eps are the core's defaults, the paper's values for
# SpatialVLA (configs/defaults.yaml says where they are written).
