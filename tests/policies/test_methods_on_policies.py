"""Every decoding method does what it says on the real (tiny) SpatialVLA, π0-FAST and OpenVLA adapters."""

from __future__ import annotations

import math

import numpy as np
import pytest

import policies
from simpler_scale.core.types import Observation
from simpler_scale.evaluation.config import build_run_method, resolve

STEPS = {"spatialvla": 6, "pi0fast": 16, "openvla": 6}  # π0-FAST calls its model every 4th step: 4 calls


@pytest.fixture(scope="module", params=["spatialvla", "pi0fast", "openvla"])
def tiny(request):
    return request.param, policies.load(request.param, "tiny")


def observations(count: int, seed: int = 0) -> list[Observation]:
    """A short stream of changing frames and states, as an episode would give."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    return [Observation(image=np.roll(base, 7 * t, axis=1), instruction="put carrot on plate",
                        ee_pose=np.r_[0.3, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0], gripper_opening=1.0,
                        state=np.r_[0.3, 0.0, 0.1 + 0.01 * t, 0.0, 0.05, 0.0, 0.0, 1.0]) for t in range(count)]


def rollout(name, policy, method_name, seed=0, **overrides):
    """Runs the backbone's configured method (configs/<name>.yaml) over the observation stream."""
    config = resolve(name, overrides=[f"{k}={v}" for k, v in overrides.items()])
    method = build_run_method(config, method_name)
    policy.reset()
    method.reset(seed)
    actions, traces = [], []
    for observation in observations(STEPS[name]):
        step = policy.act_batch([observation], [method])
        actions.append(step.actions[0])
        if step.traces[0] is not None:
            traces.append(step.traces[0])
    sampled = config["decoding"]["sampled_positions"]  # None (OpenVLA): every position
    return np.array(actions), traces, math.inf if sampled is None else sampled


def tokens(traces):
    return [[t.token_id for t in trace.tokens] for trace in traces]


def test_greedy_is_deterministic_and_never_samples(tiny):
    name, policy = tiny
    first_actions, first, _ = rollout(name, policy, "greedy")
    again_actions, again, _ = rollout(name, policy, "greedy", seed=9)
    assert np.array_equal(first_actions, again_actions) and tokens(first) == tokens(again)
    assert all(t.tau is None for trace in first for t in trace.tokens)
    assert all(trace.gamma == 1.0 for trace in first)
    assert first_actions.shape == (STEPS[name], 7) and np.isin(first_actions[:, 6], (-1.0, 1.0)).all()


def test_scale_samples_only_the_leading_positions_and_adapts_gamma(tiny):
    name, policy = tiny
    _, traces, sampled = rollout(name, policy, "scale")
    assert len(traces) >= 3
    for trace in traces:
        positions = [t.position for t in trace.tokens if t.tau is not None]
        assert positions == list(range(min(sampled, len(trace.tokens))))
        assert trace.u == pytest.approx(np.mean([t.u for t in trace.tokens if t.active]))
    assert [t.gamma for t in traces[:2]] == [1.0, 1.0]
    assert all(0.5 < t.gamma < 2.0 and t.gamma != 1.0 for t in traces[2:])


def test_scale_is_reproducible_per_seed(tiny):
    name, policy = tiny
    hot = {"scale.T0": 30.0}  # hot enough that the untrained model's draws differ between seeds
    _, first, _ = rollout(name, policy, "scale", seed=1, **hot)
    _, again, _ = rollout(name, policy, "scale", seed=1, **hot)
    _, other, _ = rollout(name, policy, "scale", seed=2, **hot)
    assert tokens(first) == tokens(again)
    assert tokens(first) != tokens(other)


def test_scale_visual_changes_gamma_but_never_samples(tiny):
    name, policy = tiny
    _, traces, _ = rollout(name, policy, "scale-visual")
    assert all(t.tau is None for trace in traces for t in trace.tokens)
    assert any(trace.gamma != 1.0 for trace in traces)


def test_scale_decoding_keeps_gamma_one(tiny):
    name, policy = tiny
    _, traces, _ = rollout(name, policy, "scale-decoding")
    assert all(trace.gamma == 1.0 for trace in traces)
    assert all(trace.tokens[0].tau is not None for trace in traces)


@pytest.mark.parametrize("method", ["sampling", "topk", "topp", "scale-instant", "scale-sign", "scale-metric=entropy"])
def test_sampling_methods_stay_in_each_position_slice(tiny, method):
    name, policy = tiny
    _, traces, sampled = rollout(name, policy, method)
    slices = {"spatialvla": lambda k: policy.predictor.processor.action_tokenizer.slice_for(k),
              "pi0fast": lambda k: policy.predictor.fast_slice,
              "openvla": lambda k: policy.predictor.processor.action_slice}[name]
    for trace in traces:
        for token in trace.tokens:
            if token.position < sampled:
                assert token.tau is not None and slices(token.position).contains(token.token_id)
            else:
                assert token.tau is None


def test_two_step_runs_a_probe_pass_at_gamma_one(tiny):
    name, policy = tiny
    _, traces, _ = rollout(name, policy, "two-step")
    assert all(trace.probe is not None and trace.probe.gamma == 1.0 for trace in traces)
    assert all(t.tau is None for trace in traces for t in trace.probe.tokens)
    assert any(trace.gamma != 1.0 for trace in traces[1:])  # the oracle adapts from the second call on
