"""Process lifetimes (issue 12, item 1): no child outlives its master, no temporary file
outlives the run, and a master that finds someone else's drives on its bus refuses to start.

- `hil demo` (realtime, udp_multicast, sim-target, telemetry relay, dashboard) is SIGKILLed
  in the middle of tracking: within a few seconds every process it started is gone (checked
  by pid) and /tmp and /dev/shm hold no new hil file (the sim-target's config went in on its
  stdin, the relay removed its ring).
- hil.procs on its own: a child whose parent is SIGKILLed gets SIGTERM (its handler runs); a
  child whose parent is not the one named in HIL_PARENT_PID (it died before the child's
  prctl) stops at once.
- an orphaned sim-target left on a port makes the next run on that port refuse with a
  message naming what it heard, not "is node 1 powered?".
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from drivers.bus import LOCAL_MULTICAST_GROUP
from hil.data import runlog
from hil.data.record import RUN_STATE_TRACK
from hil.ports import free_udp_port
from hil.procs import PARENT_ENV

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
ENV.pop(PARENT_ENV, None)


def _ppid_and_state(pid: int) -> tuple[int, str] | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return int(fields[1]), fields[0]


def descendants(pid: int) -> list[int]:
    """Every live process below `pid` (children, their children, ...)."""
    kids: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            got = _ppid_and_state(int(name))
            if got is not None:
                kids.setdefault(got[0], []).append(int(name))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def alive(pids: list[int]) -> list[int]:
    """Those of `pids` that still run (a zombie waiting for init's reaping has ended)."""
    out = []
    for pid in pids:
        got = _ppid_and_state(pid)
        if got is not None and got[1] != "Z":
            out.append(pid)
    return out


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "?"


def hil_temp_files() -> set[str]:
    out = set()
    for d in ("/tmp", "/dev/shm"):
        with _Suppress():
            out |= {f"{d}/{n}" for n in os.listdir(d) if n.startswith("hil")}
    return out


class _Suppress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> bool:
        return exc[0] is not None and issubclass(exc[0], OSError)  # type: ignore[arg-type]


def _kill_all(pids: list[int]) -> None:
    for pid in alive(pids):
        if "python" in cmdline(pid):
            with _Suppress():
                os.kill(pid, signal.SIGKILL)


def test_kill_9_of_hil_demo_leaves_no_child_and_no_temp_file(tmp_path: Path) -> None:
    before = hil_temp_files()
    out: list[str] = []
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "demo", "--cycles", "3", "--out", str(tmp_path)],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
    )
    reader = threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
    reader.start()
    children: list[int] = []
    try:
        tracked, deadline = 0, time.monotonic() + 90.0
        while time.monotonic() < deadline and proc.poll() is None and tracked < 300:
            for live in tmp_path.glob("*.live.npy"):
                try:
                    rows, _ = runlog.read_live(live)
                    tracked = int((rows["run_state"] == RUN_STATE_TRACK).sum())
                except runlog.RunLogError:
                    pass  # the sidecar is written just after the file
            time.sleep(0.05)
        children = descendants(proc.pid)
        assert proc.poll() is None and tracked >= 300, (
            f"the demo did not reach 300 tracked cycles (exit {proc.returncode}):\n" + "".join(out)[-3000:]
        )
        names = {pid: cmdline(pid) for pid in children}
        assert any("sim_target" in c for c in names.values()), names
        assert any("hil.telemetry.relay" in c for c in names.values()), names
        assert any("dashboard" in c for c in names.values()), names
        during = hil_temp_files() - before
        assert any(p.startswith("/dev/shm/hil-telemetry-") for p in during), during
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        t_kill = time.monotonic()
        while alive(children) and time.monotonic() < t_kill + 5.0:
            time.sleep(0.05)
        left = alive(children)
        assert not left, f"alive 5 s after the kill: {[(p, cmdline(p)) for p in left]}"
        gone_s = time.monotonic() - t_kill
        # the relay's ring is removed by the relay itself, on its way out
        extra = hil_temp_files() - before
        assert not extra, f"left behind: {sorted(extra)}\n" + "".join(out)[-3000:]
        short = sorted(" ".join(c.split()[1:3]) for c in names.values())
        print(f"{len(children)} children ({short}) gone {gone_s:.2f} s after kill -9")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        _kill_all(children)
        reader.join(5)


CHILD = textwrap.dedent(
    """
    import signal, sys, time
    flag = sys.argv[1]
    def on_term(*_):
        open(flag, "w").write("SIGTERM")
        sys.exit(0)
    signal.signal(signal.SIGTERM, on_term)
    if len(sys.argv) > 2:
        from hil.procs import watch_parent
        watch_parent()
    print("up", flush=True)
    time.sleep(60)
    """
)

MIDDLE = textwrap.dedent(
    """
    import subprocess, sys, time
    from hil.procs import child_popen_kwargs
    p = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]], stdout=subprocess.PIPE,
                         text=True, **child_popen_kwargs())
    assert p.stdout.readline().strip() == "up"
    print(p.pid, flush=True)
    time.sleep(60)
    """
)


