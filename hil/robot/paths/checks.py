"""The checks every reference passes before anything moves, whatever its kind.

`check_reference(params, ref, limits)` walks the whole tabulated reference and refuses it
(`PathRefusedError`) at the FIRST sample that breaks a limit, with its time and the reason:

- it must be finite, sampled at the loop's period and start and end at rest (the loop
  approaches its first pose and holds its last one);
- the workspace: the plate below the base plane, within the supervisor's cylinder
  (`workspace_radius_m`, `workspace_z_min_m` .. `workspace_z_max_m`), and no closer to a
  serial or parallel singularity than `min_margin` (`hil.robot.model.singularity_margins`);
- the joint range and the joint speed;
- the torque the model's inverse dynamics needs along it (eq. 41, tau = M qdd_d + C qd_d + G
  at the reference, with the payload), against the torque limit.

A path the supervisor would stop mid-run (workspace, joint range, speed) or the motors could
not follow (torque) is refused while nothing has moved. Limits come as plain numbers
(`PathLimits`, with the config key each one comes from for the message), so this module needs
nothing of hil.control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.paths.api import PathError
from hil.robot.trajectory import Reference

__all__ = ["PathLimits", "PathRefusedError", "check_reference"]

REST_TOL_RADPS = 1e-6  # |qd| at the first and last sample that counts as at rest


class PathRefusedError(PathError):
    """A reference that breaks a limit: `t_s` is the first offending time, `reason` why."""

    def __init__(self, t_s: float, reason: str) -> None:
        self.t_s = float(t_s)
        self.reason = reason
        super().__init__(f"at t = {t_s:.3f} s {reason}")


@dataclass(frozen=True)
class PathLimits:
    """What a reference must stay within; `keys` names the config key of each limit (shown in
    the messages), e.g. {"torque_limit_nm": "safety.torque_limit_nm"}."""

    torque_limit_nm: float
    q_min_rad: float = -math.inf
    q_max_rad: float = math.inf
    qd_max_radps: float = math.inf
    min_margin: float = 0.05
    workspace_radius_m: float = math.inf
    z_min_m: float = -math.inf
    z_max_m: float = math.inf
    period_s: float | None = None  # the loop's period: the reference must be sampled at it
    keys: dict[str, str] = field(default_factory=dict)

    def key(self, name: str) -> str:
        k = self.keys.get(name)
        return f" ({k})" if k else ""


def _first(bad: np.ndarray) -> int | None:
    """Index of the first sample where any joint is bad (bad: (N,) or (N, 3)), else None."""
    rows = bad if bad.ndim == 1 else bad.any(axis=1)
    if not rows.any():
        return None
    return int(np.argmax(rows))


def _worst_joint(v: np.ndarray) -> int:
    return int(np.argmax(np.abs(v)))


def check_reference(params: DeltaParams, ref: Reference, limits: PathLimits) -> None:
    """PathRefusedError at the first offending sample of `ref` (see the module docstring); `params`
    are the robot's with the heaviest payload it may carry. Joints are numbered 1 to 3."""
    n = len(ref)
    if n < 2:
        raise PathRefusedError(0.0, f"the reference has {n} sample(s): at least 2 are needed")
    t = ref.t
    if limits.period_s is not None:
        steps = np.diff(t)
        bad = np.abs(steps - limits.period_s) > 1e-9 * max(1.0, float(t[-1]))
        if abs(t[0]) > 1e-12 or bad.any():
            k = 0 if abs(t[0]) > 1e-12 else int(np.argmax(bad)) + 1
            raise PathRefusedError(
                float(t[k]),
                f"the reference is not sampled at t = k x {limits.period_s} s (the loop period) from t = 0",
            )
    for name in ("q_d", "qd_d", "qdd_d", "x_d"):
        k = _first(~np.isfinite(getattr(ref, name)))
        if k is not None:
            raise PathRefusedError(float(t[k]), f"{name} is not finite")
    for k, where in ((0, "start"), (n - 1, "end")):
        v = ref.qd_d[k]
        if np.abs(v).max() > REST_TOL_RADPS:
            j = _worst_joint(v)
            raise PathRefusedError(
                float(t[k]),
                f"the path does not {where} at rest: joint {j + 1} moves at {v[j]:.4g} rad/s (the loop "
                f"{'approaches its first pose' if k == 0 else 'holds its last pose'} at rest)",
            )

    found: list[tuple[int, int, str]] = []  # (sample, order, reason): the earliest wins

    def note(k: int | None, order: int, reason: str) -> None:
        if k is not None:
            found.append((k, order, reason))

    x = ref.x_d
    k = _first(x[:, 2] >= 0.0)
    if k is not None:
        note(k, 0, f"the plate at z = {x[k, 2]:.4g} m is not below the base plane z = 0")
    r = np.hypot(x[:, 0], x[:, 1])
    k = _first(r > limits.workspace_radius_m)
    if k is not None:
        note(
            k,
            1,
            f"the plate is {r[k]:.4g} m from the axis, beyond the workspace radius "
            f"{limits.workspace_radius_m} m{limits.key('workspace_radius_m')}",
        )
    k = _first((x[:, 2] < limits.z_min_m) | (x[:, 2] > limits.z_max_m))
    if k is not None:
        which = "z_min_m" if x[k, 2] < limits.z_min_m else "z_max_m"
        note(
            k,
            1,
            f"the plate at z = {x[k, 2]:.4g} m is outside the workspace heights "
            f"[{limits.z_min_m}, {limits.z_max_m}] m{limits.key(which)}",
        )
    q = ref.q_d
    lo = q < limits.q_min_rad
    hi = q > limits.q_max_rad
    k = _first(lo | hi)
    if k is not None:
        j = int(np.argmax(lo[k] | hi[k]))
        side, bound, key = (
            ("below", limits.q_min_rad, "q_min_rad") if lo[k, j] else ("above", limits.q_max_rad, "q_max_rad")
        )
        note(
            k, 2, f"joint {j + 1} at {q[k, j]:.4g} rad is {side} its range limit {bound} rad{limits.key(key)}"
        )
    qd = ref.qd_d
    k = _first(np.abs(qd) > limits.qd_max_radps)
    if k is not None:
        j = _worst_joint(qd[k])
        note(
            k,
            3,
            f"joint {j + 1} moves at {abs(qd[k, j]):.4g} rad/s, above the speed limit "
            f"{limits.qd_max_radps} rad/s{limits.key('qd_max_radps')}",
        )
    # The model along the whole path, in one kernel: the singularity margins and the torque
    # of eq. 41 at the reference (M qdd_d + C qd_d + G), with the payload of `params`.
    margins = np.empty((n, 4))
    tau = np.empty((n, 3))
    row, st = model.rows_margins_torque_kernel(
        params._packed,
        np.ascontiguousarray(q),
        np.ascontiguousarray(qd),
        np.ascontiguousarray(ref.qdd_d),
        margins,
        tau,
    )
    m_ok = n if row < 0 else row  # rows before a failure hold valid margins and torques
    if row >= 0:
        note(row, 0, f"the joints q = {np.round(q[row], 4).tolist()} rad cannot be assembled (status {st})")
    near = margins[:m_ok].min(axis=1) < limits.min_margin
    k = _first(near)
    if k is not None:
        m = margins[k]
        kinds = []
        if m[:3].min() < limits.min_margin:
            kinds.append(f"serial (forearm {int(np.argmin(m[:3])) + 1} aligned with its rear arm)")
        if m[3] < limits.min_margin:
            kinds.append("parallel (forearms coplanar)")
        note(
            k,
            0,
            f"the plate at x = ({x[k, 0]:.4g}, {x[k, 1]:.4g}, {x[k, 2]:.4g}) m is within the margin "
            f"{limits.min_margin} of a {' and a '.join(kinds)} singularity (margins "
            f"{np.round(m, 4).tolist()})",
        )
    lim = limits.torque_limit_nm
    k = _first(np.abs(tau[:m_ok]) > lim)
    if k is not None:
        j = _worst_joint(tau[k])
        load = f" with a {params.payload_kg} kg payload" if params.payload_kg > 0 else ""
        a = np.abs(tau[:m_ok])
        kp, jp = np.unravel_index(int(np.argmax(a)), a.shape)
        note(
            k,
            4,
            f"joint {j + 1} needs {abs(tau[k, j]):.1f} N m{load}, above the {lim} N m torque "
            f"limit{limits.key('torque_limit_nm')}; the path's peak is {a[kp, jp]:.1f} N m (joint "
            f"{jp + 1} at t = {t[kp]:.3f} s)",
        )
    if found:
        k, _, reason = min(found)
        raise PathRefusedError(float(t[k]), reason)
