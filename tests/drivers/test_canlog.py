"""LoggedBus: causal stamps, file order = stamp order, one channel per bus, writer errors
kept away from the bus; on python-can virtual buses and python-can's own writers."""

from __future__ import annotations

import struct
import time
import uuid
from pathlib import Path

import can
import pytest

from drivers.canlog import CanLogError, LoggedBus, MultiLogger, log_channel_of, open_loggers


def _pair(name: str | None = None) -> tuple[can.BusABC, can.BusABC]:
    channel = name or f"canlog-{uuid.uuid4().hex}"
    return can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)


def _frames(reader: can.BufferedReader) -> list[can.Message]:
    out = []
    while (m := reader.get_message(0.0)) is not None:
        out.append(m)
    return out


def test_sent_frame_stamped_before_send_reply_after_and_in_file_order():
    a, b = _pair()
    reader = can.BufferedReader()
    logged = LoggedBus(a, reader)
    try:
        before = time.time()
        logged.send(
            can.Message(arbitration_id=0x601, data=b"\x40\x00\x10\x00\x00\x00\x00\x00", is_extended_id=False)
        )
        request = b.recv(1.0)
        b.send(
            can.Message(arbitration_id=0x581, data=b"\x43\x00\x10\x00\x92\x01\x02\x00", is_extended_id=False)
        )
        reply = logged.recv(1.0)
        assert reply is not None and reply.arbitration_id == 0x581
    finally:
        logged.shutdown()
        b.shutdown()
    got = _frames(reader)
    assert [m.arbitration_id for m in got] == [0x601, 0x581]
    sent, received = got
    # virtual stamps a frame in send(): the request's stamp is the peer's receive time.
    assert before <= sent.timestamp <= request.timestamp <= received.timestamp
    assert (sent.is_rx, received.is_rx) == (False, True)
    assert received.timestamp == reply.timestamp  # the bus's own stamp, kept
    assert logged.stats.frames_written == 2 and logged.stats.late_frames == 0


def test_a_frame_read_late_is_written_in_stamp_order():
    a, b = _pair()
    reader = can.BufferedReader()
    logged = LoggedBus(a, reader, reorder_s=0.3)
    try:
        b.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))  # stamped first
        time.sleep(0.01)
        logged.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))  # logged first
        time.sleep(0.05)  # within the reorder window
        assert logged.recv(1.0).arbitration_id == 0x181
    finally:
        logged.shutdown()
        b.shutdown()
    got = _frames(reader)
    assert [m.arbitration_id for m in got] == [0x181, 0x080]
    assert got[0].timestamp < got[1].timestamp and logged.stats.late_frames == 0


def test_a_frame_later_than_the_window_is_counted():
    a, b = _pair()
    reader = can.BufferedReader()
    logged = LoggedBus(a, reader, reorder_s=0.02)
    try:
        b.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        time.sleep(0.01)
        logged.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        time.sleep(0.2)  # the SYNC is written meanwhile
        assert logged.recv(1.0) is not None
    finally:
        logged.shutdown()
        b.shutdown()
    assert [m.arbitration_id for m in _frames(reader)] == [0x080, 0x181]
    assert logged.stats.late_frames == 1


def test_one_channel_for_sent_and_received_frames():
    a, b = _pair("vcan3")
    reader = can.BufferedReader()
    logged = LoggedBus(a, reader)
    try:
        assert logged.log_channel == "vcan3"
        logged.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False, channel="elsewhere"))
        b.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        assert logged.recv(1.0) is not None
    finally:
        logged.shutdown()
        b.shutdown()
    assert {m.channel for m in _frames(reader)} == {"vcan3"}
    # Names no writer takes as a channel: the writer's default.
    x, y = _pair(f"delta-hil-{uuid.uuid4().hex}")
    try:
        assert log_channel_of(x) is None
    finally:
        x.shutdown()
        y.shutdown()


class _FailingWriter(can.Listener):
    def __init__(self) -> None:
        self.n = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.n += 1
        if self.n % 2:
            raise struct.error("ushort format requires 0 <= number <= 65535")

    def stop(self) -> None:
        pass


def test_a_writer_error_never_reaches_the_bus():
    a, b = _pair()
    writer = _FailingWriter()
    logged = LoggedBus(a, writer)
    try:
        for k in range(10):
            logged.send(can.Message(arbitration_id=0x200, data=bytes([k]), is_extended_id=False))
        assert [bytes(b.recv(1.0).data) for _ in range(10)] == [bytes([k]) for k in range(10)]
    finally:
        logged.shutdown()
        b.shutdown()
    assert (writer.n, logged.stats.write_errors, logged.stats.frames_written) == (10, 5, 5)


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".trc", ".csv"])
def test_every_format_at_once_reads_back(tmp_path: Path, suffix: str):
    paths = [tmp_path / f"a{suffix}", tmp_path / "b.blf"]
    listener = open_loggers(paths)
    assert isinstance(listener, MultiLogger)
    a, b = _pair("can0")
    logged = LoggedBus(a, listener)
    try:
        for k in range(5):
            logged.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
            b.send(can.Message(arbitration_id=0x181, data=bytes([k] * 8), is_extended_id=False))
            assert logged.recv(1.0) is not None
    finally:
        logged.shutdown()
        b.shutdown()
    for path in paths:
        msgs = list(can.LogReader(path))
        assert [m.arbitration_id for m in msgs] == [0x80, 0x181] * 5
        assert [bytes(m.data) for m in msgs[1::2]] == [bytes([k] * 8) for k in range(5)]
        stamps = [m.timestamp for m in msgs]
        assert stamps == sorted(stamps)
        if path.suffix != ".csv":  # csv has no channel column
            assert len({m.channel for m in msgs}) == 1


def test_bad_log_paths_are_named(tmp_path: Path):
    with pytest.raises(CanLogError, match=r"unknown format '\.pcap'"):
        open_loggers([tmp_path / "ok.blf", tmp_path / "x.pcap"])
    with pytest.raises(CanLogError, match="does not exist"):
        open_loggers([tmp_path / "no" / "x.log"])
    with pytest.raises(CanLogError, match="no CAN log path"):
        open_loggers([])
