"""What the two RISE laws share: the error of eq. 5a, the trapezoidal integrals and the state
layout of their compiled form (one (N_STATE, 3) float64 block per law object).

Discretisation (control period dt, passed to every step; nothing reads a clock here)
-----------------------------------------------------------------------------------
The continuous laws hold three integrals: S = ∫e2 (it feeds alpha_2(.) in eq. 19b),
I = ∫(k_s0+1) alpha_2(.) e2 (the integral action of eq. 18; for RISE it is simply
(k_s+1) alpha_2 S) and B = ∫beta sgn(e2). All three use the trapezoidal rule:

    S_k = S_{k-1} + dt_k/2 (e2_{k-1} + e2_k)
    I_k = I_{k-1} + dt_k/2 (g_{k-1} e2_{k-1} + g_k e2_k),   g_k = (k_s0+1) alpha_2(S_k)
    B_k = B_{k-1} + beta dt_k/2 (sgn e2_{k-1} + sgn e2_k)

Why the trapezoid: it is causal here -- the torque of cycle k uses the samples of cycles
0..k only, and sample k is already measured when the torque is computed -- and among the
causal one-step rules it is the only one that adds neither lag (forward rectangle: a whole
period of extra delay on the integral path) nor lead (backward rectangle) to the
integrator. The order matters for eq. 18: S_k is updated first, then alpha_2(S_k) gives g_k,
so the integrand of I at sample k is evaluated with the state of sample k, as the continuous
law does. The first step after `reset` is t = 0: all integrals are zero there (∫_0^0), and
the -(K_s(t0)+1) e2(0) term cancels the proportional term, so u(0) = 0 exactly (eq. 9, 18).

Errors follow the paper's joint-space choice: e1 = q_d - q (eq. 42), e2 = e1dot + alpha1 e1
(eq. 5a) from the measured velocity (no differentiation in the loop).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.control.laws.api import Law, Signal

# Rows of the per-joint state block (float64, shape (N_STATE, 3)).
S_P0 = 0  # (K_s(t0)+1) e2(0): the initial-condition term of eq. 9 / 18
S_E2_PREV = 1  # e2 of the previous sample
S_GE2_PREV = 2  # g e2 of the previous sample (integrand of I)
S_SGN_PREV = 3  # sgn e2 of the previous sample
S_INT_E2 = 4  # S = ∫e2
S_INT_G = 5  # I = ∫(k_s0+1) alpha_2(.) e2
S_INT_SGN = 6  # B = ∫beta sgn(e2)
S_FIRST = 7  # [0] = 1.0 until the first step after reset has run
N_STATE = 8

# The diagnostics both laws declare, in this order (rows of Law.diag).
D_E2, D_INT_E2, D_GAIN_KS, D_GAIN_ALPHA = range(4)


def rise_diagnostics(ks_help: str, alpha_help: str) -> tuple[Signal, ...]:
    return (
        Signal("e2", "rad/s", "e2 = e1dot + alpha1 e1 (eq. 5a)"),
        Signal("int_e2", "rad", "∫e2, the argument of alpha_2(.) (eq. 19b)"),
        Signal("gain_ks", "1", ks_help, role="gain", against="e2"),
        Signal("gain_alpha", "1/s", alpha_help, role="gain", against="int_e2"),
    )


@njit(cache=True, inline="always")
def sgn(x: float) -> float:
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


class RISEFamily(Law):
    """What RISE and TVF-RISE share: the (N_STATE, 3) state block of both forms."""

    def setup(self) -> None:
        self._state = np.zeros((N_STATE, 3))

    def kernel_state(self) -> np.ndarray:
        return self._state

    def start_from(self, tau_now: np.ndarray) -> bool:
        """Bumpless: the initial-condition term (K_s(t0)+1) e2(0) of eq. 9 / 18 is the
        constant of the integral action; lowered by `tau_now`, the law's first torque u(t0) is
        `tau_now` instead of 0, and its integrals go on from there."""
        self._state[S_P0] -= tau_now
        return True


def reset_state(state: np.ndarray, p0: np.ndarray) -> None:
    """Python form: zero the integrals, latch the initial-condition term."""
    state[:, :] = 0.0
    state[S_P0] = p0
    state[S_FIRST, 0] = 1.0
