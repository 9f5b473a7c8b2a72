"""What the telemetry puts on the wire (docs/telemetry.md): key names, the 32-byte batch
header, the encodings, and the JSON text of events, status and error replies.

Pure: no zenoh, no shared memory. Other tools decode what this module describes
(`dashboards/telemetry_decode.py` is an independent reader of the same page; the tests pin
both against the documented golden bytes).
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

from hil.data.record import RECORD_SCHEMA_VERSION
from hil.telemetry.zenoh_config import validate_rig_name

__all__ = [
    "ENCODING_EVENTS",
    "ENCODING_TELEMETRY",
    "HEADER",
    "HEADER_MAGIC",
    "HEADER_VERSION",
    "MAX_BATCH_FACTOR",
    "json_text",
    "keys_for",
    "pack_header",
    "short_error",
    "unpack_header",
]

# Attachment of every `telemetry` sample, little-endian, 32 bytes:
# magic b"DHTB", header version u16, record schema version u16, row size u32, rows u32,
# batch sequence number u64 (0, 1, 2, ... per publisher), k of the first row i64.
HEADER = struct.Struct("<4sHHIIQq")
HEADER_MAGIC = b"DHTB"
HEADER_VERSION = 1
ENCODING_TELEMETRY = f"application/octet-stream;delta-hil.cycle.v{RECORD_SCHEMA_VERSION}"
ENCODING_EVENTS = "application/json"
MAX_BATCH_FACTOR = 4  # rows per sample at most, as a multiple of batch_cycles (after a gap)


def keys_for(rig: str) -> dict[str, str]:
    """The four key expressions of a rig: telemetry, schema, events, status under hil/<rig>/."""
    validate_rig_name(rig)
    base = f"hil/{rig}"
    return {n: f"{base}/{n}" for n in ("telemetry", "schema", "events", "status")}


def pack_header(schema_version: int, itemsize: int, rows: int, seq: int, first_k: int) -> bytes:
    """The attachment of a telemetry sample of `rows` rows, the first of them cycle `first_k`."""
    return HEADER.pack(HEADER_MAGIC, HEADER_VERSION, schema_version, itemsize, rows, seq, first_k)


def unpack_header(buf: bytes) -> dict[str, int]:
    """Decode a telemetry attachment; ValueError if it is not one of ours."""
    if len(buf) != HEADER.size:
        raise ValueError(f"telemetry header: {len(buf)} bytes, expected {HEADER.size}")
    magic, hv, sv, itemsize, rows, seq, first_k = HEADER.unpack(buf)
    if magic != HEADER_MAGIC:
        raise ValueError(f"telemetry header: magic {magic!r}, expected {HEADER_MAGIC!r}")
    if hv != HEADER_VERSION:
        raise ValueError(f"telemetry header: version {hv}, this reader knows {HEADER_VERSION}")
    return {"schema_version": sv, "itemsize": itemsize, "rows": rows, "seq": seq, "first_k": first_k}


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return repr(o)


def json_text(doc: Any) -> str:
    """JSON of an event or a status reply; numpy values as plain numbers, NaN and inf as null."""
    try:
        return json.dumps(doc, default=_json_default, allow_nan=False)
    except ValueError:  # NaN or inf somewhere: not JSON
        return _json_text_lenient(doc)


def _json_text_lenient(doc: Any) -> str:
    # NaN/inf are not JSON: a status provider may still return them; send them as null
    def clean(o: Any) -> Any:
        if isinstance(o, float) and not np.isfinite(o):
            return None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, np.generic):
            return clean(o.item())
        if isinstance(o, np.ndarray):
            return clean(o.tolist())
        return o

    return json.dumps(clean(doc), default=_json_default)


def short_error(exc: BaseException) -> str:
    """One line of an exception for a log, `last_error` or an error reply (300 chars at most)."""
    text = str(exc).strip() or type(exc).__name__
    # zenoh errors end with " at /root/.cargo/...rs:447." : the source location helps no user
    cut = text.find(" at /")
    if cut > 0:
        text = text[:cut]
    return text.splitlines()[0][:300]
