"""`hil dashboard --replay RUN.parquet`: a saved run logged to Rerun exactly as a live one.

The run record (hil/data/runlog.py) has one row per cycle: scalar fields of the record as
columns of the same name, vector fields as `<name>_0, <name>_1, <name>_2`, each diagnostic the
run's law declared as `diag_<name>_0.._2` (its unit in the field's metadata), run metadata as
JSON under the schema metadata key `delta_hil.run` (the law's declaration in it:
`record_dtype.diagnostics`). `hil.data.runlog.read_run` reads and checks it;
`read_parquet_records` is this module's own reader of the same layout, used when
`hil.data.runlog` is not importable and for Parquet files that have the columns but not the
metadata (another tool's export: the diagnostics are then the `diag_*` columns, with the units
of their metadata).

The dashboard's panels of the law's diagnostics come from that declaration
(`LoadedRun.diagnostics`), as live ones come from the telemetry schema.

Schema 4 (issue 21, a service's record) adds the law's gains in force per cycle (the `gains`
field, in the order of the metadata's `record_dtype.gain_names`; `LoadedRun.gains`) and the job
number (`job`). Our own reader takes them from the columns `gain_<name>` (or raw slots
`gain_<i>`) and `job`; the record's events from RUN.events.jsonl next to it. A service
writes one record per job: `load_run(DIRECTORY)` (or `load_service(paths)`) takes every
record of a directory and `replay` logs them one after the other in cycle order, each with its
own law's panels (the blueprint shows every law's), the job history and the commands. Records
that overlap in cycles are not one service's: refused.

Events: those kept in the record (its events file or the metadata's `events`: service, job_start, job_end,
command, gains, ...) are logged as they were; the replay also derives events from the rows
(run-state changes, safety flags raised and cleared, missed deadlines), of the kinds the record
does not keep. A job record without job events gets its job's start and end from its rows and
metadata.
"""

from __future__ import annotations

import itertools
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dashboards import blueprint as bp
from dashboards.telemetry_decode import LawPanels, TelemetryDecodeError, parse_gains
from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_NAMES, RUN_STATE_TRACK
from hil.data.runlog import column_names, records_from_table

META_KEY = b"delta_hil.run"
RUN_INFO = "events/run"
CHUNK_ROWS = 2000
GAIN_COLUMN = "gain_{}"  # the gain named {} (hil.data.runlog's schema-4 layout)
JOB_COLUMN = "job"
EVENTS_SUFFIX = ".events.jsonl"  # next to RUN.parquet: RUN.events.jsonl, the record's events
EVENTS_MAX = 1_000_000  # lines read of an events file
# run state 7 (schema 4): the hold law between a service's jobs
_STATE_NAMES = {7: "idle", **RUN_STATE_NAMES}
_SERVICE_EVENT_KINDS = ("service", "job_start", "job_end", "command", "gains")


class ReplayError(Exception):
    """A run file that cannot be replayed (message names the file and the problem)."""


class LoadedRun(NamedTuple):
    records: np.ndarray
    meta: dict  # the run metadata ({} for a file without it)
    reader: str  # which reader took the file
    diagnostics: list[dict]  # the law's declared diagnostics, the rows of records["diag"]
    gains: Sequence[dict] = ()  # the law's declared gains, the entries of records["gains"]
    path: str = ""
    kept_events: Sequence[dict] = ()  # the record's events file (RUN.events.jsonl)

    @property
    def law(self) -> LawPanels:
        law = self.meta.get("law") if isinstance(self.meta.get("law"), dict) else {}
        return LawPanels(str(law.get("name", "") or ""), list(self.diagnostics), list(self.gains))

    @property
    def events(self) -> list[dict]:
        """The events the record keeps (schema 4: its events file, or its metadata's
        `events`), oldest first."""
        raw = self.meta.get("events")
        kept = [e for e in raw if isinstance(e, dict)] if isinstance(raw, list) else []
        return kept + list(self.kept_events)


class LoadedService(NamedTuple):
    """A service's records (one per job), in cycle order."""

    parts: list[LoadedRun]
    reader: str

    @property
    def diagnostics(self) -> list[dict]:
        """Every law's diagnostics, each name once (the first declaration of it)."""
        return _union(p.diagnostics for p in self.parts)

    @property
    def gains(self) -> list[dict]:
        return _union(p.gains for p in self.parts)


