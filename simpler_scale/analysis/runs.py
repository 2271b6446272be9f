"""Reading run folders for analysis: one ``Run`` and one ``load_run`` for ``compare``, ``analyze`` and the sweep.

A comparison reads the live episode table (``episodes.jsonl``), so it also works on a run still in progress and on
runs made before the per-step table existed. The uncertainty analysis needs the per-step table as well and reads what
a finished run leaves: ``episodes.parquet`` and ``steps.parquet``; steps are joined to their episode by (task,
episode_id, seed), so a step part an interrupted run left without its episode row is ignored.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import yaml

from simpler_scale.results.episodes import EPISODE_KEY, GROUP_COLUMNS, ResultsStore
from simpler_scale.results.folder import CONFIG_FILE, EPISODES_FILE, PARQUET_FILE, STEPS_FOLDER, UserError
from simpler_scale.results.steps import read_steps

ALL_TASKS = "all"  # the task label of a table's row pooled over every task
SCORE_COLUMNS = ("u_mean", "u_max", "gamma_mean", "p_max_mean")
NEEDED_COLUMNS = (*GROUP_COLUMNS, *EPISODE_KEY, "success", *SCORE_COLUMNS)


MIXED_SIMS_WARNING = ("runs on the CPU sim and the GPU sim are different benchmarks (the GPU sim's IK takes one "
                      "Levenberg–Marquardt step per action where the CPU sim's runs pinocchio to convergence): each "
                      "row is labelled with its sim, and rows of different sims are never pooled")


class AnalysisError(UserError, ValueError):
    """Input that cannot be analysed or compared (not a run folder, no finished episode, ambiguous episode keys)."""


@dataclass
class Run:
    label: str  # the folder's name, or its path where two runs share a name
    path: Path
    episodes: pd.DataFrame  # one row per finished episode, typed (bool success, int keys, float scores)
    steps: pd.DataFrame | None = None  # with ``steps=True``: the steps of those episodes and their ``episode_success``
    sim: str = "cpu"  # the physics backend it ran on, "cpu" or "gpu" (``sim_of``)


def sim_of(path: Path) -> str:
    """``cpu`` or ``gpu``: the ``env.sim_backend`` of the run folder's ``config.yaml`` (``cuda`` is the GPU sim; a
    folder without one, e.g. made before it was written, counts as the default CPU sim)."""
    try:
        config = yaml.safe_load((Path(path) / CONFIG_FILE).read_text()) or {}
    except (OSError, yaml.YAMLError):
        return "cpu"
    backend = (config.get("env") or {}).get("sim_backend", "cpu")
    return "cpu" if backend == "cpu" else "gpu"


def mixed_sims(sims: Iterable[str]) -> bool:
    """Whether runs of both sims meet (then tables label each row's sim and warn ``MIXED_SIMS_WARNING``)."""
    return len(set(sims)) > 1


def load_run(path: Path, *, steps: bool = False) -> Run:
    """The run folder's episodes (and with ``steps`` its per-step table, read from the Parquet tables; see the module
    docstring), or an ``AnalysisError`` saying in one line why the folder cannot be read."""
    path = Path(path)
    if not path.is_dir():
        raise AnalysisError(f"{path} is not a folder; pass run folders written by `python -m simpler_scale.run`")
    if steps:
        source = path / PARQUET_FILE
        if not source.is_file():
            raise AnalysisError(f"{path} holds no {PARQUET_FILE}; is it a finished run folder of "
                                "`python -m simpler_scale.run`?")
        if not (path / STEPS_FOLDER).is_dir():
            raise AnalysisError(f"{path} holds no {STEPS_FOLDER} (the per-step table); runs made before it existed "
                                "cannot be analysed: run them again")
        episodes = pd.read_parquet(source)
    else:
        store = ResultsStore(path)
        source = store.path
        if not source.exists():
            raise AnalysisError(f"{path} holds no {EPISODES_FILE}; is it a run folder of "
                                "`python -m simpler_scale.run`?")
        episodes = store.frame()
    missing = [c for c in NEEDED_COLUMNS if c not in episodes.columns]
    if missing:
        raise AnalysisError(f"{source} lacks the column(s) {', '.join(missing)}; run it again")
    if episodes.empty:
        raise AnalysisError(f"{source} holds no finished episode yet")
    duplicated = episodes.duplicated(list(EPISODE_KEY))
    if duplicated.any():
        groups = ", ".join("/".join(map(str, g)) for g in episodes[list(GROUP_COLUMNS)].drop_duplicates().values)
        raise AnalysisError(f"{path}: {int(duplicated.sum())} episode(s) share a (task, episode_id, seed) key "
                            f"(policy/checkpoint/method groups: {groups}); compare and analyze need one method per "
                            "run folder")
    episodes = episodes.astype({"success": bool, "episode_id": int, "seed": int,
                                **dict.fromkeys(SCORE_COLUMNS, float)})
    step_table = None
    if steps:
        outcomes = episodes[[*EPISODE_KEY, "success"]].rename(columns={"success": "episode_success"})
        step_table = read_steps(path).merge(outcomes, on=list(EPISODE_KEY), how="inner")
    return Run(label=path.name or str(path), path=path, episodes=episodes, steps=step_table, sim=sim_of(path))


def load_runs(paths: Iterable[Path], *, steps: bool = False) -> list[Run]:
    """``load_run`` of each folder; runs are labelled by folder name, or all by path when two names coincide."""
    runs = [load_run(Path(p), steps=steps) for p in paths]
    if len({r.label for r in runs}) < len(runs):
        for run in runs:
            run.label = str(run.path)
    return runs
