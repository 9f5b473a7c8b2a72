"""Publisher -> `hil dashboard --save` in its own process -> the .rrd read back.

Real Zenoh sessions on 127.0.0.1 (random free ports), a real Rerun recording.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hil.data.record import RECORD_SCHEMA_VERSION

pytest.importorskip("zenoh")
pytest.importorskip("rerun")

from dashboards import blueprint as bp
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import ZenohOptions
from tests.dashboards.helpers import column, free_port, read_rrd, synthetic_run, texts
from tests.dashboards.test_logger_and_replay import check_recording

pytestmark = pytest.mark.timeout(90)
CLI = "import sys; from hil.cli import main; sys.exit(main())"


def start_dashboard(rig: str, port: int, rrd, *extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-c", CLI, "dashboard", "--rig", rig]
    argv += ["--connect-zenoh", f"tcp/127.0.0.1:{port}", "--save", str(rrd), "--duration", "60", *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_subscribed(pub: TelemetryPublisher, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    t_end = time.monotonic() + timeout
    while not pub.has_subscribers():
        pub.poll(dict)
        if proc.poll() is not None:
            raise AssertionError(f"dashboard exited early: {proc.stderr.read()}")
        if time.monotonic() > t_end:
            proc.kill()
            raise AssertionError("the dashboard never subscribed")
        time.sleep(0.01)
    # its events and schema subscribers are declared right after the telemetry one
    t_settle = time.monotonic() + 0.3
    while time.monotonic() < t_settle:
        pub.poll(dict)
        time.sleep(0.005)


def paced(pub: TelemetryPublisher, rec: np.ndarray, k0: int, k1: int) -> np.ndarray:
    """Publish rows k0..k1-1 at 1 kHz on absolute deadlines; per-cycle cost in us."""
    cost = np.empty(k1 - k0)
    pc = time.perf_counter
    nxt = pc()
    for k in range(k0, k1):
        nxt += 1e-3
        while pc() < nxt:
            pass
        t = pc()
        pub.publish_cycle(rec, k)
        pub.poll(dict)
        cost[k - k0] = pc() - t
    return cost * 1e6


def test_live_dashboard_records_every_entity_without_gap(tmp_path):
    port = free_port()
    rig = "live1"
    n = 2510  # 125 full batches and a partial one sent at close
    rec = synthetic_run(n, seed=11)
    pub = TelemetryPublisher.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig)
    assert pub.enabled, pub.off_reason
    rrd = tmp_path / "live.rrd"
    proc = start_dashboard(rig, port, rrd)
    try:
        wait_subscribed(pub, proc)
        pub.event("state", state="track")
        paced(pub, rec, 0, n - 300)
        pub.event("safety", reason="torque_limit", joint=1)
        paced(pub, rec, n - 300, n)
        pub.close()  # sends the last 10 rows
        time.sleep(1.0)  # the dashboard flushes every 0.1 s
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["rows"] == n and summary["lost_rows"] == 0 and summary["lost_batches"] == 0, summary
    assert summary["batches"] == 126 and summary["schema_version"] == RECORD_SCHEMA_VERSION
    ents = read_rrd(rrd)
    check_recording(ents, rec)  # every blueprint entity, every cycle, the published values
    ev = ents[f"/{bp.EVENTS}"]
    assert texts(ev) == ['state: {"state"="track"}', 'safety: {"reason"="torque_limit", "joint"=1}']
    assert ev["cycle"].tolist() == [-1, n - 301]  # the first came before any cycle: no time
    lost = column(ents[f"/{bp.LOST_ROWS}"], "Scalars:scalars", (1,))
    assert lost.size >= 1 and np.all(lost == 0.0)


@pytest.mark.parametrize("relay", [True, False], ids=["relay", "in-process"])
def test_killing_the_dashboard_leaves_the_publisher_unaffected(tmp_path, relay):
    port = free_port()
    rig = "live2"
    rec = synthetic_run(1000, seed=2)
    ring = np.resize(rec, 1000)  # indexed k mod 1000 by the publisher
    pub = TelemetryPublisher.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), relay=relay), rig)
    proc = start_dashboard(rig, port, tmp_path / "killed.rrd", "--quiet")
    try:
        wait_subscribed(pub, proc)
        with_dash = paced(pub, ring, 0, 2000)
        # a stalled dashboard (SIGSTOP): publish unpaced to fill the socket buffers at once
        proc.send_signal(signal.SIGSTOP)
        stalled = np.empty(40_000)
        pc = time.perf_counter
        for k in range(2000, 42_000):
            t = pc()
            pub.publish_cycle(ring, k)
            stalled[k - 2000] = pc() - t
        stalled *= 1e6
        proc.kill()  # SIGKILL while stopped: the link drops mid-stream
        proc.wait(timeout=10)
        time.sleep(0.2)
        after_kill = paced(pub, ring, 42_000, 44_000)
        st = pub.stats()
        assert pub.enabled and pub.failed_puts == 0, st
        assert st.get("relay_process", {}).get("failed_puts", 0) == 0, st
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    batch = slice(19, None, 20)  # the cycles that complete a batch (copy + put)

    def q(a, p):
        return float(np.percentile(a, p))

    report = {
        "with_dashboard": (q(with_dash[batch], 50), q(with_dash, 99)),
        "stalled": (q(stalled[batch], 50), q(stalled[batch], 99), stalled.max()),
        "after_kill": (q(after_kill[batch], 50), q(after_kill, 99)),
    }
    print(report)
    # killed: the per-call cost is no higher than with a live dashboard (no route: cheaper)
    assert q(after_kill[batch], 50) <= q(with_dash[batch], 50) * 1.5 + 20.0, report
    assert q(after_kill, 99) <= q(with_dash, 99) * 1.5 + 50.0, report
    # stalled: DROP bounds the put; a batch-completing call stays well under a cycle
    assert q(stalled[batch], 99) < 1000.0, report
    # calls between batches never touch Zenoh
    between = np.delete(after_kill, np.s_[19::20])
    assert q(between, 50) < 5.0, report


def test_dashboard_waits_for_a_rig_that_starts_later(tmp_path):
    port = free_port()
    rig = "late"
    proc = start_dashboard(rig, port, tmp_path / "late.rrd")
    try:
        time.sleep(1.5)  # the dashboard retries its client session meanwhile
        assert proc.poll() is None
        rec = synthetic_run(400, seed=4)
        pub = TelemetryPublisher.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig)
        try:
            wait_subscribed(pub, proc)
            paced(pub, rec, 0, 400)
        finally:
            pub.close()
        time.sleep(0.8)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "waiting for the rig" in err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["rows"] == 400 and summary["lost_rows"] == 0