def _union(decls: Any) -> list[dict]:
    out: dict[str, dict] = {}
    for decl in decls:
        for d in decl:
            out.setdefault(d["name"], d)
    return list(out.values())


_DIAG_COLUMN = re.compile(r"^diag_([a-z][a-z0-9_]*)_([0-2])$")


def diagnostics_from_columns(schema: Any) -> list[dict]:
    """The diagnostics of a run file without our metadata: its diag_<name>_<j> columns, in
    order, with the unit of their field metadata."""
    out: dict[str, dict] = {}
    for f in schema:
        m = _DIAG_COLUMN.match(f.name)
        if m and m.group(1) not in out:
            unit = (f.metadata or {}).get(b"unit", b"").decode("utf-8", "replace")
            out[m.group(1)] = {"name": m.group(1), "unit": unit, "help": "", "role": "signal", "against": ""}
    return list(out.values())


def gains_of(meta: dict) -> list[dict]:
    """The gains a run's record holds per cycle ({name, unit, help}, in the order of the
    `gains` field: its `record_dtype.gain_names`, the units of the law's declaration), from
    its metadata; [] for a record that has none (schema 3). ReplayError if unusable."""
    dt = meta.get("record_dtype") if isinstance(meta.get("record_dtype"), dict) else {}
    law = dt.get("law") if isinstance(dt.get("law"), dict) else meta.get("law")
    try:
        if "gain_names" not in dt:
            return []  # before schema 4: no gains per cycle
        declared = parse_gains(law.get("gains") if isinstance(law, dict) else None)
        # the record's own list of its gains fields, in order; units from the declaration
        names = parse_gains(dt["gain_names"])
    except TelemetryDecodeError as exc:
        raise ReplayError(f"the run metadata's law: {exc}") from exc
    units = {g["name"]: g for g in declared}
    return [units.get(g["name"], g) for g in names]


def _with_service_fields(rec: np.ndarray, pf: Any, gains: list[dict]) -> np.ndarray:
    """`rec` with the `gains` and `job` fields of a schema-4 file (its columns gains_<name> or
    gains_<i>, and job), when the file has them."""
    names = set(pf.schema_arrow.names)
    cols = [GAIN_COLUMN.format(g["name"]) for g in gains]
    if not cols or not all(c in names for c in cols):
        # no declaration (another tool's export): the gain_<name> columns in the file's order
        prefix = GAIN_COLUMN.format("")
        cols = [c for c in pf.schema_arrow.names if c.startswith(prefix)]
    has_job = JOB_COLUMN in names
    if not cols and not has_job:
        return rec
    extra = []
    if cols:
        extra.append(("gains", np.float64, (len(cols),)))
    if has_job:
        extra.append(("job", np.int32))
    own = [n for n in rec.dtype.names if n not in ("gains", "job")]  # hil.data's placeholders
    out = np.zeros(len(rec), dtype=np.dtype([*((n, rec.dtype[n]) for n in own), *extra]))
    for n in own:
        out[n] = rec[n]
    table = pf.read(columns=cols + ([JOB_COLUMN] if has_job else []))
    for i, c in enumerate(cols):
        out["gains"][:, i] = table.column(c).to_numpy()
    if has_job:
        out["job"] = table.column(JOB_COLUMN).to_numpy()
    return out


