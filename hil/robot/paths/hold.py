"""`kind = "hold"`: stand still at one pose for a while (a gravity or drift test, the rest
between two identification runs). The pose is a plate position, or joint angles."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.robot import model
from hil.robot.paths.api import PathError, Trajectory, reference_from_joints, time_grid
from hil.robot.trajectory import Reference

__all__ = ["Hold", "HoldOptions"]


@dataclass(frozen=True)
class HoldOptions:
    duration_s: float = field(default=2.0, metadata={"range": (0.0, 3600.0), "help": "time at the pose [s]"})
    xyz_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, -0.40), metadata={"range": (-2.0, 2.0), "help": "plate position to hold [m]"}
    )
    q_rad: tuple[float, float, float] | None = field(
        default=None, metadata={"range": (-math.pi, math.pi), "help": "or these joint angles instead [rad]"}
    )


class Hold(Trajectory):
    """The robot at rest at one pose for `duration_s`."""

    name = "hold"
    Options = HoldOptions

    def setup(self) -> None:
        o = self.options
        if o.q_rad is not None:
            self.q = np.array(o.q_rad, dtype=np.float64)
        else:
            try:
                self.q = model.ik(self.params, np.array(o.xyz_m, dtype=np.float64))
            except model.ModelError as exc:
                raise PathError(f"hold pose: {exc}") from None
        self.duration_s = float(o.duration_s)

    def tabulate(self, dt: float) -> Reference:
        t = time_grid(self.duration_s, dt)
        n = t.shape[0]
        zeros = np.zeros((n, 3))
        return reference_from_joints(self.params, t, np.tile(self.q, (n, 1)), zeros, zeros.copy(), dt)
