"""The cyclic master frame by frame, on a real python-can virtual bus; the drive side is the
test itself, writing and checking bytes spelled out from CiA 301 / CiA 402 by hand."""

from __future__ import annotations

import itertools
import math
import struct
import time
import tracemalloc
import uuid

import can
import numpy as np
import pytest

from drivers.cia402 import State
from drivers.cyclic import CyclicMaster, DriveStateWalker, WalkMode
from drivers.errors import CyclicConfigError
from drivers.layouts import PerDriveLayout, SharedTorqueLayout
from drivers.supervision import EventKind
from drivers.units import Scaling

NODES = (1, 2, 3)
SW_SOD, SW_RTSO, SW_SO, SW_OE, SW_QSA, SW_FAULT = 0x0240, 0x0221, 0x0223, 0x0237, 0x0207, 0x0208


@pytest.fixture
def buses():
    channel = f"cyclic-{uuid.uuid4().hex}"
    master_bus = can.Bus(interface="virtual", channel=channel)
    drive_bus = can.Bus(interface="virtual", channel=channel)
    yield master_bus, drive_bus
    master_bus.shutdown()
    drive_bus.shutdown()


def frames(bus, timeout=0.0):
    out = []
    msg = bus.recv(timeout)
    while msg is not None:
        out.append((msg.arbitration_id, bytes(msg.data)))
        msg = bus.recv(0.0)
    return out


def send(bus, can_id, data, **kw):
    bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF, **kw))


def tpdo1(bus, node, pos, vel):
    send(bus, 0x180 + node, struct.pack("<ii", pos, vel))


def statusword(bus, node, sw):
    send(bus, 0x280 + node, struct.pack("<H", sw))


def enable_all(master, drive_bus):
    for n in master.node_ids:
        statusword(drive_bus, n, SW_OE)
    master.poll()
    assert master.fb.enabled_mask == (1 << master.n) - 1


def far():
    return time.monotonic_ns() + 200_000_000


# --- walker
def test_walker_takes_one_transition_per_statusword():
    w = DriveStateWalker(1, timeout_cycles=10)
    w.request(State.OPERATION_ENABLED)
    assert w.step(SW_SOD) == 0x0006  # shutdown
    assert w.step(SW_SOD) == 0x0006  # waits, same command
    assert w.step(SW_RTSO) == 0x0007  # switch on
    assert w.step(SW_SO) == 0x000F  # enable operation
    assert w.step(SW_OE) == 0x000F and w.done and w.mode is WalkMode.HOLDING
    assert w.event[0] is EventKind.WALK_DONE


def test_walker_holding_with_the_same_statusword_keeps_holding_and_sees_every_change():
    w = DriveStateWalker(1, timeout_cycles=3)
    w.request(State.OPERATION_ENABLED)
    for sw in (SW_SOD, SW_RTSO, SW_SO, SW_OE):
        w.step(sw)
    assert w.mode is WalkMode.HOLDING
    w.event = None
    for _ in range(50):  # far past the walk's timeout: holding has none
        assert w.step(SW_OE) == 0x000F
    assert w.mode is WalkMode.HOLDING and w.event is None and w.cycles_in_state == 50
    assert w.step(SW_OE | 0x0080) == 0x000F  # another word, same state (warning bit): decoded
    assert w.mode is WalkMode.HOLDING and w.cycles_in_state == 51
    w.request(State.SWITCH_ON_DISABLED)  # a request with the word unchanged walks again
    assert w.step(SW_OE | 0x0080) != 0x000F and w.mode is WalkMode.WALKING
    w.request(State.OPERATION_ENABLED)
    w.step(SW_OE)
    assert w.done
    assert w.step(SW_QSA) == 0x000F and w.mode is WalkMode.DROPPED  # a change ends holding
    assert w.step(SW_QSA) == 0x000F and w.mode is WalkMode.DROPPED  # and it stays dropped


