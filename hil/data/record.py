"""The per-cycle record: one numpy structured dtype per run, shared by the loop, the run log,
telemetry and the dashboard.

The fields every run has (`BASE_FIELDS`: time, reference, measurement, errors, torques,
timing, drive states) are followed by one field `diag` of shape (n, 3): the n per-joint
diagnostics the run's control law declares (`hil.control.laws.Signal`: name, unit, role), in
the law's order. The declaration travels with the dtype (`schema_json`), so a record, a
telemetry batch and a Parquet file say what their diagnostics are; nobody knows them by
position. A law that declares none gets one row of NaN (numpy has no (0, 3) field that numba
can store into), which no reader shows.

Version it: a change of fields bumps RECORD_SCHEMA_VERSION. Telemetry publishes
`schema_json(...)` so that another tool can decode the raw batches with
`np.frombuffer(payload, dtype=dtype_from_json(...))`. Version 4 added `gains` (the law's gains
in force at each cycle: a live rig changes them mid-run) and `job` (a service's job number);
versions 3 (without them) and 2 (the fields e2, int_e2, gain_ks, gain_alpha of the RISE laws
in place of `diag`) still read (`hil.data.runlog`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numba
import numpy as np

RECORD_SCHEMA_VERSION = 4

# Drive/run state codes stored in `run_state`.
RUN_STATE_APPROACH = 0
RUN_STATE_TRACK = 1
RUN_STATE_HOLD = 2
RUN_STATE_RAMP_DOWN = 3
RUN_STATE_STOPPING = 4  # category 1 safety stop in progress (hold, then ramp)
RUN_STATE_ENABLE = 5  # walking the drives to Operation enabled, zero torque
RUN_STATE_DISABLE = 6  # torque off, drives being disabled (end of run or category 0 stop)
RUN_STATE_IDLE = 7  # a service between jobs: the hold law at the pose where the last job left
RUN_STATE_NAMES = {
    RUN_STATE_APPROACH: "approach",
    RUN_STATE_TRACK: "track",
    RUN_STATE_HOLD: "hold",
    RUN_STATE_RAMP_DOWN: "ramp_down",
    RUN_STATE_STOPPING: "stopping",
    RUN_STATE_ENABLE: "enable",
    RUN_STATE_DISABLE: "disable",
    RUN_STATE_IDLE: "idle",
}

_V3 = (np.float64, (3,))

BASE_FIELDS: list[tuple[Any, ...]] = [
    ("cycle", np.int64),  # master cycle index k (SYNC k)
    ("t_s", np.float64),  # controller time since start of run [s]
    ("run_state", np.int8),
    ("q_d", *_V3),  # joint reference [rad]
    ("qd_d", *_V3),  # [rad/s]
    ("qdd_d", *_V3),  # [rad/s^2]
    ("q", *_V3),  # measured joint position [rad]
    ("qd", *_V3),  # measured joint velocity [rad/s]
    ("e1", *_V3),  # q_d - q [rad], eq. 42
    ("x_d", *_V3),  # Cartesian reference [m]
    ("x", *_V3),  # Cartesian position from FK of measured q [m]
    ("e_x", *_V3),  # x_d - x [m]
    ("tau_cmd_nm", *_V3),  # controller output [N m]
    ("tau_applied_nm", *_V3),  # after the safety limits, as sent [N m]
    ("period_s", np.float64),  # measured time since the previous cycle start
    ("lateness_s", np.float64),  # wake-up time minus deadline
    ("compute_s", np.float64),  # samples in -> torques out (update + write) [s]
    ("read_s", np.float64),  # SYNC sent -> samples in (the wait for the drives) [s]
    ("missed", np.uint8),  # 1 if this cycle overran its deadline
    ("fresh_mask", np.uint8),  # bit i set: a fresh TPDO arrived from drive i
    ("statusword", np.uint16, (3,)),
    ("safety_flags", np.uint32),  # bit set of hil.control.safety reasons active this cycle
]
BASE_NAMES = tuple(f[0] for f in BASE_FIELDS)
VECTOR_FIELDS = tuple(f[0] for f in BASE_FIELDS if len(f) == 3 and f[1] is np.float64)
# Units of the base fields, for the Parquet schema and other tools.
BASE_UNITS = {
    "t_s": "s", "q_d": "rad", "qd_d": "rad/s", "qdd_d": "rad/s^2", "q": "rad", "qd": "rad/s",
    "e1": "rad", "x_d": "m", "x": "m", "e_x": "m", "tau_cmd_nm": "N m", "tau_applied_nm": "N m",
    "period_s": "s", "lateness_s": "s", "compute_s": "s", "read_s": "s",
}  # fmt: skip


def cycle_dtype(n_diag: int, n_gains: int = 0) -> np.dtype:
    """The record dtype of a run whose law declares `n_diag` diagnostics and `n_gains` gains:
    the base fields, `diag` (n_diag, 3), `gains` (n_gains,): the gains in force at each cycle
    in the declaration's order (a live rig changes them mid-run), and `job`: the job of a
    service this cycle belongs to (0: the hold law between jobs, or a plain run)."""
    for what, n in (("n_diag", n_diag), ("n_gains", n_gains)):
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 0 <= n <= 64:
            raise ValueError(f"{what} must be an integer in [0, 64], got {n!r}")
    return np.dtype(
        [
            *BASE_FIELDS,
            ("diag", np.float64, (max(int(n_diag), 1), 3)),
            ("gains", np.float64, (max(int(n_gains), 1),)),
            ("job", np.int32),
        ]
    )


def gain_names(law: dict[str, Any] | None) -> list[str]:
    """The names of a law declaration's gains, in the record's `gains` order."""
    return [g["name"] if isinstance(g, dict) else str(g) for g in (law or {}).get("gains", [])]


def widths(dtype: np.dtype) -> tuple[int, int]:
    """(n_diag, n_gains) that `cycle_dtype` was given for `dtype` (a schema-3 dtype: no gains)."""
    n_gains = dtype["gains"].shape[0] if "gains" in dtype.names else 0
    return dtype["diag"].shape[0], n_gains


def diagnostics_decl(diagnostics: Sequence[Any]) -> list[dict[str, str]]:
    """Plain dicts {name, unit, help, role, against} from Signals (or dicts): the schema's form."""
    out = []
    for s in diagnostics:
        d = s.as_dict() if hasattr(s, "as_dict") else dict(s)
        out.append({k: str(d.get(k, "")) for k in ("name", "unit", "help", "role", "against")})
    return out


