"""Decoding methods through the one interface policies use: ``method.decode(generate, attention)``."""

import itertools

import pytest
import torch

from simpler_scale.core.attention import AttentionTemperature
from simpler_scale.core.methods import MethodBatch, MethodError, build_method, method_names, method_parameters
from simpler_scale.core.uncertainty import self_uncertainty
from simpler_scale.core.vocab import VocabSlice

VOCAB = 48
SLICES = [VocabSlice("alpha", 10, 22), VocabSlice("beta", 22, 40)]
TABLE = torch.randn(VOCAB + 1, VOCAB, generator=torch.Generator().manual_seed(0)) * 3
TABLE[:, 5] += 15.0  # the unconstrained argmax is often outside every slice, as with an untrained model


SHARPNESS = [1.0, 0.6, 1.8, 0.9, 1.3]


class ToyModel:
    """Autoregressive toy: logits depend on the previous token, and their sharpness changes from call to call so the
    step uncertainty moves. It records the γ its vision 'scale' module had during each call."""

    def __init__(self, positions=6, scale_module=None):
        self.positions, self.scale_module, self.calls, self.gammas = positions, scale_module, 0, []

    def generate(self, choose):
        sharpness = SHARPNESS[self.calls % len(SHARPNESS)]
        self.calls += 1
        self.gammas.append(1.0 if self.scale_module is None else self.scale_module.gamma())
        tokens, previous = [], VOCAB
        choose(None, TABLE[previous], None)  # a structural token: greedy, untraced
        for k in range(self.positions):
            logits = TABLE[previous] * (1.0 + 0.1 * k) * sharpness
            previous = choose(k, logits, SLICES[k % 2])
            tokens.append(previous)
        return tokens


class ScaledModule(torch.nn.Module):
    """The attention handle's contract: a float ``scale`` and a ``q_proj`` whose output it tempers."""

    def __init__(self):
        super().__init__()
        self.scale = 0.125
        self.q_proj = torch.nn.Identity()

    def gamma(self, batch: int = 1) -> list[float] | float:
        gammas = (1.0 / self.q_proj(torch.ones(batch, 1, 1))).flatten().tolist()
        return gammas if batch > 1 else gammas[0]


def run(method, steps=5, positions=6):
    module = ScaledModule()
    model = ToyModel(positions, module)
    traces = [method.decode(model.generate, AttentionTemperature([module]))[1] for _ in range(steps)]
    return model, traces


def test_names_and_unknowns():
    assert {"greedy", "sampling", "topk", "topp", "scale", "scale-decoding", "scale-visual", "scale-instant",
            "scale-sign", "two-step", "scale-metric=entropy"} <= set(method_names())
    with pytest.raises(MethodError, match=r"choose from .*greedy"):
        build_method("beam")
    with pytest.raises(MethodError, match=r"valid: .*temperature"):
        build_method("sampling", k=3)
    with pytest.raises(MethodError, match="metric"):
        build_method("scale-metric=variance")
    assert "signal" not in method_parameters("scale-sign") and "T0" in method_parameters("scale")


def test_greedy_is_unconstrained_and_deterministic():
    model, traces = run(build_method("greedy"))
    first = [t.token_id for t in traces[0].tokens]
    assert first[0] == int(TABLE[VOCAB].argmax()) == 5  # outside the slice: the models' own generate does this
    assert all([t.token_id for t in trace.tokens] == first for trace in traces)
    assert all(t.tau is None for trace in traces for t in trace.tokens)
    assert all(trace.gamma == 1.0 for trace in traces) and model.gammas == [1.0] * 5


def test_token_uncertainty_is_over_the_slice():
    _, traces = run(build_method("greedy"), steps=1)
    token = traces[0].tokens[0]
    assert token.factor == "alpha"
    assert token.u == pytest.approx(float(self_uncertainty(TABLE[VOCAB][10:22])))


