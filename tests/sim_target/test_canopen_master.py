"""The canopen library's own CiA 402 master (`canopen.BaseNode402`, our EDS, a
`canopen.Network` on a python-can `virtual` bus) against the emulator running in its thread:
an independent peer for SDO, NMT, PDO configuration, the 402 walk and the PDO data.

FIELD-NOTES traps handled here: the state / op_mode setters are blocking polls (start-up
only); a synchronous RPDO (type 1) is never sent by the controlword setter, so a cycle thread
sends RPDO1 and SYNC by hand; `setup_pdos` asserts with a substring test, so the node must
be in PRE-OPERATIONAL (or OPERATIONAL) when it is called.
"""

from __future__ import annotations

import itertools
import math
import statistics
import struct
import threading
import time

import can
import canopen
import pytest

from drivers import objects as obj
from drivers.eds import EDS_PATH
from sim_target.emulator import DeltaEmulator
from sim_target.options import DriveOptions, EmulatorOptions

from ._raw_master import channel_name

COUNTS_PER_RAD = 2**20 / (2 * math.pi)


class Rig:
    def __init__(self, options: EmulatorOptions | None = None) -> None:
        ch = channel_name("bn402")
        self.channel = ch
        self.emu_bus = can.Bus(interface="virtual", channel=ch)
        self.emu = DeltaEmulator(self.emu_bus, options or EmulatorOptions())
        self.net = canopen.Network(can.Bus(interface="virtual", channel=ch))
        self.net.connect()
        self.nodes = [canopen.BaseNode402(n, str(EDS_PATH)) for n in self.emu.options.node_ids]
        for n in self.nodes:
            self.net.add_node(n)
        self._stop = threading.Event()
        self._cycler: threading.Thread | None = None
        self.emu.start()

    def cycle_in_background(self, period_s: float = 0.002) -> None:
        def run() -> None:
            while not self._stop.is_set():
                for n in self.nodes:
                    n.rpdo[1].transmit()  # type 1: the library never sends it by itself
                self.net.sync.transmit()
                time.sleep(period_s)

        self._cycler = threading.Thread(target=run, daemon=True)
        self._cycler.start()

    def stop_cycling(self) -> None:
        self._stop.set()
        if self._cycler is not None:
            self._cycler.join()
        self._cycler = None
        self._stop.clear()

    def close(self) -> None:
        self.stop_cycling()
        self.net.disconnect()
        self.emu.stop()
        self.emu_bus.shutdown()

    def bring_up(self) -> None:
        for n in self.nodes:
            n.nmt.state = "PRE-OPERATIONAL"
            n.setup_402_state_machine()  # reads every PDO parameter over SDO
            n.sdo[obj.PRODUCER_HEARTBEAT_TIME].raw = 50
            n.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
            n.rpdo[1]["Target torque"].raw = 0
            n.rpdo[1]["Controlword"].raw = 0
        for n in self.nodes:
            n.nmt.state = "OPERATIONAL"
        self.cycle_in_background()
        for n in self.nodes:
            n.state = "OPERATION ENABLED"


