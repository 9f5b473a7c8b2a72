"""Pick-and-place reference (paper section 5.1, Figs 5-6) and a smooth joint-space approach.

The plate follows a semi-ellipse in the x-z plane: go from the left end to the right end over
the arc, dwell, come back along the same arc, dwell; repeated `cycles` times. The position
along the arc is theta = pi * sigma(t / T) with the 9th-degree polynomial

    sigma(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9,

whose 1st to 4th derivatives vanish at both ends, so the reference is C4 across the joins
with the dwells (Assumption 3 needs x_d differentiable to the 4th order). The acceleration
of a time-scaled path is exactly proportional to 1/T^2, so T is solved in closed form from
the peak of |xdd| at T = 1 (dense grid, then refined with a bounded scalar search).

Joint references go exactly through the model: q = IK(x), qd = J^-1 xd,
qdd = J^-1 (xdd - Jdot qd), never by differencing in the loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from hil.robot import model
from hil.robot.model import DeltaParams

__all__ = [
    "STANDARD_G_MPS2",
    "PickAndPlace",
    "Reference",
    "TrajectoryError",
    "approach",
    "sigma9",
]

STANDARD_G_MPS2 = 9.80665  # "1 G" of the requested accelerations (ISO 80000-3)

# Bounds on the requests we accept; the paper sweeps 2.5 to 10 G.
ACCEL_G_RANGE = (0.01, 50.0)
_DENSE = 20001  # samples of tau for the peak search before refinement


class TrajectoryError(ValueError):
    """A trajectory that cannot be built: bad request or a path leaving the workspace."""


def sigma9(tau: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 9th-degree rest-to-rest law on [0, 1] and its first two derivatives."""
    t = np.clip(np.asarray(tau, dtype=np.float64), 0.0, 1.0)
    u = 1.0 - t
    s = t**5 * (126.0 + t * (-420.0 + t * (540.0 + t * (-315.0 + 70.0 * t))))
    ds = 630.0 * t**4 * u**4
    dds = 2520.0 * t**3 * u**3 * (1.0 - 2.0 * t)
    return s, ds, dds


def _sigma9_peaks() -> tuple[float, float]:
    """max sigma' (at tau = 1/2) and max |sigma''| (at the roots of sigma''')."""
    tau = np.linspace(0.0, 1.0, _DENSE)
    _, ds, dds = sigma9(tau)
    k = int(np.argmax(np.abs(dds)))
    res = minimize_scalar(
        lambda t: -abs(float(sigma9(t)[2])),
        bounds=(tau[max(k - 1, 0)], tau[min(k + 1, _DENSE - 1)]),
        method="bounded",
        options={"xatol": 1e-13},
    )
    return float(ds.max()), max(float(-res.fun), float(np.abs(dds[k])))


SIGMA9_DS_MAX, SIGMA9_DDS_MAX = _sigma9_peaks()


@dataclass(frozen=True, eq=False)
class Reference:
    """A tabulated reference, precomputed before the loop. Arrays are read-only, N x 3."""

    t: np.ndarray
    x_d: np.ndarray
    xd_d: np.ndarray
    xdd_d: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    qdd_d: np.ndarray
    dt_s: float

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        for name in ("x_d", "xd_d", "xdd_d", "q_d", "qd_d", "qdd_d"):
            a = getattr(self, name)
            if a.shape != (n, 3):
                raise TrajectoryError(f"Reference.{name} has shape {a.shape}, expected ({n}, 3)")
        for name in ("t", "x_d", "xd_d", "xdd_d", "q_d", "qd_d", "qdd_d"):
            getattr(self, name).flags.writeable = False

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])


def _check_dt(dt: object) -> None:
    if isinstance(dt, bool) or not (isinstance(dt, int | float) and math.isfinite(dt)):
        raise TrajectoryError(f"dt must be a finite number, got {dt!r}")
    if not 1e-6 <= dt <= 0.1:
        raise TrajectoryError(f"dt = {dt!r} s is outside [1e-6, 0.1] s")


def _time_grid(duration_s: float, dt: float) -> np.ndarray:
    _check_dt(dt)
    n = math.floor(duration_s / dt + 1e-9) + 1
    return np.arange(n, dtype=np.float64) * dt


