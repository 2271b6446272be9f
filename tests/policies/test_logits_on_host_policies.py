"""The real (tiny) SpatialVLA and π0-FAST token loops hand ``choose`` logits that the methods move to the host.

Their model's logits are made to report ``cuda`` (``tests/core/test_logits_on_host.OnCuda``); every method must then
run without the CPU generator meeting device logits, and act exactly as with host logits (issue 18). Two methods
stand for all here (one sampler, the two-call oracle); ``tests/core/test_logits_on_host.py`` runs every method.
"""

from __future__ import annotations

import numpy as np
import pytest

import policies
from simpler_scale.core import methods as methods_module
from tests.core.test_logits_on_host import OnCuda, _host_only
from tests.policies.test_methods_on_policies import rollout

MODEL_CALLS = {"prefill": lambda out: (out[0].as_subclass(OnCuda), out[1]),
               "extend": lambda out: out.as_subclass(OnCuda), "decode_step": lambda out: out.as_subclass(OnCuda)}


@pytest.fixture(scope="module", params=["spatialvla", "pi0fast"])
def tiny(request):
    return request.param, policies.load(request.param, "tiny")


def _on_cuda(monkeypatch, model) -> None:
    for name, wrap in MODEL_CALLS.items():
        if hasattr(model, name):
            call = getattr(model, name)
            monkeypatch.setattr(model, name, lambda *a, _call=call, _wrap=wrap, **k: _wrap(_call(*a, **k)))


@pytest.mark.parametrize("method", ["sampling", "two-step"])
def test_device_logits_act_as_host_logits(tiny, monkeypatch, method):
    name, policy = tiny
    on_host, _, _ = rollout(name, policy, method, seed=3)
    seen: list = []
    monkeypatch.setattr(methods_module, "sample_temperature", _host_only(methods_module.sample_temperature, seen))
    monkeypatch.setattr(methods_module, "self_uncertainty", _host_only(methods_module.self_uncertainty, seen))
    _on_cuda(monkeypatch, policy.predictor.model)
    on_device, _, _ = rollout(name, policy, method, seed=3)
    assert seen
    np.testing.assert_array_equal(on_device, on_host)
