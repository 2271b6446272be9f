"""Benchmark of the four Bridge envs: make/reset time, steps/s with rendering and where a step's time goes; with
``--expert``, the scripted expert's final-step success over N episodes per task.

    python -m simpler_scale.bench bridge_envs [--tasks spoon,carrot] [--sim-backend cpu] [--render-backend cpu]
    python -m simpler_scale.bench bridge_envs --expert [--episodes 0:24|all] [--seed 0]

The step split times ManiSkill's internals on the live env: physics is ``scene.step`` (100 substeps at 500 Hz per
5 Hz control step), rendering is ``_get_obs_sensor_data`` (render + read-back + green screen); the rest is split
into control (the EE controller's IK in ``agent.set_action``), evaluation (success and grasp checks) and other
(ManiSkill's bookkeeping and our Observation conversion).
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections import defaultdict
from collections.abc import Iterator

import numpy as np

from envs import DEFAULT_EPISODES, TASKS, get_task, make_env, parse_episodes
from envs.bridge import BridgeEnv, maniskill_assets
from envs.rollout import run_episode
from policies.scripted import ScriptedExpert
from simpler_scale.evaluation.exits import ArgumentParser, run_command


@contextlib.contextmanager
def timed_internals(env: BridgeEnv, totals: dict[str, float]) -> Iterator[None]:
    """Accumulates wall time of the env's physics, rendering, control and evaluation calls into ``totals``."""
    inner = env.unwrapped
    owners = {"physics": (inner.scene, "step"), "render": (inner, "_get_obs_sensor_data"),
              "control": (inner.agent, "set_action"), "evaluate": (inner, "evaluate")}

    def timing(part: str, function):
        def wrapper(*args, **kwargs):
            started = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                totals[part] += time.perf_counter() - started
        return wrapper

    for part, (owner, attribute) in owners.items():
        setattr(owner, attribute, timing(part, getattr(owner, attribute)))
    try:
        yield
    finally:
        for owner, attribute in owners.values():
            delattr(owner, attribute)  # the instance attribute shadowed the method; removing it restores it


def time_task(env: BridgeEnv, resets: int = 3) -> dict[str, float]:
    """Mean reset time, and one scripted episode's steps/s and per-step split (ms)."""
    reset_times = []
    for episode_id in range(resets):
        started = time.perf_counter()
        env.reset(episode_id=episode_id, seed=0)
        reset_times.append(time.perf_counter() - started)
    expert = ScriptedExpert()
    observation = env.reset(episode_id=0, seed=0)
    totals: dict[str, float] = defaultdict(float)
    step_time = 0.0
    with timed_internals(env, totals):
        for _ in range(env.task.max_steps):
            action = expert.act(observation)
            started = time.perf_counter()
            observation, _ = env.step(action)
            step_time += time.perf_counter() - started
    steps = env.task.max_steps
    per_step = {part: 1000 * seconds / steps for part, seconds in totals.items()}
    per_step["step"] = 1000 * step_time / steps
    per_step["other"] = per_step["step"] - sum(per_step[p] for p in ("physics", "render", "control", "evaluate"))
    return {"reset_s": float(np.mean(reset_times)), "steps_per_s": steps / step_time, **per_step}


def run_timing(task_names: list[str], sim_backend: str, render_backend: str) -> None:
    started = time.perf_counter()
    asset_dir = maniskill_assets()
    print(f"import mani_skill: {time.perf_counter() - started:.1f} s   assets: {asset_dir.path} ({asset_dir.source})")
    print(f"backends: sim={sim_backend} render={render_backend}; times per control step in ms "
          "(the first make also starts the renderer)")
    header = (f"{'task':9} {'make s':>7} {'reset s':>8} {'steps/s':>8} {'step':>7} {'physics':>8} {'render':>7} "
              f"{'rest':>6} | {'control':>7} {'evaluate':>8} {'other':>6}")
    print(header)
    print("-" * len(header))
    for name in task_names:
        started = time.perf_counter()
        env = make_env(name, sim_backend=sim_backend, render_backend=render_backend)
        make_s = time.perf_counter() - started
        with env:
            t = time_task(env)
        rest = t["step"] - t["physics"] - t["render"]
        print(f"{name:9} {make_s:7.2f} {t['reset_s']:8.2f} {t['steps_per_s']:8.2f} {t['step']:7.1f} "
              f"{t['physics']:8.1f} {t['render']:7.1f} {rest:6.1f} | {t['control']:7.1f} {t['evaluate']:8.1f} "
              f"{t['other']:6.1f}")


def run_expert(task_names: list[str], episodes_text: str, seed: int, sim_backend: str, render_backend: str) -> None:
    print(f"scripted expert, episodes {episodes_text}, seed {seed}: success at the final step (SIMPLER's metric)")
    header = (f"{'task':9} {'episodes':>8} {'success %':>9} {'any-step %':>10} {'grasp %':>8} "
              f"{'5-grasp %':>9} {'first ok':>8} {'s/episode':>9}  failed ids")
    print(header)
    print("-" * len(header))
    rates = []
    for name in task_names:
        task = get_task(name)
        episode_ids = parse_episodes(episodes_text, task)
        expert = ScriptedExpert()
        outcomes = []
        with make_env(task, sim_backend=sim_backend, render_backend=render_backend) as env:
            for episode_id in episode_ids:
                expert.reset()
                outcomes.append(run_episode(env, expert.act, episode_id=episode_id, seed=seed))
        success = 100 * np.mean([o.success for o in outcomes])
        any_step = 100 * np.mean([o.first_success_step is not None for o in outcomes])
        grasp = 100 * np.mean([o.any_grasped for o in outcomes])
        long_grasp = 100 * np.mean([o.any_consecutive_grasp for o in outcomes])
        firsts = [o.first_success_step for o in outcomes if o.first_success_step is not None]
        first = f"{np.mean(firsts):8.1f}" if firsts else f"{'-':>8}"
        seconds = np.mean([o.sim_seconds for o in outcomes])
        failed = [e for e, o in zip(episode_ids, outcomes, strict=True) if not o.success]
        rates.append(success)
        print(f"{name:9} {len(outcomes):8d} {success:9.1f} {any_step:10.1f} {grasp:8.1f} {long_grasp:9.1f} {first} "
              f"{seconds:9.1f}  {failed or ''}")
    print(f"{'average':9} {'':8} {np.mean(rates):9.1f}   (unweighted mean over tasks; any-step % is not SIMPLER's "
          "metric)")


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(prog="python -m simpler_scale.bench bridge_envs", description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names (default: all four)")
    parser.add_argument("--expert", action="store_true", help="evaluate the scripted expert instead of timing")
    parser.add_argument("--episodes", default=DEFAULT_EPISODES, help="episode ids for --expert: 'start:stop', "
                        "'a,b,c' or 'all' (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sim-backend", default="cpu")
    parser.add_argument("--render-backend", default="cpu")
    args = parser.parse_args(argv)
    task_names = [get_task(name.strip()).name for name in args.tasks.split(",") if name.strip()]
    for name in task_names:  # a bad task or episode list is a TaskSelectionError: exit code 2 before any env
        parse_episodes(args.episodes, get_task(name))
    if args.expert:
        run_expert(task_names, args.episodes, args.seed, args.sim_backend, args.render_backend)
    else:
        run_timing(task_names, args.sim_backend, args.render_backend)


if __name__ == "__main__":
    sys.exit(run_command(main))
