"""The control process's side of the telemetry: `TelemetryPublisher` (the wire format is
docs/telemetry.md, encoded by `hil.telemetry.wire`).

Keys, under `hil/<rig>/`:
- `telemetry`: raw little-endian rows of the run's record dtype, a batch of about 20 cycles
  per sample; the attachment is a 32-byte header (`wire.HEADER`: magic, header version, schema version,
  row size, row count, batch sequence number, index k of the first row).
- `schema`: `hil.data.record.schema_json(...)` (the dtype and the law's declaration), put
  once at open and answered as a queryable, so a subscriber that starts late gets it with a
  `get`.
- `events`: JSON objects (state changes, faults, safety reactions).
- `status`: a queryable answered with a JSON object built by the loop's status provider.

The loop's side of the contract (hil/control/loop.py):

    pub = TelemetryPublisher.open(options, rig)
    per cycle:  pub.publish_cycle(record, k); pub.poll(status_provider)
    on change:  pub.event("state", state="track")
    at the end: pub.close()

The control plane (`[control] enabled`, relay mode only; hil.telemetry.control): the relay
serves `hil/<rig>/control/<op>` and leaves each command in the ring's command channel; the
loop takes them at a cycle boundary and answers each, in order:

    pub = TelemetryPublisher.open(options, rig, control=control_options)
    per cycle:  got = pub.take_command()            # None, or (seq, raw JSON), oldest first
                if got: pub.answer_command(got[0], reply_json)
    pub.control_enabled                             # the relay serves the control plane

Neither call blocks, makes a syscall, or allocates beyond the command's bytes (and the tuple
that carries them); with telemetry off, `relay = false` or control off, take_command()
returns None.

Two ways to reach Zenoh, both without any Python callback of Zenoh:

- `relay = true` (the default): the control process does not touch Zenoh at all and does not
  import it. A helper process (`python -m hil.telemetry.relay ...`, started by `open`) owns
  the session; the loop copies each completed batch into a ring of slots in shared memory
  (`hil.telemetry.shm`, in /dev/shm) and bumps a counter, and answers status requests that
  the relay leaves there. A put to a live subscriber costs the calling thread 30-150 us and,
  now and then, milliseconds (benchmarks/bench_dashboard.py on a 2-vCPU VM: the put waits
  for Zenoh's transmit thread when the scheduler has parked it); through the relay the loop
  pays about a microsecond per batch and no syscall.
- `relay = false`: the same Zenoh calls (`hil.telemetry.link`, imported only then) made in
  the control process itself: puts with congestion control DROP and queryables on ring
  channels emptied by `poll()` with `try_recv()`. This is also what the relay process runs.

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

import dataclasses
import json
import logging
import os
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.data.record import RECORD_SCHEMA_VERSION, cycle_dtype, dtype_from_json, schema_json
from hil.procs import child_popen_kwargs
from hil.telemetry.control import ControlOptions
from hil.telemetry.shm import (
    C_BATCH_W,
    C_CLOSING,
    C_CMD_R,
    C_CMD_W,
    C_CTL_ON,
    C_LINKS,
    C_REQ,
    C_STATE,
    C_SUBS,
    CMD_TEXT_BYTES,
    RELAY_EVENT_BYTES,
    RELAY_REPLY_BYTES,
    RELAY_SLOTS,
    STATE_ON,
    STATE_STARTING,
    Ring,
    RingError,
)
from hil.telemetry.wire import (
    HEADER,
    HEADER_MAGIC,
    HEADER_VERSION,
    MAX_BATCH_FACTOR,
    json_text,
    keys_for,
    short_error,
)
from hil.telemetry.zenoh_config import ZenohConfigError, ZenohOptions, validate_rig_name

if TYPE_CHECKING:
    from hil.telemetry.link import ZenohLink

__all__ = ["TelemetryPublisher"]

log = logging.getLogger("hil.telemetry")

EVENTS_KEPT = 64  # recent events included in the status reply
RELAY_START_TIMEOUT_S = 20.0
RELAY_CLOSE_TIMEOUT_S = 5.0
RELAY_CHECK_EVERY = 1000  # poll() calls between liveness checks of the relay (one waitpid)
RELAY_MODULE = "hil.telemetry.relay"  # run as `python -m` in the relay process
TORN_COMMAND_REPLY = b'{"ok":false,"cycle":null,"error":"the command slot was torn in shared memory"}'
ROOT = Path(__file__).resolve().parents[2]  # the folder that holds `hil/`, for the relay's PYTHONPATH


class TelemetryPublisher:
    """Publishes a run's records, events and status; see the module docstring."""

    def __init__(
        self,
        rig: str,
        options: ZenohOptions,
        schema: str | None = None,
        control: ControlOptions | None = None,
    ) -> None:
        # use TelemetryPublisher.open(); __init__ only sets up the "off" state
        self.rig = rig
        self.options = options
        self.control = control if control is not None else ControlOptions()
        # cycle of row 0 of the record published now: a service swaps records (one per job) and
        # the header's first_k counts on across them (hil.control.loop.ControlLoop.swap_record)
        self.cycle_base = 0
        self._ctl_on = False  # the relay serves the control plane (read once, at open)
        self._cmd_next = 0  # the next command seq to take (>= ctrl[C_CMD_R])
        self.commands_taken = 0
        self.commands_answered = 0
        self.keys = keys_for(rig) if rig != "invalid" else {}
        # The schema (hil.data.record.schema_json: the run's dtype and its law's declaration);
        # without one, a record of no law (no diagnostics).
        self._schema_text = schema if schema is not None else schema_json(cycle_dtype(0))
        self.dtype = dtype_from_json(self._schema_text)
        self.enabled = False
        self.off_reason: str | None = "not opened"
        self._off = True
        self._relay = False
        self._link: ZenohLink | None = None
        self._shm: Ring | None = None
        self._proc: subprocess.Popen | None = None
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
        cls,
        options: ZenohOptions | None = None,
        rig: str | None = None,
        *,
        schema: str | None = None,
        control: ControlOptions | None = None,
    ) -> TelemetryPublisher:
        """Open Zenoh (here or in the relay) and declare everything; never raises for a Zenoh or
        option problem: the publisher is then off and says why. `control` ([control] of the
        rig config): its Zenoh security always, its control plane when enabled (relay only)."""
        options = options if options is not None else ZenohOptions()
        try:
            rig_name = validate_rig_name(rig if rig is not None else options.rig)
        except ZenohConfigError as exc:
            self = cls("invalid", options, schema, control)
            self._go_off(str(exc))
            return self
        self = cls(rig_name, options, schema, control)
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
        if self._relay:
            self._ctl_on = bool(self._shm.ctrl[C_CTL_ON])
            self._cmd_next = int(self._shm.ctrl[C_CMD_R])
        elif self.control.enabled:
            log.warning("control plane off: it is served by the relay only (telemetry.relay = true)")
        if self._ctl_on:
            log.info("control plane on: hil/%s/control/* (auth %s)", rig_name, self.control.auth)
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
        try:  # only here does the control process import zenoh
            from hil.telemetry.link import ZenohLink, open_failure_reason
        except ImportError as exc:
            return f"cannot import zenoh in the control process: {short_error(exc)}"
        try:
            self._link = ZenohLink(self.options, self.keys, self._schema_text, self.control)
        except Exception as exc:  # ZError and friends: the loop must go on without telemetry
            return open_failure_reason(self.options, exc)
        return None

    def _start_relay(self) -> str | None:
        try:
            self._shm = Ring.create_temp(self.rig, self.dtype.itemsize, self._max_rows)
        except RingError as exc:
            return str(exc)
        self._relay = True
        opts = dataclasses.asdict(self.options)
        opts.update(rig=self.rig, relay=False)
        argv = [sys.executable, "-m", RELAY_MODULE, str(self._shm.path), json.dumps(opts)]
        argv += [self._schema_text, json.dumps(dataclasses.asdict(self.control))]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            # The relay dies with this process (hil.procs): its SIGTERM handler drains, closes
            # the session and removes the ring of an orphan.
            self._proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, **child_popen_kwargs(env)
            )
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
        if self._relay:  # the batch protocol of hil.telemetry.shm, inline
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
            hdr[2] = k0 + self.cycle_base
            hdr[0] = seq
            shm.ctrl[C_BATCH_W] = seq + 1
            self.batches_sent += 1
            self.rows_sent += rows
        else:
            HEADER.pack_into(
                self._att, 0, HEADER_MAGIC, HEADER_VERSION, RECORD_SCHEMA_VERSION,
                self.dtype.itemsize, rows, seq, k0 + self.cycle_base,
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
                self.last_error = short_error(exc)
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
            self._shm.write_reply(req, raw, is_error=err is not None)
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

    # ------------------------------------------------------------------ commands
    @property
    def control_enabled(self) -> bool:
        """Whether commands can arrive: [control] enabled, telemetry on through the relay, and
        the relay serving hil/<rig>/control/*."""
        return self._ctl_on and not self._off

    def take_command(self) -> tuple[int, bytes] | None:
        """The oldest command not taken yet, (seq, its JSON text: {"op": ..., ...}), or None.
        Answer each with `answer_command(seq, ...)`, in the order taken. A command whose slot
        was torn (it cannot be while the relay keeps the protocol) is answered here with a
        refusal and skipped."""
        if not self._ctl_on or self._off:
            return None
        shm = self._shm
        while True:
            seq = self._cmd_next
            if shm.ctrl[C_CMD_W] <= seq:
                return None
            self._cmd_next = seq + 1
            raw = shm.read_command(seq)
            if raw is not None:
                self.commands_taken += 1
                return seq, raw
            shm.write_command_reply(
                seq, b'{"ok":false,"cycle":null,"error":"command slot torn in shared memory"}'
            )

    def answer_command(self, seq: int, reply_json: bytes) -> None:
        """The reply (JSON text, at most shm.CMD_TEXT_BYTES) to command `seq`, taken by
        take_command. ValueError for a seq not taken or already answered, TypeError for a
        reply that is not bytes; a reply too long is replaced by a refusal that says so."""
        if not self._ctl_on or self._off:
            return
        if not isinstance(reply_json, (bytes, bytearray)):
            raise TypeError(f"answer_command: reply_json must be bytes, not {type(reply_json).__name__}")
        shm = self._shm
        if not int(shm.ctrl[C_CMD_R]) <= seq < self._cmd_next:
            raise ValueError(
                f"answer_command: command {seq} was not taken or is answered already "
                f"(waiting: {int(shm.ctrl[C_CMD_R])}..{self._cmd_next - 1})"
            )
        if len(reply_json) > CMD_TEXT_BYTES:
            reply_json = json.dumps(
                {
                    "ok": False,
                    "cycle": None,
                    "error": f"reply of {len(reply_json)} bytes: at most {CMD_TEXT_BYTES}",
                }
            ).encode()
        shm.write_command_reply(seq, bytes(reply_json))
        self.commands_answered += 1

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
            return json_text(doc), None
        except Exception as exc:  # a broken provider must not stop the loop
            self.status_errors += 1
            self.last_error = short_error(exc)
            return None, f"status provider failed: {short_error(exc)}"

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
            text = json_text(doc)
        except Exception as exc:
            text = json.dumps({**{k: doc[k] for k in ("kind", "seq", "k", "t_s")}, "error": short_error(exc)})
        self._events.append(json.loads(text))
        if self._relay:
            raw = text.encode("utf-8")
            if len(raw) > RELAY_EVENT_BYTES:
                self.events_too_long += 1
                short = {k: doc[k] for k in ("kind", "seq", "k", "t_s")}
                raw = json.dumps({**short, "error": f"event of {len(raw)} bytes truncated"}).encode()
            self._shm.write_event(self.events_sent, raw)
        else:
            try:
                self._link.pub_ev.put(text)
            except Exception as exc:
                self.failed_puts += 1
                self.last_error = short_error(exc)
        self.events_sent += 1

    # ------------------------------------------------------------------ info, closing
    def has_subscribers(self) -> bool:
        """Whether a subscriber matches hil/<rig>/telemetry now (not for the 1 kHz path)."""
        if self._off:
            return False
        if self._relay:
            return bool(self._shm.ctrl[C_SUBS])
        return self._link.subscribers()

    @property
    def ring_path(self) -> Path | None:
        """The shared-memory file of the relay (removed at close); None in process or when off."""
        return self._shm.path if self._shm is not None else None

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
            "control_enabled": self.control_enabled,
            "commands_taken": self.commands_taken,
            "commands_answered": self.commands_answered,
        }
        if self._relay and self._shm is not None:
            out["relay_process"] = {**self._shm.relay_counters(), "events_too_long": self.events_too_long}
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
                self._ctl_on = False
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
            shm.unlink()
            shm.close()

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "on" if self.enabled else f"off: {self.off_reason}"
        return f"TelemetryPublisher(rig={self.rig!r}, {state})"
