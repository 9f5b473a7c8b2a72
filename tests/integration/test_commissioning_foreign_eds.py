"""Issue 20, item 5: drives described by other people's EDS files (tests/data/eds, with their
origin and licence). The emulated drives' object dictionary comes from the vendor's file
(its PDO count and default mappings, its dummies, its 0x6502, the objects it lacks); the
master is given no EDS at all (it knows only the standard objects) and must either bring the
drives up and run, or refuse with a message that names the object."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers import objects as obj
from drivers import scan
from hil.data import runlog
from hil.rig import rigconfig
from hil.rig import runner as rig

DATA = Path(__file__).resolve().parents[1] / "data" / "eds"
ELMO = DATA / "elmo_gold_v002.dcf"
ROS2_SLAVE = DATA / "ros2_canopen_cia402_slave.eds"
PRBT = DATA / "pilz_prbt_0_1.dcf"
# What the vendor's tool leaves in a commissioned Elmo (the EDS defaults are 0 and 1/1).
ELMO_STORED = ["0x6076=10000", "0x608F:1=1048576", "0x608F:2=1"]


def config(channel: str, eds: Path, tmp_path: Path, *, od_values=(), **drives):
    table = {
        "rig": {"name": "foreign", "target": "embedded"},
        "loop": {"mode": "lockstep"},
        "can": {"interface": "virtual", "channel": channel},
        "drives": {"layout": "per_drive", "sync_counter": False, **drives},
        "emulator": {"eds_path": str(eds), "od_values": list(od_values)},
        "trajectory": {"cycles": 1},
        "telemetry": {"enabled": False},
        "record": {"out_dir": str(tmp_path)},
    }
    return rigconfig.build(table)


def test_elmo_gold_brings_up_and_runs_in_lockstep(vchannel: str, tmp_path: Path) -> None:
    cfg = config(vchannel, ELMO, tmp_path, od_values=ELMO_STORED)
    assert cfg.drives.eds == ""  # the master has no EDS: standard objects only
    lines: list[str] = []
    out = rig.run_rig(cfg, run_id="elmo", log=lines.append, install_signals=False)
    assert out.result.exit_code == 0, out.result.end_reason
    assert "completed" in out.result.end_reason
    rows, _ = runlog.read_run(out.record_path)
    assert len(rows) == out.result.cycles
    assert out.summary["rmse_x_mm"] < 5.0, out.summary
    assert any("vendor 0x0000009A" in line for line in lines), lines  # the Elmo identity


def test_elmo_gold_refusals_name_the_object(vchannel: str, tmp_path: Path) -> None:
    # 1. the SYNC counter: the Elmo has no 0x1019
    cfg = config(vchannel, ELMO, tmp_path, od_values=ELMO_STORED, sync_counter=True)
    with pytest.raises(rig.RigError, match=r"object 0x1019:00: the drive has no 0x1019"):
        rig.run_rig(cfg, run_id="x", log=lambda m: None, install_signals=False)
    # 2. the shared torque RPDO needs the INTEGER16 dummy, which the Elmo does not declare
    cfg = config(vchannel + "b", ELMO, tmp_path, od_values=ELMO_STORED, layout="shared_torque")
    with pytest.raises(rig.RigError, match=r"step 'RPDO1 mapping', object 0x1600.*0x06040041") as err:
        rig.run_rig(cfg, run_id="x", log=lambda m: None, install_signals=False)
    assert "not started" not in str(err.value)
    # 3. its EDS defaults, not commissioned: 0x6076 = 0
    cfg = config(vchannel + "c", ELMO, tmp_path)
    with pytest.raises(rig.RigError, match=r"object 0x6076.*rated torque 0x6076 is 0"):
        rig.run_rig(cfg, run_id="x", log=lambda m: None, install_signals=False)
    assert not list(tmp_path.glob("*.parquet"))  # refused runs leave no record


@pytest.mark.parametrize("eds", [ROS2_SLAVE, PRBT], ids=["ros2_canopen_cia402_slave", "pilz_prbt"])
def test_drives_without_torque_mode_are_refused_at_0x6502(vchannel: str, tmp_path: Path, eds: Path) -> None:
    cfg = config(vchannel, eds, tmp_path)
    with pytest.raises(rig.RigError) as err:
        rig.run_rig(cfg, run_id="x", log=lambda m: None, install_signals=False)
    text = str(err.value)
    assert "step 'supported modes', object 0x6502:00" in text, text
    assert "does not support cyclic synchronous torque" in text


def test_scan_of_elmo_drives_against_their_eds(vchannel: str) -> None:
    import can

    from drivers.eds import eds_identity, od_for
    from sim_target.emulator import DeltaEmulator
    from sim_target.options import EmulatorOptions

    ebus = can.Bus(interface="virtual", channel=vchannel)
    bus = can.Bus(interface="virtual", channel=vchannel)
    emu = DeltaEmulator(
        ebus, EmulatorOptions(eds_path=str(ELMO), od_values=(*ELMO_STORED, "3/0x1018:2=0x1234"))
    )
    emu.start()
    try:
        want = scan.ScanExpectation(
            node_ids=(1, 2, 3), eds=eds_identity(od_for(None, ELMO)), eds_name=ELMO.name
        )
        r = scan.scan(bus, range(1, 9), expect=want)
    finally:
        emu.stop()
        ebus.shutdown()
        bus.shutdown()
    by_id = {n.node_id: n for n in r.nodes}
    assert by_id[1].ok and by_id[2].ok, scan.table(r)
    assert by_id[1].vendor_id == 0x9A and by_id[1].product_code == 0x00030923
    assert by_id[1].device_type == 0x192 and by_id[1].cst_supported
    assert "0x1005" not in by_id[1].missing  # not asked by the scan; but 0x1019 is not read either
    p3 = by_id[3].problems
    assert any(
        "does not match the EDS elmo_gold_v002.dcf: product code 0x1018:02 is 0x00001234" in p for p in p3
    ), p3
    assert by_id[1].counts_per_rev == 2**20 and by_id[1].rated_torque_mnm == 10_000
    assert by_id[2].device_type & 0xFFFF == obj.DEVICE_PROFILE_402


def test_scan_names_the_objects_a_drive_lacks_against_the_eds_given(vchannel: str) -> None:
    """ros2_canopen's fake slave scanned against our EDS: it has no 0x1003, 0x603F, 0x6076."""
    import can

    from drivers.eds import EDS_PATH, od_for
    from sim_target.emulator import DeltaEmulator
    from sim_target.options import EmulatorOptions

    ebus = can.Bus(interface="virtual", channel=vchannel)
    bus = can.Bus(interface="virtual", channel=vchannel)
    emu = DeltaEmulator(ebus, EmulatorOptions(eds_path=str(ROS2_SLAVE)))
    emu.start()
    try:
        want = scan.ScanExpectation(
            eds_objects=frozenset(od_for(None, EDS_PATH).keys()), eds_name="delta_drive.eds"
        )
        r = scan.scan(bus, [1], expect=want)
    finally:
        emu.stop()
        ebus.shutdown()
        bus.shutdown()
    p = r.nodes[0].problems
    for index in ("0x1003", "0x603F", "0x6076"):
        assert f"does not match the EDS delta_drive.eds: it lists {index}, the drive does not have it" in p, p
    assert any("no cyclic synchronous torque" in x for x in p), p
