"""Logging every frame a bus receives and sends with python-can's own writers (candump
.log, .asc, .blf, .trc, .csv, .mf4 by the file's extension), in a form other tools take.

`LoggedBus(bus, listener)` wraps a bus; what it guarantees about the file:
- **causal timestamps**: a sent frame is stamped *before* `send()` (so any reply, stamped
  by the receiving bus when it arrives, is later); a received frame keeps the bus's own
  timestamp (the kernel's receive time for socketcan and udp_multicast);
- **file order = timestamp order**: frames go, as field tuples (a cheap put on a queue),
  to one writer thread, which holds them for `reorder_s` and writes them sorted, so a frame
  received late (read from the socket after a frame we sent later) still lands in place;
- **one channel per bus**: every logged frame, sent or received, carries the same
  `channel` (`log_channel_of(bus)`), which each writer maps as python-can does;
- **a writer error never reaches the bus**: it is counted (`stats.write_errors`) and the
  frame is lost from the file, not from the control loop.
Without a log nothing of this runs: the bus is not wrapped.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from queue import Empty, SimpleQueue
from typing import Any

import can

from drivers.errors import DriverError

log = logging.getLogger(__name__)

LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".mf4", ".txt")

# A received frame can sit in the socket's buffer while the reader is preempted; this is
# how long the writer waits for such a frame before writing the ones stamped after it.
REORDER_S = 0.5

# Channels that mean something to every writer: socketcan names (can0, vcan0), adapter
# numbers (0, 1), PCAN_USBBUS1. Others (a multicast group, a virtual bus's name) become
# None: each writer's default channel (BLF/ASC/TRC 1, candump "vcan0").
_NAMED_CHANNEL = re.compile(r"^[A-Za-z_]*\d+$")


class CanLogError(DriverError):
    """A CAN log file that cannot be written."""


def open_logger(path: str | Path) -> can.Listener:
    p = Path(path)
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise CanLogError(f"CAN log {p}: unknown format {p.suffix!r}; use one of {', '.join(LOG_SUFFIXES)}")
    if not p.parent.is_dir():
        raise CanLogError(f"CAN log {p}: directory {p.parent} does not exist")
    try:
        return can.Logger(p)
    except Exception as exc:  # OSError, ValueError, NotImplementedError (.mf4 without asammdf)
        raise CanLogError(f"CAN log {p}: cannot write it ({exc})") from exc


class MultiLogger(can.Listener):
    """Several log writers fed the same frames (one run logged in several formats). Every
    writer gets every frame; the first writer error is raised after all have been fed."""

    def __init__(self, listeners: list[can.Listener]) -> None:
        self.listeners = list(listeners)

    def on_message_received(self, msg: can.Message) -> None:
        error: Exception | None = None
        for listener in self.listeners:
            try:
                listener.on_message_received(msg)
            except Exception as exc:
                error = error or exc
        if error is not None:
            raise error

    def stop(self) -> None:
        for listener in self.listeners:
            listener.stop()


def open_loggers(paths: list[str | Path]) -> can.Listener:
    """One writer per path (`open_logger`), a `MultiLogger` for more than one; the ones
    already opened are closed again when a later path cannot be written."""
    if not paths:
        raise CanLogError("no CAN log path given")
    opened: list[can.Listener] = []
    try:
        for path in paths:
            opened.append(open_logger(path))
    except BaseException:
        for listener in opened:
            listener.stop()
        raise
    return opened[0] if len(opened) == 1 else MultiLogger(opened)


def log_channel_of(bus: object) -> str | int | None:
    """The `channel` every frame of `bus` is logged with: its socketcan name or adapter
    number, else None (the writer's default channel), looking through wrappers."""
    for _ in range(8):
        channel = getattr(bus, "_inner_channel", None)  # drivers.bus.OwnFrameFilterBus
        if channel is None:
            channel = getattr(bus, "channel_id", None)  # python-can virtual (its name)
        if channel is None:
            channel = getattr(bus, "channel", None)
        if isinstance(channel, int) and not isinstance(channel, bool):
            return channel
        if isinstance(channel, str) and channel:
            return channel if _NAMED_CHANNEL.match(channel) else None
        inner = getattr(bus, "inner", None)
        if not isinstance(inner, can.BusABC):
            return None
        bus = inner
    return None


@dataclass
class LogStats:
    frames_written: int = 0
    write_errors: int = 0
    late_frames: int = 0  # arrived after a later-stamped frame was written (file order broken)


# (timestamp, is_rx, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, dlc,
#  data, is_fd, bitrate_switch, error_state_indicator)
_Entry = tuple[float, bool, int, bool, bool, bool, int, bytes, bool, bool, bool]


def _entry(msg: can.Message, timestamp: float, is_rx: bool) -> _Entry:
    return (
        timestamp,
        is_rx,
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.dlc,
        bytes(msg.data),
        msg.is_fd,
        msg.bitrate_switch,
        msg.error_state_indicator,
    )


class LoggedBus(can.BusABC):
    """A bus that logs every frame received and sent (see the module docstring), then
    behaves like `bus`. The listener is stopped (the file closed) by `shutdown()`."""

    def __init__(
        self,
        bus: can.BusABC,
        listener: can.Listener,
        *,
        channel: object = ...,
        reorder_s: float = REORDER_S,
    ) -> None:
        self._bus = bus
        self._listener = listener
        self.log_channel = log_channel_of(bus) if channel is ... else channel
        self._reorder_s = reorder_s
        self.stats = LogStats()
        self.channel_info = f"logged {getattr(bus, 'channel_info', '')}"
        self._is_shutdown = False
        self._queue: SimpleQueue[_Entry | None] = SimpleQueue()
        self._writer = threading.Thread(target=self._write_loop, name="can-log", daemon=True)
        self._writer.start()

    @property
    def inner(self) -> can.BusABC:
        """The wrapped bus."""
        return self._bus

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        stamp = time.time()  # before the frame exists on the bus: every reply is later
        self._bus.send(msg, timeout)
        self._queue.put(_entry(msg, stamp, False))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._bus.recv(timeout)
        # An own frame delivered back (receive_own_messages, is_rx False) is logged at send.
        if msg is not None and msg.is_rx:
            self._queue.put(_entry(msg, msg.timestamp, True))
        return msg, False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    @property
    def state(self) -> can.BusState:
        return self._bus.state

    # ------------------------------------------------------------------ the writer thread
    def _write_loop(self) -> None:
        heap: list[tuple[float, int, _Entry]] = []
        seq = itertools.count()
        last = float("-inf")
        done = False
        while not done:
            try:
                item = self._queue.get(timeout=self._reorder_s / 4)
                while True:
                    if item is None:
                        done = True
                    else:
                        heapq.heappush(heap, (item[0], next(seq), item))
                    item = self._queue.get_nowait()
            except Empty:
                pass
            horizon = float("inf") if done else time.time() - self._reorder_s
            while heap and heap[0][0] <= horizon:
                entry = heapq.heappop(heap)[2]
                if entry[0] < last:
                    self.stats.late_frames += 1
                last = max(last, entry[0])
                self._write(entry)

    def _write(self, e: _Entry) -> None:
        msg = can.Message(
            timestamp=e[0],
            is_rx=e[1],
            arbitration_id=e[2],
            is_extended_id=e[3],
            is_remote_frame=e[4],
            is_error_frame=e[5],
            dlc=e[6],
            data=e[7],
            is_fd=e[8],
            bitrate_switch=e[9],
            error_state_indicator=e[10],
            channel=self.log_channel,
        )
        try:
            self._listener.on_message_received(msg)
            self.stats.frames_written += 1
        except Exception:  # a writer's struct.error etc.: the file loses a frame, the bus none
            if self.stats.write_errors == 0:
                log.exception("the CAN log writer failed on %s", msg)
            self.stats.write_errors += 1

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._is_shutdown = True
        try:
            self._queue.put(None)
            self._writer.join()
            self._listener.stop()
        finally:
            self._bus.shutdown()
