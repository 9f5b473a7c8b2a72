"""The "per_drive" layout: one RPDO1 per drive (0x200 + node) = target torque INTEGER16 +
controlword UNSIGNED16, synchronous (4 bytes): the drive's own pre-defined RPDO1, so every
CiA 402 drive accepts it."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from drivers import objects as obj
from drivers.bus import TxMessage
from drivers.layouts.base import CommandWriter, Layout, Pdo, Send, pdo_map_entry


@dataclass(frozen=True)
class PerDriveLayout(Layout):
    name: ClassVar[str] = "per_drive"
    title: ClassVar[str] = "one RPDO per drive"
    torque_controlword: ClassVar[struct.Struct] = struct.Struct("<hH")  # 0x6071, 0x6040

    def command_pdos(self, node: int) -> tuple[Pdo, ...]:
        entries = (pdo_map_entry(obj.TARGET_TORQUE, 0, 16), pdo_map_entry(obj.CONTROLWORD, 0, 16))
        return (Pdo(False, 1, obj.RPDO1_BASE + node, obj.TRANS_SYNC_EVERY, entries, "torque+cw"),)

    def command_writer(self, send: Send, *, controlword_refresh_cycles: int = 100) -> CommandWriter:
        # The controlword rides in every cycle's RPDO1: nothing to refresh.
        return _PerDriveWriter(self, send)


class _PerDriveWriter(CommandWriter):
    def __init__(self, layout: PerDriveLayout, send: Send) -> None:
        pdos = [layout.command_pdos(node)[0] for node in layout.node_ids]
        st = layout._checked_struct(layout.torque_controlword.format, pdos[0])
        self.frames = tuple(
            TxMessage(arbitration_id=p.cob_id, is_extended_id=False, data=bytearray(p.dlc)) for p in pdos
        )
        self._pack = st.pack_into
        self._send = send

    def write(self, torques_permille: Sequence[int], controlwords: Sequence[int]) -> None:
        pack = self._pack
        send = self._send
        msgs = self.frames
        for i in range(len(msgs)):
            m = msgs[i]
            pack(m.data, 0, torques_permille[i], controlwords[i] & 0xFFFF)
            send(m)
