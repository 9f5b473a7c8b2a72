"""Joint-space controllers: standard RISE (eq. 9), time-varying feedback RISE (eq. 18-19), PD.

All three act on the joint error of eq. 42, e1 = q_d - q, and its rate
e1dot = qd_d - qd taken from the *measured* velocity (no differentiation in the loop);
the combined error is e2 = e1dot + alpha1 e1 (eq. 5a).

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
causal one-step rules it is the only one that adds neither lag (forward rectangle,
I_k from samples up to k-1: a whole period of extra delay on the integral path) nor lead
(backward rectangle) to the integrator: its frequency response is that of 1/s with the
Tustin warp, second-order accurate. The order matters for eq. 18: S_k is updated first,
then alpha_2(S_k) gives g_k, so the integrand of I at sample k is evaluated with the
state of sample k, as the continuous law does. The first step after `reset` is t = 0:
all integrals are zero there (∫_0^0), and the -(K_s(t0)+1) e2(0) term cancels the
proportional term, so u(0) = 0 exactly (eq. 9 and 18).

Each step is O(1) and allocation-free: one numba kernel (`controller_step`) writes into
buffers allocated at construction. `Controller.step` returns a view of the torque buffer
(copy it if you keep it). The same kernel is callable from other numba code (the direct
closed loop of `hil.science.sim`) through `Controller.kernel_args()`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar

import numpy as np
from numba import njit

from hil.data.record import DIAG_E1, DIAG_E2, DIAG_GAIN_ALPHA, DIAG_GAIN_KS, DIAG_INT_E2, N_DIAG

__all__ = [
    "FEEDFORWARDS",
    "PAPER_PD",
    "PAPER_RISE",
    "PAPER_TVF_RISE",
    "PD",
    "RISE",
    "TVFRISE",
    "Controller",
    "Diagnostics",
    "GainError",
    "GainWarning",
    "ModelFeedforward",
    "PDGains",
    "RISEGains",
    "StaleKernelError",
    "TVFRISEGains",
    "alpha2_gain",
    "check_compiled_layout",
    "controller_step",
    "ks_gain",
    "make_controller",
    "warmup",
]


class GainError(ValueError):
    """A gain set that cannot be used (negative, non-finite, zero threshold, unknown name)."""


class GainWarning(UserWarning):
    """A gain set outside the range for which the paper's stability analysis holds."""


# Kernel kinds (the first parameter of `controller_step`).
KIND_PD = 0
KIND_RISE = 1
KIND_TVF_RISE = 2

# Rows of the per-joint state block (float64, shape (N_STATE, 3)).
_S_E2_0 = 0  # e2(0), latched at reset
_S_P0 = 1  # (K_s(t0)+1) e2(0): the initial-condition term of eq. 9 / 18
_S_E2_PREV = 2  # e2 of the previous sample
_S_GE2_PREV = 3  # g e2 of the previous sample (integrand of I)
_S_SGN_PREV = 4  # sgn e2 of the previous sample
_S_INT_E2 = 5  # S = ∫e2
_S_INT_G = 6  # I = ∫(k_s0+1) alpha_2(.) e2
_S_INT_SGN = 7  # B = ∫beta sgn(e2)
_S_FIRST = 8  # [0] = 1.0 until the first step after reset has run
N_STATE = 9

# The rows of the diagnostics block (float64, shape (N_DIAG, 3)) are the record's layout,
# `hil.data.record.DIAG_*`, which stores them. numba freezes these indices into the cached
# kernels, and its cache tracks only this file: `check_compiled_layout` (in `warmup`) catches a
# kernel compiled for another layout.


def _gain_field(default: float, lo: float, hi: float, help_: str) -> Any:
    return field(default=default, metadata={"range": (lo, hi), "help": help_})