def test_walker_times_out_naming_the_state_and_drop_is_reported():
    w = DriveStateWalker(2, timeout_cycles=5)
    w.request(State.OPERATION_ENABLED)
    for _ in range(6):
        w.step(SW_RTSO)
    assert w.mode is WalkMode.FAILED
    assert w.error == (
        "stuck in 'Ready to switch on' for 5 cycles on the way to 'Operation enabled' "
        "(controlword 0x0007 sent)"
    )
    w = DriveStateWalker(3, timeout_cycles=5)
    w.request(State.OPERATION_ENABLED)
    for _ in range(6):
        w.step(None)
    assert w.mode is WalkMode.FAILED and "no statusword received" in w.error
    w.request(State.OPERATION_ENABLED)
    w.step(SW_OE)
    assert w.done
    assert w.step(SW_FAULT) == 0x000F  # nothing automatic once held
    assert w.mode is WalkMode.DROPPED and "now 'Fault'" in w.error


def test_walker_fault_reset_edges_then_gives_up():
    w = DriveStateWalker(1, timeout_cycles=100, max_fault_resets=2, reset_hold_cycles=2)
    w.request(State.OPERATION_ENABLED)
    words = [w.step(SW_FAULT) for _ in range(12)]
    # edge (0x80), held 2 more cycles, dropped for one (so the next is an edge), twice; then 0
    assert words[:8] == [0x80, 0x80, 0x80, 0x00, 0x80, 0x80, 0x80, 0x00]
    assert w.fault_resets == 2 and w.mode is WalkMode.FAILED and "fault persists after 2" in w.error
    w = DriveStateWalker(1, reset_hold_cycles=2)
    w.request(State.OPERATION_ENABLED)
    assert w.step(SW_FAULT) == 0x80
    assert w.step(SW_SOD) == 0x0006  # reset worked: on up from Switch on disabled


def test_walker_quick_stop_and_disable():
    w = DriveStateWalker(1)
    w.request(State.QUICK_STOP_ACTIVE)
    assert w.step(SW_OE) == 0x0002 and not w.done
    assert w.step(SW_QSA) == 0x0002 and w.done
    w.request(State.SWITCH_ON_DISABLED)
    assert w.step(SW_QSA) == 0x0000  # transition 12
    assert w.step(SW_SOD) == 0x0000 and w.done
    w.request(State.OPERATION_ENABLED)
    assert w.step(0x0000) == 0x0000  # Not ready to switch on: the drive moves by itself
    with pytest.raises(CyclicConfigError):
        w.request(State.FAULT)


# --- frames on the wire
def test_sync_bytes_and_counter_overflow(buses):
    master_bus, drive_bus = buses
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES, sync_overflow=3), [Scaling()] * 3)
    got = []
    for _ in range(5):
        m.send_sync()
        got += frames(drive_bus)
        m.collect(time.monotonic_ns())  # deadline now: returns at once
    assert got == [(0x080, b"\x01"), (0x080, b"\x02"), (0x080, b"\x03"), (0x080, b"\x01"), (0x080, b"\x02")]
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES, sync_counter=False), [Scaling()] * 3)
    m.send_sync()
    assert frames(drive_bus) == [(0x080, b"")]


def test_torque_rpdo_bytes_saturation_and_masking(buses):
    master_bus, drive_bus = buses
    scalings = [Scaling(), Scaling(), Scaling(direction=-1)]
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), scalings, max_torque_nm=[23.0, None, 23.0])
    m.send_torques([1.0, -2.5, 1.0], controlwords=[0x000F, 0x0006, 0x0007])
    # not enabled yet: zero torque whatever was asked
    assert frames(drive_bus) == [
        (0x201, bytes.fromhex("00 00 0F 00")),
        (0x202, bytes.fromhex("00 00 06 00")),
        (0x203, bytes.fromhex("00 00 07 00")),
    ]
    enable_all(m, drive_bus)
    m.send_torques([30.0, 1e6, 1.234], controlwords=[0x000F] * 3)
    assert frames(drive_bus) == [
        (0x201, bytes.fromhex("FC 08 0F 00")),  # 30 N m clipped to 23 N m = 2300 per mille
        (0x202, bytes.fromhex("FF 7F 0F 00")),  # INTEGER16 limit 32767
        (0x203, bytes.fromhex("85 FF 0F 00")),  # direction -1: -123 per mille
    ]
    assert m.counters.saturated == 2
    assert list(m.torque_nm_sent()) == pytest.approx([23.0, 327.67, 1.23])
    m.send_torques(np.array([math.nan, -0.006, -23.004]), controlwords=[0x000F] * 3)
    assert frames(drive_bus) == [
        (0x201, bytes.fromhex("00 00 0F 00")),
        (0x202, bytes.fromhex("FF FF 0F 00")),  # -0.6 per mille rounds to -1
        (0x203, bytes.fromhex("FC 08 0F 00")),  # -(-23.004 N m) clipped: +2300
    ]
    assert m.counters.invalid_torques == 1
    assert [e.kind for e in m.supervisor.drain()].count(EventKind.TORQUE_INVALID) == 1
    for _ in range(3):  # NaN again in the next cycles: counted, one event when it starts
        m.send_sync()
        m.send_torques([math.nan, 0.0, 0.0], controlwords=[0x000F] * 3)
    assert m.counters.invalid_torques == 4 and m.supervisor.drain() == []


