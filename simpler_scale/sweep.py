"""``python -m simpler_scale.sweep SWEEP.yaml``: a grid of runs (policy × checkpoint × method) as one resumable job.

Example:
    python -m simpler_scale.sweep configs/sweeps/smoke.yaml --out runs/sweeps/smoke
    python -m simpler_scale.sweep configs/sweeps/table3.yaml --executor ray --workers 4

Each (policy, checkpoint, method) gets the run folder ``DIR/<policy>_<checkpoint>_<method>/``, written exactly as
``python -m simpler_scale.run`` writes one (so ``compare`` reads it; re-running resumes, a changed config is refused).
All pending episodes share one queue, grouped by checkpoint so a worker loads each checkpoint once. At the end DIR
holds ``table.md`` / ``table.csv`` (the paper's Table 3 layout), ``deltas.md`` (each method against its block's
greedy, paired Newcombe 95 % intervals) and ``table.png``. Exit codes as ``run``: 0, 2 (a mistake in the sweep file
or the command line; one message naming the key), 1 (an episode's worker died more often than the retry bound
allows), 130 (interrupted; finished episodes are kept).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from simpler_scale.core.methods import MethodError
from simpler_scale.evaluation.config import ConfigError, available_policies
from simpler_scale.results.folder import FolderError, prepare_folder
from simpler_scale.results.summary import write_tables

log = logging.getLogger("simpler_scale")

GREEDY = "greedy"
TABLE_MARKDOWN, TABLE_CSV, TABLE_PNG, DELTAS_MARKDOWN = "table.md", "table.csv", "table.png", "deltas.md"


class SweepError(ValueError):
    """A sweep file or command line that cannot be run; reported in one message, exit code 2."""


class SweepRun(BaseModel):
    """One ``runs:`` entry: a policy and checkpoint evaluated with each of ``methods``."""

    model_config = ConfigDict(extra="forbid")

    policy: str
    checkpoint: str | None = None  # as for run's --checkpoint; None: the backbone's default
    methods: list[str] = Field(min_length=1)

    @field_validator("policy")
    @classmethod
    def _known_policy(cls, value: str) -> str:
        if value not in available_policies():
            raise ValueError(f"unknown policy {value!r}; choose from {', '.join(available_policies())}")
        return value

    @field_validator("methods")
    @classmethod
    def _distinct_methods(cls, value: list[str]) -> list[str]:
        if len(set(value)) < len(value):
            raise ValueError(f"lists a method twice: {value}")
        return value


class SweepFile(BaseModel):
    """The sweep file's schema (``configs/sweeps/*.yaml``)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[A-Za-z0-9._-]+$")
    tasks: str | list[str] = "all"  # as run's --tasks
    episodes: str = "0:24"  # as run's --episodes
    seeds: list[int] = Field(default=[0], min_length=1)
    set: dict[str, Any] = {}  # overrides for every run, keys as run's --set (e.g. "scale.T0": 0.5)
    runs: list[SweepRun] = Field(min_length=1)

    @field_validator("episodes", mode="before")
    @classmethod
    def _episodes_text(cls, value: Any) -> Any:
        return str(value) if isinstance(value, int) else value

    @model_validator(mode="after")
    def _distinct_folders(self) -> SweepFile:
        seen: dict[str, int] = {}
        for index, entry in enumerate(self.runs):
            for method in entry.methods:
                folder = run_folder_name(entry.policy, entry.checkpoint, method)
                if folder in seen and seen[folder] != index:
                    raise ValueError(f"runs.{seen[folder]} and runs.{index} both make run folder {folder!r}")
                seen[folder] = index
        return self


def run_folder_name(policy: str, checkpoint: str | None, method: str) -> str:
    """``<policy>_<checkpoint>_<method>``: the checkpoint as written in the sweep file (a path or hub id by its last
    part), or ``default`` for the backbone's own."""
    label = Path(checkpoint).name if checkpoint else "default"
    return f"{policy}_{label or 'checkpoint'}_{method}"


def _error_message(error: ValidationError) -> str:
    errors = error.errors()  # an unknown key first: a misspelt key also reads as a missing one
    first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
    where = ".".join(str(part) for part in first["loc"]) or "(top level)"
    if first["type"] == "extra_forbidden":
        parent = first["loc"][:-1]
        model = SweepRun if parent else SweepFile
        return f"unknown key {where!r}; valid keys: {', '.join(model.model_fields)}"
    if first["type"] == "missing":
        return f"key {where!r} is required"
    return f"key {where!r}: {first['msg'].removeprefix('Value error, ')} (got {first.get('input')!r})"


