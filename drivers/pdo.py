"""Pure frame builders and parsers of the CiA 301 services the cyclic path shares with
bring-up and the emulated drive (SYNC, EMCY, NMT, heartbeat), with precompiled
`struct.Struct`s. No I/O here: thin functions elsewhere send what these build, so golden-byte
tests can pin the wire format. The PDOs' contents depend on the layout: `drivers.layouts`.

All CANopen data is little-endian (CiA 301 7.1.2).
"""

from __future__ import annotations

import struct
from typing import Final

from drivers import objects as obj

SYNC_COUNTER: Final = struct.Struct("<B")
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