def test_shared_torque_frame_and_controlword_on_change(buses):
    master_bus, drive_bus = buses
    layout = SharedTorqueLayout(node_ids=NODES)
    m = CyclicMaster(master_bus, layout, [Scaling()] * 3, controlword_refresh_cycles=3)
    enable_all(m, drive_bus)
    m.send_torques([0.01, -0.02, 3.0], controlwords=[0x000F, 0x000F, 0x0007])
    assert frames(drive_bus) == [
        (0x200, bytes.fromhex("01 00 FE FF 2C 01")),
        (0x301, bytes.fromhex("0F 00")),
        (0x302, bytes.fromhex("0F 00")),
        (0x303, bytes.fromhex("07 00")),
    ]
    m.send_torques([0.0, 0.0, 0.0], controlwords=[0x000F, 0x000F, 0x0007])
    assert frames(drive_bus) == [(0x200, bytes(6))]  # no change: no RPDO2
    m.send_torques([0.0, 0.0, 0.0], controlwords=[0x000F, 0x000F, 0x000F])
    assert frames(drive_bus) == [(0x200, bytes(6)), (0x303, bytes.fromhex("0F 00"))]
    m.send_torques([0.0, 0.0, 0.0], controlwords=[0x000F, 0x000F, 0x000F])
    # refresh: nodes 1 and 2 were last sent 3 cycles ago
    assert frames(drive_bus) == [(0x200, bytes(6)), (0x301, b"\x0f\x00"), (0x302, b"\x0f\x00")]


def test_collect_decodes_with_the_scaling_and_holds_missing_values(buses):
    master_bus, drive_bus = buses
    scalings = [Scaling(), Scaling(position_offset_counts=1000), Scaling(direction=-1)]
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), scalings)
    m.send_sync()
    frames(drive_bus)
    tpdo1(drive_bus, 1, 2**18, -(2**20))
    tpdo1(drive_bus, 2, 1000 + 2**19, 5)
    send(drive_bus, 0x183, bytes.fromhex("00 00 04 00 00 00 F0 FF"))  # 2**18, -2**20
    fb = m.collect(far())
    assert fb.all_fresh and fb.fresh_mask == 0b111
    assert list(fb.pos_counts) == [2**18, 1000 + 2**19, 2**18]
    assert list(fb.vel_counts) == [-(2**20), 5, -(2**20)]
    assert fb.q_rad == pytest.approx([math.pi / 2, math.pi, -math.pi / 2])
    assert fb.qd_rad_s == pytest.approx([-2 * math.pi, 5 * 2 * math.pi / 2**20, 2 * math.pi])
    m.send_sync()
    tpdo1(drive_bus, 1, 7, 7)
    fb = m.collect(time.monotonic_ns() + 5_000_000)
    assert list(fb.fresh) == [True, False, False] and fb.fresh_mask == 0b001 and not fb.all_fresh
    assert list(fb.pos_counts) == [7, 1000 + 2**19, 2**18]  # held
    assert m.counters.missing == [0, 1, 1] and m.counters.incomplete_cycles == 1


