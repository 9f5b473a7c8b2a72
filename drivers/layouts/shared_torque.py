"""The "shared_torque" layout: one RPDO on `shared_cob_id` carries the target torques of all
drives (INTEGER16 each, in `node_ids` order); each drive maps its own 2 bytes and the dummy
object 0x0003 (CiA 301 7.4.7.1) for the others. The controlword moves to RPDO2 (0x300 +
node), event driven: sent when it changes, and refreshed every `controlword_refresh_cycles`.
One torque frame instead of one per drive: ~17 % of a 1 Mbit/s bus at 1 kHz for three drives.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

from drivers import objects as obj
from drivers.bus import TxMessage
from drivers.errors import LayoutError
from drivers.layouts.base import REFRESH, CommandWriter, Layout, Pdo, Send, pdo_map_entry


@dataclass(frozen=True)
class SharedTorqueLayout(Layout):
    name: ClassVar[str] = "shared_torque"
    title: ClassVar[str] = "the shared torque RPDO"
    max_drives: ClassVar[int] = 4  # 4 INTEGER16 torques fill the 8 data bytes of a frame
    controlword: ClassVar[struct.Struct] = struct.Struct("<H")  # 0x6040

    shared_cob_id: int = field(default=obj.SHARED_TORQUE_COB_ID, metadata={"range": (0x181, 0x57F)})

    def __post_init__(self) -> None:
        if len(self.node_ids) > self.max_drives:
            raise LayoutError("the shared torque RPDO holds at most 4 INTEGER16 torques (8 bytes)")
        super().__post_init__()
        if not 0x001 <= self.shared_cob_id <= 0x7FF:
            raise LayoutError(f"shared_cob_id 0x{self.shared_cob_id:X} is not an 11-bit COB-ID")

    def command_pdos(self, node: int) -> tuple[Pdo, ...]:
        own = self.slot(node)
        torques = tuple(
            pdo_map_entry(obj.TARGET_TORQUE if s == own else obj.DUMMY_INTEGER16, 0, 16)
            for s in range(len(self.node_ids))
        )
        return (
            Pdo(False, 1, self.shared_cob_id, obj.TRANS_SYNC_EVERY, torques, "shared torques", shared=True),
            Pdo(
                False,
                2,
                obj.RPDO2_BASE + node,
                obj.TRANS_EVENT_PROFILE,
                (pdo_map_entry(obj.CONTROLWORD, 0, 16),),
                "controlword",
                repeat=REFRESH,
            ),
        )

    def command_writer(self, send: Send, *, controlword_refresh_cycles: int = 100) -> CommandWriter:
        return _SharedTorqueWriter(self, send, controlword_refresh_cycles)


class _SharedTorqueWriter(CommandWriter):
    def __init__(self, layout: SharedTorqueLayout, send: Send, refresh_cycles: int) -> None:
        if refresh_cycles < 0:
            raise LayoutError(f"controlword_refresh_cycles must be >= 0, got {refresh_cycles}")
        n = len(layout.node_ids)
        per_node = [layout.command_pdos(node) for node in layout.node_ids]
        torque_pdo = per_node[0][0]
        torques = layout._checked_struct("<" + "h" * n, torque_pdo)
        cw = layout._checked_struct(layout.controlword.format, per_node[0][1])
        self._torque_msg = TxMessage(
            arbitration_id=torque_pdo.cob_id, is_extended_id=False, data=bytearray(torque_pdo.dlc)
        )
        self._cw_msgs = tuple(
            TxMessage(arbitration_id=p[1].cob_id, is_extended_id=False, data=bytearray(p[1].dlc))
            for p in per_node
        )
        self.frames = (self._torque_msg, *self._cw_msgs)
        self._pack_torques = torques.pack_into
        self._pack_cw = cw.pack_into
        self._send = send
        self._refresh = refresh_cycles
        self._sent: list[int | None] = [None] * n  # the controlword each drive last got
        self._age = [0] * n  # cycles since then

    def write(self, torques_permille: Sequence[int], controlwords: Sequence[int]) -> None:
        send = self._send
        msg = self._torque_msg
        self._pack_torques(msg.data, 0, *torques_permille)
        send(msg)
        sent, age, refresh = self._sent, self._age, self._refresh
        for i in range(len(sent)):
            cw = controlwords[i] & 0xFFFF
            age[i] += 1
            if cw != sent[i] or (refresh and age[i] >= refresh):
                m = self._cw_msgs[i]
                self._pack_cw(m.data, 0, cw)
                if send(m):
                    sent[i] = cw
                    age[i] = 0
