"""drivers.census: what a master hears before it starts, and which of it is foreign.

The classification is checked on hand-made frames (each rule, and that what a rig expects is
not reported), then on real python-can buses: the emulator (our DeltaEmulator) on a virtual
channel, two of them on one channel, a SYNC producer and a second master's heartbeat on a
udp_multicast port, and a quiet bus.
"""

from __future__ import annotations

import itertools
import os
import threading
import time

import can
import pytest

from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus
from drivers.census import classify, foreign_traffic, listen
from hil.ports import free_udp_port
from sim_target.emulator import DeltaEmulator
from sim_target.options import EmulatorOptions

IDS = (1, 2, 3)
MASTER = 0x70
_n = itertools.count()


def _channel() -> str:
    return f"census-{os.getpid()}-{next(_n)}"


def _hb(t: float, node: int, state: int) -> tuple[float, int, bytes]:
    return (t, 0x700 + node, bytes((state,)))


def verdict(frames, drives_present: bool, window_s: float = 0.35, **kw) -> list[str]:
    return foreign_traffic(
        classify(frames, window_s),
        node_ids=IDS,
        master_node_id=MASTER,
        drives_present=drives_present,
        rpdo_cob_ids=(0x200, 0x301, 0x302, 0x303),
        heartbeat_ms=100,
        **kw,
    )


def test_a_quiet_bus_and_the_expected_drives_are_not_foreign() -> None:
    assert verdict([], drives_present=False) == []
    one_producer = [_hb(0.1 * i, n, 0x7F) for i in range(4) for n in IDS]
    assert verdict(one_producer, drives_present=True) == []
    # a device of the rig that is no drive, listed as such
    assert verdict([_hb(0.0, 9, 0x05)], drives_present=True, other_node_ids=(9,)) == []


def test_the_drives_heartbeat_is_foreign_before_the_rig_starts_its_emulator() -> None:
    frames = [_hb(0.0, 1, 0x05), _hb(0.1, 1, 0x05), _hb(0.2, 1, 0x05)]
    got = verdict(frames, drives_present=False)
    assert got == ["node 1 is already on the bus (heartbeat 0x701, state operational, 3 frames in 0.35 s)"]
    got = verdict([(0.0, 0x702, b"\x00")], drives_present=False)
    assert got == ["node 2 is already on the bus (boot-up 0x702, state boot-up, 1 frame in 0.35 s)"]
    got = verdict([(0.0, 0x181, bytes(8)), (0.0, 0x81, bytes(8))], drives_present=False)
    assert got == ["the drives' TPDO/EMCY COB-IDs are already in use (0x181 x 1, 0x081 x 1)"], got


@pytest.mark.parametrize("drives_present", [False, True])
def test_signs_of_another_master_are_foreign_whatever_the_target(drives_present: bool) -> None:
    frames = [
        (0.0, 0x080, b"\x01"),
        (0.001, 0x080, b"\x02"),
        (0.01, 0x000, b"\x81\x00"),
        _hb(0.02, MASTER, 0x05),
        _hb(0.03, 0x71, 0x05),
        (0.04, 0x601, bytes(8)),
        (0.05, 0x200, bytes(8)),
    ]
    got = verdict(frames, drives_present=drives_present)
    assert got[0] == "a SYNC producer is on the bus (0x080, 2 frames in 0.35 s): another master"
    assert got[1] == "NMT commands are on the bus (0x000, 1 frame in 0.35 s): another master"
    assert got[2].startswith("another master is on the bus: heartbeat 0x770, state operational")
    assert "node id 0x70" in got[2]
    assert got[3].startswith(
        "node 113, not one of this rig's drives [1, 2, 3], is on the bus (heartbeat 0x771"
    )
    assert got[4] == "SDO traffic with the drives is on the bus (0x601 x 1): another master"
    assert got[5] == "commands (RPDOs) to the drives are on the bus (0x200 x 1): another master"
    assert len(got) == 6, got


