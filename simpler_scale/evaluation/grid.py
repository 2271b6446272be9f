"""A sweep's grid: the sweep file's schema (``configs/sweeps/*.yaml``) and its plan, one ``RunJob`` per
(policy, checkpoint, method), each configured exactly as the equivalent ``run`` command would be."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from simpler_scale.core.errors import UserError
from simpler_scale.evaluation.config import available_policies, build_config, read_yaml_mapping, validation_message
from simpler_scale.evaluation.executors.queue import RunJob


class SweepError(UserError, ValueError):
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


def load_sweep(path: Path) -> SweepFile:
    data = read_yaml_mapping(path, "sweep file", SweepError, "(name, tasks, episodes, seeds, set, runs)")
    try:
        return SweepFile.model_validate(data)
    except ValidationError as error:
        raise SweepError(f"sweep file {path}: {validation_message(error, SweepFile, as_setting=False)}") from None


@dataclass
class PlannedRun:
    """One run of the grid: its block (policy + checkpoint as written), method and ``RunJob``."""

    block: str
    method: str
    job: RunJob


def _run_settings(sweep: SweepFile, entry: SweepRun, method: str) -> dict[str, Any]:
    """The flags of the ``run`` command equivalent to one run of the grid (its ``--set``s are ``sweep.set``)."""
    settings = {"method": method, "tasks": sweep.tasks, "episodes": sweep.episodes, "seeds": sweep.seeds}
    return settings if entry.checkpoint is None else {**settings, "checkpoint": entry.checkpoint}


def plan_runs(sweep: SweepFile, out: Path) -> list[PlannedRun]:
    """Resolves every run of the grid exactly as ``run`` would: config, hash, episodes (nothing is written)."""
    planned = []
    for index, entry in enumerate(sweep.runs):
        block = f"{entry.policy} ({entry.checkpoint or 'default'})"
        for method in entry.methods:
            folder = out / run_folder_name(entry.policy, entry.checkpoint, method)
            try:
                config = build_config(entry.policy, overrides=list(sweep.set.items()),
                                      settings=_run_settings(sweep, entry, method))
                job = RunJob.from_config(config, folder)
            except ValueError as error:  # ConfigError, MethodError, a bad episode list
                message = " ".join(str(error).split())
                raise SweepError(f"runs.{index} ({entry.policy}, method {method}): {message}") from None
            planned.append(PlannedRun(block, method, job))
    return planned
