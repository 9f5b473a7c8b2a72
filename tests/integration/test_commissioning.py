"""Issue 20: the commissioning tools (drivers.scan, drivers.sdo_tool) and bring-up against the
strict emulator on a python-can virtual bus, in this process: a good bus, and the bad buses
(a node missing, two nodes with one id, a drive in fault at power-on, a drive of another
identity, a drive that refuses mode 10). Each bad bus must give a sentence that names the
node and the object, and nothing may move: no drive leaves Switch on disabled / Fault, the
plant stays where it was."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from drivers import cia402, scan, sdo_tool
from drivers import objects as obj
from drivers.bringup import DrivesConfig, bring_up_from_config
from drivers.eds import standard_od
from drivers.errors import BringUpError
from drivers.scan import ScanExpectation
from sim_target.emulator import DeltaEmulator
from sim_target.options import EmulatorOptions

S = cia402.State
OUR_VENDOR = 0x00D17A00


@contextlib.contextmanager
def emulators(channel: str, *options: EmulatorOptions) -> Iterator[tuple[can.BusABC, list[DeltaEmulator]]]:
    """Emulators (each on its own bus object of `channel`) and the master's bus."""
    buses = [can.Bus(interface="virtual", channel=channel) for _ in options]
    emus = [DeltaEmulator(b, o) for b, o in zip(buses, options, strict=True)]
    master = can.Bus(interface="virtual", channel=channel)
    try:
        for e in emus:
            e.start()
        yield master, emus
    finally:
        for e in emus:
            e.stop()
        for b in (*buses, master):
            b.shutdown()


def nothing_moved(emus: list[DeltaEmulator], q0: list[np.ndarray]) -> None:
    for e, q in zip(emus, q0, strict=True):
        for d in e.drives:
            assert d.state in (S.SWITCH_ON_DISABLED, S.FAULT), (d.node_id, d.state)
            assert d.tau_applied_nm == 0.0
            assert d.stats.transitions.get(4, 0) == 0  # never Operation enabled (transition 4)
        assert np.array_equal(e.q_true, q)


def test_scan_of_a_good_bus(vchannel: str) -> None:
    with emulators(vchannel, EmulatorOptions()) as (bus, _):
        t0 = time.monotonic()
        r = scan.scan(
            bus, expect=ScanExpectation(node_ids=(1, 2, 3), vendor_id=OUR_VENDOR, counts_per_rev=2**20)
        )
        took = time.monotonic() - t0
    # The bound: three nodes in at most 2 s whatever the number of ids probed (127 here).
    assert r.probed == 127 and took <= 2.0, took
    assert r.ok, scan.table(r)
    assert [n.node_id for n in r.nodes] == [1, 2, 3]
    for n in r.nodes:
        assert n.sdo_answers == 1 and n.is_402 and n.cst_supported
        assert n.vendor_id == OUR_VENDOR and n.state == "Switch on disabled"
        assert n.nmt_state == "PRE-OPERATIONAL" and n.producer_heartbeat_ms == 100
        assert n.counts_per_rev == 2**20 and n.rated_torque_mnm == 10_000
    j = r.to_json()
    assert j["ok"] and len(j["nodes"]) == 3 and j["nodes"][0]["device_type"] == obj.DEVICE_TYPE_SERVO_402
    text = scan.table(r)
    assert "verdict: ok" in text and "3 node(s) found, 127 ids probed" in text


def test_a_node_missing(vchannel: str) -> None:
    cfg = DrivesConfig(census_s=0.0, sdo_timeout_s=0.1)
    with emulators(vchannel, EmulatorOptions(node_ids=(1, 2, 4))) as (bus, emus):
        q0 = [e.q_true.copy() for e in emus]
        r = scan.scan(bus, range(1, 9), expect=ScanExpectation(node_ids=(1, 2, 3)))
        with pytest.raises(BringUpError) as err:
            bring_up_from_config(bus, cfg, 1_000_000)
        nothing_moved(emus, q0)
    assert not r.ok and [n.node_id for n in r.nodes] == [1, 2, 4]
    assert any("node 3 did not answer" in p for p in r.problems), r.problems
    assert err.value.node_id == 3 and "no SDO answer" in str(err.value)


