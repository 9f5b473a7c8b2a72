"""Telemetry of the 1 kHz control process over Zenoh (the wire format is docs/telemetry.md).

Keys, under `hil/<rig>/`:
- `telemetry`: raw little-endian `CYCLE_DTYPE` rows, a batch of about 20 cycles per sample;
  the attachment is a 32-byte header (`HEADER`: magic, header version, schema version, row
  size, row count, batch sequence number, index k of the first row).
- `schema`: `hil.record.schema_json()`, put once at open and answered as a queryable, so a
  subscriber that starts late gets it with a `get`.
- `events`: JSON objects (state changes, faults, safety reactions).
- `status`: a queryable answered with a JSON object built by the loop's status provider.

The loop's side of the contract (hil/loop.py):

    pub = TelemetryPublisher.open(options, rig)
    per cycle:  pub.publish_cycle(record, k); pub.poll(status_provider)
    on change:  pub.event("state", state="track")
    at the end: pub.close()

No Python callback of Zenoh ever runs in this process: the queryables use Zenoh ring channels
that `poll()` empties with `try_recv()`, so no Zenoh thread takes the GIL behind the loop's
back. Puts use congestion control DROP, so a slow, stalled or killed subscriber cannot block
the loop; the run log on disk, not Zenoh, is the complete record. Zenoh gives the publisher
no count of the samples its queues drop: subscribers see a drop as a gap in the batch
sequence number. The publisher counts what it can see: puts that raised, rows skipped.

If Zenoh cannot open (a port in use, no router in client mode, bad options), `open` logs
"telemetry off: <reason>" and returns a publisher whose methods return at once: the loop
calls it exactly as before and goes on. Reconnection is Zenoh's own: a client whose router
goes away reconnects when the router is back (about 1-2 s later, checked with zenoh 1.10.2);
a peer with `connect` endpoints keeps retrying them, even if nothing was there at open.
"""

from __future__ import annotations

import contextlib
import json
import logging
import struct
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from hil.record import CYCLE_DTYPE, RECORD_SCHEMA_VERSION, schema_json
from hil.zenoh_config import ZenohConfigError, ZenohOptions, build_config_json5, validate_rig_name

__all__ = [
    "ENCODING_EVENTS",
    "ENCODING_TELEMETRY",
    "HEADER",
    "HEADER_MAGIC",
    "HEADER_VERSION",
    "TelemetryPublisher",
    "keys_for",
    "pack_header",
    "unpack_header",
]

log = logging.getLogger("hil.telemetry")

# Attachment of every `telemetry` sample, little-endian, 32 bytes:
# magic b"DHTB", header version u16, record schema version u16, row size u32, rows u32,
# batch sequence number u64 (0, 1, 2, ... per publisher), k of the first row i64.
HEADER = struct.Struct("<4sHHIIQq")
HEADER_MAGIC = b"DHTB"
HEADER_VERSION = 1
ENCODING_TELEMETRY = f"application/octet-stream;delta-hil.cycle.v{RECORD_SCHEMA_VERSION}"
ENCODING_EVENTS = "application/json"
MAX_BATCH_FACTOR = 4  # rows per sample at most, as a multiple of batch_cycles (after a gap)
EVENTS_KEPT = 64  # recent events included in the status reply


def keys_for(rig: str) -> dict[str, str]:
    """The four key expressions of a rig."""
    validate_rig_name(rig)
    base = f"hil/{rig}"
    return {n: f"{base}/{n}" for n in ("telemetry", "schema", "events", "status")}


def pack_header(schema_version: int, itemsize: int, rows: int, seq: int, first_k: int) -> bytes:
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


def _dumps(doc: Any) -> str:
    try:
        return json.dumps(doc, default=_json_default, allow_nan=False)
    except ValueError:  # NaN or inf somewhere: not JSON
        return _dumps_lenient(doc)


def _dumps_lenient(doc: Any) -> str:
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


