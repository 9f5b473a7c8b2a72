"""`hil dashboard --serve` and `--connect`: real gRPC servers on 127.0.0.1 only.

The Rerun CLI (`rerun`, installed with rerun-sdk) plays the viewer side, headless: it saves
what it receives with `--save`. Every listener is bound to 127.0.0.1 on a free port (its
default is 0.0.0.0:9876), and CI=1 keeps the viewer's analytics off.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from hil.ports import free_tcp_port
from tests.dashboards.helpers import read_rrd, synthetic_run
from tests.dashboards.test_logger_and_replay import _write_runlog, check_recording

pytestmark = pytest.mark.timeout(90)
CLI = "import sys; from hil.cli import main; sys.exit(main())"
DASH = [sys.executable, "-c", CLI, "dashboard"]
RERUN = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")


def url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def listeners(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp*) listening on `port`."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            next(f)
            for line in f:
                parts = line.split()
                addr, state = parts[1], parts[3]
                if state == "0A" and int(addr.rsplit(":", 1)[1], 16) == port:
                    out.append(addr.rsplit(":", 1)[0])
    return out


def wait_listening(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> list[str]:
    t_end = time.monotonic() + timeout
    while not listeners(port):
        if proc.poll() is not None or time.monotonic() > t_end:
            raise AssertionError(f"nothing listens on {port}")
        time.sleep(0.05)
    return listeners(port)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def env() -> dict:
    return {**os.environ, "CI": "1"}


def read_back(path: Path) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file saved by a viewer killed by signal: no footer
        return read_rrd(path)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    rec = synthetic_run(600, seed=21)
    return rec, _write_runlog(tmp_path_factory.mktemp("run"), rec)


def wait_file(path: Path, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    t_end = time.monotonic() + timeout
    size = -1
    while time.monotonic() < t_end:
        now = path.stat().st_size if path.exists() else 0
        if now > 0 and now == size:
            return  # stopped growing
        size = now
        time.sleep(0.5)
    raise AssertionError(f"{path} never filled")


def test_serve_binds_loopback_and_a_viewer_reads_the_recording(tmp_path, run):
    rec, parquet = run
    port, viewer_port = free_tcp_port(), free_tcp_port()
    dash = subprocess.Popen(
        [*DASH, "--replay", parquet, "--serve", "--port", str(port), "--duration", "60", "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )
    viewer = None
    try:
        addrs = wait_listening(port, dash)
        assert addrs == ["0100007F"], f"the gRPC server listens on {addrs}, not 127.0.0.1 only"
        out = tmp_path / "viewer.rrd"
        viewer = subprocess.Popen(
            [RERUN, "--bind", "127.0.0.1", "--port", str(viewer_port), "--save", str(out), url(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env(),
        )
        wait_file(out, viewer)
        assert all(a == "0100007F" for a in listeners(viewer_port))
    finally:
        if viewer is not None:
            stop(viewer)
        stop(dash)
    check_recording(read_back(out), rec)


def test_connect_streams_to_an_open_viewer(tmp_path, run):
    rec, parquet = run
    port = free_tcp_port()
    out = tmp_path / "proxy.rrd"
    viewer = subprocess.Popen(
        [RERUN, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), "--save", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env(),
    )
    try:
        assert wait_listening(port, viewer) == ["0100007F"]
        done = subprocess.run(
            [*DASH, "--replay", parquet, "--quiet", "--connect", url(port)],
            capture_output=True,
            text=True,
            timeout=60,
            env=env(),
        )
        assert done.returncode == 0, done.stderr
        wait_file(out, viewer)
    finally:
        stop(viewer)
    check_recording(read_back(out), rec)
