"""A super-twisting sliding-mode law (Levant 1993) per joint, as an installable plugin of the
entry-point group `hil.controllers`: `pip install examples/plugin_super_twisting`, then
`[controller] kind = "super_twisting"`.

    s   = e1dot + lam e1                      (the sliding variable, e1 = q_d - q)
    tau = k1 |s|^(1/2) sgn(s) + k3 s + w,   dw/dt = k2 sgn(s)

(with the linear term k3 s of the "generalised" super-twisting, Moreno & Osorio 2008, which
damps the fast dynamics that the one-period delay of a sampled loop excites)

The integral w takes up gravity and the slow disturbances, as RISE's integral does. It has a
compiled form (numba) for the fast paths, and a Python form the tests check it against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.control.laws import Kernels, Law, Signal, gain


@dataclass(frozen=True)
class SuperTwistingGains:
    lam: float = gain(
        200.0, 1.0, 1e4, "slope of the sliding surface s = e1dot + lam e1", scale="log", unit="1/s"
    )
    k1: float = gain(1.0, 0.01, 100.0, "gain of |s|^(1/2) sgn(s)", scale="log", unit="N m s^0.5/rad^0.5")
    k2: float = gain(40.0, 0.1, 1e4, "gain of the integral of sgn(s)", scale="log", unit="N m/s")
    k3: float = gain(1.35, 0.0, 100.0, "linear gain on s", unit="N m s/rad")


@njit(cache=True)
def st_reset(p, state, t, q_d, qd_d, qdd_d, q, qd):  # pragma: no cover - numba
    state[:, :] = 0.0


@njit(cache=True)
def st_step(p, state, t, q_d, qd_d, qdd_d, q, qd, dt, tau, diag):  # pragma: no cover - numba
    lam, k1, k2, k3 = p[0], p[1], p[2], p[3]
    for i in range(3):
        s = (qd_d[i] - qd[i]) + lam * (q_d[i] - q[i])
        sg = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
        tau[i] = k1 * math.sqrt(abs(s)) * sg + k3 * s + state[0, i]
        state[0, i] += k2 * sg * dt  # w of the next sample
        diag[0, i] = s
        diag[1, i] = state[0, i]


class SuperTwisting(Law):
    name = "super_twisting"
    Gains = SuperTwistingGains
    diagnostics = (
        Signal("s", "rad/s", "sliding variable e1dot + lam e1"),
        Signal("w", "N m", "integral term k2 ∫sgn(s)"),
    )
    kernels = Kernels(reset=st_reset, step=st_step)

    def setup(self):
        self._state = np.zeros((1, 3))  # w per joint

    def kernel_state(self):
        return self._state

    def reset(self, t, q_d, qd_d, qdd_d, q, qd):
        self._state[:] = 0.0

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt):
        g = self.gains
        s = (qd_d - qd) + g.lam * (q_d - q)
        sg = np.sign(s)
        self.tau[:] = g.k1 * np.sqrt(np.abs(s)) * sg + g.k3 * s + self._state[0]
        self._state[0] += g.k2 * sg * dt
        self.diag[0] = s
        self.diag[1] = self._state[0]
