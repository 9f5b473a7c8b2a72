#!/usr/bin/env python3
"""Your own CANopen master against `sim-target`: python-can and canopen only, none of our code.

Start the emulated Delta robot in one terminal (udp_multicast on the interface-local group;
pick a port of your own and set it in the config's [can] extra = { port = ... }):

    sim-target --config my-sim-target.toml

and this script in another:

    python examples/own_master.py --port 43113

It does what any CiA 402 master does with these drives: NMT, identity by SDO, the PDO maps
read and one remapped, the CiA 402 state machine walked with canopen's `BaseNode402`, a few
hundred cycles of cyclic synchronous torque (mode 10) with SYNC from this script holding the
arms where they are (a PD law on the TPDO feedback), then disable. It prints what it does and,
last, one JSON line with the figures.

What an integrator trips over, each handled below where it happens:
1. A python-can udp_multicast socket has the kernel's default receive buffer (~208 KiB here),
   a couple of hundred frames (a receiver not reading kept 256 of 2000): a master that does
   not read for a few ms (the GIL, a slow SDO callback) silently loses TPDOs. Raise SO_RCVBUF
   (with 1 MiB all 2000 were kept); python-can has no option for it, so
   `raise_receive_buffer` reaches its socket.
2. A udp_multicast bus hears its own frames (multicast loopback; python-can refuses
   `receive_own_messages`). canopen then takes the echo of its own RPDO for a received one and
   overwrites the values you have just set. Filter the bus to the COB-IDs the master consumes.
3. canopen treats a synchronous RPDO (transmission type 0-240) as periodic: the
   `BaseNode402.controlword` setter only updates the map and never sends it. Without
   `rpdo.start(period)` or `rpdo.transmit()` by hand each cycle (here: `Cycler`, one thread
   for RPDOs and SYNC) the controlword never reaches the drive and the state walk times out.
4. The drive applies a synchronous RPDO at the next SYNC and answers each SYNC with its
   synchronous TPDO, so SYNC must run during the state walk as well.
5. `BaseNode402.op_mode = ...` logs and swallows its errors: read 0x6061 back yourself.
   Its confirmation needs 0x6061 in a TPDO (or SDO), which is why TPDO2 is remapped here.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import socket
import sys
import threading
import time
from pathlib import Path

import can
import canopen
from canopen.sdo.exceptions import SdoError

# The interface-local IPv6 group (scope ff11: never leaves this host) sim-target uses by
# default; the same string as drivers.bus.LOCAL_MULTICAST_GROUP.
LOCAL_MULTICAST_GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"
DEFAULT_EDS = Path(__file__).resolve().parents[1] / "drivers" / "data" / "delta_drive.eds"
RECEIVE_BUFFER_BYTES = 1 << 20

# Scaling of these drives (from the EDS: 0x608F encoder increments, 0x6076 rated torque).
COUNTS_PER_RAD = 2**20 / (2 * math.pi)
PERMILLE_PER_NM = 1000 / 10.0  # 0x6071 is in per mille of 0x6076 = 10 N m
# PID hold of the start position. A joint is ~0.015 kg m2 and the feedback is 1-2 periods old
# (TPDO1 of the last SYNC, torque applied at the next): stiffer gains go unstable at 10 ms.
# The integral takes the gravity load (~0.9 N m) off the proportional term.
KP_NM_PER_RAD = 12.0
KD_NM_S_PER_RAD = 0.4
KI_NM_PER_RAD_S = 40.0
CIA402_PROFILE = 0x192  # device type low word: CiA 402 drive

# COB-ID function codes a master consumes (CiA 301 pre-defined connection set).
EMCY, TPDO1, TPDO2, SDO_TX, HEARTBEAT = 0x080, 0x180, 0x280, 0x580, 0x700


class ExampleError(Exception):
    """Something the drives did not do: printed as one line, exit code 1."""


def raise_receive_buffer(bus: can.BusABC, size: int) -> tuple[int, int]:
    """SO_RCVBUF of a python-can udp_multicast bus to `size`: (before, after) in bytes.

    Linux reports twice the size set (its bookkeeping) and caps an unprivileged request at
    net.core.rmem_max; as root SO_RCVBUFFORCE passes the cap.
    """
    sock: socket.socket = bus._multicast._socket  # python-can 4.x: no public option for it
    before = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2 < size and hasattr(socket, "SO_RCVBUFFORCE"):
        with contextlib.suppress(PermissionError):  # not root: stays capped
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUFFORCE, size)
    after = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2
    if after < size:
        print(
            f"warning: receive buffer {after} bytes, not {size}: raise net.core.rmem_max "
            f"(sysctl -w net.core.rmem_max={size}) or TPDOs will be dropped in bursts",
            file=sys.stderr,
        )
    return before, after


def consumed_ids_filter(node_ids: list[int]) -> list[dict[str, int]]:
    """python-can filters for what the master receives: EMCY, TPDO1/2, SDO replies, heartbeat
    of each drive; not the SYNC, NMT, RPDOs and SDO requests it sends itself (trap 2)."""
    return [
        {"can_id": base + n, "can_mask": 0x7FF}
        for n in node_ids
        for base in (EMCY, TPDO1, TPDO2, SDO_TX, HEARTBEAT)
    ]


def identity(node: canopen.BaseNode402) -> dict[str, object]:
    """Device type, name and identity read by SDO (expedited and segmented uploads)."""
    ident = node.sdo["Identity object"]
    info = {
        "device_type": node.sdo["Device type"].raw,
        "name": node.sdo["Manufacturer device name"].raw,
        "vendor_id": ident["Vendor-ID"].raw,
        "product_code": ident["Product code"].raw,
        "revision": ident["Revision number"].raw,
        "serial": ident["Serial number"].raw,
        # Manufacturer object of these drives: the EDS revision their dictionary comes from.
        "eds_revision": node.sdo["EDS file revision"].raw,
    }
    if info["device_type"] & 0xFFFF != CIA402_PROFILE:
        raise ExampleError(f"node {node.id}: device type 0x{info['device_type']:08X} is not a CiA 402 drive")
    expected = node.object_dictionary["EDS file revision"].default
    if info["eds_revision"] != expected:
        raise ExampleError(
            f"node {node.id}: its dictionary is EDS revision 0x{info['eds_revision']:04X}, "
            f"this EDS is 0x{expected:04X}: use the drive's EDS"
        )
    return info


def map_pdos(node: canopen.BaseNode402) -> None:
    """Read every PDO map over SDO, remap TPDO2 to statusword + mode display (event driven),
    write it back (canopen invalidates the PDO, empties the map, writes, re-validates:
    CiA 301's order), then let BaseNode402 find its objects in the maps read back."""
    node.tpdo.read()
    node.rpdo.read()
    tpdo2 = node.tpdo[2]
    tpdo2.clear()
    tpdo2.add_variable("Statusword")
    tpdo2.add_variable("Modes of operation display")
    tpdo2.trans_type = 255  # on change, and on the event timer
    tpdo2.event_timer = 50  # ms
    tpdo2.enabled = True
    tpdo2.save()
    node.setup_402_state_machine(read_pdos=True)  # reads all maps back from the drive
    for name, pdo in (("RPDO1", node.rpdo[1]), ("TPDO1", node.tpdo[1]), ("TPDO2", node.tpdo[2])):
        objs = ", ".join(v.name for v in pdo)
        print(f"node {node.id}: {name} 0x{pdo.cob_id:03X} type {pdo.trans_type}: {objs}")
    if [v.name for v in node.rpdo[1]] != ["Target torque", "Controlword"]:
        raise ExampleError(f"node {node.id}: RPDO1 is not target torque + controlword")


class Cycler:
    """RPDO1 of every node, then SYNC, every period, from one thread (trap 3 and 4).

    canopen's own way is `node.rpdo[1].start(period)` and `network.sync.start(period)`, but
    those are separate python-can threads: on a loaded machine they drift apart, ten SYNCs
    pass without an RPDO and the drives fault (RPDO timeout, EMCY 0x8250). One thread sending
    RPDOs then SYNC keeps the pair together.
    """

    def __init__(self, network: canopen.Network, nodes: list[canopen.BaseNode402], period_s: float) -> None:
        self._network, self._nodes, self.period_s = network, nodes, period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def cycle(self) -> None:
        for node in self._nodes:
            node.rpdo[1].transmit()  # a synchronous RPDO: canopen never sends it by itself
        self._network.sync.transmit()

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="cycler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._thread = None

    def _run(self) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            self.cycle()
            t_next = max(t_next + self.period_s, time.monotonic())  # no catch-up burst
            self._stop.wait(t_next - time.monotonic())


def walk(nodes: list[canopen.BaseNode402], target: str) -> None:
    for node in nodes:
        node.state = target  # blocking poll (<= 0.8 s); RPDO1 and SYNC must be running
        print(f"node {node.id}: {node.state}")


def run(args: argparse.Namespace) -> dict[str, object]:
    node_ids = args.nodes
    period_s = args.period_ms / 1e3
    bus = can.Bus(interface="udp_multicast", channel=args.channel, port=args.port)
    before, after = raise_receive_buffer(bus, RECEIVE_BUFFER_BYTES)  # trap 1
    print(f"receive buffer: {before} -> {after} bytes")
    bus.set_filters(consumed_ids_filter(node_ids))  # trap 2
    network = canopen.Network(bus)
    network.connect()  # starts canopen's Notifier thread on our bus
    nodes = [canopen.BaseNode402(n, str(args.eds)) for n in node_ids]
    for node in nodes:
        network.add_node(node)
    cycler = Cycler(network, nodes, period_s)
    try:
        return _session(network, nodes, cycler, args.cycles, args.boot_timeout_s)
    finally:
        cycler.stop()
        network.disconnect()  # stops the Notifier and shuts the bus down


def _session(
    network: canopen.Network,
    nodes: list[canopen.BaseNode402],
    cycler: Cycler,
    cycles: int,
    boot_timeout_s: float,
) -> dict[str, object]:
    period_s = cycler.period_s
    for node in nodes:
        # A drive that is still booting drops what it is sent: wait for its heartbeat (or
        # boot-up) first. sim-target's drives produce one from power-on (heartbeat_ms).
        try:
            node.nmt.wait_for_heartbeat(timeout=boot_timeout_s)
        except canopen.nmt.NmtError:
            raise ExampleError(
                f"no heartbeat from node {node.id} within {boot_timeout_s:g} s: is sim-target "
                "running on this group and port?"
            ) from None
        # canopen's timeouts (SDO 0.3 s, state 0.4/0.8 s, TPDO 0.2 s) are short for a loaded
        # machine; a TPDO2 seen twice counts as periodic, so its 50 ms event timer must beat them.
        node.sdo.RESPONSE_TIMEOUT = 1.0
        node.TIMEOUT_CHECK_TPDO = 1.0
        node.TIMEOUT_SWITCH_OP_MODE = 2.0
        node.TIMEOUT_SWITCH_STATE_SINGLE = 2.0
        node.TIMEOUT_SWITCH_STATE_FINAL = 4.0
    network.nmt.state = "PRE-OPERATIONAL"  # broadcast (node id 0)
    for node in nodes:
        node.sdo["Producer heartbeat time"].raw = 100  # ms
        state = node.nmt.wait_for_heartbeat(timeout=1.0)
        info = identity(node)
        print(
            f"node {node.id}: {state}, {info['name']!r}, vendor 0x{info['vendor_id']:08X}, "
            f"product 0x{info['product_code']:08X}, revision 0x{info['revision']:08X}, "
            f"device type 0x{info['device_type']:08X}"
        )
        node.sdo["Communication cycle period"].raw = round(period_s * 1e6)  # us, the SYNC period
        map_pdos(node)
        node.rpdo[1]["Target torque"].raw = 0
        node.rpdo[1]["Controlword"].raw = 0

    network.nmt.state = "OPERATIONAL"  # PDOs flow from here on
    cycler.start()  # traps 3 and 4: RPDO1 and SYNC from here on, while the walk polls
    for node in nodes:
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        mode = node.sdo["Modes of operation display"].raw  # trap 5: check it yourself
        if mode != 10:
            raise ExampleError(f"node {node.id}: mode of operation display is {mode}, not 10 (CST)")
    walk(nodes, "OPERATION ENABLED")

    # Cyclic synchronous torque, SYNC by hand: each cycle computes the torque from the TPDO1s
    # of the last SYNC, sends RPDO1 then SYNC (the drive applies it at that SYNC and answers
    # with TPDO1), and waits for those answers until its deadline.
    cycler.stop()
    time.sleep(2 * period_s)  # the TPDO1s of the cycler's SYNCs arrive before we count ours
    received = {node.id: 0 for node in nodes}
    lock = threading.Lock()
    counting = threading.Event()
    counting.set()

    def counter(node_id: int):
        def count(pdo_map: canopen.pdo.PdoMap) -> None:  # canopen's Notifier thread
            with lock:
                if counting.is_set():
                    received[node_id] += 1

        return count

    for node in nodes:
        node.tpdo[1].add_callback(counter(node.id))
    q0_rad = {n.id: n.tpdo[1]["Position actual value"].raw / COUNTS_PER_RAD for n in nodes}
    max_dev_rad = dict.fromkeys(q0_rad, 0.0)
    e_int = dict.fromkeys(q0_rad, 0.0)  # rad s
    late = 0
    stale = 0  # a drive's TPDO1 not there within 5 periods of its SYNC (late or lost)
    t_next = time.monotonic()
    for _ in range(cycles):
        for node in nodes:
            q_rad = node.tpdo[1]["Position actual value"].raw / COUNTS_PER_RAD
            qd_rad_s = node.tpdo[1]["Velocity actual value"].raw / COUNTS_PER_RAD
            max_dev_rad[node.id] = max(max_dev_rad[node.id], abs(q_rad - q0_rad[node.id]))
            e_rad = q_rad - q0_rad[node.id]
            e_int[node.id] += e_rad * period_s
            tau_nm = -KP_NM_PER_RAD * e_rad - KD_NM_S_PER_RAD * qd_rad_s - KI_NM_PER_RAD_S * e_int[node.id]
            node.rpdo[1]["Target torque"].raw = max(-2300, min(2300, round(tau_nm * PERMILLE_PER_NM)))
        with lock:
            expected = {k: v + 1 for k, v in received.items()}
        cycler.cycle()  # RPDO1s, then SYNC
        t_next += period_s
        # The answers to this SYNC: the next cycle computes from them. On a loaded machine
        # they may take longer than a period; waiting (up to half the drives' 10-period SYNC
        # loss time) slows the loop down rather than closing it on stale feedback.
        answer_deadline = time.monotonic() + 5 * period_s
        while time.monotonic() < answer_deadline:
            with lock:
                if all(received[k] >= v for k, v in expected.items()):
                    break
            time.sleep(0.0002)
        with lock:
            stale += sum(received[k] < v for k, v in expected.items())
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            late += 1  # an overrun: the deadline moves on, no catch-up burst
            t_next = time.monotonic()
    # Stragglers of the last SYNCs; well inside the drives' SYNC-loss time (10 periods).
    deadline = time.monotonic() + 5 * period_s
    while time.monotonic() < deadline and min(received.values()) < cycles:
        time.sleep(0.001)
    with lock:
        got = dict(received)
        counting.clear()  # count only the answers to the hand-sent SYNCs
    # The drives are still in Operation enabled and watch for SYNC and RPDO1: back to the
    # cycler at once (the last torque held), before anything slow such as SDO.
    cycler.start()
    final = {
        n.id: {
            "pos_counts": n.tpdo[1]["Position actual value"].raw,
            "vel_counts_s": n.tpdo[1]["Velocity actual value"].raw,
            "torque_permille": n.sdo["Torque actual value"].raw,
            "state": n.state,
        }
        for n in nodes
    }
    for n in nodes:
        f = final[n.id]
        print(
            f"node {n.id}: q {f['pos_counts'] / COUNTS_PER_RAD:+.4f} rad, "
            f"qd {f['vel_counts_s'] / COUNTS_PER_RAD:+.4f} rad/s, torque {f['torque_permille']} per mille, "
            f"max deviation {max_dev_rad[n.id] * 1e3:.2f} mrad, TPDO1 {got[n.id]}/{cycles}"
        )

    faulted = [n for n in nodes if final[n.id]["state"] != "OPERATION ENABLED"]
    for n in nodes:
        for e in n.emcy.log:  # canopen's EMCY consumer keeps every EMCY of the node
            print(f"node {n.id}: EMCY 0x{e.code:04X} register 0x{e.register:02X} data {e.data.hex()}")
    if faulted:
        raise ExampleError(
            "left Operation enabled during the cyclic phase: "
            + ", ".join(f"node {n.id} ({final[n.id]['state']})" for n in faulted)
            + f"; {late} of {cycles} cycles late"
        )

    for node in nodes:  # back to Switch on disabled, then pre-operational
        node.rpdo[1]["Target torque"].raw = 0  # the cycler sends it
    walk(nodes, "SWITCH ON DISABLED")
    cycler.stop()
    network.nmt.state = "PRE-OPERATIONAL"
    return {
        "nodes": [n.id for n in nodes],
        "cycles": cycles,
        "period_ms": period_s * 1e3,
        "late_cycles": late,
        "stale_tpdo1": stale,
        "tpdo1_received": got,
        "max_deviation_mrad": {k: round(v * 1e3, 3) for k, v in max_dev_rad.items()},
        "final_error_mrad": {
            n.id: round((final[n.id]["pos_counts"] / COUNTS_PER_RAD - q0_rad[n.id]) * 1e3, 3) for n in nodes
        },
        "final": final,
        "end_state": {n.id: n.state for n in nodes},
    }


def _node_ids(text: str) -> list[int]:
    try:
        ids = [int(n) for n in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of node ids") from None
    if not ids or any(not 1 <= n <= 127 for n in ids) or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"{text!r}: node ids are distinct and 1-127")
    return ids


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, required=True, help="UDP port of sim-target's [can] extra.port")
    p.add_argument("--channel", default=LOCAL_MULTICAST_GROUP, help="multicast group (interface-local)")
    p.add_argument("--nodes", type=_node_ids, default=[1, 2, 3], help="node ids, comma separated")
    p.add_argument("--cycles", type=int, default=300, help="cyclic synchronous torque cycles")
    p.add_argument("--period-ms", type=float, default=10.0, help="SYNC period (1-100 ms)")
    p.add_argument("--boot-timeout-s", type=float, default=10.0, help="wait this long for the drives")
    p.add_argument("--eds", type=Path, default=DEFAULT_EDS, help="the drives' EDS")
    args = p.parse_args(argv)
    if args.cycles < 1:
        p.error(f"--cycles {args.cycles}: at least 1")
    if not 1.0 <= args.period_ms <= 100.0:
        p.error(f"--period-ms {args.period_ms}: outside 1-100 ms")
    if not args.eds.is_file():
        p.error(f"--eds {args.eds}: no such file")
    try:
        summary = run(args)
    except (ExampleError, SdoError, RuntimeError, ValueError) as exc:
        print(f"own_master: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
