"""Train a SpatialVLA by imitation: ``python -m simpler_scale.train --data DIR [DIR …] --out CKPT [--steps 3000] [--tasks all]
[--init CKPT] [--size small] [--batch-size 16] [--lr 1e-3] [--no-op-weight 1] [--label-kernel 0] [--shift 0]
[--scene-weight 0] [--action-rows 0] [--seed 0]``.

Behaviour cloning of the SpatialVLA architecture on ``simpler_scale.demos`` folders, on the CPU
(``simpler_scale.imitation.training``). CKPT becomes a checkpoint folder in the official layout (``--policy
spatialvla --checkpoint CKPT``), with ``train_log.jsonl`` and a resumable ``train_state/``: rerun the same command
to continue an interrupted run, or with a larger ``--steps`` to train further. Exit code 2 with one line for a bad
flag or setting (``error: ...``); 130 on Ctrl-C, 143 on SIGTERM (the last saved state stays); the other codes as
every command's (``simpler_scale.evaluation.exits``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tqdm import tqdm

from envs.tasks import parse_tasks
from policies.spatialvla.loading import shipped_folder
from simpler_scale.evaluation.exits import EXIT_DONE, ArgumentParser, UsageError, run_command
from simpler_scale.imitation.training import MODEL_SIZES, STATE, TrainSettings, train
from simpler_scale.results.folder import prepare_folder

KEPT = "rerun the command to resume from the last saved state"
"""What an interrupted or failed ``train`` keeps (``run_command``'s ``what_stays``)."""


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: _train(argv), KEPT)


def _train(argv: list[str] | None) -> int:
    parser = ArgumentParser(prog="python -m simpler_scale.train", description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, nargs="+", required=True,
                        help="demonstration folders (python -m simpler_scale.demos), trained on as one set")
    parser.add_argument("--out", type=Path, required=True, help="the checkpoint folder (created, or resumed)")
    parser.add_argument("--steps", type=int, default=3000, help="optimizer steps in all (default 3000)")
    parser.add_argument("--tasks", default="all", help="the dataset's tasks to train on (default all)")
    parser.add_argument("--init", default=None,
                        help="a checkpoint folder, or a shipped checkpoint's name (imitation-carrot), "
                             "to fine-tune (keeps its tokenisation)")
    parser.add_argument("--size", choices=sorted(MODEL_SIZES), default="small",
                        help="the model size of a new model (default small; ignored with --init)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (AdamW, warm-up then cosine)")
    parser.add_argument("--no-op-weight", type=float, default=1.0,
                        help="loss weight of the expert's no-op frames (waits, holds; default 1: plain cross-entropy)")
    parser.add_argument("--label-kernel", type=float, default=0.0,
                        help="σ of soft targets over nearby translation / rotation bins, in normalised units "
                             "(default 0: one-hot)")
    parser.add_argument("--shift", type=int, default=0,
                        help="random image shift of up to this many pixels per sample (default 0: none)")
    parser.add_argument("--scene-weight", type=float, default=0.0,
                        help="weight of the auxiliary target of the end effector's and objects' positions "
                             "(default 0: none)")
    parser.add_argument("--action-rows", type=float, default=0.0,
                        help="length scale, in normalised units, of the action tokens' initial rows made smooth in "
                             "action space (default 0: random rows; ignored with --init)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial weights and the batches")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--no-progress", action="store_true", help="log lines only, no progress bar")
    args = parser.parse_args(argv)
    for name, minimum in (("steps", 1), ("batch_size", 1), ("seed", 0), ("shift", 0), ("label_kernel", 0),
                          ("scene_weight", 0), ("action_rows", 0)):
        if getattr(args, name) < minimum:
            raise UsageError(f"--{name.replace('_', '-')} must be >= {minimum}, got {getattr(args, name)}")
    if not args.lr > 0:
        raise UsageError(f"--lr must be > 0, got {args.lr}")
    if not 0 < args.no_op_weight <= 1:
        raise UsageError(f"--no-op-weight must be in (0, 1], got {args.no_op_weight}")
    folders = [folder.resolve() for folder in args.data]
    if len(set(folders)) < len(folders):
        raise UsageError(f"--data names a folder twice: {' '.join(map(str, args.data))}")
    init = str((shipped_folder(args.init) or Path(args.init)).resolve()) if args.init else None
    if args.threads:
        torch.set_num_threads(args.threads)
    tasks = None if args.tasks == "all" else tuple(parse_tasks(args.tasks))  # a bad list: a TaskSelectionError
    settings = TrainSettings(tuple(map(str, folders)), tasks, args.steps, args.batch_size, args.lr, seed=args.seed,
                             init=init, no_op_weight=args.no_op_weight, size=MODEL_SIZES[args.size],
                             label_kernel=args.label_kernel, shift=args.shift, scene_weight=args.scene_weight,
                             action_rows=args.action_rows)
    out = prepare_folder(args.out)
    resumed = (out / STATE / "state.json").exists()
    with tqdm(total=args.steps, unit="step", disable=args.no_progress, file=sys.stderr) as bar:
        def progress(record: dict) -> None:
            bar.n = record["step"]
            bar.set_postfix(loss=record["loss"], acc=record["token_accuracy"])
            if args.no_progress:
                print(f"step {record['step']}: loss {record['loss']:.4f}, token accuracy "
                      f"{record['token_accuracy']:.3f}", file=sys.stderr)

        if resumed:
            print(f"resuming the training in {out}", file=sys.stderr)
        train(out, settings, progress)
    print(f"wrote {out} (--policy spatialvla --checkpoint {out})", file=sys.stderr)
    return EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
