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

from dashboards import blueprint as bp
from hil.data.record import RECORD_SCHEMA_VERSION
from hil.ports import free_tcp_port
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import ZenohOptions
from tests.dashboards.helpers import column, open_publisher, read_rrd, synthetic_run, texts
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


def paced(pub: TelemetryPublisher, rec: np.ndarray, k0: int, k1: int) -> None:
    """Publish rows k0..k1-1 at 1 kHz on absolute deadlines, polling every cycle as the loop does."""
    pc = time.perf_counter
    nxt = pc()
    for k in range(k0, k1):
        nxt += 1e-3
        while pc() < nxt:
            pass
        pub.publish_cycle(rec, k)
        pub.poll(dict)


def test_live_dashboard_records_every_entity_without_gap(tmp_path):
    port = free_tcp_port()
    rig = "live1"
    n = 2510  # 125 full batches and a partial one sent at close
    rec = synthetic_run(n, seed=11)
    pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig)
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


def wait_until(cond, timeout: float, pub: TelemetryPublisher) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        pub.poll(dict)
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.mark.parametrize("relay", [True, False], ids=["relay", "in-process"])
def test_killing_the_dashboard_leaves_the_publisher_unaffected(tmp_path, relay):
    # what it costs per call is benchmarks/bench_dashboard.py's to measure; this test shows
    # the behaviour: nothing fails, nothing stops, and only batch-completing calls send
    port = free_tcp_port()
    rig = "live2"
    rec = synthetic_run(1000, seed=2)
    ring = np.resize(rec, 1000)  # indexed k mod 1000 by the publisher
    batch = 20  # ZenohOptions().batch_cycles
    pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), relay=relay), rig)
    proc = start_dashboard(rig, port, tmp_path / "killed.rrd", "--quiet")
    try:
        wait_subscribed(pub, proc)
        assert wait_until(lambda: pub.stats()["links"] >= 1, 5.0, pub)
        paced(pub, ring, 0, 2000)
        # a stalled dashboard (SIGSTOP): publish unpaced to fill the socket buffers at once;
        # with congestion control DROP every call returns and no put fails
        proc.send_signal(signal.SIGSTOP)
        for k in range(2000, 42_000):
            pub.publish_cycle(ring, k)
        assert pub.enabled and pub.batches_sent == 42_000 // batch and pub.failed_puts == 0
        proc.kill()  # SIGKILL while stopped: the link drops mid-stream
        proc.wait(timeout=10)
        assert wait_until(lambda: pub.stats()["links"] == 0 and not pub.has_subscribers(), 10.0, pub), (
            pub.stats()
        )
        # with no route left, the calls between batches hand nothing on: the count of puts
        # (or of batches handed to the relay) moves by one on each 20th call, and only there
        sent = pub.batches_sent + pub.failed_puts
        moved = {}
        nxt = time.perf_counter()
        for k in range(42_000, 44_000):
            nxt += 1e-3
            while time.perf_counter() < nxt:
                pass
            pub.publish_cycle(ring, k)
            pub.poll(dict)
            now = pub.batches_sent + pub.failed_puts
            if now != sent:
                moved[k] = now - sent
                sent = now
        assert moved == {k: 1 for k in range(42_000 + batch - 1, 44_000, batch)}
        assert pub.seq == 44_000 // batch
        st = pub.stats()
        assert pub.enabled and pub.failed_puts == 0 and st["rows_skipped"] == 0, st
        if relay:  # every batch handed over is put by the relay or counted as a lost slot

            def relay_done() -> bool:
                rp = pub.stats()["relay_process"]
                return rp["batches_put"] + rp["slots_lost"] == pub.batches_sent

            assert wait_until(relay_done, 5.0, pub), pub.stats()
            assert pub.stats()["relay_process"]["failed_puts"] == 0, pub.stats()
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()


def test_dashboard_waits_for_a_rig_that_starts_later(tmp_path):
    port = free_tcp_port()
    rig = "late"
    proc = start_dashboard(rig, port, tmp_path / "late.rrd")
    try:
        # the rig starts only once the dashboard has found nobody there (however long its
        # start-up takes on a busy machine); it retries its client session meanwhile
        said = ""
        while "waiting for the rig" not in said:
            line = proc.stderr.readline()
            assert line, f"the dashboard exited before waiting for the rig: {said}"
            said += line
        time.sleep(0.5)
        assert proc.poll() is None
        rec = synthetic_run(400, seed=4)
        pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig)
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
    assert proc.returncode == 0, said + err
    assert "subscribed to hil/late/" in err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["rows"] == 400 and summary["lost_rows"] == 0
