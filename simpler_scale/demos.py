"""Expert demonstrations for imitation learning: ``python -m simpler_scale.demos --out DIR [--tasks all]
[--episodes 80] [--noise 0.4] [--noise-share 0.3] [--image-size 112] [--seed 0] [--workers 2] [--driver CKPT
[--driver-steps 20]]``.

The scripted expert on held-out layouts with translation noise, its corrective labels recorded
(``simpler_scale.imitation.demos``; with ``--driver`` a checkpoint acts first and the expert labels where it leads);
Parquet shards + statistics in DIR (``simpler_scale.imitation.dataset``). Rerun the same command to resume: finished
shards are kept. Exit code 2 with one line ``error: ...`` for a bad flag or setting or a folder made with other
settings; 130 on Ctrl-C, 143 on SIGTERM (the shards written so far stay); the other codes as every command's
(``simpler_scale.evaluation.exits``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from tqdm import tqdm

from envs.tasks import parse_tasks
from policies.spatialvla.loading import shipped_folder
from simpler_scale.evaluation.exits import EXIT_DONE, ArgumentParser, UsageError, run_command
from simpler_scale.imitation.dataset import DatasetError
from simpler_scale.imitation.demos import DemoSettings, check_resumable, driver_policy, generate, pending
from simpler_scale.results.folder import prepare_folder

KEPT = "the shards written so far are kept; rerun the command to resume"
"""What an interrupted or failed ``demos`` keeps (``run_command``'s ``what_stays``)."""


def checked_driver(checkpoint: str | None, image_size: int) -> str | None:
    """The driver as the workers will load it (a shipped name or a folder resolved to its folder, so the settings
    name one checkpoint; a name wins over a same-named folder, as for ``--checkpoint``), after a load here: a bad
    checkpoint ends the command before any env starts."""
    if checkpoint is None:
        return None
    folder = shipped_folder(checkpoint) or Path(checkpoint)
    resolved = str(folder.resolve()) if folder.exists() else checkpoint
    processor = driver_policy(resolved).predictor.processor
    if processor.image_size != image_size:
        raise DatasetError(f"the driver {checkpoint} takes {processor.image_size} px images, the "
                           f"demonstrations store {image_size} px; pass --image-size {processor.image_size}")
    return resolved


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: _demos(argv), KEPT)


def _demos(argv: list[str] | None) -> int:
    parser = ArgumentParser(prog="python -m simpler_scale.demos", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="the dataset folder (created, or resumed)")
    parser.add_argument("--tasks", default="all", help="spoon,carrot,cube,eggplant or all (default)")
    parser.add_argument("--episodes", type=int, default=80, help="demonstrations per task (default 80)")
    parser.add_argument("--noise", type=float, default=0.4, help="translation noise σ / the expert's largest step")
    parser.add_argument("--noise-share", type=float, default=0.3, help="share of the steps with noise (default 0.3)")
    parser.add_argument("--image-size", type=int, default=112, help="stored image side, as the policy sees it")
    parser.add_argument("--seed", type=int, default=0, help="seed of the layouts and the noise (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="env processes (default 2)")
    parser.add_argument("--driver", default=None,
                        help="a SpatialVLA checkpoint that acts first in each demonstration, greedily, while the "
                             "expert labels its states (DAgger-style); default: the expert throughout")
    parser.add_argument("--driver-steps", type=int, default=20,
                        help="the driver acts for a drawn 0 … this many steps, before the first grasp (default 20)")
    parser.add_argument("--no-progress", action="store_true", help="log lines only, no progress bar")
    args = parser.parse_args(argv)
    for name, minimum in (("episodes", 1), ("image_size", 14), ("workers", 1), ("seed", 0), ("driver_steps", 0)):
        if getattr(args, name) < minimum:
            raise UsageError(f"--{name.replace('_', '-')} must be >= {minimum}, got {getattr(args, name)}")
    if args.noise < 0 or not 0 <= args.noise_share <= 1:
        raise UsageError(f"--noise must be >= 0 and --noise-share in [0, 1], got {args.noise}, {args.noise_share}")
    tasks = tuple(parse_tasks(args.tasks))  # an unknown or repeated task name: a TaskSelectionError
    settings = DemoSettings(tasks, args.episodes, args.noise, args.noise_share, args.image_size, args.seed,
                            driver=checked_driver(args.driver, args.image_size), driver_steps=args.driver_steps)
    out = prepare_folder(args.out)
    check_resumable(out, settings)
    todo = pending(out, settings)
    done = len(settings.shards()) - len(todo)
    print(f"{len(todo)} of {len(settings.shards())} shards to make in {out}"
          + (f" ({done} kept)" if done else ""), file=sys.stderr)
    kept = frames = 0
    with tqdm(total=len(todo), unit="shard", disable=args.no_progress, file=sys.stderr) as bar:
        for task, shard, shard_kept, shard_frames in generate(out, settings, args.workers):
            kept, frames = kept + shard_kept, frames + shard_frames
            bar.set_postfix(demos=kept, frames=frames)
            bar.update()
            if args.no_progress:
                print(f"{task} shard {shard}: {shard_kept} demos kept, {shard_frames} frames", file=sys.stderr)
    print(f"wrote {out}: {kept} demonstrations, {frames} frames made now", file=sys.stderr)
    return EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