class PickAndPlace:
    """Semi-ellipse pick-and-place in the x-z plane, scaled to a peak acceleration in G.

    The path starts at rest at the left end (x = cx - length/2, z = z_m), rises to
    z_m + height at the middle and lands at the right end; then back. `peak_accel_g` is the
    peak norm of the Cartesian acceleration of the plate (gravity not included).
    """

    def __init__(
        self,
        params: DeltaParams,
        accel_g: float,
        length_m: float = 0.20,
        height_m: float = 0.05,
        z_m: float = -0.40,
        center_xy: tuple[float, float] = (0.0, 0.0),
        dwell_s: float = 0.10,
        cycles: int = 2,
        min_margin: float = 0.05,
    ) -> None:
        _check_number("accel_g", accel_g, *ACCEL_G_RANGE)
        _check_number("length_m", length_m, 1e-4, 2.0)
        _check_number("height_m", height_m, 0.0, 2.0)
        _check_number("z_m", z_m, -5.0, 5.0)
        _check_number("dwell_s", dwell_s, 0.0, 60.0)
        _check_number("min_margin", min_margin, 0.0, 0.9)
        if isinstance(cycles, bool) or not isinstance(cycles, int) or not 1 <= cycles <= 10000:
            raise TrajectoryError(f"cycles must be an integer in [1, 10000], got {cycles!r}")
        try:
            cx, cy = (float(v) for v in center_xy)
        except (TypeError, ValueError):
            raise TrajectoryError(f"center_xy must be two numbers, got {center_xy!r}") from None
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise TrajectoryError(f"center_xy must be finite, got {center_xy!r}")
        self.params = params
        self.accel_g = float(accel_g)
        self.length_m = float(length_m)
        self.height_m = float(height_m)
        self.z_m = float(z_m)
        self.center_xy = (cx, cy)
        self.dwell_s = float(dwell_s)
        self.cycles = cycles
        self._check_workspace(min_margin)

        # Peak |xdd| of one move at T = 1; then a = a1 / T^2 (exact time scaling).
        a1, self._tau_peak_accel = self._peak(lambda tau: self._unit_accel_norm(tau))
        self.move_time_s = math.sqrt(a1 / (self.accel_g * STANDARD_G_MPS2))
        v1, _ = self._peak(lambda tau: self._unit_speed(tau))
        self.peak_speed_mps = v1 / self.move_time_s
        self.peak_accel_g = a1 / self.move_time_s**2 / STANDARD_G_MPS2
        self.period_s = 2.0 * (self.move_time_s + self.dwell_s)
        self.duration_s = self.cycles * self.period_s
        self.start_x = self._path(np.zeros(1))[0][0].copy()
        self.start_q = model.ik(params, self.start_x)

    # -- geometry -------------------------------------------------------------------------

    def _path(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """p(theta), dp/dtheta, d2p/dtheta2 for theta in [0, pi] (N x 3 each)."""
        a = 0.5 * self.length_m
        h = self.height_m
        c = np.cos(theta)
        s = np.sin(theta)
        n = theta.shape[0]
        p = np.empty((n, 3))
        dp = np.zeros((n, 3))
        ddp = np.zeros((n, 3))
        p[:, 0] = self.center_xy[0] - a * c
        p[:, 1] = self.center_xy[1]
        p[:, 2] = self.z_m + h * s
        dp[:, 0] = a * s
        dp[:, 2] = h * c
        ddp[:, 0] = a * c
        ddp[:, 2] = -h * s
        return p, dp, ddp

    def _unit_move(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, xd, xdd of the go move at T = 1 (derivatives with respect to tau)."""
        s, ds, dds = sigma9(tau)
        p, dp, ddp = self._path(math.pi * s)
        th1 = (math.pi * ds)[:, None]
        th2 = (math.pi * dds)[:, None]
        return p, dp * th1, ddp * th1 * th1 + dp * th2

    def _unit_accel_norm(self, tau: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self._unit_move(np.atleast_1d(tau))[2], axis=1)

    def _unit_speed(self, tau: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self._unit_move(np.atleast_1d(tau))[1], axis=1)

    @staticmethod
    def _peak(f) -> tuple[float, float]:
        """Max of f on [0, 1]: dense grid, then a bounded search around the best sample."""
        tau = np.linspace(0.0, 1.0, _DENSE)
        vals = f(tau)
        k = int(np.argmax(vals))
        lo = tau[max(k - 1, 0)]
        hi = tau[min(k + 1, _DENSE - 1)]
        res = minimize_scalar(
            lambda t: -float(f(np.array([t]))[0]),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-13},
        )
        if -res.fun >= vals[k]:
            return float(-res.fun), float(res.x)
        return float(vals[k]), float(tau[k])

    def _check_workspace(self, min_margin: float) -> None:
        theta = np.linspace(0.0, math.pi, 721)
        pts, _, _ = self._path(theta)
        for x in pts:
            try:
                model.workspace_check(self.params, x, min_margin=min_margin)
            except model.ModelError as exc:
                raise TrajectoryError(
                    f"the pick-and-place path (length {self.length_m} m, height {self.height_m} m "
                    f"at z = {self.z_m} m, centre {self.center_xy}) leaves the workspace: {exc}"
                ) from None

    # -- evaluation -----------------------------------------------------------------------

    def cartesian(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x_d, xd_d, xdd_d (N x 3) at the times t (s); constant outside [0, duration]."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration_s)
        T = self.move_time_s
        k = np.minimum(np.floor(t / self.period_s), self.cycles - 1)
        ph = t - k * self.period_s  # time within the cycle, in [0, period]
        go_end = T
        back_start = T + self.dwell_s
        back_end = back_start + T
        # Normalised time of the move and its direction: go uses theta = pi sigma(tau),
        # the return theta = pi (1 - sigma(tau)); dwells sit at tau = 1 of the last move.
        tau = np.where(
            ph < go_end,
            ph / T,
            np.where(ph < back_start, 1.0, np.where(ph < back_end, (ph - back_start) / T, 1.0)),
        )
        back = (ph >= back_start) & (ph < back_end)
        after_back = ph >= back_end
        s, ds, dds = sigma9(tau)
        sgn = np.where(back | after_back, -1.0, 1.0)
        theta = math.pi * np.where(back | after_back, 1.0 - s, s)
        p, dp, ddp = self._path(theta)
        th1 = (sgn * math.pi * ds / T)[:, None]
        th2 = (sgn * math.pi * dds / (T * T))[:, None]
        return p, dp * th1, ddp * th1 * th1 + dp * th2

    def tabulate(self, dt: float) -> Reference:
        """Sample the whole trajectory at dt (s), Cartesian and joint references (exact)."""
        t = _time_grid(self.duration_s, dt)
        x, xd, xdd = self.cartesian(t)
        try:
            q, qd, qdd = model.joint_references(self.params, x, xd, xdd)
        except model.ModelError as exc:
            raise TrajectoryError(f"trajectory leaves the workspace: {exc}") from None
        return Reference(t=t, x_d=x, xd_d=xd, xdd_d=xdd, q_d=q, qd_d=qd, qdd_d=qdd, dt_s=float(dt))

    def __repr__(self) -> str:
        return (
            f"PickAndPlace(accel_g={self.accel_g}, length_m={self.length_m}, "
            f"height_m={self.height_m}, z_m={self.z_m}, center_xy={self.center_xy}, "
            f"dwell_s={self.dwell_s}, cycles={self.cycles}; move_time_s={self.move_time_s:.4f}, "
            f"peak_speed_mps={self.peak_speed_mps:.4f})"
        )


def _check_number(name: str, v: object, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise TrajectoryError(f"{name} must be a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise TrajectoryError(f"{name} = {v!r} is outside [{lo}, {hi}]")


def _joint_vector(name: str, v: object) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise TrajectoryError(f"{name} must be a 3-vector of numbers, got {v!r}") from None
    if a.shape != (3,) or not np.isfinite(a).all():
        raise TrajectoryError(f"{name} must be a finite 3-vector, got {v!r}")
    return a


def approach(
    params: DeltaParams,
    q_from: object,
    q_to: object,
    dt: float,
    duration_s: float | None = None,
    max_speed_radps: float | None = None,
    max_accel_radps2: float | None = None,
) -> Reference:
    """A rest-to-rest joint-space move q_from -> q_to with the same 9th-degree law.

    The move takes the longest of `duration_s` and the times that keep every joint within
    `max_speed_radps` and `max_accel_radps2` (at least one must be given), rounded up to a
    whole number of dt so that the last sample is exactly q_to. The Cartesian columns come
    from FK: x = fk(q), xd = J qd, xdd = J qdd + Jdot qd.
    """
    q0 = _joint_vector("q_from", q_from)
    q1 = _joint_vector("q_to", q_to)
    if duration_s is None and max_speed_radps is None and max_accel_radps2 is None:
        raise TrajectoryError("approach needs duration_s, max_speed_radps or max_accel_radps2")
    dq = q1 - q0
    span = float(np.abs(dq).max())
    T = 0.0
    if duration_s is not None:
        _check_number("duration_s", duration_s, 0.0, 600.0)
        T = float(duration_s)
    if max_speed_radps is not None:
        _check_number("max_speed_radps", max_speed_radps, 1e-6, 1e4)
        T = max(T, span * SIGMA9_DS_MAX / max_speed_radps)
    if max_accel_radps2 is not None:
        _check_number("max_accel_radps2", max_accel_radps2, 1e-6, 1e6)
        T = max(T, math.sqrt(span * SIGMA9_DDS_MAX / max_accel_radps2))
    _check_dt(dt)
    n_steps = max(math.ceil(T / dt - 1e-9), 2)
    T = n_steps * dt
    t = np.arange(n_steps + 1, dtype=np.float64) * dt
    s, ds, dds = sigma9(t / T)
    q = q0 + s[:, None] * dq
    qd = (ds / T)[:, None] * dq
    qdd = (dds / (T * T))[:, None] * dq
    q[-1] = q1  # exactly the target, no rounding residue
    n = t.shape[0]
    x = np.empty((n, 3))
    xd = np.empty((n, 3))
    xdd = np.empty((n, 3))
    J = np.empty((3, 3))
    jd = np.empty(3)
    p = params.as_array()
    for k in range(n):
        st = model.kinematics_kernel(p, q[k], qd[k], x[k], xd[k], J, jd)
        if st != model.ST_OK:
            raise TrajectoryError(
                f"approach passes through q = {np.round(q[k], 6).tolist()} rad at t = {t[k]:.4f} s "
                f"where the model fails (status {st}: no assembly or a singularity)"
            )
        xdd[k] = J @ qdd[k] + jd
    return Reference(t=t, x_d=x, xd_d=xd, xdd_d=xdd, q_d=q, qd_d=qd, qdd_d=qdd, dt_s=float(dt))
