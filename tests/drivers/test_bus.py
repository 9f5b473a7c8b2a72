from __future__ import annotations

import copy
import random
import time
import uuid
from pathlib import Path

import can
import pytest

from drivers.bus import (
    LOCAL_MULTICAST_GROUP,
    UDP_RECEIVE_BUFFER_BYTES,
    BusConfig,
    OwnFrameFilterBus,
    TxMessage,
    bus_kwargs,
    check_multicast_group,
    interface_name,
    open_bus,
    udp_receive_buffer_bytes,
)
from drivers.errors import BusConfigError, BusOpenError


def udp(**kw) -> BusConfig:
    return BusConfig(interface="udp_multicast", extra={"port": random.randint(20_000, 60_000)}, **kw)


def msg(can_id=0x181, data=b"\x01\x02"):
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def test_interface_name_of_a_bus_and_through_wrappers(tmp_path):
    from drivers.canlog import LoggedBus, open_logger

    bus = can.Bus(interface="virtual", channel=f"name-{uuid.uuid4().hex}")
    logged = LoggedBus(bus, open_logger(tmp_path / "x.log"))
    try:
        assert interface_name(bus) == "virtual" and interface_name(logged) == "virtual"
        assert logged.inner is bus
        assert interface_name(object()) is None  # not a python-can bus at all
    finally:
        logged.shutdown()
    udp_bus = open_bus(udp())
    try:
        assert isinstance(udp_bus, OwnFrameFilterBus) and interface_name(udp_bus) == "udp_multicast"
    finally:
        udp_bus.shutdown()


def test_config_validation_names_the_problem():
    with pytest.raises(BusConfigError, match="bitrate must be"):
        BusConfig(bitrate=5_000_000)
    with pytest.raises(BusConfigError, match="set fd = true"):
        BusConfig(data_bitrate=2_000_000)
    with pytest.raises(BusConfigError, match=r"extra sets \['bitrate'\]"):
        BusConfig(extra={"bitrate": 1})


def test_kwargs_passed_through_to_python_can():
    cfg = BusConfig(
        interface="pcan",
        channel="PCAN_USBBUS1",
        bitrate=500_000,
        fd=True,
        data_bitrate=2_000_000,
        extra={"f_clock_mhz": 80},
    )
    assert bus_kwargs(cfg) == {
        "interface": "pcan",
        "channel": "PCAN_USBBUS1",
        "bitrate": 500_000,
        "fd": True,
        "data_bitrate": 2_000_000,
        "receive_own_messages": False,
        "f_clock_mhz": 80,
    }
    assert bus_kwargs(BusConfig(interface="udp_multicast"))["channel"] == LOCAL_MULTICAST_GROUP
    assert bus_kwargs(BusConfig(interface="socketcan"))["channel"] is None  # python-can's config
    # udp_multicast refuses receive_own_messages=True: we give the semantics ourselves
    assert (
        bus_kwargs(BusConfig(interface="udp_multicast", receive_own_messages=True))["receive_own_messages"]
        is False
    )


def test_virtual_opens_and_honours_receive_own_messages():
    channel = uuid.uuid4().hex
    a = open_bus(BusConfig(interface="virtual", channel=channel, receive_own_messages=True))
    b = open_bus(BusConfig(interface="virtual", channel=channel))
    try:
        a.send(msg())
        assert b.recv(0.5).arbitration_id == 0x181
        assert a.recv(0.5).arbitration_id == 0x181
        b.send(msg(0x182))
        assert b.recv(0.05) is None  # not its own
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize(
    "group",
    ["ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", "ff12::1234", "239.74.163.2", "224.0.0.1"],
)
def test_multicast_groups_that_leave_the_host_are_refused(group):
    with pytest.raises(BusConfigError, match="leave this host") as ei:
        open_bus(BusConfig(interface="udp_multicast", channel=group))
    assert group in str(ei.value) and LOCAL_MULTICAST_GROUP in str(ei.value)
    check_multicast_group(group, allow_non_local=True)  # deliberate use is possible (not opened here)


def test_non_multicast_channels_are_refused():
    with pytest.raises(BusConfigError, match="not a multicast address"):
        check_multicast_group("::1")
    with pytest.raises(BusConfigError, match="not an IP address"):
        check_multicast_group("vcan0")
    check_multicast_group("ff01::1")  # another interface-local group: stays on the host