class TelemetryPublisher:
    """Publishes a run's records, events and status; see the module docstring."""

    def __init__(self, rig: str, options: ZenohOptions, dtype: np.dtype = CYCLE_DTYPE) -> None:
        # use TelemetryPublisher.open(); __init__ only sets up the "off" state
        self.rig = rig
        self.options = options
        self.keys = keys_for(rig)
        self.dtype = np.dtype(dtype)
        self.enabled = False
        self.off_reason: str | None = "not opened"
        self._off = True
        self._session: Any = None
        self._pub_tel: Any = None
        self._pub_ev: Any = None
        self._q_status: Any = None
        self._q_schema: Any = None
        self._schema_text = schema_json()
        self._batch = options.batch_cycles
        self._max_rows = options.batch_cycles * MAX_BATCH_FACTOR
        # preallocated, filled in place: the rows of a regular batch (the exact bytearray
        # handed to put), a larger buffer for irregular batches, and the attachment
        self._buf = bytearray(self._batch * self.dtype.itemsize)
        self._stage = np.frombuffer(self._buf, dtype=self.dtype)
        self._big = bytearray(self._max_rows * self.dtype.itemsize)
        self._stage_big = np.frombuffer(self._big, dtype=self.dtype)
        self._void = np.dtype((np.void, self.dtype.itemsize))
        self._stage_v = self._stage.view(self._void)
        self._stage_big_v = self._stage_big.view(self._void)
        self._src: np.ndarray | None = None  # raw-row view of the last record array seen
        self._src_of: np.ndarray | None = None
        self._src_t: np.ndarray | None = None
        self._att = bytearray(HEADER.size)
        self._start: int | None = None  # k of the first row not yet sent
        self._last_k = -1
        self._last_t = float("nan")
        self._rec: np.ndarray | None = None
        self._has_t = "t_s" in (self.dtype.names or ())
        self._events: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self.seq = 0
        self.batches_sent = 0
        self.rows_sent = 0
        self.failed_puts = 0
        self.rows_skipped = 0
        self.events_sent = 0
        self.queries_answered = 0
        self.status_errors = 0
        self.last_error: str | None = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(
        cls, options: ZenohOptions | None = None, rig: str | None = None, *, dtype: np.dtype = CYCLE_DTYPE
    ) -> TelemetryPublisher:
        """Open the session and declare everything; never raises for a Zenoh or option problem."""
        options = options if options is not None else ZenohOptions()
        try:
            rig_name = validate_rig_name(rig if rig is not None else options.rig)
        except ZenohConfigError as exc:
            self = cls("invalid", options, dtype)
            self._go_off(str(exc))
            return self
        self = cls(rig_name, options, dtype)
        if not options.enabled:
            self._go_off("disabled in the configuration (enabled = false)")
            return self
        if self.dtype.itemsize == 0 or self.dtype.names is None:
            self._go_off(f"record dtype {self.dtype} is not a structured row type")
            return self
        try:
            self._open_session()
        except Exception as exc:  # ZError and friends: the loop must go on without telemetry
            self._close_session()
            where = ", ".join(options.connect or options.listen)
            if options.mode == "client":
                why = f"no Zenoh router reachable at {where} ({_short(exc)})"
            else:
                why = f"Zenoh peer could not open on {where} ({_short(exc)})"
            self._go_off(why)
            return self
        self.enabled = True
        self.off_reason = None
        self._off = False
        n_links = self._n_links()
        where = f"listening on {', '.join(options.listen)}" if options.listen else ""
        if options.connect:
            where += ("; " if where else "") + f"connecting to {', '.join(options.connect)}"
        log.info("telemetry on: %s %s, key prefix hil/%s/", options.mode, where, rig_name)
        if options.connect and n_links == 0:
            log.warning(
                "telemetry: nothing reachable at %s yet; zenoh keeps retrying",
                ", ".join(options.connect),
            )
        return self

    def _open_session(self) -> None:
        import zenoh

        cfg = zenoh.Config.from_json5(build_config_json5(self.options))
        self._session = zenoh.open(cfg)
        s = self._session
        drop = zenoh.CongestionControl.DROP
        self._pub_tel = s.declare_publisher(
            self.keys["telemetry"],
            encoding=zenoh.Encoding(ENCODING_TELEMETRY),
            congestion_control=drop,
            priority=zenoh.Priority.DATA,
        )
        # events are rare and matter more: their own, higher priority queue, still DROP
        self._pub_ev = s.declare_publisher(
            self.keys["events"],
            encoding=zenoh.Encoding(ENCODING_EVENTS),
            congestion_control=drop,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )
        # ring channels: if the loop is late to poll, old queries are dropped, never a
        # blocked Zenoh receive thread
        self._q_status = s.declare_queryable(self.keys["status"], zenoh.handlers.RingChannel(16))
        self._q_schema = s.declare_queryable(self.keys["schema"], zenoh.handlers.RingChannel(16))
        s.put(
            self.keys["schema"],
            self._schema_text,
            encoding=zenoh.Encoding(ENCODING_EVENTS),
            congestion_control=drop,
        )

    def _n_links(self) -> int:
        # transports, not peers_zid/routers_zid: a client connected to this peer is neither
        try:
            return len(self._session.info.transports())
        except Exception:
            return 0

    def _go_off(self, reason: str) -> None:
        self.enabled = False
        self._off = True
        self.off_reason = reason
        log.warning("telemetry off: %s", reason)

    # ------------------------------------------------------------------ hot path
    def publish_cycle(self, record: np.ndarray, k: int) -> None:
        """Row k of `record` is complete. Sends rows start..k once a batch is full.

        `record` is the run's preallocated record array (or a ring buffer, indexed k mod len).
        Between batches this is a few attribute operations; the copy and the put happen on the
        call that completes a batch.
        """
        if self._off:
            return
        self._rec = record
        self._last_k = k
        start = self._start
        if start is None or k < start:  # first call, or the loop restarted its numbering
            self._start = start = k
        if k - start + 1 >= self._batch:
            self._send(record, start, k + 1)

    def _send(self, record: np.ndarray, k0: int, k1: int) -> None:
        rows = k1 - k0
        if rows > self._max_rows:  # the loop skipped calls: send the newest rows
            self.rows_skipped += rows - self._max_rows
            k0 = k1 - self._max_rows
            rows = self._max_rows
        stage = self._stage_v if rows == self._batch else self._stage_big_v
        if record is not self._src_of:  # a new record array: check it once, view it as raw rows
            if record.dtype != self.dtype:
                self._go_off(f"record dtype {record.dtype} is not the published schema {self.dtype}")
                return
            try:
                self._src = record.view(self._void)
            except (ValueError, TypeError, AttributeError) as exc:  # e.g. a strided slice
                self._go_off(f"record array cannot be viewed as contiguous rows: {exc}")
                return
            self._src_t = record["t_s"] if self._has_t else None
            self._src_of = record
        src = self._src
        n = len(src)
        # raw row copies (np.void of itemsize): a structured assignment costs ~20x more
        i0 = k0 % n
        i1 = i0 + rows
        if i1 <= n:
            stage[:rows] = src[i0:i1]
        else:  # wraps around a ring buffer
            m = n - i0
            stage[:m] = src[i0:]
            stage[m:rows] = src[: rows - m]
        last = (k1 - 1) % n
        self._last_t = float(self._src_t[last]) if self._src_t is not None else float(k1 - 1)
        HEADER.pack_into(
            self._att, 0, HEADER_MAGIC, HEADER_VERSION, RECORD_SCHEMA_VERSION,
            self.dtype.itemsize, rows, self.seq, k0,
        )  # fmt: skip
        if rows == self._batch:
            payload: bytes | bytearray = self._buf
        else:  # a short last batch or a catch-up after skipped calls: rare, may allocate
            payload = bytes(memoryview(self._big)[: rows * self.dtype.itemsize])
        try:
            self._pub_tel.put(payload, attachment=self._att)
            self.batches_sent += 1
            self.rows_sent += rows
        except Exception as exc:
            self.failed_puts += 1
            self.last_error = _short(exc)
        self.seq += 1
        self._start = k1

    def poll(self, status_provider: Callable[[], dict] | None = None) -> int:
        """Answer pending `status` and `schema` queries; returns how many were answered.

        `status_provider` is called only when a status query is waiting.
        """
        if self._off:
            return 0
        answered = 0
        q = self._q_status.try_recv()
        while q is not None:
            self._answer_status(q, status_provider)
            answered += 1
            q = self._q_status.try_recv()
        q = self._q_schema.try_recv()
        while q is not None:
            try:
                q.reply(self.keys["schema"], self._schema_text, encoding=ENCODING_EVENTS)
            except Exception as exc:
                self.last_error = _short(exc)
            finally:
                q.drop()
            answered += 1
            q = self._q_schema.try_recv()
        self.queries_answered += answered
        return answered

    def _answer_status(self, q: Any, status_provider: Callable[[], dict] | None) -> None:
        try:
            doc: dict[str, Any] = {}
            if status_provider is not None:
                got = status_provider()
                if not isinstance(got, dict):
                    raise TypeError(f"status provider returned {type(got).__name__}, not a dict")
                doc.update(got)
            doc.setdefault("rig", self.rig)
            doc.setdefault("schema_version", RECORD_SCHEMA_VERSION)
            doc["telemetry"] = self.stats()
            doc["recent_events"] = list(self._events)
            q.reply(self.keys["status"], _dumps(doc), encoding=ENCODING_EVENTS)
        except Exception as exc:  # a broken provider must not stop the loop
            self.status_errors += 1
            self.last_error = _short(exc)
            with contextlib.suppress(Exception):
                q.reply_err(f"status provider failed: {_short(exc)}")
        finally:
            q.drop()

    def event(self, kind: str, **fields: Any) -> None:
        """Publish one event (JSON): {"kind", "seq", "k", "t_s", "wall_time", **fields}."""
        if self._off:
            return
        doc = {
            "kind": str(kind),
            "seq": self.events_sent,
            "k": self._last_k,
            "t_s": None if self._last_t != self._last_t else self._last_t,
            "wall_time": time.time(),
            **fields,
        }
        try:
            text = _dumps(doc)
        except Exception as exc:
            text = json.dumps({**{k: doc[k] for k in ("kind", "seq", "k", "t_s")}, "error": _short(exc)})
        self._events.append(json.loads(text))
        try:
            self._pub_ev.put(text)
        except Exception as exc:
            self.failed_puts += 1
            self.last_error = _short(exc)
        self.events_sent += 1

    # ------------------------------------------------------------------ info, closing
    def has_subscribers(self) -> bool:
        """Whether a subscriber matches hil/<rig>/telemetry now (not for the 1 kHz path)."""
        if self._off:
            return False
        try:
            return bool(self._pub_tel.matching_status.matching)
        except Exception:
            return False

    def stats(self) -> dict[str, Any]:
        return {
            "enabled": self.enabled,
            "off_reason": self.off_reason,
            "mode": self.options.mode,
            "batch_cycles": self._batch,
            "seq": self.seq,
            "batches_sent": self.batches_sent,
            "rows_sent": self.rows_sent,
            "failed_puts": self.failed_puts,
            "rows_skipped": self.rows_skipped,
            "events_sent": self.events_sent,
            "queries_answered": self.queries_answered,
            "status_errors": self.status_errors,
            "last_k": self._last_k,
            "links": self._n_links() if self.enabled else 0,
            "subscribers": self.has_subscribers(),
            "last_error": self.last_error,
        }

    def flush(self) -> None:
        """Send the rows of a partial batch now (end of a run)."""
        if self._off or self._rec is None or self._start is None:
            return
        if self._last_k >= self._start:
            self._send(self._rec, self._start, self._last_k + 1)

    def close(self) -> None:
        """Send the last partial batch, undeclare everything and close the session."""
        if not self._off:
            try:
                self.flush()
            finally:
                self._close_session()
                self._off = True
                self.enabled = False
                self.off_reason = "closed"
        self._rec = None

    def _close_session(self) -> None:
        for name in ("_q_status", "_q_schema", "_pub_tel", "_pub_ev"):
            obj = getattr(self, name)
            setattr(self, name, None)
            if obj is not None:
                with contextlib.suppress(Exception):
                    obj.undeclare()
        s, self._session = self._session, None
        if s is not None:
            with contextlib.suppress(Exception):
                s.close()

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "on" if self.enabled else f"off: {self.off_reason}"
        return f"TelemetryPublisher(rig={self.rig!r}, {state})"


def _short(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    # zenoh errors end with " at /root/.cargo/...rs:447." : the source location helps no user
    cut = text.find(" at /")
    if cut > 0:
        text = text[:cut]
    return text.splitlines()[0][:300]
