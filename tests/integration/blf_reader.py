"""A reader of Vector BLF (binary logging format) files, written from the format's object
layout and sharing no code with python-can's `can.io.blf`: the second reader of the .blf logs
in test_can_logs.py, which no installable tool here reads (can-utils and cantools have none).

Layout as read here (all little-endian):
- file header: "LOGG", its size (u32), ...; objects start at that size;
- each object: "LOBJ", header size (u16), header version (u16), object size (u32), object type
  (u32); the next object starts at the object size rounded up by its remainder modulo 4;
- LOG_CONTAINER (type 10): compression method (u16; 0 none, 2 zlib), 6 reserved bytes, the
  uncompressed size (u32), 4 reserved bytes, then the data: a stream of objects that may
  continue in the next container;
- the object header of version 1: flags (u32: 1 = 10 us ticks, 2 = ns ticks), client index
  (u16), object version (u16), timestamp (u64, from the start of the measurement); version 2
  adds a status byte, a reserved byte and the original timestamp;
- CAN_MESSAGE (1) and CAN_MESSAGE2 (86): channel (u16, 1-based), flags (u8), DLC (u8),
  identifier (u32, bit 31 = 29-bit id), 8 data bytes.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

OBJ_HEADER = struct.Struct("<4sHHII")
CONTAINER = struct.Struct("<H6xI4x")
HEADER_V1 = struct.Struct("<IHHQ")
HEADER_V2 = struct.Struct("<IBxHQQ")
CAN_MSG = struct.Struct("<HBBI8s")

LOG_CONTAINER = 10
CAN_MESSAGE = 1
CAN_MESSAGE2 = 86
# Objects that carry no frame of a classic CAN bus log.
SKIPPED = {65, 72, 73, 92, 96}  # app text, global marker, error ext, comment event, realtime clock

Frame = tuple[float, int, bytes, int]  # (seconds from the start, id, data, channel 0-based)


class BlfError(ValueError):
    pass


def _objects(buf: bytes) -> tuple[list[tuple[int, bytes]], bytes]:
    """The complete objects in buf as (type, bytes) and the incomplete rest."""
    out = []
    pos = 0
    while len(buf) - pos >= OBJ_HEADER.size:
        sig, _hsize, _hver, size, kind = OBJ_HEADER.unpack_from(buf, pos)
        if sig != b"LOBJ":
            raise BlfError(f"no object signature at offset {pos}")
        if len(buf) - pos < size:
            break
        out.append((kind, buf[pos : pos + size]))
        pos += size + size % 4
    return out, buf[pos:]


def read_blf(path: Path) -> list[Frame]:
    data = path.read_bytes()
    if data[:4] != b"LOGG":
        raise BlfError(f"{path}: no BLF file signature")
    (header_size,) = struct.unpack_from("<I", data, 4)
    top, rest = _objects(data[header_size:])
    if rest.strip(b"\0"):
        raise BlfError(f"{path}: {len(rest)} bytes after the last object")
    stream = b""
    frames: list[Frame] = []
    for kind, raw in top:
        if kind != LOG_CONTAINER:
            raise BlfError(f"{path}: top-level object of type {kind}, not a container")
        method, size = CONTAINER.unpack_from(raw, OBJ_HEADER.size)
        payload = raw[OBJ_HEADER.size + CONTAINER.size :]
        if method == 2:
            payload = zlib.decompress(payload)
        elif method != 0:
            raise BlfError(f"{path}: compression method {method}")
        if len(payload) != size:
            raise BlfError(f"{path}: container of {len(payload)} bytes, header says {size}")
        objects, stream = _objects(stream + payload)
        for obj_kind, obj in objects:
            frames += _frame(obj_kind, obj, path)
    if stream.strip(b"\0"):
        raise BlfError(f"{path}: an object cut off at the end")
    return frames


def _frame(kind: int, obj: bytes, path: Path) -> list[Frame]:
    if kind in SKIPPED:
        return []
    if kind not in (CAN_MESSAGE, CAN_MESSAGE2):
        raise BlfError(f"{path}: object type {kind} is not read here")
    _sig, hsize, hver, _size, _kind = OBJ_HEADER.unpack_from(obj, 0)
    if hver == 1:
        flags, _client, _ver, ticks = HEADER_V1.unpack_from(obj, OBJ_HEADER.size)
    elif hver == 2:
        flags, _status, _ver, ticks, _orig = HEADER_V2.unpack_from(obj, OBJ_HEADER.size)
    else:
        raise BlfError(f"{path}: object header version {hver}")
    unit = 1e-5 if flags & 1 else 1e-9
    channel, _msg_flags, dlc, can_id, payload = CAN_MSG.unpack_from(obj, hsize)
    return [(ticks * unit, can_id & 0x1FFF_FFFF, payload[: min(dlc, 8)], channel - 1)]
