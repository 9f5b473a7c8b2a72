"""The per-cycle record: one numpy structured dtype shared by the loop, the run log,
telemetry and the dashboard.

Version it: a change of fields bumps RECORD_SCHEMA_VERSION. Telemetry publishes
`schema_json()` so that another tool can decode the raw batches with
`np.frombuffer(payload, dtype=dtype_from_json(...))`.
"""

from __future__ import annotations

import json
import math

import numba
import numpy as np

RECORD_SCHEMA_VERSION = 2

# Drive/run state codes stored in `run_state`.
RUN_STATE_APPROACH = 0
RUN_STATE_TRACK = 1
RUN_STATE_HOLD = 2
RUN_STATE_RAMP_DOWN = 3
RUN_STATE_STOPPING = 4  # category 1 safety stop in progress (hold, then ramp)
RUN_STATE_ENABLE = 5  # walking the drives to Operation enabled, zero torque
RUN_STATE_DISABLE = 6  # torque off, drives being disabled (end of run or category 0 stop)
RUN_STATE_NAMES = {
    RUN_STATE_APPROACH: "approach",
    RUN_STATE_TRACK: "track",
    RUN_STATE_HOLD: "hold",
    RUN_STATE_RAMP_DOWN: "ramp_down",
    RUN_STATE_STOPPING: "stopping",
    RUN_STATE_ENABLE: "enable",
    RUN_STATE_DISABLE: "disable",
}

_V3 = (np.float64, (3,))

CYCLE_DTYPE = np.dtype(
    [
        ("cycle", np.int64),  # master cycle index k (SYNC k)
        ("t_s", np.float64),  # controller time since start of run [s]
        ("run_state", np.int8),
        ("q_d", _V3),  # joint reference [rad]
        ("qd_d", _V3),  # [rad/s]
        ("qdd_d", _V3),  # [rad/s^2]
        ("q", _V3),  # measured joint position [rad]
        ("qd", _V3),  # measured joint velocity [rad/s]
        ("e1", _V3),  # q_d - q [rad], eq. 42
        ("x_d", _V3),  # Cartesian reference [m]
        ("x", _V3),  # Cartesian position from FK of measured q [m]
        ("e_x", _V3),  # x_d - x [m]
        ("e2", _V3),  # eq. 5a
        ("int_e2", _V3),  # integral of e2
        ("gain_ks", _V3),  # K_s(.) + 1 (eq. 19a); k_s + 1 for RISE
        ("gain_alpha", _V3),  # (k_s0 + 1) alpha_2(.) (eq. 19b); (k_s+1) alpha_2 for RISE
        ("tau_cmd_nm", _V3),  # controller output [N m]
        ("tau_applied_nm", _V3),  # after the safety limits, as sent [N m]
        ("period_s", np.float64),  # measured time since the previous cycle start
        ("lateness_s", np.float64),  # wake-up time minus deadline
        ("compute_s", np.float64),  # samples in -> torques out (update + write) [s]
        ("read_s", np.float64),  # SYNC sent -> samples in (the wait for the drives) [s]
        ("missed", np.uint8),  # 1 if this cycle overran its deadline
        ("fresh_mask", np.uint8),  # bit i set: a fresh TPDO arrived from drive i
        ("statusword", (np.uint16, (3,))),
        ("safety_flags", np.uint32),  # bit set of hil.control.safety reasons active this cycle
    ]
)

VECTOR_FIELDS = tuple(n for n in CYCLE_DTYPE.names if CYCLE_DTYPE[n].shape == (3,))


def schema_json() -> str:
    """The dtype as JSON: {"version": ..., "descr": numpy descr, "itemsize": ...}."""
    return json.dumps(
        {
            "name": "delta-hil.cycle",
            "version": RECORD_SCHEMA_VERSION,
            "byteorder": "little",
            "itemsize": CYCLE_DTYPE.itemsize,
            "descr": [[n, CYCLE_DTYPE[n].base.str, list(CYCLE_DTYPE[n].shape)] for n in CYCLE_DTYPE.names],
        }
    )


