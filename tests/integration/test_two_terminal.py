"""The two-terminal workflow (issue 12, item 3): `sim-target --config F` in one process, then
`hil run --config F` in another, F being the shipped configs/two-terminal.toml (a whole rig
config: sim-target ignores the sections it does not use), realtime, udp_multicast.

The file is the shipped one with three lines changed for the test: a free port (the shipped
file derives one from the user id and the rig name: two test runs at once would share it),
one cycle of the trajectory, telemetry off. The run must complete, the sim-target must have
taken SCHED_FIFO 70 for itself (80 - 10) and say which port it serves, and the census of the
master must have accepted its drives' heartbeats (expected with target = "drives").
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hil.data import runlog
from hil.ports import free_udp_port
from hil.procs import PARENT_ENV

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "configs" / "two-terminal.toml"


def two_terminal_config(tmp_path: Path, port: int) -> Path:
    text = SHIPPED.read_text()
    new, n_port = re.subn(r"(?m)^# port = \d+.*$", f"port = {port}", text)
    new, n_cycles = re.subn(r"(?m)^cycles = \d+", "cycles = 1", new)
    new, n_tel = re.subn(r"(?m)^\[telemetry\]\n", "[telemetry]\nenabled = false\n", new)
    assert (n_port, n_cycles, n_tel) == (1, 1, 1), "configs/two-terminal.toml changed: update this test"
    path = tmp_path / "two-terminal.toml"
    path.write_text(new)
    return path


def test_sim_target_then_hil_run_from_one_file(tmp_path: Path) -> None:
    port = free_udp_port()
    cfg = two_terminal_config(tmp_path, port)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop(PARENT_ENV, None)
    target = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(cfg)],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        assert target.stdout is not None
        lines = []
        while not lines or "ready" not in lines[-1]:
            line = target.stdout.readline()
            assert line, f"sim-target exited {target.wait(5)}: {''.join(lines)}"
            lines.append(line)
        ready = lines[-1]
        assert f"port {port}" in ready and "realtime" in ready, ready
        if not any("realtime:" in x for x in lines):  # not refused: it runs at 80 - 10
            assert os.sched_getscheduler(target.pid) == os.SCHED_FIFO
            assert os.sched_getparam(target.pid).sched_priority == 70
        argv = ["run", "--config", str(cfg), "--out", str(tmp_path), "--run-id", "two-terminal"]
        run = subprocess.run(
            [sys.executable, "-m", "hil", *argv],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=180,
        )
        out = run.stdout + run.stderr
        assert run.returncode == 0, out[-3000:]
        assert "end: completed" in out, out[-3000:]
        assert "sim-target process" not in out  # nothing spawned: target = "drives"
        _, meta = runlog.read_run(tmp_path / "two-terminal.parquet")
        c = meta["summary"]["counters"]
        assert c["unexpected"] == 0, c
        assert meta["config"]["can"]["port"] == port
    finally:
        target.send_signal(signal.SIGTERM)
        try:
            rest, _ = target.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            target.kill()
            rest, _ = target.communicate()
    assert target.returncode == 0, rest
    assert "sim-target: stopped" in rest


def test_hil_run_without_its_sim_target_says_what_to_start(tmp_path: Path) -> None:
    cfg = two_terminal_config(tmp_path, free_udp_port())
    env = dict(os.environ)
    env.pop(PARENT_ENV, None)
    run = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--config", str(cfg), "--out", str(tmp_path)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 3, run.stdout + run.stderr
    assert f"are the drives (or `sim-target --config {cfg}`) running on it?" in run.stderr, run.stderr


def test_a_second_master_on_the_bus_of_external_drives_is_refused(tmp_path: Path) -> None:
    """target = "drives": the drives' own heartbeats are expected, another master's SYNC and
    heartbeat are not; the run refuses before it sends anything."""
    import threading
    import time

    import can

    from drivers.bus import BusConfig, open_bus
    from hil.rig import rigconfig
    from hil.rig import runner as rig
    from sim_target.emulator import DeltaEmulator
    from sim_target.options import EmulatorOptions

    port = free_udp_port()
    drives_bus = open_bus(BusConfig(interface="udp_multicast", port=port))
    master_bus = open_bus(BusConfig(interface="udp_multicast", port=port))
    emu = DeltaEmulator(drives_bus, EmulatorOptions(timing="realtime"))
    emu.start()
    stop = threading.Event()

    def other_master() -> None:
        k = 0
        while not stop.is_set():
            master_bus.send(
                can.Message(arbitration_id=0x080, data=bytes((k % 240 + 1,)), is_extended_id=False)
            )
            if k % 10 == 0:
                master_bus.send(can.Message(arbitration_id=0x770, data=b"\x05", is_extended_id=False))
            k += 1
            time.sleep(0.01)

    t = threading.Thread(target=other_master, daemon=True)
    t.start()
    cfg = rigconfig.default(
        rig={"name": "second-master", "target": "drives"},
        loop={"mode": "lockstep"},
        can={"interface": "udp_multicast", "port": port},
        telemetry={"enabled": False},
    )
    try:
        with pytest.raises(rig.RigError) as err:
            rig.run_rig(cfg, out_dir=tmp_path, log=lambda _: None, install_signals=False)
    finally:
        stop.set()
        t.join(5)
        emu.stop()
        drives_bus.shutdown()
        master_bus.shutdown()
    msg = str(err.value)
    assert msg.startswith("a SYNC producer is on the bus (0x080, "), msg
    assert "another master is on the bus: heartbeat 0x770" in msg, msg
    assert "before this master sent anything: another master or a second device shares this bus " in msg
    assert f"(udp_multicast port {port})" in msg, msg
    assert "node 1" not in msg  # the drives' own heartbeats are expected


def test_port_0_needs_a_rig_that_starts_its_emulator() -> None:
    from hil.config import ConfigError
    from hil.rig import rigconfig

    with pytest.raises(ConfigError, match=r"can\.port = 0 .* needs a rig that starts its own emulator"):
        rigconfig.default(rig={"target": "drives"}, can={"interface": "udp_multicast", "port": 0})
    cfg = rigconfig.default(rig={"target": "sim-target"}, can={"interface": "udp_multicast", "port": 0})
    assert cfg.can.port == 0  # picked when the run starts (hil.rig.runner.with_bus_port)
