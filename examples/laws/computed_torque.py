"""Computed torque: the inverse dynamics of the robot model plus a PD on the joint error.

    tau = M(q) (qdd_d + kp e1 + kd e1dot) + C(q, qd) qd + G(q),   e1 = q_d - q

A law of ours' users would write: plain numpy against the public API (`hil.control.laws`)
and the model (`hil.robot.model`), no compiled form. Use it with

    [controller]
    kind = "examples/laws/computed_torque.py:ComputedTorque"
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.control.laws import Law, Signal, gain
from hil.robot import model


@dataclass(frozen=True)
class ComputedTorqueGains:
    kp: float = gain(1600.0, 1.0, 1e5, "stiffness of the error dynamics, wn^2", scale="log", unit="1/s^2")
    kd: float = gain(64.0, 0.1, 1e3, "damping of the error dynamics, 2 zeta wn", scale="log", unit="1/s")


class ComputedTorque(Law):
    name = "computed_torque"
    Gains = ComputedTorqueGains
    diagnostics = (
        Signal("v", "rad/s^2", "the commanded joint acceleration qdd_d + kp e1 + kd e1dot"),
        Signal("tau_model", "N m", "C(q, qd) qd + G(q), the model's share of the torque"),
    )

    def reset(self, t, q_d, qd_d, qdd_d, q, qd):
        pass  # no state

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt):
        g = self.gains
        v = qdd_d + g.kp * (q_d - q) + g.kd * (qd_d - qd)
        M, cqd, grav = model.dynamics_terms(self.params, q, qd)  # eq. 41 on [robot]
        self.tau[:] = M @ v + cqd + grav
        self.diag[0] = v
        self.diag[1] = cqd + grav
