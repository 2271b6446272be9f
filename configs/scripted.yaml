# The privileged scripted expert: ground-truth poses, no model, no decoding method (greedy only).
policy: scripted
checkpoint: privileged
checkpoint_aliases: {}
policy_options: {}
# No tokens, so no vocabulary slice bounds decoding.eps (see spatialvla.yaml).
largest_vocab_slice: null

decoding:
  sampled_positions: null
  eps: 1.0e-12

# SCALE: T0 > 0, 0 <= alpha <= 1, kappa >= 1, sensitivity >= 0.
scale:
  T0: 0.3
  alpha: 0.8
  kappa: 2.0
  sensitivity: 0.3
