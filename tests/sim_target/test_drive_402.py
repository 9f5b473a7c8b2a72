"""The emulated drive's CiA 402 behaviour, bus-less: state machine reactions (table-driven),
quick stop option codes, fault and fault reset, torque gating and saturation, EMCY and the
error objects."""

from __future__ import annotations

import itertools
import struct

import pytest

from drivers import cia402
from drivers import objects as obj
from drivers.cia402 import Command, State
from sim_target.drive import error_register_bits

from ._harness import Harness, SdoAbortError

S = State
C = Command
EMCY1 = obj.EMCY_BASE + 1
TPDO2 = obj.TPDO2_BASE + 1
STABLE_STATES = (
    S.SWITCH_ON_DISABLED,
    S.READY_TO_SWITCH_ON,
    S.SWITCHED_ON,
    S.OPERATION_ENABLED,
    S.QUICK_STOP_ACTIVE,
    S.FAULT,
)


def _harness_in(state: S) -> Harness:
    # Quick stop option 6 stays in Quick stop active, so every command can be tried there.
    h = Harness()
    h.write(obj.QUICK_STOP_OPTION_CODE, 0, 6, 2, signed=True)
    h.walk(state)
    return h


@pytest.mark.parametrize(("state", "command"), list(itertools.product(STABLE_STATES, list(Command))))
def test_every_state_command_pair_reacts_as_the_table_says(state: S, command: C) -> None:
    h = _harness_in(state)
    if state is S.FAULT:
        h.cw(0)  # make bit 7 low first, so a fault reset is an edge
        assert h.drive.state is S.FAULT
    h.cw(cia402.controlword_for(command))
    if state is S.FAULT:
        expected = S.SWITCH_ON_DISABLED if command is C.FAULT_RESET else S.FAULT
    else:
        # Ready to switch on + enable operation takes transition 3 first (then 4 at the next
        # evaluation); disable operation has the coding of switch on.
        cmd = C.SWITCH_ON if command is C.DISABLE_OPERATION else command
        expected = cia402.DRIVE_REACTIONS.get((state, cmd), state)
        if command is C.FAULT_RESET:
            expected = state  # bit 7 outside Fault: no command
    assert h.drive.state is expected, (state, command)
    # The statusword reports the state, both on SDO and on the event TPDO2.
    assert cia402.decode_state(h.read(obj.STATUSWORD)) is expected
    assert cia402.decode_state(h.drive.statusword) is expected


def test_every_drive_reaction_is_counted_with_its_transition_number() -> None:
    for (state, command), nxt in cia402.DRIVE_REACTIONS.items():
        h = _harness_in(state)
        before = dict(h.drive.stats.transitions)
        h.cw(cia402.controlword_for(command))
        assert h.drive.state is nxt
        new = {k: v - before.get(k, 0) for k, v in h.drive.stats.transitions.items() if v != before.get(k, 0)}
        expected_num = cia402.TRANSITIONS.get((state, nxt), (None, None))[1]
        if expected_num is None:  # quick stop from Ready to switch on / Switched on
            expected_num = {S.READY_TO_SWITCH_ON: 7, S.SWITCHED_ON: 10}[state]
        assert new == {expected_num: 1}, (state, command, new)


def test_enable_operation_level_walks_3_then_4_at_the_next_evaluation() -> None:
    h = Harness()
    h.start()
    h.walk(S.READY_TO_SWITCH_ON)
    h.rpdo1(0, 0x000F)  # synchronous RPDO: actuated at the SYNC
    assert h.drive.state is S.READY_TO_SWITCH_ON
    h.sync()
    assert h.drive.state is S.SWITCHED_ON
    h.rpdo1(0, 0x000F)
    h.sync()
    assert h.drive.state is S.OPERATION_ENABLED
    assert h.drive.stats.transitions[3] == 1 and h.drive.stats.transitions[4] == 1