def test_two_nodes_with_one_id(vchannel: str) -> None:
    # a second robot's drives on the same bus: node 3 answers twice
    with emulators(vchannel, EmulatorOptions(), EmulatorOptions(node_ids=(3, 4, 5))) as (bus, emus):
        q0 = [e.q_true.copy() for e in emus]
        r = scan.scan(bus, range(1, 9))
        nothing_moved(emus, q0)
    by_id = {n.node_id: n for n in r.nodes}
    assert by_id[3].sdo_answers == 2
    assert any("two devices have node id 3" in p for p in by_id[3].problems), by_id[3].problems
    assert by_id[1].ok and by_id[4].ok and not r.ok


def test_a_drive_in_fault_at_power_on(vchannel: str) -> None:
    cfg = DrivesConfig(census_s=0.0)
    with emulators(vchannel, EmulatorOptions(fault_at_power_on=(2,))) as (bus, emus):
        q0 = [e.q_true.copy() for e in emus]
        r = scan.scan(bus, range(1, 9))
        with pytest.raises(BringUpError) as err:
            bring_up_from_config(bus, cfg, 1_000_000)
        nothing_moved(emus, q0)
        n2 = {n.node_id: n for n in r.nodes}[2]
        assert n2.state == "Fault" and n2.error_code == obj.EMCY_DEVICE_HARDWARE
        assert n2.error_history[:1] == [obj.EMCY_DEVICE_HARDWARE] and n2.error_register & 1
        assert any("in Fault 0x603F = 0x5000" in p for p in n2.problems), n2.problems
        e = err.value
        assert (e.node_id, e.step, e.index) == (2, "statusword", obj.STATUSWORD), e
        assert "0x603F = 0x5000" in str(e) and "reset-faults" in str(e)
        # the tool resets it (transition 15: Switch on disabled, no further)
        with sdo_tool.Session(bus, standard_od) as s:
            out = sdo_tool.reset_fault(s, 2)
            again = sdo_tool.reset_fault(s, 1)
        assert out.reset and out.after == "Switch on disabled" and out.error_code == 0x5000, out
        assert "fault reset" in out.line() and "no fault to reset" in again.line()
        assert emus[0].by_node[2].state is S.SWITCH_ON_DISABLED
        nothing_moved(emus, q0)


def test_a_drive_with_the_wrong_identity(vchannel: str) -> None:
    cfg = DrivesConfig(census_s=0.0, vendor_id=OUR_VENDOR)
    with emulators(vchannel, EmulatorOptions(od_values=("2/0x1018:1=0x0000009A",))) as (bus, emus):
        q0 = [e.q_true.copy() for e in emus]
        r = scan.scan(bus, range(1, 9), expect=ScanExpectation(node_ids=(1, 2, 3), vendor_id=OUR_VENDOR))
        with pytest.raises(BringUpError) as err:
            bring_up_from_config(bus, cfg, 1_000_000)
        nothing_moved(emus, q0)
    n2 = {n.node_id: n for n in r.nodes}[2]
    assert n2.vendor_id == 0x9A
    assert any(
        "vendor-ID (0x1018:01) is 0x0000009A, the configuration expects 0x00D17A00" in p for p in n2.problems
    )
    assert (err.value.node_id, err.value.step, err.value.index) == (2, "identity", obj.IDENTITY)


def test_a_drive_that_refuses_mode_10(vchannel: str) -> None:
    # 0x6502 without the CST bit: the emulated drive then refuses 0x6060 = 10 as well
    cfg = DrivesConfig(census_s=0.0)
    with emulators(vchannel, EmulatorOptions(od_values=("3/0x6502=0x000000A5",))) as (bus, emus):
        q0 = [e.q_true.copy() for e in emus]
        r = scan.scan(bus, range(1, 9))
        with sdo_tool.Session(bus, standard_od) as s, pytest.raises(sdo_tool.SdoToolError) as refused:
            s.write(3, sdo_tool.ObjectRef(obj.MODES_OF_OPERATION, 0), "10")
        with pytest.raises(BringUpError) as err:
            bring_up_from_config(bus, cfg, 1_000_000)
        nothing_moved(emus, q0)
    n3 = {n.node_id: n for n in r.nodes}[3]
    assert n3.cst_supported is False and any("no cyclic synchronous torque" in p for p in n3.problems)
    assert "SDO abort 0x06090030" in str(refused.value)
    assert (err.value.node_id, err.value.step, err.value.index) == (
        3,
        "supported modes",
        obj.SUPPORTED_DRIVE_MODES,
    )


