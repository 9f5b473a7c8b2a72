"""The trajectory API: what a trajectory kind declares and what it must return.

A trajectory kind is a class:

    @dataclass(frozen=True)
    class CircleOptions:
        radius_m: float = field(default=0.05, metadata={"range": (0.0, 0.3), "help": "radius [m]"})

    class Circle(Trajectory):
        name = "circle"
        Options = CircleOptions

        def tabulate(self, dt):
            t = time_grid(2.0, dt)                 # 2 s from t = 0, every dt
            x, xd, xdd = ...                      # N x 3, exact derivatives
            return reference_from_task(self.params, t, x, xd, xdd, dt)

found by `[trajectory] kind = "pkg.mod:Circle"` (its options in `[trajectory.circle]`, the
sub-table named after `name`), or by an entry point in the group `hil.trajectories`. The
built-in kinds (pick_and_place, waypoints, multisine, hold) are written against this same API
and found the same way (`BUILTINS`, `hil.plugins.resolve`).

The contract:
- the class is built from the robot's parameters (`hil.robot.model.DeltaParams` of [robot]) and
  an instance of its `Options` (a frozen dataclass whose fields carry "range", "choices" and
  "help" metadata: `hil.config` validates the sub-table against it with key paths); `setup`
  may refuse bad options with `PathError`;
- `tabulate(dt)` returns a `hil.robot.trajectory.Reference` sampled at t = k dt from t = 0:
  q_d, qd_d, qdd_d exact (no differencing in the loop: the controllers feed qdd_d forward) and
  the Cartesian x_d, xd_d, xdd_d that go with them (`reference_from_task` and
  `reference_from_joints` make one from either side through the model);
- it starts and ends at rest: the loop approaches its first pose, settles there, and holds its
  last pose after it;
- every reference is checked before anything moves (`hil.robot.paths.checks`): the workspace
  with the singularity margins, the joint range, the joint speed and the torque that the
  model's inverse dynamics (eq. 41) needs along it. A kind need not check these itself.
- An `Options` field typed `pathlib.Path` (a file the kind reads) that is relative is taken
  from the config file's folder (`hil.rig.rigconfig`).
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

import hil.plugins as plugins
from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.trajectory import Reference, TrajectoryError, sigma9

__all__ = [
    "BUILTINS",
    "DEFAULT_KIND",
    "GROUP",
    "PathError",
    "Trajectory",
    "available",
    "check_trajectory_class",
    "make",
    "path_fields",
    "reference_from_joints",
    "reference_from_task",
    "resolve",
    "smooth_step",
    "time_grid",
]

GROUP = "hil.trajectories"  # the entry-point group of a distribution's trajectory kinds
DEFAULT_KIND = "pick_and_place"
# The built-in kinds: name -> import path, found exactly as a user's plugin is.
BUILTINS: dict[str, str] = {
    "pick_and_place": "hil.robot.paths.pick_and_place:PickAndPlacePath",
    "waypoints": "hil.robot.paths.waypoints:Waypoints",
    "multisine": "hil.robot.paths.multisine:Multisine",
    "hold": "hil.robot.paths.hold:Hold",
}
_IDENT = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


class PathError(TrajectoryError):
    """A trajectory that cannot be built (bad options or file) or a kind that breaks the API."""


class Trajectory:
    """Base class of a trajectory kind (see the module docstring for the contract).

    Class attributes a kind declares: `name` (a lower-case identifier, also the name of its
    config sub-table) and `Options` (a frozen dataclass). An instance has `params`, `options`
    and, after `setup`, whatever the kind wants to expose (e.g. `duration_s`)."""

    name: ClassVar[str] = ""
    Options: ClassVar[type] = type(None)

    def __init__(self, params: DeltaParams, options: Any = None) -> None:
        check_trajectory_class(type(self))
        if options is None:
            try:
                options = self.Options()
            except TypeError as exc:  # a required option (e.g. a file)
                raise PathError(f"{self.name} needs its options ({self.Options.__name__}): {exc}") from None
        if not isinstance(options, self.Options):
            raise PathError(f"{self.name} needs {self.Options.__name__}, got {type(options).__name__}")
        if not isinstance(params, DeltaParams):
            raise PathError(f"{self.name} needs hil.robot.model.DeltaParams, got {type(params).__name__}")
        self.params = params
        self.options = options
        self.setup()

    def setup(self) -> None:
        """Check the options against the robot and precompute (PathError on a bad request)."""

    def tabulate(self, dt: float) -> Reference:
        """The whole reference sampled at t = k dt, k = 0..N-1 (see the module docstring)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.options!r})"


