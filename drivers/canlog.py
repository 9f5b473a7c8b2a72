"""Logging every frame a master receives and sends with python-can's own loggers
(candump .log, .asc, .blf, ... by the file's extension), without a Notifier thread: the bus
is wrapped, and each frame goes to the logger where it passes."""

from __future__ import annotations

from pathlib import Path

import can

from drivers.errors import DriverError

LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".mf4", ".txt")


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
    except Exception as exc:  # python-can raises several types for a bad path or format
        raise CanLogError(f"CAN log {p}: cannot write it ({exc})") from exc


class LoggedBus(can.BusABC):
    """A bus that hands every frame received and sent to `listener`, then behaves like `bus`.

    Sent frames are logged with is_rx False and the send time; the logger's own write is
    the cost added to the cyclic path (a few microseconds per frame for .blf)."""

    def __init__(self, bus: can.BusABC, listener: can.Listener) -> None:
        self._bus = bus
        self._listener = listener
        self.channel_info = f"logged {getattr(bus, 'channel_info', '')}"
        self._is_shutdown = False

    @property
    def inner(self) -> can.BusABC:
        """The wrapped bus."""
        return self._bus

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        import time

        logged = can.Message(
            timestamp=time.time(),
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            dlc=msg.dlc,
            data=bytes(msg.data),
            is_rx=False,
            channel=msg.channel,
        )
        self._listener.on_message_received(logged)

    def _recv_internal(self, timeout: float | None):
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._listener.on_message_received(msg)
        return msg, False

    def __getattr__(self, name: str):
        return getattr(self._bus, name)

    @property
    def state(self):
        return self._bus.state

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._is_shutdown = True
        try:
            self._listener.stop()
        finally:
            self._bus.shutdown()