def _check_finite_nonneg(obj: Any) -> None:
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise GainError(f"{type(obj).__name__}.{f.name} must be a number, got {v!r}")
        if not math.isfinite(v):
            raise GainError(f"{type(obj).__name__}.{f.name} must be finite, got {v!r}")
        if v < 0.0:
            raise GainError(f"{type(obj).__name__}.{f.name} = {v!r} is negative; gains are >= 0")


# One registry for every gain warning, at one fixed location: Python's "default" filter then
# shows a message once, however many copies of the gain set are built (the config loader
# builds it, then each dataclasses.replace of the config rebuilds it: the same warning used to
# be printed twice, once pointing into dataclasses.py). A changed filter (pytest.warns,
# catch_warnings) resets the registry, so each test still sees its warning.
_WARNING_REGISTRY: dict = {}


def _warn(msg: str) -> None:
    warnings.warn_explicit(
        msg, GainWarning, filename=__file__, lineno=0, module=__name__, registry=_WARNING_REGISTRY
    )


@dataclass(frozen=True)
class RISEGains:
    """Gains of the standard RISE law, eq. 9 (Table 2 defaults)."""

    alpha1: float = _gain_field(360.0, 0.0, 1e5, "e2 = e1dot + alpha1 e1 (eq. 5a) [1/s]")
    ks: float = _gain_field(0.35, 0.0, 1e3, "proportional gain on e2, (k_s+1) e2 (eq. 9)")
    alpha2: float = _gain_field(0.66, 0.0, 1e3, "integral gain, (k_s+1) alpha2 ∫e2 (eq. 9)")
    beta: float = _gain_field(1.5, 0.0, 1e3, "robust term beta ∫sgn(e2) (eq. 9) [N m/s]")

    def __post_init__(self) -> None:
        _check_finite_nonneg(self)
        # Section 2 (after eq. 14): the RISE analysis needs alpha1, alpha2 > 1/2.
        if self.alpha1 <= 0.5:
            _warn(f"RISE alpha1 = {self.alpha1} <= 1/2: eq. 14 (Xian et al.) needs alpha1 > 1/2")
        if self.alpha2 <= 0.5:
            _warn(f"RISE alpha2 = {self.alpha2} <= 1/2: eq. 14 (Xian et al.) needs alpha2 > 1/2")

    def as_array(self) -> np.ndarray:
        return np.array([self.alpha1, self.ks, self.alpha2, self.beta], dtype=np.float64)


