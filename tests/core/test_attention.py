"""The vision-attention temperature handle and attention maps on a real (tiny) transformers SiglipVisionModel."""

import pytest
import torch
from transformers import SiglipVisionConfig, SiglipVisionModel
from transformers.models.siglip.modeling_siglip import SiglipAttention

from simpler_scale.core.attention import AttentionMapCapture, AttentionTemperature

IMPLEMENTATIONS = ["eager", "sdpa"]


def tiny_siglip(implementation: str) -> SiglipVisionModel:
    torch.manual_seed(0)
    config = SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                                image_size=56, patch_size=14, attn_implementation=implementation)
    return SiglipVisionModel(config).eval()


def attention_modules(model) -> list[SiglipAttention]:
    return [m for m in model.modules() if isinstance(m, SiglipAttention)]


@pytest.fixture(scope="module")
def pixels():
    return torch.randn(2, 3, 56, 56, generator=torch.Generator().manual_seed(1))


@torch.no_grad()
@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_gamma_one_is_bit_identical_and_other_gammas_change_the_output(implementation, pixels):
    model = tiny_siglip(implementation)
    handle = AttentionTemperature(attention_modules(model))
    assert len(handle) == 2
    plain = model(pixel_values=pixels).last_hidden_state
    with handle.applied(1.0):
        assert torch.equal(model(pixel_values=pixels).last_hidden_state, plain)
    for gamma in (0.5, 2.0):
        with handle.applied(gamma):
            changed = model(pixel_values=pixels).last_hidden_state
        assert (changed - plain).abs().max() > 1e-3
    assert torch.equal(model(pixel_values=pixels).last_hidden_state, plain)


@torch.no_grad()
def test_eager_and_sdpa_agree_under_gamma(pixels):
    eager, sdpa = tiny_siglip("eager"), tiny_siglip("sdpa")
    sdpa.load_state_dict(eager.state_dict())
    for gamma in (0.5, 2.0):
        with AttentionTemperature(attention_modules(eager)).applied(gamma), \
                AttentionTemperature(attention_modules(sdpa)).applied(gamma):
            torch.testing.assert_close(sdpa(pixel_values=pixels).last_hidden_state,
                                       eager(pixel_values=pixels).last_hidden_state, atol=1e-5, rtol=1e-5)


@torch.no_grad()
@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_gamma_divides_the_attention_logits(implementation):
    """One layer's output under γ equals softmax(QKᵀ/(√d·γ))V computed by hand."""
    model = tiny_siglip(implementation)
    layer = attention_modules(model)[0]
    hidden = torch.randn(1, 16, 32, generator=torch.Generator().manual_seed(2))
    q = layer.q_proj(hidden).view(1, 16, 2, 16).transpose(1, 2)
    k = layer.k_proj(hidden).view(1, 16, 2, 16).transpose(1, 2)
    v = layer.v_proj(hidden).view(1, 16, 2, 16).transpose(1, 2)
    gamma = 2.0
    weights = torch.softmax(q @ k.transpose(-1, -2) / (16**0.5 * gamma), -1)
    expected = layer.out_proj((weights @ v).transpose(1, 2).reshape(1, 16, 32))
    with AttentionTemperature([layer]).applied(gamma):
        got, _ = layer(hidden)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_original_state_restored_on_exception(pixels):
    model = tiny_siglip("sdpa")
    modules = attention_modules(model)
    scales = [m.scale for m in modules]
    plain = model(pixel_values=pixels).last_hidden_state
    with pytest.raises(RuntimeError, match="boom"), AttentionTemperature(modules).applied(1.7):
        assert len(modules[0].q_proj._forward_hooks) == 1
        raise RuntimeError("boom")
    assert [m.scale for m in modules] == scales
    assert not any(m.q_proj._forward_hooks for m in modules)
    assert torch.equal(model(pixel_values=pixels).last_hidden_state, plain)


