"""One contract, every transport: virtual (in-process peer thread, always), udp_multicast across
two processes on the interface-local group (always), socketcan on vcan0 where it exists.

The peer is tests/drivers/can_peer.py; it talks to the master only through CAN frames.
"""

from __future__ import annotations

import contextlib
import os
import random
import statistics
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from drivers.bringup import ExpectedIdentity, bring_up
from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus
from drivers.cyclic import CyclicMaster
from drivers.errors import BringUpError
from drivers.layouts import PerDriveLayout
from drivers.supervision import EventKind
from drivers.units import Scaling
from tests.drivers import can_peer as cp

ROOT = Path(__file__).resolve().parents[2]
NO_VCAN = "no vcan0: this kernel has no SocketCAN; run scripts/setup-vcan.sh on a Linux host"
TRANSPORTS = ["virtual", "udp_multicast", pytest.param("socketcan", marks=pytest.mark.vcan)]


class PeerHandle:
    def __init__(self, bus: can.BusABC, stop=None, proc=None, thread=None):
        self.bus = bus
        self._stop, self._proc, self._thread = stop, proc, thread

    def ctrl(self, *data: int) -> None:
        self.bus.send(can.Message(arbitration_id=cp.CTRL_ID, is_extended_id=True, data=bytes(data)))

    def reply(self, op: int, timeout: float = 2.0) -> bytes:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is not None and msg.arbitration_id == cp.REPLY_ID and msg.data[0] == op:
                return bytes(msg.data)
        raise AssertionError(f"no reply to peer command 0x{op:02X}")

    def configure(self, mode=cp.MODE_NORMAL, node=0, nodes=(1, 2, 3), delay_ms=0) -> None:
        mask = sum(1 << (n - 1) for n in nodes)
        self.ctrl(0x01, mask, mode, node, delay_ms & 0xFF, delay_ms >> 8)
        self.reply(0x01)

    def stats(self) -> tuple[int, int]:
        self.ctrl(0x06)
        _, own, syncs = struct.unpack("<BHH", self.reply(0x06))
        return own, syncs

    def wait_ready(self, timeout: float = 15.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ctrl(0x04)
            msg = self.bus.recv(0.1)
            while msg is not None:
                if msg.arbitration_id == cp.REPLY_ID and msg.data[:1] == b"\x04":
                    # flush duplicate pongs of earlier pings
                    while self.bus.recv(0.05) is not None:
                        pass
                    return
                msg = self.bus.recv(0.0)
        raise AssertionError("peer did not answer")

    def close(self) -> None:
        with contextlib.suppress(can.CanError):
            self.ctrl(0x05)
        if self._thread is not None:
            self._stop.set()
            self._thread.join(5)
        if self._proc is not None:
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5)
        self.bus.shutdown()


def _spawn(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-m", "tests.drivers.can_peer", *args, "--max-seconds", "60"], cwd=ROOT, env=env
    )


@pytest.fixture(params=TRANSPORTS)
def peer(request):
    kind = request.param
    if kind == "virtual":
        channel = f"contract-{uuid.uuid4().hex}"
        bus = open_bus(BusConfig(interface="virtual", channel=channel))
        peer_bus = open_bus(BusConfig(interface="virtual", channel=channel))
        stop = threading.Event()
        th = threading.Thread(target=cp.Peer(peer_bus).run, args=(stop,), daemon=True)
        th.start()
        handle = PeerHandle(bus, stop=stop, thread=th)
    elif kind == "udp_multicast":
        # A port of our own: other test runs on this host use the same group.
        port = random.randint(20_000, 60_000)
        bus = open_bus(BusConfig(interface="udp_multicast", extra={"port": port}))
        proc = _spawn(
            ["--interface", "udp_multicast", "--channel", LOCAL_MULTICAST_GROUP, "--port", str(port)]
        )
        handle = PeerHandle(bus, proc=proc)
    else:
        if not Path("/sys/class/net/vcan0").exists():
            pytest.skip(NO_VCAN)
        bus = open_bus(BusConfig(interface="socketcan", channel="vcan0"))
        proc = _spawn(["--interface", "socketcan", "--channel", "vcan0"])
        handle = PeerHandle(bus, proc=proc)
    try:
        handle.wait_ready()
        yield handle
    finally:
        handle.close()
        if kind == "virtual":
            peer_bus.shutdown()


def _master(bus, **kw):
    return CyclicMaster(bus, PerDriveLayout(node_ids=(1, 2, 3)), [Scaling()] * 3, **kw)