@dataclass(frozen=True)
class TVFRISEGains:
    """Gains of the time-varying feedback RISE law, eq. 18-19 (Table 2 defaults)."""

    alpha1: float = _gain_field(450.0, 0.0, 1e5, "e2 = e1dot + alpha1 e1 (eq. 5a) [1/s]")
    ks0: float = _gain_field(0.35, 0.0, 1e3, "k_s0 of K_s(.) (eq. 19a)")
    alpha20: float = _gain_field(0.66, 0.0, 1e3, "alpha_20 of alpha_2(.) (eq. 19b)")
    beta: float = _gain_field(2.0, 0.0, 1e3, "robust term beta ∫sgn(e2) (eq. 18) [N m/s]")
    eps1: float = _gain_field(0.65, 0.0, 2.0, "exponent of K_s(.), in [0.5, 1] (eq. 19a)")
    delta1: float = _gain_field(0.05, 0.0, 1e3, "|e2| threshold of K_s(.) (eq. 19a) [rad/s]")
    eps2: float = _gain_field(1.45, 0.0, 2.0, "exponent of alpha_2(.), in [1, 1.5] (eq. 19b)")
    delta2: float = _gain_field(0.12, 0.0, 1e3, "|∫e2| threshold of alpha_2(.) (eq. 19b) [rad]")

    def __post_init__(self) -> None:
        _check_finite_nonneg(self)
        if self.delta1 <= 0.0:
            raise GainError(f"TVF-RISE delta1 = {self.delta1}: eq. 19a needs delta1 > 0")
        if self.delta2 <= 0.0:
            raise GainError(f"TVF-RISE delta2 = {self.delta2}: eq. 19b needs delta2 > 0")
        if not 0.5 <= self.eps1 <= 1.0:
            _warn(
                f"TVF-RISE eps1 = {self.eps1} outside [0.5, 1]: eq. 19a/20a (Theorem 3.1) assume"
                " it; eps1 > 1 makes K_s(.) unbounded"
            )
        if not 1.0 <= self.eps2 <= 1.5:
            _warn(f"TVF-RISE eps2 = {self.eps2} outside [1, 1.5]: eq. 19b/20b (Theorem 3.1) assume it")
        if self.alpha1 <= 0.5:
            _warn(f"TVF-RISE alpha1 = {self.alpha1} <= 1/2: eq. 34a needs alpha1 > 1/2")
        if self.alpha20 <= 0.5:
            _warn(
                f"TVF-RISE alpha20 = {self.alpha20} <= 1/2: with eps2 = 1 the law is RISE, which"
                " needs alpha2 > 1/2 (section 2, after eq. 14)"
            )
        # eq. 34b-34c with the worst case K_sm -> 0 (K_sm depends on ||e2||_inf, unknown here).
        ksm_hi, a2m = self.bound_ks_max(), self.bound_alpha2_min()
        zeta2 = 0.5 * (1.0 - ksm_hi * a2m + self.ks0 * a2m)
        zeta3 = 0.5 * (3.0 - ksm_hi * a2m - a2m)
        if zeta2 <= 0.0 or zeta3 <= 0.0:
            _warn(
                f"TVF-RISE gains give zeta2 = {zeta2:.3g}, zeta3 = {zeta3:.3g} (eq. 34b-34c with"
                " K_sm = 0): both must be > 0 for Theorem 3.1"
            )

    def bound_ks_max(self) -> float:
        """K_sM = k_s0 delta1^(eps1-1), the upper bound of eq. 20a (for eps1 <= 1)."""
        return self.ks0 * self.delta1 ** (self.eps1 - 1.0)

    def bound_alpha2_min(self) -> float:
        """alpha_2m = alpha_20 delta2^(eps2-1), the lower bound of eq. 20b (for eps2 >= 1)."""
        return self.alpha20 * self.delta2 ** (self.eps2 - 1.0)

    def as_array(self) -> np.ndarray:
        return np.array(
            [
                self.alpha1,
                self.ks0,
                self.alpha20,
                self.beta,
                self.eps1,
                self.delta1,
                self.eps2,
                self.delta2,
            ],
            dtype=np.float64,
        )


@dataclass(frozen=True)
class PDGains:
    """Joint PD baseline tau = kp e1 + kd e1dot. Defaults: the linear part of the Table 2
    RISE, kp = alpha1 (k_s+1), kd = k_s+1 (section 5.3.1, step 2)."""

    kp: float = _gain_field(486.0, 0.0, 1e6, "proportional gain [N m/rad]")
    kd: float = _gain_field(1.35, 0.0, 1e4, "derivative gain [N m s/rad]")

    def __post_init__(self) -> None:
        _check_finite_nonneg(self)

    def as_array(self) -> np.ndarray:
        return np.array([self.kp, self.kd], dtype=np.float64)


PAPER_RISE = RISEGains()
PAPER_TVF_RISE = TVFRISEGains()
PAPER_PD = PDGains()


# --------------------------------------------------------------------------- kernels