@pytest.mark.parametrize("name", ["sampling", "topk", "topp", "scale", "scale-decoding", "scale-metric=gini"])
def test_sampling_stays_in_the_slice_and_only_on_sampled_positions(name):
    hot = {"T0": 3.0} if name.startswith("scale") else {}
    method = build_method(name, sampled_positions=3, **hot)
    _, traces = run(method, steps=8)
    for trace in traces:
        assert [t.active for t in trace.tokens] == [True] * 3 + [False] * 3
        for token in trace.tokens:
            if token.active:
                assert token.tau is not None and SLICES[token.position % 2].contains(token.token_id)
            else:
                assert token.tau is None
        assert trace.u == pytest.approx(sum(t.u for t in trace.tokens[:3]) / 3)
    drawn = {tuple(t.token_id for t in trace.tokens[:3]) for trace in traces}
    assert len(drawn) > 1  # it really samples


def test_sampled_tokens_are_fed_back():
    """The next position's logits come from the sampled token, not from a greedy prefix."""
    model = ToyModel(positions=4)
    seen = []

    def generate(choose):
        previous = VOCAB
        for k in range(4):
            logits = TABLE[previous]
            seen.append(previous)
            previous = choose(k, logits, SLICES[k % 2])
        return previous

    build_method("sampling").decode(generate)
    assert all(10 <= s < 40 for s in seen[1:])
    assert model.calls == 0


def test_same_seed_same_episode_different_seed_different():
    def tokens(seed):
        method = build_method("scale", sampled_positions=4, T0=3.0)
        method.reset(seed)
        return [t.token_id for trace in run(method, steps=6)[1] for t in trace.tokens]

    assert tokens(3) == tokens(3)
    assert tokens(3) != tokens(4)


def test_scale_temperature_follows_uncertainty():
    _, traces = run(build_method("scale", T0=0.3), steps=2)
    for token in traces[0].tokens:
        assert token.tau == pytest.approx(0.3 * torch.sigmoid(torch.tensor(token.u)).item(), rel=1e-6)


def test_scale_adapts_gamma_after_the_warm_up():
    model, traces = run(build_method("scale", kappa=2.0, alpha=0.8, sensitivity=0.3), steps=5)
    assert [t.gamma for t in traces[:2]] == [1.0, 1.0]
    assert all(t.gamma != 1.0 and 0.5 < t.gamma < 2.0 for t in traces[2:])
    assert model.gammas == pytest.approx([t.gamma for t in traces])  # the module really saw γ during generate
    assert traces[2].gamma == pytest.approx(2 ** torch.tanh(torch.tensor(0.3 * traces[1].delta)).item())


def test_scale_visual_changes_gamma_but_never_samples():
    greedy_tokens = [[t.token_id for t in tr.tokens] for tr in run(build_method("greedy"))[1]]
    model, traces = run(build_method("scale-visual", sampled_positions=3))
    assert all(t.tau is None for trace in traces for t in trace.tokens)
    assert [[t.token_id for t in tr.tokens] for tr in traces] == greedy_tokens  # γ does not reach the toy's logits
    assert any(g != 1.0 for g in model.gammas)


def test_scale_decoding_keeps_gamma_one():
    model, traces = run(build_method("scale-decoding"), steps=6)
    assert model.gammas == [1.0] * 6 and all(t.gamma == 1.0 for t in traces)
    assert all(t.tau is not None for trace in traces for t in trace.tokens)
    assert traces[-1].delta is not None  # the signal is still traced


def test_two_step_probes_at_gamma_one_then_runs_at_the_current_gamma():
    model, traces = run(build_method("two-step", sampled_positions=2), steps=4)
    assert model.calls == 8 and model.gammas[0::2] == [1.0] * 4
    for trace in traces:
        assert trace.probe is not None and all(t.tau is None for t in trace.probe.tokens)
        assert trace.u == trace.probe.u
    assert traces[0].gamma == 1.0
    for previous, trace in itertools.pairwise(traces):
        delta = trace.probe.u - previous.ema
        assert trace.delta == pytest.approx(delta)
        assert trace.gamma == pytest.approx(2 ** torch.tanh(torch.tensor(0.3 * delta)).item())


def test_reset_restarts_the_uncertainty_history():
    method = build_method("scale")
    run(method, steps=4)
    method.reset()
    assert method.vision_temperature() == 1.0


