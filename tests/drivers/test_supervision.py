from __future__ import annotations

import pytest

from drivers.supervision import (
    Event,
    EventKind,
    EventQueue,
    Supervisor,
    describe_error_frame,
    socketcan_coded,
)

MS = 1_000_000


def test_event_queue_is_bounded_fifo_and_counts_overflows():
    q = EventQueue(3)
    for k in range(5):
        q.push(Event(EventKind.BUS_ERROR, f"e{k}"))
    assert len(q) == 3 and q.overflows == 2 and q.pushed == 3
    assert [e.text for e in q.drain()] == ["e0", "e1", "e2"]  # the oldest (the cause) are kept
    assert q.pop() is None
    q.push(Event(EventKind.BUS_ERROR, "e5"))
    assert q.pop().text == "e5"
    with pytest.raises(ValueError):
        EventQueue(0)


def test_heartbeat_consumer_lost_restored_bootup_and_state_change():
    s = Supervisor((1, 2), heartbeat_timeout_ms=100)
    s.check(10**12)  # not armed: nothing
    assert s.drain() == []
    t0 = 5_000 * MS
    s.arm(t0)
    s.on_heartbeat(1, b"\x7f", t0 + 10 * MS)  # pre-operational
    s.on_heartbeat(1, b"\x05", t0 + 50 * MS)  # operational
    s.check(t0 + 99 * MS)
    assert [e.kind for e in s.drain()] == [EventKind.NMT_STATE]
    s.check(t0 + 101 * MS)  # node 2 never heard since arm
    s.check(t0 + 120 * MS)  # reported once only
    lost = s.drain()
    assert [(e.kind, e.node_id) for e in lost] == [(EventKind.HEARTBEAT_LOST, 2)]
    assert "no heartbeat for 101 ms (consumer time 100 ms)" in lost[0].text
    s.check(t0 + 151 * MS)
    assert [(e.kind, e.node_id) for e in s.drain()] == [(EventKind.HEARTBEAT_LOST, 1)]
    assert s.alive == [False, False]
    s.on_heartbeat(2, b"\x00", t0 + 200 * MS)  # boot-up: the drive reset
    events = s.drain()
    assert [(e.kind, e.node_id) for e in events] == [
        (EventKind.HEARTBEAT_RESTORED, 2),
        (EventKind.BOOTUP, 2),
    ]
    assert "lost its configuration" in events[1].text
    s.on_heartbeat(9, b"\x05", t0)  # not ours: ignored
    assert s.drain() == []


def test_emcy_is_decoded_with_node_and_register():
    s = Supervisor((1, 2, 3))
    s.cycle = 42
    s.on_emcy(2, bytes.fromhex("30 81 11 02 00 00 00 00"), 7)
    (e,) = s.drain()
    assert (e.kind, e.node_id, e.code, e.register, e.cycle) == (EventKind.EMCY, 2, 0x8130, 0x11, 42)
    assert "0x8130" in e.text and "heartbeat" in e.text and "communication" in e.text
    assert "manufacturer data 02 00 00 00 00" in e.text
    assert str(e).startswith("[cycle 42] emcy: node 2: EMCY 0x8130")
    s.on_emcy(2, bytes(8), 8)
    assert s.drain()[0].kind is EventKind.EMCY_RESET
    assert s.emcy_count == [0, 2, 0] and s.last_emcy[1] == (0, 0)


def test_bus_errors_and_bus_off_from_socketcan_error_frames():
    s = Supervisor((1,))
    # controller problem, TX error passive (data[1] = 0x20)
    s.on_error_frame(0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]), 1)
    # bus off
    s.on_error_frame(0x040, bytes(8), 2)
    # controller restarted
    s.on_error_frame(0x100, bytes(8), 3)
    # a plain bus error with counters
    s.on_error_frame(0x288, bytes([0, 0, 0, 0, 0, 0, 97, 3]), 4)
    events = s.drain()
    assert [e.kind for e in events] == [
        EventKind.BUS_STATE,
        EventKind.BUS_ERROR,
        EventKind.BUS_OFF,
        EventKind.BUS_STATE,
        EventKind.BUS_ERROR,
    ]
    assert "active -> passive" in events[0].text and "TX error passive" in events[0].text
    assert "passive -> bus-off" in events[2].text and "bus off" in events[2].text
    assert "bus-off -> active" in events[3].text
    assert "TX errors 97, RX errors 3" in events[4].text and "protocol violation" in events[4].text
    assert s.error_frames == 4 and s.bus_state == "active"
    s.on_bus_state("error", 5)
    assert s.drain()[0].kind is EventKind.BUS_OFF
    assert describe_error_frame(0x40, b"", socketcan=False) == "error frame id 0x40 data -"


def test_which_interfaces_code_error_frames_as_socketcan():
    assert socketcan_coded("socketcan")
    assert not any(socketcan_coded(i) for i in ("virtual", "udp_multicast", "pcan", "kvaser", None))
    s = Supervisor((1,))
    s.on_error_frame(0x040, bytes(8), 1, socketcan=False)  # a pcan code 0x40 is no bus-off
    assert s.bus_state == "active" and [e.kind for e in s.drain()] == [EventKind.BUS_ERROR]


def test_fault_reset_requests_and_foreign_frames():
    s = Supervisor((1, 2, 3))
    assert s.take_fault_reset_requests() == frozenset() and not s.fault_reset_pending
    s.request_fault_reset(2)
    assert s.fault_reset_pending
    assert s.take_fault_reset_requests() == {2} and not s.fault_reset_pending
    assert s.take_fault_reset_requests() == frozenset()
    s.request_fault_reset()
    assert s.take_fault_reset_requests() == {1, 2, 3}
    with pytest.raises(ValueError, match="node 7 is not supervised"):
        s.request_fault_reset(7)
    assert not s.fault_reset_pending
    s.on_foreign_frame(0x080, "SYNC from another producer", 0)
    s.on_foreign_frame(0x080, "SYNC from another producer", 1)
    assert len(s.drain()) == 1  # once per id
