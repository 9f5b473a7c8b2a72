"""Issue 20, items 3 and 4: `hil drives zero` finds the zero and direction of drives whose
encoders are mounted off zero and reversed (emulator.encoder_offset_counts / _direction), the
copy of the config it writes runs the paper's trajectory; `hil drives jog` moves slowly at a
low torque limit and stops when its dead-man lets go (stdin closed, the key released, the
client's heartbeat gone)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil.data import runlog
from hil.rig import motion, rigconfig
from hil.rig import runner as rig
from hil.robot import model
from sim_target.emulator import DeltaEmulator

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
OFFSETS = [1000, -20000, 54321]
DIRECTIONS = [1, -1, 1]


def config_text(channel: str, target: str = "embedded", drives: str = "") -> str:
    return (
        f'[rig]\nname = "commission-motion"\ntarget = "{target}"\n[loop]\nmode = "lockstep"\n'
        f'[can]\ninterface = "virtual"\nchannel = "{channel}"\n[telemetry]\nenabled = false\n'
        f"[drives]\ncensus_s = 0.0\n{drives}\n"
        "[emulator]\ninitial_q_rad = [0.0, 0.0, 0.0]\n"
        f"encoder_offset_counts = {OFFSETS}\nencoder_direction = {DIRECTIONS}\n"
    )


def test_zero_then_the_paper_trajectory(tmp_path: Path, vchannel: str) -> None:
    src = tmp_path / "rig.toml"
    src.write_text(config_text(vchannel))
    before = src.read_text()
    out = tmp_path / "rig.zeroed.toml"
    r = subprocess.run(
        [sys.executable, "-m", "hil", "drives", "zero", "--config", str(src), "--out", str(out), "--yes"],
        cwd=REPO, env=ENV, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "node 2: -20000 increments at the pose" in r.stdout and "direction -1, offset -20000" in r.stdout
    assert "zero: 3. verified" in r.stdout
    assert src.read_text() == before  # the config given is untouched
    cfg = rigconfig.load(out)
    assert list(cfg.drives.position_offset_counts) == OFFSETS and list(cfg.drives.direction) == DIRECTIONS
    # without the zero the master's q is not the robot's (joint 2 even mirrored); with it, it is,
    # and the paper's trajectory runs as on a rig built at zero
    for c, rid in ((rigconfig.load(src), "unzeroed"), (cfg, "zeroed")):
        emus: list = []
        res = rig.run_rig(c, out_dir=tmp_path, run_id=rid, log=lambda m: None, install_signals=False,
                          on_target=emus.append)  # fmt: skip
        rows, _ = runlog.read_run(res.record_path)
        q_master = np.asarray(rows["q"][-1])
        gap = np.abs(q_master - emus[0].q_true).max()
        if rid == "unzeroed":
            assert gap > 0.1, gap
        else:
            assert gap < 1e-3, gap
            ok = res
    assert ok.result.exit_code == 0, ok.result.end_reason
    assert ok.summary["rmse_x_mm"] < 1.5, ok.summary


def test_zero_refuses_a_config_it_would_overwrite(tmp_path: Path, vchannel: str) -> None:
    src = tmp_path / "rig.toml"
    src.write_text(config_text(vchannel))
    r = subprocess.run(
        [sys.executable, "-m", "hil", "drives", "zero", "--config", str(src), "--out", str(src), "--yes"],
        cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and "written to a copy" in r.stderr and "Traceback" not in r.stderr


@pytest.fixture
def session_parts(vchannel: str):
    drives = f"position_offset_counts = {OFFSETS}\ndirection = {DIRECTIONS}"
    import tomllib

    cfg = rigconfig.build(tomllib.loads(config_text(vchannel, "drives", drives)))
    ebus = can.Bus(interface="virtual", channel=vchannel)
    bus = can.Bus(interface="virtual", channel=vchannel)
    emu = DeltaEmulator(ebus, cfg.emulator)
    emu.start()
    try:
        yield cfg, bus, emu
    finally:
        emu.stop()
        ebus.shutdown()
        bus.shutdown()


def test_jog_reaches_a_pose_slowly_at_the_torque_limit(session_parts) -> None:
    cfg, bus, emu = session_parts
    target_x = np.array([0.02, -0.01, -0.38])
    target = model.ik(cfg.robot, target_x)
    opts = motion.MotionOptions(torque_limit_nm=5.0, speed_rad_s=0.2)
    t0 = time.monotonic()
    with motion.MotionSession(bus, cfg, opts, motion.Always(), log=lambda m: None) as s:
        r = motion.jog(s, target)
        assert all(d._max_pm == 500 for d in emu.drives)  # 5 N m of 10 N m rated: the drive's own limit
    took = time.monotonic() - t0
    assert r.reached, r
    assert np.abs(emu.q_true - target).max() < 0.01
    assert took >= np.abs(target - r.q_start).max() / opts.speed_rad_s  # not faster than the jog speed
    assert all(d.state.value == "Switch on disabled" for d in emu.drives)  # disabled at the end


def test_jog_refuses_a_target_outside_the_joint_limits(session_parts) -> None:
    cfg, bus, emu = session_parts
    with (
        motion.MotionSession(bus, cfg, motion.MotionOptions(), motion.Always(), log=lambda m: None) as s,
        pytest.raises(motion.MotionError, match=r"outside safety\.joint_min_rad"),
    ):
        motion.jog(s, np.array([0.0, 0.0, 2.0]))
    assert all(d.stats.transitions.get(4, 0) == 0 for d in emu.drives)  # never enabled


def test_deadman_released_stops_the_jog(session_parts) -> None:
    cfg, bus, emu = session_parts
    dm = motion.DeadMan(timeout_s=0.2, why_dead="key released")
    stop_feeding = threading.Event()

    def key_held() -> None:  # a held key: auto-repeat every 30 ms, released after 0.8 s of motion
        while not stop_feeding.is_set():
            dm.feed()
            time.sleep(0.03)

    target = np.array([0.4, 0.4, 0.4])
    with motion.MotionSession(bus, cfg, motion.MotionOptions(speed_rad_s=0.2), dm, log=lambda m: None) as s:
        threading.Thread(target=key_held, daemon=True).start()
        threading.Timer(0.8, stop_feeding.set).start()
        r = motion.jog(s, target)
    stop_feeding.set()
    assert r.stopped_by is not None and "key released" in r.stopped_by
    assert not r.reached and 0.02 < r.q_end.max() < 0.3, r  # moved, then stopped well short
    assert all(d.state.value == "Switch on disabled" for d in emu.drives)


def test_client_heartbeat_deadman(session_parts) -> None:
    cfg, bus, _ = session_parts
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    dm = motion.udp_deadman(port, timeout_s=0.2)
    beating = threading.Event()
    beating.set()

    def client() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
            while beating.is_set():
                c.sendto(b"hb", ("127.0.0.1", port))
                time.sleep(0.05)

    threading.Thread(target=client, daemon=True).start()
    threading.Timer(0.8, beating.clear).start()
    with motion.MotionSession(bus, cfg, motion.MotionOptions(speed_rad_s=0.2), dm, log=lambda m: None) as s:
        r = motion.jog(s, np.array([0.4, 0.4, 0.4]))
    dm.close("test over")
    assert r.stopped_by is not None and "client heartbeat stopped" in r.stopped_by, r
    assert 0.02 < r.q_end.max() < 0.3


def test_jog_cli_stops_when_stdin_closes(tmp_path: Path, vchannel: str) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        config_text(vchannel, drives=f"position_offset_counts = {OFFSETS}\ndirection = {DIRECTIONS}")
    )
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "drives", "jog", "--config", str(cfg), "--to", "0.4,0.4,0.4",
         "--speed", "0.2"],
        cwd=REPO, env=ENV, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert p.stdin is not None and p.stdout is not None
    end = time.monotonic() + 60
    line = ""
    while "jog: from" not in line and time.monotonic() < end:  # fed from the start: the key is held
        p.stdin.write("x")
        p.stdin.flush()
        line = p.stdout.readline() if _readable(p.stdout) else line
    for _ in range(20):  # held 0.6 s into the move...
        p.stdin.write("x")
        p.stdin.flush()
        time.sleep(0.03)
    p.stdin.close()  # ...then stdin closes
    p.stdin = None
    out, err = p.communicate(timeout=60)
    out = line + out
    assert p.returncode == 1, out + err
    assert "stopped (dead-man: stdin closed)" in out and "drives disabled" in out, out + err


def _readable(stream) -> bool:
    import select

    return bool(select.select([stream], [], [], 0.03)[0])
