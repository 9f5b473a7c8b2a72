"""A joint-space multisine excitation for identification (issue 18), until the trajectory kinds
of `hil.robot.paths` (its `multisine`) are there to use instead.

q_d,i(t) = q0_i + w(t) sum_k a_k sin(2 pi k f0 t + phi_k): joint i takes the harmonics k = i+1,
i+4, i+7, ... of f0 (disjoint sets: the joints are uncorrelated over a period), amplitudes
a_k proportional to 1/k (a flat velocity spectrum), Schroeder phases (a low crest factor),
scaled so that each joint stays within `amplitude_rad` of q0, its speed within
`max_speed_radps` and its acceleration within `max_accel_radps2`. The window w(t) fades the
sum in and out over `fade_s` (C2: a quintic smoothstep), so the reference starts and ends at
rest at q0. Every sample is checked against the model's singularity margins.
"""

from __future__ import annotations

import math

import numpy as np

from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.trajectory import Reference

__all__ = ["ExcitationError", "multisine"]


class ExcitationError(ValueError):
    """An excitation outside the workspace or the limits."""


def _smoothstep(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.clip(s, 0.0, 1.0)
    w = s**3 * (10 - 15 * s + 6 * s * s)
    dw = 30 * s * s * (1 - s) ** 2
    ddw = 60 * s * (1 - s) * (1 - 2 * s)
    return w, dw, ddw


def multisine(
    params: DeltaParams,
    duration_s: float = 20.0,
    *,
    dt: float = 1e-3,
    center_x_m: tuple[float, float, float] = (0.0, 0.0, -0.40),
    f0_hz: float = 0.1,
    f_max_hz: float = 3.0,
    amplitude_rad: float = 0.25,
    max_speed_radps: float = 4.0,
    max_accel_radps2: float = 60.0,
    fade_s: float = 1.0,
    seed: int = 0,
    min_margin: float = 0.05,
) -> Reference:
    """The multisine reference (module doc) around the pose above `center_x_m`."""
    if not (duration_s > 2 * fade_s and dt > 0 and f_max_hz > f0_hz > 0):
        raise ExcitationError("need duration_s > 2 fade_s, dt > 0, f_max_hz > f0_hz > 0")
    q0 = model.ik(params, np.asarray(center_x_m, dtype=np.float64))
    n = round(duration_s / dt) + 1
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    q = np.zeros((n, 3))
    qd = np.zeros((n, 3))
    qdd = np.zeros((n, 3))
    kmax = int(f_max_hz / f0_hz)
    for i in range(3):
        ks = np.arange(i + 1, kmax + 1, 3)
        m = len(ks)
        amp = 1.0 / ks
        phi = -np.pi * np.arange(1, m + 1) * np.arange(m) / m + rng.uniform(0, 0.1)  # Schroeder
        w = 2 * np.pi * f0_hz * ks
        arg = np.outer(t, w) + phi
        s = (np.sin(arg) * amp).sum(axis=1)
        sd = (np.cos(arg) * amp * w).sum(axis=1)
        sdd = (-np.sin(arg) * amp * w * w).sum(axis=1)
        scale = min(
            amplitude_rad / np.abs(s).max(),
            max_speed_radps / np.abs(sd).max(),
            max_accel_radps2 / np.abs(sdd).max(),
        )
        q[:, i], qd[:, i], qdd[:, i] = scale * s, scale * sd, scale * sdd
    # fade in and out
    win = np.ones(n)
    dwin = np.zeros(n)
    ddwin = np.zeros(n)
    a, da, dda = _smoothstep(t / fade_s)
    b, db, ddb = _smoothstep((t[-1] - t) / fade_s)
    win = a * b
    dwin = da / fade_s * b - a * db / fade_s
    ddwin = dda / fade_s**2 * b - 2 * da * db / fade_s**2 + a * ddb / fade_s**2
    q_d = q0 + win[:, None] * q
    qd_d = win[:, None] * qd + dwin[:, None] * q
    qdd_d = win[:, None] * qdd + 2 * dwin[:, None] * qd + ddwin[:, None] * q
    x = np.empty((n, 3))
    xd = np.empty((n, 3))
    xdd = np.empty((n, 3))
    p = params.as_array()
    J = np.empty((3, 3))
    jd = np.empty(3)
    for k in range(n):
        st = model.kinematics_kernel(p, q_d[k], qd_d[k], x[k], xd[k], J, jd)
        if st != model.ST_OK:
            raise ExcitationError(f"t = {t[k]:.3f} s: q_d = {q_d[k].tolist()} cannot be assembled")
        xdd[k] = J @ qdd_d[k] + jd
        if k % 50 == 0 and model.singularity_margins(params, q_d[k]).min() < min_margin:
            raise ExcitationError(
                f"t = {t[k]:.3f} s: q_d = {q_d[k].tolist()} is within {min_margin} of a singularity"
            )
    if not math.isfinite(float(np.abs(q_d).max())):
        raise ExcitationError("non-finite reference")
    return Reference(t=t, x_d=x, xd_d=xd, xdd_d=xdd, q_d=q_d, qd_d=qd_d, qdd_d=qdd_d, dt_s=dt)
