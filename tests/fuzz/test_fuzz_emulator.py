"""Fuzzing the emulator side: the emulated drive's handlers (NMT, SDO, SYNC, RPDOs) fed
arbitrary payloads in arbitrary order, bus-less; and the whole emulator, fault injector
installed with every kind of window fault active, fed arbitrary frames (classic, remote,
extended, CAN FD, error frames) over a virtual bus. Nothing may escape a handler
(`handler_errors` stays 0), the drive's state stays one of the CiA 402 states with a
matching statusword and a torque within its limit, and it still answers afterwards."""

from __future__ import annotations

import struct

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import cia402
from drivers import objects as obj
from drivers.units import INT16_MAX
from sim_target.faults import FaultInjector
from tests.sim_target._harness import Harness
from tests.sim_target._raw_master import RawMaster

from ._profile import fuzz

SDO_INDICES = [
    0x1000, 0x1001, 0x1003, 0x1005, 0x1006, 0x1014, 0x1016, 0x1017, 0x1018, 0x1019, 0x1400, 0x1401,
    0x1600, 0x1601, 0x1800, 0x1801, 0x1A00, 0x1A01, 0x603F, 0x6040, 0x6041, 0x605A, 0x6060, 0x6061,
    0x6064, 0x606C, 0x6071, 0x6072, 0x6076, 0x6077, 0x607D, 0x608F, 0x6502, 0x2000, 0xFFFF,
]  # fmt: skip

sdo_request = st.one_of(
    st.binary(min_size=0, max_size=9),  # any length: 8 is the only valid one
    st.builds(
        lambda cs, idx, sub, val: bytes((cs,)) + struct.pack("<HB", idx, sub) + val,
        st.integers(0, 255),
        st.sampled_from(SDO_INDICES),
        st.integers(0, 8),
        st.binary(min_size=4, max_size=4),
    ),
)
op = st.one_of(
    st.tuples(st.just("nmt"), st.binary(max_size=3)),
    st.tuples(
        st.just("nmt"),
        st.builds(
            lambda c, n: bytes((c, n)), st.sampled_from([1, 2, 0x80, 0x81, 0x82, 7]), st.integers(0, 3)
        ),
    ),
    st.tuples(st.just("sdo"), sdo_request),
    st.tuples(st.just("sync"), st.binary(max_size=2)),
    st.tuples(st.just("rpdo"), st.binary(max_size=8)),
    st.tuples(
        st.just("rpdo_ok"),
        st.builds(lambda t, c: struct.pack("<hH", t, c), st.integers(-32768, 32767), st.integers(0, 0xFFFF)),
    ),
    st.tuples(
        st.just("sample"),
        st.builds(
            lambda p, v: struct.pack("<qq", p, v), st.integers(-(2**40), 2**40), st.integers(-(2**40), 2**40)
        ),
    ),
    st.tuples(st.just("fault"), st.integers(1, 0xFFFF).map(lambda c: struct.pack("<H", c))),
    st.tuples(st.just("time"), st.integers(0, 2000).map(lambda ms: struct.pack("<H", ms))),
)


@fuzz(250)
@given(ops=st.lists(op, max_size=60), lockstep=st.booleans())
def test_drive_handlers_take_anything(ops, lockstep: bool) -> None:
    h = Harness(2, lockstep=lockstep)
    d = h.drive
    for kind, data in ops:
        if kind == "nmt":
            d.on_nmt(data, h.t)
        elif kind == "sdo":
            d.on_sdo(data, h.t)
        elif kind == "sync":
            h.advance(1e-3)
            d.on_sync(data, h.t)
        elif kind in ("rpdo", "rpdo_ok"):
            for cob, fn in d.rx_table().items():
                if cob not in (obj.NMT_COB_ID, obj.SDO_RX_BASE + 2):
                    fn(data, h.t)
        elif kind == "sample":
            d.set_sample(*struct.unpack("<qq", data))
        elif kind == "fault":
            d.inject_fault(struct.unpack("<H", data)[0], h.t)
        elif kind == "time":
            h.advance(struct.unpack("<H", data)[0] * 1e-3)  # timers: heartbeat, watchdogs, quick stop
        state = d.state
        assert isinstance(state, cia402.State)
        if state is not cia402.State.NOT_READY_TO_SWITCH_ON:
            assert cia402.decode_state(d.statusword) is state
        assert abs(d.torque_actual_permille) <= INT16_MAX
        if state not in (cia402.State.OPERATION_ENABLED, cia402.State.QUICK_STOP_ACTIVE):
            assert d.torque_actual_permille == 0  # torque only where the standard allows it
    # still a drive: reset communication, then it answers an SDO read of its device type
    d.on_nmt(bytes((obj.NMT_RESET_COMMUNICATION, 0)), h.t)
    assert h.read(obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402


# --------------------------------------------------------------------------- whole emulator
WINDOW_FAULTS = [
    "loss:rate=0.2,burst=2",
    "delay:rate=0.3,delay_s=0.0015,jitter_s=0.002",
    "corrupt:rate=0.2,bits=3",
    "dlc:rate=0.2",
    "unknown:per_cycle=2",
    "babble:per_cycle=3",
    "sync_loss:node=2,rate=0.3",
    "glitch:node=1,counts=1000,for_cycles=1000",
]


@pytest.fixture(scope="module")
def faulty():
    m = RawMaster(tag="fuzz-faults")
    m.emu.set_tap(FaultInjector(WINDOW_FAULTS, seed=4))
    m.nmt(obj.NMT_START)
    yield m
    m.close()


frame = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.just("std")),
    st.tuples(
        st.sampled_from([0x000, 0x080, 0x201, 0x202, 0x203, 0x601, 0x602, 0x603]),
        st.binary(max_size=8),
        st.just("std"),
    ),
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.just("rtr")),
    st.tuples(st.integers(0, 0x1FFF_FFFF), st.binary(max_size=8), st.just("ext")),
    st.tuples(st.integers(0, 0x7FF), st.binary(min_size=9, max_size=64), st.just("fd")),
    st.tuples(st.integers(0, 0x1FFF_FFFF), st.binary(max_size=8), st.just("err")),
)


@fuzz(200)
@given(frames=st.lists(frame, min_size=1, max_size=40))
def test_emulator_with_every_fault_active_survives_any_frames(faulty, frames) -> None:
    m = faulty
    for cid, data, kind in frames:
        m.bus.send(
            can.Message(
                arbitration_id=cid,
                data=b"" if kind == "rtr" else data,
                is_extended_id=kind == "ext",
                is_remote_frame=kind == "rtr",
                dlc=len(data) if kind == "rtr" else None,
                is_fd=kind == "fd",
                is_error_frame=kind == "err",
                check=False,
            )
        )
    m.pump()
    m.cycle(cw=0)
    assert m.emu.stats.handler_errors == 0 and m.emu.loop_error is None
    m.nmt(obj.NMT_RESET_COMMUNICATION)
    m.nmt(obj.NMT_START)
    assert m.emu.stats.handler_errors == 0
