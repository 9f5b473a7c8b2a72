"""Time-varying feedback RISE, eq. 18 with the nonlinear gains of eq. 19a-19b, element-wise
per joint, with the Table 2 gains.

    tau = (K_s(e2)+1) e2 - (K_s(e2(0))+1) e2(0) + ∫_0^t [(k_s0+1) alpha_2(∫e2) e2 + beta sgn(e2)] dσ
    K_s(e2)     = k_s0 |e2|^(eps1-1)     if |e2| > delta1, else k_s0 delta1^(eps1-1)      (eq. 19a)
    alpha_2(S)  = alpha_20 |S|^(eps2-1)  if |S| > delta2,  else alpha_20 delta2^(eps2-1)  (eq. 19b)

The discretisation and the state layout are `hil.control.laws._rise_common`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.control.laws import _rise_common as rc
from hil.control.laws._rise_common import sgn
from hil.control.laws.api import (
    GainError,
    Kernels,
    SetFromMeasured,
    TuningStage,
    check_gains_in_range,
    gain,
    warn_gain,
)

__all__ = ["PAPER_TVF_RISE", "TVFRISE", "TVFRISEGains", "alpha2_gain", "ks_gain"]


@dataclass(frozen=True)
class TVFRISEGains:
    """Gains of the time-varying feedback RISE law, eq. 18-19 (Table 2 defaults); `max_rate`
    as for RISE (`hil.control.laws.rise.RISEGains`)."""

    alpha1: float = gain(
        450.0, 0.0, 1e5, "e2 = e1dot + alpha1 e1 (eq. 5a)", scale="log", unit="1/s", max_rate=2000.0
    )
    ks0: float = gain(0.35, 0.0, 1e3, "k_s0 of K_s(.) (eq. 19a)", scale="log", max_rate=20.0)
    alpha20: float = gain(
        0.66, 0.0, 1e3, "alpha_20 of alpha_2(.) (eq. 19b)", scale="log", unit="1/s", max_rate=20.0
    )
    beta: float = gain(
        2.0, 0.0, 1e3, "robust term beta ∫sgn(e2) (eq. 18)", scale="log", unit="N m/s", max_rate=50.0
    )
    eps1: float = gain(
        0.65, 0.0, 2.0, "exponent of K_s(.), in [0.5, 1] (eq. 19a)", search=(0.5, 1.0), max_rate=5.0
    )
    delta1: float = gain(
        0.05, 0.0, 1e3, "|e2| threshold of K_s(.) (eq. 19a)", scale="log", unit="rad/s", max_rate=1.0
    )
    eps2: float = gain(
        1.45, 0.0, 2.0, "exponent of alpha_2(.), in [1, 1.5] (eq. 19b)", search=(1.0, 1.5), max_rate=5.0
    )
    delta2: float = gain(
        0.12, 0.0, 1e3, "|∫e2| threshold of alpha_2(.) (eq. 19b)", scale="log", unit="rad", max_rate=1.0
    )

    def __post_init__(self) -> None:
        check_gains_in_range(self)  # types and declared ranges first: the checks below compare
        if not self.delta1 > 0.0:
            raise GainError(f"TVF-RISE delta1 = {self.delta1}: eq. 19a needs delta1 > 0")
        if not self.delta2 > 0.0:
            raise GainError(f"TVF-RISE delta2 = {self.delta2}: eq. 19b needs delta2 > 0")
        if not 0.5 <= self.eps1 <= 1.0:
            warn_gain(
                f"TVF-RISE eps1 = {self.eps1} outside [0.5, 1]: eq. 19a/20a (Theorem 3.1) assume"
                " it; eps1 > 1 makes K_s(.) unbounded"
            )
        if not 1.0 <= self.eps2 <= 1.5:
            warn_gain(f"TVF-RISE eps2 = {self.eps2} outside [1, 1.5]: eq. 19b/20b (Theorem 3.1) assume it")
        if self.alpha1 <= 0.5:
            warn_gain(f"TVF-RISE alpha1 = {self.alpha1} <= 1/2: eq. 34a needs alpha1 > 1/2")
        if self.alpha20 <= 0.5:
            warn_gain(
                f"TVF-RISE alpha20 = {self.alpha20} <= 1/2: with eps2 = 1 the law is RISE, which"
                " needs alpha2 > 1/2 (section 2, after eq. 14)"
            )
        # eq. 34b-34c with the worst case K_sm -> 0 (K_sm depends on ||e2||_inf, unknown here).
        ksm_hi, a2m = self.bound_ks_max(), self.bound_alpha2_min()
        zeta2 = 0.5 * (1.0 - ksm_hi * a2m + self.ks0 * a2m)
        zeta3 = 0.5 * (3.0 - ksm_hi * a2m - a2m)
        if zeta2 <= 0.0 or zeta3 <= 0.0:
            warn_gain(
                f"TVF-RISE gains give zeta2 = {zeta2:.3g}, zeta3 = {zeta3:.3g} (eq. 34b-34c with"
                " K_sm = 0): both must be > 0 for Theorem 3.1"
            )

    def bound_ks_max(self) -> float:
        """K_sM = k_s0 delta1^(eps1-1), the upper bound of eq. 20a (for eps1 <= 1)."""
        return self.ks0 * self.delta1 ** (self.eps1 - 1.0)

    def bound_alpha2_min(self) -> float:
        """alpha_2m = alpha_20 delta2^(eps2-1), the lower bound of eq. 20b (for eps2 >= 1)."""
        return self.alpha20 * self.delta2 ** (self.eps2 - 1.0)


PAPER_TVF_RISE = TVFRISEGains()
_P_ALPHA1, _P_KS0, _P_ALPHA20, _P_BETA, _P_EPS1, _P_DELTA1, _P_EPS2, _P_DELTA2 = range(8)


@njit(cache=True, inline="always")
def _ks(e2: float, ks0: float, eps1: float, delta1: float) -> float:
    a = abs(e2)
    if a > delta1:  # eq. 19a
        return ks0 * a ** (eps1 - 1.0)
    return ks0 * delta1 ** (eps1 - 1.0)


@njit(cache=True, inline="always")
def _alpha2(int_e2: float, alpha20: float, eps2: float, delta2: float) -> float:
    a = abs(int_e2)
    if a > delta2:  # eq. 19b
        return alpha20 * a ** (eps2 - 1.0)
    return alpha20 * delta2 ** (eps2 - 1.0)


@njit(cache=True)
def tvf_rise_reset(p, state, t, q_d, qd_d, qdd_d, q, qd):  # pragma: no cover - numba
    state[:, :] = 0.0
    state[rc.S_FIRST, 0] = 1.0
    for i in range(3):
        e2_0 = (qd_d[i] - qd[i]) + p[_P_ALPHA1] * (q_d[i] - q[i])  # eq. 5a at t0
        # (K_s(t0)+1) e2(0), eq. 18
        state[rc.S_P0, i] = (_ks(e2_0, p[_P_KS0], p[_P_EPS1], p[_P_DELTA1]) + 1.0) * e2_0


@njit(cache=True)
def tvf_rise_step(p, state, t, q_d, qd_d, qdd_d, q, qd, dt, tau, diag):  # pragma: no cover - numba
    first = state[rc.S_FIRST, 0] != 0.0
    state[rc.S_FIRST, 0] = 0.0
    h = 0.5 * dt
    alpha1, beta = p[_P_ALPHA1], p[_P_BETA]
    for i in range(3):
        e2 = (qd_d[i] - qd[i]) + alpha1 * (q_d[i] - q[i])  # eq. 5a
        sg = sgn(e2)
        if not first:
            state[rc.S_INT_E2, i] += h * (state[rc.S_E2_PREV, i] + e2)
        s = state[rc.S_INT_E2, i]
        ks1 = _ks(e2, p[_P_KS0], p[_P_EPS1], p[_P_DELTA1]) + 1.0  # K_s(.) + 1, eq. 19a
        g = (p[_P_KS0] + 1.0) * _alpha2(s, p[_P_ALPHA20], p[_P_EPS2], p[_P_DELTA2])  # eq. 19b
        ge2 = g * e2
        if not first:
            state[rc.S_INT_G, i] += h * (state[rc.S_GE2_PREV, i] + ge2)
            state[rc.S_INT_SGN, i] += beta * h * (state[rc.S_SGN_PREV, i] + sg)
        state[rc.S_GE2_PREV, i] = ge2
        # eq. 18
        tau[i] = ks1 * e2 - state[rc.S_P0, i] + state[rc.S_INT_G, i] + state[rc.S_INT_SGN, i]
        state[rc.S_E2_PREV, i] = e2
        state[rc.S_SGN_PREV, i] = sg
        diag[rc.D_E2, i] = e2
        diag[rc.D_INT_E2, i] = s
        diag[rc.D_GAIN_KS, i] = ks1
        diag[rc.D_GAIN_ALPHA, i] = g


def ks_gain(e2: np.ndarray, gains: TVFRISEGains = PAPER_TVF_RISE) -> np.ndarray:
    """K_s(e2) of eq. 19a, element-wise (the Python form, plots and checks)."""
    a = np.abs(np.asarray(e2, dtype=np.float64))
    return gains.ks0 * np.maximum(a, gains.delta1) ** (gains.eps1 - 1.0)


def alpha2_gain(int_e2: np.ndarray, gains: TVFRISEGains = PAPER_TVF_RISE) -> np.ndarray:
    """alpha_2(∫e2) of eq. 19b, element-wise (the Python form, plots and checks)."""
    a = np.abs(np.asarray(int_e2, dtype=np.float64))
    return gains.alpha20 * np.maximum(a, gains.delta2) ** (gains.eps2 - 1.0)


_DELTAS = (SetFromMeasured("delta1", "e2", 0.5), SetFromMeasured("delta2", "int_e2", 0.5))
_STEP5 = {  # the exponents within the paper's intervals, and the compromise with k_s0, alpha20
    "eps1": (0.5, 1.0, False),
    "eps2": (1.0, 1.5, False),
    "ks0": (0.01, 20.0, True),
    "alpha20": (0.5, 30.0, True),
}


class TVFRISE(rc.RISEFamily):
    """Time-varying feedback RISE, eq. 18 with the gains of eq. 19a-19b per joint."""

    name = "tvf_rise"
    Gains = TVFRISEGains
    diagnostics = rc.rise_diagnostics("K_s(e2) + 1 (eq. 19a)", "(k_s0 + 1) alpha_2(∫e2) (eq. 19b)")
    kernels = Kernels(reset=tvf_rise_reset, step=tvf_rise_step)
    # `hil tune`'s procedure: section 5.3.2, one stage per step. Step 4 is a computation:
    # delta1, delta2 = halves of (e2)max, (∫e2)max of the best gains so far; step 6 repeats
    # steps 4 and 5 once.
    tuning = (
        TuningStage(
            "s1",
            "5.3.2 (1)",
            "eps1 = eps2 = 1, alpha20 = 0, beta = 0",
            sets={"eps1": 1.0, "eps2": 1.0, "alpha20": 0.0, "beta": 0.0},
        ),
        TuningStage(
            "s2",
            "5.3.2 (2)",
            "increase alpha1 and k_s0 from (near) zero to an acceptable tracking",
            moves={"alpha1": (20.0, 3000.0, True), "ks0": (0.01, 20.0, True)},
            share=0.2,
            start={"alpha1": 20.0, "ks0": 0.01},
        ),
        TuningStage(
            "s3",
            "5.3.2 (3)",
            "increase alpha20, trade-off between alpha1, k_s0 and alpha20",
            moves={"alpha20": (0.5, 30.0, True), "alpha1": (20.0, 3000.0, True), "ks0": (0.01, 20.0, True)},
            share=0.2,
            start={"alpha20": 0.66},
        ),
        TuningStage("s4", "5.3.2 (4)", "delta1, delta2 = halves of (e2)max, (int e2)max", measure=_DELTAS),
        TuningStage(
            "s5",
            "5.3.2 (5)",
            "eps1 down in [0.5, 1], eps2 up in [1, 1.5], compromise with k_s0 and alpha20",
            moves=dict(_STEP5),
            share=0.2,
        ),
        TuningStage("s6a", "5.3.2 (6)->(4)", "repeat step 4 on the new best", measure=_DELTAS),
        TuningStage("s6b", "5.3.2 (6)->(5)", "repeat step 5", moves=dict(_STEP5), share=0.2),
        TuningStage(
            "s7",
            "5.3.2 (7)",
            "increase beta for a better index",
            moves={"beta": (0.0, 30.0, False)},
            share=0.2,
        ),
    )

    # The Python form (the reference the compiled one is tested against), vectorised per joint.
    def reset(self, t, q_d, qd_d, qdd_d, q, qd) -> None:
        g = self.gains
        e2_0 = (qd_d - qd) + g.alpha1 * (q_d - q)  # eq. 5a at t0
        rc.reset_state(self._state, (ks_gain(e2_0, g) + 1.0) * e2_0)  # (K_s(t0)+1) e2(0)

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt) -> None:
        g, st = self.gains, self._state
        first = st[rc.S_FIRST, 0] != 0.0
        st[rc.S_FIRST, 0] = 0.0
        e2 = (qd_d - qd) + g.alpha1 * (q_d - q)  # eq. 5a
        sg = np.sign(e2)
        if not first:
            st[rc.S_INT_E2] += 0.5 * dt * (st[rc.S_E2_PREV] + e2)
        ks1 = ks_gain(e2, g) + 1.0  # eq. 19a
        ga = (g.ks0 + 1.0) * alpha2_gain(st[rc.S_INT_E2], g)  # eq. 19b
        ge2 = ga * e2
        if not first:
            st[rc.S_INT_G] += 0.5 * dt * (st[rc.S_GE2_PREV] + ge2)
            st[rc.S_INT_SGN] += g.beta * 0.5 * dt * (st[rc.S_SGN_PREV] + sg)
        st[rc.S_GE2_PREV] = ge2
        self.tau[:] = ks1 * e2 - st[rc.S_P0] + st[rc.S_INT_G] + st[rc.S_INT_SGN]  # eq. 18
        st[rc.S_E2_PREV] = e2
        st[rc.S_SGN_PREV] = sg
        d = self.diag
        d[rc.D_E2] = e2
        d[rc.D_INT_E2] = st[rc.S_INT_E2]
        d[rc.D_GAIN_KS] = ks1
        d[rc.D_GAIN_ALPHA] = ga
