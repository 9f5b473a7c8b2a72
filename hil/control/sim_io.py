"""A `RobotIO` over an in-process plant, without CAN: the loop's own test bench.

It keeps the timing of the CiA 402 synchronous pattern (the torque written in cycle k is
applied over [t_k+1, t_k+2)), walks simulated drive states one transition per cycle, and holds
the robot still (holding brakes) while any drive is not in Operation enabled, like the CAN
emulator.

Faults are scripted by the test that owns it, through these methods only: `drop(i, cycles)`,
`inject(...)`, `nan_feedback()`, `glitch(...)`, `force_statusword(i, sw)` / `release(i)`, and
`sample_late(extra_s)`; `set_cycle_hook(hook)` runs the script at the start of every cycle,
after the SYNC and the drives' sample, so a fault lands in a chosen cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from hil.control import io as hio
from hil.control.io import (
    SW_FAULT,
    SW_OPERATION_ENABLED,
    SW_QUICK_STOP_ACTIVE,
    SW_READY_TO_SWITCH_ON,
    SW_SWITCH_ON_DISABLED,
    SW_SWITCHED_ON,
)

# One transition per cycle on the way to Operation enabled (drivers.cia402.NEXT_STEP's path).
_WALK_UP = {
    SW_SWITCH_ON_DISABLED: SW_READY_TO_SWITCH_ON,
    SW_READY_TO_SWITCH_ON: SW_SWITCHED_ON,
    SW_SWITCHED_ON: SW_OPERATION_ENABLED,
    SW_QUICK_STOP_ACTIVE: SW_OPERATION_ENABLED,
}


class SimIO:
    n_drives = 3

    def __init__(self, plant: Any, period_s: float) -> None:
        self.plant = plant
        self.period_s = period_s
        self._tau_next = np.zeros(3)  # received in cycle k, applied from SYNC k+1
        self._tau_now = np.zeros(3)
        self._q = np.zeros(3)
        self._qd = np.zeros(3)
        self._sw = np.full(3, SW_SWITCH_ON_DISABLED, dtype=np.uint16)
        self._forced = [False] * 3  # a scripted state: the drive does not walk
        self._target = hio.TARGET_DISABLED
        self._first = True
        self._drop = np.zeros(3, dtype=np.int64)  # cycles of feedback still to drop
        self._events: list[hio.IoEvent] = []
        self._nan_cycles = 0
        self._glitch = np.zeros(3)
        self._hook: Callable[[int], None] | None = None
        self.cycle = -1
        self.missing = 0

    # ----------------------------------------------------------- faults for tests
    def set_cycle_hook(self, hook: Callable[[int], None] | None) -> None:
        """Call hook(cycle) at the end of every `begin_cycle` (after the SYNC and the drives'
        sample of that cycle, before the loop reads it); None removes it."""
        self._hook = hook

    def drop(self, drive: int, cycles: int) -> None:
        """The next `cycles` samples of one drive do not arrive."""
        self._drop[drive] = cycles

    def inject(self, reason: int, text: str, node: int | None = None, fault_drive: int | None = None) -> None:
        """An event for the loop (a `safety.Reason` bit and a text); `fault_drive`: that drive
        also goes to Fault, having cut its torque."""
        self._events.append(hio.IoEvent(int(reason), text, node))
        if fault_drive is not None:
            self._sw[fault_drive] = SW_FAULT

    def nan_feedback(self, cycles: int = 1) -> None:
        """The next `cycles` samples of drive 0 are NaN."""
        self._nan_cycles = cycles

    def glitch(self, drive: int, delta_rad: float) -> None:
        """The next sample of one drive is off by delta_rad (an encoder spike)."""
        self._glitch[drive] = delta_rad

    def force_statusword(self, drive: int, statusword: int) -> None:
        """One drive reports `statusword` from the next read on and stays there, whatever the
        loop requests: a drive that never becomes ready, or one that drops out of Operation
        enabled without an EMCY. Torque is applied only while it reports Operation enabled."""
        self._sw[drive] = statusword
        self._forced[drive] = True

    def release(self, drive: int) -> None:
        """Undo `force_statusword`: the drive walks toward the requested state again."""
        self._forced[drive] = False

    def sample_late(self, extra_s: float) -> None:
        """From the cycle hook: this cycle's sample is taken extra_s later, the plant moving
        that long under the torque in force first (what the drives report to a master that
        sends its SYNC late: the robot kept moving meanwhile)."""
        self.plant.advance(self._tau_now, extra_s)
        self.plant.measure(self._q, self._qd)

    # ----------------------------------------------------------- RobotIO
    def begin_cycle(self) -> None:
        self.cycle += 1
        enabled = bool(np.all(self._sw == SW_OPERATION_ENABLED))
        if not self._first and enabled:
            self.plant.advance(self._tau_now, self.period_s)
        self._first = False
        self._tau_now[:] = self._tau_next  # the RPDO of the last cycle, latched at SYNC
        self.plant.measure(self._q, self._qd)
        if self._hook is not None:
            self._hook(self.cycle)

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
        fb.enabled_mask = sum(1 << i for i in range(3) if self._sw[i] == SW_OPERATION_ENABLED)
        # The drives act on the controlword of the previous cycle: one transition per cycle.
        for i in range(3):
            sw = int(self._sw[i])
            if sw == SW_FAULT or self._forced[i]:
                continue
            if self._target == hio.TARGET_ENABLED:
                self._sw[i] = _WALK_UP.get(sw, sw)
            elif self._target == hio.TARGET_QUICK_STOP or self._target == hio.TARGET_DISABLED:
                self._sw[i] = SW_SWITCH_ON_DISABLED

    def write(self, tau_nm: np.ndarray) -> None:
        self._tau_next[:] = tau_nm
        for i in range(3):
            if self._sw[i] != SW_OPERATION_ENABLED:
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
