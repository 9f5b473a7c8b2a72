"""What bring-up found out about a drive, and what the cyclic master is built from
(`CyclicMaster.from_bring_up`): a module of its own, so that neither imports the other."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.units import Scaling


@dataclass(frozen=True)
class Identity:
    """The identity object 0x1018 of a drive."""

    vendor_id: int
    product_code: int
    revision: int
    serial: int

    def __str__(self) -> str:
        return (
            f"vendor 0x{self.vendor_id:08X}, product 0x{self.product_code:08X}, "
            f"revision 0x{self.revision:08X}, serial {self.serial}"
        )


@dataclass(frozen=True)
class DriveInfo:
    node_id: int
    device_type: int
    identity: Identity
    scaling: Scaling
    rated_torque_mnm: int
    max_torque_permille: int
    supported_modes: int | None  # 0x6502, None when the drive lacks it
    mode_display: int
    statusword: int
    nmt_state: str  # as last reported by a heartbeat ("unconfirmed" without heartbeats)
    emcy: tuple[str, ...] = ()  # EMCY seen during bring-up, decoded
    notes: tuple[str, ...] = ()  # optional objects the drive lacks, and what bring-up did instead

    @property
    def max_torque_nm(self) -> float:
        return self.max_torque_permille * self.scaling.nm_per_permille
