"""Cost of the emulator per SYNC on a python-can `virtual` bus (lockstep, drives in
Operation enabled, mode 10, torques streaming), measured in this process without threads.

Figures (medians over the cycles, microseconds):
- sync_handler_us: the SYNC handler: plant advance over 1 ms + measurement + 3 drives
  (watchdogs, actuation of the latched RPDO, torque) + 3 TPDO1 sent;
- sync_frame_us: the same plus receiving and dispatching the SYNC frame (run_once);
- rpdo_frame_us: receiving and dispatching one torque RPDO;
- cycle_us: one whole cycle on the emulator side (3 RPDOs + SYNC);
- wire_path_us: the SYNC handler with a no-op plant: the drive and frame work alone;
- plant_us (baseline): DeltaPlant.advance(1 ms) + measure alone;
- codec_ours_us / codec_canopen_us (baseline): one SYNC's PDO work, 3 torque RPDOs in and
  3 TPDO1 out, with the emulator's compiled structs / with the canopen library's PDO
  machinery (PdoVariable.raw + transmit, Network.notify); `_nobus`: the same without the
  bus sends, i.e. the codec alone.
Ratios: sync_handler / plant (what the CAN emulation adds on top of the physics) and
codec canopen / ours (what hand-packing saves), with and without the virtual bus sends.

    python benchmarks/bench_emulator.py [--cycles N] [--udp]
--udp adds the lockstep round trip (3 RPDOs + SYNC out, 3 TPDO1 back) to a `sim-target`
process on udp_multicast (interface-local group): udp_round_trip_us, its rate.
The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can
import numpy as np

from drivers import objects as obj
from drivers.eds import EDS_PATH
from sim_target.emulator import DeltaEmulator
from sim_target.options import EmulatorOptions

NODES = (1, 2, 3)


class NoPlant:
    """Stands in for the plant to time the frame path alone."""

    class options:  # noqa: N801 - mimics PlantOptions
        max_dt_s = 0.1

    def reset(self, q0, qd0=None) -> None:
        pass

    def advance(self, tau_nm, dt) -> None:
        pass

    def measure(self, out_q, out_qd) -> None:
        pass

    @property
    def state(self):
        return np.zeros(3), np.zeros(3)


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))]


def _rig(tag: str, plant=None):
    ch = f"bench-emulator-{tag}"
    master = can.Bus(interface="virtual", channel=ch)
    ebus = can.Bus(interface="virtual", channel=ch)
    emu = DeltaEmulator(ebus, EmulatorOptions(), plant=plant)
    emu.power_on()

    def send(cid: int, data: bytes) -> None:
        master.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    def pump() -> None:
        while emu.run_once(0.0):
            pass
        while master.recv(0.0) is not None:
            pass

    for n in NODES:  # mode 10 (expedited SDO download, 1 byte)
        send(
            obj.SDO_RX_BASE + n,
            bytes((0x2F,)) + struct.pack("<HB", obj.MODES_OF_OPERATION, 0) + b"\x0a\0\0\0",
        )
    pump()
    send(obj.NMT_COB_ID, bytes((obj.NMT_START, 0)))
    pump()
    for cw in (0x06, 0x07, 0x0F):
        for n in NODES:
            send(obj.RPDO1_BASE + n, struct.pack("<hH", 0, cw))
        send(obj.SYNC_COB_ID, b"")
        pump()
    assert all(d.state.name == "OPERATION_ENABLED" for d in emu.drives)
    return master, ebus, emu, send, pump


def bench_emulator(cycles: int, plant=None, tag: str = "full") -> dict[str, list[float]]:
    """Closed loop, master side untimed: a PD around the initial pose plus the model's
    gravity torque, from the TPDOs of the previous SYNC (so the arms stay in range)."""
    from hil.robot import model

    master, ebus, emu, send, _ = _rig(tag, plant)
    params = emu.params
    q0 = emu.q0.copy()
    rad_per_count = emu.drives[0].rad_per_count
    q = q0.copy()
    qd = np.zeros(3)
    out: dict[str, list[float]] = {"sync_handler": [], "sync_frame": [], "rpdo_frame": [], "cycle": []}
    pc = time.perf_counter
    try:
        for k in range(cycles + 200):
            tau = model.gravity(params, q) + 40.0 * (q0 - q) - 1.5 * qd
            for i, n in enumerate(NODES):
                pm = max(-2300, min(2300, round(tau[i] / 0.01)))
                send(obj.RPDO1_BASE + n, struct.pack("<hH", pm, 0x0F))
            send(obj.SYNC_COB_ID, b"")
            t0 = pc()
            emu.run_once(0.0)
            t1 = pc()
            emu.run_once(0.0)
            emu.run_once(0.0)
            t2 = pc()
            emu.run_once(0.0)  # the SYNC
            t3 = pc()
            while (m := master.recv(0.0)) is not None:
                i = m.arbitration_id - obj.TPDO1_BASE - 1
                if 0 <= i < 3:
                    pos, vel = struct.unpack("<ii", m.data)
                    q[i] = pos * rad_per_count
                    qd[i] = vel * rad_per_count
            if k >= 200:
                out["rpdo_frame"].append(t1 - t0)
                out["sync_frame"].append(t3 - t2)
                out["cycle"].append(t3 - t0)
                out["sync_handler"].append(emu.stats.sync_cost_s_last)
    finally:
        emu.stop()
        master.shutdown()
        ebus.shutdown()
    assert emu.stats.handler_errors == 0 and emu.plant_failure is None
    assert all(d.state.name == "OPERATION_ENABLED" for d in emu.drives), [d.state for d in emu.drives]
    return out


def bench_plant(cycles: int) -> list[float]:
    from hil.robot import model
    from hil.robot.model import DeltaParams
    from hil.robot.plant import DeltaPlant, PlantOptions

    plant = DeltaPlant(DeltaParams(), PlantOptions())
    plant.reset(model.ik(DeltaParams(), np.array([-0.1, 0.0, -0.4])))
    q0 = plant.state[0]
    q = np.zeros(3)
    qd = np.zeros(3)
    out = []
    pc = time.perf_counter
    for k in range(cycles + 200):
        tau = model.gravity(plant.params, q0) + 40.0 * (q0 - q) - 1.5 * qd  # untimed, as above
        t0 = pc()
        plant.advance(tau, 1e-3)
        plant.measure(q, qd)
        t1 = pc()
        if k >= 200:
            out.append(t1 - t0)
    return out


def bench_codec_ours(cycles: int, send_frames: bool) -> list[float]:
    """The frame work of one SYNC with the emulator's compiled structs: 3 torque RPDOs through
    the drives' handlers, 3 TPDO1 packed and sent (or not: `send_frames` False)."""
    master, ebus, emu, _, _ = _rig(f"codec-{send_frames}", NoPlant())
    handlers = [emu.by_node[n].rx_table()[obj.RPDO1_BASE + n] for n in NODES]
    tpdos = [(d, d._sync_tpdos[0]) for d in emu.drives]  # the compiled TPDO1 of each drive
    send = emu._send if send_frames else (lambda cob, data: None)
    rpdo = [struct.pack("<hH", 10 * n, 0x0F) for n in NODES]
    out = []
    pc = time.perf_counter
    try:
        for k in range(cycles + 200):
            t0 = pc()
            for h, data in zip(handlers, rpdo, strict=True):
                h(data, 0.0)
            for i, (d, t) in enumerate(tpdos):
                d.set_sample(k + i, -k)
                send(t.cob_id, t.st.pack(*t.get(d._live)))
            t1 = pc()
            while master.recv(0.0) is not None:
                pass
            if k >= 200:
                out.append(t1 - t0)
    finally:
        emu.stop()
        master.shutdown()
        ebus.shutdown()
    return out


