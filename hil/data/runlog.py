"""The complete run record: every cycle of a run, kept even when the process is killed.

During the run the rows (`hil.data.record.cycle_dtype`: the base fields and the law's declared
diagnostics) go into a preallocated memory-mapped file
`RUN.live.npy`, sized for the run's maximum number of cycles, so that recording a cycle is a
store into memory: no syscall, no allocation, no I/O wait in the 1 kHz path. The kernel
writes the pages back in its own time; a process that dies (SIGKILL, a crash) leaves all its
committed rows in the page cache and so in the file. The number of committed rows lives in a
16-byte trailer after the rows of the same file (`magic, count`), stored by `commit` after
the row itself, so a reader never sees a half-written committed row. A JSON sidecar
`RUN.live.json` holds the metadata written at start.

`finalize(end_reason, summary)` writes `RUN.parquet` (one row per cycle, vector fields
flattened to `<name>_0.._2`, each declared diagnostic as `diag_<name>_0.._2` with its unit
in the field's metadata, the run metadata as JSON in the schema metadata under
`delta_hil.run`, the law's declaration under its "law" key) and removes the live files.
`recover(live_path)` does the same for the live file of a process that was killed, with end
reason "recovered". `read_run` reads a Parquet run back into records and refuses, with
`RunLogError`, a file that is not one of ours.

Finalizing in another process (a long-lived control process, `hil serve`): `hand_off()`
releases the writer's maps and leaves the live files as they are; `finalize_live(live_path,
end_reason, summary_extra)` then writes the same RUN.parquet from them (the summary of
`summarize` with `summary_extra` on top, as `hil run` builds it) in whatever process calls
it: `hil.data.finalizer.Finalizer` runs it in a child process. The writer then never imports
pyarrow. This module imports it only inside the functions that read or write Parquet, so a
writer that hands off its records stays without it (checked by tests/hil/test_finalizer.py):
under mlockall pyarrow's allocator made a control process's locked memory grow from 540 MB
to 1720 MB (docs/performance.md, "Footprint").

Hot path, measured (benchmarks/bench_runlog.py): `append(scratch)` of a 0-d record that the
loop filled in place (the out= buffers of controller and plant being views of its fields)
costs ~0.3 us a cycle; `commit` alone ~0.1 us. Filling the row view field by field (`r[name] =
...`, 25 numpy assignments) costs ~10 us, as it would in an ordinary in-memory array: the
memory map itself adds ~10 %.

The live .npy is a standard .npy file (np.load reads it; numpy ignores the trailer). A
machine crash (not a process crash) may lose the last seconds that were not written back.
"""

from __future__ import annotations

import ctypes
import datetime as _dt
import errno
import json
import os
import re
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from hil import __version__
from hil.data import record as _record
from hil.data.record import (
    BASE_FIELDS,
    BASE_UNITS,
    RECORD_SCHEMA_VERSION,
    RUN_STATE_NAMES,
    RUN_STATE_TRACK,
    cycle_dtype,
    diag_names,
    dtype_from_json,
    schema_dict,
)

RUN_FORMAT = "delta-hil.run"
RUN_FORMAT_VERSION = 1
META_KEY = b"delta_hil.run"
EVENTS_SUFFIX = ".events.jsonl"  # the record's events (commands and their outcomes), one JSON a line
READABLE_SCHEMA_VERSIONS = (2, 3, RECORD_SCHEMA_VERSION)  # 3: no gains/job fields; 2: see below
TRAILER_MAGIC = 0x31544E43_4C494844  # b"DHILCNT1" little-endian
TRAILER_BYTES = 16
LIVE_SUFFIX = ".live.npy"
SIDECAR_SUFFIX = ".live.json"

END_COMPLETED = "completed"
END_RECOVERED = "recovered"

_RUN_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class RunLogError(Exception):
    """A run record that cannot be created, written, read or recovered (message says why)."""


# --------------------------------------------------------------------------------------
# helpers
def _utc_now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")


