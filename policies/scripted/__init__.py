"""The privileged scripted expert (``--policy scripted``): proof that frames, gripper sign and success detection are
right, and a source of demonstrations. It reads ground truth from ``Observation.extras`` and never imports ``envs``."""

from __future__ import annotations

from policies import PolicyOptionError
from policies.scripted.expert import ExpertConfig, ScriptedExpert

__all__ = ["ExpertConfig", "ScriptedExpert", "check_checkpoint", "load"]


def check_checkpoint(checkpoint: str | None) -> None:
    """The expert has no weights: its ``checkpoint`` is None or "privileged", anything else a user's mistake."""
    if checkpoint not in (None, "privileged"):
        raise PolicyOptionError(f"the scripted expert has no checkpoint; got {checkpoint!r} (pass none or "
                                f"'privileged')")


def load(checkpoint: str | None = None, **kwargs) -> ScriptedExpert:
    """The expert (``check_checkpoint``'s checkpoint). ``device``/``dtype`` are ignored; any other option is a user's
    mistake (``PolicyOptionError``)."""
    check_checkpoint(checkpoint)
    unknown = set(kwargs) - {"device", "dtype"}
    if unknown:
        raise PolicyOptionError(f"unknown options for the scripted expert: {', '.join(sorted(unknown))}")
    return ScriptedExpert()