class BatchToyModel:
    """The toy for B episodes at once: sample b's logits have their own sharpness, and sample b generates
    ``lengths[b]`` positions (rows drop out of ``choose`` once done, as π0-FAST's do at their end token)."""

    def __init__(self, sharpness, lengths, scale_module):
        self.sharpness, self.lengths, self.scale_module, self.gammas = sharpness, lengths, scale_module, []

    def generate(self, choose):
        batch = len(self.sharpness)
        self.gammas.append(self.scale_module.gamma(batch))
        previous, tokens = [VOCAB] * batch, [[] for _ in range(batch)]
        for k in range(max(self.lengths)):
            rows = [b for b in range(batch) if k < self.lengths[b]]
            logits = torch.stack([TABLE[previous[b]] * (1.0 + 0.1 * k) * self.sharpness[b] for b in rows])
            chosen = choose([k] * len(rows), logits, [SLICES[k % 2]] * len(rows), rows)
            for b, token in zip(rows, chosen, strict=True):
                previous[b] = token
                tokens[b].append(token)
        return tokens


@pytest.mark.parametrize("name", ["greedy", "sampling", "topk", "topp", "scale", "scale-metric=entropy", "two-step"])
def test_a_batch_decides_what_each_episode_decides_alone(name):
    """Per-episode state: B episodes decoded together give each one the tokens, u, τ and γ of its own run."""
    sharpness, lengths, seeds = [1.0, 0.5, 2.0], [6, 4, 6], [11, 12, 13]
    params = {"sampled_positions": 3, **({"T0": 3.0} if "scale" in name or name == "two-step" else {})}

    def methods():
        made = [build_method(name, **params) for _ in seeds]
        for method, seed in zip(made, seeds, strict=True):
            method.reset(seed)
        return made

    module = ScaledModule()
    batch = MethodBatch(methods())
    model = BatchToyModel(sharpness, lengths, module)
    batched = [batch.decode(model.generate, AttentionTemperature([module]))[1] for _ in range(5)]
    for b, method in enumerate(methods()):
        alone_module = ScaledModule()
        alone_model = BatchToyModel(sharpness[b:b + 1], lengths[b:b + 1], alone_module)
        alone = [MethodBatch([method]).decode(alone_model.generate, AttentionTemperature([alone_module]))[1][0]
                 for _ in range(5)]
        assert [t.gamma for t in alone] == [steps[b].gamma for steps in batched]
        assert [t.tokens for t in alone] == [steps[b].tokens for steps in batched]
        assert [(t.u, t.ema, t.delta) for t in alone] == [(s[b].u, s[b].ema, s[b].delta) for s in batched]
        assert [len(t.tokens) for t in alone] == [lengths[b]] * 5
    executed = model.gammas[1::2] if name == "two-step" else model.gammas  # the oracle probes at γ = 1 first
    assert executed == [pytest.approx([t.gamma for t in steps], rel=1e-6) for steps in batched]
    if name.startswith("scale"):  # (the oracle's greedy probe sees the same u every call here: its γ stays 1)
        assert len({t.gamma for t in batched[-1]}) == 3  # the episodes' γ really differ inside one call


def test_p_max_is_the_top_probability_over_the_slice():
    _, traces = run(build_method("greedy"), steps=1)
    token = traces[0].tokens[0]
    assert token.p_max == pytest.approx(float(torch.softmax(TABLE[VOCAB][10:22].double(), -1).max()))


def test_a_batch_needs_one_method_with_one_setting():
    with pytest.raises(ValueError, match="one method with one set of settings"):
        MethodBatch([build_method("scale", T0=0.3), build_method("scale", T0=0.5)])
    with pytest.raises(ValueError, match="one method"):
        MethodBatch([build_method("greedy"), build_method("sampling")])
    batch = MethodBatch([build_method("greedy"), build_method("greedy")])

    def generate(choose):
        return choose([0], TABLE[:1], [SLICES[0]])

    with pytest.raises(ValueError, match="one position, vocabulary slice and sample index per logits row"):
        batch.decode(generate)