def test_parent_death_signal_reaches_a_child_as_sigterm(tmp_path: Path) -> None:
    """Only the preexec prctl acts here (the child does not call watch_parent)."""
    flag = tmp_path / "flag"
    middle = subprocess.Popen(
        [sys.executable, "-c", MIDDLE, CHILD, str(flag)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    child = 0
    try:
        assert middle.stdout is not None
        child = int(middle.stdout.readline())
        assert alive([child]) == [child]
        middle.send_signal(signal.SIGKILL)
        middle.wait(10)
        end = time.monotonic() + 5.0
        while alive([child]) and time.monotonic() < end:
            time.sleep(0.02)
        assert not alive([child])
        assert flag.read_text() == "SIGTERM"  # its handler ran: a clean stop, not a kill
    finally:
        if middle.poll() is None:
            middle.kill()
            middle.wait(10)
        _kill_all([child] if child else [])


def test_watchdog_stops_a_child_whose_parent_is_not_the_one_it_was_given(tmp_path: Path) -> None:
    """The race the signal cannot cover: the parent died before the child's prctl. Here the
    child's parent is a shell, not the pid in HIL_PARENT_PID (this test), as if re-parented."""
    flag = tmp_path / "flag"
    env = dict(ENV, **{PARENT_ENV: str(os.getpid())})
    t0 = time.monotonic()
    shell = subprocess.run(
        ["sh", "-c", f'"{sys.executable}" -c "$0" "$1" watch; echo "exit $?"', CHILD, str(flag)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    took = time.monotonic() - t0
    assert "up" not in shell.stdout, shell.stdout  # stopped inside watch_parent, before its work
    assert shell.stdout.strip().endswith("exit 0"), (shell.stdout, shell.stderr)
    assert flag.read_text() == "SIGTERM"
    assert took < 20, took


def test_an_orphaned_sim_target_on_the_port_makes_the_next_run_refuse(tmp_path: Path) -> None:
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    port = free_udp_port()
    conf = tmp_path / "orphan.toml"
    conf.write_text(
        f'[can]\ninterface = "udp_multicast"\nchannel = "{LOCAL_MULTICAST_GROUP}"\nport = {port}\n'
        '[emulator]\ntiming = "realtime"\n[realtime]\npriority = 0\n'
    )
    orphan = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(conf)],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
    )
    try:
        assert orphan.stdout is not None
        line = orphan.stdout.readline()
        assert "ready" in line and f"port {port}" in line, line
        cfg = rigconfig.default(
            rig={"name": "orphan-test", "target": "sim-target"},
            loop={"mode": "lockstep"},
            can={"interface": "udp_multicast", "port": port},
            telemetry={"enabled": False},
        )
        logs: list[str] = []
        with pytest.raises(rig.RigError) as err:
            rig.run_rig(cfg, out_dir=tmp_path, log=logs.append, install_signals=False)
        msg = str(err.value)
        assert "node 1 is already on the bus (heartbeat 0x701, state pre-operational" in msg, msg
        assert "before this rig started its emulator" in msg and f"udp_multicast port {port}" in msg, msg
        assert "powered" not in msg
        assert not any("sim-target process" in x for x in logs), logs  # refused before starting its own
    finally:
        orphan.send_signal(signal.SIGTERM)
        try:
            orphan.wait(10)
        except subprocess.TimeoutExpired:
            orphan.kill()
            orphan.wait()


def test_a_foreign_emulator_on_a_virtual_channel_is_refused_and_a_clean_run_is_not(
    tmp_path: Path, vchannel: str
) -> None:
    """The census on the in-process virtual bus (its short window): another emulator on the
    channel is refused before the rig starts its own; alone on it, the run completes."""
    import can

    from hil.rig import rigconfig
    from hil.rig import runner as rig
    from sim_target.emulator import DeltaEmulator
    from sim_target.options import EmulatorOptions

    def cfg_for(channel: str) -> rigconfig.RigConfig:
        return rigconfig.default(
            rig={"name": "virtual-census", "target": "embedded"},
            loop={"mode": "lockstep"},
            can={"interface": "virtual", "channel": channel},
            trajectory={"cycles": 1},
            telemetry={"enabled": False},
        )

    bus = can.Bus(interface="virtual", channel=vchannel)
    other = DeltaEmulator(bus, EmulatorOptions(timing="lockstep"))
    other.start()
    try:
        time.sleep(0.15)  # past its boot-ups: a heartbeat comes every 100 ms
        with pytest.raises(rig.RigError) as err:
            rig.run_rig(cfg_for(vchannel), out_dir=tmp_path, log=lambda _: None, install_signals=False)
        assert "is already on the bus (heartbeat 0x70" in str(err.value), err.value
        assert f"(virtual {vchannel})" in str(err.value), err.value
    finally:
        other.stop()
        bus.shutdown()
    out = rig.run_rig(cfg_for(vchannel + "-own"), out_dir=tmp_path, log=lambda _: None, install_signals=False)
    assert out.result.end_reason == "completed", out.result.end_reason


def test_watch_parent_without_or_with_a_bad_variable_watches_nothing(monkeypatch) -> None:
    from hil.procs import child_env, watch_parent

    monkeypatch.delenv(PARENT_ENV, raising=False)
    assert watch_parent() is None
    for bad in ("", "abc", "1", "0"):
        monkeypatch.setenv(PARENT_ENV, bad)
        assert watch_parent() is None
        assert PARENT_ENV not in os.environ  # removed: a grandchild does not inherit it
    assert child_env({})[PARENT_ENV] == str(os.getpid())
