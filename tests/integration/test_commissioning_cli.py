"""Issue 20: `hil drives scan|sdo|reset-faults|dump` as a user runs them, in their own
process: against the emulator in the command's process (rig.target = "embedded", virtual
bus) and in two terminals (`sim-target --config F` as its own process on udp_multicast, the
interface-local group, a free port; `hil drives ... --config F` with rig.target = "drives").
Bad input gives a message and exit 2, an unreachable node exit 3, never a traceback."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil.ports import free_udp_port
from hil.procs import PARENT_ENV

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
ENV.pop(PARENT_ENV, None)


def hil(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hil", *argv],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def embedded_config(tmp_path: Path, channel: str, emulator: str = "") -> Path:
    p = tmp_path / "embedded.toml"
    p.write_text(
        f'[rig]\nname = "commission"\ntarget = "embedded"\n[loop]\nmode = "lockstep"\n'
        f'[can]\ninterface = "virtual"\nchannel = "{channel}"\n[telemetry]\nenabled = false\n'
        f"[emulator]\n{emulator}\n"
    )
    return p


def no_traceback(r: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in r.stdout + r.stderr, r.stdout + r.stderr


def test_embedded_scan_table_and_json(tmp_path: Path, vchannel: str) -> None:
    cfg = embedded_config(tmp_path, vchannel)
    r = hil("drives", "scan", "--config", str(cfg))
    no_traceback(r)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split()[:3] == ["node", "NMT", "hb"]
    assert [ln.split()[0] for ln in lines[1:4]] == ["1", "2", "3"]
    assert "Switch on disabled" in lines[1] and "0x00D17A00" in lines[1]
    assert "verdict: ok" in r.stdout
    j = json.loads(hil("drives", "scan", "--config", str(cfg), "--json").stdout)
    assert j["ok"] and [n["node_id"] for n in j["nodes"]] == [1, 2, 3] and j["duration_s"] <= 2.0


def test_embedded_fault_at_power_on_scan_then_reset(tmp_path: Path, vchannel: str) -> None:
    cfg = embedded_config(tmp_path, vchannel, "fault_at_power_on = [2]")
    r = hil("drives", "scan", "--config", str(cfg))
    no_traceback(r)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "node 2: PROBLEM: in Fault 0x603F = 0x5000" in r.stdout
    # each command starts the emulator afresh (it is in the command's process): reset shows it
    r = hil("drives", "reset-faults", "--config", str(cfg))
    no_traceback(r)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "node 2: fault reset (0x603F was 0x5000" in r.stdout and "now Switch on disabled" in r.stdout
    assert "node 1: Switch on disabled: no fault to reset" in r.stdout


def test_embedded_sdo_and_dump(tmp_path: Path, vchannel: str) -> None:
    cfg = embedded_config(tmp_path, vchannel)
    r = hil("drives", "sdo", "1", "read", "0x1018:1", "--config", str(cfg))
    assert r.returncode == 0 and "0x1018:01 Vendor-ID [UNSIGNED32] = 13728256 (0xD17A00)" in r.stdout, (
        r.stderr
    )
    r = hil("drives", "sdo", "3", "write", "0x6072", "1200", "--config", str(cfg))
    assert r.returncode == 0 and "reads back 0x6072:00 Max torque [UNSIGNED16] = 1200" in r.stdout, r.stderr
    r = hil("drives", "sdo", "1", "write", "0x6060", "7", "--config", str(cfg))
    no_traceback(r)
    assert r.returncode == 3 and "node 1 refused to write 7 to 0x6060:00: SDO abort 0x06090030" in r.stderr
    out, dcf = tmp_path / "n1.txt", tmp_path / "n1.dcf"
    r = hil("drives", "dump", "1", "--out", str(out), "--dcf", str(dcf), "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert "0x6041:00 Statusword [UNSIGNED16] = 576 (0x240)  Switch on disabled" in text
    assert "ParameterValue=" in dcf.read_text()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["scan", "--ids", "0-200"], "--ids '0-200': node ids are 1..127"),
        (["scan", "--ids", "a-b"], "expected ranges like"),
        (["sdo", "1", "read", "0xZZ"], "object '0xZZ': expected INDEX[:SUB]"),
        (["sdo", "1", "write", "0x6072"], "sdo write: give the VALUE"),
        (["sdo", "1", "write", "0x6072", "99999"], "value 99999 is outside UNSIGNED16"),
        (["sdo", "1", "write", "0x2345", "1"], "0x2345:00 is not in the EDS: its type is unknown"),
        (["scan", "--eds", "/nonexistent.eds"], "EDS /nonexistent.eds: no such file"),
    ],
)
def test_bad_input(tmp_path: Path, vchannel: str, argv: list[str], message: str) -> None:
    cfg = embedded_config(tmp_path, vchannel)
    r = hil("drives", *argv, "--config", str(cfg))
    no_traceback(r)
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr, r.stderr


@pytest.fixture
def two_terminal(tmp_path: Path) -> Iterator[Path]:
    """sim-target in its own process on udp_multicast (interface-local group, a free port),
    and the config file both sides read (target = "drives": the tools start nothing)."""
    with sim_target_running(tmp_path, "[emulator]\nfault_at_power_on = [3]\n") as cfg:
        yield cfg


@contextlib.contextmanager
def sim_target_running(tmp_path: Path, sections: str, mode: str = "lockstep") -> Iterator[Path]:
    port = free_udp_port()
    cfg = tmp_path / "two.toml"
    cfg.write_text(
        f'[rig]\nname = "commission-two"\ntarget = "drives"\n[loop]\nmode = "{mode}"\n'
        f'[can]\ninterface = "udp_multicast"\nchannel = ""\nport = {port}\n[telemetry]\nenabled = false\n'
        + sections
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(cfg)],
        cwd=REPO,
        env=ENV,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        seen = []
        while not seen or "ready" not in seen[-1]:
            line = proc.stdout.readline()
            assert line, f"sim-target exited: {''.join(seen)}"
            seen.append(line)
        assert f"port {port}" in seen[-1]
        yield cfg
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_two_terminal_elmo_drives_scan_against_their_eds(tmp_path: Path) -> None:
    """Drives of another vendor's EDS as a sim-target process; the scan with that EDS."""
    elmo = REPO / "tests" / "data" / "eds" / "elmo_gold_v002.dcf"
    sections = (
        f'[drives]\neds = "{elmo}"\ncounts_per_rev = 1048576\n'
        f'[emulator]\neds_path = "{elmo}"\nod_values = ["0x6076=10000", "0x608F:1=1048576"]\n'
    )
    with sim_target_running(tmp_path, sections) as cfg:
        r = hil("drives", "scan", "--config", str(cfg))
        no_traceback(r)
        assert r.returncode == 0 and "verdict: ok" in r.stdout, r.stdout + r.stderr
        assert "0x0000009A/0x00030923/0x000103F6" in r.stdout  # the Elmo's identity from its EDS
        r = hil("drives", "sdo", "1", "read", "0x6072", "--config", str(cfg))
        assert r.returncode == 0 and "0x6072:00 max_torque [UNSIGNED16] = 50000" in r.stdout, (
            r.stdout + r.stderr
        )