def dtype_from_json(text: str) -> np.dtype:
    """Rebuild the record dtype published by `schema_json`."""
    doc = json.loads(text)
    return np.dtype([(n, s, tuple(shape)) if shape else (n, s) for n, s, shape in doc["descr"]])


def allocate(n_cycles: int) -> np.ndarray:
    """A zeroed record buffer for n cycles, allocated before the loop starts."""
    return np.zeros(n_cycles, dtype=CYCLE_DTYPE)


# The controller diagnostics buffer (N_DIAG, 3), one row per record field of DIAG_FIELDS in
# this order: `hil.control.controllers` writes it (`Diagnostics.buf`), the row kernel below and
# the direct loop (`hil.science.sim`) read it. Defined here because the record is what the rows
# are for, and this package imports nothing of ours.
DIAG_FIELDS = ("e1", "e2", "int_e2", "gain_ks", "gain_alpha")
DIAG_E1, DIAG_E2, DIAG_INT_E2, DIAG_GAIN_KS, DIAG_GAIN_ALPHA = range(len(DIAG_FIELDS))
N_DIAG = len(DIAG_FIELDS)


@numba.njit(cache=True, nogil=True)
def store_row_kernel(
    rows, k, t_s, run_state, ref_row, q_d, qd_d, qdd_d, x_d, diag, q, qd, x, tau_cmd, tau, statusword,
    period_s, lateness_s, compute_s, read_s, missed, fresh_mask, safety_flags, track, sums,
):  # fmt: skip  # pragma: no cover - numba
    """Row k of the record in one call (one store each from Python costs more than the
    stores). `ref_row` < 0: no reference this cycle (q_d, x_d, e_x, e1 NaN, the other
    controller fields left as they are). `track`: add this cycle to the running tracking
    sums: sums[0] += |x_d - x|^2, sums[1] += |e1|^2, sums[2] += 1."""
    r = rows[k]
    r.cycle = k
    r.t_s = t_s
    r.run_state = run_state
    if ref_row >= 0:
        ssx = 0.0
        ssj = 0.0
        for j in range(3):
            r.q_d[j] = q_d[ref_row, j]
            r.qd_d[j] = qd_d[ref_row, j]
            r.qdd_d[j] = qdd_d[ref_row, j]
            r.x_d[j] = x_d[ref_row, j]
            e1 = diag[DIAG_E1, j]
            r.e1[j] = e1
            r.e2[j] = diag[DIAG_E2, j]
            r.int_e2[j] = diag[DIAG_INT_E2, j]
            r.gain_ks[j] = diag[DIAG_GAIN_KS, j]
            r.gain_alpha[j] = diag[DIAG_GAIN_ALPHA, j]
            ex = x_d[ref_row, j] - x[j]
            r.e_x[j] = ex
            ssx += ex * ex
            ssj += e1 * e1
        if track:
            sums[0] += ssx
            sums[1] += ssj
            sums[2] += 1.0
    else:
        for j in range(3):
            r.q_d[j] = math.nan
            r.x_d[j] = math.nan
            r.e_x[j] = math.nan
            r.e1[j] = math.nan
    for j in range(3):
        r.q[j] = q[j]
        r.qd[j] = qd[j]
        r.x[j] = x[j]
        r.tau_cmd_nm[j] = tau_cmd[j]
        r.tau_applied_nm[j] = tau[j]
        r.statusword[j] = statusword[j]
    r.period_s = period_s
    r.lateness_s = lateness_s
    r.compute_s = compute_s
    r.read_s = read_s
    r.missed = missed
    r.fresh_mask = fresh_mask
    r.safety_flags = safety_flags


def warmup() -> None:
    """Compile (or load from the numba cache) `store_row_kernel` for the loop's argument
    types, so that no cycle pays for it."""
    rows = allocate(1)
    ref = np.zeros((1, 3))
    v = np.zeros(3)
    sw = np.zeros(3, dtype=np.uint16)
    for ref_row, track in ((0, True), (-1, False)):
        store_row_kernel(
            rows, 0, 0.0, 0, ref_row, ref, ref, ref, ref, np.zeros((N_DIAG, 3)), v, v, v, v, v, sw,
            0.0, 0.0, 0.0, 0.0, 0, 0, 0, track, np.zeros(3),
        )  # fmt: skip
