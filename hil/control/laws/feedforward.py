"""A law plus the model's torque at the reference (eq. 41 on [robot]'s parameters): a wrapper
written against the same law API as the laws it wraps.

"gravity": tau = law + G(q_d) (PD with gravity compensation, Takegaki & Arimoto);
"inverse_dynamics": tau = law + M(q_d) qdd_d + C(q_d, qd_d) qd_d + G(q_d) (computed-torque
feedforward) with the reference's own acceleration qdd_d.

For control periods far from the paper's 1 ms (the software-emulated vcan guest holds tens
of ms, scripts/vcan-vm.sh). With the torque of sample k applied one period later, a PD is
stable only for kp dt^2 / J below about 0.15 and kd dt / J below about 1, and the RISE laws
not at all beyond about 12 ms here. Gains that soft leave gravity (0.72 N m per joint at the
start pose) and the reference's inertial torque to the model, or the joints sag 0.2-1 rad off
the reference. The inner law's gains are the wrapper's; its diagnostics are the inner law's
plus the feedforward torque.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.control.laws.api import GainError, Law, Signal

__all__ = ["FEEDFORWARDS", "FeedforwardGains", "ModelFeedforward"]

FEEDFORWARDS = ("none", "gravity", "inverse_dynamics")


@dataclass(frozen=True)
class FeedforwardGains:
    terms: str = field(
        default="gravity",
        metadata={"choices": FEEDFORWARDS[1:], "help": "G(q_d), or M qdd_d + C qd_d + G (eq. 41)"},
    )


class ModelFeedforward(Law):
    """`inner` + the model torque at the reference (see the module docstring)."""

    name = "feedforward"
    Gains = FeedforwardGains
    wraps = True

    def __init__(self, inner: Law, terms: str = "gravity", *, params: Any = None) -> None:
        from hil.robot import model

        if terms not in FEEDFORWARDS[1:]:
            raise GainError(f"feedforward {terms!r}: one of {list(FEEDFORWARDS[1:])}")
        if not isinstance(inner, Law):
            raise GainError(f"feedforward wraps a hil.control.laws.Law, got {type(inner).__name__}")
        self.inner = inner
        self.terms = terms
        self.name = f"{inner.name}+{terms}"  # type: ignore[misc]
        self.gains = inner.gains
        self.params = params if params is not None else inner.params
        if self.params is None:
            self.params = model.DeltaParams()
        self.diagnostics = (  # type: ignore[misc]
            *inner.diagnostics,
            Signal("tau_ff", "N m", f"model feedforward torque ({terms}, eq. 41)"),
        )
        self.tau = np.zeros(3)
        self.diag = np.full((len(self.diagnostics), 3), np.nan)
        self._packed = model._packed(self.params, "lumped")
        self._inv = model.inverse_dynamics_kernel
        self._zero = np.zeros(3)
        self._ff = np.zeros(3)
        self._gravity_only = terms == "gravity"
        self._inner_step = inner.fast_step()
        self._n_inner = len(inner.diagnostics)

    def reset(self, t, q_d, qd_d, qdd_d, q, qd) -> None:
        self.inner.reset(t, q_d, qd_d, qdd_d, q, qd)

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt) -> None:
        self._inner_step(t, q_d, qd_d, qdd_d, q, qd, dt)
        if self._gravity_only:
            st = self._inv(self._packed, q_d, self._zero, self._zero, self._ff)
        else:
            st = self._inv(self._packed, q_d, qd_d, qdd_d, self._ff)
        if st != 0:
            self._ff[:] = 0.0  # a reference outside the model's reach: the law alone
        np.add(self.inner.tau, self._ff, out=self.tau)
        self.diag[: self._n_inner] = self.inner.diag
        self.diag[self._n_inner] = self._ff

    def warmup(self) -> None:
        self.inner.warmup()
        z = np.zeros(3)
        self._inv(self._packed, z, z, z, np.zeros(3))

    def gains_dict(self) -> dict[str, Any]:
        return self.inner.gains_dict()

    def set_gains(self, gains: Any) -> None:
        self.inner.set_gains(gains)
        self.gains = self.inner.gains

    def declaration(self) -> dict[str, Any]:
        doc = self.inner.declaration()
        doc.update(name=self.name, wraps=self.inner.name, feedforward=self.terms, compiled=False)
        doc["diagnostics"] = [s.as_dict() for s in self.diagnostics]
        return doc

    def __repr__(self) -> str:
        return f"ModelFeedforward({self.inner!r}, terms={self.terms!r})"
