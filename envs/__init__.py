"""The four SIMPLER-WidowX Bridge tasks in ManiSkill3: registry, env wrapper, episode loop, assets, Vulkan check.

Importing ``envs`` does not import ManiSkill; ``make_env`` does, after pointing ``MS_ASSET_DIR`` at the assets.
Conventions (frames, action, outcome metrics, assets) are documented in ``envs/README.md``. Of the project it imports
``simpler_scale.core`` only (never ``policies``, ``results`` or ``evaluation``), so a task runs without a model.
"""

from envs.batched import EnvWorkerError, make_batched_env
from envs.bridge import BridgeEnv, StepInfo, make_env
from envs.tasks import DEFAULT_EPISODES, TASKS, Task, UnknownTaskError, get_task, parse_episodes

__all__ = ["DEFAULT_EPISODES", "TASKS", "BridgeEnv", "EnvWorkerError", "StepInfo", "Task", "UnknownTaskError",
           "get_task", "make_batched_env", "make_env", "parse_episodes"]
