"""Cost of the per-step table (``steps.parquet``) per control step, side by side with the step it stores.

Each timed episode runs ``--steps`` baseline control steps on the carrot task (the untrained tiny SpatialVLA's
``act`` + the env's physics and render; ``--no-policy`` uses random actions, a cheaper step and so a larger share),
collecting one ``StepRecord`` per step with a 12-token SpatialVLA-sized ``StepTrace`` (``--model-every K``: a call
every K-th step, the others trace-less as a chunking policy's), then writes the episode's part through
``StepsStore.write`` (table build, Parquet, fsync, rename, folder fsync) as the driver does. Printed: the store's time
per step (the write amortised over the episode's steps, plus the collection) as a share of the mean baseline step.

    python -m simpler_scale.bench steps [--steps 60] [--episodes 3] [--model-every 1] [--no-policy]
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time

import numpy as np

from simpler_scale.bench.bench_recording import env_stepper, step_trace
from simpler_scale.core.traces import StepRecord
from simpler_scale.evaluation.exits import ArgumentParser, run_command
from simpler_scale.results.steps import StepsStore

GOAL_SHARE = 0.02
INFO = {"success": False, "src_on_target": False, "is_src_obj_grasped": False, "consecutive_grasp": False,
        "grasping": False, "elapsed_steps": 0}


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(prog="python -m simpler_scale.bench steps", description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=60, help="steps per episode (default 60, the Bridge limit)")
    parser.add_argument("--episodes", type=int, default=3, help="timed episodes after one warm-up (default 3)")
    parser.add_argument("--model-every", type=int, default=1, help="a model call every K steps (default 1)")
    parser.add_argument("--no-policy", action="store_true", help="random actions instead of the tiny SpatialVLA")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    step, close = env_stepper(with_policy=not args.no_policy)
    baseline, collect, write = [], [], []
    try:
        with tempfile.TemporaryDirectory(prefix="bench-steps-") as folder:
            store = StepsStore(folder, done=[])
            for episode in range(args.episodes + 1):  # episode 0 warms up the policy, the env and pyarrow
                records, step_times, collect_times = [], [], []
                for index in range(args.steps):
                    started = time.perf_counter()
                    step()
                    step_times.append(time.perf_counter() - started)
                    trace = step_trace(rng) if index % max(1, args.model_every) == 0 else None
                    started = time.perf_counter()
                    records.append(StepRecord(index, trace, rng.normal(size=7), dict(INFO, elapsed_steps=index + 1)))
                    collect_times.append(time.perf_counter() - started)
                keys = {"policy": "bench", "checkpoint": "tiny", "method": "scale", "task": "carrot",
                        "episode_id": episode, "seed": 0}
                started = time.perf_counter()
                store.write(keys, records)
                written = time.perf_counter() - started
                if episode:
                    baseline += step_times
                    collect += collect_times
                    write.append(written / args.steps)
    finally:
        close()

    ms = 1e3
    mean_step = statistics.mean(baseline)
    per_step = statistics.mean(collect) + statistics.mean(write)
    source = "random actions" if args.no_policy else "tiny SpatialVLA act"
    print(f"Per-step table cost: {args.episodes} episodes × {args.steps} steps, a model call every "
          f"{args.model_every} step(s); baseline step: carrot task, {source} + physics + render")
    print(f"{'':<48}{'ms/step':>9}{'share of step':>15}")
    print(f"{'baseline control step (mean)':<48}{mean_step * ms:>9.2f}")
    print(f"{'collect the StepRecord':<48}{statistics.mean(collect) * ms:>9.3f}"
          f"{statistics.mean(collect) / mean_step:>15.2%}")
    print(f"{'write the episode part (amortised per step)':<48}{statistics.mean(write) * ms:>9.3f}"
          f"{statistics.mean(write) / mean_step:>15.2%}")
    print(f"{'both':<48}{per_step * ms:>9.3f}{per_step / mean_step:>15.2%}")
    print(f"(share = time / mean baseline step; goal <= {GOAL_SHARE:.0%})")


if __name__ == "__main__":
    sys.exit(run_command(main))