def test_frames_arrive_in_order_both_ways(peer):
    got = []

    def take(timeout):
        msg = peer.bus.recv(timeout)
        while msg is not None:
            if msg.arbitration_id == cp.ECHO_ID:
                got.append(msg.data[0] | msg.data[1] << 8)
            msg = peer.bus.recv(0.0)

    # In chunks of 10 (a control cycle's worth): on udp_multicast a socket also queues its
    # own datagrams, and a long unread burst would overflow the kernel's receive buffer.
    for seq in range(100):
        peer.ctrl(0x02, seq & 0xFF, seq >> 8)
        if seq % 10 == 9:
            take(0.002)
    end = time.monotonic() + 5
    while len(got) < 100 and time.monotonic() < end:
        take(0.1)
    assert got == list(range(100))
    peer.ctrl(0x03, 100)
    got = []
    end = time.monotonic() + 5
    while len(got) < 100 and time.monotonic() < end:
        msg = peer.bus.recv(0.5)
        if msg is not None and msg.arbitration_id == cp.BURST_ID:
            got.append(struct.unpack("<H", msg.data)[0])
    assert got == list(range(100))


def test_own_frames_are_never_received(peer):
    for k in range(50):
        peer.bus.send(can.Message(arbitration_id=0x6E0, is_extended_id=False, data=bytes([k])))
    end = time.monotonic() + 0.2
    while (left := end - time.monotonic()) > 0:
        msg = peer.bus.recv(left)
        assert msg is None or msg.arbitration_id != 0x6E0, "the master received its own frame"
    # The peer did not get its own TPDOs back either (own frames it received: 0).
    master = _master(peer.bus)
    for _ in range(10):
        master.send_sync()
        master.collect(time.monotonic_ns() + 100_000_000)
    own, syncs = peer.stats()
    assert own == 0 and syncs == 10


def test_recv_timeout_is_honoured(peer):
    for timeout in (0.0, 0.02, 0.05):
        t0 = time.monotonic()
        assert peer.bus.recv(timeout) is None
        dt = time.monotonic() - t0
        assert timeout <= dt + 1e-3 and dt < timeout + 0.05


def test_cyclic_exchange_values_and_counter(peer):
    master = _master(peer.bus)
    for _ in range(30):
        master.send_sync()
        fb = master.collect(time.monotonic_ns() + 100_000_000)
        assert fb.all_fresh and fb.fresh_mask == 0b111
        c = fb.sync_counter
        assert list(fb.pos_counts) == [1000 * c + n for n in (1, 2, 3)]
        assert list(fb.vel_counts) == [-n * c for n in (1, 2, 3)]
        master.send_torques([0.0, 0.0, 0.0])
    assert master.counters.missing == [0, 0, 0]
    assert master.counters.unexpected == 0 and master.counters.malformed == [0, 0, 0]


@pytest.fixture
def short_switch_interval():
    # As the control process does (FIELD-NOTES): with the in-process peer thread of the
    # virtual transport, the default 5 ms GIL switch interval would dominate the tail.
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    yield
    sys.setswitchinterval(old)


def test_collect_never_blocks_past_its_deadline(peer, short_switch_interval):
    peer.configure(cp.MODE_SKIP, node=2)
    master = _master(peer.bus)
    calls = []  # (time of the call, timeout asked) of every recv the master makes
    recv = peer.bus.recv

    def recording_recv(timeout=None):
        calls.append((time.monotonic_ns(), timeout))
        return recv(timeout)

    master.bus = _Proxy(peer.bus, recv=recording_recv)
    over_us = []
    for _ in range(15):
        master.send_sync()
        deadline = time.monotonic_ns() + 40_000_000
        calls.clear()
        fb = master.collect(deadline)
        over_us.append((time.monotonic_ns() - deadline) / 1e3)
        assert list(fb.fresh) == [True, False, True]
        # The property of our code, independent of the scheduler: every recv has a timeout
        # (never None), and a blocking one ends by its timeout ~200 us before the deadline
        # (50 us allowed for the call itself); the rest are non-blocking polls.
        assert calls and all(timeout is not None and timeout >= 0 for _, timeout in calls)
        assert all(t + timeout * 1e9 <= deadline - 150_000 for t, timeout in calls if timeout > 0)
    assert master.counters.missing == [0, 15, 0] and master.counters.incomplete_cycles == 15
    # The wall clock only as a sanity bound: a recv that outlived the deadline would overshoot
    # by up to its whole 40 ms; what remains here is one poll and the scheduler (this VM,
    # idle: median ~5-25 us; under the load of other test runs: a few hundred us). The figure
    # itself is measured and reported by benchmarks/bench_cyclic.py.
    assert statistics.median(over_us) < 1000, over_us


