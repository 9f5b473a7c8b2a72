"""The Delta in 3D: base triangle, rear arms, forearms and plate from a record row.

Geometry from `hil.robot.model` (`base_joint_positions`, `elbow_positions`, `plate_joint_positions`):
arm i at azimuth 0/120/240 deg, q_i below the horizontal (positive down), z up, base plane
z = 0, plate below. The plate centre is the record's `x` (FK of the measured q, computed by
the loop), so the drawing follows the measured pose without solving FK again here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dashboards import blueprint as bp
from hil.robot.model import DeltaParams, base_joint_positions, elbow_positions, plate_joint_positions

BASE_COLOR = (150, 150, 150)
ARM_COLOR = (240, 160, 40)
FOREARM_COLOR = (90, 160, 240)
PLATE_COLOR = (220, 220, 220)
DESIRED_COLOR = (80, 220, 120)
ACTUAL_COLOR = (240, 70, 70)


class DeltaDrawing:
    """Line strips of one pose; `params` gives the link lengths and radii."""

    def __init__(self, params: DeltaParams | None = None) -> None:
        self.params = params if params is not None else DeltaParams()
        self.base = base_joint_positions(self.params)

    def pose(self, q: np.ndarray, x: np.ndarray) -> dict[str, np.ndarray]:
        """{"arms": (3, 2, 3), "forearms": (3, 2, 3), "plate": (4, 3)} for joint q, plate x."""
        elbows = elbow_positions(self.params, q)
        plate = plate_joint_positions(self.params, x)
        return {
            "arms": np.stack([self.base, elbows], axis=1),
            "forearms": np.stack([elbows, plate], axis=1),
            "plate": np.vstack([plate, plate[:1]]),
        }

    def log_static(self, rec: Any) -> None:
        import rerun as rr

        rec.log(bp.ROBOT, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        tri = np.vstack([self.base, self.base[:1]])
        rec.log(bp.ROBOT_BASE, rr.LineStrips3D([tri], colors=[BASE_COLOR], radii=[0.004]), static=True)
        rec.log(bp.PATH_DESIRED, rr.Points3D.from_fields(colors=[DESIRED_COLOR], radii=[0.0015]), static=True)
        rec.log(bp.PATH_ACTUAL, rr.Points3D.from_fields(colors=[ACTUAL_COLOR], radii=[0.0015]), static=True)

    def log_pose(self, rec: Any, q: np.ndarray, x: np.ndarray) -> None:
        """Log one pose at the recording's current time (the caller sets it)."""
        import rerun as rr

        p = self.pose(q, x)
        rec.log(bp.ROBOT_ARMS, rr.LineStrips3D(p["arms"], colors=[ARM_COLOR], radii=[0.006]))
        rec.log(bp.ROBOT_FOREARMS, rr.LineStrips3D(p["forearms"], colors=[FOREARM_COLOR], radii=[0.003]))
        rec.log(bp.ROBOT_PLATE, rr.LineStrips3D([p["plate"]], colors=[PLATE_COLOR], radii=[0.004]))
