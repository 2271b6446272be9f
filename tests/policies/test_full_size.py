"""The full-size architectures (random weights) build on the meta device with the published parameter counts; the
seeded materialisation; the decoding benchmark end to end on the tiny models."""

from __future__ import annotations

import json
import math

import pytest
import torch
from transformers import Gemma2Config, SiglipVisionConfig, ZoeDepthConfig

import policies
from policies.pi0fast.configuration import TEXT_VARIANTS, VISION_VARIANTS
from policies.pi0fast.modeling import Pi0FastModel
from policies.pi0fast.tiny import tiny_config
from policies.random_weights import META, materialise, parameters_on_meta
from policies.spatialvla.configuration import read_config
from policies.spatialvla.processing import ACTION_TOKEN, IMAGE_TOKEN
from simpler_scale.bench import bench_decoding
from simpler_scale.bench.__main__ import main as bench_main
from tests.conftest import shared_path
from tests.policies.sizes import parameter_count, published_parameter_count


def on_meta(model: torch.nn.Module) -> bool:
    return all(parameter.device == META for parameter in model.parameters())


def test_openvla_full_builds_on_meta_with_the_published_parameter_count():
    policy = policies.load("openvla", "random-full", device="meta").predictor
    model, config = policy.model, policy.model.config
    assert on_meta(model)
    assert published_parameter_count("openvla-7b") == 15_082_474_368 // 2 == 7_541_237_184
    assert parameter_count(model) == published_parameter_count("openvla-7b")
    assert (config.text.num_hidden_layers, config.text.hidden_size, config.text.rms_norm_eps) == (32, 4096, 1e-6)
    assert [(v.depth, v.embed_dim) for v in config.vits] == [(24, 1024), (27, 1152)]
    processor = policy.processor
    assert processor.tokenizer.token_to_id("\u2581") == 29871 and processor.space_id == 29871
    assert (processor.action_slice.start, processor.action_slice.stop) == (31744, 32000)
    assert processor.prompt_ids("put carrot on plate").tolist()[-1] == 29871


def test_spatialvla_full_builds_on_meta_with_the_published_parameter_count():
    policy = policies.load("spatialvla", "random-full", device="meta").predictor
    model, config = policy.model, policy.model.config
    assert on_meta(model)
    # The published index stores spatial_embed_tokens (8194 × 2304) as its own tensor; the port writes those rows
    # into the last rows of embed_tokens, so the module has exactly that many parameters fewer. No buffer is saved.
    spatial_embeddings = config.spatial_token_num * config.text.hidden_size
    assert published_parameter_count("spatialvla-4b-224") == 8_055_709_462 // 2 == 4_027_854_731
    assert parameter_count(model) + spatial_embeddings == published_parameter_count("spatialvla-4b-224")
    assert set(model.state_dict()) == {name for name, _ in model.named_parameters()}
    assert (config.text.num_hidden_layers, config.vision.num_hidden_layers, config.depth.backbone_config.num_hidden_layers
            ) == (26, 27, 24)
    tokenizer = policy.processor.tokenizer
    assert tokenizer.get_vocab_size() == config.vocab_size == 265_347
    assert tokenizer.token_to_id(IMAGE_TOKEN) == 257_152
    assert tokenizer.token_to_id(ACTION_TOKEN.format(0)) == 257_153
    assert tokenizer.token_to_id(ACTION_TOKEN.format(8193)) == 265_346
    prompt = policy.processor.prompt_ids("put carrot on plate")[0].tolist()
    assert prompt[:256] == [257_152] * 256 and prompt[256] == 2  # <bos>
    assert len(prompt) == 256 + 1 + 4 + 1  # the instruction word by word, as Gemma spells it, then "\n"