def _wait_emcy(node: canopen.BaseNode402, code: int, timeout: float = 1.0):
    """The library's EMCY consumer log entry with this code (its wait() misses a frame that
    arrived before the call)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for e in node.emcy.log:
            if e.code == code:
                return e
        time.sleep(0.002)
    return None


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_base_node_402_brings_the_emulator_to_operation_enabled_in_mode_10(rig: Rig) -> None:
    rig.bring_up()
    for n, d in zip(rig.nodes, rig.emu.drives, strict=True):
        assert n.state == "OPERATION ENABLED"
        assert n.sdo[obj.MODES_OF_OPERATION_DISPLAY].raw == 10  # the op_mode setter swallows errors
        assert n.sdo[obj.STATUSWORD].raw == 0x1237
        assert n.nmt.state == "OPERATIONAL"
        assert d.state.name == "OPERATION_ENABLED"
    # What the library read back from the PDO parameters is the EDS layout.
    n1 = rig.nodes[0]
    assert n1.sdo[obj.MANUFACTURER_DEVICE_NAME].raw == "Delta HIL direct drive"  # segmented
    assert n1.sdo[obj.IDENTITY][obj.IDENTITY_VENDOR_ID].raw == 0x00D17A00
    assert n1.sdo[obj.DEVICE_TYPE].raw == obj.DEVICE_TYPE_SERVO_402
    assert n1.rpdo[1].cob_id == 0x201 and n1.rpdo[1].trans_type == 1
    assert [v.index for v in n1.rpdo[1]] == [obj.TARGET_TORQUE, obj.CONTROLWORD]
    assert [v.index for v in n1.tpdo[1]] == [obj.POSITION_ACTUAL_VALUE, obj.VELOCITY_ACTUAL_VALUE]


def test_its_tpdos_carry_the_plant_state(rig: Rig) -> None:
    rig.bring_up()
    rig.stop_cycling()
    time.sleep(0.05)
    before = [n.tpdo[1].timestamp for n in rig.nodes]
    rig.net.sync.transmit()  # one SYNC by hand: one TPDO1 from each drive
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        if all(n.tpdo[1].timestamp != t for n, t in zip(rig.nodes, before, strict=True)):
            break
        time.sleep(0.002)
    assert all(n.tpdo[1].timestamp != t for n, t in zip(rig.nodes, before, strict=True))
    q, _ = rig.emu.plant.state
    for i, n in enumerate(rig.nodes):
        pos = n.tpdo[1]["Position actual value"].raw
        assert pos == math.floor(q[i] * COUNTS_PER_RAD + 0.5)
        assert n.tpdo_values[obj.POSITION_ACTUAL_VALUE] == pos  # BaseNode402's own cache
    assert rig.emu.stats.handler_errors == 0


def test_torque_through_its_rpdo_map_is_applied(rig: Rig) -> None:
    rig.bring_up()
    for n, t in zip(rig.nodes, (120, -80, 40), strict=True):
        n.rpdo[1]["Target torque"].raw = t
    time.sleep(0.05)
    rig.stop_cycling()
    assert [d.torque_actual_permille for d in rig.emu.drives] == [120, -80, 40]
    assert [n.sdo[obj.TORQUE_ACTUAL_VALUE].raw for n in rig.nodes] == [120, -80, 40]


def test_quick_stop_disable_and_fault_reset_through_the_library() -> None:
    # Without holding brakes the arms move under gravity, so the quick stop has a speed to
    # brake and stays in Quick stop active long enough for the library's polling to see it.
    rig = Rig(EmulatorOptions(holding_brakes=False))
    try:
        _quick_stop_disable_and_fault_reset(rig)
    finally:
        rig.close()


def _quick_stop_disable_and_fault_reset(rig: Rig) -> None:
    rig.bring_up()
    n2 = rig.nodes[1]
    n2.state = "QUICK STOP ACTIVE"
    # 0x605A = 2: brake, then Switch on disabled at standstill or after the timeout.
    deadline = time.monotonic() + 2.0
    while n2.state != "SWITCH ON DISABLED" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert n2.state == "SWITCH ON DISABLED"
    n2.state = "OPERATION ENABLED"
    rig.emu.inject_fault(2, obj.EMCY_OVERCURRENT_DEVICE_OUTPUT)
    err = _wait_emcy(n2, obj.EMCY_OVERCURRENT_DEVICE_OUTPUT)
    assert err is not None and err.register == 0x03
    deadline = time.monotonic() + 1.0
    while n2.state != "FAULT" and time.monotonic() < deadline:
        time.sleep(0.005)
    assert n2.state == "FAULT"
    assert n2.sdo[obj.ERROR_CODE].raw == obj.EMCY_OVERCURRENT_DEVICE_OUTPUT
    n2.reset_from_fault()  # the library does not confirm the reset: check it ourselves
    assert n2.sdo[obj.ERROR_CODE].raw == 0
    assert n2.state == "OPERATION ENABLED"
    assert n2.emcy.active == []  # the error-reset EMCY cleared the library's list


def test_heartbeat_at_the_configured_rate_and_nmt_reset(rig: Rig) -> None:
    n1 = rig.nodes[0]
    n1.sdo[obj.PRODUCER_HEARTBEAT_TIME].raw = 20
    n1.nmt.wait_for_heartbeat(1.0)
    stamps = []
    t_end = time.monotonic() + 0.5
    while time.monotonic() < t_end:
        n1.nmt.wait_for_heartbeat(0.2)
        stamps.append(n1.nmt.timestamp)
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert statistics.median(gaps) == pytest.approx(0.020, abs=0.003)
    assert n1.nmt.state == "PRE-OPERATIONAL"
    n1.nmt.state = "OPERATIONAL"
    assert n1.nmt.wait_for_heartbeat(1.0) == "OPERATIONAL"
    n1.nmt.state = "STOPPED"
    assert n1.nmt.wait_for_heartbeat(1.0) == "STOPPED"
    # Boot-up frames come back faster than the library's wait_for_bootup() starts
    # waiting: collect them with heartbeat callbacks registered beforehand.
    seen: dict[int, list[int]] = {n.id: [] for n in rig.nodes}
    for n in rig.nodes:
        n.nmt.add_heartbeat_callback(seen[n.id].append)

    def booted(node_ids: list[int]) -> bool:
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if all(0 in seen[i] for i in node_ids):
                return True
            time.sleep(0.005)
        return False

    n1.nmt.state = "RESET"
    assert booted([1])
    assert 0 not in seen[2] and 0 not in seen[3]  # reset node 1 only
    assert n1.sdo[obj.PRODUCER_HEARTBEAT_TIME].raw == 100  # power-on value back
    assert n1.nmt.state == "PRE-OPERATIONAL"
    for v in seen.values():
        v.clear()
    rig.net.nmt.send_command(obj.NMT_RESET_COMMUNICATION)  # node id 0: all nodes
    assert booted([1, 2, 3])


def test_pdo_layout_written_by_the_library_is_honoured(rig: Rig) -> None:
    """The shared-torque layout through the library's own PDO API (`pdo.read`, `clear`,
    `add_variable` with dummy entries, `save`): each drive takes its slot."""
    for slot, n in enumerate(rig.nodes):
        n.nmt.state = "PRE-OPERATIONAL"
        n.pdo.read()
        rpdo = n.rpdo[1]
        rpdo.clear()
        for k in range(3):
            rpdo.add_variable(obj.TARGET_TORQUE if k == slot else obj.DUMMY_INTEGER16)
        rpdo.cob_id = obj.SHARED_TORQUE_COB_ID
        rpdo.trans_type = 1
        rpdo.enabled = True
        n.rpdo[2].trans_type = 255
        n.rpdo[2].enabled = True
        n.tpdo[1].trans_type = 1
        n.pdo.save()
        n.sdo[obj.MODES_OF_OPERATION].raw = 10
        n.nmt.state = "OPERATIONAL"
    for n in rig.nodes:
        for cw in (0x06, 0x07, 0x0F):
            n.rpdo[2]["Controlword"].raw = cw
            n.rpdo[2].transmit()
    shared = rig.nodes[0].rpdo[1]  # any node's map encodes the same 6 bytes
    rig.net.send_message(obj.SHARED_TORQUE_COB_ID, bytes.fromhex("6400c8002c01"))  # 100, 200, 300
    rig.net.sync.transmit()
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline and [d.torque_actual_permille for d in rig.emu.drives] != [
        100,
        200,
        300,
    ]:
        time.sleep(0.005)
    assert [d.torque_actual_permille for d in rig.emu.drives] == [100, 200, 300]
    assert len(shared) == 3
    assert all(d.state.name == "OPERATION_ENABLED" for d in rig.emu.drives)


def test_realtime_sync_loss_faults_and_the_library_gets_the_emcy() -> None:
    rig = Rig(EmulatorOptions(timing="realtime", period_s=0.005, drive=DriveOptions(sync_timeout_cycles=10)))
    try:
        rig.bring_up()
        time.sleep(0.05)
        rig.stop_cycling()
        t_stop = time.monotonic()
        for n in rig.nodes:
            assert _wait_emcy(n, obj.EMCY_SYNC_ERROR) is not None, n.id
        elapsed = time.monotonic() - t_stop
        # 10 periods of 5 ms after the last SYNC, plus loop and thread slack.
        assert 0.045 <= elapsed < 0.2
        assert all(d.state.name == "FAULT" for d in rig.emu.drives)
        assert all(d.tau_applied_nm == 0.0 for d in rig.emu.drives)
    finally:
        rig.close()


def test_the_library_cannot_remap_a_valid_pdo_but_its_save_order_works(rig: Rig) -> None:
    """CiA 301 re-mapping through canopen's SDO client: mapping writes to a valid PDO are
    aborted with 0x06090030 (`SdoAbortedError`), and the library's own `PdoMap.save()`
    (invalid first, sub 0 = 0, entries, count, valid) goes through."""
    n1 = rig.nodes[0]
    n1.nmt.state = "PRE-OPERATIONAL"
    tpdo_map = n1.sdo[obj.TPDO_MAP_BASE]
    assert not n1.sdo[obj.TPDO_COMM_BASE][obj.PDO_COMM_COB_ID].raw & obj.PDO_COB_ID_INVALID
    for sub, value in [(0, 0), (0, 1), (1, 0x6041_0010)]:
        with pytest.raises(canopen.SdoAbortedError) as exc:
            tpdo_map[sub].raw = value
        assert exc.value.code == 0x0609_0030, (sub, value)
    assert tpdo_map[0].raw == 2
    n1.pdo.read()
    n1.tpdo[1].clear()
    n1.tpdo[1].add_variable(obj.STATUSWORD)
    n1.tpdo[1].enabled = True
    n1.pdo.save()
    assert tpdo_map[0].raw == 1 and tpdo_map[1].raw == 0x6041_0010
    assert not n1.sdo[obj.TPDO_COMM_BASE][obj.PDO_COMM_COB_ID].raw & obj.PDO_COB_ID_INVALID


def test_a_block_upload_is_aborted_not_answered_segmented(rig: Rig) -> None:
    """canopen's block upload client (`sdo.open(..., block_transfer=True)`, pst 0) gets the
    abort 0x05040001; the same object still uploads segmented."""
    n1 = rig.nodes[0]
    with (
        pytest.raises(canopen.SdoAbortedError) as exc,
        n1.sdo[obj.MANUFACTURER_DEVICE_NAME].open("rb", block_transfer=True) as f,
    ):
        f.read()
    assert exc.value.code == 0x0504_0001
    assert n1.sdo[obj.MANUFACTURER_DEVICE_NAME].raw == "Delta HIL direct drive"
    assert rig.emu.drives[0].stats.sdo_block_refused == 1


def test_after_a_plant_failure_fault_reset_gives_the_live_plant_back(rig: Rig) -> None:
    """An arm driven out of its range through the library's RPDO: every drive faults (EMCY
    0x5000) and the robot rests at its last sampled pose; after `reset_from_fault()` and
    re-enabling, TPDO1 reports the plant as it moves again (it used to stay frozen with the
    speed of the failure until sim-target was restarted)."""
    for n in rig.nodes:  # software limits off: the plant's own range is what is hit
        n.sdo[obj.SOFTWARE_POSITION_LIMIT][1].raw = 0
        n.sdo[obj.SOFTWARE_POSITION_LIMIT][2].raw = 0
    rig.bring_up()
    for n in rig.nodes:
        n.rpdo[1]["Target torque"].raw = 1000  # full torque: the arms leave their range
    for n in rig.nodes:
        assert _wait_emcy(n, obj.EMCY_DEVICE_HARDWARE, timeout=10.0) is not None, n.id
    assert rig.emu.plant_failure and "range" in rig.emu.plant_failure
    for n in rig.nodes:
        n.rpdo[1]["Target torque"].raw = 0
    time.sleep(0.05)
    assert all(n.tpdo[1]["Velocity actual value"].raw == 0 for n in rig.nodes)  # at rest
    rest = [n.tpdo[1]["Position actual value"].raw for n in rig.nodes]
    for n in rig.nodes:
        assert n.state == "FAULT"
        n.reset_from_fault()
        assert n.sdo[obj.ERROR_CODE].raw == 0  # the library does not check the reset itself
        assert n.state == "OPERATION ENABLED"
    time.sleep(0.1)  # zero torque, brakes released: gravity moves the arms
    rig.stop_cycling()
    time.sleep(0.02)
    assert rig.emu.plant_failure is None and rig.emu.stats.plant_errors == 1
    before = [n.tpdo[1].timestamp for n in rig.nodes]
    rig.net.sync.transmit()
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline and any(
        n.tpdo[1].timestamp == t for n, t in zip(rig.nodes, before, strict=True)
    ):
        time.sleep(0.002)
    q, qd = rig.emu.plant.state
    moved = False
    for i, n in enumerate(rig.nodes):
        pos = n.tpdo[1]["Position actual value"].raw
        vel = n.tpdo[1]["Velocity actual value"].raw
        assert pos == math.floor(q[i] * COUNTS_PER_RAD + 0.5)  # the live plant, sampled at this SYNC
        assert vel == math.floor(qd[i] * COUNTS_PER_RAD + 0.5)
        moved |= pos != rest[i] and vel != 0
    assert moved


def test_the_drives_notice_a_master_whose_heartbeat_stops() -> None:
    """canopen as the master: it writes 0x1016 (its node id, 100 ms) and 0x6007 (fault /
    disable voltage / quick stop on nodes 1 / 2 / 3) over SDO, produces its heartbeat with
    `Network.send_periodic` and stops it. Each drive sends EMCY 0x8130 100 ms after the last
    heartbeat on the bus (a third bus records every frame) and reacts as its 0x6007 says.
    Realtime, as on a real rig (in lockstep the consumer time has a wall-clock floor); the
    SYNC-loss timeout is long (0.5 s) so that a test thread starved by a loaded machine
    cannot fault the drives before their heartbeat consumers do."""
    rig = Rig(EmulatorOptions(timing="realtime", period_s=0.005, drive=DriveOptions(sync_timeout_cycles=100)))
    sniffer = can.Bus(interface="virtual", channel=rig.channel)
    master_id, consumer_ms = 100, 100
    hb_cob = obj.HEARTBEAT_BASE + master_id
    reactions = {
        1: (obj.ABORT_CONNECTION_FAULT, "FAULT"),
        2: (obj.ABORT_CONNECTION_DISABLE_VOLTAGE, "SWITCH ON DISABLED"),
        3: (obj.ABORT_CONNECTION_QUICK_STOP, "SWITCH ON DISABLED"),  # 0x605A = 2: then disabled
    }
    task = None
    try:
        for n in rig.nodes:
            n.sdo[obj.CONSUMER_HEARTBEAT_TIME][1].raw = (master_id << 16) | consumer_ms
            n.sdo[obj.ABORT_CONNECTION_OPTION_CODE].raw = reactions[n.id][0]
        task = rig.net.send_periodic(hb_cob, bytes((obj.HB_OPERATIONAL,)), 0.01)
        rig.bring_up()
        time.sleep(0.2)  # alive: no heartbeat EMCY
        assert all(not [e for e in n.emcy.log if e.code == obj.EMCY_HEARTBEAT_ERROR] for n in rig.nodes)
        task.stop()
        for n in rig.nodes:
            assert _wait_emcy(n, obj.EMCY_HEARTBEAT_ERROR) is not None, n.id
        rig.stop_cycling()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and any(n.state != reactions[n.id][1] for n in rig.nodes):
            time.sleep(0.01)
        assert {n.id: n.state for n in rig.nodes} == {i: r[1] for i, r in reactions.items()}
        assert all(d.tau_applied_nm == 0.0 for d in rig.emu.drives)
    finally:
        if task is not None:
            task.stop()
        rig.close()
        frames = []
        while (msg := sniffer.recv(0.0)) is not None:
            frames.append(msg)
        sniffer.shutdown()
    last_hb = max(m.timestamp for m in frames if m.arbitration_id == hb_cob)
    for node in (1, 2, 3):
        emcy = [
            m.timestamp
            for m in frames
            if m.arbitration_id == obj.EMCY_BASE + node
            and struct.unpack_from("<H", m.data)[0] == obj.EMCY_HEARTBEAT_ERROR
        ]
        assert len(emcy) == 1, node
        late_s = emcy[0] - last_hb - consumer_ms * 1e-3
        print(f"node {node}: EMCY 0x8130 {late_s * 1e3:+.2f} ms after last heartbeat + {consumer_ms} ms")
        # Never early; late by the emulator loop's wake-up at most (MAX_WAIT_S, thread slack).
        assert -1e-3 <= late_s < 0.03, (node, late_s)
