"""Episodes per minute of the tiny SpatialVLA: the local executor, Ray with 1 worker and Ray with 2 workers.

The three play the same episodes (carrot, greedy) into fresh run folders, one after the other in one process, on one
local Ray cluster. Reported per executor: the steady rate (episodes after each worker's first one, over the time
after it: model load, env creation and Ray start-up excluded) and the end-to-end rate (all episodes over the whole
wall time). Then Ray's overhead, 1 − rate(ray 1) / rate(local), and the scaling efficiency
rate(ray 2) / (2 · rate(ray 1)), both from the steady rates. Goals: overhead ≤ 10 %, efficiency ≥ 0.8 on 2 cores.
The load average is printed with the numbers: neighbours on the same cores lower the 2-worker rate first.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import torch

from simpler_scale.evaluation.config import config_hash, resolve
from simpler_scale.evaluation.executors.local import run_in_process
from simpler_scale.evaluation.executors.queue import Progress, RunJob, plan_work
from simpler_scale.evaluation.exits import ArgumentParser, UsageError
from simpler_scale.evaluation.plan import EpisodeSpec

OVERHEAD_GOAL, EFFICIENCY_GOAL = 0.10, 0.8


class TimedProgress(Progress):
    """Progress that also keeps the time of every finished episode."""

    def __init__(self, total: int):
        super().__init__(total, enabled=False, description="bench")
        self.times: list[float] = []

    def update(self, row: dict) -> None:
        super().update(row)
        self.times.append(time.monotonic())


def measure(executor: str, workers: int, episodes: int, folder: Path) -> dict[str, float]:
    config = {**resolve("spatialvla"), "checkpoint": "tiny", "method": "greedy"}
    job = RunJob(config, config_hash(config, "greedy", "tiny"), folder,
                 [EpisodeSpec("carrot", i % 24, i // 24) for i in range(episodes)])
    items = plan_work([job], batch_size=1)
    progress = TimedProgress(len(items))
    started = time.monotonic()
    if executor == "local":
        run_in_process([job], items, batch_size=1, progress=progress)
    else:
        from simpler_scale.evaluation.executors.ray import RayExecutor  # deferred: imports Ray

        RayExecutor(workers=workers, batch_size=1).run([job], items, progress)
    times = progress.times
    warm = workers  # each worker's first episode carries its start-up
    return {"steady": 60 * (len(times) - warm) / (times[-1] - times[warm - 1]),
            "end_to_end": 60 * len(times) / (times[-1] - started)}


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="python -m simpler_scale.bench scale_out", description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=6, help="episodes per executor (default 6; ≥ 3)")
    args = parser.parse_args(argv)
    if args.episodes < 3:
        raise UsageError("--episodes must be >= 3 (2 workers each need a warm-up episode and one measured)")
    import ray  # deferred: Ray is heavy and only this bench needs it at the start

    torch.set_num_threads(1)  # as each Ray worker (num_cpus=1): the local executor gets one core too
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    rates = {}
    try:
        with tempfile.TemporaryDirectory(prefix="bench_scale_out_") as tmp:
            for name, executor, workers in (("local", "local", 1), ("ray 1 worker", "ray", 1),
                                            ("ray 2 workers", "ray", 2)):
                load_before = os.getloadavg()[0]
                rates[name] = measure(executor, workers, args.episodes, Path(tmp) / name.replace(" ", "_"))
                rates[name]["load"] = (load_before + os.getloadavg()[0]) / 2
    finally:
        ray.shutdown()
    print(f"tiny SpatialVLA, carrot, greedy, {args.episodes} episodes each, {os.cpu_count()} CPU cores")
    print(f"{'executor':<15} {'steady ep/min':>14} {'end-to-end ep/min':>18} {'load avg':>9}")
    for name, rate in rates.items():
        print(f"{name:<15} {rate['steady']:>14.2f} {rate['end_to_end']:>18.2f} {rate['load']:>9.2f}")
    overhead = 1 - rates["ray 1 worker"]["steady"] / rates["local"]["steady"]
    efficiency = rates["ray 2 workers"]["steady"] / (2 * rates["ray 1 worker"]["steady"])
    print(f"Ray overhead (1 worker vs local): {overhead:+.1%} (goal ≤ {OVERHEAD_GOAL:.0%}: "
          f"{'met' if overhead <= OVERHEAD_GOAL else 'NOT met'})")
    print(f"scaling efficiency rate(2) / (2·rate(1)): {efficiency:.2f} (goal ≥ {EFFICIENCY_GOAL}: "
          f"{'met' if efficiency >= EFFICIENCY_GOAL else 'NOT met'})")
    print("load average over 1, 5, 15 min (uptime): " + ", ".join(f"{v:.2f}" for v in os.getloadavg()))
    return 0
