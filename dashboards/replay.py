"""`hil dashboard --replay RUN.parquet`: a saved run logged to Rerun exactly as a live one.

The run record (hil/data/runlog.py) has one row per cycle: scalar fields of CYCLE_DTYPE as
columns of the same name, vector fields as `<name>_0, <name>_1, <name>_2`, run metadata as
JSON under the schema metadata key `delta_hil.run`. `hil.data.runlog.read_run` reads and checks
it; `read_parquet_records` is this module's own reader of the same layout, used when
`hil.data.runlog` is not importable and for Parquet files that have the columns but not the
metadata (another tool's export).

Events are not stored in the run record: the replay derives them from the record itself
(run-state changes, safety flags raised and cleared, missed deadlines).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from hil.data.record import RUN_STATE_NAMES
from hil.data.runlog import column_names, records_from_table

META_KEY = b"delta_hil.run"
RUN_INFO = "events/run"
CHUNK_ROWS = 2000


class ReplayError(Exception):
    """A run file that cannot be replayed (message names the file and the problem)."""


def read_parquet_records(path: str | Path) -> tuple[np.ndarray, dict]:
    """Rows of CYCLE_DTYPE and the metadata dict ({} if none) from a run Parquet file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise ReplayError(f"{p}: no such file")
    try:
        pf = pq.ParquetFile(p)
    except (pa.ArrowException, OSError) as exc:
        raise ReplayError(f"{p}: not a readable Parquet file: {exc}") from exc
    names = set(pf.schema_arrow.names)
    wanted = column_names()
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
        rec = records_from_table(table)
    except (pa.ArrowException, ValueError, TypeError) as exc:
        raise ReplayError(f"{p}: a column has the wrong type: {exc}") from exc
    meta: dict = {}
    raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
    if raw is not None:
        try:
            got = json.loads(raw)
            meta = got if isinstance(got, dict) else {}
        except ValueError:
            meta = {}
    return rec, meta


def load_run(path: str | Path) -> tuple[np.ndarray, dict, str]:
    """(records, metadata, reader name): hil.data.runlog.read_run when it accepts the file."""
    try:
        from hil.data.runlog import RunLogError, read_run
    except ImportError:
        rec, meta = read_parquet_records(path)
        return rec, meta, "dashboards.replay"
    try:
        rec, meta = read_run(path)
        return rec, meta, "hil.data.runlog"
    except RunLogError as exc:
        # files with our columns but not our metadata still replay; anything else is refused
        try:
            rec, meta = read_parquet_records(path)
        except ReplayError:
            raise ReplayError(str(exc)) from exc
        return rec, meta, "dashboards.replay"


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
    loaded: tuple[np.ndarray, dict, str] | None = None,
) -> dict:
    """Log the run at `path` through `logger` (a RerunLogger); returns a summary. `loaded` is
    what `load_run(path)` returned, when the caller read the file first (to refuse a bad file
    before it opens a recording)."""
    import rerun as rr

    rec, meta, reader = loaded if loaded is not None else load_run(path)
    logger.log_static()
    logger.log_pose_styles()
    if meta:
        # its own entity: static data on "events" would hide the timed events there
        shown = {k: meta[k] for k in _META_SHOWN if k in meta}
        logger.rec.log(RUN_INFO, rr.TextLog("run: " + json.dumps(shown, default=str)), static=True)
    for i in range(0, len(rec), chunk_rows):
        logger.log_rows(rec[i : i + chunk_rows])
    events = derived_events(rec)
    for ev in events:
        logger.log_event(ev)
    return {"rows": len(rec), "events": len(events), "reader": reader, "poses": logger.poses_logged}


_META_SHOWN = ("run_id", "start_time_utc", "end_reason", "n_cycles", "software_version", "git_describe")
