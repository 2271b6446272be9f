# The privileged scripted expert: ground-truth poses, no model and no tokens, so no decoding method (greedy only;
# largest_vocab_slice stays null, configs/defaults.yaml). It reads nothing else of the configuration.
policy: scripted
checkpoint: privileged
