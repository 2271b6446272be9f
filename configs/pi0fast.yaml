# π0-FAST on SIMPLER-WidowX, with the SCALE paper's hyper-parameters.
policy: pi0fast
# No Bridge-fine-tuned pi0-FAST is published in a PyTorch (LeRobot) layout, so there is no default: pass a
# LeRobot pi0_fast folder, an openpi checkpoint (e.g. HaomingSong/openpi0-fast-bridge-fft; needs .[openpi]), the
# folder `python -m simpler_scale.convert openpi` made of one, a hub id, or --checkpoint tiny.
checkpoint: null
# Passed to policies.pi0fast.load (e.g. chunk execution). For an openpi checkpoint:
#   openpi_preset: bridge                   # its policy I/O (policies/pi0fast/presets.py); bridge is the default
#   text_tokenizer: PATH|HUB_ID             # the PaliGemma text tokenizer (default google/paligemma-3b-pt-224)
policy_options: {}
# The largest vocabulary slice a sampled position sees: the FAST ids (tiny: 1024, real: 2048). It bounds decoding.eps: eps * (|V| - 1) < 1.
largest_vocab_slice: 2048

decoding:
  # SCALE samples the first 5 FAST tokens (the low-frequency DCT coefficients), the rest stay greedy.
  # The EMA updates once per model call, i.e. once per executed chunk.
  sampled_positions: 5

# SCALE: the paper's pi0-FAST EMA weight; T0, kappa, sensitivity and eps are the core's defaults
# (configs/defaults.yaml says where they are written).
scale:
  alpha: 0.66