@njit(cache=True, inline="always")
def _sgn(x: float) -> float:
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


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
def controller_reset(
    kind: int,
    p: np.ndarray,
    q_d0: np.ndarray,
    qd_d0: np.ndarray,
    q0: np.ndarray,
    qd0: np.ndarray,
    state: np.ndarray,
) -> None:
    """Zero the integrals and latch e2(0) and the initial-condition term of eq. 9 / 18."""
    state[:, :] = 0.0
    state[_S_FIRST, 0] = 1.0
    if kind == KIND_PD:
        return
    alpha1 = p[0]
    for i in range(3):
        e2_0 = (qd_d0[i] - qd0[i]) + alpha1 * (q_d0[i] - q0[i])  # eq. 5a at t0
        state[_S_E2_0, i] = e2_0
        if kind == KIND_RISE:
            state[_S_P0, i] = (p[1] + 1.0) * e2_0  # (k_s+1) e2(0), eq. 9
        else:
            state[_S_P0, i] = (_ks(e2_0, p[1], p[4], p[5]) + 1.0) * e2_0  # (K_s(t0)+1) e2(0)


@njit(cache=True)
def controller_step(
    kind: int,
    p: np.ndarray,
    q_d: np.ndarray,
    qd_d: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    dt: float,
    state: np.ndarray,
    tau: np.ndarray,
    diag: np.ndarray,
) -> None:
    """One control step: writes tau (3,) and diag (N_DIAG, 3) = e1, e2, ∫e2, gain_ks, gain_alpha."""
    first = state[_S_FIRST, 0] != 0.0
    state[_S_FIRST, 0] = 0.0
    h = 0.5 * dt
    for i in range(3):
        e1 = q_d[i] - q[i]  # eq. 42
        e1dot = qd_d[i] - qd[i]  # measured velocity, no differentiation
        if kind == KIND_PD:
            tau[i] = p[0] * e1 + p[1] * e1dot
            diag[DIAG_E1, i] = e1
            diag[DIAG_E2, i] = e1dot + (p[0] / p[1] if p[1] > 0.0 else 0.0) * e1
            diag[DIAG_INT_E2, i] = 0.0
            diag[DIAG_GAIN_KS, i] = p[1]
            diag[DIAG_GAIN_ALPHA, i] = 0.0
            continue
        alpha1 = p[0]
        beta = p[3]
        e2 = e1dot + alpha1 * e1  # eq. 5a
        sg = _sgn(e2)
        if kind == KIND_RISE:
            ks1 = p[1] + 1.0
            g = ks1 * p[2]  # (k_s+1) alpha2, constant
            if not first:
                state[_S_INT_E2, i] += h * (state[_S_E2_PREV, i] + e2)
                state[_S_INT_SGN, i] += beta * h * (state[_S_SGN_PREV, i] + sg)
            s = state[_S_INT_E2, i]
            # eq. 9: (k_s+1) e2 - (k_s+1) e2(0) + (k_s+1) alpha2 ∫e2 + beta ∫sgn(e2)
            tau[i] = ks1 * e2 - state[_S_P0, i] + g * s + state[_S_INT_SGN, i]
        else:
            if not first:
                state[_S_INT_E2, i] += h * (state[_S_E2_PREV, i] + e2)
            s = state[_S_INT_E2, i]
            ks1 = _ks(e2, p[1], p[4], p[5]) + 1.0  # K_s(.) + 1, eq. 19a
            g = (p[1] + 1.0) * _alpha2(s, p[2], p[6], p[7])  # (k_s0+1) alpha_2(.), eq. 19b
            ge2 = g * e2
            if not first:
                state[_S_INT_G, i] += h * (state[_S_GE2_PREV, i] + ge2)
                state[_S_INT_SGN, i] += beta * h * (state[_S_SGN_PREV, i] + sg)
            state[_S_GE2_PREV, i] = ge2
            # eq. 18
            tau[i] = ks1 * e2 - state[_S_P0, i] + state[_S_INT_G, i] + state[_S_INT_SGN, i]
        state[_S_E2_PREV, i] = e2
        state[_S_SGN_PREV, i] = sg
        diag[DIAG_E1, i] = e1
        diag[DIAG_E2, i] = e2
        diag[DIAG_INT_E2, i] = s
        diag[DIAG_GAIN_KS, i] = ks1
        diag[DIAG_GAIN_ALPHA, i] = g


# --------------------------------------------------------------------------- classes