def test_udp_own_frames_are_filtered_and_identical_foreign_frames_kept():
    cfg = udp()
    a, b = open_bus(cfg), open_bus(cfg)
    try:
        assert isinstance(a, OwnFrameFilterBus)
        m = msg()
        m.channel = "mine"
        a.send(m)
        assert m.channel == "mine"  # the message object is left as it was
        got = b.recv(1.0)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x181, b"\x01\x02")
        assert got.channel == LOCAL_MULTICAST_GROUP
        assert a.recv(0.05) is None and a.own_frames_dropped == 1
        b.send(msg())  # the very same frame, from another sender: a must get it
        got = a.recv(1.0)
        assert got is not None and bytes(got.data) == b"\x01\x02" and got.is_rx
    finally:
        a.shutdown()
        b.shutdown()


def test_udp_frames_on_the_wire_are_python_cans_own():
    # The datagram is python-can's pack_message of the frame as sent (channel None: no tag
    # in it); its source port is the bus's own sending socket, which is how it is filtered.
    from can.interfaces.udp_multicast.utils import unpack_message

    cfg = udp()
    ours = open_bus(cfg)
    plain = can.Bus(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=cfg.extra["port"])
    try:
        ours.send(msg(0x701, b"\x05"))
        got = plain._multicast.recv(1.0)
        assert got is not None
        data, sender, _ = got
        m = unpack_message(data)
        assert (m.arbitration_id, bytes(m.data), m.channel) == (0x701, b"\x05", None)
        assert sender[1] == ours.source_port != cfg.extra["port"]
    finally:
        plain.shutdown()
        ours.shutdown()


def test_a_python_can_notifier_writing_blf_takes_every_frame(tmp_path):
    # The issue: a sender tag in `channel` made BLFWriter raise struct.error (ushort) for
    # ~7 % of tags, which killed the Notifier's thread. Now 300 frames all reach the file.
    cfg = udp()
    ours = open_bus(cfg)
    plain = can.Bus(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=cfg.extra["port"])
    path = tmp_path / "plain.blf"
    writer = can.BLFWriter(path)
    count = can.BufferedReader()
    notifier = can.Notifier(plain, [writer, count])
    try:
        for k in range(300):
            ours.send(msg(0x181 + k % 3, bytes([k % 256] * 8)))
            if k % 50 == 49:
                time.sleep(0.01)  # no burst beyond the plain receiver's default buffer
        deadline = time.monotonic() + 5
        n = 0
        while n < 300 and time.monotonic() < deadline:
            n += count.get_message(0.1) is not None
    finally:
        notifier.stop()  # stops its listeners: the BLF file is closed
        plain.shutdown()
        ours.shutdown()
    msgs = list(can.LogReader(path))
    assert len(msgs) == 300 and {m.channel for m in msgs} == {0}  # BLF channel 1, read back 0-based
    assert [bytes(m.data) for m in msgs] == [bytes([k % 256] * 8) for k in range(300)]


def test_udp_nonblocking_recv_reads_past_own_frames():
    cfg = udp()
    a, b = open_bus(cfg), open_bus(cfg)
    try:
        for k in range(3):
            a.send(msg(0x201, bytes([k])))
        b.send(msg(0x181, b"\x07"))
        time.sleep(0.1)  # all four queued at a
        got = a.recv(0.0)  # three own frames first, then the peer's: returned, not None
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x181, b"\x07")
        assert a.own_frames_dropped == 3 and a.recv(0.0) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_udp_receive_own_messages_semantics():
    cfg = udp(receive_own_messages=True)
    a = open_bus(cfg)
    try:
        a.send(msg(0x201))
        got = a.recv(1.0)
        assert got.arbitration_id == 0x201 and got.is_rx is False
    finally:
        a.shutdown()


def test_udp_timeout_holds_while_own_frames_are_dropped():
    a = open_bus(udp())
    try:
        for k in range(20):
            a.send(msg(data=bytes([k])))
        t0 = time.monotonic()
        assert a.recv(0.05) is None
        dt = time.monotonic() - t0
        assert 0.049 <= dt < 0.2 and a.own_frames_dropped == 20
    finally:
        a.shutdown()


def test_udp_socket_has_room_for_bursts():
    a = open_bus(udp())
    try:
        # Linux reports twice the requested size (bookkeeping overhead), capped at rmem_max.
        rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
        assert udp_receive_buffer_bytes(a) >= min(UDP_RECEIVE_BUFFER_BYTES, rmem_max)
        with can.Bus(interface="virtual", channel=f"no-socket-{uuid.uuid4().hex}") as virtual:
            assert udp_receive_buffer_bytes(virtual) is None
    finally:
        a.shutdown()


def test_unknown_interface_is_a_bus_open_error():
    with pytest.raises(BusOpenError) as ei:
        open_bus(BusConfig(interface="nope", channel="x"))
    e = ei.value
    assert (e.interface, e.channel) == ("nope", "x")
    assert (
        "interface='nope' channel='x'" in str(e) and "python-can knows:" in str(e) and "socketcan" in str(e)
    )


