"""The emulated drive's communication side, bus-less: NMT states and commands, heartbeat,
PDO parameters written over SDO and honoured, SYNC-loss / RPDO-timeout / position-limit
monitoring, malformed frames."""

from __future__ import annotations

import itertools
import struct

import pytest

from drivers import cia402
from drivers import objects as obj
from drivers.cia402 import State
from sim_target.drive import NmtState

from ._harness import Harness, SdoAbortError

S = State
N = 1
HB = obj.HEARTBEAT_BASE + N
EMCY = obj.EMCY_BASE + N
TPDO1 = obj.TPDO1_BASE + N
TPDO2 = obj.TPDO2_BASE + N
SDO_TX = obj.SDO_TX_BASE + N


def _enabled(h: Harness) -> None:
    h.mode(10)
    h.start()
    h.walk(S.OPERATION_ENABLED)


def _emcy_codes(h: Harness) -> list[int]:
    return [struct.unpack_from("<H", f)[0] for f in h.frames(EMCY)]


# --------------------------------------------------------------------------- NMT
def test_boot_up_then_pre_operational_and_heartbeat_at_the_configured_rate() -> None:
    h = Harness(heartbeat_ms=20)
    assert h.frames(HB) == [b"\x00"]  # boot-up
    assert h.drive.nmt_state == NmtState.PRE_OPERATIONAL
    h.advance(0.2)
    beats = h.times(HB)[1:]
    assert len(beats) == 10
    assert all(b - a == pytest.approx(0.020) for a, b in itertools.pairwise(beats))
    assert set(h.frames(HB)[1:]) == {bytes((obj.HB_PRE_OPERATIONAL,))}
    h.write(obj.PRODUCER_HEARTBEAT_TIME, 0, 50, 2)  # the master changes it
    h.clear()
    h.advance(0.501)
    assert len(h.frames(HB)) == 10
    h.write(obj.PRODUCER_HEARTBEAT_TIME, 0, 0, 2)  # 0: off
    h.clear()
    h.advance(0.5)
    assert h.frames(HB) == []


@pytest.mark.parametrize(
    ("command", "state_byte"),
    [(obj.NMT_START, obj.HB_OPERATIONAL), (obj.NMT_STOP, obj.HB_STOPPED)],
)
def test_heartbeat_reports_the_nmt_state(command: int, state_byte: int) -> None:
    h = Harness(heartbeat_ms=10)
    h.nmt(command)
    h.clear()
    h.advance(0.0101)
    assert h.frames(HB)[-1] == bytes((state_byte,))


