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
NO_VCAN = (
    "no vcan0: scripts/setup-vcan.sh makes it on a Linux host with SocketCAN; "
    "scripts/vcan-vm.sh runs these tests in a VM that has it"
)
SESSION_S = 1800.0  # a peer's own time limit: the whole module, on the slowest machine
TRANSPORTS = ["virtual", "udp_multicast", pytest.param("socketcan", marks=pytest.mark.vcan)]


class PeerHandle:
    def __init__(self, bus: can.BusABC, stop=None, proc=None, thread=None):
        self.bus = bus
        self._stop, self._proc, self._thread = stop, proc, thread

    # A slow machine (a software-emulated VM) is slow everywhere: the waits below that only
    # detect a peer that never answers scale with the peer's measured round trip (`rtt_s`,
    # measured once it is up), and a timing assert that concerns the machine rather than our
    # code is derived from a measurement on the same bus. Asserts on our code stay exact.
    rtt_s = 0.0

    def patience_s(self, floor_s: float = 2.0) -> float:
        """How long to wait for an answer that normally comes at once (a reply, a start-up
        step): at least floor_s, and 2000 round trips on a slow machine."""
        return max(floor_s, 2000 * self.rtt_s)

    def ctrl(self, *data: int) -> None:
        self.bus.send(can.Message(arbitration_id=cp.CTRL_ID, is_extended_id=True, data=bytes(data)))

    def reply(self, op: int, timeout: float | None = None) -> bytes:
        end = time.monotonic() + (self.patience_s() if timeout is None else timeout)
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
        """Ping until the peer answers, then measure its round trip (`rtt_s`). A peer process
        is waited for as long as it lives (its start-up is imports: 15 s on a normal host
        is plenty, a software-emulated VM takes minutes), up to the pytest timeout."""
        end = time.monotonic() + timeout
        while self._proc is not None or time.monotonic() < end:
            if self._proc is not None and self._proc.poll() is not None:
                raise AssertionError(f"peer process exited with {self._proc.returncode} before answering")
            self.ctrl(0x04)
            msg = self.bus.recv(0.1)
            while msg is not None:
                if msg.arbitration_id == cp.REPLY_ID and msg.data[:1] == b"\x04":
                    # flush duplicate pongs of earlier pings
                    while self.bus.recv(0.05) is not None:
                        pass
                    self.rtt_s = self._measure_rtt()
                    return
                msg = self.bus.recv(0.0)
        raise AssertionError("peer did not answer")

    def _measure_rtt(self, n: int = 7) -> float:
        """Median round trip of n pings (command frame -> the peer's loop -> reply frame)."""
        samples = []
        for _ in range(n):
            t0 = time.monotonic()
            self.ctrl(0x04)
            self.reply(0x04, timeout=max(2.0, 50 * self.rtt_s))
            samples.append(time.monotonic() - t0)
        return statistics.median(samples)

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
        # Its own limit, should the module leave it behind (it is told to quit at the end).
        [sys.executable, "-m", "tests.drivers.can_peer", *args, "--max-seconds", str(SESSION_S)],
        cwd=ROOT,
        env=env,
    )


@pytest.fixture(scope="module", params=TRANSPORTS)
def peer_session(request):
    """One peer per transport for the whole module: a peer process starts in ~1 s on a normal
    host but in about a minute on a software-emulated VM. Each test gets it reset (`peer`)."""
    kind = request.param
    if kind == "virtual":
        channel = f"contract-{uuid.uuid4().hex}"
        bus = open_bus(BusConfig(interface="virtual", channel=channel))
        peer_bus = open_bus(BusConfig(interface="virtual", channel=channel))
        stop = threading.Event()
        th = threading.Thread(target=cp.Peer(peer_bus).run, args=(stop, SESSION_S), daemon=True)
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


@pytest.fixture
def peer(peer_session):
    """The module's peer, as a fresh one: normal mode for nodes 1-3, nothing queued. Its
    frame counters run on (tests compare them before and after). The bring-up test, last in
    this file, leaves canopen LocalNodes hosted in it."""
    peer_session.configure()
    while peer_session.bus.recv(0.05) is not None:
        pass
    return peer_session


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
    # The peer did not get its own TPDOs back either (own frames it ever received: 0).
    _, syncs_before = peer.stats()
    master = _master(peer.bus)
    for _ in range(10):
        master.send_sync()
        master.collect(time.monotonic_ns() + 100_000_000)
    own, syncs = peer.stats()
    assert own == 0 and syncs - syncs_before == 10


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


def _post_deadline_cost_us(peer, harness=None, cycles: int = 9) -> float:
    """What this bus and machine make a collect overshoot its deadline by when nothing in our
    code blocks past it, measured: the median lateness of a blocking recv's wake-up (the
    scheduler; the master's blocking wait ends 200 us before the deadline) plus the median
    cost of a collect called after its deadline (the bounded drain of what is queued, the
    end of the cycle). ~100 us on a normal host; tens of times that on an emulated VM.
    `harness(bus) -> (bus, context)`: the test's own instrumentation (a recording bus proxy,
    a recording clock), measured with the rest: in the software-emulated vcan guest its
    Python cost per call is a good part of the overshoot, which a bare calibration missed."""
    wake_us = []
    for _ in range(cycles):
        t0 = time.monotonic_ns()
        assert peer.bus.recv(0.005) is None  # the peer is quiet: nothing arrives
        wake_us.append((time.monotonic_ns() - t0) / 1e3 - 5000)
    bus, ctx = harness(peer.bus) if harness is not None else (peer.bus, contextlib.nullcontext)
    cal = _master(bus)
    real_mono = time.monotonic_ns
    over_us = []
    for _ in range(cycles):
        cal.send_sync()
        deadline = real_mono()
        with ctx():
            cal.collect(deadline)
        over_us.append((real_mono() - deadline) / 1e3)
        cal.collect(real_mono() + round(max(0.040, 40 * peer.rtt_s) * 1e9))  # the rest
    while peer.bus.recv(0.05) is not None:
        pass
    return max(0.0, statistics.median(wake_us)) + statistics.median(over_us)


