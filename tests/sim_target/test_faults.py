"""Fault injection (sim_target.faults): the spec language and its errors, the config and
command-line paths, and what each fault does to the frames, checked on the wire of a virtual
bus with the emulator pumped in the test's thread (RawMaster)."""

from __future__ import annotations

import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from drivers import objects as obj
from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus
from hil.config import ConfigError, load_config, load_section
from hil.ports import free_udp_port
from sim_target import faults
from sim_target.faults import FaultInjector, FaultSpec, FaultSpecError
from sim_target.options import EmulatorOptions, FaultOptions, OptionsError

from ._raw_master import RawMaster
from .test_cli import Proc

ROOT = Path(__file__).resolve().parents[2]
TPDO1 = [obj.TPDO1_BASE + n for n in (1, 2, 3)]


# ------------------------------------------------------------------------ the spec language
EXAMPLES = [
    "loss:node=2,dir=tx,frames=tpdo1,at_cycle=900,for_cycles=3",
    "loss:node=2,frames=tpdo1+heartbeat,rate=0.01,burst=4",
    "delay:node=3,frames=tpdo1,delay_s=0.002,jitter_s=0.001,at_s=0.5,for_s=1.5",
    "corrupt:node=1,frames=tpdo1,xor=00000080,at_cycle=900,for_cycles=1",
    "corrupt:dir=rx,frames=rpdo,bits=3,rate=0.5",
    "dlc:dir=rx,frames=rpdo,dlc=3,rate=0.05",
    "unknown:per_cycle=5,extended=true",
    "babble:id=0x1,per_cycle=20,at_cycle=900,for_cycles=30,bitrate=500000",
    "babble:rate_hz=30000,max_per_cycle=50",
    "emcy:node=2,code=0x2310,at_cycle=800",
    "sync_loss:node=1,at_cycle=900,for_cycles=20",
    "glitch:node=1,rad=0.05,at_cycle=900",
    "glitch:node=3,counts=-5000,vel_counts=100,for_cycles=4",
    "stuck:node=2,at_cycle=900,for_cycles=100",
    "kill:at_cycle=900,seed=3",
]


@pytest.mark.parametrize("text", EXAMPLES)
def test_every_example_parses_and_its_canonical_form_round_trips(text: str) -> None:
    spec = FaultSpec.parse(text)
    assert FaultSpec.parse(str(spec)) == spec
    assert str(spec).split(":")[0] == text.split(":")[0]


def test_spec_values_are_read_as_written() -> None:
    s = FaultSpec.parse(" LOSS : node=2 , dir=TX, frames=tpdo1+Heartbeat, rate=0.25, burst=0x3 ")
    assert (s.kind, s.node, s.direction, s.frames, s.rate, s.burst) == (
        "loss",
        2,
        "tx",
        ("tpdo1", "heartbeat"),
        0.25,
        3,
    )
    assert FaultSpec.parse("corrupt:xor=0x00ff").xor == b"\x00\xff"
    assert FaultSpec.parse("babble").frames_per_cycle == 20  # defaults: 20 a cycle, id 0x001
    assert FaultSpec.parse("babble").babble_id == 0x001
    assert FaultSpec.parse("unknown").frames_per_cycle == 1


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("los:rate=0.1", "unknown fault kind 'los'; did you mean 'loss'?"),
        ("", "unknown fault kind ''"),
        ("loss:rat=0.1", "unknown key 'rat'; did you mean 'rate'?"),
        ("loss:code=3", "unknown key 'code'"),
        ("kill:node=1", "unknown key 'node'"),
        ("emcy:node=1,for_cycles=3", "unknown key 'for_cycles'"),
        ("loss:rate", "'rate' is not key=value"),
        ("loss:rate=1.5", "rate=1.5 is out of range, accepted [0.0, 1.0]"),
        ("loss:rate=nan", "rate='nan': expected a number"),
        ("loss:node=200", "node=200 is out of range"),
        ("loss:burst=0", "burst=0 is out of range"),
        ("loss:at_cycle=-1", "at_cycle=-1 is out of range"),
        ("loss:at_cycle=1.5", "at_cycle='1.5': expected an integer"),
        ("loss:dir=up", "dir: 'up' is not one of rx, tx, both"),
        ("loss:frames=tpod1", "'tpod1' is not a frame kind; did you mean 'tpdo1'?"),
        ("loss:rate=0.1,rate=0.2", "key 'rate' given twice"),
        ("loss:at_cycle=1,at_s=1", "give at_cycle or at_s, not both"),
        ("loss:for_cycles=1,for_s=1", "give for_cycles or for_s, not both"),
        ("corrupt:bits=2,xor=ff", "give bits or xor, not both"),
        ("corrupt:xor=abc", "xor='abc': expected hex bytes"),
        ("corrupt:bits=65", "bits=65 is out of range"),
        ("dlc:dlc=9", "dlc=9 is out of range"),
        ("glitch:node=1", "give the spike"),
        ("glitch:counts=5,rad=0.1", "give counts or rad, not both"),
        ("babble:id=0", "id=0 is NMT"),
        ("babble:id=0x800", "needs extended=true"),
        ("unknown:per_cycle=2,rate_hz=10", "give per_cycle or rate_hz, not both"),
        ("unknown:extended=maybe", "extended='maybe': expected true or false"),
        ("emcy:code=0", "code=0 is out of range"),
    ],
)
def test_bad_specs_are_refused_naming_the_problem(text: str, message: str) -> None:
    with pytest.raises(FaultSpecError) as info:
        FaultSpec.parse(text)
    assert message in str(info.value)


