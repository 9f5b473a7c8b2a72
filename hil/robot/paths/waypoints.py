"""`kind = "waypoints"`: a path through points read from a CSV file.

The file has a header row and one point per row; `#` starts a comment line:

    t, x, y, z            # task space: plate position [m] (or q1, q2, q3: joints [rad])
    0.0, 0.00, 0.00, -0.40
    0.8, 0.05, 0.00, -0.38
    1.6, 0.05, 0.05, -0.40

- Columns: x, y, z (task space) or q1, q2, q3 (joint space), and optionally t [s]. With t the
  rows are timed (times from the first row's, strictly increasing); without it they are timed
  from `max_speed` and `max_accel` (units of the columns: m/s and m/s^2 of the plate's speed
  norm, or rad/s and rad/s^2 of the fastest joint).
- `interpolation = "spline"` (the default) passes through every point at its time on one
  quintic spline with zero velocity and acceleration at both ends: C4, so qdd_d is continuous
  and the path starts and ends at rest. Untimed rows get times by the chord length between
  points, then all times are scaled by the one factor that puts the peak speed or acceleration
  on its limit (a time-scaled path has speed ~ 1/c and acceleration ~ 1/c^2: exact).
- `interpolation = "stop"` goes point to point on straight lines (in the columns' space) with
  the 9th-degree rest-to-rest law of section 5.1, at rest at every point: C4 across the joins.
  Untimed, each move takes the shortest time within both limits.

Task-space paths go through the model (q = IK(x), qd = J^-1 xd, qdd = J^-1 (xdd - Jdot qd)),
joint-space paths through FK; both exact. A file that cannot be used (a missing or unknown
column, a value that is not a finite number, times not increasing) is refused with its line
and time.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.interpolate import make_interp_spline

from hil.robot.paths.api import (
    PathError,
    Trajectory,
    reference_from_joints,
    reference_from_task,
    smooth_step,
    time_grid,
)
from hil.robot.trajectory import SIGMA9_DDS_MAX, SIGMA9_DS_MAX, Reference

__all__ = ["WaypointFile", "Waypoints", "WaypointsOptions", "read_waypoints"]

TASK = ("x", "y", "z")
JOINT = ("q1", "q2", "q3")
_PEAK_SAMPLES_PER_SEGMENT = 400  # of the spline, when its peak speed and acceleration are found
MAX_ROWS = 100_000


@dataclass(frozen=True)
class WaypointsOptions:
    file: Path = field(metadata={"help": "CSV of the points (relative: to the config file's folder)"})
    interpolation: Literal["spline", "stop"] = field(
        default="spline",
        metadata={
            "choices": ("spline", "stop"),
            "help": "spline: one C4 quintic through every point; stop: straight moves, at rest at each",
        },
    )
    max_speed: float | None = field(
        default=None,
        metadata={"range": (1e-6, 1e3), "help": "untimed rows: peak speed [m/s, or rad/s for joints]"},
    )
    max_accel: float | None = field(
        default=None,
        metadata={"range": (1e-6, 1e5), "help": "untimed rows: peak acceleration [m/s^2, or rad/s^2]"},
    )


@dataclass(frozen=True)
class WaypointFile:
    """The points of a waypoint CSV: `space` "task" or "joint", `points` (N x 3), `t` (N,) or
    None for untimed rows, `lines` the file's line number of each row."""

    space: Literal["task", "joint"]
    points: np.ndarray
    t: np.ndarray | None
    lines: tuple[int, ...]


def _where(path: Path, line: int, t: float | None) -> str:
    return f"{path.name} line {line}" + (f" (t = {t:.3f} s)" if t is not None and math.isfinite(t) else "")


