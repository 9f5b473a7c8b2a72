"""The PDO layouts (drivers.layouts): the mapping entries bring-up writes, the COB-IDs, the id
checks, the frames of a cycle, the invariants of the base, the registry, and a layout defined
here that runs through the cyclic master unchanged (what adding a vendor's layout takes).

Mapping entries are written out by hand from CiA 301 7.5.2.36 (index << 16 | sub << 8 | bits)
and CiA 402 (0x6064 position, 0x606C velocity, 0x6041 statusword, 0x6071 target torque,
0x6040 controlword; 0x0003 the dummy INTEGER16).
"""

from __future__ import annotations

import struct
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import ClassVar

import can
import pytest

from drivers.bringup import DrivesConfig, bring_up
from drivers.bus import TxMessage
from drivers.cyclic import CyclicMaster
from drivers.errors import BringUpError, CyclicConfigError, LayoutError
from drivers.layouts import (
    EVENT_TIMER,
    LAYOUT_NAMES,
    LAYOUTS,
    REFRESH,
    CommandWriter,
    Layout,
    Pdo,
    PerDriveLayout,
    SharedTorqueLayout,
    make_layout,
    values_per_drive,
)
from drivers.units import Scaling


def _pdo_rows(layout: Layout, node: int) -> list[tuple]:
    return [
        (p.name, p.comm_index, p.map_index, p.cob_id, p.trans_type, list(p.entries))
        for p in layout.pdos(node)
    ]


# --- what bring-up writes
def test_per_drive_mapping_entries_and_parameters():
    lay = PerDriveLayout(node_ids=(1, 2, 3))
    assert _pdo_rows(lay, 2) == [
        ("TPDO1", 0x1800, 0x1A00, 0x182, 1, [0x60640020, 0x606C0020]),
        ("TPDO2", 0x1801, 0x1A01, 0x282, 255, [0x60410010]),
        ("RPDO1", 0x1400, 0x1600, 0x202, 1, [0x60710010, 0x60400010]),
    ]
    assert [p.repeat for p in lay.pdos(2)] == [None, EVENT_TIMER, None]
    # RPDO2 unused here; PDOs 3 and 4 unused by every layout: disabled, receive first.
    assert lay.unused_pdos(2) == ((False, 2), (False, 3), (True, 3), (False, 4), (True, 4))
    assert lay.command_cob_ids() == (0x201, 0x202, 0x203)


def test_shared_torque_maps_own_slot_and_dummies():
    lay = SharedTorqueLayout(node_ids=(1, 2, 3))
    assert _pdo_rows(lay, 2) == [
        ("TPDO1", 0x1800, 0x1A00, 0x182, 1, [0x60640020, 0x606C0020]),
        ("TPDO2", 0x1801, 0x1A01, 0x282, 255, [0x60410010]),
        ("RPDO1", 0x1400, 0x1600, 0x200, 1, [0x00030010, 0x60710010, 0x00030010]),
        ("RPDO2", 0x1401, 0x1601, 0x302, 255, [0x60400010]),
    ]
    assert list(lay.pdos(3)[2].entries) == [0x00030010, 0x00030010, 0x60710010]
    assert [p.shared for p in lay.pdos(1)] == [False, False, True, False]
    assert lay.pdos(1)[3].repeat == REFRESH
    assert lay.unused_pdos(1) == ((False, 3), (True, 3), (False, 4), (True, 4))
    assert lay.command_cob_ids() == (0x200, 0x301, 0x302, 0x303)
    assert SharedTorqueLayout(node_ids=(5, 6), shared_cob_id=0x190).command_cob_ids() == (0x190, 0x305, 0x306)


def test_frames_of_a_cycle():
    per = [(f.name, f.cob_id, f.dlc, f.per_cycle) for f in PerDriveLayout(node_ids=(1, 2)).frames()]
    assert per == [
        ("SYNC", 0x080, 1, True),
        ("TPDO1 pos+vel node 1", 0x181, 8, True),
        ("TPDO1 pos+vel node 2", 0x182, 8, True),
        ("RPDO1 torque+cw node 1", 0x201, 4, True),
        ("RPDO1 torque+cw node 2", 0x202, 4, True),
        ("TPDO2 statusword node 1", 0x281, 2, False),
        ("TPDO2 statusword node 2", 0x282, 2, False),
    ]
    shared = SharedTorqueLayout(node_ids=(1, 2), sync_counter=False).frames()
    assert [(f.name, f.cob_id, f.dlc, f.per_cycle, f.repeat, f.group) for f in shared] == [
        ("SYNC", 0x080, 0, True, None, ""),
        ("TPDO1 pos+vel node 1", 0x181, 8, True, None, "pos+vel TPDO1"),
        ("TPDO1 pos+vel node 2", 0x182, 8, True, None, "pos+vel TPDO1"),
        ("RPDO1 shared torques", 0x200, 4, True, None, "shared torques RPDO1"),
        ("RPDO2 controlword node 1", 0x301, 2, False, REFRESH, "controlword RPDO2"),
        ("RPDO2 controlword node 2", 0x302, 2, False, REFRESH, "controlword RPDO2"),
        ("TPDO2 statusword node 1", 0x281, 2, False, EVENT_TIMER, "statusword TPDO2"),
        ("TPDO2 statusword node 2", 0x282, 2, False, EVENT_TIMER, "statusword TPDO2"),
    ]


