"""Both sides' CAN logs of one run across processes over udp_multicast, in every format
python-can writes, read back by python-can and by a tool that is not python-can, each
checked for what standard tools need:

- every frame readable, the same frames in both readers;
- one channel per bus (sent and received frames alike);
- timestamps monotone in file order;
- causal: each TPDO1 after its SYNC (at most one TPDO1 per node between two SYNCs, none
  before the first), each SDO reply after a request of its node that it answers.

The master is `hil run --lockstep --can-log` (its own process) for the .blf that used to
crash python-can's writer, and `run_rig` in this process for all formats at once (the same
`LoggedBus`, fed to every writer); the emulator is `sim-target --can-log ... --can-log ...`
as its own process. Independent readers: cantools.logreader (candump .log, PCAN .trc),
can-utils' asc2log then cantools (.asc), the csv module (.csv), asammdf (.mf4), and for .blf,
which no installable tool here reads, `blf_reader`: a reader written from Vector's object
layout that shares no code with python-can's.
"""

from __future__ import annotations

import base64
import csv
import io
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import cantools.logreader
import pytest

from drivers import objects as obj
from drivers.bus import LOCAL_MULTICAST_GROUP
from drivers.canlog import LoggedBus, log_channel_of, open_loggers
from hil.ports import free_udp_port
from hil.rig import rigconfig
from hil.rig.runner import run_rig
from tests.integration.blf_reader import read_blf

REPO = Path(__file__).resolve().parents[2]
NODES = (1, 2, 3)
FORMATS = [".blf", ".asc", ".log", ".trc", ".csv", ".mf4"]  # .mf4: asammdf, a declared dependency

# Frame = (timestamp_s, arbitration_id, data, channel)
Frame = tuple[float, int, bytes, object]


def _configs(tmp: Path, port: int) -> tuple[Path, Path]:
    can_section = (
        f'[can]\ninterface = "udp_multicast"\nchannel = "{LOCAL_MULTICAST_GROUP}"\n'
        f"[can.extra]\nport = {port}\n"
    )
    sim = tmp / "sim-target.toml"
    sim.write_text(
        can_section + '[emulator]\nnode_ids = [1, 2, 3]\ntiming = "lockstep"\nperiod_s = 0.001\n'
        "initial_x_m = [-0.10, 0.0, -0.40]\n"
    )
    rig = tmp / "rig.toml"
    rig.write_text(
        '[rig]\nname = "can-logs"\ntarget = "drives"\n'
        # A short run (~1200 cycles): the logs' properties do not need a long one.
        '[loop]\nmode = "lockstep"\nsettle_s = 0.05\nhold_s = 0.05\n'
        + can_section
        + "[drives]\nfirst_run_check = false\n"  # the drives are a sim-target (hil.rig.first_run)
        + '[controller]\nkind = "pd"\n'
        + "[trajectory]\naccel_g = 2.5\ncycles = 1\ndwell_s = 0.02\nlength_m = 0.1\n"
        + f'[telemetry]\nenabled = false\n[record]\nout_dir = "{tmp / "runs"}"\n'
    )
    return sim, rig


