"""Pure frame builders and parsers for the cyclic path (CiA 301 SYNC/EMCY/NMT/heartbeat,
CiA 402 PDOs), with precompiled `struct.Struct`s. No I/O here: thin functions elsewhere
send what these build, so golden-byte tests can pin the wire format.

All CANopen data is little-endian (CiA 301 7.1.2).

PDO layouts (`Layout.kind`):
- "per_drive": RPDO1 per drive (0x200 + node) = target torque INTEGER16 + controlword
  UNSIGNED16, synchronous (4 bytes).
- "shared_torque": one RPDO on `SHARED_TORQUE_COB_ID` carrying the three target torques
  (6 bytes); each drive maps its own 2 bytes and dummy-maps the others. The controlword
  moves to RPDO2 (0x300 + node), event driven, sent only when it changes.
Both: TPDO1 (0x180 + node) = position actual INTEGER32 + velocity actual INTEGER32,
synchronous (8 bytes); TPDO2 (0x280 + node) = statusword UNSIGNED16, on change + event timer.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Final, Literal

from drivers import objects as obj

SYNC_COUNTER: Final = struct.Struct("<B")
POS_VEL: Final = struct.Struct("<ii")  # 0x6064, 0x606C
TORQUE_CONTROLWORD: Final = struct.Struct("<hH")  # 0x6071, 0x6040
TORQUES3: Final = struct.Struct("<hhh")  # shared: 0x6071 of drive slot 0, 1, 2
UINT16: Final = struct.Struct("<H")  # statusword, controlword
EMCY: Final = struct.Struct("<HB5s")  # error code, error register, manufacturer field
NMT: Final = struct.Struct("<BB")  # command specifier, node id (0 = all)

SYNC_COUNTER_MIN, SYNC_COUNTER_MAX = 2, 240  # valid 0x1019 values (CiA 301 7.5.2.22)


class FrameError(ValueError):
    """A frame that cannot be parsed: wrong length, wrong id."""


# --- SYNC ---
def build_sync(counter: int | None) -> bytes:
    """SYNC payload: empty, or the 1-byte counter 1..overflow (CiA 301 7.2.5.2)."""
    if counter is None:
        return b""
    if not 1 <= counter <= SYNC_COUNTER_MAX:
        raise ValueError(f"SYNC counter must be 1..{SYNC_COUNTER_MAX}, got {counter}")
    return SYNC_COUNTER.pack(counter)


def parse_sync(data: bytes | bytearray) -> int | None:
    if len(data) == 0:
        return None
    if len(data) == 1:
        return data[0]
    raise FrameError(f"SYNC with {len(data)} data bytes (0 or 1 expected)")


def next_sync_counter(counter: int, overflow: int) -> int:
    return 1 if counter >= overflow else counter + 1


# --- TPDO1: position + velocity ---
def build_pos_vel(pos_counts: int, vel_counts_s: int) -> bytes:
    return POS_VEL.pack(pos_counts, vel_counts_s)


def parse_pos_vel(data: bytes | bytearray) -> tuple[int, int]:
    if len(data) != POS_VEL.size:
        raise FrameError(f"position/velocity TPDO with {len(data)} bytes ({POS_VEL.size} expected)")
    return POS_VEL.unpack(data)


# --- RPDO1 per drive: torque + controlword ---
def build_torque_controlword(torque_permille: int, controlword: int) -> bytes:
    return TORQUE_CONTROLWORD.pack(torque_permille, controlword)


def parse_torque_controlword(data: bytes | bytearray) -> tuple[int, int]:
    if len(data) != TORQUE_CONTROLWORD.size:
        raise FrameError(f"torque RPDO with {len(data)} bytes ({TORQUE_CONTROLWORD.size} expected)")
    return TORQUE_CONTROLWORD.unpack(data)


# --- shared torque RPDO ---
def build_torques3(t0: int, t1: int, t2: int) -> bytes:
    return TORQUES3.pack(t0, t1, t2)


def parse_torque_slot(data: bytes | bytearray, slot: int) -> int:
    """The INTEGER16 torque at `slot` (0..2) of the shared RPDO."""
    if len(data) != TORQUES3.size:
        raise FrameError(f"shared torque RPDO with {len(data)} bytes ({TORQUES3.size} expected)")
    return struct.unpack_from("<h", data, 2 * slot)[0]


# --- statusword / controlword (TPDO2 / RPDO2) ---
def build_uint16(word: int) -> bytes:
    return UINT16.pack(word)


def parse_uint16(data: bytes | bytearray) -> int:
    if len(data) != UINT16.size:
        raise FrameError(f"16-bit word PDO with {len(data)} bytes (2 expected)")
    return UINT16.unpack(data)[0]


# --- EMCY (CiA 301 7.2.7.3.1) ---
def build_emcy(error_code: int, error_register: int, manufacturer: bytes = b"") -> bytes:
    if len(manufacturer) > 5:
        raise ValueError("EMCY manufacturer field is at most 5 bytes")
    return EMCY.pack(error_code, error_register, manufacturer.ljust(5, b"\x00"))


def parse_emcy(data: bytes | bytearray) -> tuple[int, int, bytes]:
    if len(data) != EMCY.size:
        raise FrameError(f"EMCY with {len(data)} bytes (8 expected)")
    return EMCY.unpack(data)


def describe_emcy(error_code: int, error_register: int) -> str:
    """A readable message: the most specific known code description and the register bits."""
    desc = obj.EMCY_DESCRIPTIONS.get(error_code)
    if desc is None:
        for width in (0xFFF0, 0xFF00, 0xF000):
            desc = obj.EMCY_DESCRIPTIONS.get(error_code & width)
            if desc is not None:
                break
    bits = [name for bit, name in obj.ERROR_REGISTER_BITS.items() if error_register & (1 << bit)]
    reg = ", ".join(bits) if bits else "none"
    return (
        f"EMCY 0x{error_code:04X} ({desc or 'unknown code'}); error register 0x{error_register:02X} ({reg})"
    )


# --- NMT and heartbeat ---
def build_nmt(command: int, node_id: int) -> bytes:
    return NMT.pack(command, node_id)


def parse_heartbeat(data: bytes | bytearray) -> int:
    """The NMT state of a heartbeat or boot-up frame (toggle bit 7 masked off)."""
    if len(data) != 1:
        raise FrameError(f"heartbeat with {len(data)} bytes (1 expected)")
    return data[0] & 0x7F


# --- layouts ---
LayoutKind = Literal["per_drive", "shared_torque"]


@dataclass(frozen=True)
class Frame:
    """One frame of a cycle's layout, for bus-load arithmetic and documentation."""

    name: str
    cob_id: int
    dlc: int
    direction: Literal["master->drives", "drive->master"]
    per_cycle: bool = True  # False: event-driven, not counted in the cyclic load


