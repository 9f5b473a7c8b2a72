"""CPU cost of the master's cyclic exchange (SYNC, 3 TPDO1 collected and decoded, 3 torque
RPDOs), against two baselines measured in the same run.

- ours: drivers.cyclic.CyclicMaster (the layout's precompiled structs, preallocated Messages,
  bus.recv polling).
- canopen: the same exchange through the canopen library's own PDO path (SyncProducer,
  Network.notify -> PdoMap, PdoVariable.raw, RPDO .raw= + transmit()), fed from the same
  bus.recv (no Notifier thread, so only decoding/encoding differs).
- floor: python-can alone (send SYNC, recv 3 frames, send 3 frames; no decoding): the part
  of the cost that belongs to the transport, not to us.

virtual: a minimal in-process peer answers each SYNC with 3 TPDO1s before the master
collects, outside the timed region, so the master's CPU is timed alone (single thread:
wall = CPU). udp_multicast: the peer is tests/drivers/can_peer.py in its own process on the
interface-local group; the master's CPU per cycle is measured with thread_time_ns (waiting
for the peer's frames is not CPU), the round trip on the wall clock.

Also: how late `collect` returns at its deadline when a drive is missing (with the 200 us
spin before the deadline, and with plain blocking recv as the baseline).

Prints one JSON object on its last line (medians in microseconds). Target: <= 100
us of CPU per cycle for the master's exchange.

    python benchmarks/bench_cyclic.py [--cycles 5000] [--udp-cycles 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus  # noqa: E402
from drivers.cyclic import CyclicMaster  # noqa: E402
from drivers.eds import load_od  # noqa: E402
from drivers.layouts import PerDriveLayout, make_layout  # noqa: E402
from drivers.units import Scaling  # noqa: E402

NODES = (1, 2, 3)
SW_OE = 0x0237


def _q(values: list[float]) -> dict:
    v = sorted(values)
    return {
        "median": statistics.median(v),
        "p90": v[int(0.9 * (len(v) - 1))],
        "p99": v[int(0.99 * (len(v) - 1))],
    }


class MiniPeer:
    """Answers SYNC with 3 TPDO1 (and drains the RPDOs), synchronously, untimed."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.msgs = [
            can.Message(arbitration_id=0x180 + n, data=bytearray(8), is_extended_id=False) for n in NODES
        ]
        self.k = 0

    def answer(self) -> None:
        msg = self.bus.recv(0.5)
        while msg is not None and msg.arbitration_id != 0x080:
            msg = self.bus.recv(0.5)
        self.k += 1
        for i, m in enumerate(self.msgs):
            struct.pack_into("<ii", m.data, 0, 1000 * self.k + i, -i)
            self.bus.send(m)

    def drain(self) -> None:
        while self.bus.recv(0.0) is not None:
            pass


def bench_ours_virtual(cycles: int, kind: str = "per_drive") -> dict:
    ch = f"bench-{uuid.uuid4().hex}"
    mbus = can.Bus(interface="virtual", channel=ch)
    pbus = can.Bus(interface="virtual", channel=ch)
    peer = MiniPeer(pbus)
    layout = make_layout(kind, node_ids=NODES)
    master = CyclicMaster(mbus, layout, [Scaling()] * 3, max_torque_nm=23.0, initial_statuswords=[SW_OE] * 3)
    master.enable()
    tau = np.array([1.0, -2.0, 3.0])
    t_sync, t_collect, t_send, t_total = [], [], [], []
    pc = time.perf_counter_ns
    for k in range(cycles + 200):
        t0 = pc()
        master.send_sync()
        t1 = pc()
        peer.answer()
        t2 = pc()
        fb = master.collect(time.monotonic_ns() + 50_000_000)
        t3 = pc()
        master.send_torques(tau)
        t4 = pc()
        peer.drain()
        if k >= 200:  # warm-up excluded
            t_sync.append((t1 - t0) / 1e3)
            t_collect.append((t3 - t2) / 1e3)
            t_send.append((t4 - t3) / 1e3)
            t_total.append((t1 - t0 + t4 - t2) / 1e3)
    assert fb.all_fresh and master.counters.missing == [0, 0, 0], master.counters.as_dict()
    mbus.shutdown()
    pbus.shutdown()
    return {
        "send_sync_us": _q(t_sync),
        "collect_us": _q(t_collect),
        "send_torques_us": _q(t_send),
        "cycle_us": _q(t_total),
    }