def bench_codec_canopen(cycles: int, send_frames: bool) -> list[float]:
    """The same frame work done by the canopen library: 3 LocalNodes' TPDO1 filled through
    PdoVariable.raw and sent with transmit(), 3 RPDO1 decoded through Network.notify."""
    import canopen

    ch = f"bench-emulator-canopen-{send_frames}"
    master = can.Bus(interface="virtual", channel=ch)
    net = canopen.Network(can.Bus(interface="virtual", channel=ch))  # not connected: no thread
    if not send_frames:
        net.send_message = lambda can_id, data, remote=False: None
    nodes = []
    for n in NODES:
        node = canopen.LocalNode(n, canopen.import_od(str(EDS_PATH), n))
        net.add_node(node)
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        node.rpdo.subscribe()
        nodes.append(node)
    tpdo_vars = [(nd.tpdo[1]["Position actual value"], nd.tpdo[1]["Velocity actual value"]) for nd in nodes]
    rpdo = [struct.pack("<hH", 10 * n, 0x0F) for n in NODES]
    out = []
    pc = time.perf_counter
    try:
        for k in range(cycles + 200):
            t0 = pc()
            for n, data in zip(NODES, rpdo, strict=True):
                net.notify(obj.RPDO1_BASE + n, bytearray(data), 0.0)
            for i, (pos, vel) in enumerate(tpdo_vars):
                pos.raw = k + i
                vel.raw = -k
                nodes[i].tpdo[1].transmit()
            t1 = pc()
            while master.recv(0.0) is not None:
                pass
            if k >= 200:
                out.append(t1 - t0)
        assert nodes[2].rpdo[1]["Target torque"].raw == 30
    finally:
        master.shutdown()
        net.bus.shutdown()
    return out