def schema_dict(dtype: np.dtype, law: dict[str, Any] | None = None) -> dict[str, Any]:
    """The dtype and the law's declaration: {"version", "descr", "itemsize", "units",
    "diagnostics": [{name, unit, help, role, against}], "law": {name, gains, ...}}."""
    law = dict(law or {})
    return {
        "name": "delta-hil.cycle",
        "version": RECORD_SCHEMA_VERSION,
        "byteorder": "little",
        "itemsize": dtype.itemsize,
        "descr": [[n, dtype[n].base.str, list(dtype[n].shape)] for n in dtype.names],
        "units": BASE_UNITS,
        "diagnostics": diagnostics_decl(law.get("diagnostics", [])),
        "gain_names": gain_names(law),
        "law": {k: v for k, v in law.items() if k != "diagnostics"},
    }


def schema_json(dtype: np.dtype, law: dict[str, Any] | None = None) -> str:
    """`schema_dict` as JSON (`dtype_from_json` reads it back)."""
    return json.dumps(schema_dict(dtype, law), default=str)


def dtype_from_json(text: str | dict) -> np.dtype:
    """Rebuild the record dtype published by `schema_json` (the text or its parsed dict)."""
    doc = json.loads(text) if isinstance(text, str) else text
    return np.dtype([(n, s, tuple(shape)) if shape else (n, s) for n, s, shape in doc["descr"]])


def allocate(n_cycles: int, n_diag: int, n_gains: int = 0) -> np.ndarray:
    """A zeroed record buffer for n cycles, allocated before the loop starts."""
    return np.zeros(n_cycles, dtype=cycle_dtype(n_diag, n_gains))


def diag_names(diagnostics: Sequence[Any]) -> list[str]:
    return [s["name"] if isinstance(s, dict) else s.name for s in diagnostics]


def diag_index(diagnostics: Sequence[Any], name: str) -> int:
    """Row of the diagnostic `name` in `diag` (KeyError naming those that exist)."""
    names = diag_names(diagnostics)
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"no diagnostic {name!r} in this record (it has {names})") from None


def diag_field(rows: np.ndarray, diagnostics: Sequence[Any], name: str) -> np.ndarray:
    """The (N, 3) values of the diagnostic `name` in record rows (a view)."""
    return rows["diag"][:, diag_index(diagnostics, name)]