class _Proxy:
    """The bus with one attribute replaced."""

    def __init__(self, bus, **attrs):
        self._bus = bus
        self.__dict__.update(attrs)

    def __getattr__(self, name):
        return getattr(self._bus, name)


def test_malformed_frames_are_counted_and_dropped(peer):
    peer.configure(cp.MODE_MALFORMED, node=3)
    master = _master(peer.bus)
    for _ in range(8):
        master.send_sync()
        fb = master.collect(time.monotonic_ns() + 60_000_000)
        assert list(fb.fresh) == [True, True, False]
    c = master.counters
    assert c.malformed == [0, 0, 8] and c.missing == [0, 0, 8]


def test_late_and_duplicate_frames_are_counted(peer):
    peer.configure(cp.MODE_LATE, node=1, delay_ms=60)
    master = _master(peer.bus)
    for k in range(6):
        master.send_sync()
        master.collect(time.monotonic_ns() + 40_000_000)
        # (on udp_multicast these come back to us, queued before the late frame)
        master.send_torques([0.0, 0.0, 0.0])
        end = time.monotonic() + 2.0  # the late frame arrives between the cycles
        while master.counters.late[0] <= k and time.monotonic() < end:
            time.sleep(0.005)
            master.poll()
    c = master.counters
    assert c.missing == [6, 0, 0] and c.late == [6, 0, 0] and c.duplicate == [0, 0, 0]
    peer.configure(cp.MODE_DUPLICATE, node=3)
    master = _master(peer.bus)
    for _ in range(10):
        master.send_sync()
        master.collect(time.monotonic_ns() + 100_000_000)
        time.sleep(0.005)
    master.poll()  # the last cycle's second frame came after collect returned
    c = master.counters
    assert c.duplicate == [0, 0, 10] and c.missing == [0, 0, 0]


def test_supervision_frames_and_unknown_ids(peer):
    peer.configure(cp.MODE_JUNK)
    master = _master(peer.bus)
    for _ in range(5):
        master.send_sync()
        master.collect(time.monotonic_ns() + 100_000_000)
        time.sleep(0.01)
    master.send_sync()  # drains what came after the TPDOs
    c = master.counters
    assert c.emcy >= 4 and c.heartbeats >= 4 and c.statuswords[0] >= 4
    assert c.malformed[2] >= 4  # the 2-byte heartbeat of node 3
    assert c.unexpected >= 8  # 0x6E1 and the extended id
    events = master.supervisor.drain()
    emcy = [e for e in events if e.kind is EventKind.EMCY]
    assert emcy and emcy[0].node_id == 2 and "heartbeat" in emcy[0].text
    states = [e for e in events if e.kind is EventKind.DRIVE_STATE]
    assert states and states[0].node_id == 1 and "Operation enabled" in states[0].text
    assert master.fb.enabled_mask == 0b001


def test_bring_up_over_the_transport_and_its_named_errors(peer):
    def up(node, **kw):
        return bring_up(
            peer.bus, PerDriveLayout(node_ids=(node,)), Scaling(), 0.001, 20, sdo_timeout_s=0.15, **kw
        )

    with pytest.raises(BringUpError) as ei:
        up(9)  # nobody there
    assert (ei.value.node_id, ei.value.step, ei.value.index) == (9, "device type", 0x1000)
    assert "no SDO answer" in str(ei.value) and "node 9" in str(ei.value)

    peer.ctrl(0x07, 5, 1)  # a CiA 401 device
    peer.reply(0x07)
    with pytest.raises(BringUpError) as ei:
        up(5)
    assert (ei.value.node_id, ei.value.step) == (5, "device type") and "not a CiA 402" in str(ei.value)

    peer.ctrl(0x07, 6, 2)  # another vendor
    peer.reply(0x07)
    with pytest.raises(BringUpError) as ei:
        up(6, expected_identity=ExpectedIdentity(vendor_id=0x00D17A00))
    assert (ei.value.node_id, ei.value.step) == (6, "identity")
    assert "0x0BADCAFE, expected 0x00D17A00" in str(ei.value)

    peer.ctrl(0x07, 7, 0)  # as shipped: the whole bring-up across the transport
    peer.reply(0x07)
    (info,) = up(7, max_torque_nm=10.0)
    assert info.node_id == 7 and info.nmt_state == "OPERATIONAL" and info.max_torque_permille == 1000
