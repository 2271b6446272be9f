"""Policy adapters, one folder per backbone. Each module offers ``load(checkpoint, device="cpu", dtype=None)``.

Every adapter is a ``simpler_scale.core.policy.Policy``; the model-backed ones are ``ChunkPolicy``s built on
``policies.chunking.ChunkPolicyBase`` (chunk-to-step execution and ``act_batch`` written once). Modules are imported
on demand so that choosing one backbone never imports another's dependencies. Shared by the adapters:
``checkpoints`` (finding and checking one), ``chunking``, ``batching``, ``bridge_io``, ``random_weights``. Of the
project they import ``simpler_scale.core`` only (never ``envs``).
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

POLICIES = {
    "spatialvla": "policies.spatialvla",
    "pi0fast": "policies.pi0fast",
    "scripted": "policies.scripted",
}


class PolicyOptionError(ValueError):
    """An unknown policy name or an option its ``load`` does not take."""


def load(name: str, checkpoint: str | None = None, **options: Any):
    """Loads policy ``name`` (one of ``POLICIES``); ``checkpoint`` None means the backbone's default."""
    if name not in POLICIES:
        raise PolicyOptionError(f"unknown policy {name!r}; choose from {', '.join(POLICIES)}")
    module = importlib.import_module(POLICIES[name])
    args = () if checkpoint is None else (checkpoint,)
    signature = inspect.signature(module.load)
    try:
        signature.bind(*args, **options)
    except TypeError:
        accepted = [p for p in signature.parameters if p != "checkpoint"]
        unknown = sorted(set(options) - set(accepted))
        raise PolicyOptionError(f"policy {name!r} takes no option {', '.join(unknown)}; "
                                f"its options: {', '.join(accepted)}") from None
    return module.load(*args, **options)