def test_late_duplicate_malformed_unexpected_are_counted_never_raised(buses):
    master_bus, drive_bus = buses
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3)
    m.send_sync()
    tpdo1(drive_bus, 1, 1, 1)
    tpdo1(drive_bus, 2, 2, 2)
    m.collect(time.monotonic_ns() + 2_000_000)  # node 3 missing
    tpdo1(drive_bus, 3, 33, 0)  # after the deadline
    tpdo1(drive_bus, 1, 11, 0)  # node 1 twice in that cycle
    send(drive_bus, 0x182, bytes(7))  # malformed: 7 bytes
    send(drive_bus, 0x282, bytes(3))  # malformed statusword
    send(drive_bus, 0x181, b"", is_remote_frame=True)  # RTR on a TPDO
    send(drive_bus, 0x083, bytes(5))  # EMCY of the wrong length
    send(drive_bus, 0x6E1, b"\x00")  # nobody's id
    send(drive_bus, 0x1ABCDE, b"\x00")  # extended id
    send(drive_bus, 0x080, b"\x05")  # another SYNC producer
    send(drive_bus, 0x203, bytes(4))  # another master on our RPDO
    send(drive_bus, 0x583, bytes(8))  # a stray SDO answer
    error = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
    drive_bus.send(error)  # bus off in SocketCAN's coding; a virtual bus's error frames are not
    m.send_sync()
    c = m.counters
    assert c.late == [0, 0, 1] and c.duplicate == [1, 0, 0]
    assert c.malformed == [1, 2, 1]
    assert c.unexpected == 4 and c.sdo == 1 and c.error_frames == 1
    assert m.fb.pos_counts[2] == 0  # the late value is not in the cycle it missed
    fb = m.collect(time.monotonic_ns())  # nothing arrives in this cycle: values are held
    assert not fb.fresh.any() and fb.pos_counts[2] == 33  # the late value, held, not fresh
    events = m.supervisor.drain()
    foreign = sorted(e.code for e in events if e.kind is EventKind.FOREIGN_FRAME)
    assert foreign == [0x080, 0x203]
    assert [e.kind for e in events if e.kind is EventKind.BUS_ERROR] == [EventKind.BUS_ERROR]


def test_statusword_state_events_and_walk_through_the_master(buses):
    master_bus, drive_bus = buses
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=(5,)), [Scaling()], initial_statuswords=[SW_SOD])
    assert m.fb.state == [State.SWITCH_ON_DISABLED]
    m.enable()
    drive = {0x0006: SW_RTSO, 0x0007: SW_SO, 0x000F: SW_OE}  # the drive side, by hand
    for _ in range(10):
        m.send_sync()
        m.collect(time.monotonic_ns())
        m.send_torques([0.0])
        for can_id, data in frames(drive_bus):
            if can_id == 0x205:
                cw = struct.unpack("<hH", data)[1]
                if cw in drive:
                    statusword(drive_bus, 5, drive[cw])
    assert m.all_enabled and m.walkers[0].done
    events = m.supervisor.drain()
    states = [e.text for e in events if e.kind is EventKind.DRIVE_STATE]
    assert states == [
        "'Unknown' -> 'Switch on disabled' (statusword 0x0240)",  # from bring-up's SDO read
        "'Switch on disabled' -> 'Ready to switch on' (statusword 0x0221)",
        "'Ready to switch on' -> 'Switched on' (statusword 0x0223)",
        "'Switched on' -> 'Operation enabled' (statusword 0x0237)",
    ]
    assert events[-1].kind is EventKind.WALK_DONE and events[-1].node_id == 5


def test_send_errors_are_events_not_exceptions(buses):
    master_bus, _drive_bus = buses
    # A receiver with a one-frame queue that nobody reads: python-can's virtual bus then
    # refuses the send (CanOperationError), as a full transmit queue would.
    full = can.Bus(interface="virtual", channel=master_bus.channel_id, rx_queue_size=1)
    try:
        m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3)
        for _ in range(3):
            m.send_sync()  # never blocks, never raises
        assert m.counters.send_errors == 2
        sends = [e for e in m.supervisor.drain() if e.kind is EventKind.SEND_ERROR]
        assert len(sends) == 1 and "0x080" in sends[0].text
        full.recv(0.0)  # room again
        full.shutdown()
        m.send_sync()
        assert [e.kind for e in m.supervisor.drain()] == [EventKind.SEND_RECOVERED]
    finally:
        full.shutdown()


