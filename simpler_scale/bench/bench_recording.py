"""Cost of the Rerun recording per control step, side by side with the step it records, measured in the same run.

Each step runs the baseline step, then ``log_step`` on its 480×640 frame with a 12-token ``StepTrace`` and a
256-patch attention map (``--model-every K`` serves K − 1 of every K steps from an action queue: no trace, no
attention, as chunking policies do). The baseline is a real control step on the carrot task (the untrained tiny
SpatialVLA's ``act`` + the env's physics and render; ``--no-policy`` uses random actions), or with ``--no-env`` a
sleep of ``--step-ms`` (a step that leaves the CPU free, as a GPU-bound policy does) on synthetic frames.

Printed: the time the control loop spends inside the recorder (``log_step`` + open + finish, amortised per step), and
the CPU time of the recorder's worker thread (JPEG encoding + logging, which runs beside the loop), each as a share
of the mean baseline step. On a loaded machine both the step and the recording slow down; the shares stay comparable.

    python -m simpler_scale.bench recording [--steps 60] [--episodes 3] [--model-every 1] [--no-policy]
                                            [--no-env [--step-ms 50]]
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

import policies
from envs import get_task, make_env
from simpler_scale.core.traces import StepTrace, TokenTrace
from simpler_scale.evaluation.exits import ArgumentParser, run_command
from simpler_scale.evaluation.recording import (
    HEATMAP_JPEG_QUALITY,
    IMAGE_JPEG_QUALITY,
    EpisodeRecorder,
    attention_heatmap,
    jpeg,
)

FACTORS = ("translation", "rotation", "gripper")
GOAL_SHARE = 0.10


def env_stepper(with_policy: bool = True, seed: int = 0) -> tuple[Callable[[], np.ndarray], Callable[[], None]]:
    """A real control step on the carrot task: the untrained tiny SpatialVLA chooses the action (or, without a policy,
    a small random action) and the env executes and renders it. ``step() -> frame`` and ``close()``."""
    task = get_task("carrot")
    env = make_env(task)
    policy = policies.load("spatialvla", "tiny") if with_policy else None
    rng = np.random.default_rng(seed)
    state = {"observation": None, "steps": task.max_steps}

    def step() -> np.ndarray:
        if state["steps"] == task.max_steps:  # an episode ends at the task's step limit
            state["observation"], state["steps"] = env.reset(episode_id=0, seed=seed), 0
            if policy is not None:
                policy.reset()
        action = policy.act_batch([state["observation"]]).actions[0] if policy is not None \
            else np.r_[rng.normal(0.0, 0.01, 6), 1.0]
        state["observation"], _ = env.step(action)
        state["steps"] += 1
        return state["observation"].image

    return step, env.close


def sleep_stepper(step_ms: float, seed: int = 0) -> tuple[Callable[[], np.ndarray], Callable[[], None]]:
    """A step that sleeps ``step_ms`` and returns a synthetic frame (smooth gradients plus noise)."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:480, 0:640]
    base = np.stack([rows * 255 // 480, cols * 255 // 640, (rows + cols) * 255 // 1120], axis=-1)
    frames = [np.clip(base + rng.normal(0, 8, base.shape), 0, 255).astype(np.uint8) for _ in range(8)]
    count = iter(range(1 << 62))

    def step() -> np.ndarray:
        time.sleep(step_ms / 1e3)
        return frames[next(count) % len(frames)]

    return step, lambda: None


def step_trace(rng: np.random.Generator) -> StepTrace:
    """A SpatialVLA-sized decision: 4 actions × (translation, rotation, gripper), the first 3 positions sampled."""
    tokens = [TokenTrace(k, FACTORS[k % 3], int(rng.integers(1000)), float(rng.random()),
                         float(rng.random()) if k < 3 else None, k < 3, float(rng.random())) for k in range(12)]
    return StepTrace(gamma=float(rng.uniform(0.5, 2)), tokens=tokens, u=float(rng.random()),
                     ema=float(rng.random()), delta=float(rng.normal()))


def measure(step: Callable[[], np.ndarray], steps: int, episodes: int, model_every: int,
            folder: Path) -> dict[str, list[float]]:
    """Times the baseline step and every recorder call; episode 0 only warms Rerun up (~0.3 s once per process)."""
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {name: [] for name in ("baseline step", "log_step with trace + attention",
                                                           "log_step, queued action (no trace)", "open", "finish",
                                                           "worker CPU per step", "file MB")}
    for episode in range(episodes + 1):
        meta = {"policy": "bench", "checkpoint": "none", "method": "scale", "task": "carrot", "episode_id": episode,
                "seed": 0, "instruction": "put carrot on plate", "asset_source": "bench"}
        started = time.perf_counter()
        recorder = EpisodeRecorder(folder / f"episode_{episode}.rrd", meta=meta)
        opened = time.perf_counter() - started
        episode_times: dict[str, list[float]] = {name: [] for name in times}
        for index in range(steps):
            started = time.perf_counter()
            frame = step()
            episode_times["baseline step"].append(time.perf_counter() - started)
            model_call = index % model_every == 0
            trace = step_trace(rng) if model_call else None
            attention = rng.random(256).astype(np.float32) if model_call else None
            started = time.perf_counter()
            recorder.log_step(index, frame, rng.normal(size=7), trace, attention, {"success": False})
            name = "log_step with trace + attention" if model_call else "log_step, queued action (no trace)"
            episode_times[name].append(time.perf_counter() - started)
        started = time.perf_counter()
        path = recorder.finish({"success": False, "steps": steps})
        if episode:
            for name, values in episode_times.items():
                times[name] += values
            times["open"].append(opened)
            times["finish"].append(time.perf_counter() - started)
            times["worker CPU per step"].append(recorder.worker_cpu_seconds / steps)
            times["file MB"].append(path.stat().st_size / 1e6)
    return times


def encoding_times(frame: np.ndarray, repeats: int = 30) -> dict[str, float]:
    """The two JPEG encodings the worker does per model step, timed alone."""
    attention = np.random.default_rng(0).random(256).astype(np.float32)
    parts = {
        "JPEG camera image": lambda: jpeg(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), IMAGE_JPEG_QUALITY),
        "attention heatmap (map + JPEG)": lambda: jpeg(attention_heatmap(attention, *frame.shape[:2]),
                                                       HEATMAP_JPEG_QUALITY),
    }
    result = {}
    for name, work in parts.items():
        started = time.perf_counter()
        for _ in range(repeats):
            work()
        result[name] = (time.perf_counter() - started) / repeats
    return result


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(prog="python -m simpler_scale.bench recording", description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=60, help="steps per episode (default 60, the Bridge limit)")
    parser.add_argument("--episodes", type=int, default=3, help="timed episodes after one warm-up (default 3)")
    parser.add_argument("--model-every", type=int, default=1, help="a model call every K steps (default 1)")
    parser.add_argument("--no-policy", action="store_true", help="random actions instead of the tiny SpatialVLA")
    parser.add_argument("--no-env", action="store_true", help="a sleeping baseline step on synthetic frames")
    parser.add_argument("--step-ms", type=float, default=50.0, help="the sleeping step's length (default 50)")
    args = parser.parse_args(argv)

    step, close = sleep_stepper(args.step_ms) if args.no_env else env_stepper(with_policy=not args.no_policy)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-recording-") as folder:
            times = measure(step, args.steps, args.episodes, max(1, args.model_every), Path(folder))
        parts = encoding_times(step())
    finally:
        close()

    ms = 1e3
    baseline = statistics.mean(times["baseline step"])
    calls = [*times["log_step with trace + attention"], *times["log_step, queued action (no trace)"]]
    in_loop = (sum(calls) + sum(times["open"]) + sum(times["finish"])) / len(times["baseline step"])
    worker = statistics.mean(times["worker CPU per step"])
    if args.no_env:
        source = f"sleep {args.step_ms:.0f} ms, synthetic frames"
    else:
        source = f"carrot task, {'random actions' if args.no_policy else 'tiny SpatialVLA act'} + physics + render"
    print(f"Recording cost per step: {args.episodes} episodes × {args.steps} steps, a model call every "
          f"{args.model_every} step(s), 480×640 frames, {statistics.mean(times['file MB']):.1f} MB per episode; "
          f"baseline step: {source}")
    print(f"{'':<46}{'median ms':>10}{'mean ms':>10}")
    for name in ("baseline step", "log_step with trace + attention", "log_step, queued action (no trace)", "open",
                 "finish", "worker CPU per step"):
        if times[name]:
            print(f"{name:<46}{statistics.median(times[name]) * ms:>10.2f}{statistics.mean(times[name]) * ms:>10.2f}")
    for name, seconds in parts.items():
        print(f"{'  worker: ' + name:<46}{seconds * ms:>10.2f}")
    print()
    print(f"{'':<58}{'ms/step':>9}{'share of step':>15}")
    print(f"{'control loop inside the recorder (log_step + open + finish)':<58}{in_loop * ms:>9.2f}"
          f"{in_loop / baseline:>15.1%}")
    print(f"{'recorder worker CPU time (beside the loop)':<58}{worker * ms:>9.2f}{worker / baseline:>15.1%}")
    print(f"{'both, as if no core were free for the worker':<58}{(in_loop + worker) * ms:>9.2f}"
          f"{(in_loop + worker) / baseline:>15.1%}")
    print(f"(share = time / mean baseline step of {baseline * ms:.1f} ms; goal <= {GOAL_SHARE:.0%})")


if __name__ == "__main__":
    sys.exit(run_command(main))