# --- id checks
def test_ids_used_twice_are_refused_naming_both_uses():
    SharedTorqueLayout().check_ids()
    PerDriveLayout().check_ids(master_node_id=100)
    SharedTorqueLayout(shared_cob_id=0x190).check_ids()
    with pytest.raises(
        LayoutError, match=r"^COB-IDs used twice: 0x183: TPDO1 pos\+vel node 3 and RPDO1 shared torques$"
    ):
        SharedTorqueLayout(shared_cob_id=0x183).check_ids()
    with pytest.raises(LayoutError, match=r"0x581: SDO tx node 1 and RPDO1 shared torques"):
        SharedTorqueLayout(shared_cob_id=0x581).check_ids()
    with pytest.raises(LayoutError, match=r"0x702: heartbeat node 2 and heartbeat node 2 \(master\)"):
        PerDriveLayout().check_ids(master_node_id=2)
    # The pre-defined connection set gives every function its own range of 127 COB-IDs.
    PerDriveLayout(node_ids=tuple(range(1, 128))).check_ids()


def test_bring_up_refuses_a_clash_or_a_wrong_count_before_touching_the_bus():
    bus = can.Bus(interface="virtual", channel=f"layouts-{uuid.uuid4().hex}")
    try:
        with pytest.raises(BringUpError, match="0x181: TPDO1 pos") as ei:
            bring_up(bus, SharedTorqueLayout(shared_cob_id=0x181), Scaling(), 0.001, 20)
        assert ei.value.step == "layout" and isinstance(ei.value.__cause__, CyclicConfigError)
        with pytest.raises(BringUpError, match=r"max torques: 2 values for 3 drives") as ei:
            bring_up(bus, PerDriveLayout(), Scaling(), 0.001, 20, max_torque_nm=[1.0, 2.0])
        assert ei.value.step == "configuration"
    finally:
        bus.shutdown()


# --- invariants of the base
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"node_ids": ()}, "at least one node id"),
        ({"node_ids": (1, 2, 1)}, "distinct"),
        ({"node_ids": (0, 1)}, "node id 0 outside 1..127"),
        ({"node_ids": (128,)}, "node id 128 outside"),
        ({"sync_overflow": 1}, "sync_overflow must be 2..240"),
        ({"sync_overflow": 241}, "sync_overflow must be 2..240"),
    ],
)
@pytest.mark.parametrize("cls", [PerDriveLayout, SharedTorqueLayout])
def test_bad_parameters_are_refused(cls, kwargs, message):
    with pytest.raises(LayoutError, match=message):
        cls(**kwargs)


def test_shared_torque_limits():
    with pytest.raises(LayoutError, match="at most 4 INTEGER16 torques"):
        SharedTorqueLayout(node_ids=(1, 2, 3, 4, 5))
    SharedTorqueLayout(node_ids=(1, 2, 3, 4))
    with pytest.raises(LayoutError, match="not an 11-bit COB-ID"):
        SharedTorqueLayout(shared_cob_id=0x800)
    assert PerDriveLayout(node_ids=[3, 1]).node_ids == (3, 1)  # any sequence, kept as a tuple


def test_a_decoder_that_does_not_match_the_mapping_is_refused():
    @dataclass(frozen=True)
    class Narrow(PerDriveLayout):
        feedback_struct: ClassVar[struct.Struct] = struct.Struct("<ih")  # 6 bytes for an 8-byte TPDO1

    with pytest.raises(LayoutError, match="TPDO1 maps 8 bytes but its decoder takes 6"):
        Narrow()


# --- registry and configuration
def test_registry_names_the_config_strings():
    assert LAYOUT_NAMES == ("per_drive", "shared_torque")
    assert all(LAYOUTS[name].name == name for name in LAYOUT_NAMES)
    choices = next(f.metadata["choices"] for f in fields(DrivesConfig) if f.name == "layout")
    assert tuple(choices) == LAYOUT_NAMES
    with pytest.raises(LayoutError, match="unknown PDO layout 'shared'; layouts: per_drive, shared_torque"):
        make_layout("shared")
    # Options meant for another layout are ignored: per_drive has no shared COB-ID.
    lay = make_layout("per_drive", node_ids=(4,), sync_counter=False, shared_cob_id=0x190)
    assert lay == PerDriveLayout(node_ids=(4,), sync_counter=False)
    cfg = DrivesConfig(layout="shared_torque", node_ids=(1, 2), shared_cob_id=0x190, sync_overflow=100)
    assert cfg.to_layout() == SharedTorqueLayout(node_ids=(1, 2), sync_overflow=100, shared_cob_id=0x190)
    assert cfg.to_layout("per_drive") == PerDriveLayout(node_ids=(1, 2), sync_overflow=100)


