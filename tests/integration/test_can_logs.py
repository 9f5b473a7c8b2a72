"""Both sides' CAN logs of one run across processes over udp_multicast, in every format
python-can writes, read back by python-can and by a tool that is not python-can, each
checked for what standard tools need:

- every frame readable, the same frames in both readers;
- one channel per bus (sent and received frames alike);
- timestamps monotone in file order;
- causal: each TPDO1 after its SYNC (at most one TPDO1 per node between two SYNCs, none
  before the first), each SDO reply after a request of its node that it answers.

The master is `run_rig` in this process for all formats at once (the same `LoggedBus`, fed
to every writer), and, at the same time on a bus and emulator of its own, `hil run --lockstep
--can-log` (its own process) for the .blf that used to crash python-can's writer; the
emulator is `sim-target --can-log ... --can-log ...` as its own process.

Independent readers: cantools.logreader (candump .log, PCAN .trc), the csv module (.csv),
asammdf (.mf4), and for .blf and .asc, which no installable tool reads (PyPI's readers of
them are python-can's or wrap it), `blf_reader` and `asc_reader`: readers written from
Vector's layouts that share no code with python-can's. Where can-utils is installed, its
asc2log (then cantools) reads the .asc logs too, as a cross-check.
"""

from __future__ import annotations

import base64
import csv
import io
import re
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
from tests.integration.asc_reader import AscError, read_asc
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


def _spawn_sim_target(config: Path, logs: list[Path]) -> subprocess.Popen:
    args = [a for p in logs for a in ("--can-log", str(p))]
    return subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(config), *args],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait_ready(proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + 30
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "ready" in line:
            return
        if not line and proc.poll() is not None:
            raise AssertionError(f"sim-target exited {proc.returncode}")
    proc.kill()
    raise AssertionError("sim-target: no ready line within 30 s")


def _stopped(proc: subprocess.Popen) -> str:
    """The output of a sim-target sent SIGTERM once (a second one would kill it mid-exit)."""
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """One lockstep run: {"master.blf": path, "sim.blf": path, ...}, and beside it, at the same
    time on a bus of its own with a sim-target of its own, `hil run --can-log`: "cli-master.blf"."""
    tmp = tmp_path_factory.mktemp("can-logs")
    sim_cfg, rig_cfg = _configs(tmp, free_udp_port())
    (tmp / "cli").mkdir()
    cli_sim_cfg, cli_rig_cfg = _configs(tmp / "cli", free_udp_port())
    out: dict[str, Path] = {}
    sim_logs = [tmp / f"sim{s}" for s in FORMATS]
    master_logs = [tmp / f"master{s}" for s in FORMATS]
    cli_log = tmp / "cli-master.blf"
    sims = [_spawn_sim_target(sim_cfg, sim_logs), _spawn_sim_target(cli_sim_cfg, [])]
    cli = None
    try:
        for sim in sims:
            _wait_ready(sim)
        # The master as `hil run --can-log` (its own process), .blf.
        argv = ["run", "--config", str(cli_rig_cfg), "--lockstep", "--can-log", str(cli_log)]
        cli = subprocess.Popen(
            [sys.executable, "-m", "hil", *argv],
            cwd=REPO,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        # The master in this process, logging every format at once (same LoggedBus as --can-log).
        buses: list[LoggedBus] = []

        def wrap(bus: can.BusABC) -> can.BusABC:
            logged = LoggedBus(bus, open_loggers(master_logs))
            buses.append(logged)
            return logged

        outcome = run_rig(rigconfig.load(rig_cfg), log=lambda _: None, install_signals=False, wrap_bus=wrap)
        assert outcome.result.exit_code == 0, outcome.result
        assert buses[0].stats.write_errors == 0 and buses[0].stats.late_frames == 0
        cli_out, _ = cli.communicate(timeout=120)
        assert cli.returncode == 0, cli_out
        out["cli-master.blf"] = cli_log
    finally:
        if cli is not None and cli.poll() is None:
            cli.kill()
            cli.wait()
        for sim in sims:  # both at once: they stop at the same time
            if sim.poll() is None:
                sim.send_signal(signal.SIGTERM)
        sim_out = [_stopped(sim) for sim in sims]
    assert all("stopped" in o for o in sim_out)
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
        return read_asc(path)  # written from Vector's ASC layout, no code of python-can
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


def _same_frames(ours: list[Frame], other: list[Frame], name: str) -> None:
    assert [(f[1], f[2]) for f in other] == [(f[1], f[2]) for f in ours], f"{name}: readers disagree"
    # The same instants, to the format's resolution (1 us for candump, asc and trc).
    base_ours, base_other = ours[0][0], other[0][0]
    worst = max(abs((a[0] - base_ours) - (b[0] - base_other)) for a, b in zip(ours, other, strict=True))
    assert worst < 2e-6, f"{name}: relative timestamps differ by {worst:.6f} s between readers"


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".trc", ".csv", ".mf4"])
@pytest.mark.parametrize("side", ["master", "sim"])
def test_log_reads_back_in_two_tools_one_channel_monotone_causal(logs, side, suffix):
    path = logs[f"{side}{suffix}"]
    ours = read_python_can(path)
    figures = check(ours, f"{path.name} (python-can)")
    other = read_other_tool(path)
    assert other is not None, f"{path.name}: no second reader for {suffix}"
    check(other, f"{path.name} (other tool)")
    _same_frames(ours, other, path.name)
    assert figures["frames"] == len(other)


