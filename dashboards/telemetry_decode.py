"""Decoding the rig's telemetry as documented in docs/telemetry.md.

Written from the documented wire format, not by importing the publisher: the dashboard is
"another tool" reading the published schema, so a drift between the doc, the publisher and
this reader shows up in the tests (the golden header bytes are pinned on both sides).
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.data.record import dtype_from_json

HEADER = struct.Struct("<4sHHIIQq")  # magic, header v, schema v, row size, rows, seq, first k
HEADER_MAGIC = b"DHTB"
HEADER_VERSION = 1
SCHEMA_NAME = "delta-hil.cycle"


class TelemetryDecodeError(ValueError):
    """A telemetry sample or schema that this reader cannot decode (message says why)."""


def keys_for(rig: str) -> dict[str, str]:
    base = f"hil/{rig}"
    return {n: f"{base}/{n}" for n in ("telemetry", "schema", "events", "status")}


# From this schema version on, a record's `diag` and `gains` fields may hold more rows than
# the law declares (a service fixes its dtype for its whole life and pads with NaN); the
# declaration names the first n. Before it, `diag` held exactly the declared diagnostics.
PADDED_SCHEMA_VERSION = 4


@dataclass
class Schema:
    version: int
    dtype: np.dtype
    text: str
    # the law's declared diagnostics, the rows of the `diag` field in order: {name, unit,
    # help, role, against} each ([] for a schema without them, as version 2's)
    diagnostics: list[dict] = field(default_factory=list)
    law: dict = field(default_factory=dict)  # the law's name, gains in force, ...
    # the law's declared gains, the entries of the `gains` field in order: {name, unit, help}
    # each ([] before schema version 4, whose rows have no `gains` field)
    gains: list[dict] = field(default_factory=list)

    @property
    def has_gains(self) -> bool:
        return "gains" in (self.dtype.names or ())

    @property
    def has_jobs(self) -> bool:
        return "job" in (self.dtype.names or ())


_DIAG_KEYS = ("name", "unit", "help", "role", "against")
_GAIN_KEYS = ("name", "unit", "help")
# a name becomes an entity path segment: one segment, no separator, nothing to escape
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]{0,63}$")


def _slots(dtype: np.dtype | None, name: str) -> int | None:
    """Rows of the field `name` (diag: its first axis; gains: its length), None if no dtype."""
    if dtype is None:
        return None
    if name not in (dtype.names or ()):
        return 0
    shape = dtype[name].shape
    return int(shape[0]) if shape else 1


def parse_diagnostics(raw: Any, rows: int | None = None, padded: bool = True) -> list[dict]:
    """A law declaration's `diagnostics` -> [{name, unit, help, role, against}]; checked
    against the `diag` field's `rows` (None: not checked). `padded`: the field may have more
    rows than declared (schema 4), else exactly as many (schema 3)."""
    if raw is None:
        raw = []
    if not isinstance(raw, list) or not all(
        isinstance(d, dict) and isinstance(d.get("name"), str) for d in raw
    ):
        raise TelemetryDecodeError("'diagnostics' is not a list of {name, unit, ...} objects")
    out = [{k: str(d.get(k, "") or "") for k in _DIAG_KEYS} for d in raw]
    _check_names("diagnostic", [d["name"] for d in out])
    if rows is not None and out and (len(out) > rows or (not padded and len(out) != rows)):
        raise TelemetryDecodeError(f"{len(out)} diagnostics declared but the 'diag' field has {rows} rows")
    return out


def parse_gains(raw: Any, slots: int | None = None) -> list[dict]:
    """A law declaration's `gains` -> [{name, unit, help}], in the declared order (the order
    of the record's `gains` field); the first `slots` of them (None: all). Accepts the
    law API's list of {name, unit, help, lo, hi, ...} and a plain list of names."""
    if raw is None:
        raw = []
    if not isinstance(raw, list) or not all(
        isinstance(g, str) or (isinstance(g, dict) and isinstance(g.get("name"), str)) for g in raw
    ):
        raise TelemetryDecodeError("'gains' is not a list of {name, unit, ...} objects")
    out = [
        {"name": g, "unit": "", "help": ""}
        if isinstance(g, str)
        else {k: str(g.get(k, "") or "") for k in _GAIN_KEYS}
        for g in raw
    ]
    _check_names("gain", [g["name"] for g in out])
    # a record holds the first `slots` of them (hil.data.record: a dtype made with fewer gains
    # slots than the law declares keeps those); the others have no values to draw
    return out if slots is None else out[:slots]