@dataclass(frozen=True)
class Layout:
    node_ids: tuple[int, ...] = field(default=(1, 2, 3), metadata={"help": "drive node ids"})
    kind: LayoutKind = field(default="per_drive", metadata={"choices": ("per_drive", "shared_torque")})
    sync_counter: bool = field(default=True, metadata={"help": "SYNC carries the CiA 301 counter"})
    sync_overflow: int = field(default=240, metadata={"range": (SYNC_COUNTER_MIN, SYNC_COUNTER_MAX)})
    shared_cob_id: int = field(default=obj.SHARED_TORQUE_COB_ID, metadata={"range": (0x181, 0x57F)})

    def __post_init__(self) -> None:
        if not self.node_ids:
            raise ValueError("at least one node id is needed")
        if len(set(self.node_ids)) != len(self.node_ids):
            raise ValueError(f"node ids must be distinct, got {self.node_ids}")
        for n in self.node_ids:
            if not obj.NODE_ID_MIN <= n <= obj.NODE_ID_MAX:
                raise ValueError(f"node id {n} outside {obj.NODE_ID_MIN}..{obj.NODE_ID_MAX}")
        if self.kind == "shared_torque" and len(self.node_ids) > 4:
            raise ValueError("the shared torque RPDO holds at most 4 INTEGER16 torques (8 bytes)")
        if not SYNC_COUNTER_MIN <= self.sync_overflow <= SYNC_COUNTER_MAX:
            raise ValueError(f"sync_overflow must be {SYNC_COUNTER_MIN}..{SYNC_COUNTER_MAX}")

    @staticmethod
    def tpdo1_cob_id(node: int) -> int:
        return obj.TPDO1_BASE + node

    @staticmethod
    def tpdo2_cob_id(node: int) -> int:
        return obj.TPDO2_BASE + node

    @staticmethod
    def rpdo1_cob_id(node: int) -> int:
        return obj.RPDO1_BASE + node

    @staticmethod
    def rpdo2_cob_id(node: int) -> int:
        return obj.RPDO2_BASE + node

    def torque_cob_id(self, node: int) -> int:
        return self.shared_cob_id if self.kind == "shared_torque" else self.rpdo1_cob_id(node)

    def slot(self, node: int) -> int:
        return self.node_ids.index(node)

    def frames(self) -> list[Frame]:
        frames = [Frame("SYNC", obj.SYNC_COB_ID, 1 if self.sync_counter else 0, "master->drives")]
        for n in self.node_ids:
            frames.append(Frame(f"TPDO1 pos+vel node {n}", self.tpdo1_cob_id(n), 8, "drive->master"))
        if self.kind == "per_drive":
            for n in self.node_ids:
                frames.append(Frame(f"RPDO1 torque+cw node {n}", self.rpdo1_cob_id(n), 4, "master->drives"))
        else:
            frames.append(
                Frame("RPDO shared torques", self.shared_cob_id, 2 * len(self.node_ids), "master->drives")
            )
            for n in self.node_ids:
                frames.append(
                    Frame(f"RPDO2 controlword node {n}", self.rpdo2_cob_id(n), 2, "master->drives", False)
                )
        for n in self.node_ids:
            frames.append(
                Frame(f"TPDO2 statusword node {n}", self.tpdo2_cob_id(n), 2, "drive->master", False)
            )
        return frames
