"""Dashboard CPU use at 1 kHz and the telemetry publisher's per-cycle cost.

For each publisher mode (relay process, the default; and Zenoh in the control process), one
process holds a TelemetryPublisher fed with a synthetic 1 kHz stream, paced like the control
loop (sleep to 200 us before each deadline, then spin), and `hil dashboard --save` runs in
its own process, on 127.0.0.1 with a random free port:

1. publisher alone (no subscriber): per-cycle cost of publish_cycle + poll (the baseline);
2. dashboard subscribed but idle: its CPU use (the dashboard's baseline);
3. dashboard consuming the stream for --seconds (default 10): its CPU time / wall time, read
   from /proc/<pid>/stat over exactly that window (and the relay's), and the publisher's
   per-cycle cost with the subscriber;
4. a stalled dashboard (SIGSTOP) and an unpaced publisher: per-call cost once the socket
   buffers are full (congestion control DROP);
5. that dashboard killed (SIGKILL while stopped: its link drops mid-stream): the paced
   per-cycle cost with no route left, against the cost with a live dashboard (3.), and the
   cost of the calls between batches, which hand nothing to Zenoh or the relay.

Targets (printed with the figures): the dashboard under half a core; a batch-completing call
under 1 ms at p99 with a stalled dashboard; after the kill, the batch-completing call's p50
within 1.5 x + 20 us and the p99 of all calls within 1.5 x + 50 us of those with a live
dashboard; the calls between batches under 5 us at p50.

Usage: python benchmarks/bench_dashboard.py [--seconds 10]
       python benchmarks/bench_dashboard.py --memory 150 [--segment-rows 30000]
(--memory: the dashboard's RSS over a long 1 kHz --save recording, one file against segments.)
The last line of output is one JSON object with the figures (medians, p99, ratios).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.control.laws import make_law
from hil.data.record import allocate, schema_json
from hil.ports import free_tcp_port
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import ZenohOptions

CLI = "import sys; from hil.cli import main; sys.exit(main())"
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of a process [s], from /proc/<pid>/stat."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # fields 14 and 15 of stat(5)


# The stream is a TVF-RISE run's (as the demo's): its four diagnostics, two of them gains drawn
# against their arguments, so the dashboard draws what it draws for the demo.
LAW = make_law("tvf_rise").declaration()


def synthetic(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    rec = allocate(n, len(LAW["diagnostics"]))
    rec["cycle"] = np.arange(n)
    rec["t_s"] = np.arange(n) * 1e-3
    for name in ("e1", "e_x", "tau_cmd_nm", "tau_applied_nm", "qd", "q_d"):
        rec[name] = rng.normal(scale=0.01, size=(n, 3))
    for i, d in enumerate(LAW["diagnostics"]):
        gain = d["role"] == "gain"
        rec["diag"][:, i] = 1.4 + rng.random((n, 3)) if gain else rng.normal(scale=0.01, size=(n, 3))
    rec["q"] = 0.5 + rng.normal(scale=0.01, size=(n, 3))
    rec["x"] = [0.0, 0.0, -0.40]
    rec["x_d"] = [0.0, 0.0, -0.40]
    rec["period_s"] = 1e-3
    return rec


def open_publisher(opts: ZenohOptions, rig: str | None = None) -> TelemetryPublisher:
    """A publisher of the law's records (its schema: the record dtype and the declaration)."""
    return TelemetryPublisher.open(opts, rig, schema=schema_json(synthetic(1).dtype, LAW))


def paced(pub: TelemetryPublisher, ring: np.ndarray, k0: int, n: int) -> np.ndarray:
    """n cycles at 1 kHz, paced like the control loop (sleep to 200 us before the deadline,
    then spin); cost of publish_cycle + poll per cycle [us]."""
    cost = np.empty(n)
    pc = time.perf_counter
    nxt = pc()
    for i in range(n):
        nxt += 1e-3
        d = nxt - pc() - 200e-6
        if d > 0:
            time.sleep(d)
        while pc() < nxt:
            pass
        t = pc()
        pub.publish_cycle(ring, k0 + i)
        pub.poll(dict)
        cost[i] = pc() - t
    return cost * 1e6


