"""The law that `hil.science.fused_loop` calls as imported (zero torque): it keeps that file a
valid module; the loops that run come from its copies for real laws (`kernel_for`)."""

from numba import njit


@njit(cache=True)
def null_reset(p, state, t, q_d, qd_d, qdd_d, q, qd):  # pragma: no cover - numba
    pass


@njit(cache=True)
def null_step(p, state, t, q_d, qd_d, qdd_d, q, qd, dt, tau, diag):  # pragma: no cover - numba
    for i in range(3):
        tau[i] = 0.0