def _json_default(o: Any) -> Any:
    if isinstance(o, (_dt.datetime, _dt.date, _dt.time)):
        return o.isoformat()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "__dataclass_fields__"):
        import dataclasses

        return dataclasses.asdict(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _dumps(doc: Any) -> str:
    try:
        return json.dumps(doc, default=_json_default, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise RunLogError(f"run metadata is not JSON serialisable: {exc}") from exc


_GIT_DESCRIBE: list[str | None] = []


def git_describe() -> str | None:
    """`git describe --always --dirty --tags` of the source tree, None outside a checkout."""
    if not _GIT_DESCRIBE:
        here = Path(__file__).resolve().parent
        try:
            out = subprocess.run(
                ["git", "describe", "--always", "--dirty", "--tags"],
                cwd=here,
                capture_output=True,
                text=True,
                timeout=5,
                check=False,
            )
            _GIT_DESCRIBE.append(out.stdout.strip() or None if out.returncode == 0 else None)
        except (OSError, subprocess.SubprocessError):
            _GIT_DESCRIBE.append(None)
    return _GIT_DESCRIBE[0]


def _header_len(path: Path) -> int:
    """Byte offset of the data in a .npy file."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            np.lib.format.read_array_header_1_0(f)
        else:
            np.lib.format.read_array_header_2_0(f)
        return f.tell()


def _live_paths(live_path: Path) -> tuple[str, Path, Path]:
    name = live_path.name
    if not name.endswith(LIVE_SUFFIX):
        raise RunLogError(f"{live_path}: not a live run file (expected a name ending {LIVE_SUFFIX})")
    run_id = name[: -len(LIVE_SUFFIX)]
    return run_id, live_path, live_path.with_name(run_id + SIDECAR_SUFFIX)


# The record of schema version 2 held the RISE laws' diagnostics as fields of their own.
LEGACY_V2_DIAGNOSTICS = [
    {"name": "e2", "unit": "rad/s", "help": "e2 = e1dot + alpha1 e1 (eq. 5a)", "role": "signal"},
    {"name": "int_e2", "unit": "rad", "help": "∫e2", "role": "signal"},
    {
        "name": "gain_ks",
        "unit": "1",
        "help": "K_s(.) + 1 (eq. 19a); k_s + 1 for RISE",
        "role": "gain",
        "against": "e2",
    },
    {
        "name": "gain_alpha",
        "unit": "1/s",
        "help": "(k_s0 + 1) alpha_2(.) (eq. 19b)",
        "role": "gain",
        "against": "int_e2",
    },
]


def _base_columns() -> list[tuple[str, str, int | None]]:
    """(column, field, element or None) of the base fields, in order."""
    out: list[tuple[str, str, int | None]] = []
    for f in BASE_FIELDS:
        name = f[0]
        if len(f) == 2:
            out.append((name, name, None))
        else:
            out.extend((f"{name}_{i}", name, i) for i in range(f[2][0]))
    return out


def column_names(diagnostics: list[dict] | None = None, gains: list[str] | None = None) -> list[str]:
    """The Parquet columns of a run record, in order: the base fields (vectors as name_0..
    name_2), every declared diagnostic as diag_<name>_0.. _2, then (schema 4) `job` and every
    declared gain in force as gain_<name>."""
    names = [c for c, _, _ in _base_columns()]
    for d in diag_names(diagnostics or []):
        names.extend(f"diag_{d}_{j}" for j in range(3))
    if gains is not None:
        names.append("job")
        names.extend(f"gain_{g}" for g in gains)
    return names


def _flatten(
    records: np.ndarray, diagnostics: list[dict], gains: list[str] | None = None
) -> dict[str, np.ndarray]:
    """Columns of a record array (see `column_names`)."""
    cols: dict[str, np.ndarray] = {}
    for col, name, i in _base_columns():
        cols[col] = np.ascontiguousarray(records[name] if i is None else records[name][:, i])
    for row, d in enumerate(diag_names(diagnostics)):
        for j in range(3):
            cols[f"diag_{d}_{j}"] = np.ascontiguousarray(records["diag"][:, row, j])
    if "job" in records.dtype.names:
        cols["job"] = np.ascontiguousarray(records["job"])
        for i, g in enumerate(gains or []):
            cols[f"gain_{g}"] = np.ascontiguousarray(records["gains"][:, i])
    return cols


def gains_of(meta: dict) -> list[str] | None:
    """The names of the gains a run's record holds per cycle (None: a schema-3 record, none)."""
    rd = meta.get("record_dtype") or {}
    if "gain_names" not in rd:
        return None
    return [str(g) for g in rd["gain_names"]]


def records_from_table(table: Any, diagnostics: list[dict], gains: list[str] | None = None) -> np.ndarray:
    """The record rows of a pyarrow table in the Parquet layout (the inverse of `_flatten`).
    Raises what pyarrow/numpy raise for a column of the wrong type: callers name the file.
    `gains` None (a schema-3 file): the gains field is NaN and `job` 0."""
    rec = np.zeros(table.num_rows, dtype=cycle_dtype(len(diagnostics), len(gains or [])))
    rec["gains"] = np.nan
    if gains is not None:
        rec["job"] = table.column("job").to_numpy()
        for i, g in enumerate(gains):
            rec["gains"][:, i] = table.column(f"gain_{g}").to_numpy()
    for col, name, i in _base_columns():
        values = table.column(col).to_numpy()
        if i is None:
            rec[name] = values
        else:
            rec[name][:, i] = values
    if not diagnostics:
        rec["diag"] = np.nan
    for row, d in enumerate(diag_names(diagnostics)):
        for j in range(3):
            rec["diag"][:, row, j] = table.column(f"diag_{d}_{j}").to_numpy()
    return rec


def _v2_column(name: str) -> str:
    """A schema-2 column's name in the diag_ layout (e2_0 -> diag_e2_0, ...; others as they are)."""
    return f"diag_{name}" if name.split("_")[0] in ("e2", "int", "gain") else name


def _legacy_v2_table(table: Any) -> Any:
    """A schema-2 table with its RISE diagnostic columns renamed to the diag_ layout."""
    return table.rename_columns([_v2_column(c) for c in table.column_names])


def diagnostics_of(meta: dict) -> list[dict]:
    """The diagnostics a run's record declares (its law's), from its metadata."""
    if meta.get("record_schema_version") == 2:
        return list(LEGACY_V2_DIAGNOSTICS)
    return list((meta.get("record_dtype") or {}).get("diagnostics", []))


def diag(records: np.ndarray, meta: dict, name: str) -> np.ndarray:
    """The (N, 3) column of the diagnostic `name` (KeyError naming those that exist)."""
    return records["diag"][:, _record.diag_index(diagnostics_of(meta), name)]


# --------------------------------------------------------------------------------------
class RunLog:
    """Writer of one run's record. Create it before the loop; `row`/`commit` in the loop.

    log = RunLog.create(out_dir, "run-0001", n_max=n_cycles + margin, metadata={...})
    r = log.row(k)            # structured row view into the memory map
    r["q"] = q; r["t_s"] = t  # ... fill every field
    log.commit(k)             # k must be log.count: rows are committed in order
    path = log.finalize("completed", summary)
    """

    def __init__(self, *_a: Any, **_k: Any):
        raise TypeError("use RunLog.create(dir, run_id, n_max, metadata)")

    @classmethod
    def create(
        cls,
        directory: str | os.PathLike,
        run_id: str,
        n_max: int,
        metadata: dict | None = None,
        *,
        law: dict | None = None,
        widths: tuple[int, int] | None = None,
    ) -> RunLog:
        """Allocate the live file for up to `n_max` cycles and write the JSON sidecar.

        `law`: the run's law declaration (`Law.declaration()`: name, gains, diagnostics); the
        record's dtype holds its diagnostics. None: a record without a law (no diagnostics).
        `widths`: (n_diag, n_gains) of the dtype when they are not the law's own (a service's
        records share one dtype for every law, NaN-padded: `hil.control.service`).

        `metadata` keys with a meaning: `config_toml` (the config text; parsed into `config`
        if that is not given), `config` (parsed, JSON-able). Anything else JSON-able is kept
        under `metadata`. Disk space is reserved now (posix_fallocate): a full disk is an
        error here, not a SIGBUS in the middle of the run.
        """
        if not isinstance(run_id, str) or not _RUN_ID_RE.match(run_id):
            raise RunLogError(
                f"run_id {run_id!r} is not a valid file stem: letters, digits, '.', '_', '-', "
                "starting with a letter or digit, at most 128 characters"
            )
        if run_id.endswith(".live"):
            raise RunLogError(f"run_id {run_id!r} must not end with '.live'")
        if isinstance(n_max, bool) or not isinstance(n_max, (int, np.integer)) or n_max < 1:
            raise RunLogError(f"n_max must be a positive integer number of cycles, got {n_max!r}")
        n_max = int(n_max)
        meta = dict(metadata or {})
        config_toml = meta.pop("config_toml", None)
        config = meta.pop("config", None)
        if config_toml is not None and not isinstance(config_toml, str):
            raise RunLogError("metadata['config_toml'] must be the TOML text (str)")
        if config is None and config_toml is not None:
            try:
                config = tomllib.loads(config_toml)
            except tomllib.TOMLDecodeError as exc:
                raise RunLogError(f"metadata['config_toml'] is not valid TOML: {exc}") from exc
        law = dict(law or {})
        n_diag, n_gains = widths or (len(law.get("diagnostics", [])), len(_record.gain_names(law)))
        dtype = cycle_dtype(n_diag, n_gains)
        doc = {
            "format": RUN_FORMAT,
            "run_format_version": RUN_FORMAT_VERSION,
            "record_schema_version": RECORD_SCHEMA_VERSION,
            "record_dtype": schema_dict(dtype, law),
            "law": {k: v for k, v in law.items() if k != "diagnostics"},
            "run_id": run_id,
            "software_version": __version__,
            "git_describe": git_describe(),
            "start_time_utc": _utc_now_iso(),
            "n_max": n_max,
            "pid": os.getpid(),
            "config_toml": config_toml,
            "config": config,
            "metadata": meta,
        }
        sidecar_text = _dumps(doc)  # refuse bad metadata before anything is created

        d = Path(directory)
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunLogError(f"cannot create the run directory {d}: {exc.strerror}") from exc
        live = d / (run_id + LIVE_SUFFIX)
        sidecar = d / (run_id + SIDECAR_SUFFIX)
        final = d / (run_id + ".parquet")
        for p in (live, sidecar, final):
            if p.exists():
                raise RunLogError(f"{p} already exists: choose another run id (never overwrite a run)")

        try:
            arr = np.lib.format.open_memmap(live, mode="w+", dtype=dtype, shape=(n_max,))
            header = arr.offset
            del arr
            data_end = header + n_max * dtype.itemsize
            with open(live, "r+b") as f:
                f.truncate(data_end + TRAILER_BYTES)
                try:
                    os.posix_fallocate(f.fileno(), 0, data_end + TRAILER_BYTES)
                except OSError as exc:
                    if exc.errno != errno.EOPNOTSUPP:  # a filesystem that cannot: sparse then
                        raise
            tmp = sidecar.with_suffix(".json.tmp")
            tmp.write_text(sidecar_text)
            os.replace(tmp, sidecar)
        except OSError as exc:
            for p in (live, sidecar):
                p.unlink(missing_ok=True)
            raise RunLogError(f"cannot create the live run file {live}: {exc}") from exc

        self = object.__new__(cls)
        self._open(live, sidecar, final, doc, header, n_max, count=0)
        self._write_trailer_magic()
        return self

    # -- internals -----------------------------------------------------------------------
    def _open(self, live, sidecar, final, doc, header, n_max, count):
        self.run_id = doc["run_id"]
        self.path_live = live
        self.path_sidecar = sidecar
        self.path_final = final
        self.path_events = final.with_name(self.run_id + EVENTS_SUFFIX)  # a service's commands, jobs
        self.doc = doc
        self.n_max = n_max
        self._header = header
        self.dtype = dtype_from_json(doc["record_dtype"])
        self.diagnostics = doc["record_dtype"]["diagnostics"]
        self.rows = np.memmap(live, dtype=self.dtype, mode="r+", offset=header, shape=(n_max,))
        self._trailer = np.memmap(
            live, dtype="<u8", mode="r+", offset=header + n_max * self.dtype.itemsize, shape=(2,)
        )
        # ctypes view of the count: storing it is a plain 8-byte store, no numpy dispatch.
        self._count_c = ctypes.c_uint64.from_buffer(self._trailer, 8)
        self._count = count
        self._finalized = False

    def _write_trailer_magic(self) -> None:
        self._trailer[0] = TRAILER_MAGIC
        self._count_c.value = 0

    # -- hot path ------------------------------------------------------------------------
    @property
    def count(self) -> int:
        """Number of committed rows."""
        return self._count

    def row(self, k: int) -> np.void:
        """Structured row k of the memory map, a view: assigning its fields writes the file."""
        return self.rows[k]

    def commit(self, k: int) -> None:
        """Row k is complete: count it (rows are committed in order, each once)."""
        if k != self._count:
            raise RunLogError(
                f"commit({k}) out of order: the next row to commit is {self._count}"
                if k < self.n_max
                else f"run log full: {self.n_max} rows allocated, commit({k})"
            )
        if k >= self.n_max:
            raise RunLogError(f"run log full: {self.n_max} rows allocated, commit({k})")
        self._count = k + 1
        self._count_c.value = k + 1  # after the row: a reader never sees a partial row

    def append(self, rec: np.ndarray) -> int:
        """Copy one filled record (0-d or 1-element array of this run's dtype) as the next row."""
        k = self._count
        if k >= self.n_max:
            raise RunLogError(f"run log full: {self.n_max} rows allocated")
        self.rows[k] = rec
        self.commit(k)
        return k

    # -- end of run ----------------------------------------------------------------------
    def finalize(self, end_reason: str, summary: dict | None = None) -> Path:
        """Write RUN.parquet with the committed rows, remove the live files; return the path.

        This imports pyarrow into the calling process and allocates there. Call it after
        leaving `hil.control.rt.realtime()`, and not at all in a process that keeps running
        loops (a service): there, `hand_off()` the record to `hil.data.finalizer`. Measured
        (benchmarks/bench_footprint.py, docs/performance.md "Footprint"): pyarrow's allocator
        reserves ~1.1 GB of address space at the first file written; a later
        mlockall(MCL_CURRENT) without MCL_ONFAULT faults all of it in and locks it (a control
        process at 1720 MB resident from its second run on, against 540 MB), and while
        mlockall(MCL_FUTURE) is in force every page pyarrow allocates is locked and
        pre-faulted (~3 s instead of ~0.2 s for a 60 s run).
        """
        if self._finalized:
            raise RunLogError(f"run {self.run_id} is already finalized ({self.path_final})")
        if not isinstance(end_reason, str) or not end_reason:
            raise RunLogError("end_reason must be a non-empty string")
        doc = dict(self.doc)
        doc["end_reason"] = end_reason
        doc["end_time_utc"] = _utc_now_iso()
        doc["n_cycles"] = self._count
        doc["summary"] = summary if summary is not None else {}
        meta_text = _dumps(doc)
        self.rows.flush()
        self._trailer.flush()
        _write_parquet(
            self.path_final,
            np.asarray(self.rows[: self._count]),
            meta_text,
            self.diagnostics,
            gains_of(self.doc),
        )
        self._finalized = True
        self.close()
        for p in (self.path_live, self.path_sidecar):
            p.unlink(missing_ok=True)
        return self.path_final

    def discard(self) -> None:
        """Remove a record that never held a row (a service's spare): its live files go."""
        if self._count:
            raise RunLogError(f"{self.path_live}: {self._count} rows committed, finalize it instead")
        self.close()
        for p in (self.path_live, self.path_sidecar):
            p.unlink(missing_ok=True)
        self._finalized = True

    def hand_off(self) -> Path:
        """Release this writer's maps and leave the live files for another process to
        finalize (`finalize_live`, `hil.data.finalizer`); returns the live file's path.

        Nothing is copied or flushed: the rows are in the page cache, which every process
        mapping the file sees (msync would only make the kernel write them back now, an I/O
        wait for nothing). No pyarrow, no allocation beyond the path. After it the log takes
        no rows and `__exit__` no longer finalizes it."""
        if self._finalized:
            raise RunLogError(f"run {self.run_id} is already finalized or handed off")
        self._finalized = True
        self._count_c = None  # drop the ctypes export first, then the maps
        self.rows = None
        self._trailer = None
        return self.path_live

    def close(self) -> None:
        """Flush and release the maps (if not finalized the live files stay: `recover` them)."""
        self._count_c = None  # drop the ctypes export first, then the maps
        for name in ("rows", "_trailer"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.flush()
                setattr(self, name, None)

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # Never lose a sample: an exception out of the loop still writes the Parquet file.
        if not self._finalized:
            reason = "error: " + f"{exc_type.__name__}: {exc}"[:200] if exc_type else "closed"
            self.finalize(reason)


def _write_parquet(
    path: Path, records: np.ndarray, meta_text: str, diagnostics: list[dict], gains: list[str] | None = None
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = _flatten(records, diagnostics, gains)
    units = {f"diag_{d['name']}_{j}": d["unit"] for d in diagnostics for j in range(3)}
    for col, name, _ in _base_columns():
        if name in BASE_UNITS:
            units[col] = BASE_UNITS[name]
    fields = [
        pa.field(c, pa.from_numpy_dtype(a.dtype), metadata={"unit": units[c]} if c in units else None)
        for c, a in cols.items()
    ]
    table = pa.table(cols, schema=pa.schema(fields)).replace_schema_metadata({META_KEY: meta_text.encode()})
    tmp = path.with_name(path.name + ".tmp")
    try:
        pq.write_table(table, tmp, compression="zstd", compression_level=1)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RunLogError(f"cannot write {path}: {exc}") from exc


# --------------------------------------------------------------------------------------
def read_run(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """Read RUN.parquet back: (records of the run's dtype, metadata dict). RunLogError if the
    file is missing, truncated, not Parquet, or not a Delta HIL run of a schema version this
    software reads (3, and 2 whose RISE diagnostics become the `diag` field)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise RunLogError(f"{p}: no such run file")
    try:
        pf = pq.ParquetFile(p)
    except (pa.ArrowException, OSError) as exc:
        raise RunLogError(f"{p}: not a readable Parquet file (truncated or another format): {exc}") from exc
    raw_meta = pf.schema_arrow.metadata or {}
    if META_KEY not in raw_meta:
        raise RunLogError(
            f"{p}: a Parquet file but not a Delta HIL run record (no {META_KEY.decode()} metadata)"
        )
    try:
        meta = json.loads(raw_meta[META_KEY])
    except (ValueError, UnicodeDecodeError) as exc:
        raise RunLogError(f"{p}: the run metadata is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != RUN_FORMAT:
        raise RunLogError(f"{p}: not a Delta HIL run record (format is not {RUN_FORMAT!r})")
    if meta.get("run_format_version") != RUN_FORMAT_VERSION:
        raise RunLogError(
            f"{p}: run format version {meta.get('run_format_version')!r}, this software reads "
            f"version {RUN_FORMAT_VERSION}"
        )
    version = meta.get("record_schema_version")
    if version not in READABLE_SCHEMA_VERSIONS:
        raise RunLogError(
            f"{p}: record schema version {version!r}, this software reads versions "
            f"{', '.join(map(str, READABLE_SCHEMA_VERSIONS))}"
        )
    diagnostics = diagnostics_of(meta)
    legacy = version == 2
    names = set(pf.schema_arrow.names)
    if legacy:
        names = {_v2_column(c) for c in names}
    gains = gains_of(meta)
    wanted = column_names(diagnostics, gains)
    missing = [c for c in wanted if c not in names]
    if missing:
        raise RunLogError(f"{p}: columns missing from the run record: {', '.join(missing[:8])}")
    try:
        table = pf.read()
    except (pa.ArrowException, OSError) as exc:
        raise RunLogError(f"{p}: the data pages cannot be read (corrupted file): {exc}") from exc
    if legacy:
        table = _legacy_v2_table(table)
        meta = dict(
            meta, record_dtype=schema_dict(cycle_dtype(len(diagnostics)), {"diagnostics": diagnostics})
        )
    n = table.num_rows
    if isinstance(meta.get("n_cycles"), int) and meta["n_cycles"] != n:
        raise RunLogError(f"{p}: {n} rows but the metadata says {meta['n_cycles']} cycles")
    try:
        rec = records_from_table(table.select(wanted), diagnostics, gains)
    except (pa.ArrowException, ValueError, TypeError) as exc:
        raise RunLogError(f"{p}: a column has the wrong type: {exc}") from exc
    return rec, meta


def read_live(live_path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """The committed rows and the sidecar metadata of a live (or orphan) run file."""
    live_path = Path(live_path)
    _, live, sidecar = _live_paths(live_path)
    if not live.is_file():
        raise RunLogError(f"{live}: no such live run file")
    try:
        doc = json.loads(sidecar.read_text())
    except FileNotFoundError as exc:
        raise RunLogError(f"{live}: its metadata sidecar {sidecar.name} is missing") from exc
    except (OSError, ValueError) as exc:
        raise RunLogError(f"{sidecar}: unreadable metadata sidecar: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT:
        raise RunLogError(f"{sidecar}: not a Delta HIL run sidecar")
    if doc.get("record_schema_version") not in (3, RECORD_SCHEMA_VERSION):
        raise RunLogError(
            f"{sidecar}: record schema version {doc.get('record_schema_version')!r}, this "
            f"software reads versions 3 and {RECORD_SCHEMA_VERSION}"
        )
    try:
        dtype = dtype_from_json(doc["record_dtype"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RunLogError(f"{sidecar}: no usable record dtype in the sidecar: {exc}") from exc
    try:
        header = _header_len(live)
        arr = np.load(live, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise RunLogError(f"{live}: not a readable .npy live run file: {exc}") from exc
    if arr.dtype != dtype or arr.ndim != 1:
        raise RunLogError(f"{live}: dtype or shape is not the cycle record's of its sidecar")
    n_max = arr.shape[0]
    size = live.stat().st_size
    end = header + n_max * dtype.itemsize
    if size < end + TRAILER_BYTES:
        raise RunLogError(f"{live}: truncated ({size} bytes, expected {end + TRAILER_BYTES})")
    trailer = np.fromfile(live, dtype="<u8", count=2, offset=end)
    if int(trailer[0]) != TRAILER_MAGIC:
        raise RunLogError(f"{live}: no committed-row counter (bad trailer magic)")
    count = int(trailer[1])
    if count > n_max:
        raise RunLogError(f"{live}: counter says {count} rows but only {n_max} are allocated")
    return np.array(arr[:count]), doc


def recover(live_path: str | os.PathLike, *, force: bool = False) -> Path:
    """Turn an orphan live file (its process was killed) into RUN.parquet, end reason
    "recovered"; remove the live files. Refuses a file whose writer is still alive unless
    `force`. If RUN.parquet already exists and reads back, only the live files are removed."""
    live_path = Path(live_path)
    run_id, live, sidecar = _live_paths(live_path)
    final = live.with_name(run_id + ".parquet")
    records, doc = read_live(live)
    pid = doc.get("pid")
    if not force and isinstance(pid, int) and pid != os.getpid() and _pid_alive(pid):
        raise RunLogError(f"{live}: process {pid} that writes it is still running (force=True to override)")
    if final.exists():
        try:
            read_run(final)
        except RunLogError:
            final = live.with_name(run_id + ".recovered.parquet")
        else:
            live.unlink(missing_ok=True)
            sidecar.unlink(missing_ok=True)
            return final
    doc = dict(doc)
    doc["end_reason"] = END_RECOVERED
    doc["end_time_utc"] = None
    doc["recovered_time_utc"] = _utc_now_iso()
    doc["n_cycles"] = int(records.shape[0])
    doc["summary"] = {}
    _write_parquet(final, records, _dumps(doc), doc["record_dtype"].get("diagnostics", []), gains_of(doc))
    live.unlink(missing_ok=True)
    sidecar.unlink(missing_ok=True)
    return final


def finalize_live(
    live_path: str | os.PathLike, end_reason: str, summary_extra: dict | None = None
) -> tuple[Path, dict]:
    """Finalize a handed-off live record (`RunLog.hand_off`) in this process: RUN.parquet with
    its committed rows, end reason `end_reason`, and the summary `summarize(rows)` updated with
    `summary_extra` (the caller's counters, exit code, telemetry...: what `hil run` adds); the
    live files are removed. Returns (path, summary).

    The same file as `RunLog.finalize(end_reason, summarize(rows) | summary_extra)` in the
    writer (tests/hil/test_finalizer.py compares them). RunLogError, naming the file, for a
    path that is not a live record, a file already finalized, or a Parquet file that cannot
    be written (full disk): then the live files stay, for `recover` or another try."""
    if not isinstance(end_reason, str) or not end_reason:
        raise RunLogError("end_reason must be a non-empty string")
    if summary_extra is not None and not isinstance(summary_extra, dict):
        raise RunLogError(f"summary_extra must be a dict, got {type(summary_extra).__name__}")
    live_path = Path(live_path)
    run_id, live, sidecar = _live_paths(live_path)
    final = live.with_name(run_id + ".parquet")
    if final.exists():
        raise RunLogError(f"{final} already exists: {live.name} was finalized before (never overwrite a run)")
    records, doc = read_live(live)
    summary = summarize(records)
    summary.update(summary_extra or {})
    doc = dict(doc)
    doc["end_reason"] = end_reason
    doc["end_time_utc"] = _utc_now_iso()
    doc["n_cycles"] = int(records.shape[0])
    doc["summary"] = summary
    _write_parquet(final, records, _dumps(doc), doc["record_dtype"].get("diagnostics", []), gains_of(doc))
    live.unlink(missing_ok=True)
    sidecar.unlink(missing_ok=True)
    return final, summary


def live_writer_pid(live_path: str | os.PathLike) -> int | None:
    """The pid of the process still writing this live run file, or None (it is gone: the file
    is an orphan for `recover`, or its sidecar names no process)."""
    live = Path(live_path)
    try:
        name = live.name[: -len(LIVE_SUFFIX)] if live.name.endswith(LIVE_SUFFIX) else live.name
        doc = json.loads(live.with_name(name + SIDECAR_SUFFIX).read_text())
        pid = doc.get("pid")
    except (OSError, ValueError, AttributeError):
        return None
    return pid if isinstance(pid, int) and pid != os.getpid() and _pid_alive(pid) else None


def find_orphans(directory: str | os.PathLike) -> list[Path]:
    """Live run files in a directory whose writer process is gone (candidates for recover)."""
    out = []
    for live in sorted(Path(directory).glob("*" + LIVE_SUFFIX)):
        try:
            doc = json.loads(live.with_name(live.name[: -len(LIVE_SUFFIX)] + SIDECAR_SUFFIX).read_text())
            pid = doc.get("pid")
        except (OSError, ValueError, AttributeError):
            pid = None
        if not (isinstance(pid, int) and _pid_alive(pid)):
            out.append(live)
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    # a zombie is not alive for our purpose
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


# --------------------------------------------------------------------------------------
def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if x.size else None


def _states_in_order(states: np.ndarray) -> list[int]:
    """The run states of a record in the order they were entered, each once."""
    seen: list[int] = []
    for v in states[np.r_[True, np.diff(states.astype(np.int64)) != 0]] if states.size else []:
        if int(v) not in seen:
            seen.append(int(v))
    return seen


def summarize(records: np.ndarray) -> dict:
    """The run summary: RMSE_x [mm], RMSE_J [deg], E_Gamma [N m] over the tracking cycles
    (run_state TRACK), and timing statistics over all cycles. A run that stopped before
    tracking began has no tracking figures: they are None, and `metrics_errors` says so (the
    enable and disable cycles hold no error, NaN, which once read as a diverged run)."""
    from hil.data import metrics

    n = int(records.shape[0])
    out: dict[str, Any] = {"cycles": n}
    track = records[records["run_state"] == RUN_STATE_TRACK]
    out["metrics_scope"] = "track"
    out["metrics_cycles"] = int(track.shape[0])
    if n and track.shape[0] == 0:
        reached = [RUN_STATE_NAMES.get(int(s), str(int(s))) for s in _states_in_order(records["run_state"])]
        out["metrics_errors"] = [
            "the run stopped before tracking began: no tracking figures (RMSE_x, RMSE_J, E_Gamma); "
            f"its phases: {', '.join(reached)}"
        ]
    for key, fn, field_name in (
        ("rmse_x_mm", metrics.rmse_x_mm, "e_x"),
        ("rmse_j_deg", metrics.rmse_j_deg, "e1"),
        ("e_gamma_nm", metrics.energy_nm, "tau_applied_nm"),
    ):
        try:
            out[key] = fn(track[field_name]) if track.shape[0] else None
        except metrics.MetricsError as exc:
            out[key] = None
            out.setdefault("metrics_errors", []).append(f"{key}: {exc}")
    timing: dict[str, Any] = {}
    for name in ("period_s", "lateness_s", "compute_s"):
        col = records[name][1:] if name == "period_s" else records[name]
        col = col[np.isfinite(col)]
        timing[name] = {
            "median_us": None if not col.size else _pct(col, 50) * 1e6,
            "p99_us": None if not col.size else _pct(col, 99) * 1e6,
            "max_us": None if not col.size else float(col.max()) * 1e6,
        }
    missed = int(np.count_nonzero(records["missed"]))
    timing["missed"] = missed
    timing["missed_pct"] = 100.0 * missed / n if n else 0.0
    out["timing"] = timing
    return out
