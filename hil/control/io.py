"""The hardware interface the control loop sees (ros2_control's "hardware interface").

The loop is read -> update -> write; a `RobotIO` is what it reads from and writes to. The
CAN implementation (drives over CANopen) lives in the composition root
(`hil/commands/_wiring.py`), so that this module and the loop import no CAN library.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

# Drive-level targets the loop requests (the IO walks each drive's CiA 402 state machine).
TARGET_ENABLED = "enabled"
TARGET_DISABLED = "disabled"
TARGET_QUICK_STOP = "quick_stop"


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
        """Send the torques that the drives apply from the next cycle on."""

    def request(self, target: str) -> None:
        """Walk every drive toward TARGET_ENABLED / TARGET_DISABLED / TARGET_QUICK_STOP,
        one transition per cycle (never blocking)."""

    def poll_events(self) -> list[IoEvent]:
        """Events since the last call (EMCY, heartbeat loss, bus errors, walker timeouts)."""

    def counters(self) -> dict:
        """Frame counters (missing, late, duplicate, unexpected, malformed...)."""

    def close(self) -> None: ...