def _check_names(what: str, names: list[str]) -> None:
    bad = [n for n in names if not _NAME.match(n)]
    if bad:
        raise TelemetryDecodeError(
            f"{what} names {bad!r}: a name is a letter or '_' then letters, digits, '_', '.', '-'"
        )
    if len(set(names)) != len(names):
        raise TelemetryDecodeError(f"{what}s repeat a name: {names}")


@dataclass(frozen=True)
class LawPanels:
    """What the dashboard draws of one law: its name, diagnostics and gains, checked."""

    name: str
    diagnostics: list[dict]
    gains: list[dict]


def parse_law(law: Any, dtype: np.dtype | None = None, version: int = PADDED_SCHEMA_VERSION) -> LawPanels:
    """A law declaration (a job_start event's "law", a schema's, a record's) -> LawPanels,
    checked against the record `dtype` when given: TelemetryDecodeError if unusable."""
    if not isinstance(law, dict):
        raise TelemetryDecodeError(f"a law declaration is a JSON object, got {type(law).__name__}")
    name = law.get("name", "")
    if not isinstance(name, str):
        raise TelemetryDecodeError("the law's 'name' is not a string")
    padded = version >= PADDED_SCHEMA_VERSION
    diagnostics = parse_diagnostics(law.get("diagnostics"), _slots(dtype, "diag"), padded)
    gains = parse_gains(law.get("gains"), _slots(dtype, "gains") if padded else None)
    return LawPanels(name[:128], diagnostics, gains)


def parse_schema(text: str | bytes) -> Schema:
    """The JSON published on hil/<rig>/schema -> Schema; TelemetryDecodeError if unusable."""
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        doc = json.loads(text)
        if doc.get("name") != SCHEMA_NAME:
            raise TelemetryDecodeError(f"schema name {doc.get('name')!r}, expected {SCHEMA_NAME!r}")
        if doc.get("byteorder") != "little":
            raise TelemetryDecodeError(f"schema byte order {doc.get('byteorder')!r}, expected 'little'")
        dtype = dtype_from_json(text)
    except TelemetryDecodeError:
        raise
    except (ValueError, TypeError, KeyError, AttributeError, UnicodeDecodeError) as exc:
        raise TelemetryDecodeError(f"schema is not a delta-hil record schema: {exc}") from exc
    if dtype.itemsize != doc.get("itemsize"):
        raise TelemetryDecodeError(
            f"schema itemsize {doc.get('itemsize')} disagrees with its fields ({dtype.itemsize} bytes)"
        )
    law = doc.get("law") if isinstance(doc.get("law"), dict) else {}
    version = doc.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise TelemetryDecodeError(f"schema version {version!r} is not an integer")
    padded = version >= PADDED_SCHEMA_VERSION
    try:
        diagnostics = parse_diagnostics(doc.get("diagnostics", []), _slots(dtype, "diag"), padded)
        # a schema before version 4 has no `gains` field: its law's gains are not drawn
        gains = _schema_gains(doc, law, dtype) if "gains" in dtype.names else []
    except TelemetryDecodeError as exc:
        raise TelemetryDecodeError(f"schema: {exc}") from exc
    return Schema(version, dtype, text, diagnostics, law, gains)