def test_two_producers_for_one_drive_are_foreign_with_real_drives() -> None:
    # two boot-ups
    got = verdict([(0.0, 0x701, b"\x00"), (0.2, 0x701, b"\x00")], drives_present=True)
    assert got == [
        "two devices answer for node 1 (boot-up 0x701, state boot-up, 2 frames in 0.35 s: 2 boot-ups)"
    ]
    # twice the rate one producer at 100 ms can have in 0.35 s (at most 4)
    fast = [_hb(0.05 * i, 2, 0x7F) for i in range(7)]
    got = verdict(fast, drives_present=True)
    assert len(got) == 1 and "two devices answer for node 2" in got[0] and "7 heartbeats" in got[0], got
    assert verdict(fast[:5], drives_present=True) == []  # one producer with a jittered extra frame
    # states that flip back and forth
    flip = [_hb(0.1 * i, 3, s) for i, s in enumerate((0x05, 0x7F, 0x05))]
    got = verdict(flip, drives_present=True)
    assert got and "alternating states operational/pre-operational" in got[0], got


def _emulator(channel: str) -> tuple[can.BusABC, DeltaEmulator]:
    bus = can.Bus(interface="virtual", channel=channel)
    emu = DeltaEmulator(bus, EmulatorOptions(timing="lockstep"))
    emu.start()
    return bus, emu


def test_emulators_on_a_real_virtual_bus() -> None:
    channel = _channel()
    master = can.Bus(interface="virtual", channel=channel)
    started = []
    try:
        t0 = time.monotonic()
        assert listen(master, 0.2).quiet
        assert 0.19 <= time.monotonic() - t0 < 0.5
        started.append(_emulator(channel))
        time.sleep(0.05)  # its boot-ups are out: what a late master hears is its heartbeats
        census = listen(master, 0.35)
        assert {1, 2, 3} <= census.nodes.keys()
        got = foreign_traffic(census, node_ids=IDS, master_node_id=MASTER, drives_present=False)
        assert got and got[0].startswith(
            "node 1 is already on the bus (heartbeat 0x701, state pre-operational, "
        )
        assert (
            foreign_traffic(
                census, node_ids=IDS, master_node_id=MASTER, drives_present=True, heartbeat_ms=100
            )
            == []
        ), census.nodes
        started.append(_emulator(channel))  # a second emulator: every node id answers twice
        census = listen(master, 0.35)
        got = foreign_traffic(
            census, node_ids=IDS, master_node_id=MASTER, drives_present=True, heartbeat_ms=100
        )
        assert [g.split(" (")[0] for g in got] == [f"two devices answer for node {n}" for n in IDS], got
    finally:
        for bus, emu in started:
            emu.stop()
            bus.shutdown()
        master.shutdown()


def test_a_sync_producer_and_another_master_on_a_udp_multicast_port() -> None:
    port = free_udp_port()
    cfg = BusConfig(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=port)
    master, other = open_bus(cfg), open_bus(cfg)
    elsewhere = open_bus(
        BusConfig(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=free_udp_port())
    )
    stop = threading.Event()

    def other_master() -> None:
        k = 0
        while not stop.is_set():
            other.send(can.Message(arbitration_id=0x080, data=bytes((k % 240 + 1,)), is_extended_id=False))
            if k % 50 == 0:
                other.send(can.Message(arbitration_id=0x770, data=b"\x05", is_extended_id=False))
            k += 1
            time.sleep(0.002)

    t = threading.Thread(target=other_master, daemon=True)
    t.start()
    try:
        census = listen(master, 0.35)
        quiet_elsewhere = listen(elsewhere, 0.15)  # the same group, another port: another bus
    finally:
        stop.set()
        t.join(5)
        other.shutdown()
        elsewhere.shutdown()
    try:
        got = foreign_traffic(census, node_ids=IDS, master_node_id=MASTER, drives_present=True)
        assert got[0].startswith("a SYNC producer is on the bus (0x080, ") and got[0].endswith(
            "another master"
        )
        assert got[1].startswith("another master is on the bus: heartbeat 0x770")
        assert census.by_cob[0x080] > 20, census.by_cob
        assert quiet_elsewhere.quiet, quiet_elsewhere.by_cob
    finally:
        master.shutdown()
