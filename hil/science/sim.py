"""The direct closed loop: controller and plant coupled in lockstep, in one process.

It models the CiA 402 cyclic synchronous pattern exactly as the CAN loop runs it:

    cycle k (t_k = k dt):
      1. the drives sample q, qd at t_k (encoder quantisation and seeded noise: `DeltaPlant.measure`);
      2. the master computes tau_k from that sample (the controller step) and applies its
         limits (clip to the motor limit) and the wire format (optional rounding to
         `torque_quantum_nm`, the per mille of the rated torque 0x6076 of the RPDO 0x6071);
      3. the drives hold the torque latched at SYNC k -- the RPDO sent in cycle k-1 -- over
         [t_k, t_k+1) while the plant integrates; tau_k is taken at SYNC k+1.

So the torque computed from the sample of t_k acts over [t_k+1, t_k+2): one whole period of
transport delay, plus the zero-order hold. Before the first RPDO (cycle 0) the drives hold
zero torque, which is also what both RISE laws command at t0 (u(0) = 0).

Nothing reads a clock: the run is a pure function of its inputs and the noise seed in
`PlantOptions`, so two runs with the same arguments give bit-identical records. A CAN
lockstep loop over the emulator reproduces it up to the wire quantisation of position,
velocity and torque.

The record (`hil.data.record.CYCLE_DTYPE`) has one row per cycle; `tau_applied_nm` is the torque
*sent* in cycle k (applied by the drives over the next period), `x` is FK of the measured q.
Timing fields hold the nominal period and zero lateness/compute time (no clock is read).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.control.io import SW_OPERATION_ENABLED
from hil.control.laws import Law
from hil.data.record import RUN_STATE_HOLD, RUN_STATE_TRACK, cycle_dtype
from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.plant import DeltaPlant, PlantError, PlantOptions
from hil.robot.trajectory import Reference
from hil.science import fused_loop
from hil.science.fused_loop import wire_torque as _wire_torque

__all__ = ["SimError", "SimInputError", "SimOptions", "hold_then", "simulate", "warmup"]

ALL_DRIVES_FRESH = 0b111  # the drives of the direct loop: every sample fresh, Operation enabled


class SimError(RuntimeError):
    """The closed loop could not go on (the plant left its range, a non-finite torque).

    `record` holds the cycles completed before the failure, `cycle` the failing one."""

    def __init__(self, message: str, record: np.ndarray, cycle: int) -> None:
        super().__init__(message)
        self.record = record
        self.cycle = cycle


class SimInputError(ValueError):
    """Bad arguments to the closed loop (types, shapes, ranges)."""


@dataclass(frozen=True)
class SimOptions:
    torque_quantum_nm: float = field(
        default=0.0,
        metadata={
            "range": (0.0, 10.0),
            "help": "wire torque quantum [N m] (rated torque / 1000); 0: no quantisation",
        },
    )
    torque_limit_nm: float | None = field(
        default=None,
        metadata={
            "range": (1e-6, 1000.0),
            "help": "master-side clip [N m]; None: DeltaParams.torque_limit_nm",
        },
    )

    extra_delay_cycles: int = field(
        default=0,
        metadata={
            "range": (0, 100),
            "help": "transport delay beyond the loop's one period [cycles]: the torque sent "
            "in cycle k acts from SYNC k+1+extra_delay_cycles (0 before the first arrives)",
        },
    )

    def __post_init__(self) -> None:
        d = self.extra_delay_cycles
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 100:
            raise SimInputError(f"SimOptions.extra_delay_cycles = {d!r}: an integer in [0, 100]")
        q = self.torque_quantum_nm
        if (
            isinstance(q, bool)
            or not isinstance(q, (int, float))
            or not math.isfinite(q)
            or not 0.0 <= q <= 10.0
        ):
            raise SimInputError(f"SimOptions.torque_quantum_nm = {q!r} is outside [0, 10] N m")
        lim = self.torque_limit_nm
        if lim is not None and (
            isinstance(lim, bool) or not isinstance(lim, (int, float)) or not 0.0 < lim <= 1000.0
        ):
            raise SimInputError(f"SimOptions.torque_limit_nm = {lim!r} is outside (0, 1000] N m")


def hold_then(reference: Reference, hold_s: float) -> tuple[Reference, np.ndarray]:
    """`reference` preceded by `hold_s` of standing still at its first sample, and the
    matching run_state per cycle (HOLD, then TRACK). The hold lets the integral terms take
    up gravity before the measured trajectory starts, like the settle phase of the CAN loop."""
    if not (isinstance(hold_s, (int, float)) and math.isfinite(hold_s) and hold_s >= 0.0):
        raise SimInputError(f"hold_s must be a finite number >= 0, got {hold_s!r}")
    dt = reference.dt_s
    n_hold = round(hold_s / dt)
    n = len(reference)
    states = np.full(n_hold + n, RUN_STATE_TRACK, dtype=np.int8)
    states[:n_hold] = RUN_STATE_HOLD
    if n_hold == 0:
        return reference, states

    def cat(a: np.ndarray, still: bool) -> np.ndarray:
        head = np.repeat(a[:1], n_hold, axis=0) if still else np.zeros((n_hold, 3))
        return np.concatenate([head, a])

    ref = Reference(
        t=np.arange(n_hold + n, dtype=np.float64) * dt,
        x_d=cat(reference.x_d, True),
        xd_d=cat(reference.xd_d, False),
        xdd_d=cat(reference.xdd_d, False),
        q_d=cat(reference.q_d, True),
        qd_d=cat(reference.qd_d, False),
        qdd_d=cat(reference.qdd_d, False),
        dt_s=dt,
    )
    return ref, states


def simulate(
    params: DeltaParams,
    reference: Reference,
    controller: Law,
    plant_options: PlantOptions | None = None,
    *,
    sim_options: SimOptions | None = None,
    run_state: np.ndarray | None = None,
    q0: np.ndarray | None = None,
    qd0: np.ndarray | None = None,
) -> np.ndarray:
    """Run the law `controller` on the plant along `reference` (one cycle per sample, dt =
    reference.dt_s) and return the record array (`cycle_dtype` of the law's diagnostics), one
    row per cycle. A law with a compiled form runs in one fused kernel; any other in Python.

    The robot starts at rest at q0 (default: the first reference sample). `run_state`
    (int8 per cycle) is copied into the record (default: all TRACK).
    """
    if not isinstance(params, DeltaParams):
        raise SimInputError(f"params must be DeltaParams, got {type(params).__name__}")
    if not isinstance(reference, Reference):
        raise SimInputError(f"reference must be a Reference, got {type(reference).__name__}")
    if not isinstance(controller, Law):
        raise SimInputError(f"controller must be a hil.control.laws.Law, got {type(controller).__name__}")
    so = SimOptions() if sim_options is None else sim_options
    n = len(reference)
    dt = float(reference.dt_s)
    if n < 2:
        raise SimInputError(f"the reference has {n} sample(s); a run needs at least 2")
    if run_state is not None:
        run_state = np.asarray(run_state, dtype=np.int8)
        if run_state.shape != (n,):
            raise SimInputError(f"run_state has shape {run_state.shape}, expected ({n},)")

    plant = DeltaPlant(params, plant_options)
    limit = float(plant.torque_limit_nm if so.torque_limit_nm is None else so.torque_limit_nm)
    quantum = float(so.torque_quantum_nm)

    # Up-front buffers; the references as writable C-contiguous copies (numba compiles a
    # separate specialisation for read-only arrays, which would land in the first cycle).
    q_d = np.array(reference.q_d, dtype=np.float64, order="C")
    qd_d = np.array(reference.qd_d, dtype=np.float64, order="C")
    qdd_d = np.array(reference.qdd_d, dtype=np.float64, order="C")
    q_m = np.zeros((n, 3))
    qd_m = np.zeros((n, 3))
    tau_cmd = np.zeros((n, 3))
    tau_sent = np.zeros((n, 3))
    n_diag = len(controller.diagnostics)
    diag = np.zeros((n, n_diag, 3))
    zero = np.zeros(3)

    plant.reset(q_d[0] if q0 is None else q0, zero if qd0 is None else qd0)
    if controller.kernels is not None:  # a law with a compiled form: the fused loop
        return _simulate_fused(
            params, reference, run_state, controller, plant, so, limit, quantum, dt,
            q_d, qd_d, qdd_d, q_m, qd_m, tau_cmd, tau_sent, diag,
        )  # fmt: skip
    if so.extra_delay_cycles:
        raise SimInputError(
            f"extra_delay_cycles needs a law with a compiled form (Law.kernels), not {controller.name}"
        )
    dbuf = controller.diag
    ltau = controller.tau
    step = controller.step
    measure = plant.measure
    advance = plant.advance
    tau_hold = zero  # drives hold zero torque until the first RPDO (SYNC 1)
    k = 0
    try:
        for k in range(n):
            qk = q_m[k]
            qdk = qd_m[k]
            measure(qk, qdk)  # sample of t_k
            if k == 0:
                controller.reset(0.0, q_d[0], qd_d[0], qdd_d[0], qk, qdk)
            step(k * dt, q_d[k], qd_d[k], qdd_d[k], qk, qdk, dt)
            tau_cmd[k] = ltau
            diag[k] = dbuf
            _wire_torque(ltau, limit, quantum, tau_sent[k])  # the RPDO of cycle k
            advance(tau_hold, dt)  # [t_k, t_k+1) under the torque latched at SYNC k
            tau_hold = tau_sent[k]  # the drives take it at SYNC k+1
    except PlantError as exc:
        rec = _fill(params, reference, run_state, q_m, qd_m, tau_cmd, tau_sent, diag, dt, k)
        raise SimError(f"closed loop stopped at cycle {k} (t = {k * dt:.3f} s): {exc}", rec, k) from exc
    return _fill(params, reference, run_state, q_m, qd_m, tau_cmd, tau_sent, diag, dt, n)


def _simulate_fused(
    params, reference, run_state, controller, plant, so, limit, quantum, dt,
    q_d, qd_d, qdd_d, q_m, qd_m, tau_cmd, tau_sent, diag,
) -> np.ndarray:  # fmt: skip
    """`simulate`'s loop as one call of the law's fused kernel (`fused_loop.kernel_for`; the
    per-cycle Python calls cost about 12 us a cycle, several times the compiled work); the
    plant and the law objects end in the state the Python loop leaves them in (the law's own
    state array and buffers are used)."""
    n = len(reference)
    k_ = controller.kernels
    p_ctrl, state = controller.kernel_params(), controller.kernel_state()
    tau, dbuf = controller.tau, controller.diag
    try:
        pk = plant.kernel_args(dt)
    except PlantError as exc:  # where the Python loop fails: the first advance
        rec = _fill(params, reference, run_state, q_m, qd_m, tau_cmd, tau_sent, diag, dt, 0)
        raise SimError(f"closed loop stopped at cycle 0 (t = 0.000 s): {exc}", rec, 0) from exc
    noise, stride = plant.noise_for(n)
    done, st = fused_loop.kernel_for(k_)(
        p_ctrl, state, tau, dbuf, q_d, qd_d, qdd_d, dt, *pk, noise, stride,
        np.zeros(3, dtype=np.int64), np.zeros(3, dtype=np.int64), limit, quantum,
        so.extra_delay_cycles, q_m, qd_m, tau_cmd, tau_sent, diag,
    )  # fmt: skip
    if st == model.ST_OK:
        plant.time_s = n * dt
        return _fill(params, reference, run_state, q_m, qd_m, tau_cmd, tau_sent, diag, dt, n)
    k = int(done)
    plant.time_s = k * dt
    j = k - 1 - so.extra_delay_cycles  # the torque the failing period held
    exc = plant.failure(int(st), tau_sent[j] if j >= 0 else np.zeros(3))
    rec = _fill(params, reference, run_state, q_m, qd_m, tau_cmd, tau_sent, diag, dt, k)
    raise SimError(f"closed loop stopped at cycle {k} (t = {k * dt:.3f} s): {exc}", rec, k) from exc


def _fill(params, reference, run_state, q_m, qd_m, tau_cmd, tau_sent, diag, dt, n) -> np.ndarray:
    """Assemble the record rows 0..n-1 from the loop's buffers (vectorised, after the loop)."""
    n_diag = diag.shape[1]
    rec = np.zeros(n, dtype=cycle_dtype(n_diag))
    rec["gains"] = np.nan  # the direct loop does not record the gains per cycle (fixed: the law's)
    if n == 0:
        return rec
    rec["cycle"] = np.arange(n)
    rec["t_s"] = reference.t[:n] - reference.t[0]
    rec["run_state"] = RUN_STATE_TRACK if run_state is None else run_state[:n]
    rec["q_d"] = reference.q_d[:n]
    rec["qd_d"] = reference.qd_d[:n]
    rec["qdd_d"] = reference.qdd_d[:n]
    rec["q"] = q_m[:n]
    rec["qd"] = qd_m[:n]
    if n_diag:
        rec["diag"] = diag[:n]
    else:
        rec["diag"] = np.nan
    rec["e1"] = reference.q_d[:n] - q_m[:n]  # eq. 42
    rec["x_d"] = reference.x_d[:n]
    x = np.zeros((n, 3))
    bad = model.fk_rows_kernel(params.as_array(), np.ascontiguousarray(q_m[:n]), x)
    if bad >= 0:
        x[bad:] = np.nan
    rec["x"] = x
    rec["e_x"] = reference.x_d[:n] - x
    rec["tau_cmd_nm"] = tau_cmd[:n]
    rec["tau_applied_nm"] = tau_sent[:n]
    rec["period_s"] = dt
    rec["fresh_mask"] = ALL_DRIVES_FRESH
    rec["statusword"] = SW_OPERATION_ENABLED
    return rec


def warmup() -> None:
    """Compile (or load) the kernels of the loop: model, plant and our own."""
    from hil.robot import plant

    plant.warmup()
    out = np.zeros(3)
    _wire_torque(np.ones(3), 23.0, 0.01, out)
