# SpatialVLA-4B at 224 px: the architecture of the published IPEC-COMMUNITY/spatialvla-4b-224-pt config.json
# (same in -mix-224-pt and -sft-bridge): Gemma2-2B text, SigLIP-so400m/14 at 224, ZoeDepth with a BEiT-L backbone.
# Generic transformers fields (generation defaults, label maps, auto_map, versions) are dropped; the rest is
# verbatim, so SpatialVLAConfig.from_dict reads it as it reads a checkpoint's own file. Used by --checkpoint random-full.
# Published facts outside config.json: model.safetensors.index.json total_size (bytes, all tensors bfloat16) and
# tokenizer_config.json's added tokens: <image> = 257152, <ACTION00000>..<ACTION08193> = 257153..265346.
published_total_bytes: 8055709462
config:
  _vocab_size: 265347
  action_token_begin_idx: 257153
  bos_token_id: 2
  ego3d_patch_reso: 2
  eos_token_id: 1
  hidden_size: 2048
  image_token_index: 257152
  model_type: spatialvla
  n_freqs: 8
  num_hidden_layers: 26
  pad_token_id: 0
  projection_dim: 2304
  spatial_token_num: 8194
  text_config:
    eos_token_id:
    - 1
    - 107
    hidden_act: gelu_pytorch_tanh
    hidden_size: 2304
    intermediate_size: 9216
    model_type: gemma2
    num_hidden_layers: 26
    num_image_tokens: 256
    num_key_value_heads: 4
    tie_word_embeddings: false
    vocab_size: 265347
  use_spatial_token: true
  use_vision_zoe: true
  vision_config:
    hidden_size: 1152
    intermediate_size: 4304
    model_type: siglip_vision_model
    num_attention_heads: 16
    num_hidden_layers: 27
    num_image_tokens: 256
    num_positions: 256
    patch_size: 14
    projection_dim: 2304
    vision_use_head: false
  vision_zoe_config:
    add_projection: false
    attractor_alpha: 1000
    attractor_gamma: 2
    attractor_kind: mean
    backbone: null
    backbone_config:
      add_fpn: false
      attention_probs_dropout_prob: 0.0
      auxiliary_channels: 256
      auxiliary_concat_input: false
      auxiliary_loss_weight: 0.4
      auxiliary_num_convs: 1
      drop_path_rate: 0.1
      hidden_act: gelu
      hidden_dropout_prob: 0.0
      hidden_size: 1024
      image_size: 384
      initializer_range: 0.02
      intermediate_size: 4096
      layer_norm_eps: 1.0e-12
      layer_scale_init_value: 0.1
      model_type: beit
      num_attention_heads: 16
      num_channels: 3
      num_hidden_layers: 24
      out_features:
      - stage6
      - stage12
      - stage18
      - stage24
      out_indices:
      - 6
      - 12
      - 18
      - 24
      patch_size: 16
      pool_scales:
      - 1
      - 2
      - 3
      - 6
      reshape_hidden_states: false
      semantic_loss_ignore_index: 255
      stage_names:
      - stem
      - stage1
      - stage2
      - stage3
      - stage4
      - stage5
      - stage6
      - stage7
      - stage8
      - stage9
      - stage10
      - stage11
      - stage12
      - stage13
      - stage14
      - stage15
      - stage16
      - stage17
      - stage18
      - stage19
      - stage20
      - stage21
      - stage22
      - stage23
      - stage24
      tie_word_embeddings: true
      use_absolute_position_embeddings: false
      use_auxiliary_head: true
      use_mask_token: false
      use_mean_pooling: true
      use_relative_position_bias: true
      use_shared_relative_position_bias: false
      vocab_size: 8192
    backbone_hidden_size: 1024
    batch_norm_eps: 1.0e-05
    bin_centers_type: softplus
    bin_configurations:
    - max_depth: 10.0
      min_depth: 0.001
      n_bins: 64
      name: nyu
    - max_depth: 80.0
      min_depth: 0.001
      n_bins: 64
      name: kitti
    bin_embedding_dim: 128
    bottleneck_features: 256
    fusion_hidden_size: 256
    head_in_index: -1
    hidden_act: gelu
    initializer_range: 0.02
    max_temp: 50.0
    min_temp: 0.0212
    model_type: zoedepth
    neck_hidden_sizes:
    - 256
    - 512
    - 1024
    - 1024
    num_attractors:
    - 16
    - 8
    - 4
    - 1
    num_patch_transformer_layers: 4
    num_relative_features: 32
    patch_transformer_hidden_size: 128
    patch_transformer_intermediate_size: 1024
    patch_transformer_num_attention_heads: 4
    readout_type: project
    reassemble_factors:
    - 4
    - 2
    - 1
    - 0.5
    tie_word_embeddings: true
    use_batch_norm_in_fusion_residual: false
    use_bias_in_fusion_residual: null
    use_pretrained_backbone: false
  torch_dtype: bfloat16