class Diagnostics:
    """Per-step diagnostics, views into one (N_DIAG, 3) buffer that every step overwrites."""

    __slots__ = ("buf", "e1", "e2", "gain_alpha", "gain_ks", "int_e2")

    def __init__(self) -> None:
        self.buf = np.zeros((N_DIAG, 3))
        self.e1 = self.buf[DIAG_E1]  # q_d - q [rad], eq. 42
        self.e2 = self.buf[DIAG_E2]  # eq. 5a [rad/s]
        self.int_e2 = self.buf[DIAG_INT_E2]  # ∫e2 [rad]
        self.gain_ks = self.buf[DIAG_GAIN_KS]  # K_s(.) + 1 (eq. 19a); k_s + 1 for RISE
        self.gain_alpha = self.buf[DIAG_GAIN_ALPHA]  # (k_s0+1) alpha_2(.) (eq. 19b)


class Controller:
    """A stateful joint controller. `reset` then `step` once per control period."""

    kind: ClassVar[int]
    name: ClassVar[str]

    def __init__(self, gains: Any) -> None:
        self.gains = gains
        self._p = gains.as_array()
        self._state = np.zeros((N_STATE, 3))
        self._tau = np.zeros(3)
        self.diag = Diagnostics()
        self._ready = False

    def reset(self, q_d0: np.ndarray, qd_d0: np.ndarray, q0: np.ndarray, qd0: np.ndarray) -> None:
        """Start a run at t0: zero the integrals and latch e2(0) from these samples.

        For u(0) = 0 the first `step` must be called with the same samples (t = t0)."""
        vecs = [np.ascontiguousarray(v, dtype=np.float64) for v in (q_d0, qd_d0, q0, qd0)]
        for name, v in zip(("q_d0", "qd_d0", "q0", "qd0"), vecs, strict=True):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{self.name}.reset: {name} must be a finite 3-vector, got {v!r}")
        controller_reset(self.kind, self._p, *vecs, self._state)
        self._tau[:] = 0.0
        self._ready = True

    def step(self, q_d: np.ndarray, qd_d: np.ndarray, q: np.ndarray, qd: np.ndarray, dt: float) -> np.ndarray:
        """Torque [N m] for this sample (a view of an internal buffer). dt: time since the
        previous sample [s] (unused by the first step after reset, which is t0)."""
        if not self._ready:
            raise RuntimeError(f"{self.name}.step called before reset")
        if not dt > 0.0:
            raise ValueError(f"{self.name}.step: dt must be > 0, got {dt!r}")
        controller_step(self.kind, self._p, q_d, qd_d, q, qd, dt, self._state, self._tau, self.diag.buf)
        return self._tau

    def kernel_reset(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`kernel_args()` for a compiled loop that calls `controller_reset` itself (it knows
        the first sample only inside the loop): the torque buffer is zeroed as `reset` does,
        and `step` may follow once the loop has returned."""
        self._tau[:] = 0.0
        self._ready = True
        return self.kernel_args()

    def kernel_args(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(kind, params, state, tau, diag) for calling `controller_reset`/`controller_step`
        from numba code; the buffers are this object's own, so `.diag` stays current."""
        return self.kind, self._p, self._state, self._tau, self.diag.buf

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.gains!r})"


class RISE(Controller):
    """Standard RISE, eq. 9."""

    kind = KIND_RISE
    name = "rise"

    def __init__(self, gains: RISEGains = PAPER_RISE) -> None:
        if not isinstance(gains, RISEGains):
            raise GainError(f"RISE needs RISEGains, got {type(gains).__name__}")
        super().__init__(gains)


class TVFRISE(Controller):
    """Time-varying feedback RISE, eq. 18 with the gains of eq. 19a-19b per joint."""

    kind = KIND_TVF_RISE
    name = "tvf_rise"

    def __init__(self, gains: TVFRISEGains = PAPER_TVF_RISE) -> None:
        if not isinstance(gains, TVFRISEGains):
            raise GainError(f"TVFRISE needs TVFRISEGains, got {type(gains).__name__}")
        super().__init__(gains)