def stats(cost: np.ndarray, batch: int) -> dict:
    b = cost[batch - 1 :: batch]
    between = np.delete(cost, np.s_[batch - 1 :: batch])
    return {
        "all_p50_us": round(float(np.median(cost)), 2),
        "all_p99_us": round(float(np.percentile(cost, 99)), 2),
        "all_max_us": round(float(cost.max()), 1),
        "batch_call_p50_us": round(float(np.median(b)), 2),
        "batch_call_p99_us": round(float(np.percentile(b, 99)), 2),
        "between_batches_p50_us": round(float(np.median(between)), 2),
        "mean_us_per_cycle": round(float(cost.mean()), 3),
        "calls_over_500us": int((cost > 500.0).sum()),
        "calls": len(cost),
    }


def run_mode(relay: bool, seconds: float, ring: np.ndarray) -> dict:
    port = free_tcp_port()
    rig = "bench"
    opts = ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), rig=rig, relay=relay)
    pub = open_publisher(opts)
    if not pub.enabled:
        raise SystemExit(f"telemetry off: {pub.off_reason}")
    out: dict = {}
    b = opts.batch_cycles
    k = 0
    base = paced(pub, ring, k, 3000)
    k += 3000
    out["publisher_no_subscriber"] = stats(base, b)
    tmp = tempfile.mkdtemp(prefix="bench_dashboard_")
    rrd = os.path.join(tmp, "bench.rrd")
    argv = [sys.executable, "-c", CLI, "dashboard", "--rig", rig, "--connect-zenoh", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen(
        [*argv, "--save", rrd, "--duration", str(seconds + 120), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        t_end = time.monotonic() + 60
        while not pub.has_subscribers():
            if proc.poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"dashboard did not subscribe: {proc.stderr.read() if proc.stderr else ''}")
            time.sleep(0.01)
        time.sleep(1.0)  # let its start-up finish
        c0, w0 = cpu_s(proc.pid), time.monotonic()
        time.sleep(3.0)
        idle = (cpu_s(proc.pid) - c0) / (time.monotonic() - w0)
        out["dashboard_idle_cpu_core"] = round(idle, 4)
        n_stream = int(seconds * 1000)
        relay_pid = pub.stats()["relay_process"]["pid"] if relay else None
        r0 = cpu_s(relay_pid) if relay_pid else 0.0
        c0, w0 = cpu_s(proc.pid), time.monotonic()
        live = paced(pub, ring, k, n_stream)
        k += n_stream
        wall = time.monotonic() - w0
        busy = (cpu_s(proc.pid) - c0) / wall
        if relay_pid:
            out["relay_cpu_core"] = round((cpu_s(relay_pid) - r0) / wall, 4)
        out["dashboard_cpu_core"] = round(busy, 4)
        out["dashboard_cpu_vs_idle_ratio"] = round(busy / idle, 2) if idle > 0 else None
        out["publisher_with_dashboard"] = stats(live, b)
        pub.flush()
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        so, _ = proc.communicate(timeout=60)
        summary = json.loads(so.strip().splitlines()[-1])
        out["dashboard_rows_logged"] = summary["rows"]
        out["dashboard_lost_rows"] = summary["lost_rows"]
        out["rows_streamed"] = n_stream
        out["rrd_bytes"] = os.path.getsize(rrd)
        # a stalled subscriber: another dashboard, SIGSTOPped, and an unpaced publisher that
        # fills the socket buffers at once
        proc = subprocess.Popen(
            [*argv, "--save", os.path.join(tmp, "stalled.rrd"), "--duration", "120", "--quiet"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        while not pub.has_subscribers():
            time.sleep(0.01)
        time.sleep(1.0)
        proc.send_signal(signal.SIGSTOP)
        stalled = np.empty(60_000)
        pc = time.perf_counter
        for i in range(len(stalled)):
            t = pc()
            pub.publish_cycle(ring, k + i)
            stalled[i] = pc() - t
        k += len(stalled)
        out["publisher_stalled_subscriber_unpaced"] = stats(stalled * 1e6, b)
        proc.kill()  # SIGKILL while stopped: the link drops mid-stream
        proc.wait()
        time.sleep(0.2)
        after = paced(pub, ring, k, 3000)
        k += 3000
        out["publisher_after_kill"] = stats(after, b)
        st = pub.stats()
        out["publisher_failed_puts"] = st["failed_puts"] + st.get("relay_process", {}).get("failed_puts", 0)
        if relay:
            out["relay_slots_lost"] = st["relay_process"]["slots_lost"]
    finally:
        if proc.poll() is None:
            proc.kill()
        pub.close()
    return out


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _slope_mb_per_h(pts: list[tuple[float, float]]) -> float | None:
    if len(pts) < 3:
        return None
    t = np.array([p[0] for p in pts])
    v = np.array([p[1] for p in pts])
    return float(np.polyfit(t, v, 1)[0] * 3600.0)


def memory_mode(seconds: float, segment_rows: int, ring: np.ndarray, warm_s: float = 10.0) -> dict:
    """`hil dashboard --save` fed a paced 1 kHz stream for `seconds`: its RSS every 2 s, the
    slope after `warm_s` (least squares, MB/h), first/last/max after warm-up."""
    port = free_tcp_port()
    rig = "bench-mem"
    pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig)
    with tempfile.TemporaryDirectory(prefix="hil-bench-mem-") as tmp:
        argv = [
            sys.executable,
            "-c",
            CLI,
            "dashboard",
            "--rig",
            rig,
            "--connect-zenoh",
            f"tcp/127.0.0.1:{port}",
        ]
        argv += ["--save", f"{tmp}/m.rrd", "--quiet", "--segment-rows", str(segment_rows)]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            t_end = time.monotonic() + 60
            while not pub.has_subscribers():
                pub.poll(dict)
                if time.monotonic() > t_end or proc.poll() is not None:
                    raise RuntimeError("the dashboard never subscribed")
                time.sleep(0.01)
            pts: list[tuple[float, float]] = []
            k, t0 = 0, time.monotonic()
            while (t := time.monotonic() - t0) < seconds:
                paced(pub, ring, k, 2000)
                k += 2000
                v = rss_mb(proc.pid)
                if v is not None:
                    pts.append((t + 2.0, v))
            pub.close()
            time.sleep(1.0)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=60)
            summary = json.loads(out.strip().splitlines()[-1])
            files_mb = sum(os.path.getsize(f) for f in summary.get("segments", [])) / 1e6
        finally:
            pub.close()
            if proc.poll() is None:
                proc.kill()
    warm = [p for p in pts if p[0] >= warm_s]
    vals = [v for _, v in warm]
    return {
        "segment_rows": segment_rows,
        "seconds": seconds,
        "rows": summary.get("rows"),
        "lost_rows": summary.get("lost_rows"),
        "segments": len(summary.get("segments", [])),
        "recording_mb": round(files_mb, 1),
        "rss_after_warmup_first_mb": round(vals[0], 1) if vals else None,
        "rss_last_mb": round(vals[-1], 1) if vals else None,
        "rss_max_mb": round(max(vals), 1) if vals else None,
        "rss_growth_mb": round(vals[-1] - vals[0], 1) if vals else None,
        "rss_slope_mb_per_h": None if (sl := _slope_mb_per_h(warm)) is None else round(sl, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the 1 kHz stream (default 10)")
    ap.add_argument(
        "--memory",
        type=float,
        metavar="S",
        help="instead: the dashboard's RSS over S seconds of a 1 kHz --save recording, one file "
        "(the baseline) against segments of --segment-rows",
    )
    ap.add_argument("--segment-rows", type=int, default=30_000, help="--memory: rows per segment (30000)")
    args = ap.parse_args()
    if args.memory:
        ring = synthetic(10_000)
        one = memory_mode(args.memory, 0, ring)
        print("one_file", json.dumps(one), flush=True)
        seg = memory_mode(args.memory, args.segment_rows, ring)
        print("segments", json.dumps(seg), flush=True)
        b, s_ = one["rss_growth_mb"], seg["rss_growth_mb"]
        print(
            json.dumps(
                {
                    "benchmark": "dashboard_memory",
                    "one_file": one,
                    "segments": seg,
                    "growth_segments_over_one_file": round(s_ / b, 2) if b else None,
                }
            )
        )
        return 0
    ring = synthetic(10_000)
    res = {}
    for relay in (True, False):
        name = "relay" if relay else "in_process"
        res[name] = run_mode(relay, args.seconds, ring)
        print(name, json.dumps(res[name]), flush=True)
    r, d = res["relay"], res["in_process"]

    def ratio(a: float, b: float) -> float | None:
        return round(a / b, 2) if b else None

    out = {
        "seconds": args.seconds,
        "dashboard_cpu_core": r["dashboard_cpu_core"],
        "dashboard_cpu_core_in_process_run": d["dashboard_cpu_core"],
        "dashboard_cpu_target_core": 0.5,
        "dashboard_idle_cpu_core": r["dashboard_idle_cpu_core"],
        "dashboard_rows_logged": r["dashboard_rows_logged"],
        "dashboard_lost_rows": r["dashboard_lost_rows"],
        "relay": r,
        "in_process": d,
        # the publisher's batch-completing call: with a dashboard against without one
        "relay_batch_p99_with_vs_without": ratio(
            r["publisher_with_dashboard"]["batch_call_p99_us"],
            r["publisher_no_subscriber"]["batch_call_p99_us"],
        ),
        "in_process_batch_p99_with_vs_without": ratio(
            d["publisher_with_dashboard"]["batch_call_p99_us"],
            d["publisher_no_subscriber"]["batch_call_p99_us"],
        ),
        # relay against in-process, both with a live dashboard
        "batch_p99_relay_vs_in_process": ratio(
            r["publisher_with_dashboard"]["batch_call_p99_us"],
            d["publisher_with_dashboard"]["batch_call_p99_us"],
        ),
        "max_relay_vs_in_process": ratio(
            r["publisher_with_dashboard"]["all_max_us"], d["publisher_with_dashboard"]["all_max_us"]
        ),
        # a stalled dashboard: DROP bounds the put, a batch-completing call stays under a cycle
        "stalled_batch_p99_target_us": 1000.0,
        "relay_stalled_batch_p99_us": r["publisher_stalled_subscriber_unpaced"]["batch_call_p99_us"],
        "in_process_stalled_batch_p99_us": d["publisher_stalled_subscriber_unpaced"]["batch_call_p99_us"],
        # the dashboard killed: no dearer than with it live (no route left: cheaper)
        "relay_batch_p50_after_kill_vs_with_dashboard": ratio(
            r["publisher_after_kill"]["batch_call_p50_us"], r["publisher_with_dashboard"]["batch_call_p50_us"]
        ),
        "in_process_batch_p50_after_kill_vs_with_dashboard": ratio(
            d["publisher_after_kill"]["batch_call_p50_us"], d["publisher_with_dashboard"]["batch_call_p50_us"]
        ),
        "relay_p99_after_kill_vs_with_dashboard": ratio(
            r["publisher_after_kill"]["all_p99_us"], r["publisher_with_dashboard"]["all_p99_us"]
        ),
        "in_process_p99_after_kill_vs_with_dashboard": ratio(
            d["publisher_after_kill"]["all_p99_us"], d["publisher_with_dashboard"]["all_p99_us"]
        ),
        # calls between batches hand nothing on
        "between_batches_p50_target_us": 5.0,
        "relay_between_batches_p50_us_after_kill": r["publisher_after_kill"]["between_batches_p50_us"],
        "in_process_between_batches_p50_us_after_kill": d["publisher_after_kill"]["between_batches_p50_us"],
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
