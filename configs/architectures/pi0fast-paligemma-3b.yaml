# π0-FAST at full size: PaliGemma-3B as LeRobot's pi0_fast and openpi build it — Gemma "gemma_2b" (width 2048,
# 18 layers, MLP 16384, 8 query heads / 1 KV head of 256) + SigLIP-so400m/14 at 224 (no pooling head), the
# 257 152-id PaliGemma vocabulary with tied embeddings / LM head. The variant sizes are the tables of
# policies/pi0fast/configuration.py (TEXT_VARIANTS, VISION_VARIANTS), named here. Used by --checkpoint random-full.
text_variant: gemma_2b
vision_variant: siglip_so400m
vocab_size: 257152
# The FAST action tokenizer of physical-intelligence/fast: a 2048-id BPE over DCT coefficients quantised at scale 10.
fast_vocab_size: 2048
fast_scale: 10.0
# Pi0FastConfig fields: the LeRobot 0.6.1 pi0_fast defaults the checkpoint reader applies, with the Bridge
# 7-D action and 8-D state. Padding is dropped, so tokenizer_max_length only caps the prompt.
policy:
  prompt_format: lerobot
  relaxed_decoding: true
  validate_action_prefix: true
  chunk_size: 50
  action_dim: 7
  state_dim: 8
  tokenizer_max_length: 200
  max_decoding_steps: 256
  fast_skip_tokens: 128
