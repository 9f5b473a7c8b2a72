"""A joint PD baseline: tau = kp e1 + kd e1dot, e1 = q_d - q (eq. 42), e1dot from the measured
velocity. No integral, no robust term: the plain reference the RISE laws improve on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.control.laws.api import Kernels, Law, Signal, check_gains_in_range, gain

__all__ = ["PAPER_PD", "PD", "PDGains"]


@dataclass(frozen=True)
class PDGains:
    """Defaults: the linear part of the Table 2 RISE, kp = alpha1 (k_s+1), kd = k_s+1
    (section 5.3.1, step 2)."""

    kp: float = gain(486.0, 0.0, 1e6, "proportional gain", scale="log", unit="N m/rad", search=(1.0, 1e4))
    kd: float = gain(1.35, 0.0, 1e4, "derivative gain", scale="log", unit="N m s/rad", search=(0.01, 100.0))

    def __post_init__(self) -> None:
        check_gains_in_range(self)


PAPER_PD = PDGains()


@njit(cache=True)
def pd_reset(p, state, t, q_d, qd_d, qdd_d, q, qd):  # pragma: no cover - numba
    pass


@njit(cache=True)
def pd_step(p, state, t, q_d, qd_d, qdd_d, q, qd, dt, tau, diag):  # pragma: no cover - numba
    for i in range(3):
        e1dot = qd_d[i] - qd[i]
        tau[i] = p[0] * (q_d[i] - q[i]) + p[1] * e1dot
        diag[0, i] = e1dot


class PD(Law):
    """Joint PD baseline (no integral, no robust term)."""

    name = "pd"
    Gains = PDGains
    diagnostics = (Signal("e1dot", "rad/s", "qd_d - qd, the measured rate error"),)
    kernels = Kernels(reset=pd_reset, step=pd_step)

    def setup(self) -> None:
        self._state = np.zeros((1, 3))  # stateless: the compiled form's signature wants one

    def kernel_state(self) -> np.ndarray:
        return self._state

    def reset(self, t, q_d, qd_d, qdd_d, q, qd) -> None:
        pass

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt) -> None:
        g = self.gains
        e1dot = qd_d - qd
        self.tau[:] = g.kp * (q_d - q) + g.kd * e1dot
        self.diag[0] = e1dot