@torch.no_grad()
@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_per_sample_gamma_matches_the_hand_computation_and_separate_calls(implementation):
    """A batch with γ = (0.5, 1, 2): sample b gets softmax(QKᵀ/(√d·γ_b))V, the same as its own call under γ_b."""
    model = tiny_siglip(implementation)
    layer = attention_modules(model)[0]
    gammas = [0.5, 1.0, 2.0]
    hidden = torch.randn(3, 16, 32, generator=torch.Generator().manual_seed(4))
    q = layer.q_proj(hidden).view(3, 16, 2, 16).transpose(1, 2)
    k = layer.k_proj(hidden).view(3, 16, 2, 16).transpose(1, 2)
    v = layer.v_proj(hidden).view(3, 16, 2, 16).transpose(1, 2)
    scale = torch.tensor(gammas).view(3, 1, 1, 1) * 16**0.5
    weights = torch.softmax(q @ k.transpose(-1, -2) / scale, -1)
    expected = layer.out_proj((weights @ v).transpose(1, 2).reshape(3, 16, 32))
    handle = AttentionTemperature([layer])
    with handle.applied(gammas):
        batched, _ = layer(hidden)
    torch.testing.assert_close(batched, expected, atol=1e-5, rtol=1e-5)
    for b, gamma in enumerate(gammas):
        with handle.applied(gamma):
            alone, _ = layer(hidden[b:b + 1])
        torch.testing.assert_close(batched[b:b + 1], alone, atol=1e-6, rtol=1e-6)
    assert torch.equal(batched[1], layer(hidden)[0][1])  # γ = 1 in a mixed batch is bit-identical
    with pytest.raises(ValueError, match="2 attention temperatures for a batch of 3"), handle.applied([1.0, 2.0]):
        layer(hidden)


def test_rejects_modules_without_a_scale_and_bad_gamma():
    with pytest.raises(TypeError, match="scale"):
        AttentionTemperature([torch.nn.Linear(2, 2)])
    with pytest.raises(ValueError, match="no attention modules"):
        AttentionTemperature([])
    handle = AttentionTemperature(attention_modules(tiny_siglip("eager")))
    with pytest.raises(ValueError, match="positive"), handle.applied(0.0):
        pass
    with pytest.raises(ValueError, match="positive"), handle.applied([1.0, -2.0]):
        pass


@torch.no_grad()
@pytest.mark.parametrize("gamma", [1.0, 2.0, [0.5, 2.0]])
def test_attention_map_matches_eager_weights(pixels, gamma):
    """The capture recomputes what eager returns: mean over heads and queries of the last layer's weights."""
    model = tiny_siglip("eager")
    last = attention_modules(model)[-1]
    model(pixel_values=pixels, output_attentions=True)  # transformers installs its own capture hooks on first use
    hooks_before = len(last._forward_hooks)
    with AttentionTemperature(attention_modules(model)).applied(gamma), AttentionMapCapture(last) as capture:
        out = model(pixel_values=pixels, output_attentions=True)
    expected = out.attentions[-1].mean(dim=(1, 2))
    assert capture.latest.shape == (2, 16)
    torch.testing.assert_close(capture.latest, expected, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(capture.latest.sum(-1), torch.ones(2))
    assert len(last._forward_hooks) == hooks_before


class FusedQKVAttention(torch.nn.Module):
    """timm's ``Attention`` in miniature: one ``qkv`` linear ([q, k, v] on the last dim), a float ``scale``, sdpa."""

    def __init__(self, dim: int = 32, heads: int = 2):
        super().__init__()
        self.num_heads, self.head_dim = heads, dim // heads
        self.scale = float(self.head_dim**-0.5)
        self.qkv = torch.nn.Linear(dim, 3 * dim)
        self.proj = torch.nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        out = torch.nn.functional.scaled_dot_product_attention(q, k, v, scale=self.scale)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


@torch.no_grad()
def test_a_fused_qkv_attention_is_tempered_per_sample_and_only_inside_the_call():
    torch.manual_seed(0)
    layer = FusedQKVAttention()
    hidden = torch.randn(3, 16, 32, generator=torch.Generator().manual_seed(2))
    plain = layer(hidden)
    gammas = [0.5, 1.0, 2.0]
    q, k, v = layer.qkv(hidden).reshape(3, 16, 3, 2, 16).permute(2, 0, 3, 1, 4).unbind(0)
    expected = []
    for b, gamma in enumerate(gammas):
        weights = torch.softmax(q[b] @ k[b].transpose(-1, -2) / (16**0.5 * gamma), -1)
        expected.append(layer.proj((weights @ v[b]).transpose(0, 1).reshape(16, 32)))
    handle = AttentionTemperature([layer])
    with handle.applied(gammas):
        got = layer(hidden)
        with AttentionMapCapture(layer) as capture:
            layer(hidden)
    torch.testing.assert_close(got, torch.stack(expected), atol=1e-5, rtol=1e-5)
    assert torch.equal(got[1], plain[1])  # γ = 1 in a mixed batch is a multiplication by exactly 1
    assert capture.latest.shape == (3, 16)
    assert torch.equal(layer(hidden), plain)  # γ does not outlive its call
    with pytest.raises(TypeError, match="fused 'qkv'"):
        AttentionTemperature([torch.nn.Linear(4, 4)])