def read_parquet_records(path: str | Path) -> tuple[np.ndarray, dict, list[dict]]:
    """Rows of the record, the metadata dict ({} if none) and the declared diagnostics from
    a run Parquet file (with the `gains` and `job` fields of schema 4 where it has them)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise ReplayError(f"{p}: no such file")
    try:
        pf = pq.ParquetFile(p)
    except (pa.ArrowException, OSError) as exc:
        raise ReplayError(f"{p}: not a readable Parquet file: {exc}") from exc
    meta: dict = {}
    raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
    if raw is not None:
        try:
            got = json.loads(raw)
            meta = got if isinstance(got, dict) else {}
        except ValueError:
            meta = {}
    dt = meta.get("record_dtype")
    declared = dt.get("diagnostics") if isinstance(dt, dict) else None
    diagnostics = list(declared) if isinstance(declared, list) else diagnostics_from_columns(pf.schema_arrow)
    names = set(pf.schema_arrow.names)
    wanted = column_names(diagnostics)
    missing = [c for c in wanted if c not in names]
    if missing:
        raise ReplayError(
            f"{p}: not a Delta HIL run record: columns missing ({', '.join(missing[:6])}"
            f"{', ...' if len(missing) > 6 else ''})"
        )
    try:
        table = pf.read(columns=wanted)
    except (pa.ArrowException, OSError) as exc:
        raise ReplayError(f"{p}: the data cannot be read: {exc}") from exc
    try:
        rec = records_from_table(table, diagnostics)
        rec = _with_service_fields(rec, pf, gains_of(meta))
    except ReplayError as exc:
        raise ReplayError(f"{p}: {exc}") from exc
    except (pa.ArrowException, ValueError, TypeError) as exc:
        raise ReplayError(f"{p}: a column has the wrong type: {exc}") from exc
    return rec, meta, diagnostics


# Where the law runs (hil.control.loop: approach, track, hold). A record of schema version 2
# has 0 rather than NaN in its diagnostics on the other rows.
_LAW_STATES = (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD)


def _only_where_the_law_ran(rec: np.ndarray, meta: dict) -> np.ndarray:
    if meta.get("record_schema_version") != 2 or "diag" not in (rec.dtype.names or ()):
        return rec
    idle = ~np.isin(rec["run_state"], _LAW_STATES)
    if idle.any():
        rec = rec.copy()
        rec["diag"][idle] = np.nan
    return rec


def load_run(path: str | Path) -> LoadedRun | LoadedService:
    """The run at `path`: hil.data.runlog.read_run when it accepts the file, else our reader.
    A directory: every record in it, a service's jobs (`load_service`)."""
    if Path(path).is_dir():
        return load_service(sorted(Path(path).glob("*.parquet")), source=str(path))
    try:
        from hil.data.runlog import RunLogError, diagnostics_of, read_run
    except ImportError:
        rec, meta, diagnostics = read_parquet_records(path)
        return LoadedRun(
            rec, meta, "dashboards.replay", diagnostics, _gains(path, meta, rec), str(path), read_events(path)
        )
    try:
        rec, meta = read_run(path)
        rec = _only_where_the_law_ran(rec, meta)
        return LoadedRun(
            rec,
            meta,
            "hil.data.runlog",
            diagnostics_of(meta),
            _gains(path, meta, rec),
            str(path),
            read_events(path),
        )
    except RunLogError as exc:
        # files with our columns but not our metadata still replay; anything else is refused
        try:
            rec, meta, diagnostics = read_parquet_records(path)
        except ReplayError:
            raise ReplayError(str(exc)) from exc
        return LoadedRun(
            rec, meta, "dashboards.replay", diagnostics, _gains(path, meta, rec), str(path), read_events(path)
        )


def read_events(path: str | Path) -> list[dict]:
    """The events file next to a record (RUN.events.jsonl: one JSON object a line); [] if
    there is none. Lines that are not a JSON object are skipped (a torn last line)."""
    p = Path(path)
    ev = p.with_name(p.stem + EVENTS_SUFFIX)
    if not ev.is_file():
        return []
    out = []
    try:
        with open(ev, encoding="utf-8", errors="replace") as f:
            for i, line in enumerate(f):
                if i >= EVENTS_MAX:
                    break
                try:
                    doc = json.loads(line)
                except ValueError:
                    continue
                if isinstance(doc, dict):
                    out.append(doc)
    except OSError as exc:
        raise ReplayError(f"{ev}: cannot be read: {exc}") from exc
    return out


def _gains(path: str | Path, meta: dict, rec: np.ndarray) -> list[dict]:
    """The declared gains of a record that has them per cycle (schema 4); [] before."""
    if "gains" not in (rec.dtype.names or ()):
        return []
    try:
        return gains_of(meta)
    except ReplayError as exc:
        raise ReplayError(f"{path}: {exc}") from exc


def _first_cycle(run: LoadedRun) -> int:
    if len(run.records):
        return int(run.records["cycle"][0])
    ks = [e["k"] for e in run.events if isinstance(e.get("k"), int)]
    return min(ks) if ks else -1