def load_sweep(path: Path) -> SweepFile:
    try:
        data = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise SweepError(f"sweep file {str(path)!r} does not exist") from None
    except yaml.YAMLError as error:
        raise SweepError(f"sweep file {str(path)!r} is not valid YAML: {error}") from None
    if not isinstance(data, dict):
        raise SweepError(f"sweep file {str(path)!r} must hold a mapping (name, tasks, episodes, seeds, set, runs)")
    try:
        return SweepFile.model_validate(data)
    except ValidationError as error:
        raise SweepError(f"sweep file {path}: {_error_message(error)}") from None


@dataclass
class PlannedRun:
    """One run of the grid: its block (policy + checkpoint as written), method and ``RunJob``."""

    block: str
    method: str
    job: Any  # executors.RunJob


def run_arguments(sweep: SweepFile, entry: SweepRun, method: str, out: Path) -> list[str]:
    """The ``python -m simpler_scale.run`` command line equivalent to one run of the sweep."""
    tasks = sweep.tasks if isinstance(sweep.tasks, str) else ",".join(sweep.tasks)
    argv = ["--policy", entry.policy, "--method", method, "--tasks", tasks, "--episodes", sweep.episodes,
            "--seeds", ",".join(map(str, sweep.seeds)), "--out", str(out)]
    if entry.checkpoint is not None:
        argv += ["--checkpoint", entry.checkpoint]
    for key, value in sweep.set.items():
        argv += ["--set", f"{key}={json.dumps(value)}"]  # JSON is YAML: --set reads it back exactly
    return argv


def plan_runs(sweep: SweepFile, out: Path) -> list[PlannedRun]:
    """Resolves every run of the grid exactly as ``run`` would: config, hash, episodes (nothing is written)."""
    import envs
    from simpler_scale import run
    from simpler_scale.evaluation import run_folder
    from simpler_scale.evaluation.config import build_run_method, config_hash
    from simpler_scale.evaluation.executors import RunJob
    from simpler_scale.evaluation.worker import plan_episodes

    planned = []
    for index, entry in enumerate(sweep.runs):
        block = f"{entry.policy} ({entry.checkpoint or 'default'})"
        for method in entry.methods:
            folder = out / run_folder_name(entry.policy, entry.checkpoint, method)
            try:
                config = run.build_config(run.parse_args(run_arguments(sweep, entry, method, folder)))
                build_run_method(config, method)
                tasks = [envs.get_task(name) for name in config["tasks"]]
                specs = plan_episodes(tasks, config["episodes"], config["seeds"], envs.parse_episodes)
            except (run.UsageError, ConfigError, MethodError, run_folder.RunFolderError, ValueError) as error:
                message = " ".join(str(error).split())
                raise SweepError(f"runs.{index} ({entry.policy}, method {method}): {message}") from None
            digest = config_hash(config, method, config["checkpoint"])
            planned.append(PlannedRun(block, method, RunJob(config, digest, folder, specs)))
    return planned


def claim_folders(planned: list[PlannedRun], locks: contextlib.ExitStack) -> None:
    """Takes every run folder as ``run`` does (writer lock, held in ``locks`` for the sweep; the config check; the
    claim with the covered plan). A folder that holds episodes of another configuration, or that another process
    is writing, is refused before any folder is claimed or any episode played."""
    import envs
    from simpler_scale.evaluation import run_folder

    plans = []
    for run_ in planned:
        job = run_.job
        try:
            prepare_folder(job.run_dir)
            locks.enter_context(run_folder.RunLock(job.run_dir))
            saved = run_folder.check_compatible(job.run_dir, job.config, job.config_hash, len(job.store.done_keys()))
        except FolderError as error:
            raise SweepError(f"{error} (a sweep re-run must keep each run's configuration)") from None
        plans.append(run_folder.covered_plan(saved, job.config, envs.parse_episodes, envs.get_task))
    for run_, plan in zip(planned, plans, strict=True):
        run_folder.claim(run_.job.run_dir, run_.job.config, run_.job.config_hash, plan)