@pytest.mark.skipif(shutil.which("asc2log") is None, reason="can-utils' asc2log is not installed")
@pytest.mark.parametrize("side", ["master", "sim"])
def test_asc_log_reads_back_in_can_utils_too(logs, side):
    """A third reader of the .asc logs where the system has one: asc2log, then cantools."""
    path = logs[f"{side}.asc"]
    text = subprocess.run(["asc2log", "-I", str(path)], capture_output=True, text=True, check=True).stdout
    other = _cantools_frames(text)
    check(other, f"{path.name} (asc2log)")
    _same_frames(read_python_can(path), other, path.name)
    _same_frames(read_asc(path), other, path.name)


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


CANOE_ASC = """date Wed Dec 23 11:05:43.310 pm 2026
base hex  timestamps relative
no internal events logged
// version 13.0.0
Begin Triggerblock Wed Dec 23 11:05:43.310 pm 2026
   0.000000 Start of measurement
   0.001000 1  80              Rx   d 0  Length = 0 BitCount = 0 ID = 128
   0.000250 1  181             Rx   d 8 00 01 02 03 04 05 06 A7  Length = 228000 BitCount = 118 ID = 385
   0.000100 2  1ABCDEFx        Tx   d 1 FF
   0.000100 1  123             Rx   r
End TriggerBlock
"""


def test_asc_reader_reads_the_format_as_canoe_writes_it(tmp_path: Path) -> None:
    path = tmp_path / "canoe.asc"
    path.write_text(CANOE_ASC)
    frames = read_asc(path)
    assert [f[1:] for f in frames] == [
        (0x80, b"", 0),
        (0x181, bytes([0, 1, 2, 3, 4, 5, 6, 0xA7]), 0),
        (0x1ABCDEF, b"\xff", 1),
        (0x123, b"", 0),
    ]
    assert [round(f[0], 6) for f in frames] == [0.001, 0.00125, 0.00135, 0.00145]  # relative: summed
    dec = CANOE_ASC.replace("base hex", "base dec").replace("00 01 02 03 04 05 06 A7", "0 1 2 3 4 5 6 167")
    for hex_, dec_ in [("FF", "255"), ("1ABCDEFx", "28036591x"), (" 181 ", " 385 "), (" 80 ", " 128 ")]:
        dec = dec.replace(hex_, dec_)
    path.write_text(dec.replace(" 123 ", " 291 "))
    assert [f[1:] for f in read_asc(path)] == [f[1:] for f in frames]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("d 1 FF", "d 2 FF"), "DLC 2 but 1 data bytes"),
        (("d 1 FF", "d 1 FG"), "are not bytes in base 16"),
        (("1  123 ", "1  ErrorFrame ;"), "not an event of a classic CAN log"),
        (("1  123 ", "1  923 "), "out of range for a 11-bit id"),
        (("1  123 ", "0  123 "), "channels count from 1"),
        (("End TriggerBlock\n", ""), "the file is cut off"),
        (("End TriggerBlock\n", "End TriggerBlock\n   0.1 1  80 Rx d 0\n"), "a line after"),
        (("base hex  timestamps", "base oct  timestamps"), "expected 'base hex|dec"),
        (("Begin Triggerblock Wed", "Begin Triggerblock Wod"), "not a date"),
    ],
)
def test_asc_reader_refuses_what_is_not_a_classic_can_log(tmp_path: Path, edit, message) -> None:
    path = tmp_path / "bad.asc"
    assert edit[0] in CANOE_ASC
    path.write_text(CANOE_ASC.replace(*edit, 1))
    with pytest.raises(AscError, match=re.escape(message)):
        read_asc(path)
