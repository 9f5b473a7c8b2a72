"""Telemetry of the 1 kHz control process over Zenoh (the wire format is docs/telemetry.md).

Keys, under `hil/<rig>/`:
- `telemetry`: raw little-endian `CYCLE_DTYPE` rows, a batch of about 20 cycles per sample;
  the attachment is a 32-byte header (`HEADER`: magic, header version, schema version, row
  size, row count, batch sequence number, index k of the first row).
- `schema`: `hil.data.record.schema_json()`, put once at open and answered as a queryable, so a
  subscriber that starts late gets it with a `get`.
- `events`: JSON objects (state changes, faults, safety reactions).
- `status`: a queryable answered with a JSON object built by the loop's status provider.

The loop's side of the contract (hil/control/loop.py):

    pub = TelemetryPublisher.open(options, rig)
    per cycle:  pub.publish_cycle(record, k); pub.poll(status_provider)
    on change:  pub.event("state", state="track")
    at the end: pub.close()

Two ways to reach Zenoh, both without any Python callback of Zenoh:

- `relay = true` (the default): the control process does not touch Zenoh at all. A helper
  process (`python -m hil.telemetry.publisher relay ...`, started by `open`) owns the session;
  the loop copies each completed batch into a ring of slots in shared memory (/dev/shm) and
  bumps a counter, and answers status requests that the relay leaves there. A put to a live
  subscriber costs the calling thread 30-150 us and, now and then, milliseconds (measured on
  this 2-vCPU VM: the put waits for Zenoh's transmit thread when the scheduler has parked
  it); through the relay the loop pays about a microsecond per batch and no syscall.
- `relay = false`: the same Zenoh calls made in the control process itself: puts with
  congestion control DROP and queryables on ring channels emptied by `poll()` with
  `try_recv()`. This is also what the relay process runs.

Puts use congestion control DROP, so a slow, stalled or killed subscriber cannot block the
publisher; the run log on disk, not Zenoh, is the complete record. Zenoh gives no count of
the samples its queues drop: subscribers see a drop as a gap in the batch sequence number.
The publisher counts what it can see: puts that raised, ring slots the relay missed, rows
skipped.

If Zenoh cannot open (a port in use, no router in client mode, bad options) `open` logs
"telemetry off: <reason>" and returns a publisher whose methods return at once: the loop
calls it exactly as before and goes on. Reconnection is Zenoh's own: a client whose router
goes away reconnects when the router is back (1-2 s later, zenoh 1.10.2); a peer with
`connect` endpoints keeps retrying them, even if nothing was there at open.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import mmap
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil.data.record import CYCLE_DTYPE, RECORD_SCHEMA_VERSION, schema_json
from hil.telemetry.zenoh_config import ZenohConfigError, ZenohOptions, build_config_json5, validate_rig_name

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

# relay: shared-memory layout and timing
RELAY_SLOTS = 64  # batch slots: 1.3 s of telemetry at 50 batches/s
RELAY_EVENT_SLOTS = 64
RELAY_EVENT_BYTES = 4096 - 16
RELAY_REPLY_BYTES = 256 * 1024
RELAY_START_TIMEOUT_S = 20.0
RELAY_STATUS_TIMEOUT_S = 2.0
RELAY_IDLE_SLEEP_S = 0.001
RELAY_CLOSE_TIMEOUT_S = 5.0
RELAY_CHECK_EVERY = 1000  # poll() calls between liveness checks of the relay (one waitpid)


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


def _short(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    # zenoh errors end with " at /root/.cargo/...rs:447." : the source location helps no user
    cut = text.find(" at /")
    if cut > 0:
        text = text[:cut]
    return text.splitlines()[0][:300]


def _off_reason(options: ZenohOptions, exc: BaseException) -> str:
    where = ", ".join(options.connect or options.listen)
    if options.mode == "client":
        return f"no Zenoh router reachable at {where} ({_short(exc)})"
    return f"Zenoh peer could not open on {where} ({_short(exc)})"


# ======================================================================================
# The Zenoh side: used in the control process (relay = false) or in the relay process
class _ZenohLink:
    """One session, two DROP publishers, two queryables on ring channels; no callbacks."""

    def __init__(self, options: ZenohOptions, keys: dict[str, str], schema_text: str) -> None:
        import zenoh

        self.keys = keys
        self.schema_text = schema_text
        # hil.telemetry.zenoh_config: multicast scouting and gossip off, loopback endpoints
        self.session = zenoh.open(zenoh.Config.from_json5(build_config_json5(options)))
        try:
            s = self.session
            drop = zenoh.CongestionControl.DROP
            self.pub_tel = s.declare_publisher(
                keys["telemetry"],
                encoding=zenoh.Encoding(ENCODING_TELEMETRY),
                congestion_control=drop,
                priority=zenoh.Priority.DATA,
            )
            # events are rare and matter more: their own, higher priority queue, still DROP
            self.pub_ev = s.declare_publisher(
                keys["events"],
                encoding=zenoh.Encoding(ENCODING_EVENTS),
                congestion_control=drop,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )
            # ring channels: a late poller loses old queries, never blocks Zenoh's receive thread
            self.q_status = s.declare_queryable(keys["status"], zenoh.handlers.RingChannel(16))
            self.q_schema = s.declare_queryable(keys["schema"], zenoh.handlers.RingChannel(16))
            s.put(
                keys["schema"], schema_text, encoding=zenoh.Encoding(ENCODING_EVENTS), congestion_control=drop
            )
        except Exception:
            self.close()
            raise

    def serve_schema(self) -> int:
        n = 0
        q = self.q_schema.try_recv()
        while q is not None:
            try:
                q.reply(self.keys["schema"], self.schema_text, encoding=ENCODING_EVENTS)
            except Exception:
                pass  # the querier went away
            finally:
                q.drop()
            n += 1
            q = self.q_schema.try_recv()
        return n

    def reply_status(self, q: Any, text: str | None, error: str | None) -> None:
        try:
            if error is None:
                q.reply(self.keys["status"], text, encoding=ENCODING_EVENTS)
            else:
                q.reply_err(error)
        except Exception:
            pass  # the querier went away
        finally:
            q.drop()

    def links(self) -> int:
        # transports, not peers_zid/routers_zid: a client connected to this peer is neither
        try:
            return len(self.session.info.transports())
        except Exception:
            return 0

    def subscribers(self) -> bool:
        try:
            return bool(self.pub_tel.matching_status.matching)
        except Exception:
            return False

    def close(self) -> None:
        for name in ("q_status", "q_schema", "pub_tel", "pub_ev"):
            obj = getattr(self, name, None)
            setattr(self, name, None)
            if obj is not None:
                with contextlib.suppress(Exception):
                    obj.undeclare()
        s, self.session = getattr(self, "session", None), None
        if s is not None:
            with contextlib.suppress(Exception):
                s.close()


# ======================================================================================
# Shared memory between the control process (single writer of batches, events, replies)
# and the relay (single writer of requests and counters). Stores of aligned 8-byte words
# are ordered on x86-64 (TSO); a slot is invalidated before it is rewritten and checked
# again after it is read, so a reader never keeps a slot that changed under it.
C_MAGIC, C_VERSION, C_STATE, C_CLOSING = 0, 1, 2, 3
C_BATCH_W, C_BATCH_R, C_EV_W, C_EV_R = 4, 5, 6, 7
C_REQ, C_ANS, C_ANS_LEN, C_ANS_ERR = 8, 9, 10, 11
C_SENT, C_FAILED, C_LOST, C_LINKS, C_SUBS, C_BEAT = 12, 13, 14, 15, 16, 17
C_EV_SENT, C_QUERIES, C_TIMEOUTS, C_REASON_LEN, C_ROWS_SENT, C_PID = 18, 19, 20, 21, 22, 23
SHM_MAGIC = 0x594C4552_4C494844  # b"DHILRELY" little-endian
SHM_VERSION = 1
STATE_STARTING, STATE_ON, STATE_OFF = 0, 1, 2
CTRL_BYTES = 4096
REASON_OFF, REASON_BYTES = 2048, 2048
SLOT_HDR = 64  # int64 words: seq, rows, first_k


class _Shm:
    """Views on the mapped relay file."""

    def __init__(self, path: Path, itemsize: int, max_rows: int, create: bool) -> None:
        self.path = path
        self.itemsize = itemsize
        self.max_rows = max_rows
        self.slot_bytes = SLOT_HDR + max_rows * itemsize
        self.slot_bytes += (-self.slot_bytes) % 64
        ev_slot = 16 + RELAY_EVENT_BYTES
        self.off_slots = CTRL_BYTES
        self.off_events = self.off_slots + RELAY_SLOTS * self.slot_bytes
        self.off_reply = self.off_events + RELAY_EVENT_SLOTS * ev_slot
        size = self.off_reply + RELAY_REPLY_BYTES
        flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
        fd = os.open(path, flags, 0o600)
        try:
            if create:
                os.ftruncate(fd, size)
            elif os.fstat(fd).st_size != size:
                raise ValueError(f"{path}: {os.fstat(fd).st_size} bytes, expected {size}")
            self.mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        buf = self.mm
        self.ctrl = np.frombuffer(buf, dtype=np.int64, count=CTRL_BYTES // 8)
        self.reason = np.frombuffer(buf, dtype=np.uint8, count=REASON_BYTES, offset=REASON_OFF)
        void = np.dtype((np.void, itemsize))
        self.slot_hdr = [
            np.frombuffer(buf, dtype=np.int64, count=3, offset=self.off_slots + i * self.slot_bytes)
            for i in range(RELAY_SLOTS)
        ]
        self.slot_rows = [
            np.frombuffer(
                buf, dtype=void, count=max_rows, offset=self.off_slots + i * self.slot_bytes + SLOT_HDR
            )
            for i in range(RELAY_SLOTS)
        ]
        self.slot_raw = [
            np.frombuffer(
                buf,
                dtype=np.uint8,
                count=max_rows * itemsize,
                offset=self.off_slots + i * self.slot_bytes + SLOT_HDR,
            )
            for i in range(RELAY_SLOTS)
        ]
        self.ev_hdr = [
            np.frombuffer(buf, dtype=np.int64, count=2, offset=self.off_events + i * ev_slot)
            for i in range(RELAY_EVENT_SLOTS)
        ]
        self.ev_data = [
            np.frombuffer(
                buf, dtype=np.uint8, count=RELAY_EVENT_BYTES, offset=self.off_events + i * ev_slot + 16
            )
            for i in range(RELAY_EVENT_SLOTS)
        ]
        self.reply = np.frombuffer(buf, dtype=np.uint8, count=RELAY_REPLY_BYTES, offset=self.off_reply)
        if create:
            for h in self.slot_hdr:
                h[0] = -1
            for h in self.ev_hdr:
                h[0] = -1
            self.ctrl[C_VERSION] = SHM_VERSION
            self.ctrl[C_MAGIC] = SHM_MAGIC
        elif self.ctrl[C_MAGIC] != SHM_MAGIC or self.ctrl[C_VERSION] != SHM_VERSION:
            raise ValueError(f"{path}: not a telemetry relay file of version {SHM_VERSION}")

    def set_reason(self, text: str) -> None:
        raw = text.encode("utf-8")[:REASON_BYTES]
        self.reason[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        self.ctrl[C_REASON_LEN] = len(raw)

    def get_reason(self) -> str:
        n = int(self.ctrl[C_REASON_LEN])
        return self.reason[:n].tobytes().decode("utf-8", "replace")

    def close(self) -> None:
        # drop every view before the map (numpy holds exports of it)
        for name in ("ctrl", "reason", "slot_hdr", "slot_rows", "slot_raw", "ev_hdr", "ev_data", "reply"):
            setattr(self, name, None)
        with contextlib.suppress(BufferError, ValueError):
            self.mm.close()


def _shm_dir() -> str:
    return (
        "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()
    )


# ======================================================================================
class TelemetryPublisher:
    """Publishes a run's records, events and status; see the module docstring."""

    def __init__(self, rig: str, options: ZenohOptions, dtype: np.dtype = CYCLE_DTYPE) -> None:
        # use TelemetryPublisher.open(); __init__ only sets up the "off" state
        self.rig = rig
        self.options = options
        self.keys = keys_for(rig) if rig != "invalid" else {}
        self.dtype = np.dtype(dtype)
        self.enabled = False
        self.off_reason: str | None = "not opened"
        self._off = True
        self._relay = False
        self._link: _ZenohLink | None = None
        self._shm: _Shm | None = None
        self._proc: subprocess.Popen | None = None
        self._schema_text = schema_json()
        self._batch = options.batch_cycles
        self._max_rows = options.batch_cycles * MAX_BATCH_FACTOR
        isz = self.dtype.itemsize
        # preallocated, filled in place (relay = false): the rows of a regular batch (the
        # exact bytearray handed to put), a larger buffer for irregular batches, the header
        self._void = np.dtype((np.void, isz))
        self._buf = bytearray(self._batch * isz)
        self._big = bytearray(self._max_rows * isz)
        self._stage_v = np.frombuffer(self._buf, dtype=self._void)
        self._stage_big_v = np.frombuffer(self._big, dtype=self._void)
        self._att = bytearray(HEADER.size)
        self._src: np.ndarray | None = None  # raw-row view of the last record array seen
        self._src_of: np.ndarray | None = None
        self._src_t: np.ndarray | None = None
        self._has_t = "t_s" in (self.dtype.names or ())
        self._start: int | None = None  # k of the first row not yet sent
        self._last_k = -1
        self._last_t = float("nan")
        self._rec: np.ndarray | None = None
        self._events: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self._ans = 0  # relay: the last status request answered
        self._polls = 0
        self.seq = 0
        self.batches_sent = 0  # relay = false: puts done; relay: batches handed to the relay
        self.rows_sent = 0
        self.failed_puts = 0
        self.rows_skipped = 0
        self.events_sent = 0
        self.events_too_long = 0
        self.queries_answered = 0
        self.status_errors = 0
        self.last_error: str | None = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(
        cls, options: ZenohOptions | None = None, rig: str | None = None, *, dtype: np.dtype = CYCLE_DTYPE
    ) -> TelemetryPublisher:
        """Open Zenoh (here or in the relay) and declare everything; never raises for a Zenoh or
        option problem: the publisher is then off and says why."""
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
        reason = self._start_relay() if options.relay else self._start_direct()
        if reason is not None:
            self._go_off(reason)
            return self
        self.enabled = True
        self.off_reason = None
        self._off = False
        where = f"listening on {', '.join(options.listen)}" if options.listen else ""
        if options.connect:
            where += ("; " if where else "") + f"connecting to {', '.join(options.connect)}"
        how = "relay process" if options.relay else "in process"
        log.info("telemetry on (%s): %s %s, key prefix hil/%s/", how, options.mode, where, rig_name)
        if options.connect and self._n_links() == 0:
            log.warning(
                "telemetry: nothing reachable at %s yet; zenoh keeps retrying", ", ".join(options.connect)
            )
        return self

    def _start_direct(self) -> str | None:
        try:
            self._link = _ZenohLink(self.options, self.keys, self._schema_text)
        except Exception as exc:  # ZError and friends: the loop must go on without telemetry
            return _off_reason(self.options, exc)
        return None

    def _start_relay(self) -> str | None:
        fd, name = tempfile.mkstemp(prefix=f"hil-telemetry-{self.rig}-", suffix=".shm", dir=_shm_dir())
        os.close(fd)
        path = Path(name)
        path.unlink()
        try:
            self._shm = _Shm(path, self.dtype.itemsize, self._max_rows, create=True)
        except (OSError, ValueError) as exc:
            return f"cannot create the relay's shared memory {path}: {exc}"
        self._relay = True
        opts = dataclasses.asdict(self.options)
        opts.update(rig=self.rig, relay=False)
        argv = [sys.executable, "-m", "hil.telemetry.publisher", "relay", str(path), json.dumps(opts)]
        argv.append(json.dumps(self.dtype.descr))
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            self._proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env)
        except OSError as exc:
            self._close_relay()
            return f"cannot start the relay process: {exc}"
        t_end = time.monotonic() + RELAY_START_TIMEOUT_S
        ctrl = self._shm.ctrl
        while ctrl[C_STATE] == STATE_STARTING:
            if self._proc.poll() is not None:
                code = self._proc.returncode
                self._close_relay()
                return f"the relay process exited at start (code {code})"
            if time.monotonic() > t_end:
                self._close_relay()
                return f"the relay process did not open Zenoh within {RELAY_START_TIMEOUT_S:.0f} s"
            time.sleep(0.005)
        if ctrl[C_STATE] != STATE_ON:
            reason = self._shm.get_reason() or "the relay could not open Zenoh"
            self._close_relay()
            return reason
        return None

    def _n_links(self) -> int:
        if self._relay and self._shm is not None:
            return int(self._shm.ctrl[C_LINKS])
        return self._link.links() if self._link is not None else 0

    def _go_off(self, reason: str) -> None:
        self.enabled = False
        self._off = True
        self.off_reason = reason
        log.warning("telemetry off: %s", reason)

    # ------------------------------------------------------------------ hot path
    def publish_cycle(self, record: np.ndarray, k: int) -> None:
        """Row k of `record` is complete. Sends rows start..k once a batch is full.

        `record` is the run's preallocated record array (or a ring buffer, indexed k mod len).
        Between batches this is a few attribute operations; the copy and the hand-over happen
        on the call that completes a batch.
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
        seq = self.seq
        if self._relay:
            shm = self._shm
            slot = seq % RELAY_SLOTS
            hdr = shm.slot_hdr[slot]
            hdr[0] = -1  # invalid while rewritten: the relay drops a slot it catches here
            stage = shm.slot_rows[slot]
        else:
            stage = self._stage_v if rows == self._batch else self._stage_big_v
        # raw row copies (np.void of itemsize): a structured assignment costs ~20x more
        i0 = k0 % n
        i1 = i0 + rows
        if i1 <= n:
            stage[:rows] = src[i0:i1]
        else:  # wraps around a ring buffer
            m = n - i0
            stage[:m] = src[i0:]
            stage[m:rows] = src[: rows - m]
        self._last_t = float(self._src_t[(k1 - 1) % n]) if self._src_t is not None else float(k1 - 1)
        if self._relay:
            hdr[1] = rows
            hdr[2] = k0
            hdr[0] = seq
            shm.ctrl[C_BATCH_W] = seq + 1
            self.batches_sent += 1
            self.rows_sent += rows
        else:
            HEADER.pack_into(
                self._att, 0, HEADER_MAGIC, HEADER_VERSION, RECORD_SCHEMA_VERSION,
                self.dtype.itemsize, rows, seq, k0,
            )  # fmt: skip
            if rows == self._batch:
                payload: bytes | bytearray = self._buf
            else:  # a short last batch or a catch-up after skipped calls: rare, may allocate
                payload = bytes(memoryview(self._big)[: rows * self.dtype.itemsize])
            try:
                self._link.pub_tel.put(payload, attachment=self._att)
                self.batches_sent += 1
                self.rows_sent += rows
            except Exception as exc:
                self.failed_puts += 1
                self.last_error = _short(exc)
        self.seq = seq + 1
        self._start = k1

    def poll(self, status_provider: Callable[[], dict] | None = None) -> int:
        """Answer a pending `status` query (and, in process, `schema` queries); returns how
        many were answered. `status_provider` is called only when a status query waits."""
        if self._off:
            return 0
        if self._relay:
            ctrl = self._shm.ctrl
            req = int(ctrl[C_REQ])
            self._polls += 1
            if self._polls >= RELAY_CHECK_EVERY:
                self._polls = 0
                self._check_relay()
            if req == self._ans:
                return 0
            text, err = self._status_text(status_provider)
            raw = (text if err is None else err).encode("utf-8")
            if len(raw) > RELAY_REPLY_BYTES:
                err, raw = "status reply too large", b"status reply too large"
            self._shm.reply[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
            ctrl[C_ANS_LEN] = len(raw)
            ctrl[C_ANS_ERR] = 0 if err is None else 1
            ctrl[C_ANS] = req
            self._ans = req
            self.queries_answered += 1
            return 1
        link = self._link
        answered = 0
        q = link.q_status.try_recv()
        while q is not None:
            text, err = self._status_text(status_provider)
            link.reply_status(q, text, err)
            answered += 1
            q = link.q_status.try_recv()
        answered += link.serve_schema()
        self.queries_answered += answered
        return answered

    def _status_text(self, status_provider: Callable[[], dict] | None) -> tuple[str | None, str | None]:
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
            return _dumps(doc), None
        except Exception as exc:  # a broken provider must not stop the loop
            self.status_errors += 1
            self.last_error = _short(exc)
            return None, f"status provider failed: {_short(exc)}"

    def _check_relay(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is not None:
            self._go_off(
                f"the relay process exited (code {proc.returncode}); the run goes on without telemetry"
            )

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
        if self._relay:
            raw = text.encode("utf-8")
            if len(raw) > RELAY_EVENT_BYTES:
                self.events_too_long += 1
                short = {k: doc[k] for k in ("kind", "seq", "k", "t_s")}
                raw = json.dumps({**short, "error": f"event of {len(raw)} bytes truncated"}).encode()
            shm = self._shm
            i = self.events_sent
            slot = i % RELAY_EVENT_SLOTS
            hdr = shm.ev_hdr[slot]
            hdr[0] = -1
            shm.ev_data[slot][: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
            hdr[1] = len(raw)
            hdr[0] = i
            shm.ctrl[C_EV_W] = i + 1
        else:
            try:
                self._link.pub_ev.put(text)
            except Exception as exc:
                self.failed_puts += 1
                self.last_error = _short(exc)
        self.events_sent += 1

    # ------------------------------------------------------------------ info, closing
    def has_subscribers(self) -> bool:
        """Whether a subscriber matches hil/<rig>/telemetry now (not for the 1 kHz path)."""
        if self._off:
            return False
        if self._relay:
            return bool(self._shm.ctrl[C_SUBS])
        return self._link.subscribers()

    def stats(self) -> dict[str, Any]:
        out = {
            "enabled": self.enabled,
            "off_reason": self.off_reason,
            "mode": self.options.mode,
            "relay": self._relay,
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
        if self._relay and self._shm is not None:
            c = self._shm.ctrl
            out["relay_process"] = {
                "pid": int(c[C_PID]),
                "batches_put": int(c[C_SENT]),
                "rows_put": int(c[C_ROWS_SENT]),
                "failed_puts": int(c[C_FAILED]),
                "slots_lost": int(c[C_LOST]),
                "events_put": int(c[C_EV_SENT]),
                "status_queries": int(c[C_QUERIES]),
                "status_timeouts": int(c[C_TIMEOUTS]),
                "events_too_long": self.events_too_long,
            }
        return out

    def flush(self) -> None:
        """Send the rows of a partial batch now (end of a run)."""
        if self._off or self._rec is None or self._start is None:
            return
        if self._last_k >= self._start:
            self._send(self._rec, self._start, self._last_k + 1)

    def close(self) -> None:
        """Send the last partial batch, let the relay drain, close everything."""
        if not self._off:
            try:
                self.flush()
            finally:
                self._off = True
                self.enabled = False
                self.off_reason = "closed"
                if self._relay:
                    self._close_relay()
                elif self._link is not None:
                    self._link.close()
                    self._link = None
        elif self._relay and self._shm is not None:
            self._close_relay()
        self._rec = None

    def _close_relay(self) -> None:
        shm, proc = self._shm, self._proc
        if shm is not None:
            shm.ctrl[C_CLOSING] = 1
        if proc is not None:
            try:
                proc.wait(timeout=RELAY_CLOSE_TIMEOUT_S)  # it drains the rings, then exits
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            self._proc = None
        if shm is not None:
            self._shm = None
            self._src = self._src_of = self._src_t = None
            with contextlib.suppress(OSError):
                shm.path.unlink()
            shm.close()

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "on" if self.enabled else f"off: {self.off_reason}"
        return f"TelemetryPublisher(rig={self.rig!r}, {state})"


# ======================================================================================
# the relay process
def _relay_main(path: str, options_json: str, descr_json: str) -> int:
    """Own the Zenoh session; move batches and events from shared memory to Zenoh."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the control process's to handle
    stop = {"flag": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(flag=True))
    parent = os.getppid()
    doc = json.loads(options_json)
    dtype = np.dtype([tuple(d) if len(d) == 2 else (d[0], d[1], tuple(d[2])) for d in json.loads(descr_json)])
    options = ZenohOptions(**doc)
    max_rows = options.batch_cycles * MAX_BATCH_FACTOR
    shm = _Shm(Path(path), dtype.itemsize, max_rows, create=False)
    ctrl = shm.ctrl
    ctrl[C_PID] = os.getpid()
    keys = keys_for(options.rig)
    try:
        link = _ZenohLink(options, keys, schema_json())
    except Exception as exc:
        shm.set_reason(_off_reason(options, exc))
        ctrl[C_STATE] = STATE_OFF
        return 0
    ctrl[C_STATE] = STATE_ON
    att = bytearray(HEADER.size)
    isz = dtype.itemsize
    r = int(ctrl[C_BATCH_R])
    er = int(ctrl[C_EV_R])
    req_id = 0
    pending: list = []
    req_t = 0.0
    next_info = 0.0
    try:
        while True:
            closing = bool(ctrl[C_CLOSING]) or stop["flag"] or os.getppid() != parent
            busy = False
            # batches
            w = int(ctrl[C_BATCH_W])
            if w - r > RELAY_SLOTS:  # we fell behind by a whole ring: those are gone
                ctrl[C_LOST] += w - r - RELAY_SLOTS
                r = w - RELAY_SLOTS
            while r < w:
                slot = r % RELAY_SLOTS
                hdr = shm.slot_hdr[slot]
                if int(hdr[0]) == r:
                    rows, first_k = int(hdr[1]), int(hdr[2])
                    payload = shm.slot_raw[slot][: rows * isz].tobytes()
                    if int(hdr[0]) == r:  # not rewritten while we copied
                        HEADER.pack_into(
                            att, 0, HEADER_MAGIC, HEADER_VERSION, RECORD_SCHEMA_VERSION, isz, rows, r, first_k
                        )
                        try:
                            link.pub_tel.put(payload, attachment=att)
                            ctrl[C_SENT] += 1
                            ctrl[C_ROWS_SENT] += rows
                        except Exception:
                            ctrl[C_FAILED] += 1
                    else:
                        ctrl[C_LOST] += 1
                else:
                    ctrl[C_LOST] += 1
                r += 1
                busy = True
            ctrl[C_BATCH_R] = r
            # events
            ew = int(ctrl[C_EV_W])
            if ew - er > RELAY_EVENT_SLOTS:
                er = ew - RELAY_EVENT_SLOTS
            while er < ew:
                slot = er % RELAY_EVENT_SLOTS
                hdr = shm.ev_hdr[slot]
                if int(hdr[0]) == er:
                    text = shm.ev_data[slot][: int(hdr[1])].tobytes()
                    if int(hdr[0]) == er:
                        try:
                            link.pub_ev.put(text)
                            ctrl[C_EV_SENT] += 1
                        except Exception:
                            ctrl[C_FAILED] += 1
                er += 1
                busy = True
            ctrl[C_EV_R] = er
            # status: forward to the control loop, reply when it has answered
            q = link.q_status.try_recv()
            while q is not None:
                ctrl[C_QUERIES] += 1
                pending.append(q)
                if len(pending) == 1:
                    req_id += 1
                    req_t = time.monotonic()
                    ctrl[C_REQ] = req_id
                q = link.q_status.try_recv()
            if pending:
                busy = True
                if int(ctrl[C_ANS]) == req_id:
                    raw = shm.reply[: int(ctrl[C_ANS_LEN])].tobytes().decode("utf-8", "replace")
                    err = raw if ctrl[C_ANS_ERR] else None
                    for pq in pending:
                        link.reply_status(pq, None if err else raw, err)
                    pending.clear()
                elif time.monotonic() - req_t > RELAY_STATUS_TIMEOUT_S:
                    ctrl[C_TIMEOUTS] += 1
                    for pq in pending:
                        link.reply_status(
                            pq, None, f"the control loop did not answer within {RELAY_STATUS_TIMEOUT_S:g} s"
                        )
                    pending.clear()
            link.serve_schema()
            now = time.monotonic()
            if now >= next_info:
                ctrl[C_LINKS] = link.links()
                ctrl[C_SUBS] = 1 if link.subscribers() else 0
                ctrl[C_BEAT] += 1
                next_info = now + 0.1
            if closing and not busy:
                break
            if not busy:
                time.sleep(RELAY_IDLE_SLEEP_S)
    finally:
        for pq in pending:
            link.reply_status(pq, None, "telemetry closed")
        link.close()
        shm.close()
        if os.getppid() != parent:  # orphaned: nobody else will remove the file
            with contextlib.suppress(OSError):
                os.unlink(path)
    return 0


def _main(argv: list[str]) -> int:
    if len(argv) == 4 and argv[0] == "relay":
        return _relay_main(argv[1], argv[2], argv[3])
    print(
        "usage: python -m hil.telemetry.publisher relay SHM_PATH OPTIONS_JSON DTYPE_DESCR_JSON",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
