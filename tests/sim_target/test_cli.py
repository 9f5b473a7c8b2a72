"""`sim-target` as its own process on python-can udp_multicast (interface-local group only):
it answers SDO and SYNC, exits cleanly on SIGTERM / SIGINT, writes a readable --can-log, and
refuses bad input with a message and exit code 2."""

from __future__ import annotations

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


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[emulator]\ntiming = "fast"\n', "emulator.timing"),
        ("[emulator]\nnode_ids = [1, 2, 200]\n", "emulator.node_ids"),
        ("[emulator.drive]\nrpdo_timeout_cycles = 0\n", "rpdo_timeout_cycles"),
        ("[emulator]\ninitial_x_m = [1.0, 0.0, 0.0]\n", "unreachable"),
        ('[can]\ninterface = "udp_multicast"\nchannel = "ff15::1"\n', "not interface-local"),
        ("[emulatr]\n", "unknown section"),
        ("this is not toml", "TOML syntax error"),
    ],
)
def test_bad_config_is_refused_with_exit_code_2(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    r = subprocess.run(
        [sys.executable, "-m", "sim_target", "--config", str(path)], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_can_log_and_missing_config(tmp_path: Path) -> None:
    cfg = _config(tmp_path, free_udp_port())
    for args, message in [
        (["--config", str(cfg), "--can-log", str(tmp_path / "x.pcap")], "unknown log format"),
        (["--config", str(cfg), "--can-log", str(tmp_path / "no" / "x.log")], "does not exist"),
        (["--config", str(tmp_path / "missing.toml")], "no such config file"),
    ]:
        r = subprocess.run(
            [sys.executable, "-m", "sim_target", *args], capture_output=True, text=True, cwd=ROOT
        )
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