def check_trajectory_class(cls: Any) -> None:
    """PathError naming what a trajectory class gets wrong in its declaration."""
    where = f"{getattr(cls, '__module__', '?')}.{getattr(cls, '__qualname__', cls)!s}"
    if not isinstance(cls, type) or not issubclass(cls, Trajectory):
        raise PathError(f"{where} is not a subclass of hil.robot.paths.Trajectory")
    if not isinstance(cls.name, str) or not _IDENT.match(cls.name):
        raise PathError(f"{where}.name = {cls.name!r}: a lower-case identifier, e.g. 'spiral'")
    if not (dataclasses.is_dataclass(cls.Options) and isinstance(cls.Options, type)):
        raise PathError(f"{where}.Options must be a frozen dataclass")
    if not cls.Options.__dataclass_params__.frozen:  # type: ignore[attr-defined]
        raise PathError(f"{where}.Options ({cls.Options.__name__}) must be frozen")
    if cls.tabulate is Trajectory.tabulate:
        raise PathError(f"{where} must define tabulate(dt) -> hil.robot.trajectory.Reference")


def resolve(spec: str) -> tuple[type[Trajectory], plugins.PluginInfo]:
    """The trajectory class named by `spec` (a built-in name, 'pkg.mod:Class' or an entry point
    of the group `hil.trajectories`) and where it came from; PathError if none or a bad one."""
    try:
        cls, info = plugins.resolve(spec, GROUP, BUILTINS, "trajectory kind")
    except plugins.PluginError as exc:
        raise PathError(str(exc)) from None
    check_trajectory_class(cls)
    return cls, info


def available() -> list[plugins.PluginInfo]:
    """Every trajectory kind found: the built-ins, then the entry points."""
    return plugins.available(GROUP, BUILTINS)


def make(spec: str, params: DeltaParams, options: Any = None) -> Trajectory:
    """The trajectory of kind `spec` for this robot (options None: the kind's defaults)."""
    cls, _ = resolve(spec)
    return cls(params, options)


def path_fields(options_cls: type) -> tuple[str, ...]:
    """The fields of an Options dataclass typed pathlib.Path (or Path | None): files, which a
    config takes relative to its own folder."""
    import typing

    hints = typing.get_type_hints(options_cls)
    out = []
    for f in dataclasses.fields(options_cls):
        tp = hints.get(f.name)
        if tp is Path or Path in typing.get_args(tp):
            out.append(f.name)
    return tuple(out)


# ----------------------------------------------------------------------------- helpers
def check_dt(dt: object) -> float:
    if isinstance(dt, bool) or not (isinstance(dt, int | float) and math.isfinite(dt)):
        raise PathError(f"dt must be a finite number, got {dt!r}")
    if not 1e-6 <= dt <= 0.1:
        raise PathError(f"dt = {dt!r} s is outside [1e-6, 0.1] s")
    return float(dt)


def time_grid(duration_s: float, dt: float) -> np.ndarray:
    """t = k dt for k = 0..ceil(duration / dt): the last sample at the end or just after it
    (less than dt), where a path that ends at rest is already at rest."""
    dt = check_dt(dt)
    if not (math.isfinite(duration_s) and duration_s >= 0.0):
        raise PathError(f"duration {duration_s!r} s must be finite and >= 0")
    n = math.ceil(duration_s / dt - 1e-9) + 1
    return np.arange(n, dtype=np.float64) * dt


