"""``python -m simpler_scale.run``: evaluate a policy with a decoding method on the SIMPLER-WidowX Bridge tasks.

Example:
    python -m simpler_scale.run --policy spatialvla --checkpoint tiny --method scale --tasks carrot --episodes 0:2 --record

Re-running a command with the same ``--out`` resumes it: finished episodes are skipped. Exit codes: 0 done,
2 a usage or configuration error (the message lists the valid choices), 130 interrupted (finished episodes are kept).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import yaml

from simpler_scale.config import (
    ConfigError,
    available_policies,
    build_run_method,
    config_hash,
    resolve,
    resolve_checkpoint_alias,
)
from simpler_scale.methods import MethodError, method_names
from simpler_scale.recording import DEFAULT_VIEWER_URL

log = logging.getLogger("simpler_scale")


class UsageError(Exception):
    """A mistake in the command line or configuration: reported in one message, exit code 2."""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m simpler_scale.run", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, choices=available_policies())
    parser.add_argument("--method", default="greedy", help=f"decoding method: {', '.join(method_names())}")
    parser.add_argument("--checkpoint", help="local folder, Hugging Face Hub id, an alias from the policy's YAML, "
                                             "or 'tiny' (untrained tiny model); default: the policy's official one")
    parser.add_argument("--tasks", help="comma-separated short names or env ids, or 'all' (default: all four)")
    parser.add_argument("--episodes", help="a range '0:24', a list '5,19', or 'all' (default 0:24)")
    parser.add_argument("--seeds", help="comma-separated integers (default 0)")
    parser.add_argument("--out", type=Path, help="run folder (default runs/<policy>_<checkpoint>_<method>)")
    parser.add_argument("--record", action="store_true", default=None, help="write one Rerun .rrd per episode")
    parser.add_argument("--rerun-connect", nargs="?", const=DEFAULT_VIEWER_URL, metavar="ADDRESS",
                        help=f"also stream live to a running Rerun viewer (default {DEFAULT_VIEWER_URL})")
    parser.add_argument("--config", type=Path, help="a YAML file overriding the policy's config")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, e.g. --set scale.T0=0.5 (repeatable)")
    parser.add_argument("--device", help="cpu or cuda (default from config: cpu)")
    parser.add_argument("--dtype", choices=["float32", "bfloat16", "float16"], help="model dtype")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    return parser.parse_args(argv)


def _parse_int_list(text: str, what: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise UsageError(f"--{what} takes comma-separated integers, got {text!r}") from None
    if not values:
        raise UsageError(f"--{what} is empty")
    return values


def build_config(args: argparse.Namespace) -> dict:
    overrides = list(args.set)
    for key in ("device", "dtype"):
        if getattr(args, key) is not None:
            overrides.append(f"{key}={getattr(args, key)}")
    config = resolve(args.policy, args.config, overrides)
    if args.tasks is not None:
        config["tasks"] = args.tasks
    if args.episodes is not None:
        config["episodes"] = args.episodes
    if args.seeds is not None:
        config["seeds"] = _parse_int_list(args.seeds, "seeds")
    if args.record is not None:
        config["record"] = True
    config["checkpoint"] = resolve_checkpoint_alias(config, args.checkpoint)
    if config["checkpoint"] is None:
        raise UsageError(f"policy {args.policy!r} has no official checkpoint to default to; pass --checkpoint with a "
                         f"local folder or hub id, or --checkpoint tiny for the untrained tiny model")
    config["method"] = args.method
    device = str(config["device"])
    if device != "cpu" and device != "cuda" and not device.startswith("cuda:"):
        raise UsageError(f"device {device!r} is not one of cpu, cuda, cuda:N")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UsageError(f"--device {device}: CUDA is not available on this machine; use --device cpu")
    return config


def select_tasks(spec: str | list[str]):
    from envs import TASKS, get_task

    names = spec.split(",") if isinstance(spec, str) else list(spec)
    if names == ["all"]:
        return list(TASKS.values())
    tasks = [get_task(name.strip()) for name in names if name.strip()]
    if not tasks:
        raise ValueError(f"--tasks names no task; use short names or env ids ({', '.join(TASKS)}) or 'all'")
    return tasks


def default_out(config: dict) -> Path:
    checkpoint = Path(str(config["checkpoint"])).name or "checkpoint"
    return Path("runs") / f"{config['policy']}_{checkpoint}_{config['method']}"


def prepare_run_dir(out: Path, config: dict, digest: str) -> None:
    """Creates the run folder, or checks that an existing one holds the same configuration (resume)."""
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "config.yaml"
    if saved.exists():
        previous = yaml.safe_load(saved.read_text()) or {}
        if previous.get("config_hash") != digest:
            raise UsageError(f"{out} holds a run with another configuration (hash {previous.get('config_hash')} vs "
                             f"{digest}); choose another --out to start a new run")
    tmp = saved.with_suffix(".tmp")
    tmp.write_text(yaml.safe_dump({**config, "config_hash": digest}, sort_keys=False))
    tmp.replace(saved)


def _setup_logging(out: Path) -> None:
    log.setLevel(logging.INFO)
    log.handlers.clear()
    console = logging.StreamHandler(sys.stderr)
    console.setFormatter(logging.Formatter("%(message)s"))
    file = logging.FileHandler(out / "run.log")
    file.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    log.addHandler(console)
    log.addHandler(file)
    log.propagate = False


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return _run(args)
    except (UsageError, ConfigError, MethodError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished episodes are saved; re-run the same command to resume", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    config = build_config(args)
    if config["policy"] == "scripted" and config["method"] != "greedy":
        raise UsageError("the scripted expert takes no decoding method: use --method greedy (the default)")
    method = build_run_method(config, config["method"])
    digest = config_hash(config, config["method"], config["checkpoint"])

    import envs  # the simulator stack loads only once the command line is known to be valid
    from simpler_scale.runner import plan_episodes

    try:
        tasks = select_tasks(config["tasks"])
        specs = plan_episodes(tasks, str(config["episodes"]), config["seeds"], envs.parse_episodes)
    except ValueError as error:  # UnknownTaskError included
        raise UsageError(str(error)) from None
    out = args.out or default_out(config)
    prepare_run_dir(out, config, digest)
    _setup_logging(out)
    return execute(config, method, digest, tasks, specs, out, args.rerun_connect, progress=not args.no_progress)


def execute(config: dict, method, digest: str, tasks: list, specs: list, out: Path, rerun_connect: str | None,
            progress: bool = True) -> int:
    import policies
    from envs.bridge import maniskill_assets
    from simpler_scale.checkpoints import CheckpointNotFoundError
    from simpler_scale.results import ResultsStore, summary_markdown
    from simpler_scale.runner import EpisodeWorker, RunIdentity, policy_settings, run_local

    assets = maniskill_assets()  # the folder ManiSkill is imported with, which every make_env of this run uses
    log.info("assets: %s (%s)", assets.path, assets.source)
    if config.get("executor", "local") == "ray":
        return execute_on_ray(config, digest, specs, out, rerun_connect, progress)
    try:
        worker = EpisodeWorker(policy_settings(config), config["env"], config.get("batch_size", 1))
    except (CheckpointNotFoundError, policies.PolicyOptionError) as error:
        raise UsageError(str(error)) from None
    identity = RunIdentity(policy=config["policy"], checkpoint=worker.policy.checkpoint, method=config["method"],
                           config_hash=digest, asset_source=assets.source)
    store = ResultsStore(out)
    from tqdm import tqdm

    with tqdm(total=len(specs), desc=f"{config['policy']} {config['method']}", unit="ep", disable=not progress,
              file=sys.stderr) as bar:
        try:
            run_local(specs, worker=worker, config=config, identity=identity, store=store,
                      record=bool(config["record"]), rerun_connect=rerun_connect, progress=bar)
        finally:
            worker.close()
    print(summary_markdown(store.write_tables()), file=sys.stdout)
    log.info("results: %s", out)
    return 0


def execute_on_ray(config: dict, digest: str, specs: list, out: Path, rerun_connect: str | None,
                   progress: bool = True) -> int:
    """``--executor ray``: the same run folder, its episodes played by ``--workers`` Ray actors."""
    import policies
    from simpler_scale.checkpoints import CheckpointNotFoundError
    from simpler_scale.executors import ExecutorError, RunJob, execute_jobs
    from simpler_scale.results import summary_markdown

    job = RunJob(config, digest, out, specs, rerun_connect)
    try:
        execute_jobs([job], executor="ray", workers=config.get("workers", 1), batch_size=config.get("batch_size", 1),
                     ray_address=config.get("ray_address"), progress=progress,
                     description=f"{config['policy']} {config['method']}")
    except (CheckpointNotFoundError, policies.PolicyOptionError) as error:
        raise UsageError(str(error)) from None
    except ExecutorError as error:
        log.error("error: %s", error)
        return 1
    finally:
        summary = job.store.write_tables()
    print(summary_markdown(summary), file=sys.stdout)
    log.info("results: %s", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