def _start_sim_target(config: Path, logs: list[Path]) -> subprocess.Popen:
    args = [a for p in logs for a in ("--can-log", str(p))]
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(config), *args],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 30
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "ready" in line:
            return proc
        if not line and proc.poll() is not None:
            raise AssertionError(f"sim-target exited {proc.returncode}")
    proc.kill()
    raise AssertionError("sim-target: no ready line within 30 s")


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """One lockstep run: {"master.blf": path, "sim.blf": path, "cli-master.blf": ..., ...}."""
    tmp = tmp_path_factory.mktemp("can-logs")
    sim_cfg, rig_cfg = _configs(tmp, free_udp_port())
    out: dict[str, Path] = {}
    sim_logs = [tmp / f"sim{s}" for s in FORMATS]
    master_logs = [tmp / f"master{s}" for s in FORMATS]
    sim = _start_sim_target(sim_cfg, sim_logs)
    try:
        # The master in this process, logging every format at once (same LoggedBus as --can-log).
        buses: list[LoggedBus] = []

        def wrap(bus: can.BusABC) -> can.BusABC:
            logged = LoggedBus(bus, open_loggers(master_logs))
            buses.append(logged)
            return logged

        outcome = run_rig(rigconfig.load(rig_cfg), log=lambda _: None, install_signals=False, wrap_bus=wrap)
        assert outcome.result.exit_code == 0, outcome.result
        assert buses[0].stats.write_errors == 0 and buses[0].stats.late_frames == 0
        # The master as `hil run --can-log` (its own process), .blf.
        cli_log = tmp / "cli-master.blf"
        run = subprocess.run(
            [
                sys.executable,
                "-m",
                "hil",
                "run",
                "--config",
                str(rig_cfg),
                "--lockstep",
                "--can-log",
                str(cli_log),
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        out["cli-master.blf"] = cli_log
    finally:
        sim_out = _stop(sim)
    assert "stopped" in sim_out
    out.update({f"master{p.suffix}": p for p in master_logs})
    out.update({f"sim{p.suffix}": p for p in sim_logs})
    return out


# ----------------------------------------------------------------------------- readers
def read_python_can(path: Path) -> list[Frame]:
    return [(m.timestamp, m.arbitration_id, bytes(m.data), m.channel) for m in can.LogReader(path)]


def _cantools_frames(text: str) -> list[Frame]:
    frames = []
    for entry in cantools.logreader.Parser(io.StringIO(text)):
        ts = entry.timestamp
        seconds = ts.timestamp() if hasattr(ts, "timestamp") else ts.total_seconds()
        frames.append((seconds, entry.frame_id, bytes(entry.data), entry.channel))
    return frames


def read_other_tool(path: Path) -> list[Frame] | None:
    """The frames as a tool that is not python-can reads them; None: no such tool here."""
    suffix = path.suffix
    if suffix in (".log", ".trc"):
        return _cantools_frames(path.read_text())
    if suffix == ".asc":
        asc2log = shutil.which("asc2log")
        if asc2log is None:
            pytest.fail("can-utils' asc2log is not installed (apt-get install can-utils)")
        text = subprocess.run([asc2log, "-I", str(path)], capture_output=True, text=True, check=True).stdout
        return _cantools_frames(text)
    if suffix == ".csv":
        with path.open(newline="") as f:
            return [
                (float(r["timestamp"]), int(r["arbitration_id"], 16), base64.b64decode(r["data"]), None)
                for r in csv.DictReader(f)
            ]
    if suffix == ".mf4":
        from asammdf import MDF

        mdf = MDF(path)
        ids = mdf.get("CAN_DataFrame.ID")
        data = mdf.get("CAN_DataFrame.DataBytes").samples
        length = mdf.get("CAN_DataFrame.DataLength").samples
        bus = mdf.get("CAN_DataFrame.BusChannel").samples
        return [
            (float(ts), int(cid), bytes(data[i][: int(length[i])]), int(bus[i]))
            for i, (ts, cid) in enumerate(zip(ids.timestamps, ids.samples, strict=True))
        ]
    if suffix == ".blf":
        return read_blf(path)  # written from Vector's object layout, no code of python-can
    return None


# ----------------------------------------------------------------------------- checks
def check(frames: list[Frame], what: str) -> dict[str, int]:
    """The standard-tool properties; raises AssertionError naming the first violation."""
    assert frames, f"{what}: no frames"
    channels = {f[3] for f in frames}
    assert len(channels) == 1, f"{what}: one bus, several channels {channels}"
    for i in range(1, len(frames)):
        assert frames[i][0] >= frames[i - 1][0], (
            f"{what}: frame {i} (0x{frames[i][1]:03X}) stamped {frames[i - 1][0] - frames[i][0]:.6f} s "
            f"before the frame written before it"
        )
    tpdo1 = {obj.TPDO1_BASE + n: n for n in NODES}
    sdo_tx = {0x600 + n: n for n in NODES}  # client -> server (request)
    sdo_rx = {0x580 + n: n for n in NODES}  # server -> client (reply)
    syncs = tpdos = replies = 0
    in_window: dict[int, int] = dict.fromkeys(NODES, 0)
    pending: dict[int, float | None] = dict.fromkeys(NODES, None)
    for i, (ts, cid, _, _) in enumerate(frames):
        if cid == obj.SYNC_COB_ID:
            syncs += 1
            in_window = dict.fromkeys(NODES, 0)
        elif cid in tpdo1:
            n = tpdo1[cid]
            assert syncs > 0, f"{what}: TPDO1 of node {n} (frame {i}) before any SYNC"
            assert in_window[n] == 0, (
                f"{what}: two TPDO1 of node {n} after one SYNC (frame {i}): one is before its SYNC"
            )
            in_window[n] += 1
            tpdos += 1
        elif cid in sdo_tx:
            pending[sdo_tx[cid]] = ts
        elif cid in sdo_rx:
            n = sdo_rx[cid]
            request = pending[n]
            assert request is not None, f"{what}: SDO reply of node {n} (frame {i}) before its request"
            assert ts >= request
            pending[n] = None
            replies += 1
    assert syncs > 500 and tpdos > 3 * 400 and replies > 10, (what, syncs, tpdos, replies)
    return {"frames": len(frames), "syncs": syncs, "tpdo1": tpdos, "sdo_replies": replies}


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".trc", ".csv", ".mf4"])
@pytest.mark.parametrize("side", ["master", "sim"])
def test_log_reads_back_in_two_tools_one_channel_monotone_causal(logs, side, suffix):
    path = logs[f"{side}{suffix}"]
    ours = read_python_can(path)
    figures = check(ours, f"{path.name} (python-can)")
    other = read_other_tool(path)
    assert other is not None, f"{path.name}: no second reader for {suffix}"
    check(other, f"{path.name} (other tool)")
    assert [(f[1], f[2]) for f in other] == [(f[1], f[2]) for f in ours], f"{path.name}: readers disagree"
    # The same instants, to the format's resolution (1 us for candump, asc and trc).
    base_ours, base_other = ours[0][0], other[0][0]
    worst = max(abs((a[0] - base_ours) - (b[0] - base_other)) for a, b in zip(ours, other, strict=True))
    assert worst < 2e-6, f"{path.name}: relative timestamps differ by {worst:.6f} s between readers"
    assert figures["frames"] == len(other)