def test_nmt_commands_to_this_node_to_all_and_to_another() -> None:
    h = Harness()
    d = h.drive
    h.nmt(obj.NMT_START, node=2)
    assert d.nmt_state == NmtState.PRE_OPERATIONAL  # not for us
    h.nmt(obj.NMT_START, node=0)
    assert d.nmt_state == NmtState.OPERATIONAL
    h.nmt(obj.NMT_STOP)
    assert d.nmt_state == NmtState.STOPPED
    h.clear()
    d.on_sdo(bytes.fromhex("4000100000000000"), h.t)  # no SDO in stopped
    assert h.frames(SDO_TX) == []
    h.nmt(obj.NMT_ENTER_PRE_OPERATIONAL)
    assert d.nmt_state == NmtState.PRE_OPERATIONAL
    assert h.read(obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402
    h.nmt(0x7E)  # not a command
    assert d.stats.nmt_unknown == 1 and d.nmt_state == NmtState.PRE_OPERATIONAL


def test_pdos_only_in_operational() -> None:
    h = Harness()
    h.mode(10)
    h.walk(S.OPERATION_ENABLED)
    h.rx(obj.RPDO1_BASE + N, struct.pack("<hH", 100, 0x0F))  # pre-operational: no RPDO consumer
    h.sync(pos=5, vel=6)
    assert h.frames(TPDO1) == []
    assert h.drive.target_torque_permille == 0
    h.start()
    h.rpdo1(100, 0x0F)
    h.sync(pos=5, vel=6)
    assert h.frames(TPDO1) == [struct.pack("<ii", 5, 6)]
    assert h.drive.tau_applied_nm == pytest.approx(1.0)


def test_event_tpdo_goes_out_on_entering_operational() -> None:
    h = Harness()
    h.clear()
    h.start()
    assert h.frames(TPDO2) == [struct.pack("<H", 0x0240)]


def test_leaving_operational_while_enabled_is_a_communication_fault() -> None:
    h = Harness()
    _enabled(h)
    h.rpdo1(300, 0x0F)
    h.sync()
    h.clear()
    h.nmt(obj.NMT_ENTER_PRE_OPERATIONAL)
    assert h.drive.state is S.FAULT
    assert h.drive.tau_applied_nm == 0.0
    assert _emcy_codes(h) == [obj.EMCY_COMMUNICATION]
    assert h.torque_hook_calls  # the plant is told before the torque goes


def test_reset_node_restores_power_on_values_and_boots() -> None:
    h = Harness(heartbeat_ms=100)
    _enabled(h)
    h.write(obj.PRODUCER_HEARTBEAT_TIME, 0, 10, 2)
    h.write(obj.MAX_TORQUE, 0, 1000, 2)
    h.drive.inject_fault(obj.EMCY_GENERIC, h.t)
    h.clear()
    h.nmt(obj.NMT_RESET_NODE)
    assert h.frames(HB) == [b"\x00"]
    d = h.drive
    assert d.nmt_state == NmtState.PRE_OPERATIONAL and d.state is S.SWITCH_ON_DISABLED
    assert h.read(obj.PRODUCER_HEARTBEAT_TIME) == 100
    assert h.read(obj.MAX_TORQUE) == 2300
    assert h.read(obj.MODES_OF_OPERATION_DISPLAY) == 0
    assert h.read(obj.ERROR_REGISTER) == 0 and h.read(obj.PREDEFINED_ERROR_FIELD) == 0


def test_reset_communication_keeps_the_application_values() -> None:
    h = Harness(heartbeat_ms=100)
    h.write(obj.PRODUCER_HEARTBEAT_TIME, 0, 10, 2)
    h.write(obj.MAX_TORQUE, 0, 1000, 2)
    h.mode(10)
    h.write(obj.RPDO_COMM_BASE, 1, 0x8000_0201, 4)
    h.clear()
    h.nmt(obj.NMT_RESET_COMMUNICATION)
    assert h.frames(HB) == [b"\x00"]
    assert h.read(obj.PRODUCER_HEARTBEAT_TIME) == 100
    assert h.read(obj.RPDO_COMM_BASE, 1) == 0x201  # PDO parameters back to the EDS
    assert h.read(obj.MAX_TORQUE) == 1000
    assert h.read(obj.MODES_OF_OPERATION_DISPLAY) == 10


# --------------------------------------------------------------------------- PDO mapping
def _map(h: Harness, comm: int, mapping: int, cob: int, trans: int, entries: list[int]) -> None:
    """What a master does (canopen's PdoMap.save order): disable, type, empty, entries, count,
    enable."""
    h.write(comm, 1, cob | obj.PDO_COB_ID_INVALID, 4)
    h.write(comm, 2, trans, 1)
    h.write(mapping, 0, 0, 1)
    for k, e in enumerate(entries, 1):
        h.write(mapping, k, e, 4)
    h.write(mapping, 0, len(entries), 1)
    h.write(comm, 1, cob, 4)


@pytest.mark.parametrize("slot", [0, 1, 2])
def test_shared_torque_rpdo_with_dummy_entries_each_drive_takes_its_slot(slot: int) -> None:
    h = Harness()
    entries = [0x0003_0010] * 3
    entries[slot] = 0x6071_0010
    _map(h, obj.RPDO_COMM_BASE, obj.RPDO_MAP_BASE, obj.SHARED_TORQUE_COB_ID, 1, entries)
    _map(h, obj.RPDO_COMM_BASE + 1, obj.RPDO_MAP_BASE + 1, obj.RPDO2_BASE + N, 255, [0x6040_0010])
    _enabled(h)
    assert h.drive.rx_table().keys() >= {obj.SHARED_TORQUE_COB_ID, obj.RPDO2_BASE + N}
    torques = [111, -222, 333]
    h.rx(obj.SHARED_TORQUE_COB_ID, struct.pack("<hhh", *torques))
    h.sync()
    assert h.drive.torque_actual_permille == torques[slot]
    # The event RPDO2 controlword acts at once (quick stop, code 2 default).
    h.rx(obj.RPDO2_BASE + N, struct.pack("<H", 0x0002))
    assert h.drive.state is S.QUICK_STOP_ACTIVE


def test_tpdo_remapped_and_sent_every_second_sync() -> None:
    h = Harness()
    _map(h, obj.TPDO_COMM_BASE, obj.TPDO_MAP_BASE, TPDO1, 2, [0x6064_0020, 0x6041_0010, 0x6077_0010])
    _enabled(h)
    h.rpdo1(-5, 0x0F)
    for _ in range(4):
        h.sync(pos=-7)
    frames = h.frames(TPDO1)
    assert len(frames) == 2
    assert struct.unpack("<iHh", frames[-1]) == (-7, 0x1237, -5)


def test_tpdo_type_0_is_sent_at_a_sync_only_when_changed() -> None:
    h = Harness()
    _map(h, obj.TPDO_COMM_BASE, obj.TPDO_MAP_BASE, TPDO1, 0, [0x6064_0020])
    h.start()
    for pos in (1, 1, 1, 2, 2, 3):
        h.sync(pos=pos)
    assert [struct.unpack("<i", f)[0] for f in h.frames(TPDO1)] == [1, 2, 3]


def test_statusword_tpdo_event_timer_and_inhibit_time() -> None:
    h = Harness()
    h.write(obj.TPDO_COMM_BASE + 1, 5, 30, 2)  # event timer 30 ms
    h.write(obj.TPDO_COMM_BASE + 1, 3, 50, 2)  # inhibit 5 ms
    h.start()
    h.clear()
    h.advance(0.095)
    assert len(h.frames(TPDO2)) == 3  # at 30, 60, 90 ms: no change, the event timer
    h.clear()
    t0 = h.t
    h.cw(0x06)  # -> Ready to switch on (changed: 0x0231)
    h.cw(0x07)  # -> Switched on 1 ms later, still inside the inhibit time
    assert h.frames(TPDO2) == [struct.pack("<H", 0x0231)]
    h.advance(0.006)
    assert h.frames(TPDO2)[-1] == struct.pack("<H", 0x0233)
    assert h.times(TPDO2)[-1] == pytest.approx(t0 + 0.005)


@pytest.mark.parametrize(
    ("mapping", "sub", "value", "abort"),
    [
        (obj.RPDO_MAP_BASE, 1, 0x6072_0010, 0x0604_0041),  # not PDO-mappable
        (obj.RPDO_MAP_BASE, 1, 0x6041_0010, 0x0604_0041),  # read-only object in an RPDO
        (obj.RPDO_MAP_BASE, 1, 0x6071_0020, 0x0604_0041),  # wrong length
        (obj.TPDO_MAP_BASE, 1, 0x0003_0010, 0x0604_0041),  # dummy in a TPDO
        (obj.RPDO_MAP_BASE, 1, 0x1234_0010, 0x0604_0041),  # no such object
        (obj.RPDO_MAP_BASE, 0, 5, 0x0609_0030),  # more entries than the record has
    ],
)
def test_bad_mapping_writes_are_aborted(mapping: int, sub: int, value: int, abort: int) -> None:
    h = Harness()
    h.open_map(mapping)
    with pytest.raises(SdoAbortError) as exc:
        h.write(mapping, sub, value, 4 if sub else 1)
    assert exc.value.code == abort


def test_mapping_entries_only_while_the_map_is_empty_and_at_most_64_bits() -> None:
    h = Harness()
    h.write(obj.TPDO_COMM_BASE, 1, TPDO1 | obj.PDO_COB_ID_INVALID, 4)
    with pytest.raises(SdoAbortError) as exc:
        h.write(obj.TPDO_MAP_BASE, 1, 0x6041_0010, 4)  # sub 0 is still 2
    assert exc.value.code == 0x0609_0030
    h.write(obj.TPDO_MAP_BASE, 0, 0, 1)
    for k, e in enumerate([0x6064_0020, 0x606C_0020, 0x6041_0010], 1):
        h.write(obj.TPDO_MAP_BASE, k, e, 4)
    with pytest.raises(SdoAbortError) as exc:
        h.write(obj.TPDO_MAP_BASE, 0, 3, 1)  # 80 bits
    assert exc.value.code == 0x0604_0042


@pytest.mark.parametrize(
    "mapping", [obj.RPDO_MAP_BASE, obj.RPDO_MAP_BASE + 1, obj.TPDO_MAP_BASE, obj.TPDO_MAP_BASE + 1]
)
def test_a_valid_pdo_keeps_its_mapping(mapping: int) -> None:
    """CiA 301 re-mapping: count and entries only while the PDO is invalid (COB-ID bit 31);
    each step out of order is aborted with 0x06090030 and changes nothing."""
    h = Harness()
    comm = mapping - 0x200
    cob = h.read(comm, obj.PDO_COMM_COB_ID)
    before = [h.read(mapping, k) for k in range(h.read(mapping, 0) + 1)]
    # Make it valid whatever the EDS says (RPDO2/TPDO2 may ship invalid).
    h.write(comm, obj.PDO_COMM_COB_ID, cob & ~obj.PDO_COB_ID_INVALID & 0xFFFF_FFFF, 4)
    for sub, value, size in [(0, 0, 1), (0, 1, 1), (1, 0x6041_0010, 4), (1, 0, 4)]:
        with pytest.raises(SdoAbortError) as exc:
            h.write(mapping, sub, value, size)
        assert exc.value.code == 0x0609_0030, (sub, value)
    assert [h.read(mapping, k) for k in range(len(before))] == before
    # The same writes in the standard's order are taken.
    h.write(comm, obj.PDO_COMM_COB_ID, cob | obj.PDO_COB_ID_INVALID, 4)
    h.write(mapping, 0, 0, 1)
    h.write(mapping, 1, 0x6040_0010 if mapping < obj.TPDO_MAP_BASE else 0x6041_0010, 4)
    h.write(mapping, 0, 1, 1)
    assert h.read(mapping, 0) == 1


@pytest.mark.parametrize(
    ("request_hex", "multiplexer"),
    [
        ("a44160007f000000", (0x6041, 0)),  # block upload initiate, CRC, blksize 127, pst 0
        ("a00010007f080000", (0x1000, 0)),  # block upload initiate, pst 8
        ("c617100004000000", (0x1017, 0)),  # block download initiate, size indicated
        ("a300000000000000", (0, 0)),  # block upload start: no multiplexer in the frame
    ],
)
def test_block_transfers_are_aborted_with_unknown_command_specifier(
    request_hex: str, multiplexer: tuple[int, int]
) -> None:
    h = Harness()
    req = bytes.fromhex(request_hex)
    reply = h._sdo(req)
    assert reply == bytes((0x80,)) + struct.pack("<HBI", *multiplexer, 0x0504_0001)
    assert h.drive.stats.sdo_block_refused == 1


@pytest.mark.parametrize(
    ("index", "sub", "value", "size", "abort"),
    [
        (obj.MODES_OF_OPERATION, 0, 3, 1, 0x0609_0030),  # profile velocity: not emulated
        (obj.QUICK_STOP_OPTION_CODE, 0, 9, 2, 0x0609_0030),
        (obj.MAX_TORQUE, 0, 40_000, 2, 0x0609_0031),  # above INTEGER16 per mille
        (obj.RATED_TORQUE, 0, 0, 4, 0x0609_0032),
        (obj.POSITION_ENCODER_RESOLUTION, 1, 0, 4, 0x0609_0032),
        (obj.SYNC_COUNTER_OVERFLOW, 0, 1, 1, 0x0609_0030),
        (obj.COB_ID_SYNC, 0, 0x2000_0080, 4, 0x0609_0030),  # 29-bit id
        (obj.COB_ID_EMCY, 0, 0x2000_0081, 4, 0x0609_0030),
        (obj.PREDEFINED_ERROR_FIELD, 0, 1, 1, 0x0609_0030),  # only 0 clears it
        (obj.RPDO_COMM_BASE + 1, obj.PDO_COMM_TRANSMISSION_TYPE, 252, 1, 0x0609_0030),  # RPDO2
        (obj.TPDO_COMM_BASE + 1, obj.PDO_COMM_COB_ID, 0x0000_0000, 4, 0x0609_0030),  # TPDO2, id 0
        (obj.TPDO_MAP_BASE + 1, 1, 0x6041_0010, 4, 0x0609_0030),  # TPDO2 valid, map not emptied
        (obj.TPDO_MAP_BASE + 1, 0, 0, 1, 0x0609_0030),  # TPDO2 valid: its map cannot be emptied
        (obj.TPDO_COMM_BASE, obj.PDO_COMM_COB_ID, TPDO1 + 0x10, 4, 0x0609_0030),  # new id, still valid
    ],
)
def test_bad_parameter_writes_are_refused_and_leave_the_value(
    index: int, sub: int, value: int, size: int, abort: int
) -> None:
    h = Harness()
    before = h.read(index, sub)
    with pytest.raises(SdoAbortError) as exc:
        h.write(index, sub, value, size)
    assert exc.value.code == abort
    assert h.read(index, sub) == before


def test_emcy_cob_id_moves_and_disables_the_emergency_frame() -> None:
    h = Harness()
    h.write(obj.COB_ID_EMCY, 0, 0x0FF, 4)
    h.drive.inject_fault(obj.EMCY_GENERIC, h.t)
    assert len(h.frames(0x0FF)) == 1 and h.frames(EMCY) == []
    h.write(obj.COB_ID_EMCY, 0, obj.PDO_COB_ID_INVALID | EMCY, 4)  # bit 31: no EMCY
    h.drive.inject_fault(obj.EMCY_GENERIC, h.t)
    assert len(h.frames(0x0FF)) == 1 and h.frames(EMCY) == []
    assert h.drive.stats.faults == 2


@pytest.mark.parametrize(("index", "value"), [(obj.RPDO_COMM_BASE, 253), (obj.TPDO_COMM_BASE, 252)])
def test_unsupported_transmission_types_are_refused(index: int, value: int) -> None:
    h = Harness()
    with pytest.raises(SdoAbortError) as exc:
        h.write(index, 2, value, 1)
    assert exc.value.code == 0x0609_0030


def test_disabled_rpdo_is_not_consumed() -> None:
    h = Harness()
    h.write(obj.RPDO_COMM_BASE, 1, 0x8000_0201, 4)
    h.start()
    assert obj.RPDO1_BASE + N not in h.drive.rx_table()


# --------------------------------------------------------------------------- monitoring
def test_rpdo_timeout_faults_after_exactly_n_syncs_without_a_torque_rpdo() -> None:
    h = Harness(rpdo_timeout_cycles=5)
    _enabled(h)
    for _ in range(20):
        h.rpdo1(200, 0x0F)
        h.sync()
    for k in range(1, 5):
        h.sync()
        assert h.drive.state is S.OPERATION_ENABLED, k
    h.rpdo1(200, 0x0F)  # one arrives: the count starts again
    h.sync()
    for _ in range(4):
        h.sync()
    assert h.drive.state is S.OPERATION_ENABLED
    h.sync()  # the 5th in a row
    assert h.drive.state is S.FAULT
    assert _emcy_codes(h) == [obj.EMCY_RPDO_TIMEOUT]
    assert h.frames(EMCY)[-1][2] == 0x11  # generic + communication
    assert h.drive.tau_applied_nm == 0.0
    assert h.read(obj.ERROR_CODE) == obj.EMCY_RPDO_TIMEOUT


def test_sync_counter_gap_of_n_is_sync_loss() -> None:
    h = Harness(sync_timeout_cycles=4)
    h.write(obj.SYNC_COUNTER_OVERFLOW, 0, 10, 1)
    _enabled(h)
    c = 0

    def sync_skip(skip: int) -> None:
        nonlocal c
        c = (c + skip) % 10 + 1
        h.rpdo1(0, 0x0F)
        h.sync(counter=c, dt=1e-3 * (skip + 1))

    for _ in range(12):  # wraps 10 -> 1 on the way: no gap
        sync_skip(0)
    sync_skip(3)  # 3 lost: tolerated, counted
    assert h.drive.state is S.OPERATION_ENABLED and h.drive.stats.syncs_missed == 3
    sync_skip(4)
    assert h.drive.state is S.FAULT
    assert _emcy_codes(h) == [obj.EMCY_SYNC_ERROR]
    assert h.frames(EMCY)[-1][3] == 4  # lost SYNCs in the manufacturer field


def test_bad_sync_counter_overflow_is_refused() -> None:
    h = Harness()
    for bad in (1, 241):
        with pytest.raises(SdoAbortError):
            h.write(obj.SYNC_COUNTER_OVERFLOW, 0, bad, 1)


def test_realtime_sync_loss_after_n_communication_cycle_periods() -> None:
    h = Harness(lockstep=False, period_us=2000, sync_timeout_cycles=10)
    _enabled(h)
    for _ in range(5):
        h.rpdo1(100, 0x0F)
        h.sync(dt=0.002)
    t_last = h.t
    h.advance(0.0199)
    assert h.drive.state is S.OPERATION_ENABLED
    h.advance(0.0002)
    assert h.drive.state is S.FAULT
    assert _emcy_codes(h) == [obj.EMCY_SYNC_ERROR]
    assert h.times(EMCY)[-1] == pytest.approx(t_last + 0.020)
    assert h.torque_hook_calls[-1] == pytest.approx(t_last + 0.020)  # the plant catches up first


def test_realtime_sync_loss_is_armed_on_entering_operation_enabled() -> None:
    h = Harness(lockstep=False, period_us=1000, sync_timeout_cycles=10)
    _enabled(h)  # no SYNC at all since
    h.advance(0.011)
    assert h.drive.state is S.FAULT


def test_lockstep_sync_loss_uses_the_wall_clock_timeout() -> None:
    h = Harness(lockstep=True, lockstep_sync_timeout_s=0.5)
    _enabled(h)
    h.rpdo1(0, 0x0F)
    h.sync()
    h.advance(0.49)  # far more than 10 periods: a slow lockstep master is no fault
    assert h.drive.state is S.OPERATION_ENABLED
    h.advance(0.02)
    assert h.drive.state is S.FAULT


def test_no_monitoring_outside_operation_enabled_mode_10() -> None:
    h = Harness(lockstep=False, rpdo_timeout_cycles=2)
    h.start()
    h.walk(S.OPERATION_ENABLED)  # mode 0
    for _ in range(10):
        h.sync()
    h.advance(1.0)
    assert h.drive.state is S.OPERATION_ENABLED


@pytest.mark.parametrize(
    ("pos", "vel", "faults"),
    [
        (262_145, 10, True),  # beyond max, moving out
        (262_145, -10, False),  # beyond max, coming back in
        (262_145, 0, False),
        (-262_145, -1, True),
        (-262_145, 5, False),
        (262_144, 100, False),  # on the limit
    ],
)
def test_software_position_limit(pos: int, vel: int, faults: bool) -> None:
    h = Harness()
    _enabled(h)
    h.rpdo1(0, 0x0F)
    h.sync(pos=pos, vel=vel)
    assert (h.drive.state is S.FAULT) is faults
    if faults:
        assert _emcy_codes(h) == [obj.EMCY_SOFTWARE_POSITION_LIMIT]
        assert h.read(obj.ERROR_REGISTER) == 0x81


def test_position_limits_set_by_sdo_and_off_when_min_not_below_max() -> None:
    h = Harness()
    h.write(obj.SOFTWARE_POSITION_LIMIT, 1, -100, 4, signed=True)
    h.write(obj.SOFTWARE_POSITION_LIMIT, 2, 100, 4, signed=True)
    _enabled(h)
    h.rpdo1(0, 0x0F)
    h.sync(pos=101, vel=1)
    assert h.drive.state is S.FAULT
    h2 = Harness()
    h2.write(obj.SOFTWARE_POSITION_LIMIT, 1, 0, 4, signed=True)
    h2.write(obj.SOFTWARE_POSITION_LIMIT, 2, 0, 4, signed=True)
    _enabled(h2)
    h2.rpdo1(0, 0x0F)
    h2.sync(pos=10**9, vel=1000)
    assert h2.drive.state is S.OPERATION_ENABLED


# --------------------------------------------------------------------------- malformed
def test_malformed_frames_are_counted_and_change_nothing() -> None:
    h = Harness()
    _enabled(h)
    h.rpdo1(100, 0x0F)
    h.sync()
    d = h.drive
    before = (d.state, d.statusword, d.torque_actual_permille, d.nmt_state)
    h.clear()
    d.on_nmt(b"\x81", h.t)  # 1 byte
    d.on_nmt(b"\x81\x01\x00", h.t)  # 3 bytes
    d.on_sdo(b"\x40\x00\x10", h.t)  # short SDO
    d.on_sdo(b"", h.t)
    for bad in (b"", b"\x01\x02\x03", b"\x01\x02\x03\x04\x05"):
        h.rx(obj.RPDO1_BASE + N, bad)
    d.on_sync(b"\x01\x02", h.t)  # 2-byte SYNC
    assert (d.state, d.statusword, d.torque_actual_permille, d.nmt_state) == before
    assert d.stats.nmt_malformed == 2
    assert d.stats.sdo_malformed == 2
    assert d.stats.rpdo_length_errors == 3
    assert d.stats.syncs_ignored == 1
    assert h.sent == []


def test_garbage_sdo_requests_get_aborts_not_exceptions() -> None:
    h = Harness()
    import random

    rng = random.Random(7)
    for _ in range(300):
        h.drive.on_sdo(bytes(rng.randrange(256) for _ in range(8)), h.t)
    assert h.drive.stats.sdo_requests == 300
    replies = h.frames(SDO_TX)
    assert len(replies) >= 250  # nearly every request is answered (abort or data)
    assert h.read(obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402  # still serving


def test_statusword_decodes_for_the_master_tables() -> None:
    # The words the drive reports are the ones the master's decoder recognises.
    h = Harness()
    seen = set()
    for target in (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED):
        h.walk(target)
        seen.add(cia402.decode_state(h.drive.statusword))
    assert seen == {S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED}


# --------------------------------------------------------------------------- canopen glue
def test_heartbeat_writes_reach_the_library_and_only_the_drive_sends_heartbeats() -> None:
    # The library's NMT slave starts a heartbeat task of its own on a 0x1017 write; the
    # drive's network hands it one that sends nothing, so the beats are the drive's alone.
    h = Harness(heartbeat_ms=0)
    h.clear()
    h.write(obj.PRODUCER_HEARTBEAT_TIME, 0, 10, 2)
    assert h.read(obj.PRODUCER_HEARTBEAT_TIME) == 10
    h.advance(0.1001)
    assert h.frames(HB) == [bytes((obj.HB_PRE_OPERATIONAL,))] * 10
    h.write(obj.PRODUCER_HEARTBEAT_TIME, 0, 0, 2)
    h.clear()
    h.advance(0.1)
    assert h.frames(HB) == []
    assert h.drive.stats.sdo_errors == 0


def test_the_drives_network_refuses_periodic_frames_other_than_the_heartbeat() -> None:
    network = Harness().drive.local_node.network
    with pytest.raises(RuntimeError, match="0x181 refused"):
        network.send_periodic(TPDO1, b"\x00", 0.01)