def test_socketcan_without_kernel_support_or_device_is_explained():
    with pytest.raises(BusOpenError) as ei:
        open_bus(BusConfig(interface="socketcan", channel="nocan9"))
    text = str(ei.value)
    assert "interface='socketcan' channel='nocan9'" in text
    if Path("/proc/net/can").exists():  # a kernel with SocketCAN: the device is missing
        assert "there is no network interface 'nocan9'" in text and "setup-vcan.sh" in text
    else:
        assert "this kernel has no SocketCAN" in text and "setup-vcan.sh" in text


def test_missing_msgpack_is_explained(monkeypatch):
    # msgpack is installed here; python-can checks for it through this module global.
    import can.interfaces.udp_multicast.utils as utils

    monkeypatch.setattr(utils, "msgpack", None)
    with pytest.raises(BusOpenError, match="needs the msgpack package"):
        open_bus(udp())


# --- `hil busload --config FILE` (hil/commands/busload.py) reads [can] and [drives]
def _busload(tmp_path, text, capsys):
    from hil.cli import main

    cfg = tmp_path / "rig.toml"
    cfg.write_text(text)
    rc = main(["busload", "--config", str(cfg)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_busload_command_prints_both_layouts(tmp_path, capsys):
    rc, out, _ = _busload(tmp_path, '[can]\nbitrate = 1000000\n[drives]\nlayout = "per_drive"\n', capsys)
    assert rc == 0
    # 65 (SYNC + counter) + 3 x 135 (8 bytes) + 3 x 95 (4 bytes), worst-case stuffing
    assert "per cycle: 755 bits worst case, 625 without stuffing" in out
    assert "load: 75.5% worst case, 62.5% without stuffing" in out
    assert "the shared torque RPDO saves 170 bits per cycle (17.0% of the bus)" in out
    assert "warning" not in out


def test_busload_command_warns_and_refuses(tmp_path, capsys):
    rc, out, _ = _busload(tmp_path, "[drives]\nperiod_s = 0.0009\n", capsys)
    assert rc == 0 and "warning: bus load 84% in the worst case is above 80%" in out
    rc, out, err = _busload(tmp_path, "[can]\nbitrate = 500000\n", capsys)
    assert rc == 2 and "151.0% worst case" in out and "the layout does not fit" in err
    rc, _, err = _busload(tmp_path, '[drives]\nlayout = "shared"\n', capsys)
    assert rc == 2 and "drives.layout" in err


_FIELDS = tuple(f for f in can.Message.__slots__ if f != "__weakref__")  # all of them, new ones too


@pytest.mark.parametrize(
    "kw",
    [
        dict(arbitration_id=0x80, data=b"\x05", is_extended_id=False),
        dict(arbitration_id=0x1ABCDE, data=bytes(range(12)), is_fd=True, bitrate_switch=True, channel="x"),
        dict(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_rx=False, timestamp=12.5, channel=3),
        dict(arbitration_id=0x20000080, is_error_frame=True, data=bytes(8), error_state_indicator=True),
    ],
)
def test_tx_message_copies_like_python_cans_own_deepcopy(kw):
    sent = TxMessage(**kw)
    mine, theirs = copy.deepcopy(sent), copy.deepcopy(can.Message(**kw))
    assert type(mine) is can.Message
    assert {f: getattr(mine, f) for f in _FIELDS} == {f: getattr(theirs, f) for f in _FIELDS}
    # Its own buffer: the master patches its preallocated frames in place after sending.
    assert mine.data is not sent.data
    if sent.data:
        sent.data[0] ^= 0xFF
        assert mine.data == bytearray(kw["data"])


def test_tx_message_through_the_virtual_bus_arrives_intact_and_independent():
    a = can.Bus(interface="virtual", channel="txmsg", receive_own_messages=False)
    b = can.Bus(interface="virtual", channel="txmsg")
    try:
        m = TxMessage(arbitration_id=0x201, data=bytearray(b"\x01\x02\x03\x04"), is_extended_id=False)
        a.send(m)
        m.data[0] = 0xFF  # the next cycle's value, written in place
        a.send(m)
        first, second = b.recv(1.0), b.recv(1.0)
        assert (bytes(first.data), bytes(second.data)) == (b"\x01\x02\x03\x04", b"\xff\x02\x03\x04")
        assert first.arbitration_id == 0x201 and not first.is_extended_id and first.is_rx
    finally:
        a.shutdown()
        b.shutdown()
