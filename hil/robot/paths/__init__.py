"""Trajectory kinds, one module each, behind one small API (`hil.robot.paths.api`), and the
checks every reference passes before anything moves (`hil.robot.paths.checks`).

`[trajectory] kind = "..."` names a built-in kind (pick_and_place, waypoints, multisine,
hold), an import path "package.module:Class", or an entry point of the group
`hil.trajectories`; see `api` for what a kind declares.
"""

from hil.robot.paths.api import (
    BUILTINS,
    DEFAULT_KIND,
    GROUP,
    PathError,
    Trajectory,
    available,
    make,
    reference_from_joints,
    reference_from_task,
    resolve,
    smooth_step,
    time_grid,
)

__all__ = [
    "BUILTINS",
    "DEFAULT_KIND",
    "GROUP",
    "PathError",
    "Trajectory",
    "available",
    "make",
    "reference_from_joints",
    "reference_from_task",
    "resolve",
    "smooth_step",
    "time_grid",
]
