"""``python -m simpler_scale.run``: evaluate a policy with a decoding method on the SIMPLER-WidowX Bridge tasks.

Example:
    python -m simpler_scale.run --policy spatialvla --checkpoint tiny --method scale --tasks carrot --episodes 0:2 --record

Re-running a command with the same ``--out`` resumes it: finished episodes are skipped. ``--from RUN_DIR`` (or
``--config RUN_DIR/config.yaml``) reruns a folder's own configuration. Exit codes: 0 done, 2 a usage or configuration
error (one line naming the setting, its value and what is allowed), 130 interrupted (Ctrl-C), 143 terminated
(SIGTERM); finished episodes are kept either way.
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import signal
import sys
from pathlib import Path

from simpler_scale.core.methods import MethodError, method_names
from simpler_scale.evaluation import run_folder
from simpler_scale.evaluation.config import (
    ConfigError,
    available_policies,
    build_run_method,
    config_hash,
    resolve,
    resolve_checkpoint_alias,
)
from simpler_scale.evaluation.recording import DEFAULT_VIEWER_URL
from simpler_scale.results.folder import FolderError, prepare_folder

log = logging.getLogger("simpler_scale")

CONSOLE_SCRIPT = "simpler-scale"
EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 2, 130, 143


class UsageError(Exception):
    """A mistake in the command line or configuration: reported in one message, exit code 2."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (what schedulers send), raised where Ctrl-C would be so both stop the run the same way."""