def read_waypoints(path: str | Path) -> WaypointFile:
    """Parse a waypoint CSV (see the module docstring); PathError names the file, the line and,
    for a timed file, the time of the first bad row."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PathError(f"waypoints: no such file {str(path)!r}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PathError(f"waypoints: cannot read {str(path)!r}: {exc}") from None
    rows = [
        (i + 1, r)
        for i, r in enumerate(csv.reader(text.splitlines()))
        if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")
    ]
    if not rows:
        raise PathError(f"waypoints: {path.name} has no header row (t, x, y, z or t, q1, q2, q3)")
    head_line, head = rows[0]
    cols = [c.strip().lower() for c in head]
    known = {"t", *TASK, *JOINT}
    for c in cols:
        if c not in known:
            raise PathError(
                f"waypoints: {path.name} line {head_line}: unknown column {c!r}; the columns are t "
                "(optional) and x, y, z [m] or q1, q2, q3 [rad]"
            )
    if len(set(cols)) != len(cols):
        raise PathError(f"waypoints: {path.name} line {head_line}: a column appears twice: {cols}")
    has_task = any(c in TASK for c in cols)
    has_joint = any(c in JOINT for c in cols)
    if has_task and has_joint:
        raise PathError(f"waypoints: {path.name}: give x, y, z or q1, q2, q3, not both")
    need = JOINT if has_joint else TASK
    missing = [c for c in need if c not in cols]
    if missing:
        raise PathError(
            f"waypoints: {path.name} line {head_line}: missing column {missing[0]!r} (has {cols})"
        )
    data = rows[1:]
    if len(data) < 2:
        raise PathError(f"waypoints: {path.name} has {len(data)} point(s): at least 2 are needed")
    if len(data) > MAX_ROWS:
        raise PathError(f"waypoints: {path.name} has {len(data)} points, at most {MAX_ROWS}")
    timed = "t" in cols
    values = np.empty((len(data), len(cols)))
    for r, (line, row) in enumerate(data):
        if len(row) != len(cols):
            raise PathError(f"waypoints: {path.name} line {line}: {len(row)} values for {len(cols)} columns")
        for c, cell in enumerate(row):
            try:
                values[r, c] = float(cell)
            except ValueError:
                raise PathError(
                    f"waypoints: {path.name} line {line}: {cols[c]} = {cell.strip()!r} is not a number"
                ) from None
    ti = cols.index("t") if timed else None
    t = values[:, ti] if ti is not None else None
    for r, (line, _) in enumerate(data):
        tr = float(t[r]) if t is not None else None
        for c, name in enumerate(cols):
            if not math.isfinite(values[r, c]):
                raise PathError(f"waypoints: {_where(path, line, tr)}: {name} is not a finite number")
        if t is not None and r > 0 and not t[r] > t[r - 1]:
            raise PathError(
                f"waypoints: {_where(path, line, tr)}: the times must increase, the line before is at "
                f"t = {t[r - 1]:.3f} s"
            )
    points = np.ascontiguousarray(values[:, [cols.index(c) for c in need]])
    if t is not None:
        t = t - t[0]  # from the first row's time
    return WaypointFile("joint" if has_joint else "task", points, t, tuple(line for line, _ in data))


class Waypoints(Trajectory):
    """A path through the points of a CSV file, timed by it or by speed and acceleration limits."""

    name = "waypoints"
    Options = WaypointsOptions

    def setup(self) -> None:
        o = self.options
        self.file = read_waypoints(o.file)
        f = self.file
        limits = o.max_speed is not None or o.max_accel is not None
        if f.t is not None and limits:
            raise PathError(
                f"waypoints: {Path(o.file).name} has a t column; max_speed and max_accel time untimed "
                "rows only (leave them out, or drop the t column)"
            )
        if f.t is None and not limits:
            raise PathError(
                f"waypoints: {Path(o.file).name} has no t column: give max_speed and/or max_accel to time it"
            )
        steps = self._span(np.diff(f.points, axis=0))
        if f.t is None:
            same = np.flatnonzero(steps == 0.0)
            if same.size:
                line = f.lines[int(same[0]) + 1]
                raise PathError(
                    f"waypoints: {Path(o.file).name} line {line}: the same point as the line before "
                    "(untimed rows need distinct points; give times to dwell)"
                )
        if o.interpolation == "stop":
            self.knots = f.t if f.t is not None else self._stop_times(steps)
        else:
            self.knots = f.t if f.t is not None else self._spline_times(steps)
            self._spline = self._fit(self.knots)
        self.duration_s = float(self.knots[-1])

    def _span(self, d: np.ndarray) -> np.ndarray:
        """The size of each step: Euclidean in task space, the largest joint's in joint space
        (the measure the limits are in)."""
        return np.linalg.norm(d, axis=1) if self.file.space == "task" else np.abs(d).max(axis=1)

    def _stop_times(self, steps: np.ndarray) -> np.ndarray:
        """Knot times of rest-to-rest moves, each the shortest within both limits."""
        o = self.options
        T = np.zeros_like(steps)
        if o.max_speed is not None:
            T = np.maximum(T, steps * SIGMA9_DS_MAX / o.max_speed)
        if o.max_accel is not None:
            T = np.maximum(T, np.sqrt(steps * SIGMA9_DDS_MAX / o.max_accel))
        return np.concatenate([[0.0], np.cumsum(T)])

    def _fit(self, knots: np.ndarray):
        z = np.zeros(3)
        return make_interp_spline(knots, self.file.points, k=5, bc_type=([(1, z), (2, z)], [(1, z), (2, z)]))

    def _spline_times(self, steps: np.ndarray) -> np.ndarray:
        """Chord-length knots scaled so the peak speed or acceleration is on its limit."""
        o = self.options
        u = np.concatenate([[0.0], np.cumsum(steps)])
        u = u / u[-1]
        sp = self._fit(u)
        uu = np.linspace(0.0, 1.0, _PEAK_SAMPLES_PER_SEGMENT * len(steps) + 1)
        v1 = float(self._span(sp(uu, 1)).max())
        a1 = float(self._span(sp(uu, 2)).max())
        c = 0.0
        if o.max_speed is not None:
            c = max(c, v1 / o.max_speed)
        if o.max_accel is not None:
            c = max(c, math.sqrt(a1 / o.max_accel))
        return u * c

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration (N x 3, in the columns' units) at the times t;
        constant outside [0, duration]."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration_s)
        if self.options.interpolation == "spline":
            return self._spline(t), self._spline(t, 1), self._spline(t, 2)
        P = self.file.points
        k = np.clip(np.searchsorted(self.knots, t, side="right") - 1, 0, len(self.knots) - 2)
        T = (self.knots[k + 1] - self.knots[k])[:, None]
        s, ds, dds = smooth_step((t - self.knots[k]) / T[:, 0])
        d = P[k + 1] - P[k]
        return P[k] + s[:, None] * d, ds[:, None] / T * d, dds[:, None] / (T * T) * d

    def tabulate(self, dt: float) -> Reference:
        t = time_grid(self.duration_s, dt)
        p, v, a = self.evaluate(t)
        if self.file.space == "task":
            return reference_from_task(self.params, t, p, v, a, dt)
        return reference_from_joints(self.params, t, p, v, a, dt)
