"""The relay process: owns the Zenoh session and moves what the control process leaves in
the shared-memory ring (batches, events, status replies) to Zenoh, and, with `[control]
enabled`, serves the control plane: each query on `hil/<rig>/control/<op>` is checked
(`hil.telemetry.control.relay_command`), forwarded into the ring's command channel, and
answered with the control process's reply; the relay answers itself when the payload is
malformed, when the queue is full ("busy") and when the control process has not answered
within COMMAND_ANSWER_TIMEOUT_S.

    python -m hil.telemetry.relay SHM_PATH OPTIONS_JSON SCHEMA_JSON [CONTROL_JSON]

Started by `TelemetryPublisher.open` when `relay = true`; SHM_PATH is the ring it created,
OPTIONS_JSON its `ZenohOptions` (as a dict, with `relay = false`), SCHEMA_JSON the record's
schema, CONTROL_JSON its `ControlOptions` (as a dict). The steps: attach to the ring, open
the link (or write why not and exit), forward until the control process sets the closing
flag, SIGTERM, or the parent goes away, then answer what is pending, close, and remove the
ring if orphaned.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil.data.record import RECORD_SCHEMA_VERSION, dtype_from_json
from hil.procs import watch_parent
from hil.telemetry.control import COMMAND_ANSWER_TIMEOUT_S, ControlOptions, refusal, relay_command
from hil.telemetry.link import ZenohLink, open_failure_reason
from hil.telemetry.shm import (
    C_BATCH_R,
    C_BATCH_W,
    C_BEAT,
    C_CLOSING,
    C_CMD_ANSWERED,
    C_CMD_BUSY,
    C_CMD_FORWARDED,
    C_CMD_LOST,
    C_CMD_MALFORMED,
    C_CMD_QUERIES,
    C_CMD_TIMEOUTS,
    C_CTL_ON,
    C_EV_R,
    C_EV_SENT,
    C_EV_W,
    C_FAILED,
    C_LINKS,
    C_LOST,
    C_PID,
    C_QUERIES,
    C_ROWS_SENT,
    C_SENT,
    C_STATE,
    C_SUBS,
    C_TIMEOUTS,
    CMD_SLOTS,
    RELAY_EVENT_SLOTS,
    RELAY_SLOTS,
    STATE_OFF,
    STATE_ON,
    Ring,
)
from hil.telemetry.wire import HEADER, HEADER_MAGIC, HEADER_VERSION, MAX_BATCH_FACTOR, keys_for
from hil.telemetry.zenoh_config import ZenohOptions

__all__ = ["RELAY_STATUS_TIMEOUT_S", "Relay", "main"]

RELAY_STATUS_TIMEOUT_S = 2.0  # a status query the control loop has not answered by then gets an error
RELAY_IDLE_SLEEP_S = 0.001
INFO_PERIOD_S = 0.1  # links, subscribers and the heartbeat written to the ring this often

USAGE = "usage: python -m hil.telemetry.relay SHM_PATH OPTIONS_JSON SCHEMA_JSON [CONTROL_JSON]"


class _Stop:
    def __init__(self) -> None:
        self.flag = False

    def __call__(self, *_: object) -> None:
        self.flag = True


def _install_signals() -> _Stop:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the control process's to handle
    stop = _Stop()
    signal.signal(signal.SIGTERM, stop)
    return stop


def attach(path: str, options: ZenohOptions, dtype: np.dtype) -> Ring:
    """Map the control process's ring and say who the relay is."""
    ring = Ring.attach(Path(path), dtype.itemsize, options.batch_cycles * MAX_BATCH_FACTOR)
    ring.ctrl[C_PID] = os.getpid()
    return ring


def open_link(
    ring: Ring, options: ZenohOptions, schema_text: str, control: ControlOptions | None = None
) -> ZenohLink | None:
    """The Zenoh link, with STATE_ON in the ring (and C_CTL_ON when it serves the control
    plane); None (and STATE_OFF with the reason) if it cannot open: the control process then
    runs with telemetry off."""
    try:
        link = ZenohLink(options, keys_for(options.rig), schema_text, control)
    except Exception as exc:
        ring.set_reason(open_failure_reason(options, exc))
        ring.ctrl[C_STATE] = STATE_OFF
        return None
    ring.ctrl[C_CTL_ON] = 1 if link.q_control is not None else 0
    ring.ctrl[C_STATE] = STATE_ON
    return link


