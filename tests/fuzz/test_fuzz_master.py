"""Fuzzing the master side: the pure frame parsers of drivers.pdo, the CiA 402 decoders and
walker, the supervision decoders, and CyclicMaster's dispatch of arbitrary frames arriving on
a real python-can virtual bus. Only our documented errors may escape (FrameError from the
parsers); the cyclic path raises nothing at all, and still works after the garbage."""

from __future__ import annotations

import itertools
import math
import struct

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import cia402, pdo
from drivers import objects as obj
from drivers.cyclic import CyclicMaster, DriveStateWalker
from drivers.layouts import PerDriveLayout
from drivers.supervision import Supervisor, describe_error_frame
from drivers.units import Scaling

from ._profile import fuzz

payload = st.binary(min_size=0, max_size=64)
u16 = st.integers(0, 0xFFFF)
# The PDOs' decoders are the layouts' and run inside the master: fuzzed through `Pair` below.
PARSERS = [pdo.parse_sync, pdo.parse_emcy, pdo.parse_heartbeat]


@fuzz(400)
@given(data=payload, which=st.integers(0, len(PARSERS) - 1))
def test_pdo_parsers_return_or_raise_frame_error(data: bytes, which: int) -> None:
    try:
        out = PARSERS[which](data)
    except pdo.FrameError:
        return
    assert out is None or isinstance(out, int | tuple)


@fuzz(300)
@given(code=u16, register=st.integers(0, 0xFF), sw=u16, cw=u16, cw2=u16)
def test_decoders_of_words_and_codes_never_raise(
    code: int, register: int, sw: int, cw: int, cw2: int
) -> None:
    assert isinstance(pdo.describe_emcy(code, register), str)
    assert isinstance(cia402.decode_state(sw), cia402.State)
    c = cia402.decode_command(cw)
    assert c is None or isinstance(c, cia402.Command)
    assert isinstance(cia402.is_fault_reset_edge(cw, cw2), bool)


@fuzz(300)
@given(cls=st.integers(0, 0x1FFF_FFFF), data=payload, socketcan=st.booleans())
def test_error_frame_descriptions_never_raise(cls: int, data: bytes, socketcan: bool) -> None:
    assert isinstance(describe_error_frame(cls, data, socketcan), str)
    sup = Supervisor((1, 2, 3), heartbeat_timeout_ms=10.0)
    sup.on_error_frame(cls, data, 0, socketcan)
    assert sup.error_frames == 1 and sup.bus_state in ("active", "passive", "bus-off", "error")


@fuzz(200)
@given(
    frames=st.lists(
        st.tuples(st.integers(0, 130), st.binary(min_size=8, max_size=8), st.binary(min_size=1, max_size=1))
    )
)
def test_supervisor_takes_any_emcy_and_heartbeat_of_any_node(frames) -> None:
    sup = Supervisor((1, 2, 3), heartbeat_timeout_ms=50.0, capacity=8)
    sup.arm(0)
    for t, (node, emcy, hb) in enumerate(frames):
        sup.on_emcy(node, emcy, t * 1_000_000)
        sup.on_heartbeat(node, hb, t * 1_000_000)
        sup.check(t * 1_000_000)
    assert len(sup.drain()) <= 8  # bounded: the rest counted as overflows
    assert sup.events.overflows >= 0


@fuzz(200)
@given(
    target=st.sampled_from(
        [
            cia402.State.OPERATION_ENABLED,
            cia402.State.SWITCH_ON_DISABLED,
            cia402.State.SWITCHED_ON,
            cia402.State.QUICK_STOP_ACTIVE,
        ]
    ),
    words=st.lists(st.one_of(st.none(), u16), max_size=60),
)
def test_state_walker_takes_any_statusword_sequence(target, words) -> None:
    w = DriveStateWalker(1, timeout_cycles=10, max_fault_resets=2)
    w.request(target)
    for sw in words:
        cw = w.step(sw)
        assert 0 <= cw <= 0xFFFF
        assert w.mode.value in ("idle", "walking", "holding", "failed", "dropped")


