"""A dead master is noticed by the drives themselves (issue 11, point 3).

`hil run` (realtime, udp_multicast, sim-target as its own process) is SIGKILLed in the middle
of tracking: no controlled stop, no last frame. The master's heartbeat (node 0x70, every
MASTER_HEARTBEAT_MS) stops with the process; each drive's 0x1016 consumer entry, written at
bring-up, must then time out: every drive sends EMCY 0x8130 (life guard or heartbeat error)
and leaves Operation enabled (0x6007 = 1, fault signal: statusword Fault) within the
consumer time plus two periods, counted from the master's last heartbeat on the bus.

The bus is recorded by this test's own python-can udp_multicast receiver (SO_RCVBUF raised:
the default holds ~166 frames), so the times are the kernel's receive stamps of one socket
for the heartbeat and the EMCY alike. The drives' SYNC and RPDO watchdogs are set to their
longest (1000 periods = 1 s) so that the heartbeat consumer, and nothing else, is what
reacts first. "Two periods" are two communication cycle periods (the loop's 1 ms): how late a
drive may see the expiry, given that it checks once a cycle.

The drives are a sim-target of the test's own, started first from the same file
(`target = "drives"`, the two-terminal workflow): a sim-target started by `hil run` itself
dies with it (hil.procs, tests/integration/test_lifetimes.py), as an emulator should, so it
could not show what real drives do when their master dies. The test stops it in a finally.

The other way a master ends early, Ctrl-C (SIGINT to its process group), is a controlled
stop: the sim-target the rig started leaves SIGINT to the master and is ended by it after.
"""

from __future__ import annotations

import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from drivers.bus import LOCAL_MULTICAST_GROUP
from drivers.cia402 import State, decode_state
from hil.data import runlog
from hil.data.record import RUN_STATE_TRACK
from hil.ports import free_udp_port
from tests.integration.bus_recorder import BusRecorder
from tests.integration.test_lifetimes import ENV, alive, descendants
from tests.integration.test_lifetimes import _kill_all as kill_all

REPO = Path(__file__).resolve().parents[2]
NODES = (1, 2, 3)
MASTER_NODE_ID = 0x70
MASTER_HEARTBEAT_MS = 50
CONSUMER_MS = 150  # 3 heartbeat periods
PERIOD_S = 0.001
EMCY_HEARTBEAT_ERROR = 0x8130
RCVBUF_BYTES = 4 << 20


def write_config(tmp_path: Path, port: int) -> Path:
    path = tmp_path / "kill.toml"
    path.write_text(
        f"""
[rig]
name = "master-kill-test"
target = "drives"              # the test's own sim-target, from this same file

[loop]
mode = "realtime"
period_s = {PERIOD_S}

[can]
interface = "udp_multicast"
channel = "{LOCAL_MULTICAST_GROUP}"

[can.extra]
port = {port}

[drives]
layout = "shared_torque"
first_run_check = false        # the drives are the test's sim-target (hil.rig.first_run)
master_node_id = {MASTER_NODE_ID}
master_heartbeat_ms = {MASTER_HEARTBEAT_MS}
master_consumer_ms = {CONSUMER_MS}
abort_connection = "fault"

[controller]
kind = "tvf_rise"

[trajectory]
accel_g = 2.5
cycles = 20

[emulator.drive]
sync_timeout_cycles = 1000
rpdo_timeout_cycles = 1000

[telemetry]
enabled = false
"""
    )
    return path


class Recorder:
    """Every frame on the bus with its kernel receive stamp, from a thread of the test."""

    def __init__(self, port: int) -> None:
        # A plain python-can bus, as an integrator's tool would open it (it sends nothing, so
        # it hears no frame of its own); the timestamps are the kernel's (SO_TIMESTAMP).
        self.bus = can.Bus(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, port=port)
        sock = self.bus._multicast._socket  # python-can has no option for the buffer size
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        self.rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # Linux: 2 x the size set
        self._recorder = BusRecorder(self.bus)

    @property
    def frames(self) -> list[tuple[float, int, bytes]]:
        return [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in self._recorder.messages]

    def close(self) -> None:
        self._recorder.close()


