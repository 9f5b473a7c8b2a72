"""Our master against an independent slave: canopen `LocalNode`s with our EDS, plus minimal glue.

The glue (class `Slave402`) is written here from CiA 301 / CiA 402 directly, with the hex
values spelled out, and uses neither drivers.layouts nor drivers.cia402: it reads the PDO mapping
and communication parameters the master wrote over SDO from the LocalNode's own object
dictionary, sends TPDOs on SYNC, decodes RPDOs by that mapping into the dictionary (so that
controlwords arrive through the OD write callback), and runs a tiny CiA 402 state machine.
A shared codec bug therefore cannot cancel out.
"""

from __future__ import annotations

import math
import struct
import time
import uuid

import can
import canopen
import numpy as np
import pytest
from canopen.sdo import SdoAbortedError

from drivers import objects as o
from drivers.bringup import (
    BusLoadWarning,
    DrivesConfig,
    ExpectedIdentity,
    bring_up,
    bring_up_from_config,
    check_bus_load,
)
from drivers.busload import BusLoadError, frame_bits
from drivers.cia402 import State
from drivers.cyclic import CyclicMaster, WalkMode
from drivers.eds import load_od
from drivers.errors import BringUpError, CyclicConfigError
from drivers.layouts import PerDriveLayout, SharedTorqueLayout, make_layout
from drivers.supervision import EventKind
from drivers.units import Scaling

SCALING = Scaling(counts_per_rev=2**20, rated_torque_mnm=10_000)
NODES = (1, 2, 3)

# CiA 402 statuswords (bits 0-3, 5, 6), with bit 9 "remote" set as a real drive does.
SW = {
    "switch on disabled": 0x0240,
    "ready to switch on": 0x0221,
    "switched on": 0x0223,
    "operation enabled": 0x0237,  # bit 4 voltage enabled too
    "quick stop active": 0x0207,
    "fault": 0x0208,
}