def bench_deadline_virtual(cycles: int, spin_ns: int) -> dict:
    """How late `collect` returns when a drive is missing (node 2 never answers): the
    deadline is 2 ms after SYNC; spin_ns=0 is the plain blocking-recv baseline."""
    ch = f"bench-{uuid.uuid4().hex}"
    mbus = can.Bus(interface="virtual", channel=ch)
    pbus = can.Bus(interface="virtual", channel=ch)
    peer = MiniPeer(pbus)
    peer.msgs = [peer.msgs[0], peer.msgs[2]]  # node 2 is missing
    master = CyclicMaster(mbus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3, spin_ns=spin_ns)
    over = []
    for k in range(cycles + 20):
        master.send_sync()
        deadline = time.monotonic_ns() + 2_000_000
        peer.answer()
        master.collect(deadline)
        late = (time.monotonic_ns() - deadline) / 1e3
        if k >= 20:
            over.append(late)
    assert master.counters.missing[1] == cycles + 20
    mbus.shutdown()
    pbus.shutdown()
    return {"overshoot_us": _q(over)}


def bench_canopen_virtual(cycles: int) -> dict:
    """The same exchange with canopen's PDO objects (start-up tools used in the loop)."""
    import canopen

    ch = f"bench-{uuid.uuid4().hex}"
    mbus = can.Bus(interface="virtual", channel=ch)
    pbus = can.Bus(interface="virtual", channel=ch)
    peer = MiniPeer(pbus)
    net = canopen.Network(mbus)  # no connect(): we feed notify() from bus.recv ourselves
    nodes = []
    for n in NODES:
        node = canopen.RemoteNode(n, load_od(n))
        net.add_node(node)
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        nodes.append(node)
    tpdo = [node.tpdo[1] for node in nodes]
    rpdo = [node.rpdo[1] for node in nodes]
    pos = [t["Position actual value"] for t in tpdo]
    vel = [t["Velocity actual value"] for t in tpdo]
    torque = [r["Target torque"] for r in rpdo]
    cw = [r["Controlword"] for r in rpdo]
    out = np.zeros((2, 3))
    tau = [100, -200, 300]
    times = []
    pc = time.perf_counter_ns
    for k in range(cycles + 200):
        t0 = pc()
        net.sync.transmit()
        t1 = pc()
        peer.answer()
        t2 = pc()
        got = 0
        while got < 3:
            msg = mbus.recv(0.05)
            net.notify(msg.arbitration_id, msg.data, msg.timestamp)
            got += 1
        for i in range(3):
            out[0, i] = pos[i].raw
            out[1, i] = vel[i].raw
        for i in range(3):
            torque[i].raw = tau[i]
            cw[i].raw = 0x000F
            rpdo[i].transmit()
        t3 = pc()
        peer.drain()
        if k >= 200:
            times.append((t1 - t0 + t3 - t2) / 1e3)
    assert out[0, 0] > 0
    mbus.shutdown()
    pbus.shutdown()
    return {"cycle_us": _q(times)}


def bench_floor_virtual(cycles: int) -> dict:
    ch = f"bench-{uuid.uuid4().hex}"
    mbus = can.Bus(interface="virtual", channel=ch)
    pbus = can.Bus(interface="virtual", channel=ch)
    peer = MiniPeer(pbus)
    sync = can.Message(arbitration_id=0x080, data=bytearray(1), is_extended_id=False)
    rpdos = [can.Message(arbitration_id=0x200 + n, data=bytearray(4), is_extended_id=False) for n in NODES]
    times = []
    pc = time.perf_counter_ns
    for k in range(cycles + 200):
        t0 = pc()
        mbus.send(sync)
        t1 = pc()
        peer.answer()
        t2 = pc()
        for _ in range(3):
            mbus.recv(0.05)
        for m in rpdos:
            mbus.send(m)
        t3 = pc()
        peer.drain()
        if k >= 200:
            times.append((t1 - t0 + t3 - t2) / 1e3)
    mbus.shutdown()
    pbus.shutdown()
    return {"cycle_us": _q(times)}


