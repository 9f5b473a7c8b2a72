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

Events are not stored in the run record: the replay derives them from the record itself
(run-state changes, safety flags raised and cleared, missed deadlines).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_NAMES, RUN_STATE_TRACK
from hil.data.runlog import column_names, records_from_table

META_KEY = b"delta_hil.run"
RUN_INFO = "events/run"
CHUNK_ROWS = 2000


class ReplayError(Exception):
    """A run file that cannot be replayed (message names the file and the problem)."""


class LoadedRun(NamedTuple):
    records: np.ndarray
    meta: dict  # the run metadata ({} for a file without it)
    reader: str  # which reader took the file
    diagnostics: list[dict]  # the law's declared diagnostics, the rows of records["diag"]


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


def read_parquet_records(path: str | Path) -> tuple[np.ndarray, dict, list[dict]]:
    """Rows of the record, the metadata dict ({} if none) and the declared diagnostics from
    a run Parquet file."""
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


def load_run(path: str | Path) -> LoadedRun:
    """The run at `path`: hil.data.runlog.read_run when it accepts the file, else our reader."""
    try:
        from hil.data.runlog import RunLogError, diagnostics_of, read_run
    except ImportError:
        rec, meta, diagnostics = read_parquet_records(path)
        return LoadedRun(rec, meta, "dashboards.replay", diagnostics)
    try:
        rec, meta = read_run(path)
        return LoadedRun(_only_where_the_law_ran(rec, meta), meta, "hil.data.runlog", diagnostics_of(meta))
    except RunLogError as exc:
        # files with our columns but not our metadata still replay; anything else is refused
        try:
            rec, meta, diagnostics = read_parquet_records(path)
        except ReplayError:
            raise ReplayError(str(exc)) from exc
        return LoadedRun(rec, meta, "dashboards.replay", diagnostics)


def derived_events(rec: np.ndarray) -> list[dict]:
    """Events of the run, rebuilt from the rows: state changes, safety flags, overruns."""
    out: list[dict] = []
    if len(rec) == 0:
        return out

    def at(i: int, kind: str, **f: Any) -> None:
        out.append({"kind": kind, "k": int(rec["cycle"][i]), "t_s": float(rec["t_s"][i]), **f})

    state = rec["run_state"].astype(np.int64)
    at(0, "state", state=RUN_STATE_NAMES.get(int(state[0]), int(state[0])))
    for i in np.flatnonzero(np.diff(state)) + 1:
        at(int(i), "state", state=RUN_STATE_NAMES.get(int(state[i]), int(state[i])))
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


def replay(
    path: str | Path,
    logger: Any,
    chunk_rows: int = CHUNK_ROWS,
    loaded: LoadedRun | None = None,
) -> dict:
    """Log the run at `path` through `logger` (a RerunLogger), with the panels of its law's
    diagnostics; returns a summary. `loaded` is what `load_run(path)` returned, when the
    caller read the file first (to refuse a bad file before it opens a recording)."""
    import rerun as rr

    run = loaded if loaded is not None else load_run(path)
    rec, meta = run.records, run.meta
    logger.set_diagnostics(run.diagnostics)
    logger.log_static()
    logger.log_pose_styles()
    if meta:
        # its own entity: static data on "events" would hide the timed events there
        shown = {k: meta[k] for k in _META_SHOWN if k in meta}
        law = meta.get("law") if isinstance(meta.get("law"), dict) else {}
        if law.get("name"):
            shown["law"] = law["name"]
        logger.rec.log(RUN_INFO, rr.TextLog("run: " + json.dumps(shown, default=str)), static=True)
    for i in range(0, len(rec), chunk_rows):
        logger.log_rows(rec[i : i + chunk_rows])
    events = derived_events(rec)
    for ev in events:
        logger.log_event(ev)
    return {
        "rows": len(rec),
        "events": len(events),
        "reader": run.reader,
        "poses": logger.poses_logged,
        "diagnostics": [d["name"] for d in run.diagnostics],
    }


_META_SHOWN = ("run_id", "start_time_utc", "end_reason", "n_cycles", "software_version", "git_describe")