class PD(Controller):
    """Joint PD baseline (no integral, no robust term)."""

    kind = KIND_PD
    name = "pd"

    def __init__(self, gains: PDGains = PAPER_PD) -> None:
        if not isinstance(gains, PDGains):
            raise GainError(f"PD needs PDGains, got {type(gains).__name__}")
        super().__init__(gains)


FEEDFORWARDS = ("none", "gravity", "inverse_dynamics")


class ModelFeedforward(Controller):
    """A law plus a model torque at the reference (eq. 41 on [robot]'s parameters):
    "gravity", tau = law + G(q_d) (PD with gravity compensation, Takegaki & Arimoto), or
    "inverse_dynamics", tau = law + M(q_d) qdd_d + C(q_d, qd_d) qd_d + G(q_d) (computed-torque
    feedforward), qdd_d the backward difference of qd_d over the period (0 at the first step).

    For control periods far from the paper's 1 ms (the software-emulated vcan guest holds tens
    of ms, scripts/vcan-vm.sh). With the torque of sample k applied one period later, a PD is
    stable only for kp dt^2 / J below about 0.15 and kd dt / J below about 1, and the RISE
    laws not at all beyond about 12 ms here (their k_s + 1 >= 1 is kd dt / J > 0.7). Gains
    that soft leave gravity (0.72 N m per joint at the start pose) and the reference's
    inertial torque to the model, or the joints sag 0.2-1 rad off the reference. The law's own
    state, diagnostics and gains are the inner law's."""

    def __init__(self, law: Controller, params: Any, terms: str = "gravity") -> None:
        from hil.robot import model

        if terms not in FEEDFORWARDS[1:]:
            raise GainError(f"feedforward {terms!r}: one of {list(FEEDFORWARDS[1:])}")
        self.law = law
        self.terms = terms
        self._gravity_only = terms == "gravity"
        self.kind = law.kind
        self.name = f"{law.name}+{terms}"
        self.gains = law.gains
        self.diag = law.diag
        self._packed = model._packed(params, "lumped")
        self._inv = model.inverse_dynamics_kernel
        self._zero = np.zeros(3)
        self._qd_prev = np.zeros(3)
        self._qdd = np.zeros(3)
        self._ff = np.zeros(3)
        self._tau = np.zeros(3)
        self._first = True

    def reset(self, q_d0: np.ndarray, qd_d0: np.ndarray, q0: np.ndarray, qd0: np.ndarray) -> None:
        self.law.reset(q_d0, qd_d0, q0, qd0)
        self._tau[:] = 0.0
        self._first = True

    def step(self, q_d: np.ndarray, qd_d: np.ndarray, q: np.ndarray, qd: np.ndarray, dt: float) -> np.ndarray:
        tau = self.law.step(q_d, qd_d, q, qd, dt)
        if self._gravity_only:
            st = self._inv(self._packed, q_d, self._zero, self._zero, self._ff)
        else:
            if self._first:
                self._qdd[:] = 0.0
            else:
                np.subtract(qd_d, self._qd_prev, out=self._qdd)
                self._qdd /= dt
            st = self._inv(self._packed, q_d, qd_d, self._qdd, self._ff)
        self._qd_prev[:] = qd_d
        self._first = False
        if st != 0:
            self._ff[:] = 0.0  # a reference outside the model's reach: the law alone
        np.add(tau, self._ff, out=self._tau)
        return self._tau

    def kernel_reset(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        raise TypeError("ModelFeedforward runs in Python loops only (its step adds the model torque)")

    kernel_args = kernel_reset

    def __repr__(self) -> str:
        return f"ModelFeedforward({self.law!r}, terms={self.terms!r})"


_KINDS: dict[str, tuple[type[Controller], Any]] = {
    "rise": (RISE, PAPER_RISE),
    "tvf_rise": (TVFRISE, PAPER_TVF_RISE),
    "pd": (PD, PAPER_PD),
}


def make_controller(kind: str, **overrides: float) -> Controller:
    """A controller by name ('rise', 'tvf_rise' / 'tvf-rise', 'pd') with the Table 2
    preset, any gain overridden by keyword (e.g. make_controller('rise', beta=0))."""
    key = kind.strip().lower().replace("-", "_")
    if key == "tvfrise":
        key = "tvf_rise"
    if key not in _KINDS:
        raise GainError(f"unknown controller {kind!r}; choose one of {sorted(_KINDS)}")
    cls, preset = _KINDS[key]
    names = {f.name for f in fields(preset)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise GainError(f"{key}: unknown gain(s) {unknown}; valid: {sorted(names)}")
    return cls(replace(preset, **overrides) if overrides else preset)


# --------------------------------------------------------------------------- helpers


def ks_gain(e2: np.ndarray, gains: TVFRISEGains = PAPER_TVF_RISE) -> np.ndarray:
    """K_s(e2) of eq. 19a, element-wise (for plots and checks; not the hot path)."""
    a = np.abs(np.asarray(e2, dtype=np.float64))
    return gains.ks0 * np.maximum(a, gains.delta1) ** (gains.eps1 - 1.0)


def alpha2_gain(int_e2: np.ndarray, gains: TVFRISEGains = PAPER_TVF_RISE) -> np.ndarray:
    """alpha_2(∫e2) of eq. 19b, element-wise (for plots and checks; not the hot path)."""
    a = np.abs(np.asarray(int_e2, dtype=np.float64))
    return gains.alpha20 * np.maximum(a, gains.delta2) ** (gains.eps2 - 1.0)


class StaleKernelError(RuntimeError):
    """A cached kernel does not do what its source says (compiled for another layout)."""


def check_compiled_layout() -> None:
    """Run each kind's kernels compiled and as Python source on the same samples and refuse
    a difference: numba's cache would keep a kernel compiled with other diagnostics rows after
    a change of `hil.data.record.DIAG_FIELDS` (it checks this file's date only)."""
    q_d = np.array([0.1, -0.2, 0.3])
    qd_d = np.array([0.5, 0.0, -0.5])
    q = np.array([0.02, 0.01, -0.03])
    qd = np.array([0.1, 0.2, 0.3])
    for ctl in (RISE(), TVFRISE(), PD()):
        out = []
        for reset, step in (
            (controller_reset, controller_step),
            (controller_reset.py_func, controller_step.py_func),
        ):
            state = np.zeros((N_STATE, 3))
            tau = np.zeros(3)
            diag = np.zeros((N_DIAG, 3))
            reset(ctl.kind, ctl._p, q_d, qd_d, q, qd, state)
            step(ctl.kind, ctl._p, q_d, qd_d, q, qd, 1e-3, state, tau, diag)
            step(ctl.kind, ctl._p, q_d, qd_d, 0.5 * q, qd, 1e-3, state, tau, diag)
            out.append(np.concatenate([tau[None], diag, state]))
        if not np.allclose(out[0], out[1], rtol=1e-9, atol=1e-12):
            raise StaleKernelError(
                f"the compiled {ctl.name} kernel differs from its source (numba cache of "
                f"{__file__} made for another diagnostics layout): delete its __pycache__"
            )


def warmup() -> None:
    """Compile (or load from cache) the kernels for every kind, off the control path, and
    check that the cached ones match the source (`check_compiled_layout`)."""
    z = np.zeros(3)
    ro = np.zeros(3)
    ro.flags.writeable = False  # rows of a tabulated Reference are read-only
    for ctl in (RISE(), TVFRISE(), PD()):
        ctl.reset(z, z, z, z)
        ctl.step(z, z, z, z, 1e-3)
        ctl.step(ro, ro, z, z, 1e-3)
    check_compiled_layout()
