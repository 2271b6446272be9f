"""The plain data that crosses the boundary between envs, policies and the evaluation worker.

Both ``envs`` and ``policies`` import these; neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Observation:
    """What a policy sees at one control step.

    Frames (see ``envs/README.md``):
    - ``ee_pose``: end-effector position (m) and orientation quaternion (w, x, y, z) in the robot *base* frame, the
      frame the 7-D actions are expressed in.
    - ``state``: the 8-D Bridge proprioception the Bridge-trained policies expect: xyz (base frame), roll/pitch/yaw
      of the end effector expressed in the Bridge top-down frame, a zero pad, gripper opening.
    - ``gripper_opening``: 0 = fully closed, 1 = fully open.
    """

    image: np.ndarray  # (480, 640, 3) uint8 RGB from 3rd_view_camera
    instruction: str
    ee_pose: np.ndarray  # (7,)
    gripper_opening: float
    state: np.ndarray  # (8,)
    extras: dict = field(default_factory=dict)  # privileged data (e.g. object poses) for the scripted expert only


ACTION_COMPONENTS = ("x", "y", "z", "rx", "ry", "rz", "gripper")
"""Names of the 7 action components: Δx, Δy, Δz in metres, rotation as an axis-angle vector (rad), gripper
(+1 open, -1 close), all in the robot base frame as SIMPLER uses them."""
