"""`RobotIO` over CANopen CiA 402 drives: the adapter between the loop and drivers.cyclic.

It belongs to the rig wiring (it imports the CAN driver layer); the loop itself only knows
the `hil.control.io.RobotIO` protocol.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from drivers.cia402 import State
from drivers.cyclic import CyclicMaster
from drivers.supervision import EventKind
from hil.control import io as hio
from hil.control.safety import Reason

# Which supervision events stop the run, and how (the loop picks the stop category).
EVENT_REASONS: dict[EventKind, int] = {
    EventKind.EMCY: Reason.DRIVE_FAULT,
    EventKind.BOOTUP: Reason.DRIVE_FAULT,  # a drive rebooted under us
    EventKind.HEARTBEAT_LOST: Reason.HEARTBEAT_LOSS,
    EventKind.BUS_OFF: Reason.BUS_ERROR,
    EventKind.SEND_ERROR: Reason.BUS_ERROR,
    EventKind.RECV_ERROR: Reason.BUS_ERROR,
    EventKind.WALK_TIMEOUT: Reason.DRIVE_DISABLED,
    EventKind.DRIVE_DROPPED: Reason.DRIVE_DISABLED,
    EventKind.TORQUE_INVALID: Reason.NON_FINITE_COMMAND,
}
HB_OPERATIONAL = 0x05
_NODE_EVENTS = frozenset((EventKind.EMCY, EventKind.BOOTUP, EventKind.NMT_STATE))


# Called with the loop's cycle index k (0 first) at the start of cycle k, before its SYNC.
CycleHook = Callable[[int], None]


class CanRobotIO:
    """Three CiA 402 drives in cyclic synchronous torque, as the loop's RobotIO.

    `pump`: the emulator in this process (lockstep or realtime), called right after each SYNC (it
    handles the RPDOs of the last cycle, then the SYNC) instead of handing over to a thread;
    its TPDOs are then waiting when `read` collects. `set_pump` sets it later (after bring-up,
    which needs the emulator running on its own).
    """

    def __init__(self, master: CyclicMaster, pump: Callable[[], object] | None = None) -> None:
        self.master = master
        self.n_drives = master.n
        self._drive_ids = frozenset(master.node_ids)
        self._pump = pump

    def set_pump(self, pump: Callable[[], object] | None) -> None:
        self._pump = pump

    def begin_cycle(self) -> None:
        self.master.send_sync()
        if self._pump is not None:
            self._pump()

    def read(self, deadline_ns: int, fb: hio.Feedback) -> None:
        f = self.master.collect(deadline_ns)
        fb.q[:] = f.q_rad
        fb.qd[:] = f.qd_rad_s
        fb.fresh_mask = f.fresh_mask
        fb.statusword[:] = f.statusword
        fb.enabled_mask = f.enabled_mask

    def read_pose(self, timeout_s: float = 0.5) -> np.ndarray | None:
        """One SYNC before the run: the drives' positions (TPDO1 flows in NMT operational
        whatever the CiA 402 state), so the plan is built before the loop starts."""
        import time

        self.master.send_sync()
        f = self.master.collect(time.monotonic_ns() + int(timeout_s * 1e9))
        if not f.all_fresh:
            return None
        return f.q_rad.copy()

    def write(self, tau_nm: np.ndarray) -> None:
        self.master.send_torques(tau_nm)

    def request(self, target: str) -> None:
        if target == hio.TARGET_ENABLED:
            self.master.enable()
        elif target == hio.TARGET_QUICK_STOP:
            self.master.quick_stop()
        elif target == hio.TARGET_DISABLED:
            self.master.disable(target=State.SWITCH_ON_DISABLED)
        else:
            raise ValueError(f"unknown drive target {target!r}")

    def poll_events(self) -> list[hio.IoEvent]:
        events = self.master.supervisor.drain()
        if not events:
            return _NONE
        out = []
        drives = self._drive_ids
        for ev in events:
            reason = EVENT_REASONS.get(ev.kind, 0)
            if ev.kind is EventKind.NMT_STATE and ev.code != HB_OPERATIONAL:
                reason = Reason.DRIVE_FAULT  # a drive left NMT operational: no more PDOs
            if ev.kind in _NODE_EVENTS and ev.node_id not in drives:
                reason = 0  # another node's EMCY / boot-up (an I/O module...): reported, no stop
            out.append(hio.IoEvent(int(reason), str(ev), ev.node_id))
        return out

    def counters(self) -> dict:
        return self.master.counters.as_dict()

    def close(self) -> None:
        pass


class CycleHookedIO(CanRobotIO):
    """CanRobotIO that calls `cycle_hook(k)` at the start of each loop cycle k, before its
    SYNC goes out: where a harness acts at a given cycle (a fault applied to the bus, a process
    killed, a time stamp taken). An exception from the hook leaves the loop as one of its own
    would. A separate class, so that a run without a hook has no test for one in its cycle."""

    def __init__(
        self, master: CyclicMaster, cycle_hook: CycleHook, pump: Callable[[], object] | None = None
    ) -> None:
        super().__init__(master, pump)
        self._cycle_hook = cycle_hook
        self._k = 0

    def begin_cycle(self) -> None:
        k = self._k
        self._k = k + 1
        self._cycle_hook(k)
        super().begin_cycle()


_NONE: list = []
