"""Golden bytes: each frame written out by hand from CiA 301 / CiA 402, not from our codec,
against the codec the cycle runs (drivers.pdo for SYNC/EMCY/NMT/heartbeat, the layouts'
command writers and decoders for the PDOs).

CANopen data is little-endian (CiA 301 7.1.2): INTEGER32 -2 is FE FF FF FF.
"""

import pytest

from drivers import objects as o
from drivers import pdo
from drivers.layouts import PerDriveLayout, SharedTorqueLayout
from drivers.units import Scaling


def test_sync_without_and_with_counter():
    assert pdo.build_sync(None) == b""
    assert pdo.build_sync(1) == bytes([0x01])
    assert pdo.build_sync(240) == bytes([0xF0])
    assert pdo.parse_sync(b"") is None
    assert pdo.parse_sync(bytes([0x07])) == 7
    with pytest.raises(ValueError):
        pdo.build_sync(0)
    with pytest.raises(pdo.FrameError):
        pdo.parse_sync(b"\x01\x02")


def test_sync_counter_wraps_at_overflow():
    assert pdo.next_sync_counter(239, 240) == 240
    assert pdo.next_sync_counter(240, 240) == 1
    assert pdo.next_sync_counter(5, 5) == 1


# --- PDOs: the layouts' own codecs, the ones the cyclic master runs (drivers.layouts)
def _written(layout, torques, controlwords, cycles=1):
    """The frames a layout's command writer sends for these inputs, cycle by cycle."""
    sent = []
    writer = layout.command_writer(lambda m: sent.append((m.arbitration_id, bytes(m.data))) or True)
    out = []
    for _ in range(cycles):
        writer.write(torques, controlwords)
        out.append(sent[:])
        sent.clear()
    return out


@pytest.mark.parametrize("layout", [PerDriveLayout(), SharedTorqueLayout()], ids=lambda lay: lay.name)
def test_tpdo1_position_velocity_and_tpdo2_statusword_bytes(layout):
    # 0x6064 = 0x00012345 (74565), 0x606C = -2; 0x6041 = 0x0227
    unpack = layout.feedback_struct.unpack_from
    assert unpack(bytes.fromhex("45 23 01 00 FE FF FF FF")) == (0x00012345, -2)
    assert unpack(bytes.fromhex("00 00 10 00 00 00 F0 FF")) == (0x00100000, -0x100000)
    assert layout.status_struct.unpack_from(bytes.fromhex("27 02")) == (0x0227,)
    assert layout.feedback_struct.size == 8 and layout.status_struct.size == 2


def test_per_drive_rpdo1_torque_and_controlword_bytes():
    # 0x6071 = -1000 per mille (0xFC18), 0x6040 = 0x000F enable operation; 32767 / -32768 limits
    [frames] = _written(PerDriveLayout(node_ids=(1, 2, 7)), [-1000, 32767, -32768], [0x000F, 0x0006, 0x0080])
    assert frames == [
        (0x201, bytes.fromhex("18 FC 0F 00")),
        (0x202, bytes.fromhex("FF 7F 06 00")),
        (0x207, bytes.fromhex("00 80 80 00")),
    ]


def test_shared_torque_rpdo_slots_and_controlword_rpdo2_bytes():
    # INTEGER16 torques in node_ids order on 0x200; each controlword on 0x300 + node.
    [frames] = _written(SharedTorqueLayout(node_ids=(1, 2, 3)), [1, -1, 0x1234], [0x000F, 0x0006, 0x0007])
    assert frames == [
        (0x200, bytes.fromhex("01 00 FF FF 34 12")),
        (0x301, bytes.fromhex("0F 00")),
        (0x302, bytes.fromhex("06 00")),
        (0x303, bytes.fromhex("07 00")),
    ]
    [frames] = _written(SharedTorqueLayout(node_ids=(4, 9), shared_cob_id=0x210), [-2, 300], [0, 0x8F])
    assert frames == [(0x210, bytes.fromhex("FE FF 2C 01")), (0x304, b"\x00\x00"), (0x309, b"\x8f\x00")]


def test_emcy_bytes_and_description():
    # error code 0x8130 heartbeat error, register 0x11 (generic + communication)
    frame = pdo.build_emcy(0x8130, 0x11, b"\x02")
    assert frame == bytes.fromhex("30 81 11 02 00 00 00 00")
    code, reg, _ = pdo.parse_emcy(frame)
    assert (code, reg) == (0x8130, 0x11)
    text = pdo.describe_emcy(code, reg)
    assert "0x8130" in text and "heartbeat" in text and "communication" in text
    assert "overcurrent" in pdo.describe_emcy(0x2310, 0x03)
    # an unknown sub-code falls back to its group
    assert "current" in pdo.describe_emcy(0x2399, 0x02)


def test_nmt_and_heartbeat_bytes():
    assert pdo.build_nmt(o.NMT_START, 0) == bytes([0x01, 0x00])
    assert pdo.build_nmt(o.NMT_ENTER_PRE_OPERATIONAL, 3) == bytes([0x80, 0x03])
    assert pdo.parse_heartbeat(bytes([0x05])) == o.HB_OPERATIONAL
    assert pdo.parse_heartbeat(bytes([0xFF])) == o.HB_PRE_OPERATIONAL  # toggle bit masked


@pytest.mark.parametrize(
    ("data", "parser"),
    [
        (b"\x00" * 4, pdo.parse_emcy),
        (b"", pdo.parse_heartbeat),
    ],
)
def test_wrong_length_is_a_frame_error(data, parser):
    with pytest.raises(pdo.FrameError):
        parser(data)


def test_scaling_to_wire_units():
    s = Scaling(counts_per_rev=2**20, rated_torque_mnm=10_000)
    assert s.torque_permille(23.0) == 2300  # 23 N m = 2300 per mille of 10 N m
    assert s.torque_permille(-0.004) == 0 and s.torque_permille(0.006) == 1
    assert s.tau_nm(-150) == pytest.approx(-1.5)
    assert s.pos_counts(3.141592653589793) == 2**19  # half a turn
    assert s.q_rad(2**18) == pytest.approx(3.141592653589793 / 2)
    assert s.torque_permille(1e9) == 32767  # INTEGER16 clamp
    flipped = Scaling(direction=-1, position_offset_counts=100)
    assert flipped.pos_counts(0.0) == 100 and flipped.q_rad(100 - 2**18) == pytest.approx(1.5707963267948966)
    with pytest.raises(ValueError):
        Scaling(counts_per_rev=0)
