"""The per-cycle record: one numpy structured dtype shared by the loop, the run log,
telemetry and the dashboard.

Version it: a change of fields bumps RECORD_SCHEMA_VERSION. Telemetry publishes
`schema_json()` so that another tool can decode the raw batches with
`np.frombuffer(payload, dtype=dtype_from_json(...))`.
"""

from __future__ import annotations

import json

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
        ("safety_flags", np.uint32),  # bit set of hil.safety reasons active this cycle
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