def load_service(paths: Any, source: str = "") -> LoadedService:
    """A service's records (a record per job), ordered by their first cycle. ReplayError for
    none, for a file that is not a record, and for records whose cycles overlap (not the
    records of one service: a service's cycle counts on across its jobs)."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise ReplayError(f"{source or 'the service'}: no record (*.parquet) to replay")
    parts = []
    for p in paths:
        run = load_run(p)
        if isinstance(run, LoadedService):
            raise ReplayError(f"{p}: a directory inside a service's records")
        parts.append(run)
    parts.sort(key=_first_cycle)
    spans = [
        (int(r.records["cycle"][0]), int(r.records["cycle"][-1]), r.path) for r in parts if len(r.records)
    ]
    for (a0, a1, pa), (b0, b1, pb) in itertools.pairwise(spans):
        if b0 <= a1:
            raise ReplayError(
                f"{pb} (cycles {b0}..{b1}) overlaps {pa} (cycles {a0}..{a1}): not the records of one "
                "service (its cycles count on from job to job); replay them one by one"
            )
    readers = sorted({r.reader for r in parts})
    return LoadedService(parts, "+".join(readers))


def derived_events(rec: np.ndarray) -> list[dict]:
    """Events of the run, rebuilt from the rows: state changes, safety flags, overruns."""
    out: list[dict] = []
    if len(rec) == 0:
        return out

    def at(i: int, kind: str, **f: Any) -> None:
        out.append({"kind": kind, "k": int(rec["cycle"][i]), "t_s": float(rec["t_s"][i]), **f})

    state = rec["run_state"].astype(np.int64)
    at(0, "state", state=_STATE_NAMES.get(int(state[0]), int(state[0])))
    for i in np.flatnonzero(np.diff(state)) + 1:
        at(int(i), "state", state=_STATE_NAMES.get(int(state[i]), int(state[i])))
    flags = rec["safety_flags"].astype(np.int64)
    prev = np.concatenate([[0], flags[:-1]])
    for i in np.flatnonzero(flags != prev):
        raised, cleared = int(flags[i] & ~prev[i]), int(prev[i] & ~flags[i])
        at(int(i), "safety", raised=f"0x{raised:x}", cleared=f"0x{cleared:x}", flags=f"0x{int(flags[i]):x}")
    missed = np.flatnonzero(rec["missed"] != 0)
    if missed.size:
        # one line per burst of overruns, not one per cycle
        starts = missed[np.concatenate([[True], np.diff(missed) > 1])]
        for i in starts:
            j = int(i)
            n = 1
            while j + n < len(rec) and rec["missed"][j + n]:
                n += 1
            at(j, "overrun", cycles=n)
    out.sort(key=lambda e: e["k"])
    return out


def job_events(run: LoadedRun) -> list[dict]:
    """The start and end of the job(s) of a record that keeps no job events, from its rows
    (`job`) and metadata (law, end reason, summary): for the job history of a replay."""
    rec, meta = run.records, run.meta
    if "job" not in (rec.dtype.names or ()) or len(rec) == 0:
        return []
    summary = meta.get("summary") if isinstance(meta.get("summary"), dict) else {}
    config = meta.get("config") if isinstance(meta.get("config"), dict) else {}
    trajectory = config.get("trajectory") if isinstance(config.get("trajectory"), dict) else {}
    out: list[dict] = []
    jobs = [int(j) for j in np.unique(rec["job"]) if j != 0]
    for job in jobs:
        rows = np.flatnonzero(rec["job"] == job)
        first, last = int(rows[0]), int(rows[-1])
        t0, t1 = float(rec["t_s"][first]), float(rec["t_s"][last])
        k0, k1 = int(rec["cycle"][first]), int(rec["cycle"][last])
        out.append(
            {
                "kind": "job_start", "k": k0, "t_s": t0, "job": job, "controller": run.law.name,
                "cycle": k0, "record": run.path, "trajectory": trajectory.get("kind"), "from_record": True,
            }
        )  # fmt: skip
        end = {"kind": "job_end", "k": k1, "t_s": t1, "job": job, "cycle": k1, "from_record": True}
        if len(jobs) == 1:  # the record's end reason and figures are its one job's
            end.update(end_reason=meta.get("end_reason"), rmse_x_mm=summary.get("rmse_x_mm"))
        out.append(end)
    return out


def _events_of(run: LoadedRun) -> list[dict]:
    """The events to log for a record: those it keeps, and those derived from its rows (of
    the kinds it does not keep; the job start and end when it keeps none)."""
    kept = run.events
    kinds = {e.get("kind") for e in kept}
    derived = [e for e in derived_events(run.records) if e["kind"] not in kinds]
    if not kinds & {"job_start", "job_end"}:
        derived += job_events(run)
    out = kept + derived

    def when(e: dict) -> int:
        for key in ("cycle", "k"):
            if isinstance(e.get(key), int) and not isinstance(e.get(key), bool):
                return int(e[key])
        return -1

    return sorted(out, key=when)


def _replay_part(run: LoadedRun, logger: Any, chunk_rows: int) -> int:
    """Log one record: its law (for its jobs), its events, then its rows. Returns the number
    of events logged."""
    rec = run.records
    law = run.law
    jobs = "job" in (rec.dtype.names or ())
    if jobs:
        for job in np.unique(rec["job"]):
            if job != 0:
                logger.set_job_law(int(job), law)
    logger.record_dtype = rec.dtype
    logger.set_law(law, switch=not jobs)
    events = _events_of(run)
    for ev in events:
        logger.log_event(ev)  # a job_start the record keeps brings its job's law
    for i in range(0, len(rec), chunk_rows):
        logger.log_rows(rec[i : i + chunk_rows])
    return len(events)


def replay(
    path: str | Path,
    logger: Any,
    chunk_rows: int = CHUNK_ROWS,
    loaded: LoadedRun | LoadedService | None = None,
) -> dict:
    """Log the run at `path` through `logger` (a RerunLogger), with the panels of its law's
    diagnostics; returns a summary. `loaded` is what `load_run(path)` returned, when the
    caller read the file first (to refuse a bad file before it opens a recording). A
    directory (or a LoadedService): a service's records, one after the other."""
    import rerun as rr

    run = loaded if loaded is not None else load_run(path)
    if isinstance(run, LoadedService):
        return replay_service(run, logger, chunk_rows)
    rec, meta = run.records, run.meta
    logger.set_diagnostics(run.diagnostics)
    logger.log_static()
    logger.log_pose_styles()
    if meta:
        # its own entity: static data on "events" would hide the timed events there
        shown = {k: meta[k] for k in _META_SHOWN if k in meta}
        if run.law.name:
            shown["law"] = run.law.name
        logger.rec.log(RUN_INFO, rr.TextLog("run: " + json.dumps(shown, default=str)), static=True)
    n_events = _replay_part(run, logger, chunk_rows)
    if run.gains or logger.service:
        # the blueprint the recording was opened with knows only the diagnostics
        logger.rec.send_blueprint(
            logger.blueprint(run.diagnostics, run.gains), make_active=True, make_default=True
        )
    return {
        "rows": len(rec),
        "events": n_events,
        "reader": run.reader,
        "poses": logger.poses_logged,
        "diagnostics": [d["name"] for d in run.diagnostics],
        "gains": [g["name"] for g in run.gains],
        "jobs": logger.jobs_started,
        "commands": logger.commands_logged,
    }


