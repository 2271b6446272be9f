"""The four SIMPLER-WidowX Bridge tasks, by short name and by ManiSkill3 env id, and episode selection.

Pure data: importing this module never imports ManiSkill, so the CLI can validate names and episode lists cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from simpler_scale.core.errors import UserError


class TaskSelectionError(UserError, ValueError):
    """A task or episode list that cannot be read, selects nothing, or names a task or an episode twice."""


class UnknownTaskError(TaskSelectionError):
    """A task name that is neither a short name nor an env id of ``TASKS``."""


@dataclass(frozen=True)
class Task:
    """One SIMPLER-WidowX task.

    ``max_steps`` is SIMPLER's step limit (our loop enforces it; the env does not truncate). ``num_setups`` is the
    number of distinct layouts ``episode_id`` selects (positions × orientations; ids wrap modulo it in ManiSkill).
    ``instruction`` is what the env's ``get_language_instruction()`` returns.
    """

    name: str
    env_id: str
    max_steps: int
    instruction: str
    num_setups: int
    scene: str  # "flat_table" or "sink"
    needs_contact: bool  # success needs the source completely on the target (a contact force), as ManiSkill's evaluate
    z_tolerance: float  # ManiSkill's z_flag_required_offset (m)

    def limited_to(self, max_steps: int | None) -> Task:
        """This task with episodes of at most ``max_steps`` steps (None: SIMPLER's limit). A shorter episode is a
        smoke run or a test of a property that needs no full episode, never SIMPLER's evaluation."""
        if max_steps is None or max_steps >= self.max_steps:
            return self
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
        return replace(self, max_steps=max_steps)


TASKS: dict[str, Task] = {
    task.name: task
    for task in (
        Task("spoon", "PutSpoonOnTableClothInScene-v1", 60, "put the spoon on the towel", 24, "flat_table", False, 0.02),
        Task("carrot", "PutCarrotOnPlateInScene-v1", 60, "put carrot on plate", 24, "flat_table", True, 0.02),
        Task("cube", "StackGreenCubeOnYellowCubeBakedTexInScene-v1", 60, "stack the green block on the yellow block", 24,
             "flat_table", True, 0.02),
        Task("eggplant", "PutEggplantInBasketScene-v1", 120, "put eggplant into yellow basket", 64, "sink", False,
             0.06),
    )
}

DEFAULT_EPISODES = "0:24"
"""SIMPLER evaluates episode ids 0..23 of every task (for eggplant that is 24 of its 64 setups)."""


def get_task(name: str) -> Task:
    """The task with short name or env id ``name``; UnknownTaskError lists the valid names otherwise."""
    if name in TASKS:
        return TASKS[name]
    for task in TASKS.values():
        if task.env_id == name:
            return task
    valid = ", ".join(f"{t.name} ({t.env_id})" for t in TASKS.values())
    raise UnknownTaskError(f"unknown task {name!r}; valid tasks: {valid}")


def parse_tasks(value: str | list[str]) -> list[str]:
    """Short names from ``"spoon,carrot"`` (short names or env ids, each task once) or ``"all"``."""
    names = value.split(",") if isinstance(value, str) else value
    names = [n.strip() for n in names if n.strip()]
    if names == ["all"]:
        return list(TASKS)
    if not names:
        raise TaskSelectionError(f"names no task; use short names or env ids ({', '.join(TASKS)}) or 'all'")
    short = [get_task(n).name for n in names]  # UnknownTaskError lists the valid tasks
    repeated = sorted({n for n in short if short.count(n) > 1})
    if repeated:
        raise TaskSelectionError(f"names task {', '.join(repeated)} twice (short name and env id count as the same "
                                 "task)")
    return short


def parse_episodes(text: str, task: Task) -> list[int]:
    """Episode ids from ``"start:stop"`` (stop exclusive), ``"3,7,19"``, a single ``"5"``, or ``"all"``.

    ``"all"`` means every distinct setup of ``task`` (0..num_setups-1). Ids must lie in [0, num_setups): larger ids
    would silently repeat a layout, since ManiSkill takes them modulo the number of setups.
    """
    text = text.strip()
    if text == "all":
        return list(range(task.num_setups))
    try:
        if ":" in text:
            start_text, stop_text = text.split(":", 1)
            start = int(start_text) if start_text else 0
            stop = int(stop_text) if stop_text else task.num_setups
            episodes = list(range(start, stop))
        else:
            episodes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise TaskSelectionError(f"bad episode list {text!r}; use 'start:stop', 'a,b,c' or 'all'") from None
    if not episodes:
        raise TaskSelectionError(f"episode list {text!r} selects no episodes")
    out_of_range = [e for e in episodes if not 0 <= e < task.num_setups]
    if out_of_range:
        raise TaskSelectionError(f"episode ids {out_of_range} are outside 0..{task.num_setups - 1} for task "
                                 f"{task.name!r} ({task.num_setups} setups)")
    if len(set(episodes)) != len(episodes):
        raise TaskSelectionError(f"episode list {text!r} repeats an id")
    return episodes