def test_config_errors_name_the_entry_and_the_key_path() -> None:
    table = {"faults": {"inject": ["loss:rate=0.1", "glitch:rad=9e9"]}}
    with pytest.raises(ConfigError) as info:
        load_section(EmulatorOptions, table, "emulator")
    msg = str(info.value)
    assert msg.startswith("emulator.faults: inject[1] 'glitch:rad=9e9': glitch: rad=9e9 is out of range")
    with pytest.raises(ConfigError, match=r"emulator\.faults\.injct: unknown key; did you mean 'inject'"):
        load_section(EmulatorOptions, {"faults": {"injct": []}}, "emulator")
    with pytest.raises(ConfigError, match=r"emulator\.faults\.inject: expected a list of strings"):
        load_section(EmulatorOptions, {"faults": {"inject": "loss"}}, "emulator")
    with pytest.raises(ConfigError, match=r"node 7 is not one of node_ids \(1, 2, 3\)"):
        load_section(EmulatorOptions, {"faults": {"inject": ["stuck:node=7"]}}, "emulator")
    with pytest.raises(ConfigError, match=r"emulator.faults.seed: -1 is out of range"):
        load_section(EmulatorOptions, {"faults": {"seed": -1}}, "emulator")
    ok = load_section(
        EmulatorOptions, {"node_ids": [4, 5, 6], "faults": {"inject": ["stuck:node=5"]}}, "emulator"
    )
    assert ok.faults.specs()[0].node == 5
    with pytest.raises(OptionsError, match="one string"):
        FaultOptions(inject="loss")  # type: ignore[arg-type]


def test_the_faults_section_goes_through_the_sim_target_config_writer() -> None:
    """`rig.target = "sim-target"` writes [emulator] for the child process: the specs survive."""
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    cfg = rigconfig.default(emulator={"faults": {"inject": EXAMPLES[:4], "seed": 9}})
    text = rig.sim_target_toml(cfg)
    path = Path(__import__("tempfile").mkdtemp()) / "st.toml"
    path.write_text(text)
    back = load_config(path, {"can": BusConfig, "emulator": EmulatorOptions})["emulator"]
    assert back.faults == cfg.emulator.faults


def test_catalogue_lists_every_kind_and_key() -> None:
    text = faults.catalogue()
    for kind, (keys, _) in faults.KINDS.items():
        assert f"  {kind} " in text
        for k in keys:
            assert f"  {k} " in text


# ------------------------------------------------------------------------ on the wire
def _master(*specs: str, seed: int = 5, **options: object) -> tuple[RawMaster, FaultInjector]:
    m = RawMaster(EmulatorOptions(**options) if options else None, tag="faults")
    inj = FaultInjector(specs, seed)
    m.emu.set_tap(inj)
    return m, inj


@pytest.fixture
def cleanup():
    made: list[RawMaster] = []
    yield made
    for m in made:
        m.close()


def _run(m: RawMaster, n: int, cw: int = 0x000F) -> list[list[can.Message]]:
    return [m.cycle(cw=cw) for _ in range(n)]


def _ids(msgs: list[can.Message]) -> set[int]:
    return {msg.arbitration_id for msg in msgs}


