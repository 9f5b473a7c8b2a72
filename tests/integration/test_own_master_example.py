"""examples/own_master.py (python-can + canopen only) against `sim-target` in its own process
over udp_multicast: what the script prints, checked against what a listener of ours saw on the
bus and what sim-target counted, so the script cannot pass by printing."""

from __future__ import annotations

import ast
import importlib.util
import json
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from drivers import objects as obj
from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus
from hil.ports import free_udp_port
from tests.integration.bus_recorder import BusRecorder

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "own_master.py"
NODES = (1, 2, 3)
CYCLES = 300
PERIOD_MS = 10.0
SW_STATE_MASK = 0x6F  # CiA 402 statusword bits of the state
SW_OPERATION_ENABLED = 0x27
SW_SWITCH_ON_DISABLED_MASK, SW_SWITCH_ON_DISABLED = 0x4F, 0x40
CW_ENABLE_OPERATION = 0x0F


def _config(tmp_path: Path, port: int) -> Path:
    path = tmp_path / "sim-target.toml"
    path.write_text(
        f"""
[can]
interface = "udp_multicast"
channel = "{LOCAL_MULTICAST_GROUP}"
extra = {{ port = {port} }}

[emulator]
node_ids = [{", ".join(map(str, NODES))}]
# Lockstep: the plant advances one 0x1006 period per SYNC, so a stall of this process or
# the script on a loaded machine (2 vCPUs shared by many tests) does not drop the arms under
# gravity; SYNC loss is then a wall-clock timeout of lockstep_sync_timeout_s.
timing = "lockstep"
period_s = {PERIOD_MS / 1e3}

[emulator.drive]
heartbeat_ms = 100
sync_timeout_cycles = 10
rpdo_timeout_cycles = 10
lockstep_sync_timeout_s = 1.0
"""
    )
    return path


def bus_listener(port: int) -> BusRecorder:
    """Every frame on the group, through a bus of ours (1 MiB receive buffer)."""
    return BusRecorder(open_bus(BusConfig(interface="udp_multicast", extra={"port": port})))


def _start_sim_target(config: Path) -> tuple[subprocess.Popen[str], queue.Queue[str]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(config)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + 30.0
    seen = []
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.2)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        if "ready" in line:
            return proc, lines
    proc.kill()
    raise AssertionError(f"sim-target did not report ready: {''.join(seen)}")


def _stop_sim_target(proc: subprocess.Popen[str], lines: queue.Queue[str]) -> dict[str, float]:
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=15) == 0
    time.sleep(0.1)  # the pump thread drains the pipe
    out = []
    while not lines.empty():
        out.append(lines.get())
    stopped = [ln for ln in out if ln.startswith("sim-target: stopped: ")]
    assert stopped, "".join(out)
    return ast.literal_eval(stopped[-1].removeprefix("sim-target: stopped: "))


def test_the_own_master_example_drives_sim_target(tmp_path: Path) -> None:
    port = free_udp_port()
    proc, lines = _start_sim_target(_config(tmp_path, port))
    listener = bus_listener(port)
    try:
        t0 = time.monotonic()
        run = subprocess.run(
            [
                sys.executable,
                str(EXAMPLE),
                "--port",
                str(port),
                "--cycles",
                str(CYCLES),
                "--period-ms",
                str(PERIOD_MS),
            ],
            cwd=tmp_path,  # runs from anywhere: finds the EDS next to itself
            capture_output=True,
            text=True,
            timeout=60,
        )
        elapsed = time.monotonic() - t0
        time.sleep(0.1)  # the last frames reach the listener
    finally:
        listener.close()
        counters = _stop_sim_target(proc, lines) if proc.poll() is None else None
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert counters is not None
    summary = json.loads(run.stdout.strip().splitlines()[-1])

    # What the script says it did.
    assert summary["nodes"] == list(NODES) and summary["cycles"] == CYCLES
    for n in NODES:
        key = str(n)
        assert f"node {n}: OPERATION ENABLED" in run.stdout
        assert "Delta HIL direct drive" in run.stdout and "vendor 0x00D17A00" in run.stdout
        assert summary["final"][key]["state"] == "OPERATION ENABLED"  # after the cyclic phase
        assert summary["end_state"][key] == "SWITCH ON DISABLED"
        assert summary["tpdo1_received"][key] == CYCLES  # 1 MiB receive buffer: none dropped
        assert abs(summary["final_error_mrad"][key]) < 30.0  # the PID hold holds
        assert abs(summary["final"][key]["vel_counts_s"]) < 2**20 * 0.05  # < 0.3 rad/s
    assert "receive buffer:" in run.stdout and "-> 1048576 bytes" in run.stdout

    # What the bus saw (our listener, not the script).
    frames = listener.messages
    syncs = [m for m in frames if m.arbitration_id == obj.SYNC_COB_ID]
    assert len(syncs) >= CYCLES  # the hand-sent cycles plus the periodic SYNC of the walks
    assert len(syncs) == counters["syncs"]  # sim-target counted the same SYNCs
    for n in NODES:
        tpdo1 = [m for m in frames if m.arbitration_id == obj.TPDO1_BASE + n]
        # A synchronous TPDO (type 1) answers every SYNC while operational, and the script
        # sends SYNC only between NMT start and its return to pre-operational.
        assert len(tpdo1) == len(syncs), (n, len(tpdo1), len(syncs))
        # The script's final reading is one of the TPDO1s the listener saw (the disable walk
        # that follows it sends more).
        final = summary["final"][str(n)]
        assert (final["pos_counts"], final["vel_counts_s"]) in {struct.unpack("<ii", m.data) for m in tpdo1}
        rpdo1 = [struct.unpack("<hH", m.data) for m in frames if m.arbitration_id == obj.RPDO1_BASE + n]
        torques = [t for t, cw in rpdo1 if cw == CW_ENABLE_OPERATION]
        assert len(torques) >= CYCLES and any(t != 0 for t in torques)  # torque was commanded
        sw = [struct.unpack_from("<H", m.data)[0] for m in frames if m.arbitration_id == obj.TPDO2_BASE + n]
        assert any(s & SW_STATE_MASK == SW_OPERATION_ENABLED for s in sw)
        assert sw[-1] & SW_SWITCH_ON_DISABLED_MASK == SW_SWITCH_ON_DISABLED
        emcy = [m for m in frames if m.arbitration_id == obj.EMCY_BASE + n and any(m.data)]
        assert emcy == []  # no fault: no SYNC loss, no RPDO timeout, no position limit
    assert counters.get("handler_errors", 0) == 0
    assert elapsed < 30.0


def _example_module():
    spec = importlib.util.spec_from_file_location("own_master", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_says_so_when_no_drive_answers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    example = _example_module()  # in this process: no interpreter start per case
    port = free_udp_port()  # nothing listens there
    assert example.main(["--port", str(port), "--nodes", "1", "--boot-timeout-s", "0.3"]) == 1
    err = capsys.readouterr().err
    assert "no heartbeat from node 1 within 0.3 s" in err and "Traceback" not in err
    for args, complaint in (
        (["--eds", str(tmp_path / "none.eds")], "no such file"),
        (["--nodes", "1,x"], "not a comma-separated list"),
        (["--nodes", "0"], "1-127"),
        (["--cycles", "0"], "at least 1"),
    ):
        with pytest.raises(SystemExit) as exc:
            example.main(["--port", str(port), *args])
        assert exc.value.code == 2
        assert complaint in capsys.readouterr().err, args
