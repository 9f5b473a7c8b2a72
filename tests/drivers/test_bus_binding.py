"""A udp_multicast bus receives only its group (issue 21, point 5): python-can binds its socket
to `("", port)`, so a unicast datagram from the network to that port reached the rig's bus (a
forged TPDO to the master, a forged RPDO to the emulator). `drivers.bus.open_bus` binds the
bus's sockets to the group's address instead (`bind_to_group`, what python-can's
`_create_socket` could do itself). Loopback only: the forged datagrams go to [::1] and
127.0.0.1, the frames to the interface-local group.
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus
from hil.ports import free_udp_port
from hil.procs import PARENT_ENV

ROOT = Path(__file__).resolve().parents[2]
FORGED = can.Message(arbitration_id=0x181, data=b"\xde\xad\xbe\xef\x00\x00\x00\x00", is_extended_id=False)
GOOD = can.Message(arbitration_id=0x181, data=b"\x01\x02\x03\x04\x05\x06\x07\x08", is_extended_id=False)


def _forge(port: int) -> None:
    """A python-can datagram sent by unicast to the bus's port, on IPv6 and IPv4 loopback."""
    for family, host in ((socket.AF_INET6, "::1"), (socket.AF_INET, "127.0.0.1")):
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.sendto(pack_message(FORGED), (host, port))


def _frames(bus: can.BusABC, wait_s: float) -> list[bytes]:
    got, end = [], time.monotonic() + wait_s
    while (msg := bus.recv(max(0.0, end - time.monotonic()))) is not None:
        got.append(bytes(msg.data))
    return got


def test_a_unicast_datagram_to_the_port_does_not_reach_the_bus() -> None:
    port = free_udp_port()
    master = open_bus(BusConfig(interface="udp_multicast", port=port))
    drive = open_bus(BusConfig(interface="udp_multicast", port=port))
    try:
        _forge(port)
        drive.send(GOOD)  # the group's frames still arrive, after the forged ones
        assert _frames(master, 0.5) == [GOOD.data]
        _forge(master.source_port)  # nor to the port a bus sends from
        _forge(drive.source_port)
        assert _frames(master, 0.2) == [] and _frames(drive, 0.2) == []
    finally:
        master.shutdown()
        drive.shutdown()


def test_python_cans_own_socket_is_why() -> None:
    """The defect, on python-can's bus as it opens it: the forged datagram is delivered."""
    port = free_udp_port()
    bus = can.Bus(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=port)
    try:
        _forge(port)
        assert bytes(FORGED.data) in _frames(bus, 0.5)
    finally:
        bus.shutdown()


def test_a_stock_python_can_bus_on_the_group_hears_ours_and_is_heard() -> None:
    port = free_udp_port()
    ours = open_bus(BusConfig(interface="udp_multicast", port=port))
    stock = can.Bus(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=port)
    try:
        ours.send(GOOD)
        assert _frames(stock, 0.5) == [GOOD.data]
        stock.send(FORGED)
        assert _frames(ours, 0.5) == [FORGED.data]
    finally:
        ours.shutdown()
        stock.shutdown()


# ----------------------------------------------------------------------------- a whole rig
def _tree(root: int) -> set[int]:
    parent = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    text = f.read()
            except OSError:
                continue
            parent[int(name)] = int(text[text.rindex(")") + 2 :].split()[1])
    pids, grew = {root}, True
    while grew:
        more = {p for p, pp in parent.items() if pp in pids} - pids
        pids |= more
        grew = bool(more)
    return pids


def _inet_sockets(pids: set[int]) -> set[tuple[str, str, str, int]]:
    """(command, protocol, local address as /proc/net prints it, port) of the IP sockets of `pids`."""
    inode_of: dict[int, str] = {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")[:80]
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inode_of[int(link[8:-1])] = cmd
        except OSError:
            continue  # gone meanwhile
    found = set()
    for proto in ("udp", "udp6", "tcp", "tcp6"):
        with open(f"/proc/net/{proto}") as f:
            for line in f.read().splitlines()[1:]:
                cells = line.split()
                if int(cells[9]) in inode_of:
                    address, port = cells[1].split(":")
                    found.add((inode_of[int(cells[9])], proto, address, int(port, 16)))
    return found


def _proc_address(group: str) -> str:
    """An IPv6 address as /proc/net/udp6 prints it (four 32-bit words in host order)."""
    return "".join(f"{w:08X}" for w in struct.unpack("=4I", socket.inet_pton(socket.AF_INET6, group)))


@pytest.mark.timeout(180)
def test_no_socket_of_a_demos_processes_is_bound_to_a_wildcard_address(tmp_path: Path) -> None:
    """`hil demo --lockstep --cycles 1` (the demo's processes: hil, sim-target, the telemetry
    relay, the dashboard), its sockets sampled every 50 ms while it runs."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop(PARENT_ENV, None)
    demo = subprocess.Popen(
        [sys.executable, "-m", "hil", "demo", "--lockstep", "--cycles", "1", "--out", str(tmp_path)],
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    seen: set[tuple[str, str, str, int]] = set()
    try:
        while demo.poll() is None:
            seen |= _inet_sockets(_tree(demo.pid))
            time.sleep(0.05)
        out = demo.stdout.read() if demo.stdout else ""
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 0, out[-3000:]
    wildcard = sorted(s for s in seen if set(s[2]) == {"0"})
    assert not wildcard, f"bound to a wildcard address: {wildcard}"
    group = _proc_address(LOCAL_MULTICAST_GROUP)
    on_group = {s[0].split()[2] for s in seen if s[1] == "udp6" and s[2] == group}
    assert {"hil", "sim_target"} <= on_group, sorted(seen)  # both ends of the bus were seen
