"""`sim-target` as its own process on python-can udp_multicast (interface-local group only):
it answers SDO and SYNC, exits cleanly on SIGTERM / SIGINT, writes a readable --can-log, and
refuses bad input with a message and exit code 2."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from drivers import objects as obj
from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, open_bus
from hil.ports import free_udp_port
from tests.forkrun import Command, run_forked

ROOT = Path(__file__).resolve().parents[2]


def _config(tmp_path: Path, port: int, timing: str = "lockstep") -> Path:
    path = tmp_path / "sim-target.toml"
    path.write_text(
        f"""
[can]
interface = "udp_multicast"
channel = "{LOCAL_MULTICAST_GROUP}"
extra = {{ port = {port} }}

[emulator]
timing = "{timing}"

[emulator.drive]
heartbeat_ms = 50
"""
    )
    return path


class Proc:
    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen(
            [sys.executable, "-m", "sim_target", *args],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def wait_ready(self, timeout: float = 20.0) -> str:
        assert self.p.stdout is not None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = self.p.stdout.readline()
            if "ready" in line:
                return line
            if not line and self.p.poll() is not None:
                raise AssertionError(f"exited {self.p.returncode}: {self.p.stderr.read()}")  # type: ignore[union-attr]
        raise AssertionError("no ready line")

    def finish(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> tuple[int, str, str]:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        out, err = self.p.communicate(timeout=timeout)
        return self.p.returncode, out, err

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


def _recv_until(bus: can.BusABC, want: set[int], timeout: float = 3.0) -> dict[int, bytes]:
    got: dict[int, bytes] = {}
    deadline = time.monotonic() + timeout
    while not want <= got.keys() and time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id in want:
            got[msg.arbitration_id] = bytes(msg.data)
    return got


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_process_answers_sdo_and_sync_exits_cleanly_and_logs(tmp_path: Path, suffix: str) -> None:
    port = free_udp_port()
    log_path = tmp_path / f"traffic{suffix}"
    proc = Proc("--config", str(_config(tmp_path, port)), "--can-log", str(log_path))
    bus = open_bus(BusConfig(interface="udp_multicast", channel=LOCAL_MULTICAST_GROUP, extra={"port": port}))
    try:
        assert "nodes 1, 2, 3" in proc.wait_ready()
        # SDO upload of the device type, hand-built (CiA 301 expedited upload).
        bus.send(
            can.Message(arbitration_id=0x602, data=bytes.fromhex("4000100000000000"), is_extended_id=False)
        )
        reply = _recv_until(bus, {0x582})[0x582]
        assert reply[0] == 0x43 and struct.unpack_from("<HBI", reply, 1) == (
            0x1000,
            0,
            obj.DEVICE_TYPE_SERVO_402,
        )
        bus.send(can.Message(arbitration_id=0, data=bytes((obj.NMT_START, 0)), is_extended_id=False))
        time.sleep(0.2)  # udp: let the NMT arrive before the SYNC
        tpdo_ids = {obj.TPDO1_BASE + n for n in (1, 2, 3)}
        bus.send(can.Message(arbitration_id=obj.SYNC_COB_ID, data=b"", is_extended_id=False))
        got = _recv_until(bus, tpdo_ids)
        assert got.keys() == tpdo_ids
        assert all(len(v) == 8 for v in got.values())
        code, out, err = proc.finish(signal.SIGTERM)
        assert code == 0, err
        assert "stopped" in out
    finally:
        proc.kill()
        bus.shutdown()
    msgs = list(can.LogReader(log_path))
    ids = {m.arbitration_id for m in msgs}
    assert {0x701, 0x702, 0x703} <= ids  # boot-ups sent
    assert {0x602, 0x582, obj.SYNC_COB_ID} <= ids  # received and sent
    assert tpdo_ids <= ids
    sdo = next(m for m in msgs if m.arbitration_id == 0x582)
    assert bytes(sdo.data) == reply


def test_sigint_exits_cleanly(tmp_path: Path) -> None:
    proc = Proc("--config", str(_config(tmp_path, free_udp_port(), "realtime")))
    try:
        assert "realtime" in proc.wait_ready()
        code, out, _ = proc.finish(signal.SIGINT)
        assert code == 0 and "stopped" in out
    finally:
        proc.kill()


BAD_CONFIGS = [
    ('[emulator]\ntiming = "fast"\n', "emulator.timing"),
    ("[emulator]\nnode_ids = [1, 2, 200]\n", "emulator.node_ids"),
    ("[emulator.drive]\nrpdo_timeout_cycles = 0\n", "rpdo_timeout_cycles"),
    ("[emulator]\ninitial_x_m = [1.0, 0.0, 0.0]\n", "unreachable"),
    ('[can]\ninterface = "udp_multicast"\nchannel = "ff15::1"\n', "not interface-local"),
    ("[emulatr]\n", "unknown section"),
    ("this is not toml", "TOML syntax error"),
]
# (argv with {cfg} for a good config and {tmp} for the test's folder, message)
BAD_ARGS = [
    (["--config", "{cfg}", "--can-log", "{tmp}/x.pcap"], "unknown log format"),
    (["--config", "{cfg}", "--can-log", "{tmp}/no/x.log"], "does not exist"),
    (["--config", "{tmp}/missing.toml"], "no such config file"),
]


@pytest.fixture(scope="module")
def refusals(tmp_path_factory) -> dict[str, subprocess.CompletedProcess]:
    """Every bad config and bad argument list as `python -m sim_target ...`, each in a process
    of its own forked from one warm interpreter (tests/forkrun.py)."""
    tmp = tmp_path_factory.mktemp("refusals")
    cfg = _config(tmp, free_udp_port())
    commands = []
    for i, (text, _) in enumerate(BAD_CONFIGS):
        (tmp / f"bad{i}.toml").write_text(text)
        commands.append(
            Command(f"config {i}", "sim_target", ["--config", str(tmp / f"bad{i}.toml")], tmp / f"c{i}")
        )
    for i, (argv, _) in enumerate(BAD_ARGS):
        args = [a.format(cfg=cfg, tmp=tmp) for a in argv]
        commands.append(Command(f"args {i}", "sim_target", args, tmp / f"a{i}"))
    return run_forked(commands, ("sim_target.cli", "sim_target.emulator", "can"), cwd=ROOT)


@pytest.mark.parametrize(("i", "message"), [(i, m) for i, (_, m) in enumerate(BAD_CONFIGS)])
def test_bad_config_is_refused_with_exit_code_2(refusals, i: int, message: str) -> None:
    r = refusals[f"config {i}"]
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_can_log_and_missing_config(refusals) -> None:
    for i, (_, message) in enumerate(BAD_ARGS):
        r = refusals[f"args {i}"]
        assert r.returncode == 2, r.stderr
        assert message in r.stderr and "Traceback" not in r.stderr


def test_shipped_config_loads_and_stays_on_the_host() -> None:
    from drivers.bus import BusConfig
    from hil.config import load_config
    from sim_target.options import EmulatorOptions

    cfg = load_config(ROOT / "configs" / "sim-target.toml", {"can": BusConfig, "emulator": EmulatorOptions})
    assert cfg["can"].interface == "udp_multicast"
    assert cfg["can"].channel == LOCAL_MULTICAST_GROUP
    assert cfg["emulator"].node_ids == (1, 2, 3)


# ----------------------------------------------------------------------------- issue 12, item 3
def test_version() -> None:
    from hil import __version__

    r = subprocess.run(
        [sys.executable, "-m", "sim_target", "--version"], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 0 and r.stdout.strip() == f"sim-target {__version__}", (r.stdout, r.stderr)


def test_every_shipped_config_serves_sim_target_and_both_sides_agree_on_the_port() -> None:
    """A whole rig config is a sim-target config: the sections it does not use are ignored,
    and the udp_multicast port it derives is the master's."""
    from hil.rig import rigconfig
    from sim_target.cli import RIG_SECTIONS_IGNORED, _load

    assert RIG_SECTIONS_IGNORED | {"rig", "loop", "can", "emulator", "realtime"} == set(rigconfig.SCHEMA)
    for path in sorted((ROOT / "configs").glob("*.toml")):
        bus, emu, _rt = _load(path)
        if path.name == "sim-target.toml":
            continue  # no [rig]: the defaults ("delta") on both sides, checked below
        master = rigconfig.load(path)
        assert (bus.interface, bus.port) == (master.can.interface, master.can.port), path
        assert emu.timing == master.emulator.timing == master.loop.mode, path
        if bus.interface == "udp_multicast":
            assert bus.channel in ("", LOCAL_MULTICAST_GROUP), path
    bus, _, _ = _load(ROOT / "configs" / "sim-target.toml")
    assert bus.port == rigconfig.default(can={"interface": "udp_multicast"}).can.port


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[rig]\nname = "x"\ntarget = "drives"\n[emulator]\npayload = 1.0\n', "emulator.payload"),
        ("[rig]\n[loop]\n[controller]\n[drives]\n[frobnicate]\n", "frobnicate: unknown section"),
        ('[loop]\nmode = "fast"\n', "loop.mode"),
        ("[realtime]\npriority = 200\n", "realtime.priority"),
        ("[can]\nport = 1\n[can.extra]\nport = 2\n", "port is set twice"),
    ],
)
def test_a_rig_config_is_checked_where_sim_target_uses_it(
    tmp_path: Path, text: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """In process (sim_target.cli.main, as the command runs it): the checks come before any bus."""
    from sim_target.cli import main

    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err


def test_config_on_stdin(tmp_path: Path) -> None:
    """`--config -`: what a rig that starts sim-target does (no temporary file)."""
    port = free_udp_port()
    p = subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", "-"],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert p.stdin is not None and p.stdout is not None
        p.stdin.write(_config(tmp_path, port).read_text())
        p.stdin.close()
        line = p.stdout.readline()
        assert "ready" in line and f"port {port}" in line, (line, p.stderr.read() if p.poll() else "")
        p.send_signal(signal.SIGTERM)
        p.stdin = None  # closed above: communicate() must not flush it
        out, err = p.communicate(timeout=10)
        assert p.returncode == 0 and "stopped" in out, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# Without CAP_SYS_NICE and with RLIMIT_RTPRIO 0, SCHED_FIFO is refused (EPERM): what
# `prlimit --rtprio=0 setpriv --bounding-set -sys_nice --inh-caps -sys_nice` does (util-linux),
# in Python, then exec of the command in argv. As root, the capability leaves the bounding and
# inheritable sets (an exec'd root process gets exactly their union); the ambient set is
# cleared for anyone.
NO_RT_PRIVILEGE_PY = r"""
import ctypes, os, resource, sys
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
libc = ctypes.CDLL(None, use_errno=True)
CAP_SYS_NICE, PR_CAPBSET_DROP, PR_CAP_AMBIENT, PR_CAP_AMBIENT_CLEAR_ALL = 23, 24, 47, 4
def check(rc, what):
    if rc != 0:
        raise OSError(ctypes.get_errno(), what)
check(libc.prctl(PR_CAP_AMBIENT, PR_CAP_AMBIENT_CLEAR_ALL, 0, 0, 0), "PR_CAP_AMBIENT_CLEAR_ALL")
if os.geteuid() == 0:
    check(libc.prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0), "PR_CAPBSET_DROP")
    header = (ctypes.c_uint32 * 2)(0x20080522, 0)  # _LINUX_CAPABILITY_VERSION_3, this process
    data = (ctypes.c_uint32 * 6)()  # 2 x (effective, permitted, inheritable)
    check(libc.capget(header, data), "capget")
    data[2] &= ~(1 << CAP_SYS_NICE)
    check(libc.capset(header, data), "capset")
os.execv(sys.argv[1], sys.argv[1:])
"""
NO_RT_PRIVILEGE = (sys.executable, "-c", NO_RT_PRIVILEGE_PY)


def test_realtime_refused_is_one_warning_and_the_emulator_runs(tmp_path: Path) -> None:
    """sim-target asks for SCHED_FIFO itself; without the privilege (CAP_SYS_NICE dropped,
    RLIMIT_RTPRIO 0) it prints hil run's own refusal message once, and runs."""
    import errno

    from hil.control.rt import _refused

    cfg = _config(tmp_path, free_udp_port(), "realtime")
    p = subprocess.Popen(
        [*NO_RT_PRIVILEGE, sys.executable, "-m", "sim_target", "--config", str(cfg)],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert p.stdout is not None
        lines = [p.stdout.readline() for _ in range(2)]
        want = "sim-target: realtime: " + _refused(
            "SCHED_FIFO priority 70", OSError(errno.EPERM, os.strerror(errno.EPERM))
        )
        assert lines[0].strip() == want, lines
        assert "ready" in lines[1], lines
        assert os.sched_getscheduler(p.pid) == os.SCHED_OTHER
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=10)
        assert p.returncode == 0 and "stopped" in out and "refused" not in out, out
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