def _schema_gains(doc: dict, law: dict, dtype: np.dtype) -> list[dict]:
    """The gains of the `gains` field: the schema's `gain_names` in order (schema 4), with the
    units and help of the law's declaration; the declaration alone if it has no such list."""
    declared = parse_gains(law.get("gains"), _slots(dtype, "gains"))
    if "gain_names" not in doc:
        return declared
    names = parse_gains(doc["gain_names"], _slots(dtype, "gains"))
    by_name = {g["name"]: g for g in declared}
    return [by_name.get(g["name"], g) for g in names]


def parse_header(buf: bytes | None) -> tuple[int, int, int, int, int]:
    """(schema_version, itemsize, rows, seq, first_k) of a telemetry attachment."""
    if buf is None:
        raise TelemetryDecodeError("telemetry sample without its header attachment")
    if len(buf) != HEADER.size:
        raise TelemetryDecodeError(f"telemetry header of {len(buf)} bytes, expected {HEADER.size}")
    magic, hv, sv, itemsize, rows, seq, first_k = HEADER.unpack(buf)
    if magic != HEADER_MAGIC:
        raise TelemetryDecodeError(f"telemetry header magic {magic!r}, expected {HEADER_MAGIC!r}")
    if hv != HEADER_VERSION:
        raise TelemetryDecodeError(f"telemetry header version {hv}, this reader knows {HEADER_VERSION}")
    return sv, itemsize, rows, seq, first_k


class BatchDecoder:
    """Turns (payload, attachment) pairs into record rows and counts what was lost.

    Lost batches are gaps in the sequence number; lost rows are gaps in k (the index of the
    first row). A sequence number going backwards means a new publisher (a new run).

    What came before this reader joined is lost too: a publisher numbers its batches from 0
    and its rows from cycle 0, so the first batch seen of a publisher (seq s, first row k0)
    says that s batches and k0 rows were missed at its start. They are counted in
    `missed_start_batches` / `missed_start_rows` and included in `lost_batches` / `lost_rows`
    (a dashboard started after the run once reported lost_rows 0 for 240 missing rows).
    """

    def __init__(self) -> None:
        self.schema: Schema | None = None
        self.next_seq: int | None = None
        self.next_k: int | None = None
        self.batches = 0
        self.rows = 0
        self.lost_batches = 0
        self.lost_rows = 0
        self.missed_start_batches = 0
        self.missed_start_rows = 0
        self.first_seen: tuple[int, int] | None = None  # (seq, first_k) of the first batch seen
        self.restarts = 0
        self.bad_samples = 0

    def set_schema(self, text: str | bytes) -> Schema:
        self.schema = parse_schema(text)
        return self.schema

    def decode(self, payload: bytes, attachment: bytes | None) -> np.ndarray:
        if self.schema is None:
            raise TelemetryDecodeError("no schema yet: query hil/<rig>/schema first")
        sv, itemsize, rows, seq, first_k = parse_header(attachment)
        dt = self.schema.dtype
        if sv != self.schema.version:
            raise TelemetryDecodeError(f"batch of schema version {sv}, the schema is {self.schema.version}")
        if itemsize != dt.itemsize or len(payload) != rows * itemsize:
            raise TelemetryDecodeError(
                f"batch of {len(payload)} bytes does not hold {rows} rows of {dt.itemsize} bytes"
            )
        new_publisher = self.next_seq is None or seq < self.next_seq
        if self.next_seq is not None and seq < self.next_seq:
            self.restarts += 1  # a new publisher: its numbering starts again
            self.next_k = None
        elif self.next_seq is not None and seq > self.next_seq:
            self.lost_batches += seq - self.next_seq
        if new_publisher:
            if self.first_seen is None:
                self.first_seen = (seq, first_k)
            # batches 0..seq-1 and rows 0..first_k-1 of this publisher went by before we saw it
            self.missed_start_batches += seq
            self.missed_start_rows += max(first_k, 0)
            self.lost_batches += seq
            self.lost_rows += max(first_k, 0)
        elif self.next_k is not None and first_k > self.next_k:
            self.lost_rows += first_k - self.next_k
        self.next_seq = seq + 1
        self.next_k = first_k + rows
        self.batches += 1
        self.rows += rows
        return np.frombuffer(payload, dtype=dt)
