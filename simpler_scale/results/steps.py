"""The per-step table of a run folder, ``steps.parquet``: one row per executed control step, stored crash-safely.

Layout. A row is one env step of one episode: the episode keys, ``step``, whether the step made a model call
(``model_call``), that call's u_t, ū_t, Δu_t and γ_t (``u``, ``ema``, ``delta``, ``gamma``), its generated tokens as
aligned list columns (``token_position``, ``token_factor``, ``token_id``, ``token_u``, ``token_tau``, ``token_p_max``,
``token_active``), the executed action (``action_x`` … ``action_gripper``) and the env's flags after the step
(``success``, ``src_on_target``, ``is_src_obj_grasped``, ``consecutive_grasp``, ``grasping``, ``elapsed_steps``).
Steps served from an action queue or ensemble without a model call have nulls in the trace columns. Scalars per
step make time series a ``groupby("step")`` away; ``frame.explode(list(TOKEN_COLUMNS))`` gives the long per-token
table. Every run writes the same declared schema (``STEPS_SCHEMA``), the scripted expert's included.

Crash safety (the same promise as ``episodes.jsonl``, see ``simpler_scale.results.episodes``). ``steps.parquet`` is a Parquet
dataset folder with one part file per episode, named by the episode key. The driver writes an episode's part
(hidden temp file, fsync, rename, fsync of the folder) *before* it appends the episode's row to ``episodes.jsonl``,
so every finished episode has its steps, and a redo after a crash overwrites the part of the same name: a resumed
run has each step exactly once. A kill between the two writes leaves a part without a row; ``StepsStore``, opened by
the driver at the start of a run, removes such parts and any temp file a kill left mid-write, and readers that join
on the episode table (``simpler_scale.analysis.runs.load_run``) ignore them. Temp files start with ``.``, which Parquet readers
skip, so ``pd.read_parquet(run / "steps.parquet")`` reads a valid table at any moment.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from simpler_scale.core.traces import StepRecord
from simpler_scale.core.types import ACTION_COMPONENTS
from simpler_scale.results.folder import STEPS_FOLDER, fsync_folder, write_atomically

EPISODE_COLUMNS = ("policy", "checkpoint", "method", "task", "episode_id", "seed")
TRACE_COLUMNS = ("u", "ema", "delta", "gamma")
TOKEN_FIELDS = {  # list column -> (TokenTrace attribute, element type)
    "token_position": ("position", pa.int32()),
    "token_factor": ("factor", pa.string()),
    "token_id": ("token_id", pa.int64()),
    "token_u": ("u", pa.float64()),
    "token_tau": ("tau", pa.float64()),
    "token_p_max": ("p_max", pa.float64()),
    "token_active": ("active", pa.bool_()),
}
TOKEN_COLUMNS = tuple(TOKEN_FIELDS)
ACTION_COLUMNS = tuple(f"action_{name}" for name in ACTION_COMPONENTS)
FLAG_COLUMNS = ("success", "src_on_target", "is_src_obj_grasped", "consecutive_grasp", "grasping")

STEPS_SCHEMA = pa.schema(
    [(name, pa.string()) for name in EPISODE_COLUMNS[:4]]
    + [("episode_id", pa.int64()), ("seed", pa.int64()), ("step", pa.int64()), ("model_call", pa.bool_())]
    + [(name, pa.float64()) for name in TRACE_COLUMNS]
    + [(name, pa.list_(element)) for name, (_, element) in TOKEN_FIELDS.items()]
    + [(name, pa.float64()) for name in ACTION_COLUMNS]
    + [(name, pa.bool_()) for name in FLAG_COLUMNS]
    + [("elapsed_steps", pa.int64())]
)


def step_table(episode: Mapping[str, Any], steps: Sequence[StepRecord]) -> pa.Table:
    """The rows of one episode: ``episode`` holds the ``EPISODE_COLUMNS`` (an episode row does), ``steps`` its
    ``StepRecord``s in order."""
    columns: dict[str, list] = {name: [] for name in STEPS_SCHEMA.names}
    for record in steps:
        trace = record.trace
        for name in EPISODE_COLUMNS:
            columns[name].append(episode[name])
        columns["step"].append(record.step)
        columns["model_call"].append(trace is not None)
        for name in TRACE_COLUMNS:
            columns[name].append(None if trace is None else getattr(trace, name))
        for name, (attribute, _) in TOKEN_FIELDS.items():
            columns[name].append(None if trace is None else [getattr(token, attribute) for token in trace.tokens])
        action = np.asarray(record.action, dtype=np.float64).reshape(-1)
        if action.size != len(ACTION_COLUMNS):
            raise ValueError(f"step {record.step}: the action has {action.size} components, expected "
                             f"{len(ACTION_COLUMNS)} {ACTION_COMPONENTS}")
        for name, value in zip(ACTION_COLUMNS, action.tolist(), strict=True):
            columns[name].append(value)
        for name in (*FLAG_COLUMNS, "elapsed_steps"):
            columns[name].append(record.info[name])
    return pa.Table.from_pydict(columns, schema=STEPS_SCHEMA)


def part_name(task: str, episode_id: int, seed: int) -> str:
    """The part file of one episode (the same key always gives the same name, so a redo replaces it)."""
    return f"{task}_episode{int(episode_id):03d}_seed{int(seed)}.parquet"


class StepsStore:
    """The writer of a run folder's ``steps.parquet`` (see the module docstring for the crash-safety contract).

    ``done`` are the (task, episode_id, seed) keys the episode table already holds; opening the store removes
    every part not among them and every temp file, the leftovers of a killed run."""

    def __init__(self, run_dir: Path | str, done: Iterable[tuple[str, int, int]]):
        self.folder = Path(run_dir) / STEPS_FOLDER
        self.folder.mkdir(parents=True, exist_ok=True)
        kept = {part_name(*key) for key in done}
        for path in self.folder.iterdir():
            if path.name.startswith(".") or path.name not in kept:
                path.unlink()

    def write(self, episode: Mapping[str, Any], steps: Sequence[StepRecord]) -> Path:
        """Writes one finished episode's steps durably; call it before appending the episode's row."""
        path = self.folder / part_name(episode["task"], episode["episode_id"], episode["seed"])
        write_atomically(path, lambda temp_path: pq.write_table(step_table(episode, steps), temp_path))
        fsync_folder(self.folder)
        return path


def read_steps(run_dir: Path | str) -> pd.DataFrame:
    """The whole per-step table of a run folder, in ``STEPS_SCHEMA`` order, sorted by episode key and step
    (an empty frame with every column when no episode has finished)."""
    folder = Path(run_dir) / STEPS_FOLDER
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} does not exist")
    frame = pq.read_table(folder, schema=STEPS_SCHEMA).to_pandas()
    return frame.sort_values(["task", "episode_id", "seed", "step"], ignore_index=True)