def kill_sim_target(pid: int) -> None:
    """SIGKILL `pid` if it is still the sim-target the run started (not a reused pid)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            if b"sim_target" not in f.read():
                return
        os.kill(pid, signal.SIGKILL)
    except (FileNotFoundError, ProcessLookupError):
        pass  # gone already


def running_sim_targets(pids: list[int]) -> list[int]:
    """Those of `pids` that are still a live (not zombie) sim-target process."""
    alive = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if state != "Z" and b"sim_target" in f.read():
                    alive.append(pid)
        except (FileNotFoundError, ProcessLookupError, IndexError):
            pass
    return alive


def run_and_kill(tmp_path: Path, spawned: list[int]) -> tuple[float, Recorder, str]:
    """Start the run, SIGKILL it 0.3 s into tracking; returns (kill time in the receiver's
    clock, the recorder after 1.5 s more of bus, the run's output). The run's children (the
    sim-target) are appended to `spawned` before the kill and SIGKILLed on the way out."""
    port = free_udp_port()
    cfg = write_config(tmp_path, port)
    live = tmp_path / "kill.live.npy"
    rec = Recorder(port)
    out: list[str] = []
    target = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", str(cfg)],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    spawned.append(target.pid)
    assert target.stdout is not None
    ready = target.stdout.readline()
    if "ready" not in ready:
        target.kill()
        rec.close()
        pytest.fail(f"sim-target did not start: {ready}{target.stdout.read()}")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil",
            "run",
            "--config",
            str(cfg),
            "--out",
            str(tmp_path),
            "--run-id",
            "kill",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    reader = threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60.0
        tracked = 0
        while time.monotonic() < deadline and proc.poll() is None and tracked < 300:
            if live.exists():
                try:
                    rows, _ = runlog.read_live(live)
                    tracked = int((rows["run_state"] == RUN_STATE_TRACK).sum())
                except runlog.RunLogError:
                    pass  # the sidecar is written just after the file: next poll
            time.sleep(0.02)
        if proc.poll() is not None or tracked < 300:
            proc.kill()
            proc.wait(10)
            reader.join(5)
            rec.close()
            pytest.fail(
                f"the run did not reach 300 tracked cycles (exit {proc.returncode}):\n" + "".join(out)[-3000:]
            )
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        time.sleep(1.5)  # the consumer time, the reaction, and the drives' statuswords
        rec.close()
        reader.join(5)
        return t_kill, rec, "".join(out)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for pid in spawned:  # the test's sim-target
            kill_sim_target(pid)
        target.wait(10)


def test_sigkill_of_the_master_is_caught_by_every_drive_heartbeat_consumer(tmp_path):
    spawned: list[int] = []
    t_kill, rec, out = run_and_kill(tmp_path, spawned)
    end = time.monotonic() + 5.0
    while running_sim_targets(spawned) and time.monotonic() < end:
        time.sleep(0.05)
    assert not running_sim_targets(spawned), f"sim-target outlived the test: {spawned}"
    frames = rec.frames
    assert rec.rcvbuf >= 1 << 20, rec.rcvbuf  # else frames may be dropped unseen
    heartbeats = [t for t, cid, data in frames if cid == 0x700 + MASTER_NODE_ID and data == b"\x05"]
    assert len(heartbeats) >= 5, f"master heartbeats seen: {len(heartbeats)}\n{out[-2000:]}"
    t_hb = heartbeats[-1]
    assert t_hb <= t_kill and t_kill - t_hb < 2 * MASTER_HEARTBEAT_MS * 1e-3  # it beat until the kill
    limit = CONSUMER_MS * 1e-3 + 2 * PERIOD_S
    report = []
    for node in NODES:
        status = [
            (t, struct.unpack_from("<H", d)[0]) for t, cid, d in frames if cid == 0x280 + node and len(d) >= 2
        ]
        before = [sw for t, sw in status if t <= t_hb]
        assert before and decode_state(before[-1]) is State.OPERATION_ENABLED, (
            node,
            [hex(s) for s in before[-3:]],
        )
        emcy = [(t, d) for t, cid, d in frames if cid == 0x80 + node and len(d) == 8 and t > t_hb]
        codes = [struct.unpack_from("<H", d)[0] for _, d in emcy]
        assert EMCY_HEARTBEAT_ERROR in codes, f"node {node}: EMCY after the kill {[hex(c) for c in codes]}"
        t_emcy = emcy[codes.index(EMCY_HEARTBEAT_ERROR)][0]
        after = t_emcy - t_hb
        report.append(f"node {node}: EMCY 0x8130 {after * 1e3:.1f} ms after the last heartbeat")
        # not before the consumer time (1 ms: the two stamps' jitter), not later than 2 periods after it
        assert CONSUMER_MS * 1e-3 - 0.001 <= after <= limit, "; ".join(report)
        left = [(t, sw) for t, sw in status if t > t_hb]
        assert left, f"node {node}: no statusword after the kill"
        t_left, sw_left = next(
            ((t, sw) for t, sw in left if decode_state(sw) is not State.OPERATION_ENABLED), left[-1]
        )
        assert decode_state(sw_left) is not State.OPERATION_ENABLED, (node, hex(sw_left))
        report[-1] += f", statusword 0x{sw_left:04X} {(t_left - t_hb) * 1e3:.1f} ms after it"
        assert t_left - t_hb <= limit, f"node {node}: left Operation enabled {(t_left - t_hb) * 1e3:.1f} ms"
        assert decode_state(left[-1][1]) is State.FAULT, (node, hex(left[-1][1]))  # 0x6007 = 1
    print("; ".join(report))


def test_ctrl_c_of_hil_run_is_a_controlled_stop_not_a_lost_emulator(tmp_path: Path) -> None:
    """Ctrl-C reaches the whole process group: the rig's sim-target leaves it to the master,
    which stops in a controlled way (its emulator still answering) and then ends it."""
    port = free_udp_port()
    conf = tmp_path / "ctrl-c.toml"
    conf.write_text(
        f'[rig]\nname = "ctrl-c"\ntarget = "sim-target"\n[loop]\nmode = "realtime"\n'
        f'[can]\ninterface = "udp_multicast"\nport = {port}\n[drives]\nlayout = "shared_torque"\n'
        "[trajectory]\ncycles = 20\n[emulator.drive]\nsync_timeout_cycles = 50\n"
        "[safety]\nfeedback_loss_cycles = 10\n[telemetry]\nenabled = false\n"
    )
    out: list[str] = []
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil",
            "run",
            "--config",
            str(conf),
            "--out",
            str(tmp_path),
            "--run-id",
            "ctrl-c",
        ],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=ENV,
        start_new_session=True,  # its own process group, as a terminal's foreground job
    )
    reader = threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
    reader.start()
    children: list[int] = []
    try:
        live, tracked, deadline = tmp_path / "ctrl-c.live.npy", 0, time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None and tracked < 200:
            if live.exists():
                try:
                    rows, _ = runlog.read_live(live)
                    tracked = int((rows["run_state"] == RUN_STATE_TRACK).sum())
                except runlog.RunLogError:
                    pass
            time.sleep(0.05)
        children = descendants(proc.pid)
        assert proc.poll() is None and tracked >= 200, "".join(out)[-3000:]
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in its terminal does
        proc.wait(60)
        reader.join(5)
        text = "".join(out)
        assert "SIGINT received" in text, text[-3000:]
        assert "feedback_loss" not in text, text[-3000:]
        assert "sim-target: stopped" in text, text[-3000:]  # it stopped when the master ended it
        assert not alive(children)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        kill_all(children)