def test_two_terminal_zero_then_jog(tmp_path: Path) -> None:
    """`hil drives zero` and `hil drives jog` against a sim-target process in realtime, whose
    encoders are mounted off zero and one reversed."""
    sections = (
        "[drives]\ncensus_s = 0.2\nfirst_run_check = false\n[emulator]\ninitial_q_rad = [0.0, 0.0, 0.0]\n"
        "encoder_offset_counts = [3000, -4000, 5000]\nencoder_direction = [-1, 1, 1]\n"
        "[emulator.drive]\nsync_timeout_cycles = 50\n"
    )
    with sim_target_running(tmp_path, sections, mode="realtime") as cfg:
        out = tmp_path / "zeroed.toml"
        r = hil("drives", "zero", "--config", str(cfg), "--out", str(out), "--yes", timeout=120)
        no_traceback(r)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "direction -1, offset 3000" in r.stdout and "direction +1, offset -4000" in r.stdout, r.stdout
        r = hil("drives", "jog", "--config", str(out), "--joint", "3", "--by", "0.05", "--deadman", "none",
                timeout=120)  # fmt: skip
        no_traceback(r)
        assert r.returncode == 0 and "jog: reached" in r.stdout, r.stdout + r.stderr


def test_two_terminal_scan_sdo_reset(two_terminal: Path) -> None:
    cfg = str(two_terminal)
    r = hil("drives", "scan", "--config", cfg, "--json")
    no_traceback(r)
    j = json.loads(r.stdout)
    assert r.returncode == 1 and not j["ok"]
    by_id = {n["node_id"]: n for n in j["nodes"]}
    assert sorted(by_id) == [1, 2, 3] and by_id[3]["state"] == "Fault" and by_id[1]["ok"]
    assert by_id[1]["heartbeat_period_ms"] is not None and 80 <= by_id[1]["heartbeat_period_ms"] <= 130
    r = hil("drives", "reset-faults", "--config", cfg, "3")
    assert r.returncode == 0 and "node 3: fault reset" in r.stdout, r.stdout + r.stderr
    r = hil("drives", "sdo", "3", "read", "0x6041", "--config", cfg)
    assert r.returncode == 0 and "Switch on disabled" in r.stdout, r.stdout + r.stderr
    r = hil("drives", "scan", "--config", cfg)  # the sim-target keeps the state between commands
    assert r.returncode == 0 and "verdict: ok" in r.stdout, r.stdout + r.stderr
    r = hil("drives", "sdo", "9", "read", "0x1000", "--config", cfg)
    no_traceback(r)
    assert r.returncode == 3 and "node 9: no SDO answer" in r.stderr