def test_cli_master_blf_is_complete_and_causal(logs):
    frames = read_python_can(logs["cli-master.blf"])
    check(frames, "cli-master.blf")
    assert {f[3] for f in frames} == {0}  # BLF channel 1 (python-can reads it back 0-based)


def test_the_checks_catch_what_the_issue_found():
    sync, tpdo, req, rep = obj.SYNC_COB_ID, obj.TPDO1_BASE + 1, 0x601, 0x581
    good = [(k * 1e-3, sync, b"", 0) for k in range(1500)]
    good = sorted(good + [(k * 1e-3 + 2e-4, tpdo, b"", 0) for k in range(1500)])
    good += [(2.0 + k * 1e-3, cid, b"", 0) for k in range(0, 30, 2) for cid in (req,)]
    good = sorted(good + [(2.0 + k * 1e-3 + 5e-4, rep, b"", 0) for k in range(0, 30, 2)])
    assert check(good, "good")["tpdo1"] == 1500
    early = [f if f[1] != tpdo or f[0] < 0.5 else (f[0] - 4e-4, *f[1:]) for f in good]
    with pytest.raises(AssertionError, match="stamped"):
        check(early, "TPDO before its SYNC, file order kept")  # file order != stamp order
    with pytest.raises(AssertionError, match="two TPDO1 of node 1"):
        check(sorted(early), "TPDO before its SYNC")
    with pytest.raises(AssertionError, match="SDO reply of node 1"):
        check(sorted(f if f[1] != rep else (f[0] - 1e-3, *f[1:]) for f in good), "reply first")
    with pytest.raises(AssertionError, match="several channels"):
        check([(0.0, sync, b"", 0), (1.0, sync, b"", 6173)], "two channels")


def test_udp_log_channel_is_the_writers_default():
    # A multicast group is no channel any writer understands: the writer's default (None).
    bus = can.Bus(interface="virtual", channel="vcan7")
    try:
        assert log_channel_of(bus) == "vcan7"
    finally:
        bus.shutdown()
    assert log_channel_of(object()) is None