UNRECORDED = {
    "_attn_implementation_autoset", "architectures", "dtype", "torch_dtype", "transformers_version", "_name_or_path",
    "auto_map", "id2label", "label2id", "chunk_size_feed_forward", "is_encoder_decoder", "output_attentions",
    "output_hidden_states", "problem_type", "return_dict", "bad_words_ids", "begin_suppress_tokens", "sep_token_id",
    "decoder_start_token_id", "diversity_penalty", "do_sample", "early_stopping", "encoder_no_repeat_ngram_size",
    "exponential_decay_length_penalty", "finetuning_task", "forced_bos_token_id", "forced_eos_token_id",
    "length_penalty", "max_length", "min_length", "no_repeat_ngram_size", "num_beam_groups", "num_beams",
    "num_return_sequences", "output_scores", "prefix", "pruned_heads", "remove_invalid_values", "repetition_penalty",
    "return_dict_in_generate", "suppress_tokens", "task_specific_params", "temperature", "tf_legacy_loss",
    "tie_encoder_decoder", "tokenizer_class", "top_k", "top_p", "torchscript", "typical_p", "use_bfloat16",
    "cross_attention_hidden_size", "add_cross_attention", "is_decoder", "bos_token_id", "eos_token_id",
    "pad_token_id",
}
"""Generic transformers fields (bookkeeping, generation defaults) the architecture YAML leaves out of the nested
configs: none of them changes the network. The top-level and Gemma token ids are kept and compared below."""


def recorded(settings: dict) -> dict:
    return {key: recorded(value) if isinstance(value, dict) else value
            for key, value in settings.items() if key not in UNRECORDED}


def test_spatialvla_architecture_yaml_is_the_published_config():
    from policies.spatialvla.full import full_config

    published = read_config(shared_path("real-configs", "spatialvla-4b-224"))
    ours = full_config()
    for part, kind in (("text", Gemma2Config), ("vision", SiglipVisionConfig), ("depth", ZoeDepthConfig)):
        assert isinstance(getattr(ours, part), kind)
        assert recorded(getattr(ours, part).to_dict()) == recorded(getattr(published, part).to_dict()), part
    assert ours.text.eos_token_id == published.text.eos_token_id == [1, 107]
    assert {k: v for k, v in vars(ours).items() if k not in ("text", "vision", "depth")} == \
        {k: v for k, v in vars(published).items() if k not in ("text", "vision", "depth")}
    assert published.text.num_hidden_layers == 26 and published.text.hidden_size == 2304