def smooth_step(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 9th-degree rest-to-rest law sigma(u) on [0, 1] (clipped outside) and its first two
    derivatives: 0 -> 1 with derivatives 1 to 4 zero at both ends (C4 joins, Assumption 3)."""
    return sigma9(u)


def _finite_rows(t: np.ndarray, *named: tuple[str, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """t and the (N, 3) arrays as contiguous float64; PathError at the first row that has the
    wrong shape or is not finite, with its time."""
    t = np.ascontiguousarray(t, dtype=np.float64)
    n = t.shape[0]
    out = []
    for name, a in named:
        a = np.ascontiguousarray(a, dtype=np.float64)
        if a.shape != (n, 3):
            raise PathError(f"{name} has shape {a.shape}, expected ({n}, 3)")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise PathError(f"at t = {t[k]:.3f} s {name} is not finite")
        out.append(a)
    return t, out


def reference_from_task(
    params: DeltaParams, t: np.ndarray, x: np.ndarray, xd: np.ndarray, xdd: np.ndarray, dt: float
) -> Reference:
    """A Reference from a Cartesian path (N x 3, m, m/s, m/s^2), its joint side exact through
    the model: q = IK(x), qd = J^-1 xd, qdd = J^-1 (xdd - Jdot qd). PathError at the first
    sample the model cannot take (unreachable or a serial singularity), with its time."""
    t, (X, XD, XDD) = _finite_rows(t, ("x", x), ("xd", xd), ("xdd", xdd))
    Q = np.empty_like(X)
    QD = np.empty_like(X)
    QDD = np.empty_like(X)
    row, st = model.ik_derivatives_kernel(params._packed, X, XD, XDD, Q, QD, QDD)
    if row >= 0:
        p = X[row]
        where = f"at t = {t[row]:.3f} s the plate at x = ({p[0]:.4g}, {p[1]:.4g}, {p[2]:.4g}) m"
        if st == model.ST_SERIAL:
            raise PathError(f"{where} is at a serial singularity (a forearm aligned with its rear arm)")
        raise PathError(f"{where} is unreachable: chain {st - 1} cannot close its forearm")
    return Reference(t=t, x_d=X, xd_d=XD, xdd_d=XDD, q_d=Q, qd_d=QD, qdd_d=QDD, dt_s=float(dt))


def reference_from_joints(
    params: DeltaParams, t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, dt: float
) -> Reference:
    """A Reference from a joint path (N x 3, rad, rad/s, rad/s^2), its Cartesian side from the
    model: x = FK(q), xd = J qd, xdd = J qdd + Jdot qd. PathError at the first sample that
    cannot be assembled or is at a parallel singularity, with its time."""
    t, (Q, QD, QDD) = _finite_rows(t, ("q", q), ("qd", qd), ("qdd", qdd))
    n = t.shape[0]
    x = np.empty((n, 3))
    xd = np.empty((n, 3))
    xdd = np.empty((n, 3))
    J = np.empty((3, 3))
    jd = np.empty(3)
    p = params._packed
    for k in range(n):
        st = model.kinematics_kernel(p, Q[k], QD[k], x[k], xd[k], J, jd)
        if st != model.ST_OK:
            what = "parallel singularity (forearms coplanar)" if st == model.ST_PARALLEL else "no assembly"
            raise PathError(
                f"at t = {t[k]:.3f} s the joints q = {np.round(Q[k], 4).tolist()} rad give no pose "
                f"the model can use ({what}, status {st})"
            )
        xdd[k] = J @ QDD[k] + jd
    return Reference(t=t, x_d=x, xd_d=xd, xdd_d=xdd, q_d=Q, qd_d=QD, qdd_d=QDD, dt_s=float(dt))