def test_receive_errors_are_counted_once_an_event_per_cycle(buses):
    master_bus, _ = buses

    class Broken:
        """A bus whose socket broke: every recv raises (as python-can does for a bad datagram)."""

        def recv(self, timeout=None):
            raise can.CanOperationError("could not unpack received message")

        def send(self, msg, timeout=None):
            master_bus.send(msg, timeout)

    m = CyclicMaster(Broken(), PerDriveLayout(node_ids=NODES), [Scaling()] * 3)
    m.send_sync()
    deadline = time.monotonic_ns() + 2_000_000
    fb = m.collect(deadline)  # keeps trying until the deadline, raises nothing
    assert time.monotonic_ns() >= deadline and not fb.fresh.any()
    assert m.counters.recv_errors > 2
    errors = [e for e in m.supervisor.drain() if e.kind is EventKind.RECV_ERROR]
    assert len(errors) == 1 and "could not unpack" in errors[0].text


def test_the_master_refuses_a_layout_with_ids_used_twice(buses):
    master_bus, _ = buses
    with pytest.raises(CyclicConfigError, match=r"0x181: TPDO1 pos\+vel node 1 and RPDO1 shared torques"):
        CyclicMaster(master_bus, SharedTorqueLayout(node_ids=NODES, shared_cob_id=0x181), [Scaling()] * 3)
    with pytest.raises(CyclicConfigError, match=r"0x702: heartbeat node 2 and heartbeat node 2 \(master\)"):
        CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3, master_heartbeat=(2, 10.0))


def test_error_frames_are_decoded_by_the_interface_of_the_bus(buses):
    master_bus, drive_bus = buses
    bus_off = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3)
    assert m.interface == "virtual" and not m.socketcan_error_frames
    drive_bus.send(bus_off)
    m.poll()
    events = m.supervisor.drain()
    assert [e.kind for e in events] == [EventKind.BUS_ERROR] and "error frame id 0x40" in events[0].text
    assert m.supervisor.bus_state == "active"
    # Told that the bus is socketcan (as whoever opened it knows), the same frame is bus-off.
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3, interface="socketcan")
    assert m.socketcan_error_frames
    drive_bus.send(bus_off)
    m.poll()
    events = m.supervisor.drain()
    assert [e.kind for e in events] == [EventKind.BUS_OFF] and "bus off" in events[0].text
    assert m.supervisor.bus_state == "bus-off"


@pytest.mark.parametrize("layout_class", [PerDriveLayout, SharedTorqueLayout])
def test_the_cycle_retains_no_memory(buses, layout_class):
    master_bus, drive_bus = buses
    m = CyclicMaster(master_bus, layout_class(node_ids=NODES), [Scaling()] * 3)
    enable_all(m, drive_bus)
    tau = np.array([1.0, 2.0, 3.0])
    payloads = [struct.pack("<ii", k, -k) for k in range(3)]

    def cycle():
        m.send_sync()
        for n in NODES:
            drive_bus.send(can.Message(arbitration_id=0x180 + n, data=payloads[n - 1], is_extended_id=False))
        m.collect(far())
        m.send_torques(tau)
        while drive_bus.recv(0.0) is not None:
            pass

    for _ in range(200):
        cycle()
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for _ in range(2000):
            cycle()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    flt = [
        tracemalloc.Filter(True, "*drivers/cyclic.py"),
        tracemalloc.Filter(True, "*drivers/layouts/*"),
        tracemalloc.Filter(True, "*drivers/supervision.py"),
    ]
    growth = sum(
        s.size_diff for s in after.filter_traces(flt).compare_to(before.filter_traces(flt), "filename")
    )
    assert growth < 1024, growth
    assert m.counters.missing == [0, 0, 0] and m.counters.cycles == 2200