def test_loss_of_a_window_drops_exactly_those_frames(cleanup) -> None:
    m, inj = _master("loss:node=2,dir=tx,frames=tpdo1,at_cycle=5,for_cycles=3")
    cleanup.append(m)
    m.bring_up()  # 3 SYNCs: indices 0..2
    cycles = _run(m, 10)  # SYNC indices 3..12
    lost = [i + 3 for i, msgs in enumerate(cycles) if TPDO1[1] not in _ids(msgs)]
    assert lost == [5, 6, 7]
    assert all(TPDO1[0] in _ids(c) and TPDO1[2] in _ids(c) for c in cycles)
    (r,) = inj.report()
    assert (r["started_cycle"], r["ended_cycle"], r["dropped"], r["matched"]) == (5, 8, 3, 3)


def test_origin_makes_cycle_0_the_next_sync(cleanup) -> None:
    m, inj = _master("loss:node=1,dir=tx,frames=tpdo1,at_cycle=1,for_cycles=1")
    cleanup.append(m)
    m.bring_up()
    inj.origin = m.emu.stats.syncs
    cycles = _run(m, 3)
    assert [TPDO1[0] in _ids(c) for c in cycles] == [True, False, True]


def test_random_loss_is_seeded_and_near_its_rate(cleanup) -> None:
    patterns = []
    for seed in (5, 5, 6):
        m, _inj = _master("loss:node=3,dir=tx,frames=tpdo1,rate=0.2", seed=seed)
        cleanup.append(m)
        m.bring_up()
        patterns.append(tuple(TPDO1[2] not in _ids(c) for c in _run(m, 400)))
    assert patterns[0] == patterns[1] != patterns[2]
    n = sum(patterns[0])
    assert 40 <= n <= 120  # binomial(400, 0.2): mean 80, sd 8


def test_bursts_lose_consecutive_frames(cleanup) -> None:
    m, _ = _master("loss:node=1,dir=tx,frames=tpdo1,rate=0.05,burst=4", seed=2)
    cleanup.append(m)
    m.bring_up()
    lost = [TPDO1[0] not in _ids(c) for c in _run(m, 600)]
    runs, k = [], 0
    for x in [*lost, False]:
        if x:
            k += 1
        elif k:
            runs.append(k)
            k = 0
    assert runs and all(r % 4 == 0 for r in runs)  # whole bursts (two may touch)


def test_rx_loss_of_rpdos_makes_the_drive_hold_then_time_out(cleanup) -> None:
    m, _ = _master("loss:node=1,dir=rx,frames=rpdo,at_cycle=4")
    cleanup.append(m)
    m.bring_up()
    replies = []
    for _ in range(15):
        replies += m.cycle(torques=(100, 100, 100))
    d1, d2 = m.emu.by_node[1], m.emu.by_node[2]
    assert d1.state.name == "FAULT" and d2.state.name == "OPERATION_ENABLED"
    (emcy,) = m.frames(obj.EMCY_BASE + 1, replies)
    assert struct.unpack_from("<H", emcy)[0] == obj.EMCY_RPDO_TIMEOUT


def test_sync_loss_seen_by_one_drive(cleanup) -> None:
    m, _ = _master("sync_loss:node=2,at_cycle=4,for_cycles=12")
    cleanup.append(m)
    for node in m.nodes:  # SYNC counter on (as bring-up sets it): gaps are counted
        m.sdo_write(node, obj.SYNC_COUNTER_OVERFLOW, 0, 240, 1)
    m.bring_up()
    counter = 0
    replies = []
    for _ in range(20):
        counter = counter % 240 + 1
        replies.append(m.cycle(counter=counter))
    silent = [i for i, r in enumerate(replies) if TPDO1[1] not in _ids(r)]
    assert silent == list(range(1, 13))  # SYNC indices 4..15 (3 were bring-up)
    # back after a gap of 12 SYNCs (>= sync_timeout_cycles 10): the drive's SYNC error
    emcy = m.frames(obj.EMCY_BASE + 2)
    assert [struct.unpack_from("<H", e)[0] for e in emcy] == [obj.EMCY_SYNC_ERROR]


