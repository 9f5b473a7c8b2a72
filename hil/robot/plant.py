"""The virtual Delta plant: rigid-body dynamics at a fine step inside each control period.

What a real drive and robot do over one period [t_k, t_k+1), and what this models:
- the commanded torque is saturated at the motor limit and held constant (zero-order hold);
  optionally the drive's current loop has a finite bandwidth: a first-order torque lag
  tau_act' = (tau_cmd - tau_act) / T (`current_loop_lag_s` = T, 0: off);
- the robot moves by the dynamics of `hil.robot.model` (eq. 41) -- forearms as two lumped
  halves (the paper's model) or as uniform rods (`forearm = "rod"`) -- with optional joint
  friction tau_f = b qd + (c + s exp(-(qd / v_s)^2)) tanh(qd / v_c) (Coulomb, viscous,
  Stribeck; each parameter shared or per joint), integrated by classical RK4 at a fine step;
- the encoder reports position in whole counts and velocity in whole multiples of a
  resolution (counts/s, as on the wire), with optional seeded Gaussian noise before the
  rounding.

Every fidelity option is off by default: the default plant is the paper's model, bit for bit.

The CAN emulator (`sim_target`) wraps this object: it calls `advance(tau, dt)` with the
period it measured (dt may vary in realtime mode) and `measure_counts(...)` for its TPDO.
No allocation in the hot path: state and noise buffers are allocated up front, the
integration is one numba kernel call.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np
from numba import njit

from hil.robot import model
from hil.robot.model import DeltaParams

__all__ = ["DeltaPlant", "PlantError", "PlantOptions", "warmup"]

_NOISE_BLOCK = 4096  # measurements per refill of the noise buffer


class PlantError(ValueError):
    """Bad plant options or input, or a plant state the model cannot represent."""


def _meta(lo: float, hi: float, help_: str) -> dict:
    return {"range": (lo, hi), "help": help_}


# Friction fields: one number shared by the three joints, or three numbers, one per joint.
PER_JOINT_FIELDS = (
    "viscous_nms",
    "coulomb_nm",
    "coulomb_smoothing_radps",
    "stribeck_nm",
    "stribeck_velocity_radps",
)


@dataclass(frozen=True)
class PlantOptions:
    substeps: int = field(
        default=4,
        metadata=_meta(1, 1000, "RK4 steps per nominal period; a longer dt takes more steps"),
    )
    period_s: float = field(
        default=1e-3, metadata=_meta(1e-5, 0.1, "nominal control period the substeps refer to")
    )
    integrator: str = field(
        default="rk4", metadata={"choices": ("rk4",), "help": "integration rule (classical RK4)"}
    )
    forearm: Literal["lumped", "rod"] = field(
        default="lumped",
        metadata={
            "choices": model.FOREARM_MODELS,
            "help": "forearm model: 'lumped' (two point halves, m_f l^2/4 about the centre; the "
            "paper's) or 'rod' (uniform rods, m_f l^2/12)",
        },
    )
    viscous_nms: float | tuple[float, float, float] = field(
        default=0.0, metadata=_meta(0.0, 100.0, "viscous joint friction b [N m s/rad]")
    )
    coulomb_nm: float | tuple[float, float, float] = field(
        default=0.0, metadata=_meta(0.0, 100.0, "Coulomb joint friction c [N m]")
    )
    coulomb_smoothing_radps: float | tuple[float, float, float] = field(
        default=0.01,
        metadata=_meta(1e-5, 10.0, "velocity scale v_c of the tanh Coulomb model [rad/s]"),
    )
    stribeck_nm: float | tuple[float, float, float] = field(
        default=0.0,
        metadata=_meta(0.0, 100.0, "Stribeck: breakaway torque above Coulomb at rest s [N m]; 0: off"),
    )
    stribeck_velocity_radps: float | tuple[float, float, float] = field(
        default=0.1, metadata=_meta(1e-4, 100.0, "Stribeck velocity v_s of exp(-(qd/v_s)^2) [rad/s]")
    )
    current_loop_lag_s: float = field(
        default=0.0,
        metadata=_meta(
            0.0, 0.1, "drive current loop: time constant T of the first-order torque lag [s]; 0: off"
        ),
    )
    encoder_counts_per_rev: int = field(
        default=2**20, metadata=_meta(4, 2**31, "encoder increments per motor revolution")
    )
    velocity_resolution_counts_s: int = field(
        default=1, metadata=_meta(1, 10**7, "velocity quantum [counts/s] (wire: INT32 counts/s)")
    )
    position_noise_counts: float = field(
        default=0.0, metadata=_meta(0.0, 1e6, "std of position noise [counts], before rounding")
    )
    velocity_noise_counts_s: float = field(
        default=0.0, metadata=_meta(0.0, 1e9, "std of velocity noise [counts/s], before rounding")
    )
    seed: int = field(default=0, metadata=_meta(0, 2**63 - 1, "seed of the measurement noise"))
    torque_limit_nm: float | None = field(
        default=None,
        metadata=_meta(1e-6, 1000.0, "motor torque saturation [N m]; None: from DeltaParams"),
    )
    q_min_rad: float = field(
        default=-1.2,
        metadata=_meta(-math.pi, math.pi, "lower end of the rear-arm range (ASSUMED stops) [rad]"),
    )
    q_max_rad: float = field(
        default=1.9,
        metadata=_meta(-math.pi, math.pi, "upper end of the rear-arm range (ASSUMED stops) [rad]"),
    )
    min_parallel_margin: float = field(
        default=0.02,
        metadata=_meta(0.0, 0.5, "fail before the forearms get this close to coplanar"),
    )
    max_speed_radps: float = field(
        default=200.0, metadata=_meta(1.0, 1e4, "fail above this joint speed (runaway) [rad/s]")
    )
    max_dt_s: float = field(default=0.1, metadata=_meta(1e-5, 10.0, "longest dt that advance() accepts [s]"))

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if "choices" in f.metadata:
                if v not in f.metadata["choices"]:
                    raise PlantError(f"PlantOptions.{f.name} = {v!r}; choose one of {f.metadata['choices']}")
                continue
            if f.name == "torque_limit_nm" and v is None:
                continue
            if f.name in PER_JOINT_FIELDS and isinstance(v, tuple | list):
                if len(v) != 3:
                    raise PlantError(
                        f"PlantOptions.{f.name} must be one number or three (one per joint), got {v!r}"
                    )
                lo, hi = f.metadata["range"]
                for x in v:
                    if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(x):
                        raise PlantError(f"PlantOptions.{f.name} must hold finite numbers, got {v!r}")
                    if not lo <= x <= hi:
                        raise PlantError(f"PlantOptions.{f.name} = {v!r}: {x!r} is outside [{lo}, {hi}]")
                object.__setattr__(self, f.name, tuple(float(x) for x in v))
                continue
            is_int_field = f.type in ("int", int)
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise PlantError(f"PlantOptions.{f.name} must be a number, got {v!r}")
            if is_int_field and not isinstance(v, numbers.Integral):
                raise PlantError(f"PlantOptions.{f.name} must be an integer, got {v!r}")
            if not math.isfinite(v):
                raise PlantError(f"PlantOptions.{f.name} must be finite, got {v!r}")
            lo, hi = f.metadata["range"]
            if not lo <= v <= hi:
                raise PlantError(f"PlantOptions.{f.name} = {v!r} is outside [{lo}, {hi}]")
        if not self.q_min_rad < self.q_max_rad:
            raise PlantError(
                f"PlantOptions.q_min_rad = {self.q_min_rad} must be below q_max_rad = {self.q_max_rad}"
            )


@njit(cache=True)
def _saturate_kernel(tau_cmd, limit, out):
    """Clip to +-limit. Returns 1 if any joint saturated, -1 if tau is not finite."""
    sat = 0
    for i in range(3):
        t = tau_cmd[i]
        if not math.isfinite(t):
            return -1
        if t > limit:
            t = limit
            sat = 1
        elif t < -limit:
            t = -limit
            sat = 1
        out[i] = t
    return sat


@njit(cache=True)
def _measure_kernel(q, qd, counts_per_rad, vres, pos_std, vel_std, noise, k, out_pos, out_vel, out_q, out_qd):
    """Encoder readings in counts and counts/s (int64) and the same in SI; uses noise[k:k+6]."""
    rad_per_count = 1.0 / counts_per_rad
    for i in range(3):
        pc = np.int64(np.floor(q[i] * counts_per_rad + pos_std * noise[k + i] + 0.5))
        vq = (qd[i] * counts_per_rad + vel_std * noise[k + 3 + i]) / vres
        vc = np.int64(np.floor(vq + 0.5)) * vres
        out_pos[i] = pc
        out_vel[i] = vc
        out_q[i] = pc * rad_per_count
        out_qd[i] = vc * rad_per_count


class DeltaPlant:
    """Rigid-body Delta robot with saturation, friction, encoder quantisation and noise."""

    def __init__(self, params: DeltaParams, options: PlantOptions | None = None) -> None:
        if not isinstance(params, DeltaParams):
            raise PlantError(f"params must be a DeltaParams, got {type(params).__name__}")
        options = PlantOptions() if options is None else options
        if not isinstance(options, PlantOptions):
            raise PlantError(f"options must be a PlantOptions, got {type(options).__name__}")
        self.params = params
        self.options = options
        self._p = params.as_array(options.forearm)
        self._tau_limit = float(
            params.torque_limit_nm if options.torque_limit_nm is None else options.torque_limit_nm
        )
        self._h_nominal = options.period_s / options.substeps
        # RK4 is stable for real eigenvalues down to -2.78/h. The stiffest friction mode has
        # rate (b + (c + s) / v_c) / I_min, with M >= I_min 1: I_b for lumped forearms; for rods
        # the coupling term is indefinite, but T_rod >= m_f/12 (|v_E|^2 + |v_P|^2) per forearm,
        # so M >= (I_m + m_b L^2/3 + m_f L^2/12) 1. Refuse options that would blow up.
        i_min = float(self._p[model.P_IB])
        if options.forearm == "rod":
            i_min -= 0.25 * params.forearm_mass_kg * params.rear_arm_length_m**2
        self._friction = np.zeros((3, model.N_FRICTION))
        self._friction[:, model.F_VISCOUS] = options.viscous_nms
        self._friction[:, model.F_COULOMB] = options.coulomb_nm
        self._friction[:, model.F_SMOOTH] = options.coulomb_smoothing_radps
        self._friction[:, model.F_STRIBECK] = options.stribeck_nm
        self._friction[:, model.F_STRIBECK_V] = options.stribeck_velocity_radps
        fr = self._friction
        slope = fr[:, model.F_COULOMB] + fr[:, model.F_STRIBECK]
        rate = float(np.max(fr[:, model.F_VISCOUS] + slope / fr[:, model.F_SMOOTH])) / i_min
        if rate * self._h_nominal > 2.0:
            raise PlantError(
                f"friction too stiff for the step: (b + (c+s)/v_c)/I_b = {rate:.4g} 1/s times "
                f"h = {self._h_nominal:.3g} s is {rate * self._h_nominal:.3g} > 2 (RK4 "
                "stability); raise substeps or coulomb_smoothing_radps"
            )
        self._counts_per_rad = options.encoder_counts_per_rev / (2.0 * math.pi)
        self._vres = int(options.velocity_resolution_counts_s)
        self._q = np.zeros(3)
        self._qd = np.zeros(3)
        self._tau_applied = np.zeros(3)  # the saturated command, held over the period
        self._tau_actual = np.zeros(3)  # the motor's torque (the current loop's state)
        self._lag_s = float(options.current_loop_lag_s)
        self._work = np.zeros(2)  # [input work, friction work] since reset [J]
        self._pos_counts = np.zeros(3, dtype=np.int64)
        self._vel_counts = np.zeros(3, dtype=np.int64)
        self._meas_q = np.zeros(3)
        self._meas_qd = np.zeros(3)
        self._rng = np.random.default_rng(options.seed)
        self._noise = np.empty(6 * _NOISE_BLOCK)
        self._noise_k = len(self._noise)  # empty: filled at the first measurement
        self._noisy = options.position_noise_counts > 0.0 or options.velocity_noise_counts_s > 0.0
        if not self._noisy:
            self._noise[:] = 0.0
            self._noise_k = 0
        self.saturated = False
        self.time_s = 0.0
        self._ready = False

    # -- state ----------------------------------------------------------------------------

    def reset(self, q0: object, qd0: object | None = None) -> None:
        """Put the robot at q0 (rad) with velocity qd0 (rad/s, default 0); clock to zero.
        The noise stream restarts from the seed, so a reset run repeats exactly."""
        q = _vec3("q0", q0)
        qd = np.zeros(3) if qd0 is None else _vec3("qd0", qd0)
        x = np.empty(3)
        st = model.fk_kernel(self._p, q, x)
        if st != model.ST_OK:
            raise PlantError(f"reset: q0 = {np.round(q, 6).tolist()} rad cannot be assembled (status {st})")
        self._q[:] = q
        self._qd[:] = qd
        self._tau_applied[:] = 0.0
        self._tau_actual[:] = 0.0
        self._work[:] = 0.0
        self.saturated = False
        self.time_s = 0.0
        self._rng = np.random.default_rng(self.options.seed)
        if self._noisy:
            self._noise_k = len(self._noise)
        self._ready = True

    def hold(self, dt: float) -> None:
        """Holding brakes engaged for dt: the joints stand still, the plant's clock runs on."""
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt >= 0.0):
            raise PlantError(f"hold: dt must be a finite number >= 0, got {dt!r}")
        self._qd[:] = 0.0
        self._tau_applied[:] = 0.0
        self._tau_actual[:] = 0.0  # the drive is disabled: no current
        self.time_s += float(dt)

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """True (q, qd), copies."""
        return self._q.copy(), self._qd.copy()

    @property
    def tau_applied_nm(self) -> np.ndarray:
        """Torque command latched over the last advance (after saturation), a copy. Without a
        current-loop lag this is the torque that acted."""
        return self._tau_applied.copy()

    @property
    def tau_actual_nm(self) -> np.ndarray:
        """The motor's torque at the end of the last advance (the current loop's state), a
        copy; equal to `tau_applied_nm` when `current_loop_lag_s` is 0."""
        return self._tau_actual.copy()

    def read_tau_actual(self, out_nm: np.ndarray) -> None:
        """`tau_actual_nm` into `out_nm` (3,), without allocating (the emulator's SYNC path)."""
        out_nm[:] = self._tau_actual

    @property
    def work_j(self) -> tuple[float, float]:
        """(input work int tau_act . qd dt, friction work int -tau_f . qd dt <= 0) since the
        last reset [J]; with `energy_j` this closes the energy balance."""
        return float(self._work[0]), float(self._work[1])

    @property
    def torque_limit_nm(self) -> float:
        return self._tau_limit

    # -- hot path -------------------------------------------------------------------------

    def advance(self, tau_nm: np.ndarray, dt: float) -> None:
        """Apply tau_nm (saturated, held constant) over dt seconds and integrate.

        The step count is ceil(dt / (period_s / substeps)), so h never exceeds the nominal
        fine step when dt varies. Sets `saturated` when any joint hit the limit.
        """
        if not self._ready:
            raise PlantError("advance() before reset(): set the initial state first")
        try:
            dt_ok = 0.0 < dt <= self.options.max_dt_s  # also False for NaN
        except TypeError:
            dt_ok = False
        if not dt_ok:
            raise PlantError(f"dt = {dt!r} s is outside (0, {self.options.max_dt_s}] s")
        if type(tau_nm) is not np.ndarray or tau_nm.dtype != np.float64 or tau_nm.shape != (3,):
            raise PlantError("tau_nm must be a float64 numpy array of shape (3,)")
        sat = _saturate_kernel(tau_nm, self._tau_limit, self._tau_applied)
        if sat < 0:
            raise PlantError(f"torque command is not finite: {np.asarray(tau_nm).tolist()}")
        self.saturated = sat == 1
        n = max(1, math.ceil(dt / self._h_nominal - 1e-9))
        o = self.options
        st = model.integrate_kernel(
            self._p,
            self._q,
            self._qd,
            self._tau_applied,
            self._friction,
            self._lag_s,
            self._tau_actual,
            dt / n,
            n,
            o.q_min_rad,
            o.q_max_rad,
            o.min_parallel_margin,
            o.max_speed_radps,
            self._work,
        )
        if st != model.ST_OK:
            self._ready = False
            raise PlantError(
                f"plant stopped in the period from t = {self.time_s:.6f} s: "
                f"{_STATUS.get(st, f'status {st}')}; q = {np.round(self._q, 6).tolist()} rad, "
                f"qd = {np.round(self._qd, 4).tolist()} rad/s; reset() to continue"
            )
        self.time_s += dt

    def measure_counts(self, out_pos_counts: np.ndarray, out_vel_counts_s: np.ndarray) -> None:
        """Encoder readings: position [counts] and velocity [counts/s] into int64 (3,) arrays."""
        for a in (out_pos_counts, out_vel_counts_s):
            if type(a) is not np.ndarray or a.dtype != np.int64 or a.shape != (3,):
                raise PlantError("measure_counts needs int64 numpy arrays of shape (3,)")
        self._measure(out_pos_counts, out_vel_counts_s, self._meas_q, self._meas_qd)

    def measure(self, out_q: np.ndarray, out_qd: np.ndarray) -> None:
        """Sensed state in SI (rad, rad/s): whole encoder counts scaled back.

        Each call draws a fresh noise sample (like a new encoder reading); `measure` and
        `measure_counts` share the stream."""
        for a in (out_q, out_qd):
            if type(a) is not np.ndarray or a.dtype != np.float64 or a.shape != (3,):
                raise PlantError("measure needs float64 numpy arrays of shape (3,)")
        self._measure(self._pos_counts, self._vel_counts, out_q, out_qd)

    def _measure(self, pos, vel, out_q, out_qd) -> None:
        k = self._noise_k
        if k + 6 > len(self._noise):
            self._rng.standard_normal(out=self._noise)  # refill in place: no allocation
            k = 0
        _measure_kernel(
            self._q,
            self._qd,
            self._counts_per_rad,
            self._vres,
            self.options.position_noise_counts,
            self.options.velocity_noise_counts_s,
            self._noise,
            k,
            pos,
            vel,
            out_q,
            out_qd,
        )
        if self._noisy:
            self._noise_k = k + 6

    # -- for a compiled loop (hil.science.sim) -------------------------------------------

    def kernel_args(self, dt: float) -> tuple:
        """The buffers and constants `advance(tau, dt)` and `measure` pass to their kernels,
        in `sim._loop_kernel`'s order, for a loop that calls them from compiled code; the
        buffers are this plant's own, so `state` stays current."""
        if not self._ready:
            raise PlantError("kernel_args() before reset(): set the initial state first")
        if not 0.0 < dt <= self.options.max_dt_s:
            raise PlantError(f"dt = {dt!r} s is outside (0, {self.options.max_dt_s}] s")
        n = max(1, math.ceil(dt / self._h_nominal - 1e-9))
        o = self.options
        return (
            self._p, self._q, self._qd, self._tau_applied, self._friction, self._lag_s,
            self._tau_actual, dt / n, n, o.q_min_rad, o.q_max_rad, o.min_parallel_margin,
            o.max_speed_radps, self._work, self._tau_limit,
            self._counts_per_rad, self._vres, o.position_noise_counts, o.velocity_noise_counts_s,
        )  # fmt: skip

    def noise_for(self, n: int) -> tuple[np.ndarray, int]:
        """The noise of the next n measurements, drawn as `measure` draws it (the same blocks
        from the same generator: identical values), and the stride per measurement (0 when
        the plant has no noise: one zero block serves every measurement)."""
        if not self._noisy:
            return np.zeros(6), 0
        k = self._noise_k
        left = len(self._noise) - k  # unused values of the current block
        need = 6 * n - left
        blocks = max(0, -(-need // len(self._noise)))
        out = np.empty(left + blocks * len(self._noise))
        out[:left] = self._noise[k:]
        for b in range(blocks):
            self._rng.standard_normal(out=self._noise)
            out[left + b * len(self._noise) : left + (b + 1) * len(self._noise)] = self._noise
        self._noise_k = len(self._noise) - (len(out) - 6 * n) if blocks else k + 6 * n
        return out, 6

    def failure(self, status: int, tau_nm: np.ndarray) -> PlantError:
        """The PlantError `advance` raises for a kernel status (-1: a non-finite torque)."""
        self._ready = False
        if status < 0:
            return PlantError(f"torque command is not finite: {np.asarray(tau_nm).tolist()}")
        return PlantError(
            f"plant stopped in the period from t = {self.time_s:.6f} s: "
            f"{_STATUS.get(status, f'status {status}')}; q = {np.round(self._q, 6).tolist()} rad, "
            f"qd = {np.round(self._qd, 4).tolist()} rad/s; reset() to continue"
        )

    # -- diagnostics ----------------------------------------------------------------------

    def energy_j(self) -> float:
        """Total mechanical energy (kinetic + potential) of the true state [J]."""
        kin, pot = model.energy(self.params, self._q, self._qd, self.options.forearm)
        return kin + pot


_STATUS = {
    model.ST_FK_FAIL: "the forearms cannot be assembled",
    model.ST_PARALLEL: "near a parallel singularity (forearms close to coplanar)",
    model.ST_NONFINITE: "non-finite state",
    model.ST_JOINT_RANGE: "a rear arm left its range [q_min_rad, q_max_rad]",
    model.ST_RUNAWAY: "a joint speed exceeded max_speed_radps",
}


measure_kernel = _measure_kernel  # for compiled loops (hil.science.sim)
saturate_kernel = _saturate_kernel


def _vec3(name: str, v: object) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise PlantError(f"{name} must be a 3-vector of numbers, got {v!r}") from None
    if a.shape != (3,) or not np.isfinite(a).all():
        raise PlantError(f"{name} must be a finite 3-vector, got {v!r}")
    return a


def warmup() -> None:
    """Compile (or load from cache) the model and plant kernels."""
    model.warmup()
    plant = DeltaPlant(DeltaParams(), PlantOptions(position_noise_counts=1.0))
    plant.reset(model.ik(DeltaParams(), [0.0, 0.0, -0.4]))
    plant.advance(np.zeros(3), 1e-3)
    rod = DeltaPlant(DeltaParams(), PlantOptions(forearm="rod", current_loop_lag_s=1e-3, coulomb_nm=0.01))
    rod.reset(model.ik(DeltaParams(), [0.0, 0.0, -0.4]))
    rod.advance(np.zeros(3), 1e-3)
    q = np.empty(3)
    qd = np.empty(3)
    plant.measure(q, qd)
    plant.measure_counts(np.empty(3, dtype=np.int64), np.empty(3, dtype=np.int64))