def _spawn_udp_peer(port: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = ["--interface", "udp_multicast", "--channel", LOCAL_MULTICAST_GROUP, "--port", str(port)]
    return subprocess.Popen(
        [sys.executable, "-m", "tests.drivers.can_peer", *args, "--max-seconds", "120"], cwd=ROOT, env=env
    )


def _wait_peer(bus: can.BusABC) -> None:
    ping = can.Message(arbitration_id=0x1FFF_F000, data=b"\x04", is_extended_id=True)
    end = time.monotonic() + 15
    while time.monotonic() < end:
        bus.send(ping)
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id == 0x1FFF_F001:
            break
    while bus.recv(0.05) is not None:
        pass


def bench_udp(cycles: int, raw: bool = False) -> dict:
    """ours (raw=False) or the python-can floor (raw=True: the unwrapped UdpMulticastBus,
    send SYNC, recv until the 3 TPDO1s are in (own frames come back and are skipped by id),
    send 3 RPDOs; no decoding), against the peer process, paced at 1 kHz."""
    port = random.randint(20_000, 60_000)
    if raw:
        bus = can.Bus(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=port, fd=False)
    else:
        bus = open_bus(BusConfig(interface="udp_multicast", extra={"port": port}))
    proc = _spawn_udp_peer(port)
    try:
        _wait_peer(bus)
        tau = np.array([1.0, -2.0, 3.0])
        sync = can.Message(arbitration_id=0x080, data=bytearray(1), is_extended_id=False)
        rpdos = [
            can.Message(arbitration_id=0x200 + n, data=bytearray(4), is_extended_id=False) for n in NODES
        ]
        master = None
        if not raw:
            master = CyclicMaster(
                bus, PerDriveLayout(node_ids=NODES), [Scaling()] * 3, initial_statuswords=[SW_OE] * 3
            )
            master.enable()
        cpu, wall = [], []
        tt, mono = time.thread_time_ns, time.monotonic_ns
        for k in range(cycles + 100):
            c0, w0 = tt(), mono()
            if raw:
                sync.data[0] = k % 240 + 1
                bus.send(sync)
                got = 0
                while got < 3:
                    msg = bus.recv(0.02)
                    if msg is None:
                        break
                    if 0x181 <= msg.arbitration_id <= 0x183:
                        got += 1
                for m in rpdos:
                    bus.send(m)
            else:
                master.send_sync()
                master.collect(w0 + 20_000_000)
                master.send_torques(tau)
            c1, w1 = tt(), mono()
            if k >= 100:
                cpu.append((c1 - c0) / 1e3)
                wall.append((w1 - w0) / 1e3)
            # pace at ~1 kHz so that the peer is not flooded (udp is unreliable by design)
            while mono() - w0 < 1_000_000:
                pass
        out = {"cpu_us": _q(cpu), "round_trip_us": _q(wall)}
        if master is not None:
            counters = master.counters.as_dict()
            out.update(missing=counters["missing"], late=counters["late"])
    finally:
        bus.send(can.Message(arbitration_id=0x1FFF_F000, data=b"\x05", is_extended_id=True))
        proc.wait(10)
        bus.shutdown()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--udp-cycles", type=int, default=2000)
    args = ap.parse_args()
    sys.setswitchinterval(0.0005)
    ours = bench_ours_virtual(args.cycles)
    print(f"ours per_drive, virtual: {ours['cycle_us']['median']:.1f} us/cycle (median)")
    shared = bench_ours_virtual(args.cycles, "shared_torque")
    print(f"ours shared_torque, virtual: {shared['cycle_us']['median']:.1f} us/cycle")
    canopen_path = bench_canopen_virtual(args.cycles)
    print(f"canopen PDO path, virtual: {canopen_path['cycle_us']['median']:.1f} us/cycle")
    floor = bench_floor_virtual(args.cycles)
    print(f"python-can floor, virtual: {floor['cycle_us']['median']:.1f} us/cycle")
    n_dl = max(100, args.cycles // 10)
    deadline = bench_deadline_virtual(n_dl, 200_000)
    deadline_nospin = bench_deadline_virtual(n_dl, 0)
    print(
        f"collect with a drive missing, virtual: returns {deadline['overshoot_us']['median']:.1f} us after "
        f"the deadline (median; plain blocking recv: {deadline_nospin['overshoot_us']['median']:.1f} us)"
    )
    udp = bench_udp(args.udp_cycles) if args.udp_cycles else None
    udp_floor = bench_udp(args.udp_cycles, raw=True) if args.udp_cycles else None
    if udp:
        print(
            f"ours per_drive, udp_multicast across processes: {udp['cpu_us']['median']:.1f} us CPU/cycle, "
            f"round trip {udp['round_trip_us']['median']:.0f} us"
        )
        print(f"python-can floor, udp_multicast: {udp_floor['cpu_us']['median']:.1f} us CPU/cycle")
    med = ours["cycle_us"]["median"]
    result = {
        "bench": "cyclic",
        "cycles": args.cycles,
        "virtual_per_drive": ours,
        "virtual_shared_torque": shared,
        "virtual_canopen_pdo_path": canopen_path,
        "virtual_python_can_floor": floor,
        "virtual_deadline_missing_drive": deadline,
        "virtual_deadline_missing_drive_no_spin": deadline_nospin,
        "udp_multicast_per_drive": udp,
        "udp_multicast_python_can_floor": udp_floor,
        "ratio_ours_vs_canopen": med / canopen_path["cycle_us"]["median"],
        "ratio_ours_vs_floor": med / floor["cycle_us"]["median"],
        "ratio_ours_vs_floor_udp": None
        if udp is None
        else udp["cpu_us"]["median"] / udp_floor["cpu_us"]["median"],
        "target_cpu_us": 100.0,
        "meets_target_virtual": med <= 100.0,
        "meets_target_udp": None if udp is None else udp["cpu_us"]["median"] <= 100.0,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
