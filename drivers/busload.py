"""Bus-load arithmetic for a cycle's frame layout (classic CAN, 11-bit identifiers).

Bits on the wire for a data frame with n data bytes, with the 3-bit inter-frame space:
  no stuffing: 47 + 8n; worst-case stuffing: 47 + 8n + floor((34 + 8n - 1) / 4)
(34 + 8n bits from SOF to the CRC are subject to stuffing, one stuff bit per 4 after the first).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.layouts.base import Frame, Layout

WARN_LOAD = 0.80


class BusLoadError(ValueError):
    """The configured layout cannot fit the cycle."""


def frame_bits(n_bytes: int, *, worst_case: bool = True, extended: bool = False) -> int:
    """Bits on the wire of one classic CAN data frame with the inter-frame space: an 11-bit id
    frame is 47 + 8n bits, a 29-bit id frame 67 + 8n; worst-case bit stuffing adds one bit per
    four of the stuffed span (34 + 8n bits, or 54 + 8n with a 29-bit id)."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {n_bytes}")
    fixed, stuffed = (67, 54) if extended else (47, 34)
    bits = fixed + 8 * n_bytes
    if worst_case:
        bits += (stuffed + 8 * n_bytes - 1) // 4
    return bits


@dataclass(frozen=True)
class BusLoad:
    frames: tuple[Frame, ...]
    bits_worst: int
    bits_nostuff: int
    bitrate: int
    period_s: float

    @property
    def bits_available(self) -> float:
        return self.bitrate * self.period_s

    @property
    def load_worst(self) -> float:
        return self.bits_worst / self.bits_available

    @property
    def load_nostuff(self) -> float:
        return self.bits_nostuff / self.bits_available

    def summary(self) -> str:
        lines = [
            f"{'frame':34s} {'cob-id':>6s} {'dlc':>3s} {'bits(worst)':>11s}",
        ]
        for f in self.frames:
            lines.append(f"{f.name:34s} 0x{f.cob_id:03X} {f.dlc:3d} {frame_bits(f.dlc):11d}")
        lines.append(
            f"per cycle: {self.bits_worst} bits worst case, {self.bits_nostuff} without stuffing; "
            f"{self.bits_available:.0f} bits available at {self.bitrate / 1e6:g} Mbit/s and "
            f"{self.period_s * 1e3:g} ms"
        )
        lines.append(f"load: {self.load_worst:.1%} worst case, {self.load_nostuff:.1%} without stuffing")
        return "\n".join(lines)


def cycle_load(layout: Layout, bitrate: int, period_s: float) -> BusLoad:
    """Load of the frames sent every cycle (event-driven frames are left out: they are rare)."""
    if bitrate <= 0 or period_s <= 0:
        raise ValueError(f"bitrate and period must be > 0, got {bitrate}, {period_s}")
    cyclic = tuple(f for f in layout.frames() if f.per_cycle)
    return BusLoad(
        frames=cyclic,
        bits_worst=sum(frame_bits(f.dlc) for f in cyclic),
        bits_nostuff=sum(frame_bits(f.dlc, worst_case=False) for f in cyclic),
        bitrate=bitrate,
        period_s=period_s,
    )


def check_fits(load: BusLoad, warn_at: float = WARN_LOAD) -> str | None:
    """Raise BusLoadError if the worst case does not fit; return a warning text above warn_at."""
    if load.load_worst > 1.0:
        raise BusLoadError(
            f"the cycle's frames need {load.bits_worst} bits in the worst case but only "
            f"{load.bits_available:.0f} fit in {load.period_s * 1e3:g} ms at "
            f"{load.bitrate / 1e6:g} Mbit/s ({load.load_worst:.0%}): raise the bitrate, "
            "lengthen the period, or use the shared torque RPDO layout"
        )
    if load.load_worst > warn_at:
        return (
            f"bus load {load.load_worst:.0%} in the worst case is above {warn_at:.0%}: little "
            "margin for SDO, EMCY, heartbeats and retransmissions"
        )
    return None
