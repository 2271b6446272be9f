# OpenVLA-7B: the architecture of the published openvla/openvla-7b config.json (Prismatic dinosiglip-vit-so-224px +
# Llama-2-7B, fused GELU MLP projector). Generic transformers fields (auto_map, architectures, versions) are dropped
# and norm_stats keeps only bridge_orig's action statistics; the rest is as published, so OpenVLAConfig.from_dict reads
# it as it reads a checkpoint's own file. Its text_config lists only a few fields: the rest are LlamaConfig's defaults
# (hidden 4096, 32 layers, 32 heads, intermediate 11008, rms_norm_eps 1e-6). Used by --checkpoint random-full.
# Published facts outside config.json: model.safetensors.index.json total_size (bytes, all tensors bfloat16).
published_total_bytes: 15082474368
config:
  model_type: openvla
  arch_specifier: no-align+fused-gelu-mlp
  hf_llm_id: meta-llama/Llama-2-7b-hf
  image_resize_strategy: resize-naive
  image_sizes: [224, 224]
  llm_backbone_id: llama2-7b-pure
  llm_max_length: 2048
  n_action_bins: 256
  output_projector_states: false
  pad_to_multiple_of: 64
  pad_token_id: 32000
  text_config:
    model_type: llama
    pad_token_id: 32000
    torch_dtype: bfloat16
    vocab_size: 32064
  timm_model_ids: [vit_large_patch14_reg4_dinov2.lvd142m, vit_so400m_patch14_siglip_224]
  timm_override_act_layers: [null, null]
  torch_dtype: bfloat16
  use_fused_vision_backbone: true
  vision_backbone_id: dinosiglip-vit-so-224px
  norm_stats:
    bridge_orig:
      action:
        mask: [true, true, true, true, true, true, false]
        q01: [-0.02872725307941437, -0.04170349963009357, -0.026093858778476715, -0.08092105075716972,
              -0.09288699507713317, -0.20718276381492615, 0.0]
        q99: [0.028309678435325586, 0.040855254605412394, 0.040161586627364146, 0.08192047759890528,
              0.07792850524187081, 0.20382574498653397, 1.0]