def test_collect_never_blocks_past_its_deadline(peer, short_switch_interval, monkeypatch):
    peer.configure(cp.MODE_SKIP, node=2)
    calls = []  # (the master's clock reading before the recv, timeout asked) of every recv
    recv = peer.bus.recv
    # The master's own clock readings, recorded: the timeout it asks is computed from its
    # last reading, so the property below is exact arithmetic of our code, whatever the
    # scheduler does between that reading and the call (a software-emulated VM can be
    # pre-empted there for longer than the 200 us margin itself).
    real_mono = time.monotonic_ns
    main = threading.get_ident()
    last_read = [0]

    def recording_mono() -> int:
        now = real_mono()
        if threading.get_ident() == main:
            last_read[0] = now
        return now

    def recording_recv(timeout=None):
        calls.append((last_read[0], timeout))
        return recv(timeout)

    @contextlib.contextmanager
    def recording_clock():
        monkeypatch.setattr(time, "monotonic_ns", recording_mono)
        try:
            yield
        finally:
            monkeypatch.setattr(time, "monotonic_ns", real_mono)

    # The bound below is relative to what the machine and this very instrumentation cost.
    post_deadline_us = _post_deadline_cost_us(
        peer, lambda bus: (_Proxy(bus, recv=recording_recv), recording_clock)
    )
    calls.clear()
    master = _master(peer.bus)
    master.bus = _Proxy(peer.bus, recv=recording_recv)
    # Deadlines 40 ms ahead on a normal host; on a slow machine 40 peer round trips, so that
    # the peer's two frames of each cycle are always in before it.
    ahead_ns = round(max(0.040, 40 * peer.rtt_s) * 1e9)
    over_us = []
    for _ in range(15):
        master.send_sync()
        deadline = real_mono() + ahead_ns
        calls.clear()
        monkeypatch.setattr(time, "monotonic_ns", recording_mono)
        try:
            fb = master.collect(deadline)
        finally:
            monkeypatch.setattr(time, "monotonic_ns", real_mono)
        over_us.append((real_mono() - deadline) / 1e3)
        assert list(fb.fresh) == [True, False, True]
        # The property of our code, independent of the scheduler: every recv has a timeout
        # (never None), and a blocking one ends by its timeout at least 150 us (the master's
        # spin margin is 200 us) before the deadline, counted from the master's own clock
        # reading it was computed from; the rest are non-blocking polls.
        assert calls and all(timeout is not None and timeout >= 0 for _, timeout in calls)
        assert all(t > 0 for t, _ in calls)
        assert all(t + timeout * 1e9 <= deadline - 150_000 for t, timeout in calls if timeout > 0)
    assert master.counters.missing == [0, 15, 0] and master.counters.incomplete_cycles == 15
    # The wall clock only as a sanity bound: a recv that outlived the deadline would overshoot
    # by up to its whole 40 ms (or more); what remains here is one poll, the end of the cycle
    # and the scheduler (this VM, idle: median ~5-25 us; under the load of other test runs: a
    # few hundred us). On a slower machine the bound is three times the overshoot measured
    # there without our code (calibrated above), still far below a blocked recv. The
    # figure itself is measured and reported by benchmarks/bench_cyclic.py.
    bound_us = max(1000.0, 3 * post_deadline_us)
    assert bound_us < ahead_ns / 1e3 / 4, (bound_us, ahead_ns)
    assert statistics.median(over_us) < bound_us, (over_us, post_deadline_us)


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


def _sdo_round_trip_s(peer, node: int, n: int = 5) -> float:
    """The slowest of n SDO expedited uploads of 0x1000 (device type) from the peer's hosted
    node, in frames written here (CiA 301: request 0x600 + node [0x40, index, sub], answer
    0x580 + node [0x43, ...])."""
    req = can.Message(arbitration_id=0x600 + node, is_extended_id=False, data=b"\x40\x00\x10\x00" + bytes(4))
    worst = 0.0
    for _ in range(n):
        t0 = time.monotonic()
        peer.bus.send(req)
        end = t0 + peer.patience_s()
        while (left := end - time.monotonic()) > 0:
            msg = peer.bus.recv(left)
            if msg is not None and msg.arbitration_id == 0x580 + node and msg.data[:4] == b"\x43\x00\x10\x00":
                break
        else:
            raise AssertionError(f"node {node} gave no SDO answer")
        worst = max(worst, time.monotonic() - t0)
    return worst


def test_bring_up_over_the_transport_and_its_named_errors(peer):
    peer.ctrl(0x07, 7, 0)  # as shipped: brought up across the transport at the end
    peer.reply(0x07)
    # The SDO timeout: 0.15 s on a normal host (an answer takes ~1 ms there), and 20 times the
    # slowest measured SDO round trip on a slower machine (bring-up's own SDO client runs
    # in canopen's Notifier thread: a few round trips' worth more than the raw exchange).
    sdo_timeout_s = max(0.15, 20 * _sdo_round_trip_s(peer, 7))

    def up(node, **kw):
        return bring_up(
            peer.bus,
            PerDriveLayout(node_ids=(node,)),
            Scaling(),
            0.001,
            20,
            sdo_timeout_s=sdo_timeout_s,
            **kw,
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

    (info,) = up(7, max_torque_nm=10.0)
    assert info.node_id == 7 and info.nmt_state == "OPERATIONAL" and info.max_torque_permille == 1000
