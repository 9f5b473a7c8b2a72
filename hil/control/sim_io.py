"""A `RobotIO` over an in-process plant, without CAN: the loop's own test bench.

It keeps the timing of the CiA 402 synchronous pattern (the torque written in cycle k is
applied over [t_k+1, t_k+2)), walks simulated drive states one transition per cycle, and holds
the robot still (holding brakes) while any drive is not in Operation enabled, like the CAN
emulator. Faults are injected by the test that owns it: `drop(i, cycles)`, `inject(...)`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.control import io as hio

# Statuswords reported (CiA 402 codings): switch on disabled ... operation enabled, fault.
_SW_DISABLED, _SW_READY, _SW_ON, _SW_ENABLED, _SW_QUICK_STOP = 0x0250, 0x0231, 0x0233, 0x0237, 0x0217
_WALK_UP = {_SW_DISABLED: _SW_READY, _SW_READY: _SW_ON, _SW_ON: _SW_ENABLED, _SW_QUICK_STOP: _SW_ENABLED}


class SimIO:
    n_drives = 3

    def __init__(self, plant: Any, period_s: float) -> None:
        self.plant = plant
        self.period_s = period_s
        self._tau_next = np.zeros(3)  # received in cycle k, applied from SYNC k+1
        self._tau_now = np.zeros(3)
        self._q = np.zeros(3)
        self._qd = np.zeros(3)
        self._sw = np.full(3, _SW_DISABLED, dtype=np.uint16)
        self._target = hio.TARGET_DISABLED
        self._first = True
        self._drop = np.zeros(3, dtype=np.int64)  # cycles of feedback still to drop
        self._events: list[hio.IoEvent] = []
        self._nan_cycles = 0
        self._glitch = np.zeros(3)
        self.cycle = -1
        self.missing = 0

    # ----------------------------------------------------------- faults for tests
    def drop(self, drive: int, cycles: int) -> None:
        self._drop[drive] = cycles

    def inject(self, reason: int, text: str, node: int | None = None, fault_drive: int | None = None) -> None:
        self._events.append(hio.IoEvent(int(reason), text, node))
        if fault_drive is not None:
            self._sw[fault_drive] = 0x0218  # Fault: that drive has cut its torque

    def nan_feedback(self, cycles: int = 1) -> None:
        self._nan_cycles = cycles

    def glitch(self, drive: int, delta_rad: float) -> None:
        """The next sample of one drive is off by delta_rad (an encoder spike)."""
        self._glitch[drive] = delta_rad

    # ----------------------------------------------------------- RobotIO
    def begin_cycle(self) -> None:
        self.cycle += 1
        enabled = bool(np.all(self._sw == _SW_ENABLED))
        if not self._first and enabled:
            self.plant.advance(self._tau_now, self.period_s)
        self._first = False
        self._tau_now[:] = self._tau_next  # the RPDO of the last cycle, latched at SYNC
        self.plant.measure(self._q, self._qd)

    def read(self, deadline_ns: int, fb: hio.Feedback) -> None:
        mask = 0
        for i in range(3):
            if self._drop[i] > 0:
                self._drop[i] -= 1
                self.missing += 1
                continue
            fb.q[i] = self._q[i] + self._glitch[i]
            self._glitch[i] = 0.0
            fb.qd[i] = self._qd[i]
            mask |= 1 << i
        if self._nan_cycles > 0:
            self._nan_cycles -= 1
            fb.q[0] = np.nan
        fb.fresh_mask = mask
        fb.statusword[:] = self._sw
        fb.enabled_mask = sum(1 << i for i in range(3) if self._sw[i] == _SW_ENABLED)
        # The drives act on the controlword of the previous cycle: one transition per cycle.
        for i in range(3):
            sw = int(self._sw[i])
            if sw == 0x0218:
                continue
            if self._target == hio.TARGET_ENABLED:
                self._sw[i] = _WALK_UP.get(sw, sw)
            elif self._target == hio.TARGET_QUICK_STOP or self._target == hio.TARGET_DISABLED:
                self._sw[i] = _SW_DISABLED

    def write(self, tau_nm: np.ndarray) -> None:
        self._tau_next[:] = tau_nm
        for i in range(3):
            if self._sw[i] != _SW_ENABLED:
                self._tau_next[i] = 0.0

    def request(self, target: str) -> None:
        self._target = target

    def poll_events(self) -> list[hio.IoEvent]:
        if not self._events:
            return _NO_EVENTS
        ev, self._events = self._events, []
        return ev

    def counters(self) -> dict:
        return {"missing": self.missing}

    def close(self) -> None:
        pass


_NO_EVENTS: list = []
