"""The shared-memory ring between the control process and the relay process.

One file in /dev/shm, mapped by both. The control process is the single writer of batches,
events and status replies; the relay is the single writer of status requests and of its
counters. Stores of aligned 8-byte words are ordered on x86-64 (TSO); a slot is invalidated
(its sequence word set to -1) before it is rewritten and checked again after it is read, so a
reader never keeps a slot that changed under it.

Layout: a 4 KiB control block of int64 words (`C_*` below, and the relay's "off" reason
text), then RELAY_SLOTS batch slots (a header of seq, rows, first_k and room for
`max_rows` raw rows each), then RELAY_EVENT_SLOTS event slots (seq, length, JSON text), then
one status reply buffer, then the command channel: CMD_SLOTS request slots and CMD_SLOTS
reply slots of CMD_SLOT_BYTES each (int64 seq, int64 length, then the JSON text).

The command channel (docs: the issue 21 contract, section 2). The relay is the single writer
of requests and of `C_CMD_W`; the control process the single writer of replies and of
`C_CMD_R`:
- relay: `submit_command(raw)` writes request s = C_CMD_W into slot s % CMD_SLOTS (seq word
  -1 while it writes), then C_CMD_W = s + 1; it refuses (None: "busy") while
  C_CMD_W - C_CMD_R >= CMD_SLOTS, so a request slot is never rewritten before it is answered.
- control process: `read_command(s)` for s = C_CMD_R, C_CMD_R + 1, ... (< C_CMD_W), then
  `write_command_reply(s, raw)` into reply slot s % CMD_SLOTS and C_CMD_R = s + 1.
- relay: `command_reply(s)` once C_CMD_R > s (seq word checked before and after the copy).
  A reply slot is rewritten only for s + CMD_SLOTS, which the relay submits only after
  C_CMD_R > s: it collects the replies it waits for before it submits new requests.

The control process writes a batch inline in its publish path (one batch every
`batch_cycles` cycles, so no extra call there): `slot_hdr[s][0] = -1`, the rows into
`slot_rows[s]`, `slot_hdr[s][1:3] = rows, first_k`, `slot_hdr[s][0] = seq`, then
`ctrl[C_BATCH_W] = seq + 1`; and its poll() reads `ctrl[C_REQ]` (a pending status request)
every cycle. Everything else goes through the methods of `Ring`.

Pure: numpy and the standard library only, no zenoh.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = [
    "CMD_SLOTS",
    "CMD_TEXT_BYTES",
    "RELAY_EVENT_BYTES",
    "RELAY_REPLY_BYTES",
    "RELAY_SLOTS",
    "Ring",
    "RingError",
    "shm_dir",
]

# control block: int64 word indices
C_MAGIC, C_VERSION, C_STATE, C_CLOSING = 0, 1, 2, 3
C_BATCH_W, C_BATCH_R, C_EV_W, C_EV_R = 4, 5, 6, 7
C_REQ, C_ANS, C_ANS_LEN, C_ANS_ERR = 8, 9, 10, 11
C_SENT, C_FAILED, C_LOST, C_LINKS, C_SUBS, C_BEAT = 12, 13, 14, 15, 16, 17
C_EV_SENT, C_QUERIES, C_TIMEOUTS, C_REASON_LEN, C_ROWS_SENT, C_PID = 18, 19, 20, 21, 22, 23
# the command channel: its two counters, then the relay's counters of control queries
C_CMD_W, C_CMD_R, C_CTL_ON = 24, 25, 26
C_CMD_QUERIES, C_CMD_FORWARDED, C_CMD_ANSWERED, C_CMD_BUSY, C_CMD_TIMEOUTS = 27, 28, 29, 30, 31
C_CMD_MALFORMED, C_CMD_LOST = 32, 33
SHM_MAGIC = 0x594C4552_4C494844  # b"DHILRELY" little-endian
SHM_VERSION = 2  # 2: the command channel
STATE_STARTING, STATE_ON, STATE_OFF = 0, 1, 2  # C_STATE: the relay's Zenoh session
CTRL_BYTES = 4096
REASON_OFF, REASON_BYTES = 2048, 2048
SLOT_HDR = 64  # bytes before a slot's rows; its first three int64 words: seq, rows, first_k

RELAY_SLOTS = 64  # batch slots: 1.3 s of telemetry at 50 batches/s
RELAY_EVENT_SLOTS = 64
RELAY_EVENT_BYTES = 4096 - 16
RELAY_REPLY_BYTES = 256 * 1024
CMD_SLOTS = 64  # commands waiting for the control process at most (then "busy")
CMD_SLOT_BYTES = 4096
CMD_HDR_BYTES = 16  # int64 seq, int64 length
CMD_TEXT_BYTES = CMD_SLOT_BYTES - CMD_HDR_BYTES  # the JSON text of a request or a reply


class RingError(OSError):
    """The ring file cannot be created or is not a ring of this version (message says which)."""


def shm_dir() -> str:
    """/dev/shm when it is writable (memory, not disk), else the temporary directory."""
    return (
        "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()
    )


class Ring:
    """Views on the mapped ring file; see the module docstring for the layout and who writes what."""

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
        self.off_cmd = self.off_reply + RELAY_REPLY_BYTES
        self.off_cmd_reply = self.off_cmd + CMD_SLOTS * CMD_SLOT_BYTES
        size = self.off_cmd_reply + CMD_SLOTS * CMD_SLOT_BYTES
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
        # command requests (relay writes) and replies (control process writes)
        self.cmd_hdr, self.cmd_data = self._cmd_views(buf, self.off_cmd)
        self.cmd_reply_hdr, self.cmd_reply_data = self._cmd_views(buf, self.off_cmd_reply)
        if create:
            for h in (*self.slot_hdr, *self.ev_hdr, *self.cmd_hdr, *self.cmd_reply_hdr):
                h[0] = -1
            self.ctrl[C_VERSION] = SHM_VERSION
            self.ctrl[C_MAGIC] = SHM_MAGIC
        elif self.ctrl[C_MAGIC] != SHM_MAGIC or self.ctrl[C_VERSION] != SHM_VERSION:
            raise ValueError(f"{path}: not a telemetry relay file of version {SHM_VERSION}")

    @staticmethod
    def _cmd_views(buf: mmap.mmap, offset: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        hdr = [
            np.frombuffer(buf, dtype=np.int64, count=2, offset=offset + i * CMD_SLOT_BYTES)
            for i in range(CMD_SLOTS)
        ]
        data = [
            np.frombuffer(buf, dtype=np.uint8, count=CMD_TEXT_BYTES, offset=offset + i * CMD_SLOT_BYTES + 16)
            for i in range(CMD_SLOTS)
        ]
        return hdr, data

    @classmethod
    def create_temp(cls, rig: str, itemsize: int, max_rows: int) -> Ring:
        """A new ring file with a unique name under `shm_dir()`; RingError if it cannot be made."""
        where = shm_dir()
        try:
            fd, name = tempfile.mkstemp(prefix=f"hil-telemetry-{rig}-", suffix=".shm", dir=where)
        except OSError as exc:
            raise RingError(f"cannot create the relay's shared memory in {where}: {exc}") from exc
        os.close(fd)
        path = Path(name)
        path.unlink()  # a unique name reserved; the ring creates the file exclusively (O_EXCL)
        try:
            return cls(path, itemsize, max_rows, create=True)
        except (OSError, ValueError) as exc:
            raise RingError(f"cannot create the relay's shared memory {path}: {exc}") from exc

    @classmethod
    def attach(cls, path: Path, itemsize: int, max_rows: int) -> Ring:
        """The ring the control process created (the relay's side); ValueError if not one."""
        return cls(path, itemsize, max_rows, create=False)

    # ------------------------------------------------------------------ batches (relay reads)
    def read_batch(self, seq: int) -> tuple[int, int, bytes] | None:
        """(rows, first_k, payload) of batch `seq`, or None when its slot holds another batch
        or was rewritten while it was copied (the batch is lost)."""
        slot = seq % RELAY_SLOTS
        hdr = self.slot_hdr[slot]
        if int(hdr[0]) != seq:
            return None
        rows, first_k = int(hdr[1]), int(hdr[2])
        payload = self.slot_raw[slot][: rows * self.itemsize].tobytes()
        if int(hdr[0]) != seq:  # rewritten while we copied
            return None
        return rows, first_k, payload

    # ------------------------------------------------------------------ events
    def write_event(self, seq: int, raw: bytes) -> None:
        """Event `seq` (JSON text of at most RELAY_EVENT_BYTES bytes): control process."""
        slot = seq % RELAY_EVENT_SLOTS
        hdr = self.ev_hdr[slot]
        hdr[0] = -1
        self.ev_data[slot][: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        hdr[1] = len(raw)
        hdr[0] = seq
        self.ctrl[C_EV_W] = seq + 1

    def read_event(self, seq: int) -> bytes | None:
        """The text of event `seq`, or None when it was overwritten (relay)."""
        slot = seq % RELAY_EVENT_SLOTS
        hdr = self.ev_hdr[slot]
        if int(hdr[0]) != seq:
            return None
        text = self.ev_data[slot][: int(hdr[1])].tobytes()
        if int(hdr[0]) != seq:
            return None
        return text

    # ------------------------------------------------------------------ status requests
    def request_status(self, req_id: int) -> None:
        """Ask the control loop for a status reply (relay); it answers in its poll()."""
        self.ctrl[C_REQ] = req_id

    def write_reply(self, req_id: int, raw: bytes, is_error: bool) -> None:
        """Answer request `req_id` with JSON text or an error message (control process)."""
        self.reply[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        self.ctrl[C_ANS_LEN] = len(raw)
        self.ctrl[C_ANS_ERR] = 1 if is_error else 0
        self.ctrl[C_ANS] = req_id

    def reply_to(self, req_id: int) -> tuple[str | None, str | None] | None:
        """(text, error) of the answer to `req_id`, None while it is not there (relay)."""
        if int(self.ctrl[C_ANS]) != req_id:
            return None
        raw = self.reply[: int(self.ctrl[C_ANS_LEN])].tobytes().decode("utf-8", "replace")
        err = raw if self.ctrl[C_ANS_ERR] else None
        return (None if err else raw), err

    # ------------------------------------------------------------------ commands
    def submit_command(self, raw: bytes) -> int | None:
        """Queue one command's JSON text (relay); its seq, or None when CMD_SLOTS commands wait
        unanswered ("busy"). ValueError for a text longer than CMD_TEXT_BYTES."""
        if len(raw) > CMD_TEXT_BYTES:
            raise ValueError(f"command of {len(raw)} bytes: at most {CMD_TEXT_BYTES}")
        ctrl = self.ctrl
        seq = int(ctrl[C_CMD_W])
        if seq - int(ctrl[C_CMD_R]) >= CMD_SLOTS:
            return None
        _write_slot(self.cmd_hdr[seq % CMD_SLOTS], self.cmd_data[seq % CMD_SLOTS], seq, raw)
        ctrl[C_CMD_W] = seq + 1
        return seq

    def read_command(self, seq: int) -> bytes | None:
        """The text of request `seq` (control process), None when its slot holds another one
        or changed while it was copied (a torn read)."""
        return _read_slot(self.cmd_hdr[seq % CMD_SLOTS], self.cmd_data[seq % CMD_SLOTS], seq)

    def write_command_reply(self, seq: int, raw: bytes) -> None:
        """Answer request `seq` (control process): its reply slot, then C_CMD_R past it."""
        if len(raw) > CMD_TEXT_BYTES:
            raise ValueError(f"reply of {len(raw)} bytes: at most {CMD_TEXT_BYTES}")
        slot = seq % CMD_SLOTS
        _write_slot(self.cmd_reply_hdr[slot], self.cmd_reply_data[slot], seq, raw)
        if seq + 1 > self.ctrl[C_CMD_R]:
            self.ctrl[C_CMD_R] = seq + 1

    def command_reply(self, seq: int) -> bytes | None:
        """The reply to request `seq` (relay) once the control process has answered it (C_CMD_R
        > seq), None before; b"" when it answered past `seq` but its slot does not hold that
        reply (answered out of order, or torn: the relay reports the reply lost)."""
        if int(self.ctrl[C_CMD_R]) <= seq:
            return None
        got = _read_slot(self.cmd_reply_hdr[seq % CMD_SLOTS], self.cmd_reply_data[seq % CMD_SLOTS], seq)
        return b"" if got is None else got

    # ------------------------------------------------------------------ state, counters
    def set_reason(self, text: str) -> None:
        """Why the relay could not open Zenoh (relay, before STATE_OFF)."""
        raw = text.encode("utf-8")[:REASON_BYTES]
        self.reason[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        self.ctrl[C_REASON_LEN] = len(raw)

    def get_reason(self) -> str:
        n = int(self.ctrl[C_REASON_LEN])
        return self.reason[:n].tobytes().decode("utf-8", "replace")

    def relay_counters(self) -> dict[str, int]:
        """The relay's own counters, as `stats()["relay_process"]` reports them."""
        c = self.ctrl
        return {
            "pid": int(c[C_PID]),
            "batches_put": int(c[C_SENT]),
            "rows_put": int(c[C_ROWS_SENT]),
            "failed_puts": int(c[C_FAILED]),
            "slots_lost": int(c[C_LOST]),
            "events_put": int(c[C_EV_SENT]),
            "status_queries": int(c[C_QUERIES]),
            "status_timeouts": int(c[C_TIMEOUTS]),
            "control_on": bool(c[C_CTL_ON]),
            "control_queries": int(c[C_CMD_QUERIES]),
            "commands_forwarded": int(c[C_CMD_FORWARDED]),
            "commands_answered": int(c[C_CMD_ANSWERED]),
            "commands_busy": int(c[C_CMD_BUSY]),
            "commands_timed_out": int(c[C_CMD_TIMEOUTS]),
            "commands_malformed": int(c[C_CMD_MALFORMED]),
            "command_replies_lost": int(c[C_CMD_LOST]),
        }

    def unlink(self) -> None:
        """Remove the file (the mapping stays valid until close)."""
        with contextlib.suppress(OSError):
            self.path.unlink()

    def close(self) -> None:
        # drop every view before the map (numpy holds exports of it)
        for name in (
            "ctrl", "reason", "slot_hdr", "slot_rows", "slot_raw", "ev_hdr", "ev_data", "reply",
            "cmd_hdr", "cmd_data", "cmd_reply_hdr", "cmd_reply_data",
        ):  # fmt: skip
            setattr(self, name, None)
        with contextlib.suppress(BufferError, ValueError):
            self.mm.close()


def _write_slot(hdr: np.ndarray, data: np.ndarray, seq: int, raw: bytes) -> None:
    # invalid while rewritten: a reader that catches the slot here sees -1 or a changed seq
    hdr[0] = -1
    data[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    hdr[1] = len(raw)
    hdr[0] = seq


def _read_slot(hdr: np.ndarray, data: np.ndarray, seq: int) -> bytes | None:
    if int(hdr[0]) != seq:
        return None
    n = int(hdr[1])
    if not 0 <= n <= CMD_TEXT_BYTES:
        return None
    text = data[:n].tobytes()
    if int(hdr[0]) != seq:  # rewritten while we copied
        return None
    return text