def test_master_heartbeat_runs_at_its_period_from_the_cycle_and_stops_on_close(buses):
    """CiA 301 heartbeat of the master: COB-ID 0x700 + its node id, one byte 0x05
    (operational), once per period while the cycle runs (send_torques) or the master idles
    (poll), never again after close.

    The beats lie on a grid of periods (a beat a cycle late does not delay the next); one more
    than half a period late restarts the grid. So a gap longer than a period (plus 1 ms of
    stamping) is explained by a stall of the cycle itself (no step ran while the beat was
    due), which this shared machine has now and then: that is what is asserted, with the
    step times the test measures, rather than a count that a stall would change."""
    master_bus, drive_bus = buses
    period_s = 0.020
    m = CyclicMaster(
        master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3, master_heartbeat=(0x70, period_s * 1e3)
    )
    assert m.heartbeat_period_s == pytest.approx(period_s)
    seen: list[tuple[float, bytes]] = []
    steps: list[float] = []  # time.time() at the start of each step: the virtual bus's clock

    def run_for(seconds, step):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            steps.append(time.time())
            step()
            time.sleep(0.001)
            for msg in iter(lambda: drive_bus.recv(0.0), None):
                if msg.arbitration_id == 0x770:
                    seen.append((msg.timestamp, bytes(msg.data)))  # the virtual bus stamps at send

    def cycle():
        m.send_sync()
        m.collect(time.monotonic_ns() + 200_000)
        m.send_torques(np.zeros(3))

    def check_beats():
        t = np.array([t for t, _ in seen])
        gaps = np.diff(t)
        # never two within half a period (0.2 ms: time.time against the monotonic clock)
        assert gaps.min() > period_s / 2 - 0.0002, gaps
        st = np.array(steps)
        for a, b in itertools.pairwise(t):
            if b - a > period_s + 0.001:
                # b was due at a + period at the latest (the grid), and the step before the one
                # that sent it did not find it due: that step started at most b - (b - a -
                # period) before. A later beat would be a beat not sent when due.
                before = st[st <= b]
                stall = b - before[-2]
                assert stall >= (b - a) - period_s - 0.001, (a, b, stall)
        return gaps

    run_for(0.40, cycle)
    assert {d for _, d in seen} == {b"\x05"}
    gaps = check_beats()
    assert len(seen) >= 10 and np.median(gaps) == pytest.approx(period_s, abs=0.001), gaps
    assert m.counters.heartbeats_sent == len(seen)
    n_cycle = len(seen)
    run_for(0.10, m.poll)  # idle between runs: the drives still see a live master
    assert len(seen) - n_cycle >= 3
    stalled = []

    def stalled_cycle():  # one stall of 2.5 periods: then one beat, not the missed ones at once
        if not stalled:
            stalled.append(time.sleep(0.050))
        cycle()

    run_for(0.10, stalled_cycle)
    check_beats()
    m.close()
    assert m.heartbeat_period_s == 0.0
    n_closed = len(seen)
    run_for(0.10, cycle)
    run_for(0.05, m.poll)
    assert len(seen) == n_closed  # closed: no heartbeat from the cycle nor from poll


def test_a_heartbeat_of_another_node_on_the_master_id_is_reported(buses):
    master_bus, drive_bus = buses
    m = CyclicMaster(
        master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3, master_heartbeat=(0x70, 100.0)
    )
    send(drive_bus, 0x770, b"\x05")  # a tool or a second master as node 0x70
    send(drive_bus, 0x771, b"\x05")  # node 0x71: just another node, not ours
    m.send_sync()
    events = [e for e in m.supervisor.drain() if e.kind is EventKind.FOREIGN_FRAME]
    assert [e.code for e in events] == [0x770] and "miss its death" in events[0].text
    assert m.counters.unexpected == 1 and m.counters.heartbeats == 1


def test_no_master_heartbeat_unless_configured(buses):
    master_bus, drive_bus = buses
    m = CyclicMaster(master_bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3)
    for _ in range(30):
        m.send_sync()
        m.collect(time.monotonic_ns() + 100_000)
        m.send_torques(np.zeros(3))
    ids = {cid for cid, _ in frames(drive_bus)}
    assert ids and not any(0x701 <= cid <= 0x77F for cid in ids) and m.heartbeat_period_s == 0.0