def test_lockstep_delay_is_whole_cycles_of_robot_time(cleanup) -> None:
    m, inj = _master("delay:node=3,dir=tx,frames=tpdo1,delay_s=0.0015,at_cycle=5,for_cycles=1")
    ref, _ = _master()
    cleanup += [m, ref]
    for x in (m, ref):
        x.bring_up()
    got = [m.frames(TPDO1[2], m.cycle()) for _ in range(6)]  # SYNC 3..8
    want = [ref.frames(TPDO1[2], ref.cycle()) for _ in range(6)]
    assert [len(c) for c in got] == [1, 1, 0, 1, 2, 1]  # held at 5, out with 7 (1.5 -> 2 periods)
    assert got[4] == [want[2][0], want[4][0]]  # the frame of cycle 5 first, then cycle 7's own
    assert inj.report()[0]["delayed"] == 1


def test_lockstep_delay_towards_a_drive_holds_its_requests(cleanup) -> None:
    m, inj = _master("delay:node=1,dir=rx,frames=sdo,delay_s=0.0015,at_cycle=3")
    cleanup.append(m)
    m.bring_up()  # SYNC indices 0..2
    m.cycle()  # 3: the window opens
    read = bytes((0x40,)) + struct.pack("<HB", obj.STATUSWORD, 0) + bytes(4)
    for node in (1, 2):
        m.send(obj.SDO_RX_BASE + node, read)
    assert _ids(m.pump()) == {obj.SDO_TX_BASE + 2}  # node 2 answers at once
    replies = [m.frames(obj.SDO_TX_BASE + 1, m.cycle()) for _ in range(3)]  # SYNC 4..6
    assert [len(r) for r in replies] == [0, 1, 0]  # held at 3, delivered with 5 (1.5 -> 2 periods)
    assert replies[1][0][:4] == bytes((0x4B,)) + struct.pack("<HB", obj.STATUSWORD, 0)
    assert inj.report()[0]["delayed"] == 1


def test_realtime_delay_uses_the_emulator_clock() -> None:
    t = [100.0]
    m = RawMaster(EmulatorOptions(timing="realtime"), tag="faults-rt", clock=lambda: t[0])
    try:
        m.emu.set_tap(FaultInjector(["delay:node=1,dir=tx,frames=tpdo1,delay_s=0.004"], 1))
        m.nmt(obj.NMT_START)
        m.send(obj.SYNC_COB_ID, b"")
        assert TPDO1[0] not in _ids(m.pump())
        t[0] += 0.003
        assert TPDO1[0] not in _ids(m.pump())
        t[0] += 0.0015
        assert TPDO1[0] in _ids(m.pump())
    finally:
        m.close()


def test_corrupt_xor_and_bit_flips(cleanup) -> None:
    m, _ = _master(
        "corrupt:node=1,dir=tx,frames=tpdo1,xor=00000080ff,at_cycle=3,for_cycles=1",
        "corrupt:node=2,dir=tx,frames=tpdo1,bits=5,at_cycle=3,for_cycles=1",
    )
    cleanup.append(m)
    ref, _ = _master()
    cleanup.append(ref)
    for x in (m, ref):
        x.bring_up()
    got, want = m.pos_vel(m.cycle()), ref.pos_vel(ref.cycle())
    p1 = struct.pack("<ii", *got[1])
    w1 = struct.pack("<ii", *want[1])
    assert bytes(a ^ b for a, b in zip(p1, w1, strict=True)) == bytes.fromhex("00000080ff000000")
    p2 = int.from_bytes(struct.pack("<ii", *got[2]), "little")
    w2 = int.from_bytes(struct.pack("<ii", *want[2]), "little")
    assert bin(p2 ^ w2).count("1") == 5
    assert m.pos_vel(m.cycle()) == ref.pos_vel(ref.cycle())  # one frame only


def test_wrong_dlc_both_ways(cleanup) -> None:
    m, _ = _master(
        "dlc:node=3,dir=tx,frames=tpdo1,dlc=5,at_cycle=3,for_cycles=2",
        "dlc:node=1,dir=rx,frames=rpdo,at_cycle=3",
    )
    cleanup.append(m)
    m.bring_up()
    assert [len(f) for f in m.frames(TPDO1[2], m.cycle())] == [5]
    assert [len(f) for f in m.frames(TPDO1[2], m.cycle())] == [5]
    assert [len(f) for f in m.frames(TPDO1[2], m.cycle())] == [8]
    assert m.emu.by_node[1].stats.rpdo_length_errors == 2  # the RPDOs after SYNC 3 (random lengths)
    assert m.emu.stats.handler_errors == 0


