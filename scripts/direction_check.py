"""Does a checkpoint trained by imitation read the scene? On demonstration frames where the expert moves more than 1 cm
in xy, how often the greedy first translation token of the model's chunk points within 45° of the expert's xy
direction, and their mean cosine ("stay" counts as cosine 0). A closed-loop success needs far more than chance
(25 %, cosine 0); docs/imitation/record.md reports it for training and held-out demonstrations:

    .venv/bin/python scripts/direction_check.py CKPT DATA --tasks carrot --demos 130:160
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from policies.spatialvla.loading import load
from simpler_scale.imitation.dataset import read_frames
from simpler_scale.imitation.training import decoded_values


def first_steps(policy, frames) -> np.ndarray:
    """(N, 3) un-normalised translation of each frame's greedy first action token."""
    model, processor = policy.model, policy.processor
    translation, values = decoded_values(processor)[0]  # each translation id's normalised xyz
    steps = []
    with torch.no_grad():
        for start in range(0, len(frames), 64):
            index = np.arange(start, min(start + 64, len(frames)))
            features = model.image_features(processor.pixels_of_resized(frames.images[index]), processor.intrinsic)
            prompts = [processor.prompt_ids(text) for text in frames.instructions[index]]
            placeholder = torch.full((len(index), processor.num_action_tokens), translation.start)
            logits = model.teacher_forced_logits(prompts, features, placeholder)[:, 0]  # given the prompt alone
            normalized = values[logits[:, translation.start:translation.stop].argmax(-1)].double().numpy()
            steps.append(processor.statistics.unnormalize(np.pad(normalized, ((0, 0), (0, 4))))[:, :3])
    return np.concatenate(steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("data", help="a demonstration folder (python -m simpler_scale.demos)")
    parser.add_argument("--tasks", default=None, help="comma-separated short names (default: all of DATA's)")
    parser.add_argument("--demos", default=None, help="a range START:STOP of demonstration indices (default: all)")
    parser.add_argument("--frames", type=int, default=400, help="at most this many frames, drawn seeded")
    args = parser.parse_args()
    frames = read_frames(args.data, args.tasks.split(",") if args.tasks else None)
    if args.demos:
        start, stop = (int(value) for value in args.demos.split(":"))
        frames = frames.select((frames.demos >= start) & (frames.demos < stop))
    moving = np.flatnonzero(np.linalg.norm(frames.actions[:, :2], axis=1) > 0.01)
    chosen = np.sort(np.random.default_rng(0).choice(moving, min(args.frames, len(moving)), replace=False))
    frames = frames.select(chosen)
    predicted, expert = first_steps(load(args.checkpoint), frames)[:, :2], frames.actions[:, :2]
    norms = np.linalg.norm(predicted, axis=1)
    cosine = np.where(norms < 2e-3, 0.0, (predicted * expert).sum(1) / np.maximum(norms, 1e-9)
                      / np.linalg.norm(expert, axis=1))
    print(f"{len(frames)} frames: within 45° {np.mean(cosine > np.cos(np.pi / 4)):.0%}, mean cosine "
          f"{cosine.mean():.2f}, stay {np.mean(norms < 2e-3):.0%}")


if __name__ == "__main__":
    main()
