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

import numpy as np
import pytest

from hil.ports import free_tcp_port
from tests.dashboards.helpers import LAW, read_rrd, synthetic_run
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


def headless_viewer(port: int, viewer_port: int, out: Path) -> subprocess.Popen:
    """The Rerun CLI as a viewer of the gRPC server on `port`, saving what it gets to `out`
    (its own listener on `viewer_port`, 127.0.0.1)."""
    return subprocess.Popen(
        [RERUN, "--bind", "127.0.0.1", "--port", str(viewer_port), "--save", str(out), url(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env(),
    )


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
        viewer = headless_viewer(port, viewer_port, out)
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


def test_serve_memory_limit_drops_the_oldest_rows_not_the_newest(tmp_path):
    """--memory-limit bounds what the gRPC server keeps for its viewers: a viewer that joins
    after 20000 rows gets the newest rows only, a contiguous tail up to the last (with the
    default 1GiB, the test above, it gets every row)."""
    from dashboards import blueprint as bp

    rec = synthetic_run(20_000, seed=4)
    parquet = _write_runlog(tmp_path, rec)
    port, viewer_port = free_tcp_port(), free_tcp_port()
    dash = subprocess.Popen(
        [
            *DASH,
            "--replay",
            parquet,
            "--serve",
            "--port",
            str(port),
            "--duration",
            "60",
            "--memory-limit",
            "2MB",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )
    viewer = None
    try:
        assert dash.stderr is not None
        for line in dash.stderr:  # the whole run is logged before the viewer joins
            if "serving until" in line:
                break
        else:
            raise AssertionError(f"the dashboard exited with {dash.wait()} before serving")
        out = tmp_path / "late.rrd"
        viewer = headless_viewer(port, viewer_port, out)
        wait_file(out, viewer)
    finally:
        if viewer is not None:
            stop(viewer)
        stop(dash)
    ents = read_back(out)
    scatters = [p.scatter_path for p in bp.diagnostic_panels(LAW["diagnostics"]) if p.scatter_path]
    assert scatters  # the law's gains, each against its argument
    for path in (bp.JOINT_ERRORS, bp.TAU_CMD, *scatters):
        cyc = ents[f"/{path}"]["cycle"]
        assert 0 < len(cyc) < len(rec), (path, len(cyc))
        assert np.array_equal(cyc, rec["cycle"][-len(cyc) :]), f"{path}: not the newest rows"


def test_a_spawned_native_viewer_gets_the_memory_limit(monkeypatch):
    """The native viewer needs a display (none here, and tests never spawn one): its spawn is
    the one call replaced, to see what it is asked for."""
    import rerun as rr

    from dashboards import rerun_dashboard as rd

    asked: list[dict] = []
    monkeypatch.setattr(rd, "display_available", lambda: True)
    monkeypatch.delenv("PYTEST_CURRENT_TEST", raising=False)
    monkeypatch.setattr(rr.RecordingStream, "spawn", lambda self, **kw: asked.append(kw))
    opts = rd.SinkOptions(viewer_memory_limit="300MB")
    rec = rd.open_recording(opts, "spawn test")
    assert [kw["memory_limit"] for kw in asked] == ["300MB"]
    assert opts.described == ["native viewer (spawned)"]
    rec.disconnect()