class Relay:
    """The forwarding loop: ring -> Zenoh for batches and events, Zenoh -> ring -> Zenoh for
    status queries. Each step returns whether it had work, so the loop sleeps only when idle
    and, once closing, leaves only when everything written before has gone out."""

    def __init__(self, ring: Ring, link: ZenohLink, itemsize: int) -> None:
        self.ring = ring
        self.link = link
        self.ctrl = ring.ctrl
        self.itemsize = itemsize
        self.att = bytearray(HEADER.size)
        self.batch_r = int(self.ctrl[C_BATCH_R])  # next batch to forward
        self.event_r = int(self.ctrl[C_EV_R])
        self.req_id = 0  # the status request the control loop is asked to answer
        self.req_t = 0.0
        self.pending: list[Any] = []  # status queries waiting for that answer
        # commands forwarded and not answered yet: seq -> (query, time forwarded, op, id);
        # at most CMD_SLOTS (the ring refuses more), in the order of their seq
        self.commands: dict[int, tuple[Any, float, str, str | None]] = {}
        self.next_info = 0.0

    def run(self, stopping: Callable[[], bool]) -> None:
        """Forward until the ring's closing flag or `stopping()`, then drain and return."""
        ctrl = self.ctrl
        while True:
            closing = bool(ctrl[C_CLOSING]) or stopping()
            busy = self.forward_batches()
            busy = self.forward_events() or busy
            busy = self.serve_status() or busy
            busy = self.serve_control() or busy
            self.link.serve_schema()
            self.write_info()
            if closing and not busy:
                break
            if not busy:
                time.sleep(RELAY_IDLE_SLEEP_S)

    def forward_batches(self) -> bool:
        ctrl, ring, isz = self.ctrl, self.ring, self.itemsize
        w = int(ctrl[C_BATCH_W])
        r = self.batch_r
        if w - r > RELAY_SLOTS:  # we fell behind by a whole ring: those are gone
            ctrl[C_LOST] += w - r - RELAY_SLOTS
            r = w - RELAY_SLOTS
        busy = r < w
        while r < w:
            got = ring.read_batch(r)
            if got is None:
                ctrl[C_LOST] += 1
            else:
                rows, first_k, payload = got
                HEADER.pack_into(
                    self.att, 0, HEADER_MAGIC, HEADER_VERSION, RECORD_SCHEMA_VERSION, isz, rows, r, first_k
                )
                try:
                    self.link.pub_tel.put(payload, attachment=self.att)
                    ctrl[C_SENT] += 1
                    ctrl[C_ROWS_SENT] += rows
                except Exception:
                    ctrl[C_FAILED] += 1
            r += 1
        ctrl[C_BATCH_R] = r
        self.batch_r = r
        return busy

    def forward_events(self) -> bool:
        ctrl = self.ctrl
        w = int(ctrl[C_EV_W])
        r = self.event_r
        if w - r > RELAY_EVENT_SLOTS:  # overwritten before we came to them
            r = w - RELAY_EVENT_SLOTS
        busy = r < w
        while r < w:
            text = self.ring.read_event(r)
            if text is not None:
                try:
                    self.link.pub_ev.put(text)
                    ctrl[C_EV_SENT] += 1
                except Exception:
                    ctrl[C_FAILED] += 1
            r += 1
        ctrl[C_EV_R] = r
        self.event_r = r
        return busy

    def serve_status(self) -> bool:
        """Forward status queries to the control loop (one request for all that wait) and
        reply once it has answered, or with an error after RELAY_STATUS_TIMEOUT_S."""
        q = self.link.q_status.try_recv()
        while q is not None:
            self.ctrl[C_QUERIES] += 1
            self.pending.append(q)
            if len(self.pending) == 1:
                self.req_id += 1
                self.req_t = time.monotonic()
                self.ring.request_status(self.req_id)
            q = self.link.q_status.try_recv()
        if not self.pending:
            return False
        answer = self.ring.reply_to(self.req_id)
        if answer is not None:
            self._reply_all(*answer)
        elif time.monotonic() - self.req_t > RELAY_STATUS_TIMEOUT_S:
            self.ctrl[C_TIMEOUTS] += 1
            self._reply_all(None, f"the control loop did not answer within {RELAY_STATUS_TIMEOUT_S:g} s")
        return True

    def serve_control(self) -> bool:
        """Collect the control process's replies (before any new request: a reply slot is
        rewritten only for a seq submitted after its own was answered), then check and forward
        the control queries that arrived. Returns whether there was work."""
        q_control = self.link.q_control
        if q_control is None:
            return False
        ctrl, ring = self.ctrl, self.ring
        busy = False
        if self.commands:
            now = time.monotonic()
            for seq, (q, t0, op, command_id) in list(self.commands.items()):
                got = ring.command_reply(seq)
                if got is None:
                    if now - t0 <= COMMAND_ANSWER_TIMEOUT_S:
                        continue
                    ctrl[C_CMD_TIMEOUTS] += 1
                    error = (
                        f"the control process did not answer within {COMMAND_ANSWER_TIMEOUT_S:g} s "
                        "(it may still apply the command: ask status)"
                    )
                    got = refusal(op, error, command_id)
                elif got == b"":
                    ctrl[C_CMD_LOST] += 1
                    got = refusal(
                        op, "the control process's reply was lost (answered out of order)", command_id
                    )
                else:
                    ctrl[C_CMD_ANSWERED] += 1
                del self.commands[seq]
                self.link.reply_json(q, got)
                busy = True
        q = q_control.try_recv()
        while q is not None:
            busy = True
            ctrl[C_CMD_QUERIES] += 1
            op = str(q.key_expr).rsplit("/", 1)[-1]
            payload = q.payload.to_bytes() if q.payload is not None else b""
            command, refused, command_id = relay_command(op, payload)
            if refused is not None:
                ctrl[C_CMD_MALFORMED] += 1
                self.link.reply_json(q, refused)
            else:
                seq = ring.submit_command(command)
                if seq is None:
                    ctrl[C_CMD_BUSY] += 1
                    error = f"busy: {CMD_SLOTS} commands wait for the control process; try again"
                    self.link.reply_json(q, refusal(op, error, command_id))
                else:
                    ctrl[C_CMD_FORWARDED] += 1
                    self.commands[seq] = (q, time.monotonic(), op, command_id)
            q = q_control.try_recv()
        return busy

    def _reply_all(self, text: str | None, error: str | None) -> None:
        for q in self.pending:
            self.link.reply_status(q, text, error)
        self.pending.clear()

    def write_info(self) -> None:
        """Links, subscribers and a heartbeat into the ring, for the publisher's stats."""
        now = time.monotonic()
        if now >= self.next_info:
            self.ctrl[C_LINKS] = self.link.links()
            self.ctrl[C_SUBS] = 1 if self.link.subscribers() else 0
            self.ctrl[C_BEAT] += 1
            self.next_info = now + INFO_PERIOD_S

    def close(self) -> None:
        """Answer the queries still waiting, close the link and unmap the ring."""
        self._reply_all(None, "telemetry closed")
        for q, _t0, op, command_id in self.commands.values():
            self.link.reply_json(q, refusal(op, "the relay is closing (the service ends)", command_id))
        self.commands.clear()
        self.link.close()
        self.ring.close()


