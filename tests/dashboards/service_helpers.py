"""Synthetic schema-4 records and events of a service (`hil serve`, spec-21 sections 4-5), a
Zenoh publisher of them, and the oracle of what the dashboard must draw.

TODO(issue 21): switch `service_dtype` to `hil.data.record.cycle_dtype(n_diag, n_gains)` and
`service_schema` to `schema_json` once schema version 4 lands; `ZenohService` to the
TelemetryPublisher once it publishes schema 4 and re-puts the schema at each job.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.data.record import BASE_FIELDS, RUN_STATE_TRACK, schema_dict
from tests.dashboards.helpers import synthetic_run

SERVICE_SCHEMA_VERSION = 4
RUN_STATE_IDLE = 7  # spec-21 section 5: the hold law between jobs
MAX_DIAGNOSTICS = 8  # [service] max_diagnostics
MAX_GAINS = 16  # [service] max_gains


def service_dtype(n_diag: int = MAX_DIAGNOSTICS, n_gains: int = MAX_GAINS) -> np.dtype:
    """The schema-4 row as spec-21 section 5 states it: the base fields, `diag` (n_diag, 3),
    `gains` (n_gains,) float64, `job` int32."""
    return np.dtype(
        [
            *BASE_FIELDS,
            ("diag", np.float64, (n_diag, 3)),
            ("gains", np.float64, (n_gains,)),
            ("job", np.int32),
        ]
    )


def service_schema(dtype: np.dtype, law: dict | None) -> str:
    """The schema JSON of a service's record (version 4) whose current law is `law`."""
    doc = schema_dict(dtype, law)
    doc["version"] = SERVICE_SCHEMA_VERSION
    gains = (law or {}).get("gains", [])  # as hil.data.record.gain_names reads them
    doc["gain_names"] = [g["name"] if isinstance(g, dict) else str(g) for g in gains]
    return json.dumps(doc, default=str)


def gain_defaults(law: dict) -> dict[str, float]:
    return {g["name"]: float(g["default"]) for g in law["gains"]}


@dataclass
class Job:
    """One job of a service script: a law, its length, what happens during it (cycle offsets)."""

    law: dict
    cycles: int
    changes: dict[int, dict[str, float]] = field(default_factory=dict)  # accepted gain changes
    commands: list[tuple[int, str, dict, str]] = field(
        default_factory=list
    )  # (offset, outcome, args, reason)
    hold_after: int = 150  # cycles of the hold law (job 0) after it; 0: the next job at once
    rmse_x_mm: float | None = 0.5


@dataclass
class ServiceRun:
    rec: np.ndarray
    events: list[dict]
    laws: dict[int, dict]  # job -> its law declaration
    spans: dict[int, tuple[int, int]]  # job -> (first, last) cycle


def service_run(
    jobs: list[Job], hold_before: int = 120, seed: int = 0, dtype: np.dtype | None = None
) -> ServiceRun:
    """Rows and events of a service running `jobs` one after another, as spec-21 describes
    them: job 0 (the hold law, run state idle, NaN diagnostics and gains) before, between and
    after the jobs; each job's rows with its law's diagnostics and gains in force (NaN padded),
    its gain changes stepping at their cycle; the events (service, command, job_start, gains,
    job_end) at the cycles where they take effect."""
    dtype = service_dtype() if dtype is None else dtype
    n = hold_before + sum(j.cycles + j.hold_after for j in jobs)
    base = synthetic_run(n, seed=seed, law={"diagnostics": []})
    rec = np.zeros(n, dtype=dtype)
    for f in base.dtype.names:
        if f != "diag":
            rec[f] = base[f]
    rec["diag"] = np.nan
    rec["gains"] = np.nan
    rec["run_state"] = RUN_STATE_IDLE
    rec["job"] = 0
    rng = np.random.default_rng(seed + 100)
    events: list[dict] = []

    def ev(k: int, kind: str, **f: Any) -> None:
        events.append(
            {"kind": kind, "seq": len(events), "k": k, "t_s": k * 1e-3, "wall_time": 1.7e9 + k * 1e-3, **f}
        )

    ev(0, "service", state="starting", job=None)
    ev(0, "service", state="holding", job=None)
    laws: dict[int, dict] = {}
    spans: dict[int, tuple[int, int]] = {}
    k = hold_before
    for number, job in enumerate(jobs, start=1):
        law = job.law
        laws[number] = law
        k0, k1 = k, k + job.cycles
        spans[number] = (k0, k1 - 1)
        run_args = {"controller": law["name"], "cycles": job.cycles}
        ev(
            k0,
            "command",
            op="run",
            id=f"run-{number}",
            **{"from": "alice"},
            cycle=k0,
            outcome="accepted",
            args=run_args,
        )
        ev(
            k0,
            "job_start",
            job=number,
            controller=law["name"],
            law=law,
            cycle=k0,
            record=f"/srv/job-{number}.parquet",
            trajectory="pick_and_place",
        )
        ev(k0, "service", state="running", job=number)
        rows = slice(k0, k1)
        rec["job"][rows] = number
        rec["run_state"][rows] = RUN_STATE_TRACK
        for i, d in enumerate(law["diagnostics"]):
            values = (
                1.0 + i + rng.random((job.cycles, 3))
                if d["role"] == "gain"
                else rng.normal(size=(job.cycles, 3))
            )
            rec["diag"][rows, i] = values
        gains = gain_defaults(law)
        names = list(gains)
        rec["gains"][rows, : len(names)] = [gains[g] for g in names]
        for off in sorted(job.changes):
            gains.update(job.changes[off])
            rec["gains"][k0 + off : k1, : len(names)] = [gains[g] for g in names]
            ev(
                k0 + off,
                "command",
                op="gains",
                id=f"g{number}-{off}",
                **{"from": "bob"},
                cycle=k0 + off,
                outcome="accepted",
                args={"set": job.changes[off]},
            )
            ev(k0 + off, "gains", cycle=k0 + off, gains=dict(gains))
        for off, outcome, args, reason in job.commands:
            extra = {"reason": reason} if reason else {}
            ev(
                k0 + off,
                "command",
                op="gains",
                id=f"x{number}-{off}",
                **{"from": "carol"},
                cycle=k0 + off,
                outcome=outcome,
                args=args,
                **extra,
            )
        ev(k1 - 1, "job_end", job=number, cycle=k1 - 1, end_reason="completed", rmse_x_mm=job.rmse_x_mm)
        if job.hold_after:
            ev(k1, "service", state="holding", job=None)
        k = k1 + job.hold_after
    ev(n - 1, "service", state="stopping", job=None)
    events.sort(key=lambda e: e["k"])  # stable: the order of a cycle's events is kept
    return ServiceRun(rec, events, laws, spans)


