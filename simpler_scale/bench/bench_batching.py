"""Batched lock-step evaluation, B ∈ {1, 2, 4, 8} side by side in one run, as ratios against B = 1.

- policy: time per episode-step of one batched ``act_batch`` call for B episodes vs B calls of one episode (tiny
  SpatialVLA and π0-FAST, SCALE, the repetitions interleaved so machine load hits every variant alike);
- env: time per episode-step of ``envs.make_batched_env`` (B = 1 in process, and in one worker process for
  comparison; B > 1 in worker processes), zero actions;
- end to end: episode-steps per second of ``EpisodeWorker.play`` (tiny SpatialVLA, SCALE, carrot).

    python -m simpler_scale.bench batching [--batch-sizes 1,2,4,8] [--calls 8] [--env-steps 20] [--parts all]

Other processes share the CPU cores: the load average is printed with the numbers.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np
import torch

import policies
from envs.batched import ProcessEnvs, make_batched_env
from envs.tasks import get_task
from simpler_scale.core.types import Observation
from simpler_scale.evaluation.config import build_run_method, resolve
from simpler_scale.evaluation.exits import ArgumentParser
from simpler_scale.evaluation.plan import EpisodeSpec
from simpler_scale.evaluation.worker import EpisodeWorker, RunIdentity, policy_settings

TASK = "carrot"
PARTS = ("policy", "env", "e2e")


def _observations(count: int, rng: np.random.Generator) -> list[Observation]:
    return [Observation(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), "put carrot on plate", np.zeros(7), 1.0,
                        rng.normal(scale=0.1, size=8)) for _ in range(count)]


def _methods(config: dict, count: int) -> list:
    made = [build_run_method(config, "scale") for _ in range(count)]
    for seed, method in enumerate(made):
        method.reset(seed)
    return made


def bench_policy(name: str, sizes: list[int], calls: int) -> None:
    """ms per episode-step: one batched call of B vs B calls of one (``calls`` control steps each, interleaved)."""
    policy = policies.load(name, "tiny")
    config = resolve(name)
    observations = _observations(max(sizes), np.random.default_rng(0))
    steps = 4  # one π0-FAST chunk: the model runs at the first of every 4 steps
    batched: dict[int, list[float]] = {b: [] for b in sizes}
    separate: dict[int, list[float]] = {b: [] for b in sizes}
    for repetition in range(calls + 1):  # the first repetition warms up
        for b in sizes:
            methods = _methods(config, b)
            policy.reset(b)
            started = time.perf_counter()
            for _ in range(steps):
                policy.act_batch(observations[:b], methods)
            if repetition:
                batched[b].append((time.perf_counter() - started) / (steps * b))
            methods = _methods(config, b)
            started = time.perf_counter()
            for episode in range(b):
                policy.reset(1)
                for _ in range(steps):
                    policy.act_batch(observations[episode:episode + 1], methods[episode:episode + 1])
            if repetition:
                separate[b].append((time.perf_counter() - started) / (steps * b))
    base = statistics.median(batched[sizes[0]])
    print(f"\npolicy {name} (tiny, SCALE, {steps} control steps per episode, median of {calls}):")
    print(f"{'B':>3} {'batched ms/ep-step':>19} {'B calls ms/ep-step':>19} {'throughput vs B=1':>18} "
          f"{'batched vs B calls':>19}")
    for b in sizes:
        ms, alone = statistics.median(batched[b]), statistics.median(separate[b])
        print(f"{b:>3} {ms * 1e3:>19.2f} {alone * 1e3:>19.2f} {base / ms:>17.2f}x {alone / ms:>18.2f}x")


def bench_env(sizes: list[int], steps: int) -> None:
    variants = [("1 in process", 1, lambda: make_batched_env(TASK, 1)),
                ("1 in a worker process", 1, lambda: ProcessEnvs(get_task(TASK), 1))]
    variants += [(f"{b} worker processes", b, lambda b=b: make_batched_env(TASK, b)) for b in sizes if b > 1]
    results = []
    for label, b, make in variants:
        envs = make()
        try:
            envs.reset([(i, 0) for i in range(b)])
            envs.step(np.zeros((b, 7)))  # warm-up
            started = time.perf_counter()
            for _ in range(steps):
                envs.step(np.zeros((b, 7)))
            results.append((label, (time.perf_counter() - started) / (steps * b)))
        finally:
            envs.close()
    base = results[0][1]
    print(f"\nenv {TASK} ({steps} steps after a warm-up, zero actions):")
    print(f"{'slots':<24} {'ms/ep-step':>11} {'throughput vs 1 in process':>27}")
    for label, seconds in results:
        print(f"{label:<24} {seconds * 1e3:>11.1f} {base / seconds:>26.2f}x")


def bench_end_to_end(sizes: list[int]) -> None:
    config = {**resolve("spatialvla"), "checkpoint": "tiny", "method": "scale"}
    identity = RunIdentity("spatialvla", "tiny", "scale", "bench", "bench")
    rates = []
    for b in sizes:
        worker = EpisodeWorker(policy_settings(config), config["env"], batch_size=b)
        try:
            specs = [EpisodeSpec(TASK, i, 0) for i in range(b)]
            worker.play(specs[:1], config=config, identity=identity, run_dir=None, record=False)  # builds the envs
            started = time.perf_counter()
            results = worker.play(specs, config=config, identity=identity, run_dir=None, record=False)
            elapsed = time.perf_counter() - started
        finally:
            worker.close()
        rates.append((b, sum(r.row["steps"] for r in results) / elapsed))
    print(f"\nend to end (tiny SpatialVLA, SCALE, {TASK}, one batch of B full episodes):")
    print(f"{'B':>3} {'episode-steps/s':>16} {'vs B=1':>8}")
    for b, rate in rates:
        print(f"{b:>3} {rate:>16.2f} {rate / rates[0][1]:>7.2f}x")


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(prog="batching", description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", default="1,2,4,8", help="comma-separated, the first is the baseline")
    parser.add_argument("--calls", type=int, default=8, help="timed repetitions of the policy comparison")
    parser.add_argument("--env-steps", type=int, default=20)
    parser.add_argument("--parts", default="all", help=f"comma-separated: {', '.join(PARTS)}, or all")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    args = parser.parse_args(argv)
    sizes = [int(b) for b in args.batch_sizes.split(",")]
    parts = PARTS if args.parts == "all" else tuple(args.parts.split(","))
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"load average at start: {', '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    if "policy" in parts:
        for name in ("spatialvla", "pi0fast"):
            bench_policy(name, sizes, args.calls)
    if "env" in parts:
        bench_env(sizes, args.env_steps)
    if "e2e" in parts:
        bench_end_to_end(sizes)
    print(f"\nload average at end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