def _episode_log(job) -> logging.Logger:
    """The run folder's own ``run.log``: the episode lines of that run, as ``run`` writes them."""
    episode_log = logging.getLogger(f"simpler_scale.sweep.{job.label}")
    episode_log.handlers.clear()
    handler = logging.FileHandler(job.run_dir / "run.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    episode_log.addHandler(handler)
    episode_log.setLevel(logging.INFO)
    return episode_log  # propagates to the console handler of "simpler_scale"


# --- Outputs -----------------------------------------------------------------------------------------------------


def sweep_table(planned: list[PlannedRun]) -> pd.DataFrame:
    """The paper's Table 3 layout: per block the greedy row, then "+ method" rows; mean ± sample std over seeds
    (``results.summarize`` of each run folder)."""
    from simpler_scale.results.summary import summarize

    rows = []
    for block in dict.fromkeys(p.block for p in planned):
        runs = sorted((p for p in planned if p.block == block), key=lambda p: p.method != GREEDY)
        for run in runs:
            summary = summarize(run.job.store.frame())
            if summary.empty:
                continue
            row = summary.iloc[0].to_dict()
            rows.append({"block": block, "row": run.method if run.method == GREEDY else f"+ {run.method}",
                         "run": run.job.label, **row})
    return pd.DataFrame(rows)


def table_markdown(table: pd.DataFrame) -> str:
    from simpler_scale.results.summary import AVERAGE, format_cell, ordered_tasks

    tasks = ordered_tasks(c for c in table.columns if f"{c}_std" in table.columns and c != AVERAGE
                          and not c.startswith("any_step_"))
    header = ["model", "method", "seeds", "episodes", *tasks, AVERAGE]
    lines = ["Success rate (%), final step, mean ± sample std over seeds", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    previous = None
    for _, row in table.iterrows():
        cells = [row["block"] if row["block"] != previous else "", row["row"], str(row["seeds"]),
                 str(row["episodes"])]
        cells += [format_cell(row[name], row[f"{name}_std"]) for name in [*tasks, AVERAGE]]
        lines.append("| " + " | ".join(cells) + " |")
        previous = row["block"]
    return "\n".join(lines)


def sweep_deltas(planned: list[PlannedRun]) -> list[tuple[str, str, pd.DataFrame]]:
    """(block, method, paired table) for every non-greedy run of a block that has a greedy run with episodes."""
    from simpler_scale.compare import CompareError, load_run, paired_table

    deltas = []
    for block in dict.fromkeys(p.block for p in planned):
        runs = [p for p in planned if p.block == block]
        greedy = next((p for p in runs if p.method == GREEDY), None)
        if greedy is None:
            continue
        try:
            baseline = load_run(greedy.job.run_dir)
        except CompareError:
            continue
        for run in runs:
            if run is greedy:
                continue
            try:
                table, _, _ = paired_table(baseline, load_run(run.job.run_dir))
            except CompareError:
                continue
            deltas.append((block, run.method, table))
    return deltas


def deltas_markdown(deltas: list[tuple[str, str, pd.DataFrame]]) -> str:
    from simpler_scale.compare import differences_markdown

    sections = ["Each method against its block's greedy run, paired by (task, episode_id, seed); differences in "
                "percentage points with Newcombe's paired 95 % CI (as `python -m simpler_scale.compare`)."]
    for block, method, table in deltas:
        sections += ["", f"## {block}: {method} − greedy", "", differences_markdown(table)]
    if not deltas:
        sections += ["", "(no block has both a greedy run and another method with finished episodes)"]
    return "\n".join(sections)


def plot_table(planned: list[PlannedRun], path: Path) -> None:
    """Grouped bars per block: each run's success rate per task and over all its episodes, Wilson 95 % CIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from simpler_scale.compare import success_rates
    from simpler_scale.results.summary import AVERAGE, ordered_tasks

    frames = {id(p): p.job.store.frame() for p in planned}
    blocks = [b for b in dict.fromkeys(p.block for p in planned) if any(len(frames[id(p)]) for p in planned
                                                                         if p.block == b)]
    figure, axes = plt.subplots(len(blocks) or 1, 1, figsize=(8, 3.6 * max(len(blocks), 1)), squeeze=False)
    for axis, block in zip(axes[:, 0], blocks, strict=False):
        runs = sorted((p for p in planned if p.block == block and len(frames[id(p)])),
                      key=lambda p: p.method != GREEDY)
        tasks = ordered_tasks(pd.concat([frames[id(p)]["task"] for p in runs]).unique())
        labels, width = [*tasks, AVERAGE], 0.8 / len(runs)
        for index, run in enumerate(runs):
            frame = frames[id(run)]
            rates, errors = success_rates([frame["success"] if label == AVERAGE
                                           else frame.loc[frame["task"] == label, "success"] for label in labels])
            positions = [t + (index - (len(runs) - 1) / 2) * width for t in range(len(labels))]
            axis.bar(positions, rates, width, yerr=errors, capsize=3, color=f"C{index}",
                     label=run.method if run.method == GREEDY else f"+ {run.method}")
        axis.set_xticks(range(len(labels)), labels)
        axis.set_ylim(0, 100)
        axis.set_ylabel("success (%), Wilson 95 % CI")
        axis.set_title(block)
        axis.legend(fontsize=8, ncol=min(len(runs), 6))
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def write_outputs(planned: list[PlannedRun], out: Path) -> str:
    """Each run folder's own tables, then the sweep's table.md/.csv, deltas.md and table.png; returns table.md."""
    for run in planned:
        if run.job.store.path.exists():
            write_tables(run.job.store)
    table = sweep_table(planned)
    markdown = table_markdown(table) if len(table) else "(no finished episodes yet)"
    (out / TABLE_MARKDOWN).write_text(markdown + "\n")
    table.to_csv(out / TABLE_CSV, index=False)
    (out / DELTAS_MARKDOWN).write_text(deltas_markdown(sweep_deltas(planned)) + "\n")
    plot_table(planned, out / TABLE_PNG)
    return markdown


# --- Command line ------------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m simpler_scale.sweep", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, metavar="SWEEP.yaml", help="the sweep file (see configs/sweeps/)")
    parser.add_argument("--out", type=Path, help="sweep folder (default runs/sweeps/<name>)")
    parser.add_argument("--executor", choices=["local", "ray"], default="local", help="where episodes run")
    parser.add_argument("--workers", type=int, default=1, help="Ray workers (one policy replica each)")
    parser.add_argument("--ray-address", help="join this Ray cluster (default: start a local one for the sweep)")
    parser.add_argument("--batch-size", type=int, default=1, help="episodes a worker plays in lock-step")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    return parser.parse_args(argv)


def _setup_logging() -> None:
    log.setLevel(logging.INFO)
    log.handlers.clear()
    console = logging.StreamHandler(sys.stderr)
    console.setFormatter(logging.Formatter("%(message)s"))
    log.addHandler(console)
    log.propagate = False


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return _sweep(args)
    except SweepError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished episodes are saved; re-run the same command to resume", file=sys.stderr)
        return 130


def _sweep(args: argparse.Namespace) -> int:
    for flag in ("workers", "batch_size"):
        if getattr(args, flag) < 1:
            raise SweepError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    sweep = load_sweep(args.sweep)
    out = args.out or Path("runs") / "sweeps" / sweep.name
    _setup_logging()
    planned = plan_runs(sweep, out)
    with contextlib.ExitStack() as locks:
        claim_folders(planned, locks)
        return _play(args, sweep, planned, out)


def _play(args: argparse.Namespace, sweep: SweepFile, planned: list[PlannedRun], out: Path) -> int:
    pending = sum(len(p.job.pending()) for p in planned)
    total = sum(len(p.job.specs) for p in planned)
    print(f"sweep {sweep.name}: {len(planned)} runs, {pending} episodes to play ({total - pending} of {total} "
          f"already done) with {args.executor} executor, {args.workers} worker(s), batch size {args.batch_size}",
          file=sys.stderr)
    for run in planned:
        run.job.episode_log = _episode_log(run.job)
    from policies import PolicyOptionError
    from policies.checkpoints import CheckpointError
    from simpler_scale.evaluation.executors import ExecutorError, execute_jobs

    try:
        execute_jobs([p.job for p in planned], executor=args.executor, workers=args.workers,
                     batch_size=args.batch_size, ray_address=args.ray_address, progress=not args.no_progress,
                     description=f"sweep {sweep.name}")
    except (CheckpointError, PolicyOptionError) as error:
        raise SweepError(str(error)) from None
    except ExecutorError as error:
        print(f"error: {error}; finished episodes are saved, re-run the sweep to resume", file=sys.stderr)
        return 1
    print(write_outputs(planned, out))
    log.info("sweep results: %s (%s, %s, %s)", out, TABLE_MARKDOWN, DELTAS_MARKDOWN, TABLE_PNG)
    return 0


if __name__ == "__main__":
    sys.exit(main())
