"""Shared helpers of the dashboard tests: synthetic runs, .rrd read-back."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from hil.data.record import CYCLE_DTYPE, RUN_STATE_HOLD, RUN_STATE_TRACK, allocate
from hil.ports import free_tcp_port as free_port  # tests/integration imports it from here
from hil.robot.model import DeltaParams, fk, ik

__all__ = ["column", "free_port", "read_rrd", "synthetic_run", "texts"]


def synthetic_run(n: int, seed: int = 0) -> np.ndarray:
    """A kinematically consistent record: x_d on a circle, q = IK(x_d) + noise, x = FK(q)."""
    rng = np.random.default_rng(seed)
    p = DeltaParams()
    rec = allocate(n)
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
    for name in ("qd_d", "qdd_d", "qd", "e2", "int_e2", "tau_cmd_nm"):
        rec[name] = rng.normal(size=(n, 3))
    rec["tau_applied_nm"] = np.clip(rec["tau_cmd_nm"] * 20.0, -23.0, 23.0)
    rec["gain_ks"] = 1.35 + rng.random((n, 3))
    rec["gain_alpha"] = 0.3 + 0.2 * rng.random((n, 3))
    rec["period_s"] = 1e-3 + rng.normal(scale=2e-5, size=n)
    rec["lateness_s"] = np.abs(rng.normal(scale=3e-5, size=n))
    rec["compute_s"] = 1.5e-4 + np.abs(rng.normal(scale=1e-5, size=n))
    rec["run_state"] = RUN_STATE_TRACK
    rec["run_state"][n - n // 10 :] = RUN_STATE_HOLD
    rec["missed"][n // 2] = 1
    rec["safety_flags"][n // 3 : n // 3 + 5] = 0x4
    rec["statusword"] = 0x1237
    rec["fresh_mask"] = 7
    assert rec.dtype == CYCLE_DTYPE
    return rec


def _flat(arr, times: int):
    for _ in range(times):
        arr = arr.flatten()
    return arr.to_numpy(zero_copy_only=False)


def read_rrd(path: str | Path) -> dict[str, dict]:
    """Per entity: {"cycle": int64 array (sorted), "t_ns": ..., column name: values} of the
    temporal data, plus "static" columns. Values keep Rerun's stored precision."""
    from rerun.chunk import RrdReader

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
        d = rows[ch.entity_path]
        n = rb.num_rows
        d["cycle"].append(rb.column("cycle").to_numpy() if "cycle" in names else np.full(n, -1))
        d["t_ns"].append(
            rb.column("t").cast("int64").to_numpy(zero_copy_only=False) if "t" in names else np.full(n, -1)
        )
        for name in names:
            if ":" in name:
                d[name].append(rb.column(name))
    out: dict[str, dict] = {}
    for ent, d in rows.items():
        cyc = np.concatenate(d["cycle"])
        order = np.argsort(cyc, kind="stable")
        e = {"cycle": cyc[order], "t_ns": np.concatenate(d["t_ns"])[order], "static": static.get(ent, {})}
        for name, parts in d.items():
            if name in ("cycle", "t_ns"):
                continue
            e[name] = ([item for p in parts for item in p.to_pylist()], order)
        out[ent] = e
    for ent, st in static.items():
        out.setdefault(ent, {"cycle": np.zeros(0, np.int64), "static": st})
    return out


def column(entity: dict, name: str, shape_per_row: tuple[int, ...], dtype=np.float64) -> np.ndarray:
    """A list column of `entity` as an array (rows, *shape_per_row), in cycle order."""
    items, order = entity[name]
    arr = np.array([np.asarray(x, dtype=dtype).reshape(shape_per_row) for x in items])
    return arr[order]


def texts(entity: dict) -> list[str]:
    items, order = entity["TextLog:text"]
    return [items[i][0] for i in order]
