"""The hardware interface the control loop sees (ros2_control's "hardware interface").

The loop is read -> update -> write; a `RobotIO` is what it reads from and writes to. The
CAN implementation (CiA 402 drives over CANopen) is `hil.rig.can_io.CanRobotIO`, in the rig
wiring, so that this module and the loop import no CAN library; `hil.control.sim_io.SimIO`
is the in-process one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

# Drive-level targets the loop requests (the IO walks each drive's CiA 402 state machine).
TARGET_ENABLED = "enabled"
TARGET_DISABLED = "disabled"
TARGET_QUICK_STOP = "quick_stop"

# The CiA 402 statuswords the in-process simulations report (`SimIO`, the direct loop of
# `hil.science.sim`): the state coding of `drivers.cia402.STATUSWORD_OF_STATE` with voltage
# enabled (bit 4) and remote (bit 9) set, as a powered drive under CANopen control shows them;
# a drive still in its self-test shows neither. The core imports no drivers:
# tests/hil/test_loop.py pins these words to that table.
SW_NOT_READY_TO_SWITCH_ON = 0x0000
SW_SWITCH_ON_DISABLED = 0x0250
SW_READY_TO_SWITCH_ON = 0x0231
SW_SWITCHED_ON = 0x0233
SW_OPERATION_ENABLED = 0x0237
SW_QUICK_STOP_ACTIVE = 0x0217
SW_FAULT = 0x0218


@dataclass
class Feedback:
    """Filled in place by `RobotIO.read` every cycle (allocated once)."""

    q: np.ndarray = field(default_factory=lambda: np.zeros(3))
    qd: np.ndarray = field(default_factory=lambda: np.zeros(3))
    fresh_mask: int = 0  # bit i: drive i sent a fresh sample this cycle
    statusword: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.uint16))
    enabled_mask: int = 0  # bit i: drive i is in Operation enabled


@dataclass(frozen=True)
class IoEvent:
    """Something the IO saw that the loop must know: a safety `Reason` bit set and a text."""

    reason: int
    text: str
    node: int | None = None


class RobotIO(Protocol):
    n_drives: int

    def begin_cycle(self) -> None:
        """Start the cycle (CAN: send SYNC)."""

    def read(self, deadline_ns: int, fb: Feedback) -> None:
        """Fill `fb` with what arrived for this cycle, returning at the latest at deadline_ns
        (CLOCK_MONOTONIC); a drive whose sample did not arrive keeps its last value and has
        its bit cleared in `fb.fresh_mask`."""

    def write(self, tau_nm: np.ndarray) -> None:
        """Send the torques that the drives apply from the next cycle on. Reads `tau_nm`
        only: the loop's stop law blends from the torque last sent, which is that buffer."""

    def request(self, target: str) -> None:
        """Walk every drive toward TARGET_ENABLED / TARGET_DISABLED / TARGET_QUICK_STOP,
        one transition per cycle (never blocking)."""

    def poll_events(self) -> list[IoEvent]:
        """Events since the last call (EMCY, heartbeat loss, bus errors, walker timeouts)."""

    def counters(self) -> dict:
        """Frame counters (missing, late, duplicate, unexpected, malformed...)."""

    def close(self) -> None: ...