def replay_service(service: LoadedService, logger: Any, chunk_rows: int = CHUNK_ROWS) -> dict:
    """Log a service's records one after the other, each with its law's panels (at each
    change of law the lines of the one before end); the blueprint shows every law's panels,
    the service's state, its commands and its job history."""
    import rerun as rr

    logger.service = True
    logger.log_static()
    logger.log_pose_styles()
    n_events = 0
    for run in service.parts:
        if len(run.records):
            k0, t0 = int(run.records["cycle"][0]), float(run.records["t_s"][0])
            info = {k: run.meta[k] for k in _META_SHOWN if k in run.meta}
            info.update(law=run.law.name, record=run.path)
            logger._log_at(
                (t0, k0),
                bp.JOBS_LOG,
                rr.TextLog("record: " + json.dumps(info, default=str), level=rr.TextLogLevel.INFO),
            )
        n_events += _replay_part(run, logger, chunk_rows)
    logger.rec.send_blueprint(
        logger.blueprint(service.diagnostics, service.gains), make_active=True, make_default=True
    )
    return {
        "rows": sum(len(p.records) for p in service.parts),
        "records": [p.path for p in service.parts],
        "events": n_events,
        "reader": service.reader,
        "poses": logger.poses_logged,
        "diagnostics": [d["name"] for d in service.diagnostics],
        "gains": [g["name"] for g in service.gains],
        "jobs": logger.jobs_started,
        "commands": logger.commands_logged,
        "law_switches": logger.law_switches,
    }


_META_SHOWN = ("run_id", "start_time_utc", "end_reason", "n_cycles", "software_version", "git_describe")