def test_unknown_ids_are_sent_at_every_sync(cleanup) -> None:
    m, inj = _master(
        "unknown:per_cycle=4,at_cycle=3,for_cycles=5", "unknown:per_cycle=2,extended=true,id=0x1ABCDEF"
    )
    cleanup.append(m)
    m.bring_up()
    cycles = _run(m, 7)
    pool = {*range(0x001, 0x080), *range(0x101, 0x180)}  # ids the pre-defined set leaves unused
    std = [[x for x in c if not x.is_extended_id and x.arbitration_id in pool] for c in cycles]
    ext = [[x for x in c if x.is_extended_id] for c in cycles]
    assert [len(s) for s in std] == [4, 4, 4, 4, 4, 0, 0]
    assert all(len(e) == 2 and {x.arbitration_id for x in e} == {0x1ABCDEF} for e in ext)
    assert inj.report()[0]["sent"] == 20


@pytest.mark.parametrize(
    ("per_cycle", "can_id", "starved"), [(20, 0x001, True), (1, 0x001, False), (20, 0x7FF, False)]
)
def test_babbler_starves_lower_priority_frames_only_when_it_saturates(
    cleanup, per_cycle: int, can_id: int, starved: bool
) -> None:
    m, inj = _master(f"babble:id={can_id},per_cycle={per_cycle},at_cycle=3,for_cycles=4")
    cleanup.append(m)
    m.bring_up()
    cycles = _run(m, 6)
    flood = [sum(1 for x in c if x.arbitration_id == can_id) for c in cycles]
    assert flood == [per_cycle] * 4 + [0, 0]
    tpdos = [len(_ids(c) & set(TPDO1)) for c in cycles]
    # 20 x 135 bits > 1000 bits of a 1 ms cycle at 1 Mbit/s: nothing of lower priority gets through
    assert tpdos == ([0] * 4 + [3, 3] if starved else [3] * 6)
    assert (inj.report()[0]["starved"] > 0) == starved


def test_emcy_trigger_faults_the_drive_once(cleanup) -> None:
    m, inj = _master("emcy:node=2,code=0x2310,at_cycle=4")
    cleanup.append(m)
    m.bring_up()
    replies = [x for c in _run(m, 4) for x in c]
    emcys = [struct.unpack_from("<H", f)[0] for f in m.frames(obj.EMCY_BASE + 2, replies)]
    assert emcys == [0x2310]
    assert m.emu.by_node[2].state.name == "FAULT" and m.emu.by_node[1].state.name == "OPERATION_ENABLED"
    assert inj.report()[0]["fired"] == 1


def test_glitch_changes_one_sample(cleanup) -> None:
    m, _ = _master("glitch:node=1,rad=0.05,at_cycle=4")
    cleanup.append(m)
    ref, _ = _master()
    cleanup.append(ref)
    for x in (m, ref):
        x.bring_up()
    got = [m.pos_vel(m.cycle(cw=0x000F)) for _ in range(3)]
    want = [ref.pos_vel(ref.cycle(cw=0x000F)) for _ in range(3)]
    spike = round(0.05 * m.emu.drives[0].counts_per_rad)
    assert got[0] == want[0] and got[2] == want[2]
    assert got[1][1][0] - want[1][1][0] == spike and got[1][2] == want[1][2]


