"""Shared helpers of the dashboard tests: synthetic runs, real runs of a law, .rrd read-back."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from hil.control.laws import make_law
from hil.data.record import (
    RUN_STATE_DISABLE,
    RUN_STATE_ENABLE,
    RUN_STATE_HOLD,
    RUN_STATE_RAMP_DOWN,
    RUN_STATE_TRACK,
    allocate,
    schema_json,
)
from hil.ports import free_tcp_port as free_port  # tests/integration imports it from here
from hil.robot.model import DeltaParams, fk, ik

__all__ = [
    "LAW",
    "column",
    "free_port",
    "law_run",
    "open_publisher",
    "read_blueprint",
    "read_rrd",
    "synthetic_run",
    "texts",
]

# The law of the synthetic runs: the paper's TVF-RISE, as its own module declares it (e2, its
# integral, and two gains each drawn against its argument). The dashboard knows none of that.
LAW: dict[str, Any] = make_law("tvf_rise").declaration()


def synthetic_run(n: int, seed: int = 0, law: dict | None = None, idle: int = 0) -> np.ndarray:
    """A kinematically consistent record of a law declaring `law["diagnostics"]` (LAW by
    default): x_d on a circle, q = IK(x_d) + noise, x = FK(q); random diagnostics, gains > 0.
    `idle` rows at each end where no law ran (enable, then ramp-down and disable): NaN there
    in q_d, x_d, e1, e_x and every diagnostic, as the loop records them."""
    law = LAW if law is None else law
    decl = law.get("diagnostics", [])
    rng = np.random.default_rng(seed)
    p = DeltaParams()
    gains = [g["name"] for g in law.get("gains", [])]
    rec = allocate(n, len(decl), len(gains))
    rec["gains"] = np.nan
    in_force = law.get("gains_in_force", {})
    for i, g in enumerate(gains):
        rec["gains"][:, i] = float(in_force.get(g, np.nan))
    k = np.arange(n)
    rec["cycle"] = k
    rec["t_s"] = k * 1e-3
    ang = 2 * np.pi * k / 1000.0
    rec["x_d"] = np.column_stack([0.05 * np.cos(ang), 0.05 * np.sin(ang), np.full(n, -0.40)])
    for i in range(n):
        rec["q_d"][i] = ik(p, rec["x_d"][i])
    rec["q"] = rec["q_d"] + rng.normal(scale=2e-3, size=(n, 3))
    for i in range(n):
        rec["x"][i] = fk(p, rec["q"][i])
    rec["e1"] = rec["q_d"] - rec["q"]
    rec["e_x"] = rec["x_d"] - rec["x"]
    for name in ("qd_d", "qdd_d", "qd", "tau_cmd_nm"):
        rec[name] = rng.normal(size=(n, 3))
    for i, d in enumerate(decl):
        if d.get("role") == "gain":
            rec["diag"][:, i] = 1.0 + i + rng.random((n, 3))
        else:
            rec["diag"][:, i] = rng.normal(size=(n, 3))
    if not decl:
        rec["diag"] = np.nan
    rec["tau_applied_nm"] = np.clip(rec["tau_cmd_nm"] * 20.0, -23.0, 23.0)
    rec["period_s"] = 1e-3 + rng.normal(scale=2e-5, size=n)
    rec["lateness_s"] = np.abs(rng.normal(scale=3e-5, size=n))
    rec["compute_s"] = 1.5e-4 + np.abs(rng.normal(scale=1e-5, size=n))
    rec["run_state"] = RUN_STATE_TRACK
    rec["run_state"][n - n // 10 :] = RUN_STATE_HOLD
    rec["missed"][n // 2] = 1
    rec["safety_flags"][n // 3 : n // 3 + 5] = 0x4
    rec["statusword"] = 0x1237
    rec["fresh_mask"] = 7
    if idle:
        rec["run_state"][:idle] = RUN_STATE_ENABLE
        rec["run_state"][n - idle :] = RUN_STATE_RAMP_DOWN
        rec["run_state"][n - idle // 2 :] = RUN_STATE_DISABLE
        for rows in (slice(0, idle), slice(n - idle, n)):
            for f in ("q_d", "x_d", "e1", "e_x", "diag", "gains"):
                rec[f][rows] = np.nan
    return rec


def open_publisher(options: Any, rig: str, law: dict | None = None, n_diag: int | None = None):
    """A TelemetryPublisher whose schema is the record of `law` (LAW by default)."""
    from hil.telemetry.publisher import TelemetryPublisher

    law = LAW if law is None else law
    n = len(law.get("diagnostics", [])) if n_diag is None else n_diag
    dtype = allocate(1, n, len(law.get("gains", []))).dtype
    return TelemetryPublisher.open(options, rig, schema=schema_json(dtype, law))


def law_run(directory: str | Path, law: Any, run_id: str = "run", q0_offset: float = 0.02) -> Path:
    """A real run of `law` (a hil.control.laws.Law): the control loop in lockstep over the
    in-process plant (enable, approach, track, hold, ramp-down, disable), recorded in a run
    log; returns RUN.parquet."""
    from hil.control import plan, safety
    from hil.control.clock import LockstepClock
    from hil.control.loop import ControlLoop, LoopOptions
    from hil.control.sim_io import SimIO
    from hil.data.runlog import RunLog
    from hil.robot import trajectory
    from hil.robot.plant import DeltaPlant, PlantOptions

    period = 1e-3
    params = DeltaParams()
    ref = trajectory.PickAndPlace(params, 2.5, cycles=1, dwell_s=0.05).tabulate(period)
    plant = DeltaPlant(params, PlantOptions())
    plant.reset(ref.q_d[0] + q0_offset, np.zeros(3))
    log = RunLog.create(directory, run_id, 6000, law=law.declaration())
    loop = ControlLoop(
        io=SimIO(plant, period),
        clock=LockstepClock(period),
        controller=law,
        params=params,
        limits=safety.SafetyLimits(),
        options=LoopOptions(mode="lockstep", settle_s=0.3, hold_s=0.1),
        rows=log.rows,
        commit=log.commit,
        plan_builder=lambda q: plan.build_plan(params, ref, q, period, settle_s=0.3, hold_s=0.1),
    )
    res = loop.run()
    assert res.end_reason == "completed", res.end_reason
    return log.finalize(res.end_reason, {})


def _flat(arr, times: int):
    for _ in range(times):
        arr = arr.flatten()
    return arr.to_numpy(zero_copy_only=False)


def read_rrd(path: str | Path) -> dict[str, dict]:
    """Per entity: {"cycle": int64 array (sorted), "t_ns": ..., column name: values} of the
    temporal data, "clears": the sorted cycles of its rr.Clear rows (kept apart from the
    data), plus "static" columns. Values keep Rerun's stored precision."""
    from rerun.chunk import RrdReader

    CLEAR = "Clear:is_recursive"
    # per entity, per column: [(cycles, t_ns, arrow column)]
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    static: dict[str, dict[str, object]] = defaultdict(dict)
    for ch in RrdReader(str(path)).stream().to_chunks():
        rb = ch.to_record_batch()
        names = rb.schema.names
        if ch.is_static:
            for name in names:
                if ":" in name:
                    static[ch.entity_path][name] = rb.column(name).to_pylist()
            continue
        n = rb.num_rows
        cyc = rb.column("cycle").to_numpy() if "cycle" in names else np.full(n, -1)
        t_ns = rb.column("t").cast("int64").to_numpy(zero_copy_only=False) if "t" in names else np.full(n, -1)
        for name in names:
            if ":" in name:
                rows[ch.entity_path][name].append((cyc, t_ns, rb.column(name)))
    out: dict[str, dict] = {}
    for ent, cols in rows.items():
        e: dict = {"static": static.get(ent, {}), "clears": np.zeros(0, np.int64)}
        data_cyc, data_t = [], []
        for name, parts in cols.items():
            cyc = np.concatenate([c for c, _, _ in parts])
            t_ns = np.concatenate([t for _, t, _ in parts])
            order = np.argsort(cyc, kind="stable")
            if name == CLEAR:
                e["clears"] = cyc[order]
                continue
            if not data_cyc:
                data_cyc, data_t = [cyc[order]], [t_ns[order]]
            e[name] = ([item for _, _, p in parts for item in p.to_pylist()], order)
        e["cycle"] = data_cyc[0] if data_cyc else np.zeros(0, np.int64)
        e["t_ns"] = data_t[0] if data_t else np.zeros(0, np.int64)
        out[ent] = e
    for ent, st in static.items():
        out.setdefault(ent, {"cycle": np.zeros(0, np.int64), "clears": np.zeros(0, np.int64), "static": st})
    return out


def column(entity: dict, name: str, shape_per_row: tuple[int, ...], dtype=np.float64) -> np.ndarray:
    """A list column of `entity` as an array (rows, *shape_per_row), in cycle order."""
    items, order = entity[name]
    arr = np.array([np.asarray(x, dtype=dtype).reshape(shape_per_row) for x in items])
    return arr[order]


def read_blueprint(path: str | Path) -> dict[str, dict[str, Any]]:
    """The blueprint stored in an .rrd: per blueprint entity (/view/<id>, /container/<id>,
    /view/<id>/TimeAxis, ...), its components as arrow columns (last value)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    stores = reader.blueprints()
    assert stores, f"{path}: no blueprint"
    out: dict[str, dict[str, Any]] = defaultdict(dict)
    for store in stores:
        for ch in reader.stream(store=store).to_chunks():
            rb = ch.to_record_batch()
            for name in rb.schema.names:
                if ":" in name:
                    out[ch.entity_path][name] = rb.column(name)
    return out


def texts(entity: dict) -> list[str]:
    items, order = entity["TextLog:text"]
    return [items[i][0] for i in order]
