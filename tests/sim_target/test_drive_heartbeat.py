"""The heartbeat consumer (CiA 301 0x1016) and the abort connection option code (CiA 402
0x6007) of one emulated drive, in the bus-less harness: time is moved by hand, so the
moment of the EMCY is exact."""

from __future__ import annotations

import struct

import pytest

from drivers import objects as obj
from drivers.cia402 import State

from ._harness import Harness, SdoAbortError

S = State
N = 1
EMCY = obj.EMCY_BASE + N
MASTER = 0x7F
MASTER_HB = obj.HEARTBEAT_BASE + MASTER


def _entry(node: int, ms: int) -> int:
    return (node << 16) | ms


def _armed(code: int, ms: int = 50) -> Harness:
    """A drive in Operation enabled (mode 10) that monitors node 0x7F every `ms` (lockstep,
    whose floor on the consumer time is set below it)."""
    h = Harness(lockstep_heartbeat_timeout_s=0.01)
    h.write(obj.CONSUMER_HEARTBEAT_TIME, 1, _entry(MASTER, ms), 4)
    h.write(obj.ABORT_CONNECTION_OPTION_CODE, 0, code, 2, signed=True)
    h.start()
    h.walk(S.OPERATION_ENABLED)
    h.clear()
    return h


def _heartbeats(h: Harness, n: int, every_s: float = 0.02) -> float:
    for _ in range(n):
        h.rx(MASTER_HB, bytes((obj.HB_OPERATIONAL,)))
        last = h.t
        h.advance(every_s)
    return last


def _emcys(h: Harness) -> list[tuple[int, int, bytes, float]]:
    out = []
    for s in h.sent:
        if s.can_id == EMCY:
            code, reg = struct.unpack_from("<HB", s.data)
            out.append((code, reg, s.data[3:], s.t))
    return out


