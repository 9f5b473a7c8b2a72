"""Unit scaling between SI joint quantities and the drive's wire units, in one place.

Wire units (CiA 402 without a factor group): position in encoder increments (0x6064),
velocity in increments per second (0x606C), torque in per mille of the rated torque
(0x6071/0x6072/0x6077, rated torque 0x6076 in mN m). The values come from the drive's object
dictionary (0x608F encoder resolution, 0x6076 rated torque) at bring-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

INT16_MIN, INT16_MAX = -32768, 32767
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


@dataclass(frozen=True)
class Scaling:
    counts_per_rev: int = field(
        default=2**20, metadata={"range": (1, 2**31 - 1), "help": "encoder increments per rev"}
    )
    rated_torque_mnm: int = field(
        default=10_000, metadata={"range": (1, 10_000_000), "help": "0x6076 rated torque [mN m]"}
    )
    position_offset_counts: int = field(
        default=0, metadata={"help": "increments reported at q = 0 (rear arm horizontal)"}
    )
    direction: int = field(default=1, metadata={"choices": (1, -1), "help": "+1 or -1"})

    def __post_init__(self) -> None:
        if self.counts_per_rev <= 0:
            raise ValueError(f"counts_per_rev must be > 0, got {self.counts_per_rev}")
        if self.rated_torque_mnm <= 0:
            raise ValueError(f"rated_torque_mnm must be > 0, got {self.rated_torque_mnm}")
        if self.direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {self.direction}")

    @property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / self.counts_per_rev

    @property
    def nm_per_permille(self) -> float:
        return self.rated_torque_mnm * 1e-6  # (mN m / 1000 per mille) -> N m

    # The hot path uses the factors below directly (a multiply, no call).
    def q_rad(self, pos_counts: int) -> float:
        return self.direction * (pos_counts - self.position_offset_counts) * self.rad_per_count

    def qd_rad_s(self, vel_counts_s: int) -> float:
        return self.direction * vel_counts_s * self.rad_per_count

    def pos_counts(self, q_rad: float) -> int:
        return round(self.direction * q_rad / self.rad_per_count) + self.position_offset_counts

    def vel_counts_s(self, qd_rad_s: float) -> int:
        return round(self.direction * qd_rad_s / self.rad_per_count)

    def torque_permille(self, tau_nm: float) -> int:
        """Rounded to the nearest per mille and clamped to INTEGER16 (0x6071's type)."""
        v = round(self.direction * tau_nm / self.nm_per_permille)
        return max(INT16_MIN, min(INT16_MAX, int(v)))

    def tau_nm(self, torque_permille: int) -> float:
        return self.direction * torque_permille * self.nm_per_permille