# ------------------------------------------------------------------------------ the oracle
def law_rows(run: ServiceRun) -> list[dict | None]:
    """Per row, the law the dashboard must draw it with (None: the hold, job 0)."""
    return [run.laws.get(int(j)) for j in run.rec["job"]]


def expected_series(run: ServiceRun, kind: str) -> dict[str, tuple[np.ndarray, list[int]]]:
    """Per entity of the laws' `kind` ("diag" or "gains"): the (n, m) values it must hold
    (NaN where none) and the cycles of its rr.Clear: where a stretch with a value ends,
    at a row without one or at a change of law."""
    per_row = law_rows(run)
    rec = run.rec
    paths: dict[str, np.ndarray] = {}
    for i, law in enumerate(per_row):
        if law is None:
            continue
        if kind == "diag":
            for j, d in enumerate(law["diagnostics"]):
                path = f"{'gains' if d['role'] == 'gain' else 'diagnostics'}/{d['name']}"
                paths.setdefault(path, np.full((len(rec), 3), np.nan))[i] = rec["diag"][i, j]
        else:
            for j, g in enumerate(law["gains"]):
                paths.setdefault(f"gains_in_force/{g['name']}", np.full((len(rec), 1), np.nan))[i] = rec[
                    "gains"
                ][i, j]
    out = {}
    for path, want in paths.items():
        ok = np.isfinite(want).any(axis=1)
        clears = [
            int(rec["cycle"][i])
            for i in range(1, len(rec))
            if ok[i - 1] and (not ok[i] or per_row[i] is not per_row[i - 1])
        ]
        out[path] = (want, clears)
    return out


# ------------------------------------------------------------------------------ Zenoh
class ZenohService:
    """A service's telemetry on real Zenoh (a loopback peer listening on 127.0.0.1:port):
    the schema (put, and answered on its queryable), batches of rows with the 32-byte header,
    events as JSON. What `hil serve` publishes, per docs/telemetry.md and spec-21."""

    def __init__(self, rig: str, port: int, schema: str, batch: int = 20) -> None:
        import zenoh

        from hil.telemetry.zenoh_config import ZenohOptions, build_config_json5

        cfg = build_config_json5(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))  # scouting off, loopback
        self.session = zenoh.open(zenoh.Config.from_json5(cfg))
        base = f"hil/{rig}"
        self.tel = self.session.declare_publisher(f"{base}/telemetry")
        self.ev = self.session.declare_publisher(f"{base}/events")
        self.schema_key = f"{base}/schema"
        self.schema = schema
        self.q_schema = self.session.declare_queryable(self.schema_key, zenoh.handlers.RingChannel(16))
        self.batch = batch
        self.seq = 0
        self.event_seq = 0
        self.session.put(self.schema_key, schema)

    def serve_queries(self) -> None:
        while (q := self.q_schema.try_recv()) is not None:
            q.reply(self.schema_key, self.schema)

    def put_schema(self, schema: str) -> None:
        self.schema = schema
        self.session.put(self.schema_key, schema)

    def rows(self, rec: np.ndarray, k0: int, k1: int, version: int = SERVICE_SCHEMA_VERSION) -> None:
        """Rows k0..k1-1 in batches, paced at about 1 kHz."""
        from hil.telemetry.wire import pack_header

        for a in range(k0, k1, self.batch):
            part = rec[a : min(a + self.batch, k1)]
            header = pack_header(version, rec.dtype.itemsize, len(part), self.seq, int(part["cycle"][0]))
            self.tel.put(part.tobytes(), attachment=header)
            self.seq += 1
            self.serve_queries()
            time.sleep(len(part) * 1e-3)

    def event(self, doc: dict) -> None:
        self.ev.put(json.dumps(doc))

    def has_dashboard(self) -> bool:
        self.serve_queries()
        return bool(self.tel.matching_status.matching)

    def close(self) -> None:
        self.session.close()