def paligemma_parameters(text, vision, vocab: int) -> int:
    """PaliGemma's parameter count in closed form (tied embeddings / LM head, SigLIP without its pooling head)."""
    width, patches = vision.hidden_size, (vision.image_size // vision.patch_size) ** 2
    siglip_layer = 4 * (width * width + width) + 2 * 2 * width + (width * vision.intermediate_size
                                                                  + vision.intermediate_size) * 2 - \
        vision.intermediate_size + width
    siglip = 3 * vision.patch_size**2 * width + width + patches * width + vision.num_layers * siglip_layer + 2 * width
    attention = text.width * text.head_dim * (2 * text.num_heads + 2 * text.num_kv_heads)
    gemma_layer = attention + 3 * text.width * text.mlp_dim + 2 * text.width
    gemma = vocab * text.width + text.depth * gemma_layer + text.width
    return siglip + (width * text.width + text.width) + gemma


def test_pi0fast_full_builds_on_meta_at_paligemma_3b_size():
    policy = policies.load("pi0fast", "random-full", device="meta").predictor
    model = policy.model
    assert on_meta(model)
    assert model.paligemma.lm_head.weight is model.language_model.embed_tokens.weight
    expected = paligemma_parameters(TEXT_VARIANTS["gemma_2b"], VISION_VARIANTS["siglip_so400m"], 257_152)
    assert parameter_count(model) == expected == 2_923_335_408
    assert policy.config.vocab_size == policy.text.tokenizer.get_vocab_size() == 257_152
    assert (policy.text.pad_id, policy.text.eos_id, policy.text.bos_id) == (0, 1, 2)
    assert policy.fast.bpe_vocab_size == 2048
    assert (policy.fast_slice.start, policy.fast_slice.stop) == (257_152 - 128 - 2048, 257_152 - 128)


def build_tiny_on_meta() -> Pi0FastModel:
    with parameters_on_meta():
        return Pi0FastModel(tiny_config(), initialise=False)


def test_materialise_fills_every_parameter_finite_at_fan_in_scale_keeping_ties_and_buffers():
    reference = Pi0FastModel(tiny_config())
    model = build_tiny_on_meta()
    assert on_meta(model)
    buffers = {name: buffer.clone() for name, buffer in model.named_buffers()}
    materialise(model, "cpu", torch.bfloat16, seed=3)
    assert not any(parameter.is_meta for parameter in model.parameters())
    assert all(parameter.dtype == torch.bfloat16 and torch.isfinite(parameter).all() for parameter in model.parameters())
    assert model.paligemma.lm_head.weight is model.language_model.embed_tokens.weight
    for name, buffer in model.named_buffers():  # computed at construction, never replaced
        torch.testing.assert_close(buffer, buffers[name])
        torch.testing.assert_close(buffer, dict(reference.named_buffers())[name])
    projection = model.language_model.layers[0].mlp.up_proj.weight.float()
    assert projection.std().item() == pytest.approx(1 / math.sqrt(projection.shape[1]), rel=0.15)
    assert torch.all(model.language_model.norm.weight == 0)  # Gemma RMSNorm scales by 1 + w
    assert torch.all(model.vision_tower.vision_model.post_layernorm.weight == 1)


def test_materialise_is_deterministic_per_seed():
    first, second, other = build_tiny_on_meta(), build_tiny_on_meta(), build_tiny_on_meta()
    for model, seed in ((first, 0), (second, 0), (other, 1)):
        materialise(model, "cpu", torch.float32, seed=seed)
    for (name, a), b in zip(first.state_dict().items(), second.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    weight = "paligemma.model.language_model.layers.0.self_attn.q_proj.weight"
    assert not torch.equal(first.state_dict()[weight], other.state_dict()[weight])


@pytest.mark.parametrize("policy", ["spatialvla", "pi0fast", pytest.param("openvla", marks=pytest.mark.slow)])
def test_decoding_benchmark_saves_every_variant_side_by_side(tmp_path, policy):
    assert bench_decoding.main(["--policy", policy, "--steps", "2", "--warmup", "0", "--best-of", "1,4", "--save",
                          "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / f"decoding-{policy}-tiny-cpu-float32.json").read_text())
    assert set(record["variants"]) == {"plain", *bench_decoding.METHODS, "best-of-1", "best-of-4"}
    assert {"platform", "processor", "cpus", "load_average", "torch"} <= set(record["machine"])
    assert record["threads"] == 1 and record["device"] == "cpu" and record["checkpoint"] == "tiny"
    variants = record["variants"]
    for name, row in variants.items():
        assert len(row["seconds"]) == 2 and row["median_s"] > 0 and row["peak_memory_bytes"] > 0
        assert (row["choose_s_per_token"] is None) == (name == "plain")
    # Greedy through the method layer decodes exactly what the plain loop decodes; two-step calls the model twice.
    assert variants["greedy"]["tokens_per_call"] == variants["plain"]["tokens_per_call"]
    assert variants["two-step"]["tokens_per_call"] == 2 * variants["greedy"]["tokens_per_call"]
    assert set(record["ratios"]) >= {"greedy/plain", "scale/greedy", "two-step/greedy", "best-of-4/greedy"}
    assert record["ratios"]["scale/greedy"] == pytest.approx(variants["scale"]["median_s"] / variants["greedy"]["median_s"])


@pytest.mark.parametrize("arguments", [["--policy", "spatialvla", "--tokens", "8"], ["--policy", "octo"],
                                       ["--policy", "pi0fast", "--steps", "0"],
                                       ["--policy", "pi0fast", "--methods", "greedy,beam"],
                                       ["--policy", "pi0fast", "--best-of", "2,x"]])
def test_decoding_benchmark_refuses_bad_arguments_with_exit_code_2(arguments, capsys):
    assert bench_main(["decoding", *arguments]) == 2
    stderr = capsys.readouterr().err
    assert stderr.startswith("error: ") and stderr.count("\n") == 1