def named(rows: np.ndarray, diagnostics: Sequence[Any]) -> np.ndarray:
    """A copy of record rows with one (3,) field `diag_<name>` per declared diagnostic in place
    of `diag` (the Parquet file's layout, for code that reads a diagnostic by name)."""
    names = diag_names(diagnostics)
    extra = [(f, rows.dtype[f].base, rows.dtype[f].shape) for f in ("gains", "job") if f in rows.dtype.names]
    dt = np.dtype([*BASE_FIELDS, *((f"diag_{n}", np.float64, (3,)) for n in names), *extra])
    out = np.zeros(rows.shape[0], dtype=dt)
    for f in (*BASE_NAMES, *(e[0] for e in extra)):
        out[f] = rows[f]
    for i, n in enumerate(names):
        out[f"diag_{n}"] = rows["diag"][:, i]
    return out


def from_named(rows: np.ndarray, diagnostics: Sequence[Any]) -> np.ndarray:
    """The inverse of `named`: rows in the record's own layout (`diag` field)."""
    names = diag_names(diagnostics)
    n_gains = rows.dtype["gains"].shape[0] if "gains" in rows.dtype.names else 0
    out = np.zeros(rows.shape[0], dtype=cycle_dtype(len(names), n_gains))
    out["gains"] = np.nan
    for f in (*BASE_NAMES, "gains", "job"):
        if f in rows.dtype.names:
            out[f] = rows[f]
    if not names:
        out["diag"] = np.nan
    for i, n in enumerate(names):
        out["diag"][:, i] = rows[f"diag_{n}"]
    return out


@numba.njit(cache=True, nogil=True)
def store_row_kernel(
    rows, k, cycle, t_s, run_state, ref_row, q_d, qd_d, qdd_d, x_d, diag, gains, job, q, qd, x, tau_cmd,
    tau, statusword, period_s, lateness_s, compute_s, read_s, missed, fresh_mask, safety_flags, track,
    sums,
):  # fmt: skip  # pragma: no cover - numba
    """Row k of the record in one call (one store each from Python costs more than the
    stores). `ref_row` < 0: no law ran this cycle (q_d, x_d, e_x, e1 and every diagnostic
    NaN: a gain is drawn only where the law ran). `track`: add this cycle to the running
    tracking sums: sums[0] += |x_d - x|^2, sums[1] += |e1|^2, sums[2] += 1. e1 = q_d - q is
    the loop's own (eq. 42), not the law's. `k` is the row, `cycle` the master's cycle index (a
    service's records each start at row 0); `gains` the law's gains in force (its first
    gains.shape[0] entries; the rest of the field NaN), `job` the service job."""
    r = rows[k]
    r.cycle = cycle
    r.t_s = t_s
    r.run_state = run_state
    r.job = job
    ng = gains.shape[0] if ref_row >= 0 else 0
    for i in range(r.gains.shape[0]):
        r.gains[i] = gains[i] if i < ng else math.nan
    if ref_row >= 0:
        ssx = 0.0
        ssj = 0.0
        for j in range(3):
            r.q_d[j] = q_d[ref_row, j]
            r.qd_d[j] = qd_d[ref_row, j]
            r.qdd_d[j] = qdd_d[ref_row, j]
            r.x_d[j] = x_d[ref_row, j]
            e1 = q_d[ref_row, j] - q[j]
            r.e1[j] = e1
            for i in range(diag.shape[0]):
                r.diag[i, j] = diag[i, j]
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
        for i in range(r.diag.shape[0]):
            for j in range(3):
                r.diag[i, j] = math.nan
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


def warmup(n_diag: int, n_gains: int = 0) -> None:
    """Compile (or load from the numba cache) `store_row_kernel` for the loop's argument
    types (the record dtype of `cycle_dtype(n_diag, n_gains)`), so that no cycle pays for it."""
    rows = allocate(1, n_diag, n_gains)
    ref = np.zeros((1, 3))
    v = np.zeros(3)
    sw = np.zeros(3, dtype=np.uint16)
    for ref_row, track in ((0, True), (-1, False)):
        store_row_kernel(
            rows, 0, 0, 0.0, 0, ref_row, ref, ref, ref, ref, np.zeros((n_diag, 3)), np.zeros(n_gains), 0,
            v, v, v, v, v, sw, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, track, np.zeros(3),
        )  # fmt: skip
