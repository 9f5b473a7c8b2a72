"""One bus per rig (issue 12, item 2): two `hil demo` started at the same moment on this host
(realtime, udp_multicast on the one interface-local group, each with its own sim-target) both
complete, and neither hears the other.

Before each demo had a bus of its own, both met on python-can's port 43113: a run counted 45
echoes and 39 unknown ids, and the second demo's NMT reached the first one's drives. Here each
run's own account must show no frame of the other: the sim-target's counters (echoes,
unknown ids, printed only when not 0: the other rig's frames show there, as the issue's 45
and 39 did) and the master's (unexpected ids, duplicate TPDOs).

The first test runs them in lockstep and without the dashboard: what it tests is the buses,
not the scheduling of two vCPUs (in lockstep a frame of the other rig would show at once: its
SYNCs would move this rig's robot). Their Zenoh ports are free ports of each demo too.

The second runs two default demos, realtime with their dashboards. Two masters at SCHED_FIFO
80 and two emulators at 70 do not fit on this host's two CPUs: one demo stopped within a few
hundred cycles with both polling their buses (issue 12), and in 2 of 4 pairs with neither
polling (a tracking error; a drive fault on a SYNC lost for 50 ms). So a host has one seat per
two CPUs for a rig with its emulator as its own process (hil.rig.spin_seats); a demo that
finds it taken steps its emulator in its own process (--embedded), and takes a free telemetry
port. A seated rig polls only on a host with a CPU to spare (4 or more): beside an --embedded
demo a polling one had 34 % of its samples a cycle late once here; without polling such pairs
completed 4 of 4.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import threading
from pathlib import Path

from hil.data import runlog
from hil.procs import PARENT_ENV

REPO = Path(__file__).resolve().parents[2]


def _rows(record: Path):
    rows, _ = runlog.read_run(record)
    return rows


def _two_demos_at_once(tmp_path: Path, *options: str) -> dict[str, tuple[int, str]]:
    """Demos "a" and "b" (`hil demo OPTIONS --cycles 1 --out tmp_path/NAME`) released at one
    instant; their exit codes and outputs."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop(PARENT_ENV, None)
    go = threading.Barrier(2)
    results: dict[str, tuple[int, str]] = {}

    def demo(name: str) -> None:
        go.wait()
        p = subprocess.run(
            [sys.executable, "-m", "hil", "demo", *options, "--cycles", "1", "--out", str(tmp_path / name)],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=240,
        )
        results[name] = (p.returncode, p.stdout + p.stderr)

    threads = [threading.Thread(target=demo, args=(n,)) for n in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    return results


def test_two_demos_at_once_both_complete_without_cross_talk(tmp_path: Path) -> None:
    results = _two_demos_at_once(tmp_path, "--lockstep", "--no-dashboard")
    ports = set()
    for name in ("a", "b"):
        code, out = results[name]
        assert code == 0, f"demo {name} exited {code}:\n{out[-3000:]}"
        port_line = next(line for line in out.splitlines() if line.startswith("emulator: sim-target process"))
        ports.add(port_line.rsplit("port ", 1)[1])
        stopped = next(line for line in out.splitlines() if line.startswith("sim-target: stopped: "))
        emu = ast.literal_eval(stopped.split(": ", 2)[2])
        assert emu.get("echoes", 0) == 0 and emu.get("unknown_id", 0) == 0, stopped
        assert emu["syncs"] > 1000, stopped
        (record,) = (tmp_path / name).glob("*.parquet")
        _, meta = runlog.read_run(record)
        c = meta["summary"]["counters"]
        assert c["unexpected"] == 0, (name, c["last_unexpected_id"])
        # Another rig's drives on this bus would send a second TPDO1 in every cycle; a few
        # come from timing alone (a stalled cycle: two answers queued in the next one).
        assert max(c["duplicate"]) <= 0.01 * c["cycles"], c
        # The summary (issue 12, item 7): the drive identity once, each count against its total.
        assert out.count("vendor 0x") == 1, out
        assert "drives: nodes 1, 2, 3, 3 x vendor 0x" in out, out
        rows = _rows(record)
        missed = int(rows["missed"].sum())
        assert f"missed deadlines: {missed} of {len(rows)} cycles (" in out, out
        n = c["cycles"]
        missing = sum(c["missing"])
        assert f"missing TPDOs: {missing} of {3 * n} expected samples (3 drives x {n} cycles, " in out, out
        assert f"({sum(c['late'])} arrived in the next cycle)" in out, out
    assert len(ports) == 2, ports  # two buses


def test_two_default_realtime_demos_at_once_both_complete(tmp_path: Path) -> None:
    results = _two_demos_at_once(tmp_path)
    outs = {name: results[name][1] for name in ("a", "b")}
    for name in ("a", "b"):
        code, out = results[name]
        assert code == 0, f"demo {name} exited {code}:\n{out[-3000:]}"
        assert "end: completed (exit code 0)" in out, out
        assert "dashboard recording: " in out and "telemetry off" not in out, out
        assert len(list((tmp_path / name).glob("*.rrd"))) == 1, out
    # one took the host's polling seat and ran its emulator as its own process; the other,
    # started at the same moment, found it taken and said so
    seated = [n for n, out in outs.items() if "emulator: sim-target process" in out]
    stepped = [n for n, out in outs.items() if "another realtime rig runs on this host" in out]
    assert len(seated) == 1 and len(stepped) == 1 and seated != stepped, outs