@pytest.mark.parametrize(
    ("code", "state"),
    [
        (obj.ABORT_CONNECTION_FAULT, S.FAULT),
        (obj.ABORT_CONNECTION_DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
        (obj.ABORT_CONNECTION_QUICK_STOP, S.QUICK_STOP_ACTIVE),
        (obj.ABORT_CONNECTION_NO_ACTION, S.OPERATION_ENABLED),
    ],
)
def test_a_lost_heartbeat_sends_emcy_8130_at_its_time_and_reacts_as_6007_says(
    code: int, state: State
) -> None:
    h = _armed(code)
    last = _heartbeats(h, 10)  # every 20 ms, 50 ms allowed: no loss
    assert _emcys(h) == []
    h.advance(0.050 - (h.t - last) - 1e-6)
    assert _emcys(h) == []  # just before last + 50 ms
    h.advance(2e-6)
    emcys = _emcys(h)
    assert len(emcys) == 1
    emcy_code, register, info, t = emcys[0]
    assert emcy_code == obj.EMCY_HEARTBEAT_ERROR and register & 0x10  # bit 4: communication
    assert info[0] == MASTER and t == pytest.approx(last + 0.050, abs=1e-9)
    assert h.drive.state is state
    assert h.drive.stats.heartbeat_losses == 1
    if state is not S.OPERATION_ENABLED:
        assert h.drive.tau_applied_nm == 0.0 or state is S.QUICK_STOP_ACTIVE
    assert h.read(obj.PREDEFINED_ERROR_FIELD, 1) == obj.EMCY_HEARTBEAT_ERROR


def test_quick_stop_reaction_ends_in_switch_on_disabled_and_the_same_controlword_does_not_re_enable() -> None:
    h = _armed(obj.ABORT_CONNECTION_QUICK_STOP)
    _heartbeats(h, 2)
    h.advance(0.1)
    assert h.drive.state is S.QUICK_STOP_ACTIVE
    h.rpdo1(0, 0x0F)  # a stale master's enable-operation level (transition 16 if it were taken)
    h.sync(vel=0)  # standstill: 0x605A = 2 ends the quick stop
    assert h.drive.state is S.SWITCH_ON_DISABLED
    h.sync(vel=0)
    assert h.drive.state is S.SWITCH_ON_DISABLED


def test_monitoring_starts_at_the_first_heartbeat_and_resumes_after_a_loss() -> None:
    h = _armed(obj.ABORT_CONNECTION_NO_ACTION)
    h.advance(1.0)  # no heartbeat from node 0x7F since the entry was written: not monitored
    assert _emcys(h) == []
    _heartbeats(h, 1)
    h.advance(0.1)
    assert len(_emcys(h)) == 1  # lost once, reported once
    h.advance(1.0)
    assert len(_emcys(h)) == 1
    assert h.read(obj.ERROR_CODE) == obj.EMCY_HEARTBEAT_ERROR and h.read(obj.ERROR_REGISTER) & 0x10
    _heartbeats(h, 1)  # back: the error is over (error reset EMCY), monitored again
    assert [c for c, *_ in _emcys(h)] == [obj.EMCY_HEARTBEAT_ERROR, obj.EMCY_NO_ERROR]
    assert h.read(obj.ERROR_CODE) == 0 and h.read(obj.ERROR_REGISTER) == 0
    h.advance(0.1)
    hb_error, reset = obj.EMCY_HEARTBEAT_ERROR, obj.EMCY_NO_ERROR
    assert [c for c, *_ in _emcys(h)] == [hb_error, reset, hb_error]  # lost again
    assert h.drive.stats.heartbeats_consumed == 2


def test_a_heartbeat_fault_stays_until_the_master_resets_it() -> None:
    h = _armed(obj.ABORT_CONNECTION_FAULT)
    _heartbeats(h, 1)
    h.advance(0.1)
    _heartbeats(h, 1)
    assert [c for c, *_ in _emcys(h)] == [obj.EMCY_HEARTBEAT_ERROR]
    assert h.drive.state is S.FAULT and h.read(obj.ERROR_CODE) == obj.EMCY_HEARTBEAT_ERROR


def test_time_zero_or_another_node_is_not_monitored_and_rewriting_restarts() -> None:
    h = _armed(obj.ABORT_CONNECTION_FAULT)
    h.rx(obj.HEARTBEAT_BASE + 5, bytes((obj.HB_OPERATIONAL,)))  # not a monitored producer
    _heartbeats(h, 1)
    h.write(obj.CONSUMER_HEARTBEAT_TIME, 1, _entry(MASTER, 0), 4)  # off
    h.advance(0.5)
    assert _emcys(h) == [] and h.drive.state is S.OPERATION_ENABLED
    h.write(obj.CONSUMER_HEARTBEAT_TIME, 1, _entry(MASTER, 30), 4)
    last = _heartbeats(h, 1)
    h.advance(0.1)
    assert [(c, t) for c, _, _, t in _emcys(h)] == [(obj.EMCY_HEARTBEAT_ERROR, pytest.approx(last + 0.030))]
    assert h.drive.state is S.FAULT


@pytest.mark.parametrize(
    ("index", "sub", "value", "size", "abort"),
    [
        (obj.CONSUMER_HEARTBEAT_TIME, 2, _entry(MASTER, 80), 4, 0x0604_0043),  # node twice
        (obj.CONSUMER_HEARTBEAT_TIME, 2, 0x0100_0000 | _entry(3, 80), 4, 0x0609_0030),  # reserved bits
        (obj.CONSUMER_HEARTBEAT_TIME, 2, _entry(0, 80), 4, 0x0609_0030),  # node id 0
        (obj.ABORT_CONNECTION_OPTION_CODE, 0, 4, 2, 0x0609_0030),
        (obj.ABORT_CONNECTION_OPTION_CODE, 0, 0xFFFF, 2, 0x0609_0030),  # -1: manufacturer specific
    ],
)
def test_bad_consumer_entries_and_option_codes_are_refused(
    index: int, sub: int, value: int, size: int, abort: int
) -> None:
    h = Harness()
    h.write(obj.CONSUMER_HEARTBEAT_TIME, 1, _entry(MASTER, 50), 4)
    before = h.read(index, sub)
    with pytest.raises(SdoAbortError) as exc:
        h.write(index, sub, value, size)
    assert exc.value.code == abort
    assert h.read(index, sub) == before


def test_reset_communication_clears_the_consumer_and_reset_node_the_option_code() -> None:
    h = _armed(obj.ABORT_CONNECTION_NO_ACTION)
    h.nmt(obj.NMT_RESET_COMMUNICATION)  # (in Operation enabled: a communication fault, 0x8100)
    assert h.read(obj.CONSUMER_HEARTBEAT_TIME, 1) == 0
    _heartbeats(h, 1)
    h.advance(0.5)
    assert [c for c, *_ in _emcys(h)] == [obj.EMCY_COMMUNICATION]
    assert h.read(obj.ABORT_CONNECTION_OPTION_CODE, signed=True) == obj.ABORT_CONNECTION_NO_ACTION
    h.nmt(obj.NMT_RESET_NODE)
    assert h.read(obj.ABORT_CONNECTION_OPTION_CODE, signed=True) == obj.ABORT_CONNECTION_FAULT  # EDS


def test_in_lockstep_the_consumer_time_is_at_least_the_lockstep_floor() -> None:
    h = Harness(lockstep_heartbeat_timeout_s=0.4)
    h.write(obj.CONSUMER_HEARTBEAT_TIME, 1, _entry(MASTER, 50), 4)
    last = _heartbeats(h, 1)
    h.advance(0.4 - (h.t - last) - 1e-3)
    assert _emcys(h) == []
    h.advance(2e-3)
    assert [t for *_, t in _emcys(h)] == [pytest.approx(last + 0.4)]
    rt = Harness(lockstep=False, lockstep_heartbeat_timeout_s=0.4)  # realtime: 0x1016 as written
    rt.write(obj.CONSUMER_HEARTBEAT_TIME, 1, _entry(MASTER, 50), 4)
    last = _heartbeats(rt, 1)
    rt.advance(0.1)
    assert [t for *_, t in _emcys(rt)] == [pytest.approx(last + 0.05)]