def _prog() -> str:
    return CONSOLE_SCRIPT if Path(sys.argv[0]).name == CONSOLE_SCRIPT else "python -m simpler_scale.run"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog=_prog(), description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=available_policies(), help="the backbone (required unless --config / "
                                                                        "--from names it)")
    parser.add_argument("--method", help=f"decoding method (default greedy): {', '.join(method_names())}")
    parser.add_argument("--checkpoint", help="local folder, Hugging Face Hub id, an alias from the policy's YAML, "
                                             "or 'tiny' (untrained tiny model); default: the policy's official one")
    parser.add_argument("--tasks", help="comma-separated short names or env ids, or 'all' (default: all four)")
    parser.add_argument("--episodes", help="a range '0:24', a list '5,19', or 'all' (default 0:24)")
    parser.add_argument("--seeds", help="comma-separated integers (default 0)")
    parser.add_argument("--out", type=Path, help="run folder (default runs/<policy>_<checkpoint>_<method>)")
    parser.add_argument("--record", action="store_true", default=None, help="write one Rerun .rrd per episode")
    parser.add_argument("--rerun-connect", nargs="?", const=DEFAULT_VIEWER_URL, metavar="ADDRESS",
                        help=f"also stream live to a running Rerun viewer (default {DEFAULT_VIEWER_URL})")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--config", type=Path, help="a YAML file overriding the policy's config (a run folder's own "
                                                    "config.yaml included)")
    source.add_argument("--from", dest="from_run", type=Path, metavar="RUN_DIR",
                        help="rerun the configuration of an earlier run folder (its config.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, e.g. --set scale.T0=0.5 (repeatable)")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default from config: cpu)")
    parser.add_argument("--dtype", help="model dtype: float32, bfloat16 or float16")
    parser.add_argument("--batch-size", help="episodes of one task played in lock-step (default 1)")
    parser.add_argument("--executor", help="local (default) or ray")
    parser.add_argument("--workers", help="policy replicas (default 1)")
    parser.add_argument("--ray-address", help="the Ray cluster to join (default: start a local one)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    return parser.parse_args(argv)


FLAG_KEYS = ("method", "checkpoint", "tasks", "episodes", "seeds", "device", "dtype", "batch_size", "executor",
             "workers", "ray_address")
"""Flags that set the config key of the same name (validated like any other source)."""


def _cuda_check(config: dict) -> None:
    needs = [f"device = {config['device']!r}"] if str(config["device"]).startswith("cuda") else []
    needs += [f"env.{key} = {value!r}" for key, value in config["env"].items() if value != "cpu"]
    if needs:
        import torch

        if not torch.cuda.is_available():
            raise UsageError(f"{needs[0]}: CUDA is not available on this machine; use cpu")
        index = str(config["device"]).partition(":")[2]
        if index and int(index) >= torch.cuda.device_count():
            raise UsageError(f"{needs[0]}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def build_config(args: argparse.Namespace) -> dict:
    """The validated configuration: defaults ← backbone ← --config/--from ← --set ← flags; checks need no env."""
    settings = {key: getattr(args, key) for key in FLAG_KEYS if getattr(args, key) is not None}
    if args.record is not None:
        settings["record"] = True
    config_file = args.from_run / run_folder.CONFIG_FILE if args.from_run is not None else args.config
    config = resolve(args.policy, config_file, list(args.set), settings)
    config["checkpoint"] = resolve_checkpoint_alias(config, None)
    if config["checkpoint"] is None:
        raise UsageError(f"policy {config['policy']!r} has no official checkpoint to default to; pass --checkpoint "
                         f"with a local folder or hub id, or --checkpoint tiny for the untrained tiny model")
    if config["policy"] == "scripted" and config["method"] != "greedy":
        raise UsageError("the scripted expert takes no decoding method: use --method greedy (the default)")
    _cuda_check(config)
    return config


def _check_viewer(address: str | None, record: bool) -> None:
    """Without --record a live viewer is the only sink: it must be listening now, not after the model loaded."""
    if address is None:
        return
    from simpler_scale.evaluation.recording import viewer_reachable, viewer_url

    try:
        url = viewer_url(address)
    except ValueError as error:
        raise UsageError(f"--rerun-connect: {error}") from None
    if not record and not viewer_reachable(url):
        raise UsageError(f"--rerun-connect: no Rerun viewer listens at {url}; start one (`rerun`, or "
                         f"`rerun --web-viewer` on a headless machine) or add --record to write .rrd files")


def default_out(config: dict) -> Path:
    checkpoint = Path(str(config["checkpoint"])).name or "checkpoint"
    return Path("runs") / f"{config['policy']}_{checkpoint}_{config['method']}"


def _setup_logging(out: Path) -> None:
    log.setLevel(logging.INFO)
    for handler in list(log.handlers):
        handler.close()
        log.removeHandler(handler)
    console = logging.StreamHandler(sys.stderr)
    console.setFormatter(logging.Formatter("%(message)s"))
    file = logging.FileHandler(out / "run.log")
    file.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    log.addHandler(console)
    log.addHandler(file)
    log.propagate = False


def _raise_terminated(signum, _frame) -> None:
    raise Terminated(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _run(args, argv if argv is not None else sys.argv[1:])
    except (UsageError, ConfigError, MethodError, FolderError, *_loading_errors()) as error:
        print(f"error: {' '.join(str(error).split())}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as interruption:
        terminated = isinstance(interruption, Terminated)
        print(f"{'terminated' if terminated else 'interrupted'}: finished episodes are saved; re-run the same "
              f"command to resume", file=sys.stderr)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)


def _loading_errors() -> tuple[type[Exception], ...]:
    """What loading a policy or the assets raises for a user's mistake (a bad checkpoint folder, an unknown policy
    option, an MS_ASSET_DIR without the assets)."""
    import policies
    from envs.assets import AssetsNotFoundError
    from policies.checkpoints import CheckpointError

    return CheckpointError, policies.PolicyOptionError, AssetsNotFoundError


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    config = build_config(args)
    build_run_method(config, config["method"])  # a method that cannot be built fails before any env or model
    digest = config_hash(config, config["method"], config["checkpoint"])
    _check_viewer(args.rerun_connect, bool(config["record"]))

    import envs
    from simpler_scale.evaluation.worker import plan_episodes
    from simpler_scale.results.episodes import ResultsStore

    tasks = [envs.get_task(name) for name in config["tasks"]]
    specs = plan_episodes(tasks, config["episodes"], config["seeds"], envs.parse_episodes)
    out = prepare_folder(args.out or default_out(config))
    with run_folder.RunLock(out):
        store = ResultsStore(out)
        done = store.done_keys()
        saved = run_folder.check_compatible(out, config, digest, len(done))
        _setup_logging(out)
        log.info("invocation: %s %s (pid %d)", _prog(), shlex.join(argv), os.getpid())
        plan = run_folder.covered_plan(saved, config, envs.parse_episodes, envs.get_task)
        return execute(config, digest, specs, out, args.rerun_connect, store, plan, progress=not args.no_progress)


def execute(config: dict, digest: str, specs: list, out: Path, rerun_connect: str | None, store, plan: dict,
            progress: bool = True) -> int:
    """Claims the folder and plays the episodes not yet done with the configured executor (this process, or
    ``--workers`` Ray actors each with its own policy replica; only this process writes); the tables are written
    even when interrupted. Locally the policy is loaded before the claim; Ray's actors load theirs after it (a folder
    whose policy then fails to load holds no episode, so the corrected command claims it anew)."""
    from envs.batched import EnvWorkerError
    from envs.bridge import maniskill_assets
    from simpler_scale.evaluation.executors import ExecutorError, RunJob, WorkerHolder, execute_jobs
    from simpler_scale.results.summary import summary_markdown, write_tables

    log.info("assets: %s", maniskill_assets().source)
    job = RunJob(config, digest, out, specs, rerun_connect)
    holder = None
    if config["executor"] == "local":  # a policy that fails to load leaves the folder unclaimed
        holder = WorkerHolder(config["batch_size"])
        holder.load(job)
    run_folder.claim(out, config, digest, plan)
    done = store.done_keys()
    try:
        execute_jobs([job], executor=config["executor"], workers=config["workers"], batch_size=config["batch_size"],
                     ray_address=config["ray_address"], progress=progress,
                     description=f"{config['policy']} {config['method']}", holder=holder)
    except (ExecutorError, EnvWorkerError) as error:  # finished episodes are kept; a re-run resumes
        log.error("error: %s", error)
        return 1
    except KeyboardInterrupt as interruption:
        cause = "SIGTERM" if isinstance(interruption, Terminated) else "Ctrl-C (SIGINT)"
        log.warning("interrupted by %s after %d new episode(s); %d of %d planned are done", cause,
                    len(store.done_keys()) - len(done), len(store.done_keys() & {s.key for s in specs}),
                    len(specs))
        raise
    finally:
        if holder is not None:
            holder.close()
        if store.path.exists():
            print(summary_markdown(write_tables(store)), file=sys.stdout)
            log.info("results: %s", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