def test_stuck_drive_answers_nothing_then_comes_back(cleanup) -> None:
    m, _ = _master("stuck:node=2,at_cycle=3,for_cycles=3")
    cleanup.append(m)
    m.nmt(obj.NMT_START)
    for _ in range(3):
        m.cycle(cw=0)  # SYNC 0..2
    stuck = m.cycle(cw=0)  # SYNC 3: stuck from here
    m.send(obj.SDO_RX_BASE + 2, bytes((0x40,)) + struct.pack("<HB", obj.DEVICE_TYPE, 0) + bytes(4))
    stuck += m.pump() + m.cycle(cw=0) + m.cycle(cw=0)  # SYNC 4, 5
    assert stuck and not [x for x in stuck if x.arbitration_id & 0x7F == 2]
    assert {TPDO1[0], TPDO1[2]} <= _ids(stuck)
    assert TPDO1[1] in _ids(m.cycle(cw=0))  # SYNC 6: back
    assert m.sdo_read(2, obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402


def test_stuck_from_power_on_has_no_start(cleanup) -> None:
    m, _ = _master("stuck:node=3")
    cleanup.append(m)
    m.send(obj.SDO_RX_BASE + 3, bytes((0x40,)) + struct.pack("<HB", obj.DEVICE_TYPE, 0) + bytes(4))
    assert m.frames(obj.SDO_TX_BASE + 3, m.pump()) == []
    assert m.sdo_read(1, obj.DEVICE_TYPE) == obj.DEVICE_TYPE_SERVO_402


def test_kill_silences_everything_and_freezes_the_plant(cleanup) -> None:
    m, inj = _master("kill:at_cycle=4")
    killed = []
    inj.on_kill = lambda: killed.append(True)
    cleanup.append(m)
    m.bring_up()
    assert TPDO1[0] in _ids(m.cycle())
    after = m.cycle() + m.cycle(torques=(2000, 2000, 2000))
    assert after == [] and killed == [True]
    assert m.emu.plant_failure and "killed" in m.emu.plant_failure
    assert m.emu.stats.handler_errors == 0


def test_at_s_in_lockstep_is_robot_time(cleanup) -> None:
    m, _ = _master("loss:node=1,dir=tx,frames=tpdo1,at_s=0.005,for_s=0.002")
    cleanup.append(m)
    m.bring_up()
    lost = [i + 3 for i, c in enumerate(_run(m, 8)) if TPDO1[0] not in _ids(c)]
    assert lost == [5, 6]


def test_install_uses_the_options_and_is_idempotent(cleanup) -> None:
    m = RawMaster(
        EmulatorOptions(seed=3, faults=FaultOptions(inject=("loss:node=1,frames=tpdo1",))), tag="inst"
    )
    cleanup.append(m)
    inj = faults.install(m.emu)
    assert inj is not None and inj.seed == 3 and m.emu.tap is inj
    assert faults.install(m.emu) is inj
    plain = RawMaster(tag="none")
    cleanup.append(plain)
    assert faults.install(plain.emu) is None
    with pytest.raises(FaultSpecError, match="node 9"):
        FaultInjector(["stuck:node=9"]).attach(m.emu)


# ------------------------------------------------------------------------ the sim-target CLI
def test_cli_refuses_a_bad_fault_with_exit_code_2(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('[can]\ninterface = "virtual"\n')
    for args, message in [
        (["--fault", "loss:rat=1"], "--fault 'loss:rat=1': loss: unknown key 'rat'; did you mean 'rate'?"),
        (["--fault", "stuck:node=9"], "node 9 is not one of node_ids"),
        (["--fault-seed", "-4"], "--fault-seed -4"),
    ]:
        r = subprocess.run(
            [sys.executable, "-m", "sim_target", "--config", str(cfg), *args],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=60,
        )
        assert r.returncode == 2, r.stderr
        assert message in r.stderr and "Traceback" not in r.stderr


def test_cli_faults_apply_and_a_kill_fault_sigkills_the_process(tmp_path: Path) -> None:
    port = free_udp_port()
    cfg = tmp_path / "st.toml"
    cfg.write_text(
        f'[can]\ninterface = "udp_multicast"\nchannel = "{LOCAL_MULTICAST_GROUP}"\n'
        f'extra = {{ port = {port} }}\n[emulator.faults]\ninject = ["loss:node=2,dir=tx,frames=tpdo1"]\n'
    )
    proc = Proc("--config", str(cfg), "--fault", "kill:at_cycle=3")
    bus = open_bus(BusConfig(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, extra={"port": port}))
    try:
        proc.wait_ready()
        bus.send(can.Message(arbitration_id=0, data=bytes((obj.NMT_START, 0)), is_extended_id=False))
        time.sleep(0.2)
        seen: list[set[int]] = []
        for _ in range(5):
            bus.send(can.Message(arbitration_id=obj.SYNC_COB_ID, data=b"", is_extended_id=False))
            got: set[int] = set()
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                msg = bus.recv(0.05)
                if msg is not None and msg.arbitration_id in TPDO1:
                    got.add(msg.arbitration_id)
            seen.append(got)
        assert seen[:3] == [{TPDO1[0], TPDO1[2]}] * 3  # node 2's TPDO1 lost (config), others fine
        assert seen[3:] == [set(), set()]  # killed at the 4th SYNC
        proc.p.wait(timeout=10)
        assert proc.p.returncode == -signal.SIGKILL
    finally:
        proc.kill()
        bus.shutdown()