def test_sdo_read_write_and_dump(vchannel: str, tmp_path) -> None:
    from drivers.eds import EDS_PATH, od_for

    with (
        emulators(vchannel, EmulatorOptions()) as (bus, emus),
        sdo_tool.Session(bus, lambda n: od_for(n, EDS_PATH)) as s,
    ):
        r = s.read(1, sdo_tool.parse_object("0x6041"))
        assert r.name == "Statusword" and r.value == emus[0].by_node[1].statusword
        assert "Switch on disabled" in r.line()
        back = s.write(2, sdo_tool.parse_object("0x6072"), "1500")
        assert back is not None and back.value == 1500
        assert emus[0].by_node[2]._max_pm == 1500
        ident = s.read(1, sdo_tool.parse_object("0x1018:1"))
        assert ident.value == OUR_VENDOR and ident.name
        with pytest.raises(sdo_tool.SdoToolError, match=r"refused to read 0x2345:00: SDO abort 0x06020000"):
            s.read(1, sdo_tool.parse_object("0x2345"))
        with pytest.raises(sdo_tool.SdoInputError, match="outside UNSIGNED16"):
            s.write(1, sdo_tool.parse_object("0x6072"), "70000")
        with pytest.raises(sdo_tool.SdoInputError, match="--type"):
            s.write(1, sdo_tool.parse_object("0x2345"), "1")
        lines, od = sdo_tool.dump(s, 1)
        sdo_tool.write_dcf(od, tmp_path / "n1.dcf", 1)
    assert any(line.startswith("0x1018:01 ") and "0xD17A00" in line for line in lines)
    assert any(line.startswith("0x608F:01 ") and "1048576" in line for line in lines)
    dcf = (tmp_path / "n1.dcf").read_text()
    assert "ParameterValue=" in dcf and "NodeID=1" in dcf.replace(" ", "")


def test_parse_object_and_value() -> None:
    P = sdo_tool.parse_object
    assert (P("0x6041").index, P("0x6041").sub) == (0x6041, 0)
    assert (P("1018:1").index, P("1018:1").sub) == (0x1018, 1)
    assert P("0x608F:0x02").sub == 2 and P("1018sub4").sub == 4
    for bad in ("0x12345", "60z1", "0x1018:256", ""):
        with pytest.raises(sdo_tool.SdoInputError):
            P(bad)
    assert sdo_tool.parse_value("-3", obj.INTEGER16) == -3
    assert sdo_tool.parse_value("0x10", obj.UNSIGNED8) == 16
    with pytest.raises(sdo_tool.SdoInputError, match="outside INTEGER8"):
        sdo_tool.parse_value("200", obj.INTEGER8)
    with pytest.raises(sdo_tool.SdoInputError, match="not an integer"):
        sdo_tool.parse_value("ten", obj.UNSIGNED32)


def test_a_fault_left_by_the_previous_master_is_reset_not_refused(vchannel: str) -> None:
    """0x8130 (heartbeat of the master lost) is what a run that ended leaves: bring-up goes on,
    noting it, and the cyclic master resets it (as before the power-on fault rule)."""
    cfg = DrivesConfig(census_s=0.0)
    with emulators(vchannel, EmulatorOptions()) as (bus, emus):
        emus[0].inject_fault(1, obj.EMCY_HEARTBEAT_ERROR)
        time.sleep(0.05)
        assert emus[0].by_node[1].state is S.FAULT
        infos = bring_up_from_config(bus, cfg, 1_000_000)
    assert any("previous master" in n and "0x8130" in n for n in infos[0].notes), infos[0].notes