def main(argv: list[str]) -> int:
    if len(argv) not in (3, 4):
        print(USAGE, file=sys.stderr)
        return 2
    path, options_json, schema_text = argv[:3]
    stop = _install_signals()
    # Started by TelemetryPublisher (hil.procs): SIGTERM, and so the stop below, when the
    # control process dies, even if it died before this line (then getppid is already init's).
    parent = watch_parent() or os.getppid()
    options = ZenohOptions(**json.loads(options_json))
    ring = attach(path, options, dtype_from_json(schema_text))
    try:
        control = ControlOptions(**json.loads(argv[3])) if len(argv) == 4 else None
    except (ValueError, TypeError) as exc:  # checked by the control process already: a race
        ring.set_reason(f"control: {exc}")
        ring.ctrl[C_STATE] = STATE_OFF
        return 0
    link = open_link(ring, options, schema_text, control)
    if link is None:
        if os.getppid() != parent:  # orphaned meanwhile: nobody else will remove the file
            with contextlib.suppress(OSError):
                os.unlink(path)
        return 0
    relay = Relay(ring, link, ring.itemsize)
    try:
        relay.run(lambda: stop.flag or os.getppid() != parent)
    finally:
        # Stopped from outside (SIGTERM: the control process died, hil.procs) rather than
        # closed by the control process: nobody else will remove the file. (getppid alone
        # cannot tell: a dying multi-threaded parent still owns us for a moment.)
        orphaned = not ring.ctrl[C_CLOSING] or os.getppid() != parent
        relay.close()
        if orphaned:
            with contextlib.suppress(OSError):
                os.unlink(path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
