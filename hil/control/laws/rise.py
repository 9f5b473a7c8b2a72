"""Standard RISE, eq. 9 (Xian et al.), element-wise per joint, with the Table 2 gains.

    tau = (k_s+1) e2 - (k_s+1) e2(0) + ∫_0^t [(k_s+1) alpha_2 e2 + beta sgn(e2)] dσ

The discretisation and the state layout are `hil.control.laws._rise_common`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.control.laws import _rise_common as rc
from hil.control.laws._rise_common import sgn
from hil.control.laws.api import Kernels, TuningStage, check_gains_in_range, gain, warn_gain

__all__ = ["PAPER_RISE", "RISE", "RISEGains"]


@dataclass(frozen=True)
class RISEGains:
    """Gains of the standard RISE law, eq. 9 (Table 2 defaults). `max_rate`: how fast a live
    rig changes each (hil.control.service ramps a change at it): a step of alpha1 is a step
    (k_s+1) Δalpha1 e1 of the torque, 0.28 N m for 450 -> 400 in the middle of a 2.5 G run."""

    alpha1: float = gain(
        360.0, 0.0, 1e5, "e2 = e1dot + alpha1 e1 (eq. 5a)", scale="log", unit="1/s", max_rate=2000.0
    )
    ks: float = gain(
        0.35, 0.0, 1e3, "proportional gain on e2, (k_s+1) e2 (eq. 9)", scale="log", max_rate=20.0
    )
    alpha2: float = gain(
        0.66, 0.0, 1e3, "integral gain, (k_s+1) alpha2 ∫e2 (eq. 9)", scale="log", unit="1/s", max_rate=20.0
    )
    beta: float = gain(
        1.5, 0.0, 1e3, "robust term beta ∫sgn(e2) (eq. 9)", scale="log", unit="N m/s", max_rate=50.0
    )

    def __post_init__(self) -> None:
        check_gains_in_range(self)  # types and declared ranges first: the checks below compare
        # Section 2 (after eq. 14): the RISE analysis needs alpha1, alpha2 > 1/2.
        if self.alpha1 <= 0.5:
            warn_gain(f"RISE alpha1 = {self.alpha1} <= 1/2: eq. 14 (Xian et al.) needs alpha1 > 1/2")
        if self.alpha2 <= 0.5:
            warn_gain(f"RISE alpha2 = {self.alpha2} <= 1/2: eq. 14 (Xian et al.) needs alpha2 > 1/2")


PAPER_RISE = RISEGains()


@njit(cache=True)
def rise_reset(p, state, t, q_d, qd_d, qdd_d, q, qd):  # pragma: no cover - numba
    state[:, :] = 0.0
    state[rc.S_FIRST, 0] = 1.0
    for i in range(3):
        e2_0 = (qd_d[i] - qd[i]) + p[0] * (q_d[i] - q[i])  # eq. 5a at t0
        state[rc.S_P0, i] = (p[1] + 1.0) * e2_0  # (k_s+1) e2(0), eq. 9


@njit(cache=True)
def rise_step(p, state, t, q_d, qd_d, qdd_d, q, qd, dt, tau, diag):  # pragma: no cover - numba
    first = state[rc.S_FIRST, 0] != 0.0
    state[rc.S_FIRST, 0] = 0.0
    h = 0.5 * dt
    alpha1, ks1, beta = p[0], p[1] + 1.0, p[3]
    g = ks1 * p[2]  # (k_s+1) alpha2, constant
    for i in range(3):
        e2 = (qd_d[i] - qd[i]) + alpha1 * (q_d[i] - q[i])  # eq. 5a
        sg = sgn(e2)
        if not first:
            state[rc.S_INT_E2, i] += h * (state[rc.S_E2_PREV, i] + e2)
            state[rc.S_INT_SGN, i] += beta * h * (state[rc.S_SGN_PREV, i] + sg)
        s = state[rc.S_INT_E2, i]
        # eq. 9: (k_s+1) e2 - (k_s+1) e2(0) + (k_s+1) alpha2 ∫e2 + beta ∫sgn(e2)
        tau[i] = ks1 * e2 - state[rc.S_P0, i] + g * s + state[rc.S_INT_SGN, i]
        state[rc.S_E2_PREV, i] = e2
        state[rc.S_SGN_PREV, i] = sg
        diag[rc.D_E2, i] = e2
        diag[rc.D_INT_E2, i] = s
        diag[rc.D_GAIN_KS, i] = ks1
        diag[rc.D_GAIN_ALPHA, i] = g


class RISE(rc.RISEFamily):
    """Standard RISE, eq. 9."""

    name = "rise"
    Gains = RISEGains
    diagnostics = rc.rise_diagnostics("k_s + 1, constant (eq. 9)", "(k_s + 1) alpha_2, constant (eq. 9)")
    kernels = Kernels(reset=rise_reset, step=rise_step)
    # `hil tune`'s procedure: section 5.3.1, one stage per step. alpha2 is searched above 1/2
    # (the RISE analysis needs alpha2 > 1/2, section 2 after eq. 14); step 1 sets it to 0 for
    # step 2 only, as the paper does.
    tuning = (
        TuningStage("s1", "5.3.1 (1)", "set alpha2 = 0 and beta = 0", sets={"alpha2": 0.0, "beta": 0.0}),
        TuningStage(
            "s2",
            "5.3.1 (2)",
            "tune alpha1 and k_s as a PD (kp = alpha1 (k_s+1), kd = k_s+1)",
            moves={"alpha1": (20.0, 3000.0, True), "ks": (0.01, 20.0, True)},
            share=0.35,
        ),
        TuningStage(
            "s3",
            "5.3.1 (3)",
            "increase alpha2, modifying again alpha1 and k_s",
            moves={"alpha2": (0.5, 30.0, True), "alpha1": (20.0, 3000.0, True), "ks": (0.01, 20.0, True)},
            share=0.40,
            start={"alpha2": 0.66},
        ),
        TuningStage(
            "s4",
            "5.3.1 (4)",
            "increase beta for a less chattering input and a better index",
            moves={"beta": (0.0, 30.0, False)},
            share=0.25,
        ),
    )

    # The Python form (the reference the compiled one is tested against), vectorised per joint.
    def reset(self, t, q_d, qd_d, qdd_d, q, qd) -> None:
        g = self.gains
        e2_0 = (qd_d - qd) + g.alpha1 * (q_d - q)  # eq. 5a at t0
        rc.reset_state(self._state, (g.ks + 1.0) * e2_0)

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt) -> None:
        g, st = self.gains, self._state
        e2 = (qd_d - qd) + g.alpha1 * (q_d - q)  # eq. 5a
        sg = np.sign(e2)
        if st[rc.S_FIRST, 0] == 0.0:  # trapezoids from the second sample on
            st[rc.S_INT_E2] += 0.5 * dt * (st[rc.S_E2_PREV] + e2)
            st[rc.S_INT_SGN] += g.beta * 0.5 * dt * (st[rc.S_SGN_PREV] + sg)
        st[rc.S_FIRST, 0] = 0.0
        ks1 = g.ks + 1.0
        # eq. 9
        self.tau[:] = ks1 * e2 - st[rc.S_P0] + ks1 * g.alpha2 * st[rc.S_INT_E2] + st[rc.S_INT_SGN]
        st[rc.S_E2_PREV] = e2
        st[rc.S_SGN_PREV] = sg
        d = self.diag
        d[rc.D_E2] = e2
        d[rc.D_INT_E2] = st[rc.S_INT_E2]
        d[rc.D_GAIN_KS] = ks1
        d[rc.D_GAIN_ALPHA] = ks1 * g.alpha2