VCAN_SKIP = (
    "no vcan0: scripts/setup-vcan.sh makes it on a Linux host with SocketCAN; "
    "scripts/vcan-vm.sh runs these tests in a VM that has it"
)


@pytest.mark.vcan
@pytest.mark.timeout(1200)
def test_vcan_two_processes_scan_sdo_reset(tmp_path: Path, capsys) -> None:
    """The same tools on SocketCAN (vcan0, in the vcan guest): sim-target as its own process.
    The guest is an order of magnitude slower than the host (an interpreter's imports take a
    minute there): the commands run in this process, through the CLI's own entry point, and
    the waits are generous, with no time bound on the steps."""
    from hil.cli import main as hil_main

    def cli(*argv: str) -> subprocess.CompletedProcess:
        rc = hil_main(list(argv))
        got = capsys.readouterr()
        return subprocess.CompletedProcess(argv, rc, got.out, got.err)

    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip(VCAN_SKIP)
    cfg = tmp_path / "vcan.toml"
    cfg.write_text(
        '[rig]\nname = "commission-vcan"\ntarget = "drives"\n[loop]\nmode = "lockstep"\n'
        '[can]\ninterface = "socketcan"\nchannel = "vcan0"\n[telemetry]\nenabled = false\n'
        "[drives]\nsdo_timeout_s = 5.0\n[emulator]\nfault_at_power_on = [2]\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(cfg)], cwd=REPO, env=ENV,
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        seen: list[str] = []
        while not seen or "ready" not in seen[-1]:
            line = proc.stdout.readline()
            assert line, f"sim-target exited: {''.join(seen)}"
            seen.append(line)
        r = cli("drives", "scan", "--config", str(cfg), "--ids", "1-8", "--window", "3", "--json")
        no_traceback(r)
        j = json.loads(r.stdout)
        by_id = {n["node_id"]: n for n in j["nodes"]}
        assert sorted(by_id) == [1, 2, 3] and by_id[2]["state"] == "Fault" and by_id[1]["ok"], r.stdout
        r = cli("drives", "reset-faults", "--config", str(cfg), "2")
        assert r.returncode == 0 and "node 2: fault reset" in r.stdout, r.stdout + r.stderr
        r = cli("drives", "sdo", "2", "read", "0x6041", "--config", str(cfg))
        assert r.returncode == 0 and "Switch on disabled" in r.stdout, r.stdout + r.stderr
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
