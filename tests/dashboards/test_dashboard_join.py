"""Issue 12, item 6: a dashboard that joins late says what it missed (lost_rows tells the
truth), a silent rig gets a message naming the rigs that do publish, a long recording is
written in segments (bounded memory) that read back as one recording.

Real Zenoh sessions on 127.0.0.1 (random free ports), `hil dashboard` in its own process, the
.rrd files read back with Rerun's own reader.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from dashboards import blueprint as bp
from dashboards.rerun_dashboard import recording_segments, segment_path
from dashboards.telemetry_decode import HEADER, BatchDecoder
from hil.data.record import RECORD_SCHEMA_VERSION, allocate, schema_json
from hil.ports import free_tcp_port
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import ZenohOptions
from tests.dashboards.helpers import LAW, column, open_publisher, read_rrd, synthetic_run
from tests.dashboards.test_dashboard_live import paced, wait_until

pytestmark = pytest.mark.timeout(90)
CLI = "import sys; from hil.cli import main; sys.exit(main())"


def dashboard(port: int, *extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-c", CLI, "dashboard", "--connect-zenoh", f"tcp/127.0.0.1:{port}", *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen) -> tuple[dict, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    return json.loads(out.strip().splitlines()[-1]), err


# ----------------------------------------------------------------------------- decoder
DTYPE = allocate(1, len(LAW["diagnostics"])).dtype


def _batch(seq: int, k0: int, rows: int = 20) -> tuple[bytes, bytes]:
    payload = np.zeros(rows, DTYPE).tobytes()
    return payload, HEADER.pack(b"DHTB", 1, RECORD_SCHEMA_VERSION, DTYPE.itemsize, rows, seq, k0)


def test_decoder_counts_what_went_by_before_it_joined():
    d = BatchDecoder()
    d.set_schema(schema_json(DTYPE, LAW))
    d.decode(*_batch(12, 240))  # joined at the 13th batch: 12 batches, 240 rows missed
    d.decode(*_batch(13, 260))
    assert (d.lost_rows, d.lost_batches, d.missed_start_rows, d.missed_start_batches) == (240, 12, 240, 12)
    d.decode(*_batch(15, 300))  # one batch lost in the stream
    assert (d.lost_rows, d.lost_batches, d.missed_start_rows) == (260, 13, 240)
    d.decode(*_batch(0, 0))  # a new run, seen from its start: nothing more missed
    assert (d.lost_rows, d.restarts, d.missed_start_rows) == (260, 1, 240)
    d.decode(*_batch(1, 20))
    d.decode(*_batch(0, 0))
    d.decode(*_batch(0, 0))  # a third run ... and a fourth, joined at batch 3
    d.decode(*_batch(3, 60))
    assert d.first_seen == (12, 240)
    assert (d.missed_start_rows, d.missed_start_batches, d.restarts) == (240, 12, 3)
    assert struct.calcsize("<4sHHIIQq") == HEADER.size


# ----------------------------------------------------------------------------- late join
def test_late_dashboard_reports_the_rows_it_missed(tmp_path):
    port = free_tcp_port()
    rig = "late-join"
    rec = synthetic_run(1000, seed=5)  # the publisher reads row k mod 1000
    pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig)
    assert pub.enabled, pub.off_reason
    rrd = tmp_path / "late.rrd"
    proc = dashboard(port, "--rig", rig, "--save", str(rrd), "--duration", "60")
    try:
        # the run is already going when the dashboard subscribes: 1 kHz from cycle 0
        pc = time.perf_counter
        nxt, k = pc(), 0
        t_end = time.monotonic() + 40
        while not pub.has_subscribers() or k < 200:
            assert time.monotonic() < t_end and proc.poll() is None, "the dashboard never subscribed"
            nxt += 1e-3
            while pc() < nxt:
                pass
            pub.publish_cycle(rec, k)
            pub.poll(dict)
            k += 1
        n = k + 2000  # 2 s more once it has joined
        paced(pub, rec, k, n)
        pub.close()
        time.sleep(1.0)
        summary, err = finish(proc)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    seq0, k0 = summary["first_seen"]
    assert k0 > 0 and k0 % 20 == 0 and seq0 == k0 // 20, summary
    assert summary["missed_start_rows"] == k0 and summary["missed_start_batches"] == seq0
    assert summary["lost_rows"] == k0 and summary["rows"] + summary["lost_rows"] == n, summary
    assert f"joined late: the first {k0} rows" in err
    ents = read_rrd(rrd)
    # the rows k0..n-1 and only those (the ring's own cycle field repeats every 1000 rows)
    want = np.sort(rec["cycle"][np.arange(k0, n) % 1000])
    assert np.array_equal(ents[f"/{bp.JOINT_ERRORS}"]["cycle"], want)
    lost = column(ents[f"/{bp.LOST_ROWS}"], "Scalars:scalars", (1,))
    assert lost.size >= 1 and np.all(lost == float(k0))  # the recording says so too


# ----------------------------------------------------------------------------- silent rig
def test_silent_rig_names_the_rigs_that_publish(tmp_path):
    port = free_tcp_port()
    pub = TelemetryPublisher.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "bench-7")
    assert pub.enabled, pub.off_reason
    # the default rig (demo) is not the one publishing here
    proc = dashboard(port, "--save", str(tmp_path / "x.rrd"), "--duration", "3", "--silent-s", "1")
    try:
        assert wait_until(lambda: proc.poll() is not None, 60.0, pub)  # its queries are answered
        summary, err = finish(proc)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err  # an empty recording is not a success
    assert "nothing on hil/demo/ after" in err
    assert "rigs publishing here: bench-7 (give --rig bench-7)" in err
    assert "recorded no rows" in err
    assert summary["rows"] == 0 and summary["rigs_publishing"] == ["bench-7"]


def test_no_rig_at_all_is_said_too(tmp_path):
    port = free_tcp_port()
    router = subprocess.Popen(
        [sys.executable, "-c", CLI, "router", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "30"],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "listening on" in router.stderr.readline()
        proc = dashboard(port, "--save", str(tmp_path / "x.rrd"), "--duration", "3", "--silent-s", "1")
        proc.wait(timeout=60)
        summary, err = finish(proc)
    finally:
        router.send_signal(signal.SIGINT)
        router.wait(timeout=20)
    assert proc.returncode == 1
    assert "no rig publishes here (no answer on hil/*/schema)" in err, err
    assert summary["rigs_publishing"] == []


# ----------------------------------------------------------------------------- segments
def test_long_recording_in_segments_reads_back_whole(tmp_path):
    port = free_tcp_port()
    rig = "segments"
    n = 2600
    rec = synthetic_run(n, seed=9)
    pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig)
    rrd = tmp_path / "long.rrd"
    stale = segment_path(rrd, 7)
    open(stale, "wb").close()  # left by an older recording of this name: must not be read as ours
    proc = dashboard(port, "--rig", rig, "--save", str(rrd), "--duration", "60", "--segment-rows", "1000")
    try:
        assert wait_until(lambda: pub.has_subscribers() or proc.poll() is not None, 40.0, pub)
        wait_until(lambda: False, 0.3, pub)
        paced(pub, rec, 0, n)
        pub.close()
        time.sleep(1.0)
        summary, err = finish(proc)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    parts = recording_segments(rrd)
    assert summary["segments"] == parts and len(parts) == 3, (summary, parts)
    assert not os.path.exists(stale)
    cycles = []
    for p in parts:
        ents = read_rrd(p)
        # each segment stands alone: the series' names and the robot's base are in it
        assert ents[f"/{bp.JOINT_ERRORS}"]["static"], p
        cycles.append(ents[f"/{bp.JOINT_ERRORS}"]["cycle"])
        assert 0 < len(cycles[-1]) <= 1000 + 200, (p, len(cycles[-1]))  # a segment: ~N rows + a flush
    allc = np.concatenate(cycles)
    assert np.array_equal(np.sort(allc), np.arange(n)) and len(allc) == n  # no gap, no duplicate
    assert summary["rows"] == n and summary["lost_rows"] == 0