def bench_udp(cycles: int) -> list[float]:
    """Across processes: a `sim-target` child on udp_multicast (interface-local group, a port
    of our own), lockstep; the time from sending 3 RPDOs + SYNC to having the 3 TPDO1 back."""
    import os
    import random
    import subprocess
    import tempfile

    from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus

    port = random.Random(os.getpid()).randrange(41000, 60000)
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "sim-target.toml"
        cfg.write_text(
            f'[can]\ninterface = "udp_multicast"\nchannel = "{LOCAL_MULTICAST_GROUP}"\n'
            f'extra = {{ port = {port} }}\n[emulator]\ntiming = "lockstep"\n'
        )
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim_target", "--config", str(cfg)],
            cwd=root,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        bus = open_bus(
            BusConfig(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, extra={"port": port})
        )
        try:
            assert proc.stdout is not None and "ready" in proc.stdout.readline()

            def send(cid: int, data: bytes) -> None:
                bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

            mode10 = bytes((0x2F,)) + struct.pack("<HB", obj.MODES_OF_OPERATION, 0) + bytes((10, 0, 0, 0))
            for n in NODES:
                send(obj.SDO_RX_BASE + n, mode10)
            send(obj.NMT_COB_ID, bytes((obj.NMT_START, 0)))
            time.sleep(0.3)
            tpdo = {obj.TPDO1_BASE + n for n in NODES}
            out = []
            pc = time.perf_counter
            lost = 0
            for k in range(cycles + 200):
                cw = (0x06, 0x07, 0x0F)[min(k, 2)]
                t0 = pc()
                for n in NODES:
                    send(obj.RPDO1_BASE + n, struct.pack("<hH", 0, cw))
                send(obj.SYNC_COB_ID, b"")
                got = set()
                deadline = t0 + 0.05
                while got != tpdo and pc() < deadline:
                    m = bus.recv(0.01)
                    if m is not None and m.arbitration_id in tpdo:
                        got.add(m.arbitration_id)
                t1 = pc()
                if got != tpdo:
                    lost += 1
                elif k >= 200:
                    out.append(t1 - t0)
        finally:
            bus.shutdown()
            proc.terminate()
            proc.wait(10)
    if lost:
        print(f"udp: {lost} cycles without all 3 TPDOs within 50 ms", file=sys.stderr)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--udp", action="store_true", help="also: round trip to a sim-target process on udp")
    args = ap.parse_args()
    n = args.cycles
    full = bench_emulator(n)
    wire = bench_emulator(n, plant=NoPlant(), tag="noplant")
    plant = bench_plant(n)
    codec = {
        (who, sent): fn(n, sent)
        for who, fn in (("ours", bench_codec_ours), ("canopen", bench_codec_canopen))
        for sent in (True, False)
    }
    us = 1e6
    med = statistics.median
    res = {
        "cycles": n,
        "sync_handler_us": med(full["sync_handler"]) * us,
        "sync_handler_p99_us": _pct(full["sync_handler"], 0.99) * us,
        "sync_frame_us": med(full["sync_frame"]) * us,
        "rpdo_frame_us": med(full["rpdo_frame"]) * us,
        "cycle_us": med(full["cycle"]) * us,
        "cycle_p99_us": _pct(full["cycle"], 0.99) * us,
        "wire_path_us": med(wire["sync_handler"]) * us,
        "plant_us": med(plant) * us,
        "codec_ours_us": med(codec["ours", True]) * us,
        "codec_canopen_us": med(codec["canopen", True]) * us,
        "codec_ours_nobus_us": med(codec["ours", False]) * us,
        "codec_canopen_nobus_us": med(codec["canopen", False]) * us,
    }
    res["ratio_sync_handler_to_plant"] = res["sync_handler_us"] / res["plant_us"]
    res["ratio_codec_canopen_to_ours"] = res["codec_canopen_us"] / res["codec_ours_us"]
    res["ratio_codec_canopen_to_ours_nobus"] = res["codec_canopen_nobus_us"] / res["codec_ours_nobus_us"]
    res["max_sync_rate_hz"] = 1e6 / res["cycle_us"]
    if args.udp:
        rt = bench_udp(min(n, 3000))
        res["udp_round_trip_us"] = statistics.median(rt) * us
        res["udp_round_trip_p99_us"] = _pct(rt, 0.99) * us
        res["udp_lockstep_rate_hz"] = 1e6 / res["udp_round_trip_us"]
    for k, v in res.items():
        print(f"{k:34s} {v:10.2f}" if isinstance(v, float) else f"{k:34s} {v:10d}")
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in res.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
