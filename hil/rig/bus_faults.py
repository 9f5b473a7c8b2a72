"""Faults of the master's own CAN interface, which a python-can `virtual` bus cannot produce.

`FaultableBus(bus)` behaves exactly like `bus` until one of its faults is applied:

- `go_bus_off()`: the controller as it shows itself in bus-off: every send fails (ENOBUFS, as
  SocketCAN reports a transmit queue that never drains), nothing is received, the state is
  ERROR;
- `go_away()`: the interface goes away under the master: the bus is shut down, and every
  later call fails as that interface's own calls fail on a closed bus.

It is meant for `run_rig(wrap_bus=FaultableBus, cycle_hook=...)`: the rig hands the wrapped
bus to bring-up and the cyclic master when it builds them, and the cycle hook applies the
fault at the cycle it chooses (the fault matrix's "bus-off" and "interface gone" cases).
"""

from __future__ import annotations

import errno
import time
from typing import Any

import can

__all__ = ["FaultableBus"]


class FaultableBus(can.BusABC):
    """`bus`, with the faults above applied on request (from the loop's thread)."""

    def __init__(self, bus: can.BusABC) -> None:
        # No BusABC.__init__: this is a view of `bus`, which has its own filters and tasks.
        self._bus = bus
        self._off = False
        self._is_shutdown = False
        self.channel_info = getattr(bus, "channel_info", "")

    @property
    def inner(self) -> can.BusABC:
        """The wrapped bus: `drivers.bus.interface_name` looks through it, so the master
        decodes error frames as the real interface's (SocketCAN's, on can0/vcan0)."""
        return self._bus

    @property
    def bus_off(self) -> bool:
        """True once `go_bus_off()` was called."""
        return self._off

    def go_bus_off(self) -> None:
        self._off = True

    def go_away(self) -> None:
        self._bus.shutdown()

    # ------------------------------------------------------------------ the bus
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._off:
            raise OSError(errno.ENOBUFS, "No buffer space available (controller is bus-off)")
        self._bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._off:
            if timeout:
                time.sleep(min(timeout, 0.001))
            return None
        return self._bus.recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False

    @property
    def state(self) -> can.BusState:
        return can.BusState.ERROR if self._off else self._bus.state

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._is_shutdown = True
        self._bus.shutdown()
