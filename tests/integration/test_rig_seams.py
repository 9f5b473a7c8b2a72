"""The rig's seams for harnesses, on their own: `FaultableBus` (the master-side faults of the
fault matrix) on a python-can virtual bus, and `DeltaEmulator.hand_over` (the embedded
emulator run from the caller's loop). Their use in whole runs is in test_fault_matrix.py and
test_can_equals_direct.py."""

from __future__ import annotations

import errno

import can
import pytest

from drivers import objects as obj
from drivers.bus import interface_name
from hil.rig.bus_faults import FaultableBus
from sim_target.emulator import DeltaEmulator


def _pair(channel: str) -> tuple[can.BusABC, can.BusABC]:
    return (
        can.Bus(interface="virtual", channel=channel, receive_own_messages=False),
        can.Bus(interface="virtual", channel=channel, receive_own_messages=False),
    )


def test_faultable_bus_is_the_bus_until_a_fault(vchannel: str) -> None:
    inner, peer = _pair(vchannel)
    bus = FaultableBus(inner)
    try:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        got = peer.recv(1.0)
        assert got is not None and got.arbitration_id == 0x123
        peer.send(can.Message(arbitration_id=0x181, data=b"\x02\x03", is_extended_id=False))
        got = bus.recv(1.0)
        assert got is not None and bytes(got.data) == b"\x02\x03"
        assert bus.state == inner.state and not bus.bus_off
        # The master sees the real interface through the wrapper (its error-frame decoding).
        assert interface_name(bus) == interface_name(inner) == "virtual"
    finally:
        bus.shutdown()
        peer.shutdown()


def test_bus_off_fails_every_send_receives_nothing_and_says_error(vchannel: str) -> None:
    inner, peer = _pair(vchannel)
    bus = FaultableBus(inner)
    try:
        bus.go_bus_off()
        with pytest.raises(OSError) as err:
            bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        assert err.value.errno == errno.ENOBUFS
        assert peer.recv(0.05) is None  # nothing reached the wire
        peer.send(can.Message(arbitration_id=0x181, data=b"\x00", is_extended_id=False))
        assert bus.recv(0.01) is None and bus.recv(0.0) is None and bus.recv(None) is None
        assert bus.state == can.BusState.ERROR and bus.bus_off
    finally:
        bus.shutdown()
        peer.shutdown()


def test_interface_gone_fails_as_the_closed_interface_does(vchannel: str) -> None:
    inner, peer = _pair(vchannel)
    bus = FaultableBus(inner)
    try:
        bus.go_away()
        with pytest.raises(can.CanError):
            bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        with pytest.raises(can.CanError):
            bus.recv(0.0)
    finally:
        bus.shutdown()  # the rig still shuts it down at the end: no error on a closed bus
        bus.shutdown()
        peer.shutdown()


def test_hand_over_stops_the_emulator_thread_and_returns_its_pump(vchannel: str) -> None:
    emu_bus, master = _pair(vchannel)
    emu = DeltaEmulator(emu_bus)
    try:
        emu.start()
        assert emu.running
        pump = emu.hand_over()
        assert not emu.running  # no thread of its own any more
        while master.recv(0.0) is not None:  # boot-ups and heartbeats sent so far
            pass
        # NMT start, then a SYNC: handled only when the caller pumps, TPDO1s out then
        master.send(can.Message(arbitration_id=obj.NMT_COB_ID, data=b"\x01\x00", is_extended_id=False))
        master.send(can.Message(arbitration_id=obj.SYNC_COB_ID, data=b"", is_extended_id=False))
        assert master.recv(0.05) is None  # nobody answers until the pump runs
        assert pump() == 2
        ids = set()
        while (m := master.recv(0.0)) is not None:
            ids.add(m.arbitration_id)
        assert {obj.TPDO1_BASE + n for n in emu.options.node_ids} <= ids
    finally:
        emu.stop()
        emu_bus.shutdown()
        master.shutdown()


def test_embedded_realtime_run_pumps_the_emulator_and_every_sample_is_fresh(tmp_path, vchannel: str) -> None:
    # The emulator in the master's process, realtime: its thread answers bring-up, then the
    # loop runs it right after each SYNC (no GIL hand-over in the cycle), so each cycle's
    # TPDOs are queued before the loop reads them, whatever the machine's load: a sample is
    # missing only if the emulator did not send it (as a thread, runs stopped on feedback
    # loss within 8-243 cycles).
    from hil.data import runlog
    from hil.rig import rigconfig, runner

    cfg = rigconfig.default(
        rig={"name": "seam", "target": "embedded"},
        loop={"mode": "realtime", "settle_s": 0.1, "hold_s": 0.05},
        can={"interface": "virtual", "channel": vchannel},
        realtime={"priority": 0, "lock_memory": False},
        trajectory={"accel_g": 2.5, "cycles": 1},
        telemetry={"enabled": False},
    )
    threads: list[bool] = []
    emus = []

    def hook(k: int) -> None:
        if k in (0, 100):
            threads.append(emus[0].running)

    out = runner.run_rig(
        cfg, out_dir=tmp_path, run_id="seam", log=lambda _m: None, on_target=emus.append, cycle_hook=hook
    )
    assert out.result.end_reason == "completed", out.result.end_reason
    assert threads == [False, False]  # the emulator's own thread ended at the hand-over
    rec, _meta = runlog.read_run(out.record_path)
    assert len(rec) > 500 and (rec["fresh_mask"] == 0b111).all()
