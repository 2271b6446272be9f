"""What the GPU sim (ManiSkill's ``num_envs = B`` env) needs so that each sub-env is judged and started as alone.

- ManiSkill 3.0.1's Bridge ``_initialize_episode`` rotates the objects' bounding boxes into the world frame with
  sub-env 0's orientation only (``(R(q) @ s)[0]``, "not GPU parallelized"), and ``_evaluate`` judges every sub-env
  with that one vector: ``on_target`` recomputes the judgement per sub-env with each one's own box. The vector is
  ManiSkill's *signed* ``R·s`` (not an axis-aligned box), exactly what the CPU sim's one env computes for itself.
- Its reset settles 0.5 s and then 6 s more when the velocity norm of the *whole batch* exceeds a threshold, so a
  start state depends on the batch mates and on B. ``fixed_settle`` makes every GPU-sim reset settle 0.5 + 6 s,
  whatever the batch (see docs/evaluating.md, "On a GPU": GPU-sim rows are another benchmark anyway).

Pure torch: nothing here imports ManiSkill, so it is tested on CPU tensors.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

SHORT_SETTLE_S, LONG_SETTLE_S = 0.5, 6
"""ManiSkill's two settle calls after placing the objects (``_settle(0.5)``, then maybe ``_settle(6)``)."""
XY_MARGIN_M = 0.003
"""ManiSkill's slack on the target's half-diagonal in the xy test."""
MIN_CONTACT_FORCE_N = 0.05
"""ManiSkill's net source–target contact force for "completely on the target"."""


def quaternion_to_matrix(quaternions: torch.Tensor) -> torch.Tensor:
    """(…, 4) wxyz quaternions → (…, 3, 3) rotations, the formula ManiSkill's ``rotation_conversions`` uses."""
    r, i, j, k = torch.unbind(quaternions, -1)
    two_s = 2.0 / (quaternions * quaternions).sum(-1)
    matrix = torch.stack((
        1 - two_s * (j * j + k * k), two_s * (i * j - k * r), two_s * (i * k + j * r),
        two_s * (i * j + k * r), 1 - two_s * (i * i + k * k), two_s * (j * k - i * r),
        two_s * (i * k - j * r), two_s * (j * k + i * r), 1 - two_s * (i * i + j * j),
    ), -1)
    return matrix.reshape((*quaternions.shape[:-1], 3, 3))


def world_half_extents(size: torch.Tensor, quaternions: torch.Tensor) -> torch.Tensor:
    """Each sub-env's signed world-frame half box ``R(q_b)·s / 2``: (B, 3) from the model's box size (3,) or (B, 3)
    and the object's (B, 4) orientation right after the reset (ManiSkill's vector, per sub-env)."""
    size = size.float().expand(len(quaternions), 3)
    return (quaternion_to_matrix(quaternions) @ size[..., None])[..., 0] / 2


def on_target(source_p: torch.Tensor, target_p: torch.Tensor, source_half: torch.Tensor, target_half: torch.Tensor,
              *, z_tolerance: float, contact_forces: torch.Tensor | None = None) -> torch.Tensor:
    """ManiSkill's ``src_on_target`` (= ``success``) per sub-env, each with its own half boxes (all (B, 3)).
    ``contact_forces`` (B, 3): the source–target contact, for the tasks that need the source completely on it."""
    offset = source_p - target_p
    xy = torch.linalg.norm(offset[:, :2], dim=1) <= torch.linalg.norm(target_half[:, :2], dim=1) + XY_MARGIN_M
    z = (offset[:, 2] > 0) & (offset[:, 2] - target_half[:, 2] - source_half[:, 2] <= z_tolerance)
    result = xy & z
    if contact_forces is not None:
        result = result & (torch.linalg.norm(contact_forces, dim=1) > MIN_CONTACT_FORCE_N)
    return result


def fixed_settle(settle: Callable[[float], None]) -> Callable[[float], None]:
    """ManiSkill's ``_settle`` made batch-independent: the short settle runs the long one right after it, and the
    batch-decided long settle is dropped, so every sub-env settles 0.5 + 6 s whoever its batch mates are."""

    def settle_fixed(t: float = SHORT_SETTLE_S) -> None:
        if t == LONG_SETTLE_S:
            return
        settle(t)
        settle(LONG_SETTLE_S)

    return settle_fixed