class Slave402:
    """One CiA 402 drive: LocalNode (SDO server, NMT slave, heartbeat) + SYNC/PDO glue."""

    def __init__(self, network: canopen.Network, node_id: int, *, mirror_mode: bool = True):
        self.network = network
        self.id = node_id
        self.node = canopen.LocalNode(node_id, load_od(node_id))
        network.add_node(self.node)
        self.node.add_write_callback(self._on_write)
        self.mirror_mode = mirror_mode
        self.ignore_switch_on = False
        self.state = "switch on disabled"
        self.prev_cw = 0
        self.sync_count = 0
        self.sync_counters: list[int | None] = []
        self.rx_frames: list[tuple[int, bytes]] = []
        self.latched: list[tuple[int, int, bytes]] = []
        self.applied_torques: list[int] = []
        self.tpdo_sent = 0
        self._subscribed: list[int] = []
        self._store(o.STATUSWORD, 0, struct.pack("<H", SW[self.state]))
        network.subscribe(o.SYNC_COB_ID, self._on_sync)
        network.subscribe(o.NMT_COB_ID, self._on_nmt)  # after the LocalNode's own handler

    # --- object dictionary helpers (the LocalNode's own storage)
    def _store(self, index: int, sub: int, data: bytes) -> None:
        self.node.data_store.setdefault(index, {})[sub] = bytes(data)

    def u32(self, index: int, sub: int) -> int:
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def raw(self, index: int, sub: int = 0) -> bytes:
        return self.node.get_data(index, sub)

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    # --- CiA 402 state machine (CiA 402-2 figure 'state machine', command coding table)
    def _react(self, cw: int) -> None:
        st, prev = self.state, self.prev_cw
        self.prev_cw = cw
        new = st
        if st == "fault":
            if cw & 0x80 and not prev & 0x80:  # fault reset: rising edge of bit 7
                new = "switch on disabled"
        elif cw & 0x02 == 0:  # disable voltage
            new = "switch on disabled"
        elif cw & 0x06 == 0x02:  # quick stop
            new = "quick stop active" if st == "operation enabled" else "switch on disabled"
            if st == "quick stop active":
                new = st
        elif cw & 0x0F == 0x06:  # shutdown
            if st in ("switch on disabled", "switched on", "operation enabled"):
                new = "ready to switch on"
        elif cw & 0x0F == 0x07:  # switch on / disable operation
            switch_on = st == "ready to switch on" and not self.ignore_switch_on
            if switch_on or st == "operation enabled":
                new = "switched on"
        elif cw & 0x0F == 0x0F and st in ("switched on", "quick stop active"):  # enable operation
            new = "operation enabled"
        if new != st:
            self._set_state(new)

    def _set_state(self, state: str) -> None:
        self.state = state
        self._store(o.STATUSWORD, 0, struct.pack("<H", SW[state]))
        self._send_event_tpdos()

    def inject_fault(self, code: int = 0x2310, register: int = 0x03) -> None:
        self.node.emcy.send(code, register)
        self._set_state("fault")

    # --- OD write callback: controlword and mode, whether written by SDO or by an RPDO
    def _on_write(self, index, subindex, od, data):
        if index == o.CONTROLWORD:
            self._react(struct.unpack("<H", data)[0])
        elif index == o.MODES_OF_OPERATION and self.mirror_mode:
            self._store(o.MODES_OF_OPERATION_DISPLAY, 0, data)

    # --- PDO glue, from the communication and mapping parameters in the dictionary
    def _mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        count = self.raw(map_index, 0)[0]
        out = []
        for k in range(1, count + 1):
            e = self.u32(map_index, k)
            out.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return out

    def _pdo_bytes(self, map_index: int) -> bytes:
        return b"".join(self.raw(i, s)[: bits // 8] for i, s, bits in self._mapping(map_index))

    def _on_nmt(self, can_id, data, timestamp):
        if data[1] not in (0, self.id):
            return
        for cob in self._subscribed:
            self.network.unsubscribe(cob, self._on_rpdo)
        self._subscribed = []
        if not self.operational:
            return
        for k in range(2):
            cob = self.u32(0x1400 + k, 1)
            if not cob & 0x8000_0000:
                self.network.subscribe(cob & 0x7FF, self._on_rpdo)
                self._subscribed.append(cob & 0x7FF)
        self._send_event_tpdos()

    def _on_rpdo(self, can_id, data, timestamp):
        if not self.operational:
            return
        self.rx_frames.append((self.sync_count, can_id, bytes(data)))
        for k in range(2):
            cob = self.u32(0x1400 + k, 1)
            if cob & 0x8000_0000 or cob & 0x7FF != can_id:
                continue
            trans = self.raw(0x1400 + k, 2)[0]
            offset = 0
            for index, sub, bits in self._mapping(0x1600 + k):
                n = bits // 8
                chunk = bytes(data[offset : offset + n])
                offset += n
                if index < 0x1000:  # dummy mapping entry (0x0001..0x0007): skip its bytes
                    continue
                if len(chunk) != n:
                    return  # shorter than mapped: not processed (CiA 301)
                if trans <= 240:
                    self.latched.append((index, sub, chunk))  # synchronous: applied at SYNC
                else:
                    self.node.set_data(index, sub, chunk)

    def _on_sync(self, can_id, data, timestamp):
        if not self.operational:
            return
        self.sync_count += 1
        self.sync_counters.append(data[0] if len(data) else None)
        latched, self.latched = self.latched, []
        for index, sub, chunk in latched:
            self.node.set_data(index, sub, chunk)
        torque = struct.unpack("<h", self.raw(o.TARGET_TORQUE))[0]
        self.applied_torques.append(torque)
        # Position and velocity that encode node, SYNC count and the applied torque.
        self._store(o.POSITION_ACTUAL_VALUE, 0, struct.pack("<i", 1_000_000 * self.id + 16 * self.sync_count))
        self._store(o.VELOCITY_ACTUAL_VALUE, 0, struct.pack("<i", 7 * torque - self.id))
        cob = self.u32(0x1800, 1)
        if not cob & 0x8000_0000 and self.raw(0x1800, 2)[0] == 1:
            self.network.send_message(cob & 0x7FF, self._pdo_bytes(0x1A00))
            self.tpdo_sent += 1

    def _send_event_tpdos(self) -> None:
        if not self.operational:
            return
        cob = self.u32(0x1801, 1)
        if not cob & 0x8000_0000 and self.raw(0x1801, 2)[0] in (254, 255):
            self.network.send_message(cob & 0x7FF, self._pdo_bytes(0x1A01))

    def close(self) -> None:
        self.node.nmt.stop_heartbeat()


class Rig:
    """A virtual channel with the master's bus and a slave network of LocalNodes."""

    def __init__(self, nodes=NODES, **slave_kw):
        self.channel = f"localnode-{uuid.uuid4().hex}"
        self.master_bus = can.Bus(interface="virtual", channel=self.channel)
        self.slave_bus = can.Bus(interface="virtual", channel=self.channel)
        self.net = canopen.Network(self.slave_bus)
        self.net.NOTIFIER_CYCLE = 0.05
        self.slaves = {n: Slave402(self.net, n, **slave_kw) for n in nodes}
        self.net.connect()

    def close(self):
        for s in self.slaves.values():
            s.close()
        self.net.notifier.stop(2.0)
        self.slave_bus.shutdown()
        self.master_bus.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _bring_up(rig, layout, **kw):
    kw.setdefault("max_torque_nm", 23.0)
    kw.setdefault("sdo_timeout_s", 0.2)
    return bring_up(rig.master_bus, layout, SCALING, 0.001, kw.pop("heartbeat_ms", 20), **kw)


def _cycle(master, tau=None):
    master.send_sync()
    fb = master.collect(time.monotonic_ns() + 50_000_000)
    master.send_torques(np.zeros(master.n) if tau is None else tau)
    return fb


def _walk(master, max_cycles=100):
    master.enable()
    for k in range(max_cycles):
        _cycle(master)
        if all(w.done for w in master.walkers) and master.all_enabled:
            return k + 1
    raise AssertionError(f"not enabled: {[(w.mode, w.state, w.error) for w in master.walkers]}")


def test_bring_up_reads_identity_writes_the_mapping_and_starts(rig):
    infos = _bring_up(rig, PerDriveLayout(node_ids=NODES))
    assert [i.node_id for i in infos] == list(NODES)
    for info in infos:
        assert info.device_type == 0x0002_0192
        assert info.identity.vendor_id == 0x00D17A00 and info.identity.product_code == 0x402
        assert info.scaling.counts_per_rev == 2**20 and info.rated_torque_mnm == 10_000
        assert info.max_torque_permille == 2300 and info.max_torque_nm == pytest.approx(23.0)
        assert info.mode_display == 10 and info.statusword == 0x0240
        assert info.nmt_state == "OPERATIONAL"
    for n, s in rig.slaves.items():
        assert s.operational
        # Values as the LocalNode stores them, compared with hand-written CiA 301 encodings.
        assert s.u32(0x1800, 1) == 0x180 + n and s.raw(0x1800, 2) == b"\x01"
        assert s.raw(0x1A00, 0) == b"\x02"
        assert s.raw(0x1A00, 1) == bytes.fromhex("20 00 64 60") and s.raw(0x1A00, 2) == bytes.fromhex(
            "20 00 6C 60"
        )
        assert s.u32(0x1801, 1) == 0x280 + n and s.raw(0x1801, 2) == b"\xff"
        assert s.raw(0x1801, 5) == bytes.fromhex("32 00")  # 50 ms event timer
        assert s.raw(0x1A01, 1) == bytes.fromhex("10 00 41 60")
        assert s.u32(0x1400, 1) == 0x200 + n and s.raw(0x1400, 2) == b"\x01"
        assert s.raw(0x1600, 1) == bytes.fromhex("10 00 71 60") and s.raw(0x1600, 2) == bytes.fromhex(
            "10 00 40 60"
        )
        assert s.u32(0x1401, 1) & 0x8000_0000  # RPDO2 unused in the per-drive layout
        assert s.raw(0x1006) == (1000).to_bytes(4, "little") and s.raw(0x1019) == bytes([240])
        assert s.raw(0x1005) == bytes.fromhex("80 00 00 00")
        assert s.raw(0x1017) == (20).to_bytes(2, "little")
        assert s.raw(0x6060) == b"\x0a" and s.raw(0x6072) == (2300).to_bytes(2, "little")
    # canopen's Notifier is gone: the cyclic path is the bus's only reader now.
    assert can.Notifier.find_instances(rig.master_bus) == ()


def test_shared_layout_maps_own_slot_and_dummies(rig):
    layout = SharedTorqueLayout(node_ids=NODES)
    _bring_up(rig, layout)
    for n, s in rig.slaves.items():
        assert s.u32(0x1400, 1) == 0x200 and s.raw(0x1400, 2) == b"\x01"
        entries = [s.u32(0x1600, k) for k in (1, 2, 3)]
        want = [0x00030010] * 3
        want[n - 1] = 0x60710010
        assert s.raw(0x1600, 0) == b"\x03" and entries == want
        assert s.u32(0x1401, 1) == 0x300 + n and s.raw(0x1401, 2) == b"\xff"
        assert s.u32(0x1601, 1) == 0x60400010


@pytest.mark.parametrize("kind", ["per_drive", "shared_torque"])
def test_walk_to_operation_enabled_and_exchange_pdos(rig, kind):
    layout = make_layout(kind, node_ids=NODES)
    infos = _bring_up(rig, layout)
    master = CyclicMaster.from_bring_up(rig.master_bus, layout, infos)
    cycles = _walk(master)
    assert cycles <= 12  # 3 transitions, each seen one or two cycles later
    assert all(s.state == "operation enabled" for s in rig.slaves.values())
    assert all(st is State.OPERATION_ENABLED for st in master.fb.state)

    fb = _cycle(master, np.array([1.0, -2.5, 0.004]))
    k = master.counters.cycles  # the slaves count the same SYNCs (all sent after NMT start)
    fb = _cycle(master)  # the torques are applied at this SYNC and echoed in the velocity
    # RPDO bytes as received by the slaves after SYNC k, written out by hand (little-endian
    # INTEGER16 per mille of 10 N m, then the controlword 0x000F enable operation).
    frames = {n: [f[1:] for f in s.rx_frames if f[0] == k] for n, s in rig.slaves.items()}
    if kind == "per_drive":
        assert frames[1] == [(0x201, bytes.fromhex("64 00 0F 00"))]
        assert frames[2] == [(0x202, bytes.fromhex("06 FF 0F 00"))]
        assert frames[3] == [(0x203, bytes.fromhex("00 00 0F 00"))]
    else:
        for n in NODES:  # one frame for all; no controlword change: no RPDO2
            assert frames[n] == [(0x200, bytes.fromhex("64 00 06 FF 00 00"))]
    for n, s in rig.slaves.items():
        torque = {1: 100, 2: -250, 3: 0}[n]
        assert s.applied_torques[-1] == torque
        assert struct.unpack("<h", s.raw(o.TARGET_TORQUE))[0] == torque
        i = n - 1
        assert fb.fresh[i]
        assert fb.pos_counts[i] == 1_000_000 * n + 16 * (k + 1)
        assert fb.vel_counts[i] == 7 * torque - n
        assert fb.q_rad[i] == pytest.approx(fb.pos_counts[i] * 2 * math.pi / 2**20)
        assert fb.qd_rad_s[i] == pytest.approx((7 * torque - n) * 2 * math.pi / 2**20)
    # The SYNC counter runs 1, 2, ... (0x1019 = 240) on every slave.
    counters = rig.slaves[1].sync_counters
    assert counters[:3] == [1, 2, 3]
    assert master.counters.missing == [0, 0, 0] and master.counters.malformed == [0, 0, 0]


def test_fault_is_reported_and_reset_on_request(rig):
    layout = PerDriveLayout(node_ids=NODES)
    infos = _bring_up(rig, layout)
    master = CyclicMaster.from_bring_up(rig.master_bus, layout, infos)
    _walk(master)
    master.supervisor.drain()
    rig.slaves[2].inject_fault(0x2310, 0x03)
    for _ in range(3):
        _cycle(master, np.ones(3))
    events = master.supervisor.drain()
    kinds = {(e.kind, e.node_id) for e in events}
    assert (EventKind.EMCY, 2) in kinds and (EventKind.DRIVE_DROPPED, 2) in kinds
    emcy = next(e for e in events if e.kind is EventKind.EMCY)
    assert emcy.code == 0x2310 and "overcurrent" in emcy.text and "current" in emcy.text
    assert master.walkers[1].mode is WalkMode.DROPPED
    # No automatic re-enable: the faulted drive gets no torque and stays in Fault.
    assert rig.slaves[2].state == "fault" and rig.slaves[2].applied_torques[-1] == 0
    master.fault_reset(2)
    _walk(master)
    assert rig.slaves[2].state == "operation enabled"
    assert master.walkers[1].fault_resets == 1


def test_walk_times_out_naming_the_state(rig):
    layout = PerDriveLayout(node_ids=NODES)
    infos = _bring_up(rig, layout)
    rig.slaves[3].ignore_switch_on = True
    master = CyclicMaster.from_bring_up(rig.master_bus, layout, infos, state_timeout_cycles=20)
    master.enable()
    for _ in range(40):
        _cycle(master)
    w = master.walkers[2]
    assert w.mode is WalkMode.FAILED
    assert "stuck in 'Ready to switch on'" in w.error and "Operation enabled" in w.error
    timeouts = [e for e in master.supervisor.drain() if e.kind is EventKind.WALK_TIMEOUT]
    assert [e.node_id for e in timeouts] == [3]
    assert [w.done for w in master.walkers[:2]] == [True, True]


def test_quick_stop_and_disable(rig):
    layout = PerDriveLayout(node_ids=NODES)
    infos = _bring_up(rig, layout)
    master = CyclicMaster.from_bring_up(rig.master_bus, layout, infos)
    _walk(master)
    master.quick_stop()
    for _ in range(5):
        _cycle(master, np.ones(3))
    assert all(s.state == "quick stop active" for s in rig.slaves.values())
    assert all(w.done for w in master.walkers) and master.fb.enabled_mask == 0
    assert all(s.applied_torques[-1] == 0 for s in rig.slaves.values())
    master.disable()
    for _ in range(5):
        _cycle(master)
    assert all(s.state == "switch on disabled" for s in rig.slaves.values())


def test_heartbeat_loss_and_master_heartbeat(rig):
    layout = PerDriveLayout(node_ids=NODES)
    infos = _bring_up(rig, layout, heartbeat_ms=20, master_heartbeat=(100, 10.0))
    for s in rig.slaves.values():  # consumer: node 100, 3 x 10 ms
        assert s.u32(0x1016, 1) == (100 << 16) | 30
    seen = []
    rig.net.subscribe(0x700 + 100, lambda cob, data, ts: seen.append(bytes(data)))
    master = CyclicMaster.from_bring_up(
        rig.master_bus, layout, infos, heartbeat_timeout_ms=120, master_heartbeat=(100, 10.0)
    )
    end = time.monotonic() + 0.25
    while time.monotonic() < end:
        _cycle(master)
        time.sleep(0.002)
    assert len(seen) >= 10 and set(seen) == {b"\x05"}
    assert master.supervisor.alive == [True, True, True]
    rig.slaves[1].node.nmt.stop_heartbeat()
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        _cycle(master)
        time.sleep(0.002)
    lost = [e for e in master.supervisor.drain() if e.kind is EventKind.HEARTBEAT_LOST]
    assert [e.node_id for e in lost] == [1]
    assert master.supervisor.alive == [False, True, True]
    assert master.counters.heartbeats > 0


# --- bring-up errors: each names the node, the step, the object and the cause
def test_wrong_device_type_is_refused(rig):
    rig.slaves[2]._store(o.DEVICE_TYPE, 0, (0x0000_0191).to_bytes(4, "little"))  # CiA 401 I/O
    with pytest.raises(BringUpError) as ei:
        _bring_up(rig, PerDriveLayout(node_ids=NODES))
    e = ei.value
    assert (e.node_id, e.step, e.index) == (2, "device type", 0x1000)
    assert "not a CiA 402 drive" in str(e) and "0x00000191" in str(e) and "node 2" in str(e)


def test_identity_mismatch_is_refused(rig):
    with pytest.raises(BringUpError) as ei:
        _bring_up(
            rig, PerDriveLayout(node_ids=NODES), expected_identity=ExpectedIdentity(vendor_id=0x12345678)
        )
    e = ei.value
    assert (e.node_id, e.step, e.index) == (1, "identity", 0x1018)
    assert "vendor_id (0x1018:01) is 0x00D17A00, expected 0x12345678" in str(e)
    # a matching identity passes
    _bring_up(rig, PerDriveLayout(node_ids=NODES), expected_identity=ExpectedIdentity(0x00D17A00, 0x402))


def test_absent_node_is_an_sdo_timeout_naming_it(rig):
    t0 = time.monotonic()
    with pytest.raises(BringUpError) as ei:
        _bring_up(rig, PerDriveLayout(node_ids=(1, 2, 4)), sdo_timeout_s=0.1)
    e = ei.value
    assert (e.node_id, e.step, e.index, e.subindex) == (4, "device type", 0x1000, 0)
    assert "no SDO answer" in str(e) and "node 4" in str(e) and e.abort_code is None
    assert time.monotonic() - t0 < 3.0


def test_sdo_abort_text_is_in_the_error(rig):
    def refuse(index, subindex, od, data):
        if index == 0x1A00 and subindex == 1:
            raise SdoAbortedError(0x06040041)

    rig.slaves[3].node.add_write_callback(refuse)
    with pytest.raises(BringUpError) as ei:
        _bring_up(rig, PerDriveLayout(node_ids=NODES))
    e = ei.value
    assert (e.node_id, e.step, e.index, e.subindex) == (3, "TPDO1 mapping", 0x1A00, 1)
    assert e.abort_code == 0x06040041 and "Object cannot be mapped to the PDO" in str(e)


def test_mode_not_confirmed_and_scaling_mismatch():
    r = Rig(mirror_mode=False)
    try:
        with pytest.raises(BringUpError) as ei:
            _bring_up(r, PerDriveLayout(node_ids=NODES), mode_timeout_s=0.05)
        assert (ei.value.step, ei.value.index) == ("mode of operation", 0x6061)
        assert "0x6061 still reports 0" in str(ei.value)
    finally:
        r.close()
    r = Rig()
    try:
        with pytest.raises(BringUpError) as ei:
            bring_up(r.master_bus, PerDriveLayout(node_ids=NODES), Scaling(counts_per_rev=2**17), 0.001, 20)
        assert (ei.value.node_id, ei.value.step, ei.value.index) == (1, "scaling", 0x608F)
        assert "1048576 increments/rev" in str(ei.value) and "expects 131072" in str(ei.value)
    finally:
        r.close()


def test_bus_load_is_checked_before_anything_is_sent(rig):
    seen = []
    rig.net.subscribe(0x601, lambda *a: seen.append(a))
    with pytest.raises(BringUpError) as ei:
        bring_up(rig.master_bus, PerDriveLayout(node_ids=NODES), SCALING, 0.001, 20, bitrate=500_000)
    assert ei.value.step == "bus load" and "shared torque" in str(ei.value)
    time.sleep(0.05)
    assert seen == []
    with pytest.warns(BusLoadWarning, match="above 80%"):
        check_bus_load(PerDriveLayout(node_ids=NODES), 1_000_000, 0.0009)
    with pytest.raises(BusLoadError, match="raise the bitrate"):
        check_bus_load(PerDriveLayout(node_ids=NODES), 500_000, 0.001)


# --- supervision of the master: 0x1016 consumer entry and 0x6007 reaction (CiA 301 / 402)
@pytest.mark.parametrize(
    ("abort_connection", "code"), [("fault", 1), ("disable_voltage", 2), ("quick_stop", 3), ("none", 0)]
)
def test_bring_up_configures_the_master_consumer_and_abort_connection(rig, abort_connection, code):
    writes = []
    for s in rig.slaves.values():
        s.node.add_write_callback(
            lambda index, subindex, od, data, s=s: writes.append((s.id, index, subindex))
        )
    cfg = DrivesConfig(master_node_id=0x70, master_heartbeat_ms=50, abort_connection=abort_connection)
    bring_up_from_config(rig.master_bus, cfg, 1_000_000)
    for s in rig.slaves.values():
        # CiA 301 7.5.2.31: node id in bits 16-23, consumer time [ms] in bits 0-15 = 3 x 50 ms
        assert s.raw(0x1016, 1) == bytes([150, 0, 0x70, 0x00])
        assert s.raw(0x6007) == struct.pack("<h", code)  # CiA 402 6.2.1, INTEGER16
        order = [(i, sub) for n, i, sub in writes if n == s.id]
        # CiA order: the heartbeats, then the reaction to losing the master, then the mode
        assert order.index((0x1017, 0)) < order.index((0x1016, 1)) < order.index((0x6007, 0))
        assert order.index((0x6007, 0)) < order.index((0x6060, 0))


def test_consumer_time_from_the_config_and_the_defaults(rig):
    d = DrivesConfig()
    assert (d.master_node_id, d.master_heartbeat_ms, d.abort_connection) == (0x70, 100, "fault")
    assert d.master_heartbeat() == (0x70, 100.0) and d.abort_connection_code() == 1
    _bring_up(rig, PerDriveLayout(node_ids=NODES), master_heartbeat=(0x65, 10.0), master_consumer_ms=45)
    assert {s.u32(0x1016, 1) for s in rig.slaves.values()} == {(0x65 << 16) | 45}
    # a new master id: the entry goes through 0 (CiA 301 forbids changing a used entry's id)
    _bring_up(rig, PerDriveLayout(node_ids=NODES), master_heartbeat=(0x70, 10.0), abort_connection=3)
    assert {s.u32(0x1016, 1) for s in rig.slaves.values()} == {(0x70 << 16) | 30}
    # no master heartbeat: the drives must not wait for one
    _bring_up(rig, PerDriveLayout(node_ids=NODES), master_heartbeat=None)
    assert {s.u32(0x1016, 1) for s in rig.slaves.values()} == {0}
    assert DrivesConfig(master_node_id=None).master_heartbeat() is None


def test_a_drive_refusing_the_abort_connection_option_is_named(rig):
    def refuse(index, subindex, od, data):
        if index == 0x6007:
            raise SdoAbortedError(0x06090030)  # value range of parameter exceeded

    rig.slaves[2].node.add_write_callback(refuse)
    with pytest.raises(BringUpError) as ei:
        _bring_up(rig, PerDriveLayout(node_ids=NODES), master_heartbeat=(0x70, 10.0), abort_connection=2)
    e = ei.value
    assert (e.node_id, e.step, e.index, e.subindex, e.abort_code) == (
        2,
        "abort connection option",
        0x6007,
        0,
        0x06090030,
    )
    assert "write 0x2 to 0x6007:00" in str(e)


def test_a_drive_refusing_the_consumer_entry_is_named(rig):
    def refuse(index, subindex, od, data):
        if index == 0x1016:
            raise SdoAbortedError(0x06040043)  # general parameter incompatibility

    rig.slaves[1].node.add_write_callback(refuse)
    with pytest.raises(BringUpError) as ei:
        _bring_up(rig, PerDriveLayout(node_ids=NODES), master_heartbeat=(0x70, 10.0))
    e = ei.value
    assert (e.node_id, e.step, e.index, e.subindex) == (1, "master heartbeat consumer", 0x1016, 1)


def test_master_node_id_clashes_and_bad_consumer_times_are_refused(rig):
    with pytest.raises(CyclicConfigError, match=r"master_node_id 2 \(0x02\) is also a drive's node id"):
        DrivesConfig(master_node_id=2)
    with pytest.raises(CyclicConfigError, match="abort_connection 'explode'"):
        DrivesConfig(abort_connection="explode")
    with pytest.raises(CyclicConfigError, match="master_consumer_ms 100 must be longer"):
        DrivesConfig(master_consumer_ms=100)
    for kw, text in (
        ({"master_heartbeat": (3, 10.0)}, "master node id 3 is also a drive's"),
        ({"master_heartbeat": (0x70, 10.0), "master_consumer_ms": 10}, "above the heartbeat period"),
        ({"abort_connection": 0x8000}, "not an INTEGER16"),
    ):
        with pytest.raises(BringUpError, match=text) as ei:
            _bring_up(rig, PerDriveLayout(node_ids=NODES), **kw)
        assert ei.value.step == "configuration"


def test_the_master_heartbeat_is_counted_in_the_bus_load():
    layout = PerDriveLayout(node_ids=NODES)
    base = check_bus_load(layout, 1_000_000, 0.001)
    with pytest.warns(BusLoadWarning, match="82%"):  # 745 + 65 of 1000 bits: above 80 %
        every_cycle = check_bus_load(layout, 1_000_000, 0.001, (0x70, 1.0))
    assert every_cycle.bits_worst - base.bits_worst == frame_bits(1) == 65  # 47 + 8 + 10 stuff bits
    assert every_cycle.frames[-1].cob_id == 0x770
    slow = check_bus_load(layout, 1_000_000, 0.001, (0x70, 100.0))
    assert slow.bits_worst - base.bits_worst == 1  # 0.65 bits a cycle, rounded up
