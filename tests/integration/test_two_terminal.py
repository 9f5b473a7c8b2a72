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
