"""`kind = "pick_and_place"` (the default): the semi-ellipse of section 5.1, Figs 5-6.

A thin wrapper: the path itself is `hil.robot.trajectory.PickAndPlace` (which other code
builds directly); this gives it the trajectory API so that it is found and configured like
every other kind. Its options stay written directly in [trajectory] (accel_g, cycles, z_m,
...), as configs did before there were other kinds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.robot.paths.api import PathError, Trajectory
from hil.robot.trajectory import PickAndPlace, Reference, TrajectoryError

__all__ = ["PickAndPlaceOptions", "PickAndPlacePath"]


@dataclass(frozen=True)
class PickAndPlaceOptions:
    """The semi-ellipse pick-and-place of section 5.1 (hil.robot.trajectory.PickAndPlace)."""

    accel_g: float = field(default=2.5, metadata={"range": (0.1, 20.0), "help": "peak acceleration [G]"})
    length_m: float = field(default=0.20, metadata={"range": (1e-3, 1.0), "help": "pick to place [m]"})
    height_m: float = field(default=0.05, metadata={"range": (0.0, 0.5), "help": "semi-ellipse height [m]"})
    z_m: float = field(default=-0.40, metadata={"range": (-1.5, 0.0), "help": "pick/place height [m]"})
    center_xy: tuple[float, float] = field(default=(0.0, 0.0), metadata={"range": (-1.0, 1.0)})
    dwell_s: float = field(default=0.10, metadata={"range": (0.0, 60.0), "help": "rest at each end [s]"})
    cycles: int = field(default=2, metadata={"range": (1, 10000), "help": "go-and-return cycles"})


class PickAndPlacePath(Trajectory):
    """Section 5.1's pick-and-place, scaled to a peak acceleration in G."""

    name = "pick_and_place"
    Options = PickAndPlaceOptions

    def setup(self) -> None:
        o = self.options
        try:
            self.path = PickAndPlace(
                self.params,
                o.accel_g,
                length_m=o.length_m,
                height_m=o.height_m,
                z_m=o.z_m,
                center_xy=o.center_xy,
                dwell_s=o.dwell_s,
                cycles=o.cycles,
            )
        except TrajectoryError as exc:
            raise PathError(str(exc)) from None
        self.duration_s = self.path.duration_s

    def tabulate(self, dt: float) -> Reference:
        return self.path.tabulate(dt)