def test_per_drive_values():
    nodes = (1, 2, 3)
    assert values_per_drive(None, nodes, "x") == [None, None, None]
    assert values_per_drive(2.5, nodes, "x") == [2.5, 2.5, 2.5]
    assert values_per_drive(Scaling(), nodes, "x") == [Scaling()] * 3
    assert values_per_drive((1, 2, 3), nodes, "x") == [1, 2, 3]
    with pytest.raises(LayoutError, match=r"max torques: 2 values for 3 drives \(1, 2, 3\)"):
        values_per_drive([1.0, 2.0], nodes, "max torques")


# --- the shared layout's controlword RPDO2: on change, refresh, resend after a failed send
def test_shared_controlword_on_change_refresh_and_after_a_failed_send():
    sent: list[int] = []
    ok = [True]

    def send(msg: can.Message) -> bool:
        sent.append(msg.arbitration_id)
        return ok[0]

    w = SharedTorqueLayout(node_ids=(1, 2)).command_writer(send, controlword_refresh_cycles=3)
    w.write([0, 0], [0x06, 0x06])
    assert sent == [0x200, 0x301, 0x302]
    sent.clear()
    w.write([0, 0], [0x06, 0x07])
    assert sent == [0x200, 0x302]
    sent.clear()
    ok[0] = False  # the bus refuses: node 1's new word is not taken as sent
    w.write([0, 0], [0x0F, 0x07])
    assert sent == [0x200, 0x301]
    sent.clear()
    ok[0] = True
    w.write([0, 0], [0x0F, 0x07])  # node 1's word again, as it was not sent
    assert sent == [0x200, 0x301]
    sent.clear()
    w.write([0, 0], [0x0F, 0x07])  # node 2 refreshed: 3 cycles since it was last sent
    assert sent == [0x200, 0x302]
    sent.clear()
    w = SharedTorqueLayout(node_ids=(1,)).command_writer(send, controlword_refresh_cycles=0)
    for _ in range(5):
        w.write([0], [0x0F])
    assert sent == [0x200, 0x301] + [0x200] * 4  # 0: no refresh
    with pytest.raises(LayoutError, match="controlword_refresh_cycles must be >= 0"):
        SharedTorqueLayout().command_writer(send, controlword_refresh_cycles=-1)


# --- a layout defined here, run by the unchanged master
@dataclass(frozen=True)
class ControlwordFirstLayout(Layout):
    """A vendor whose RPDO1 maps the controlword before the torque, on 0x200 + node."""

    name: ClassVar[str] = "controlword_first"
    title: ClassVar[str] = "controlword first"

    def command_pdos(self, node: int) -> tuple[Pdo, ...]:
        return (Pdo(False, 1, 0x200 + node, 1, (0x60400010, 0x60710010), "cw+torque"),)

    def command_writer(self, send, *, controlword_refresh_cycles: int = 100) -> CommandWriter:
        return _ControlwordFirstWriter(self, send)


class _ControlwordFirstWriter(CommandWriter):
    def __init__(self, layout: ControlwordFirstLayout, send) -> None:
        pdos = [layout.command_pdos(n)[0] for n in layout.node_ids]
        self._pack = layout._checked_struct("<Hh", pdos[0]).pack_into
        self.frames = tuple(
            TxMessage(arbitration_id=p.cob_id, is_extended_id=False, data=bytearray(4)) for p in pdos
        )
        self._send = send

    def write(self, torques_permille: Sequence[int], controlwords: Sequence[int]) -> None:
        for i, m in enumerate(self.frames):
            self._pack(m.data, 0, controlwords[i] & 0xFFFF, torques_permille[i])
            self._send(m)


def test_a_new_layout_needs_no_change_in_the_master():
    lay = ControlwordFirstLayout(node_ids=(1, 2))
    assert [f.name for f in lay.frames()][3:5] == ["RPDO1 cw+torque node 1", "RPDO1 cw+torque node 2"]
    assert lay.pdos(1)[2].entries == (0x60400010, 0x60710010)
    channel = f"layouts-{uuid.uuid4().hex}"
    master_bus = can.Bus(interface="virtual", channel=channel)
    drive_bus = can.Bus(interface="virtual", channel=channel)
    try:
        m = CyclicMaster(master_bus, lay, [Scaling()] * 2, initial_statuswords=[0x0237, 0x0237])
        m.send_torques([1.0, -0.5], controlwords=[0x000F, 0x000F])
        got = []
        msg = drive_bus.recv(1.0)
        while msg is not None:
            got.append((msg.arbitration_id, bytes(msg.data)))
            msg = drive_bus.recv(0.0)
        assert got == [(0x201, bytes.fromhex("0F 00 64 00")), (0x202, bytes.fromhex("0F 00 CE FF"))]
        # Another master on one of its RPDO COB-IDs is seen as such.
        drive_bus.send(can.Message(arbitration_id=0x202, data=bytes(4), is_extended_id=False))
        m.poll()
        assert m.counters.unexpected == 1
    finally:
        master_bus.shutdown()
        drive_bus.shutdown()