def test_statusword_bits_voltage_remote_and_drive_follows_target() -> None:
    h = Harness()
    assert h.drive.statusword == 0x0240  # Switch on disabled + remote
    h.walk(S.READY_TO_SWITCH_ON)
    assert h.drive.statusword == 0x0231  # + voltage enabled
    h.walk(S.OPERATION_ENABLED)
    assert h.drive.statusword == 0x0237  # no mode: bit 12 clear
    h.mode(10)
    assert h.drive.statusword == 0x1237  # cyclic synchronous torque: drive follows the target


# --------------------------------------------------------------------------- torque
def _operating(h: Harness, mode: int = 10) -> None:
    h.mode(mode)
    h.start()
    h.walk(S.OPERATION_ENABLED)


def test_torque_only_in_operation_enabled_and_mode_10() -> None:
    h = Harness()
    h.start()
    h.write(obj.TARGET_TORQUE, 0, 500, 2, signed=True)
    for state in (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
        h.walk(state)
        h.sync()
        assert h.drive.tau_applied_nm == 0.0, state
    h.walk(S.OPERATION_ENABLED)
    h.sync()
    assert h.read(obj.MODES_OF_OPERATION_DISPLAY) == 0
    assert h.drive.tau_applied_nm == 0.0  # Operation enabled but no mode
    h.mode(10)
    assert h.read(obj.MODES_OF_OPERATION_DISPLAY) == 10  # 0x6061 mirrors 0x6060
    assert h.drive.tau_applied_nm == pytest.approx(5.0)  # 500 per mille of 10 N m
    assert h.read(obj.TORQUE_ACTUAL_VALUE, signed=True) == 500
    h.mode(0)
    assert h.drive.tau_applied_nm == 0.0
    h.mode(10)
    h.cw(cia402.controlword_for(C.DISABLE_OPERATION))
    assert h.drive.state is S.SWITCHED_ON and h.drive.tau_applied_nm == 0.0


def test_unsupported_mode_is_refused_with_an_sdo_abort() -> None:
    h = Harness()
    for mode in (1, 4, 8, 9, -1):
        with pytest.raises(SdoAbortError) as exc:
            h.mode(mode)
        assert exc.value.code == 0x0609_0030
    assert h.read(obj.MODES_OF_OPERATION_DISPLAY) == 0


@pytest.mark.parametrize(
    ("target", "limit", "applied"), [(3000, 2300, 2300), (-3000, 2300, -2300), (400, 300, 300)]
)
def test_saturation_at_max_torque(target: int, limit: int, applied: int) -> None:
    h = Harness()
    _operating(h)
    h.write(obj.MAX_TORQUE, 0, limit, 2)
    h.rpdo1(target, 0x000F)
    h.sync()
    assert h.drive.torque_actual_permille == applied
    assert h.drive.tau_applied_nm == pytest.approx(applied * 0.01)
    assert h.drive.statusword & cia402.SW_INTERNAL_LIMIT_ACTIVE
    h.rpdo1(limit - 1, 0x000F)
    h.sync()
    assert h.drive.torque_actual_permille == limit - 1
    assert not h.drive.statusword & cia402.SW_INTERNAL_LIMIT_ACTIVE


def test_synchronous_rpdo_torque_is_actuated_at_the_next_sync() -> None:
    h = Harness()
    _operating(h)
    h.sync()
    h.rpdo1(700, 0x000F)
    assert h.drive.tau_applied_nm == 0.0  # latched, not yet actuated
    h.sync()
    assert h.drive.tau_applied_nm == pytest.approx(7.0)
    h.rpdo1(-100, 0x000F)
    h.rpdo1(-200, 0x000F)  # the last one before the SYNC wins
    h.sync()
    assert h.drive.tau_applied_nm == pytest.approx(-2.0)
    # Torque changes at a SYNC do not call the between-SYNC hook (the plant is integrated
    # at the SYNC anyway); an SDO torque write between SYNCs does.
    assert h.torque_hook_calls == []
    h.write(obj.TARGET_TORQUE, 0, 100, 2, signed=True)
    assert h.torque_hook_calls == [h.t]


# --------------------------------------------------------------------------- quick stop
def test_quick_stop_code_0_disables_at_once() -> None:
    h = Harness()
    h.write(obj.QUICK_STOP_OPTION_CODE, 0, 0, 2, signed=True)
    _operating(h)
    h.rpdo1(500, 0x000F)
    h.sync()
    h.cw(cia402.controlword_for(C.QUICK_STOP))
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.tau_applied_nm == 0.0
    assert h.drive.stats.transitions[11] == 1 and h.drive.stats.transitions[12] == 1


def test_quick_stop_code_2_brakes_then_disables_at_standstill() -> None:
    h = Harness(quick_stop_damping_nm_s=2.0, quick_stop_standstill_rad_s=0.05)
    _operating(h)
    cps = 1.0 / h.drive.rad_per_count
    h.sync(vel=round(3.0 * cps))  # 3 rad/s
    h.cw(cia402.controlword_for(C.QUICK_STOP))
    assert h.drive.state is S.QUICK_STOP_ACTIVE
    assert h.drive.tau_applied_nm == pytest.approx(-6.0, abs=0.01)  # -2 N m s * 3 rad/s
    h.sync(vel=round(-20.0 * cps))  # fast the other way: braking saturates at 0x6072
    assert h.drive.tau_applied_nm == pytest.approx(23.0)
    h.sync(vel=round(0.04 * cps))  # below the standstill speed: transition 12
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.tau_applied_nm == 0.0


def test_quick_stop_code_1_uses_half_the_torque() -> None:
    h = Harness()
    h.write(obj.QUICK_STOP_OPTION_CODE, 0, 1, 2, signed=True)
    _operating(h)
    h.sync(vel=round(-50.0 / h.drive.rad_per_count))
    h.cw(cia402.controlword_for(C.QUICK_STOP))
    assert h.drive.tau_applied_nm == pytest.approx(11.5)


def test_quick_stop_codes_1_to_4_end_on_the_timeout() -> None:
    h = Harness(quick_stop_timeout_s=0.2)
    _operating(h)
    h.sync(vel=round(3.0 / h.drive.rad_per_count))
    h.cw(cia402.controlword_for(C.QUICK_STOP))
    t0 = h.t
    h.advance(0.199)
    assert h.drive.state is S.QUICK_STOP_ACTIVE
    h.advance(0.002)
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.times(TPDO2)[-1] == pytest.approx(t0 + 0.2)


def test_quick_stop_code_6_stays_and_can_be_enabled_again() -> None:
    h = Harness()
    h.write(obj.QUICK_STOP_OPTION_CODE, 0, 6, 2, signed=True)
    _operating(h)
    h.cw(cia402.controlword_for(C.QUICK_STOP))
    h.sync(vel=0)
    h.advance(5.0)
    assert h.drive.state is S.QUICK_STOP_ACTIVE  # at standstill, no timeout: it stays
    h.cw(cia402.controlword_for(C.ENABLE_OPERATION))  # transition 16
    assert h.drive.state is S.OPERATION_ENABLED


def test_quick_stop_option_code_range_is_checked() -> None:
    h = Harness()
    for bad in (-1, 9, 100):
        with pytest.raises(SdoAbortError) as exc:
            h.write(obj.QUICK_STOP_OPTION_CODE, 0, bad, 2, signed=True)
        assert exc.value.code == 0x0609_0030
    assert h.read(obj.QUICK_STOP_OPTION_CODE) == 2  # EDS default kept


# --------------------------------------------------------------------------- fault
def test_fault_reaction_emcy_error_objects_and_reset_edge() -> None:
    h = Harness()
    _operating(h)
    h.rpdo1(800, 0x000F)
    h.sync()
    assert h.drive.tau_applied_nm == pytest.approx(8.0)
    h.clear()
    h.drive.inject_fault(obj.EMCY_OVERCURRENT_DEVICE_OUTPUT, h.t, b"\x01\x02")
    # Fault reaction active, then Fault, each announced on TPDO2; torque off.
    states = [cia402.decode_state(struct.unpack("<H", f)[0]) for f in h.frames(TPDO2)]
    assert states == [S.FAULT_REACTION_ACTIVE, S.FAULT]
    assert h.drive.tau_applied_nm == 0.0
    assert h.drive.stats.transitions[13] == 1 and h.drive.stats.transitions[14] == 1
    # EMCY: code 0x2310 little-endian, register generic + current, manufacturer bytes.
    assert h.frames(EMCY1) == [bytes.fromhex("1023 03 0102000000".replace(" ", ""))]
    assert h.read(obj.ERROR_CODE) == 0x2310
    assert h.read(obj.ERROR_REGISTER) == 0x03
    assert h.read(obj.PREDEFINED_ERROR_FIELD, 0) == 1
    assert h.read(obj.PREDEFINED_ERROR_FIELD, 1) == 0x2310
    # Bit 7 held high before the fault is no edge: the drive stays in Fault.
    h.cw(0x0080)
    h.cw(0x0080)
    assert h.drive.state is S.SWITCH_ON_DISABLED  # 0x0F -> 0x80 was the edge
    assert h.frames(EMCY1)[-1] == bytes(8)  # error reset EMCY: code 0, register 0
    assert h.read(obj.ERROR_CODE) == 0 and h.read(obj.ERROR_REGISTER) == 0
    assert h.read(obj.PREDEFINED_ERROR_FIELD, 0) == 1  # the history stays


def test_fault_reset_needs_a_rising_edge() -> None:
    h = Harness()
    h.cw(0x0080)
    h.drive.inject_fault(obj.EMCY_GENERIC, h.t)
    h.cw(0x0080)  # still high: no edge
    assert h.drive.state is S.FAULT
    h.cw(0x0000)
    assert h.drive.state is S.FAULT
    h.cw(0x0080)
    assert h.drive.state is S.SWITCH_ON_DISABLED


def test_error_history_keeps_the_newest_eight_and_clears_on_zero() -> None:
    h = Harness()
    codes = [0x1000 + i for i in range(10)]
    for c in codes:
        h.drive.inject_fault(c, h.t)
    assert h.read(obj.PREDEFINED_ERROR_FIELD, 0) == 8
    assert [h.read(obj.PREDEFINED_ERROR_FIELD, k) for k in range(1, 9)] == codes[::-1][:8]
    with pytest.raises(SdoAbortError) as exc:
        h.write(obj.PREDEFINED_ERROR_FIELD, 0, 3, 1)
    assert exc.value.code == 0x0609_0030
    h.write(obj.PREDEFINED_ERROR_FIELD, 0, 0, 1)
    assert h.read(obj.PREDEFINED_ERROR_FIELD, 0) == 0
    assert h.drive.error_history == []


@pytest.mark.parametrize(
    ("code", "register"),
    [
        (obj.EMCY_GENERIC, 0x01),
        (obj.EMCY_OVERCURRENT_DEVICE_OUTPUT, 0x03),
        (obj.EMCY_DC_LINK_UNDER_VOLTAGE, 0x05),
        (obj.EMCY_TEMPERATURE, 0x09),
        (obj.EMCY_RPDO_TIMEOUT, 0x11),
        (obj.EMCY_SYNC_ERROR, 0x11),
        (obj.EMCY_FOLLOWING_ERROR, 0x21),
        (obj.EMCY_SOFTWARE_POSITION_LIMIT, 0x81),
    ],
)
def test_error_register_bits(code: int, register: int) -> None:
    assert error_register_bits(code) == register


def test_inject_fault_rejects_a_bad_code() -> None:
    h = Harness()
    with pytest.raises(ValueError, match=r"0x0001\.\.0xFFFF"):
        h.drive.inject_fault(0, h.t)
    with pytest.raises(ValueError):
        h.drive.inject_fault(0x10000, h.t)
