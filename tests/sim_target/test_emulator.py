"""DeltaEmulator on a virtual bus, pumped in the test's thread: the synchronous cycle pattern,
lockstep and realtime periods, units, faults and EMCY on the wire, frame taps, malformed
traffic."""

from __future__ import annotations

import itertools
import math
import struct
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import objects as obj
from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.plant import PlantOptions
from hil.robot.trajectory import PickAndPlace
from sim_target.emulator import DeltaEmulator, EmulatorError
from sim_target.options import DriveOptions, EmulatorOptions, OptionsError

from ._raw_master import RawMaster, channel_name

COUNTS_PER_RAD = 2**20 / (2 * math.pi)


@pytest.fixture
def master():
    m = RawMaster(record=True)
    yield m
    m.close()


def _emcys(m: RawMaster, msgs: list[can.Message]) -> dict[int, int]:
    out = {}
    for node in m.nodes:
        for f in m.frames(obj.EMCY_BASE + node, msgs):
            out[node] = struct.unpack_from("<H", f)[0]
    return out


def test_boot_up_frames_and_the_initial_pose(master: RawMaster) -> None:
    assert sorted(master.frames(obj.HEARTBEAT_BASE + n) for n in master.nodes) == [[b"\x00"]] * 3
    q0 = model.ik(DeltaParams(), np.array([-0.10, 0.0, -0.40]))
    for i, node in enumerate(master.nodes):
        assert master.sdo_read(node, obj.POSITION_ACTUAL_VALUE, signed=True) == round(q0[i] * COUNTS_PER_RAD)
        assert master.sdo_read(node, obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402


def test_lockstep_cycle_is_the_synchronous_pattern_with_one_period_delay(master: RawMaster) -> None:
    m = master
    m.bring_up()
    plant = m.emu.plant
    plant.calls.clear()
    # Cycle A sends torque 100 (actuated at this SYNC), cycle B 200, cycle C 300.
    replies_a = m.cycle((100, 100, 100))
    q_a, _ = plant.state
    m.cycle((200, 200, 200))
    m.cycle((300, 300, 300))
    # Each SYNC integrates the period just ended with the torque actuated at the SYNC before.
    taus = [c[0][0] for c in plant.calls]
    dts = [c[1] for c in plant.calls]
    assert dts == [1e-3, 1e-3, 1e-3]
    assert taus == pytest.approx([0.0, 1.0, 2.0])  # 100 per mille = 1 N m, one period later
    # The TPDO1 of a SYNC is the sample of t_k, after the integration of that SYNC.
    counts = m.pos_vel(replies_a)
    for i, node in enumerate(m.nodes):
        assert counts[node][0] == math.floor(q_a[i] * COUNTS_PER_RAD + 0.5)
    assert m.emu.stats.plant_time_s == pytest.approx(m.emu.stats.syncs * 1e-3 - 1e-3)


def test_lockstep_period_is_0x1006_as_the_master_writes_it(master: RawMaster) -> None:
    m = master
    for node in m.nodes:
        m.sdo_write(node, obj.COMMUNICATION_CYCLE_PERIOD, 0, 2500, 4)
    m.nmt(obj.NMT_START)
    m.emu.plant.calls.clear()
    for _ in range(4):
        m.cycle(cw=0)
    assert [c[1] for c in m.emu.plant.calls] == pytest.approx([2.5e-3] * 3)


def test_lockstep_counter_gap_advances_the_lost_periods(master: RawMaster) -> None:
    m = master
    for node in m.nodes:
        m.sdo_write(node, obj.SYNC_COUNTER_OVERFLOW, 0, 8, 1)
    m.nmt(obj.NMT_START)
    m.emu.plant.calls.clear()
    for c in (7, 8, 1, 4, 5):  # 2 and 3 lost
        m.cycle(cw=0, counter=c)
    assert [c[1] for c in m.emu.plant.calls] == pytest.approx([1e-3, 1e-3, 3e-3, 1e-3])


def test_realtime_period_is_the_measured_time_since_the_previous_sync() -> None:
    now = [100.0]
    m = RawMaster(EmulatorOptions(timing="realtime"), record=True, clock=lambda: now[0])
    try:
        m.nmt(obj.NMT_START)
        m.cycle(cw=0)  # t_0: nothing integrated yet
        gaps = [0.004, 0.0125, 0.0007, 0.15]
        for g in gaps:
            now[0] += g
            m.cycle(cw=0)
        dts = [c[1] for c in m.emu.plant.calls]
        # A late master shows in the plant period; a gap beyond plant.max_dt_s (0.1 s) is
        # integrated for 0.1 s and counted.
        assert dts == pytest.approx([0.004, 0.0125, 0.0007, 0.1])
        assert m.emu.stats.clipped_advances == 1
        assert m.emu.stats.clipped_time_s == pytest.approx(0.05)
    finally:
        m.close()


def test_realtime_fault_between_syncs_integrates_up_to_the_fault_first() -> None:
    now = [100.0]
    # No brakes: with them, drive 1's fault would hold all three joints (see holding_brakes).
    m = RawMaster(EmulatorOptions(timing="realtime", holding_brakes=False), record=True, clock=lambda: now[0])
    try:
        m.bring_up()
        m.cycle((400, 400, 400))  # actuated here, at t = 100
        now[0] += 0.0003
        m.emu.inject_fault(1, obj.EMCY_GENERIC)
        m.emu.run_once(0.0)  # runs the call: torque off on drive 1 at t = 100.0003
        now[0] += 0.0007
        m.cycle((400, 400, 400))
        (tau_a, dt_a), (tau_b, dt_b) = m.emu.plant.calls[-2:]
        assert dt_a == pytest.approx(0.0003) and tau_a == pytest.approx([4.0, 4.0, 4.0])
        assert dt_b == pytest.approx(0.0007) and tau_b == pytest.approx([0.0, 4.0, 4.0])
    finally:
        m.close()


def test_other_node_ids_and_foreign_frames_sent_by_the_emulator() -> None:
    m = RawMaster(EmulatorOptions(node_ids=(10, 11, 12)))
    try:
        m.bring_up()
        pv = m.pos_vel(m.cycle())
        assert sorted(pv) == [10, 11, 12]
        m.emu.send_frame(0x7FF, b"\xde\xad")  # what a babbling-node injector would do
        m.emu.send_frame(0x1FFFFFFF, bytes(8), extended=True)
        got = m.pump()
        assert [(g.arbitration_id, bytes(g.data)) for g in got] == [
            (0x7FF, b"\xde\xad"),
            (0x1FFFFFFF, bytes(8)),
        ]
    finally:
        m.close()


def test_sync_cob_id_written_by_the_master_is_followed(master: RawMaster) -> None:
    m = master
    for node in m.nodes:
        m.sdo_write(node, obj.COB_ID_SYNC, 0, 0x90, 4)
    assert m.sdo_write(1, obj.COB_ID_SYNC, 0, 0x4000_0090, 4)[0] == 0x80  # producer bit: refused
    m.nmt(obj.NMT_START)
    m.send(obj.SYNC_COB_ID, b"")
    assert m.frames(obj.TPDO1_BASE + 1, m.pump()) == []  # 0x080 is no SYNC any more
    m.send(0x90, b"")
    assert len(m.frames(obj.TPDO1_BASE + 1, m.pump())) == 1
    assert m.emu.stats.syncs == 1


def test_units_follow_0x608f_and_0x6076_as_the_master_writes_them(master: RawMaster) -> None:
    m = master
    for node in m.nodes:
        m.sdo_write(node, obj.POSITION_ENCODER_RESOLUTION, 1, 4 * 65536, 4)
        m.sdo_write(node, obj.POSITION_ENCODER_RESOLUTION, 2, 4, 4)  # 65536 counts per rev
        m.sdo_write(node, obj.RATED_TORQUE, 0, 5000, 4)  # 5 N m: 1 per mille = 5 mN m
    # A ratio that is not a whole number of counts per revolution is refused.
    assert m.sdo_write(1, obj.POSITION_ENCODER_RESOLUTION, 2, 3, 4)[0] == 0x80
    m.bring_up()
    m.cycle((1000, 0, 0))
    replies = m.cycle((1000, 0, 0))
    q, _ = m.emu.plant.state
    pv = m.pos_vel(replies)
    for i, node in enumerate(m.nodes):
        d = m.emu.by_node[node]
        assert pv[node][0] == math.floor(q[i] * 65536 / (2 * math.pi) + 0.5)
        assert d.scaling.q_rad(pv[node][0]) == pytest.approx(q[i], abs=2 * math.pi / 65536)
    assert m.emu.plant.calls[-1][0][0] == pytest.approx(5.0)  # 1000 per mille of 5 N m


def test_torque_reaches_the_plant_saturated_and_moves_the_robot(master: RawMaster) -> None:
    m = master
    m.bring_up()
    for node in m.nodes:
        m.sdo_write(node, obj.MAX_TORQUE, 0, 1500, 2)
    m.cycle((3000, -3000, 700))  # actuated at this SYNC
    m.cycle((3000, -3000, 700))  # integrated at this one
    assert m.emu.plant.calls[-1][0] == pytest.approx([15.0, -15.0, 7.0])
    for node, tq in zip(m.nodes, (1500, -1500, 700), strict=True):
        assert m.sdo_read(node, obj.TORQUE_ACTUAL_VALUE, signed=True) == tq


def test_torque_off_outside_operation_enabled(master: RawMaster) -> None:
    m = master
    m.nmt(obj.NMT_START)
    for node in m.nodes:
        m.sdo_write(node, obj.MODES_OF_OPERATION, 0, 10, 1)
    for cw in (0x06, 0x07):
        m.cycle((500, 500, 500), cw=cw)
    m.cycle((500, 500, 500), cw=0x07)
    assert all(np.all(c[0] == 0.0) for c in m.emu.plant.calls)


def test_rpdo_timeout_on_one_drive_through_a_frame_tap(master: RawMaster) -> None:
    """A tap that drops every RPDO to node 2: only node 2 faults, after rpdo_timeout_cycles."""
    m = master

    class DropRpdoTo2:
        def attach(self, emulator):
            self.emulator = emulator

        def rx(self, node_id, can_id, data, now, deliver):
            if not (node_id == 2 and can_id == obj.RPDO1_BASE + 2):
                deliver(data, now)

        def tx(self, node_id, can_id, data, now, send):
            send(can_id, data)

    m.bring_up()
    m.emu.set_tap(DropRpdoTo2())
    n = m.emu.options.drive.rpdo_timeout_cycles
    fired_at, emcy = None, {}
    for k in range(1, n + 3):
        emcy = _emcys(m, m.cycle())
        if emcy:
            fired_at = k
            break
    assert fired_at == n
    assert emcy == {2: obj.EMCY_RPDO_TIMEOUT}
    states = [d.state.name for d in m.emu.drives]
    assert states == ["OPERATION_ENABLED", "FAULT", "OPERATION_ENABLED"]


def test_tap_can_delay_frames_through_the_scheduler() -> None:
    # The emulator's clock is the test's: the delay is exact whatever the machine's load.
    t = [100.0]
    m = RawMaster(tag="tap-delay", clock=lambda: t[0])

    class DelayTpdoOf3:
        def attach(self, emulator):
            self.sched = emulator.scheduler

        def rx(self, node_id, can_id, data, now, deliver):
            deliver(data, now)

        def tx(self, node_id, can_id, data, now, send):
            if can_id == obj.TPDO1_BASE + 3:
                self.sched.call_at(now + 0.005, lambda t: send(can_id, data))
            else:
                send(can_id, data)

    try:
        m.nmt(obj.NMT_START)
        m.emu.set_tap(DelayTpdoOf3())
        replies = m.cycle(cw=0)
        assert m.frames(obj.TPDO1_BASE + 3, replies) == []
        assert len(m.frames(obj.TPDO1_BASE + 1, replies)) == 1
        t[0] += 0.004
        assert m.frames(obj.TPDO1_BASE + 3, m.pump()) == []
        t[0] += 0.001
        assert len(m.frames(obj.TPDO1_BASE + 3, m.pump())) == 1
    finally:
        m.close()


def test_encoder_glitch_hook_and_position_limit_fault(master: RawMaster) -> None:
    m = master
    m.bring_up()
    m.emu.sample_hook = lambda i, pos, vel, now: (300_000, 5000) if i == 0 else (pos, vel)
    replies = m.cycle()
    assert m.pos_vel(replies)[1] == (300_000, 5000)
    assert _emcys(m, replies) == {1: obj.EMCY_SOFTWARE_POSITION_LIMIT}


def test_plant_failure_faults_every_enabled_drive(master: RawMaster) -> None:
    m = master
    for node in m.nodes:  # software limits off: the plant's own range is what is hit
        m.sdo_write(node, obj.SOFTWARE_POSITION_LIMIT, 2, 0, 4, signed=True)
        m.sdo_write(node, obj.SOFTWARE_POSITION_LIMIT, 1, 0, 4, signed=True)
    m.bring_up()
    for _ in range(2000):  # full torque down: the arms leave their range
        replies = m.cycle((2300, 2300, 2300))
        if m.emu.plant_failure:
            break
    assert m.emu.plant_failure and "range" in m.emu.plant_failure
    replies += m.pump()
    assert _emcys(m, replies) == dict.fromkeys(m.nodes, obj.EMCY_DEVICE_HARDWARE)
    assert m.emu.stats.plant_errors == 1
    # At rest at once at the last sampled pose, inside the range: zero speed reported.
    q_rest, qd_rest = m.emu.plant.state
    assert qd_rest.tolist() == [0.0, 0.0, 0.0]
    opts = m.emu.plant.options
    assert all(opts.q_min_rad < q < opts.q_max_rad for q in q_rest)
    rest = m.pos_vel(m.cycle(cw=0))
    assert all(vel == 0 for _, vel in rest.values())
    assert m.pos_vel(m.cycle(cw=0x80)) == rest  # held while the drives are in Fault
    assert m.emu.plant_failure is not None
    # Fault reset (the edge above) and re-enabled: the failure clears, the plant is live.
    for cw in (0x06, 0x07, 0x0F):
        m.cycle(cw=cw)
    assert all(d.state.name == "OPERATION_ENABLED" for d in m.emu.drives)
    seen = [m.pos_vel(m.cycle((0, 0, 0))) for _ in range(20)]  # torque off: gravity moves it
    assert m.emu.plant_failure is None and m.emu.stats.plant_errors == 1
    assert seen[-1] != rest
    q_true, _ = m.emu.plant.state
    cpr = m.emu.drives[0].counts_per_rad
    for i, node in enumerate(m.nodes):
        pos, vel = seen[-1][node]
        assert abs(pos - q_true[i] * cpr) <= 1 + abs(vel) * 1e-3  # the sample of the last SYNC
    assert len({vel for s in seen for _, vel in s.values()}) > 3  # velocity not frozen
    m.emu.reset_plant()
    assert m.emu.plant_failure is None


def test_malformed_and_foreign_frames_are_counted_and_dropped(master: RawMaster) -> None:
    m = master
    m.bring_up()
    rng = np.random.default_rng(3)
    st = m.emu.stats
    m.send(obj.SYNC_COB_ID, b"\x01\x02")  # SYNC with 2 bytes
    m.send(obj.RPDO1_BASE + 1, b"\x01")  # RPDO too short
    m.send(obj.RPDO1_BASE + 2, bytes(8))  # RPDO too long
    m.send(obj.SDO_RX_BASE + 3, b"\x40")  # SDO too short
    m.send(obj.NMT_COB_ID, b"\x01")  # NMT too short
    m.send(0x123, b"\x00")  # nobody's
    m.send(0x181, bytes(8))  # looks like our own TPDO1
    m.send(0x601, b"", is_remote_frame=True)
    m.send(0x1ABCDE, bytes(8), is_extended_id=True)
    m.bus.send(can.Message(arbitration_id=0x201, data=bytes(12), is_fd=True, is_extended_id=False))
    m.bus.send(can.Message(is_error_frame=True))
    for _ in range(400):  # garbage on random ids (no NMT: it could legally reset the nodes)
        cid = int(rng.integers(1, 0x800))
        m.send(cid, bytes(rng.integers(0, 256, int(rng.integers(0, 9))).astype(np.uint8)))
    m.pump()
    assert st.handler_errors == 0
    assert st.sync_malformed == 1 and st.remote_frames == 1 and st.extended_id == 1
    assert st.error_frames == 1 and st.too_long == 1
    assert st.unknown_id >= 1 and st.echoes >= 1
    assert sum(d.stats.rpdo_length_errors for d in m.emu.drives) >= 2
    assert m.emu.drives[0].stats.nmt_malformed == 1
    # Still alive: answers SDO and SYNC.
    assert m.sdo_read(1, obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402
    assert len(m.pos_vel(m.cycle(cw=0x0F))) == 3


def test_exceptions_in_a_handler_are_counted_not_fatal(master: RawMaster) -> None:
    m = master
    m.nmt(obj.NMT_START)

    class Boom:
        def attach(self, emulator):
            pass

        def rx(self, node_id, can_id, data, now, deliver):
            raise RuntimeError("tap bug")

        def tx(self, node_id, can_id, data, now, send):
            send(can_id, data)

    m.emu.set_tap(Boom())
    m.cycle(cw=0)
    assert m.emu.stats.handler_errors >= 1
    m.emu.set_tap(None)
    assert len(m.pos_vel(m.cycle(cw=0))) == 3


def test_threaded_start_stop_and_call_soon() -> None:
    ch = channel_name("thread")
    bus_m = can.Bus(interface="virtual", channel=ch)
    bus_e = can.Bus(interface="virtual", channel=ch)
    emu = DeltaEmulator(bus_e, EmulatorOptions(drive=DriveOptions(heartbeat_ms=10)))
    try:
        emu.start()
        with pytest.raises(EmulatorError, match="already running"):
            emu.start()
        emu.inject_fault(2, obj.EMCY_TEMPERATURE)
        deadline = time.monotonic() + 2.0
        got = None
        while time.monotonic() < deadline and got is None:
            msg = bus_m.recv(0.1)
            if msg is not None and msg.arbitration_id == obj.EMCY_BASE + 2:
                got = bytes(msg.data)
        assert got is not None and struct.unpack_from("<H", got)[0] == obj.EMCY_TEMPERATURE
        emu.stop()
        assert not emu.running
        while bus_m.recv(0.0) is not None:
            pass
        time.sleep(0.05)
        assert bus_m.recv(0.0) is None  # no heartbeat after stop: the timers are gone
    finally:
        emu.stop()
        bus_m.shutdown()
        bus_e.shutdown()


def test_bad_options_are_refused_with_clear_errors() -> None:
    with pytest.raises(OptionsError, match="3 node ids"):
        EmulatorOptions(node_ids=(1, 2))
    with pytest.raises(OptionsError, match="distinct"):
        EmulatorOptions(node_ids=(1, 1, 2))
    with pytest.raises(OptionsError, match="outside"):
        EmulatorOptions(node_ids=(1, 2, 128))
    with pytest.raises(OptionsError, match="timing"):
        EmulatorOptions(timing="fast")  # type: ignore[arg-type]
    with pytest.raises(OptionsError, match="period_s"):
        EmulatorOptions(period_s=0.0)
    with pytest.raises(OptionsError, match="initial_x_m"):
        DeltaEmulator(
            can.Bus(interface="virtual", channel=channel_name("bad")), EmulatorOptions(initial_x_m=(2, 0, 0))
        )
    with pytest.raises(OptionsError, match="sync_timeout_cycles"):
        DriveOptions(sync_timeout_cycles=0)
    with pytest.raises(EmulatorError, match="EmulatorOptions"):
        DeltaEmulator(can.Bus(interface="virtual", channel=channel_name("bad")), PlantOptions())  # type: ignore[arg-type]


def test_the_default_initial_pose_is_the_start_of_the_default_pick_and_place() -> None:
    start = PickAndPlace(DeltaParams(), 1.0).start_x
    assert EmulatorOptions().initial_x_m == pytest.approx(tuple(start), abs=1e-12)


@pytest.fixture(scope="module")
def fuzz_master():
    m = RawMaster(tag="fuzz")
    m.bring_up()
    yield m
    m.close()


@settings(max_examples=300, deadline=None)
@given(
    frames=st.lists(
        st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8), st.booleans()),
        min_size=1,
        max_size=30,
    )
)
def test_any_classic_frame_sequence_never_breaks_the_emulator(fuzz_master, frames) -> None:
    m = fuzz_master
    m.nmt(obj.NMT_START)  # operational: the RPDO handlers are live too
    for cid, data, rtr in frames:
        m.send(cid, b"" if rtr else data, is_remote_frame=rtr)
    m.pump()
    assert m.emu.stats.handler_errors == 0
    # NMT frames in the mix may legally reset or stop the nodes; either way the emulator
    # still answers a reset-communication and an SDO read afterwards.
    m.nmt(obj.NMT_RESET_COMMUNICATION)
    assert m.sdo_read(2, obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402


def test_holding_brakes_hold_the_robot_while_a_drive_is_not_enabled() -> None:
    m = RawMaster(EmulatorOptions(), record=True)
    try:
        m.nmt(obj.NMT_START)
        q0 = m.emu.q_true.copy()
        for _ in range(50):
            m.cycle(cw=0)  # switch on disabled: no torque, brakes on
        assert np.array_equal(m.emu.q_true, q0)
    finally:
        m.close()
    m = RawMaster(EmulatorOptions(holding_brakes=False), record=True)
    try:
        m.nmt(obj.NMT_START)
        q0 = m.emu.q_true.copy()
        for _ in range(50):
            m.cycle(cw=0)
        assert np.abs(m.emu.q_true - q0).max() > 1e-4  # the arms fall under gravity
    finally:
        m.close()


def test_torque_actual_lags_the_command_with_a_current_loop() -> None:
    # A current loop of 5 ms: 0x6077 reports the motor's torque, which lags the command
    # (real drives do); the plant integrates that same lagged torque.
    m = RawMaster(EmulatorOptions(plant=PlantOptions(current_loop_lag_s=5e-3)))
    try:
        m.bring_up()
        for node in m.nodes:
            m.sdo_write(node, obj.MAX_TORQUE, 0, 1500, 2)
        reported = []
        for _ in range(30):
            m.cycle((1000, -1000, 500))
            reported.append([m.sdo_read(n, obj.TORQUE_ACTUAL_VALUE, signed=True) for n in m.nodes])
            actual = m.emu.plant.tau_actual_nm  # [N m]; 1 per mille = 0.01 N m here
            assert reported[-1] == [round(a / 0.01) for a in actual]
        first = next(r for r in reported if r[0] != 0)
        assert 0 < first[0] < 1000 and -1000 < first[1] < 0 and 0 < first[2] < 500  # not a step
        j1 = [r[0] for r in reported]
        assert all(b >= a for a, b in itertools.pairwise(j1))  # rises monotonically
        assert 950 < j1[-1] <= 1000  # ~6 time constants later: nearly there
    finally:
        m.close()