# --------------------------------------------------------------------------- CyclicMaster
_ch = itertools.count()


class Pair:
    """A CyclicMaster on a virtual bus and a peer bus that plays drives and garbage."""

    def __init__(self) -> None:
        name = f"fuzz-master-{next(_ch)}"
        self.bus = can.Bus(interface="virtual", channel=name)
        self.peer = can.Bus(interface="virtual", channel=name)
        self.master = CyclicMaster(
            self.bus,
            PerDriveLayout(),
            [Scaling()] * 3,
            max_torque_nm=20.0,
            heartbeat_timeout_ms=1000.0,
            initial_statuswords=[0x0627] * 3,  # operation enabled
        )

    def close(self) -> None:
        self.bus.shutdown()
        self.peer.shutdown()

    def tpdos(self, values: list[tuple[int, int]]) -> None:
        for node, (p, v) in zip((1, 2, 3), values, strict=True):
            self.peer.send(
                can.Message(
                    arbitration_id=obj.TPDO1_BASE + node, data=struct.pack("<ii", p, v), is_extended_id=False
                )
            )


@pytest.fixture(scope="module")
def pair():
    p = Pair()
    yield p
    p.close()


frame = st.one_of(
    # ids of the layout and around it, any length: the interesting collisions
    st.tuples(
        st.sampled_from(
            [
                0x000,
                0x080,
                0x081,
                0x082,
                0x0FF,
                0x181,
                0x182,
                0x183,
                0x184,
                0x201,
                0x281,
                0x282,
                0x301,
                0x581,
                0x701,
                0x702,
                0x77F,
                0x7FF,
            ]
        ),
        st.binary(max_size=8),
        st.just("std"),
    ),
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.sampled_from(["std", "rtr"])),
    st.tuples(st.integers(0, 0x1FFF_FFFF), st.binary(max_size=8), st.just("ext")),
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=64), st.just("fd")),
    st.tuples(st.integers(0, 0x1FFF_FFFF), st.binary(max_size=8), st.just("err")),
)


def _msg(cid: int, data: bytes, kind: str) -> can.Message:
    return can.Message(
        arbitration_id=cid,
        data=b"" if kind == "rtr" else data,
        is_extended_id=kind == "ext",
        is_remote_frame=kind == "rtr",
        dlc=len(data) if kind == "rtr" else None,
        is_fd=kind == "fd",
        is_error_frame=kind == "err",
        check=False,
    )


@fuzz(150)
@given(
    garbage=st.lists(frame, max_size=40),
    torques=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=3, max_size=3),
    p=st.integers(-(2**31), 2**31 - 1),
    v=st.integers(-(2**31), 2**31 - 1),
)
def test_cyclic_master_dispatches_any_frame_and_still_works(pair, garbage, torques, p, v) -> None:
    m = pair.master
    before = m.counters.cycles
    for cid, data, kind in garbage:
        pair.peer.send(_msg(cid, data, kind))
    m.send_sync()  # drains the garbage first
    m.collect(0)  # past deadline: returns at once, never raises
    m.send_torques(torques)
    m.supervisor.drain()
    # after any garbage, a clean cycle is read exactly
    m.send_sync()
    pair.tpdos([(p, v), (p // 2, -v // 2 if v > -(2**31) else v), (0, 0)])
    import time

    fb = m.collect(time.monotonic_ns() + 200_000_000)
    assert fb.all_fresh and fb.fresh_mask == 0b111
    assert list(fb.pos_counts) == [p, p // 2, 0]
    assert np.all(np.isfinite(fb.q_rad)) and np.all(np.isfinite(fb.qd_rad_s))
    sent = m.torque_nm_sent()
    assert np.all(np.isfinite(sent)) and np.all(np.abs(sent) <= 20.0 + 1e-9)
    assert m.counters.cycles == before + 2
    while pair.peer.recv(0.0) is not None:  # what the master sent
        pass
    assert not any(math.isnan(t) for t in m.torque_nm_sent())
