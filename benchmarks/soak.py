"""Soak: realtime control across processes, telemetry and dashboard on, runs back to back for
N minutes; reports memory growth, missed deadlines and dropped telemetry. Not part of CI.

    python benchmarks/soak.py [--minutes 10] [--run-cycles 10] [--out DIR] [--keep-runs]
                              [--feedback-loss-cycles N] [--finalize child|in-process]
    python benchmarks/soak.py --router-probe [--sessions 9] [--session-s 4]
    python benchmarks/soak.py --service [--minutes 30] [--commands-per-s 10] (one `hil serve`
        driven over its control plane: jobs, live gain changes, switches; benchmarks/_soak_service.py)

Processes (all on loopback): this monitor; `hil router` (Zenoh, tcp/127.0.0.1); `hil dashboard
--save soak.rrd` (a client of the router); and the control process (this script with --child),
which does `hil.rig.runner.run_rig` again and again with `rig.target = "sim-target"` (a new emulator
process per run, udp_multicast on the interface-local group, its own port), realtime 1 kHz,
telemetry as a client of the router (relay process). The first run of the control process is
the baseline: the same run with telemetry off. Each run's record is finalized by a
`hil.data.finalizer` child of the control process (`--finalize child`, the default: what a
long-lived control process does; `in-process`: as `hil run` does, pyarrow imported into the
control process), read back by this monitor (every cycle must be there; never by the control
process, which would import pyarrow) and then deleted unless --keep-runs.

Measured: RSS (VmRSS) of every process of a run: the control process at the end of every run
(with its VmHWM, and the finalizer child's RSS),
the dashboard and the router every `--sample-s` (growth: least-squares slope after the first
runs / first minute, in MB per hour), and the sim-target and relay of each run (children of
the control process, a new pair per run) every `--sample-s`: each one's slope after the first
quarter of its life, and their end-of-life RSS across the runs. A slope within
FLAT_MB_PER_H (30 MB/h) counts as flat; one line per process says which;
missed deadlines and lateness per run (from the record); telemetry rows sent by the runs,
rows the dashboard received, gaps it saw (lost rows), failed puts and relay slots lost. The
last line is one JSON object; ratios are soak / baseline of the same session.

`--router-probe` measures the router's RSS, with a dashboard subscribed, for one telemetry
session against N short ones (a run opens a session of its own): whether the router keeps
memory per session.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from drivers.bus import LOCAL_MULTICAST_GROUP
from hil.ports import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]


def rss_mb(pid: int, key: str = "VmRSS:") -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def slope_per_hour(ts: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of y(t), per hour (t in seconds)."""
    if len(ts) < 3:
        return None
    mt, my = statistics.fmean(ts), statistics.fmean(ys)
    den = sum((t - mt) ** 2 for t in ts)
    if den == 0:
        return None
    return 3600.0 * sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=True)) / den


def children_of(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of the live processes whose parent is `pid`."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid != pid:
                continue
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):
            continue
        out.append((int(d), cmd))
    return out


def role_of(cmdline: str) -> str | None:
    """Which process of a run a child of the control process is."""
    if "sim_target" in cmdline or "sim-target" in cmdline:
        return "sim_target"
    if "hil.telemetry.relay" in cmdline:
        return "relay"
    return None


# RSS slope bound after warm-up (MB per hour) under which a process counts as flat. A Python
# process's heap moves by a few MB with the allocator's arenas; 30 MB/h is 5 MB in 10 minutes:
# a leak of 1 kB per second of 1 kHz loop (1 byte a cycle) stays under it, 10 kB/s does not.
FLAT_MB_PER_H = 30.0


def per_process_slopes(series: dict[int, list[tuple[float, float]]], warm_frac: float = 0.25) -> dict:
    """For processes that come and go (one per run): each one's RSS slope after the first
    `warm_frac` of its life, the median and worst over the processes, and the slope of their
    RSS at the end of their lives across the runs (a leak that survives from run to run)."""
    slopes, ends = [], []
    for pts in series.values():
        if len(pts) < 4:
            continue
        t0, t1 = pts[0][0], pts[-1][0]
        # its start-up (imports, numba, mlockall) is not growth: skip at least 5 s of it
        warm = [(t, v) for t, v in pts if t >= t0 + max(warm_frac * (t1 - t0), 5.0)]
        if len(warm) < 4:
            continue
        s = slope_per_hour([t for t, _ in warm], [v for _, v in warm])
        if s is not None:
            slopes.append(s)
        ends.append(pts[-1])
    ends.sort()
    across = slope_per_hour([t for t, _ in ends], [v for _, v in ends]) if len(ends) >= 3 else None
    return {
        "processes": len(series),
        "slope_mb_per_h_median": None if not slopes else round(statistics.median(slopes), 1),
        "slope_mb_per_h_worst": None if not slopes else round(max(slopes, key=abs), 1),
        "end_rss_mb": [round(v, 1) for _, v in ends],
        "end_rss_slope_across_runs_mb_per_h": None if across is None else round(across, 1),
    }


# ------------------------------------------------------------------------------- child
def child(args: argparse.Namespace) -> int:
    """The control process: run after run until the time is up; one JSON line per run."""
    from hil.data import finalizer
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    end = time.monotonic() + args.minutes * 60.0
    fin = finalizer.Finalizer.start() if args.finalize == "child" else None
    finalizer.install(fin)

    def table(telemetry: bool) -> dict:
        return {
            "rig": {"name": "soak", "target": "sim-target"},
            "loop": {"mode": "realtime"},
            "can": {
                "interface": "udp_multicast",
                "channel": LOCAL_MULTICAST_GROUP,
                "extra": {"port": args.can_port},
            },
            "drives": {"layout": "shared_torque"},
            # shared VMs stall processes for milliseconds: the demo's drive SYNC watchdog
            "emulator": {"drive": {"sync_timeout_cycles": 50}},
            "trajectory": {"cycles": args.run_cycles},
            "telemetry": {"enabled": telemetry, "mode": "client", "connect": [args.router], "listen": []},
            "record": {"out_dir": str(Path(args.out) / "runs")},
        } | (
            {"safety": {"feedback_loss_cycles": args.feedback_loss_cycles}}
            if args.feedback_loss_cycles
            else {}
        )

    i = 0
    while True:
        baseline = i == 0
        if not baseline and time.monotonic() >= end:
            break
        cfg = rigconfig.build(table(telemetry=not baseline), source="soak")
        t0 = time.monotonic()
        line: dict = {"run": i, "phase": "baseline" if baseline else "soak"}

        def log(text: str, i: int = i) -> None:
            # the monitor starts the dashboard once the rig's schema queryable exists, so that
            # its first schema query finds the rig
            if text.startswith("telemetry: on"):
                print(json.dumps({"event": "telemetry-on", "run": i}), flush=True)

        try:
            out = rig.run_rig(
                cfg,
                run_id=f"soak-{i:04d}",
                log=log,
                install_signals=False,
                wait_for_subscriber_s=15.0 if i == 1 else 0.0,
            )
        except rig.RigError as exc:
            line.update(error=str(exc), wall_s=round(time.monotonic() - t0, 2))
            print(json.dumps(line), flush=True)
            i += 1
            continue
        r, s, tel = out.result, out.summary, out.telemetry
        t = s.get("timing", {})
        relay = tel.get("relay_process") or {}
        line.update(
            exit_code=r.exit_code,
            end_reason=r.end_reason[:160],
            full_end_reason=r.end_reason,
            cycles=r.cycles,
            record=str(out.record_path),
            missed=t.get("missed"),
            missed_pct=t.get("missed_pct"),
            lateness_p99_us=(t.get("lateness_s") or {}).get("p99_us"),
            lateness_max_us=(t.get("lateness_s") or {}).get("max_us"),
            compute_p99_us=(t.get("compute_s") or {}).get("p99_us"),
            rows_sent=tel.get("rows_sent"),
            batches_sent=tel.get("batches_sent"),
            failed_puts=(tel.get("failed_puts") or 0) + (relay.get("failed_puts") or 0),
            rows_skipped=tel.get("rows_skipped"),
            slots_lost=relay.get("slots_lost"),
            rt_warnings=len(out.rt_warnings),
            rss_mb=rss_mb(os.getpid()),
            hwm_mb=rss_mb(os.getpid(), "VmHWM:"),
            finalizer_rss_mb=rss_mb(fin.pid) if fin is not None else None,
            wall_s=round(time.monotonic() - t0, 2),
        )
        print(json.dumps(line), flush=True)
        i += 1
    if fin is not None:
        fin.close()
    return 0


# ------------------------------------------------------------------------------- monitor
def _spawn(cmd: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, text=True, **kw)


def _wait_line(stream, needle: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    buf = ""
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            time.sleep(0.05)
            continue
        buf += line
        if needle in line:
            return buf
    raise RuntimeError(f"no {needle!r} within {timeout} s: {buf[-500:]}")


def monitor(args: argparse.Namespace) -> int:
    from hil.data import runlog

    out = Path(args.out or tempfile.mkdtemp(prefix="hil-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    router_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    can_port = random.Random(os.getpid() ^ time.monotonic_ns()).randrange(42000, 60000)
    py = sys.executable
    procs: list[subprocess.Popen] = []
    samples: dict[str, list[tuple[float, float]]] = {"control": [], "dashboard": [], "router": []}
    # processes of each run (a new sim-target and relay per run): pid -> samples
    per_run: dict[str, dict[int, list[tuple[float, float]]]] = {"sim_target": {}, "relay": {}}
    runs: list[dict] = []
    try:
        router = _spawn([py, "-m", "hil", "router", "--listen", router_ep], stderr=subprocess.PIPE)
        procs.append(router)
        _wait_line(router.stderr, "listening", 30)
        rrd = out / "soak.rrd"
        dash_box: list[subprocess.Popen] = []

        def start_dashboard() -> None:
            cmd = [py, "-m", "hil", "dashboard", "--rig", "soak", "--connect-zenoh", router_ep]
            d = _spawn([*cmd, "--save", str(rrd), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            procs.append(d)
            dash_box.append(d)

        loss_arg = (
            ["--feedback-loss-cycles", str(args.feedback_loss_cycles)] if args.feedback_loss_cycles else []
        )
        ctl = _spawn(
            [
                py, __file__, "--child", "--minutes", str(args.minutes), "--run-cycles", str(args.run_cycles),
                "--out", str(out), "--router", router_ep, "--can-port", str(can_port),
            ]
            + (["--keep-runs"] if args.keep_runs else [])
            + ["--finalize", args.finalize]
            + loss_arg,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        procs.append(ctl)
        print(
            f"soak: {args.minutes:g} min, router {router_ep}, udp port {can_port}, files in {out}",
            file=sys.stderr,
        )

        def read_runs() -> None:
            for line in ctl.stdout:
                line = line.strip()
                if line.startswith("{"):
                    d = json.loads(line)
                    if d.get("event") == "telemetry-on":
                        if not dash_box:
                            start_dashboard()
                        continue
                    check_record(d)
                    runs.append(d)
                    print(
                        f"  run {d['run']} ({d['phase']}): exit {d.get('exit_code')}, "
                        f"cycles {d.get('cycles')}, missed {d.get('missed')}, "
                        f"late p99 {d.get('lateness_p99_us') or 0:.0f} us, "
                        f"rss {d.get('rss_mb') or 0:.0f} MB, "
                        f"{d.get('end_reason', d.get('error'))[:70]}",
                        file=sys.stderr,
                        flush=True,
                    )

        def check_record(d: dict) -> None:
            # The record is read here, not in the control process: pyarrow stays out of it.
            if not d.get("record"):
                return
            records, meta = runlog.read_run(d["record"])
            d["rows"] = len(records)
            d["samples_lost"] = d["cycles"] - len(records)
            d["record_says_why"] = meta.get("end_reason") == d.pop("full_end_reason", None)
            if not args.keep_runs:
                with contextlib.suppress(OSError):
                    Path(d["record"]).unlink()

        reader = threading.Thread(target=read_runs, daemon=True)
        reader.start()
        t0 = time.monotonic()
        while ctl.poll() is None:
            t = time.monotonic() - t0
            watched = [("control", ctl), ("router", router)] + [("dashboard", d) for d in dash_box[:1]]
            for name, p in watched:
                v = rss_mb(p.pid)
                if v is not None:
                    samples[name].append((t, v))
            for pid, cmd in children_of(ctl.pid):
                role = role_of(cmd)
                v = rss_mb(pid) if role else None
                if v is not None:
                    per_run[role].setdefault(pid, []).append((t, v))
            time.sleep(args.sample_s)
        wall = time.monotonic() - t0
        reader.join(5)
        ctl_err = ctl.stderr.read()
        time.sleep(1.0)  # the last batches reach the dashboard
        dash_summary, dash_err, dash_rc = {}, "", None
        if dash_box:
            dash = dash_box[0]
            dash_alive = dash.poll() is None
            if dash_alive:
                dash.send_signal(signal.SIGINT)
            dash_out, dash_err = dash.communicate(timeout=60)
            dash_rc = dash.returncode
            dash_summary = next(
                (json.loads(x) for x in reversed(dash_out.splitlines()) if x.startswith("{")), {}
            )
            dash_summary["alive_at_end"] = dash_alive
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    base = [r for r in runs if r["phase"] == "baseline" and "cycles" in r]
    soak = [r for r in runs if r["phase"] == "soak" and "cycles" in r]
    errors = [r for r in runs if "error" in r]
    cycles = sum(r["cycles"] for r in soak)
    missed = sum(r["missed"] or 0 for r in soak)

    def stats_of(rs: list[dict], key: str) -> float | None:
        vals = [r[key] for r in rs if r.get(key) is not None]
        return statistics.median(vals) if vals else None

    # growth: control process from its own end-of-run RSS (same phase of every run), after
    # two warm-up runs; dashboard from the samples after its first minute
    ctl_pts = [(r["run"], r["rss_mb"]) for r in soak if r.get("rss_mb")]
    ctl_t = [sum(x["wall_s"] for x in runs if x["run"] <= i) for i, _ in ctl_pts]
    warm = 2 if len(ctl_pts) > 4 else 0
    dash_pts = [(t, v) for t, v in samples["dashboard"] if t >= min(60.0, wall / 3)]

    def mem(pts_t: list[float], pts_v: list[float]) -> dict:
        if not pts_v:
            return {}
        return {
            "first_mb": round(pts_v[0], 1),
            "last_mb": round(pts_v[-1], 1),
            "max_mb": round(max(pts_v), 1),
            "growth_mb": round(pts_v[-1] - pts_v[0], 1),
            "slope_mb_per_h": None if (s := slope_per_hour(pts_t, pts_v)) is None else round(s, 1),
        }

    rows_sent = sum(r.get("rows_sent") or 0 for r in soak)
    rows_got = dash_summary.get("rows")
    result = {
        "benchmark": "soak",
        "minutes_requested": args.minutes,
        "feedback_loss_cycles": args.feedback_loss_cycles or 3,
        "wall_s": round(wall, 1),
        "runs": len(soak),
        "run_errors": [e["error"][:200] for e in errors],
        "exit_codes": {
            str(c): sum(1 for r in soak if r["exit_code"] == c)
            for c in sorted({r["exit_code"] for r in soak})
        },
        "end_reasons_not_completed": [r["end_reason"] for r in soak if r["exit_code"] != 0][:10],
        "cycles": cycles,
        "samples_lost_in_records": sum(r["samples_lost"] for r in soak + base),
        "missed_deadlines": missed,
        "missed_pct": round(100.0 * missed / cycles, 4) if cycles else None,
        "lateness_p99_us_median_of_runs": stats_of(soak, "lateness_p99_us"),
        "lateness_max_us_max_of_runs": max((r["lateness_max_us"] or 0 for r in soak), default=None),
        "compute_p99_us_median_of_runs": stats_of(soak, "compute_p99_us"),
        "baseline_telemetry_off": {
            "missed_pct": stats_of(base, "missed_pct"),
            "lateness_p99_us": stats_of(base, "lateness_p99_us"),
            "exit_code": base[0]["exit_code"] if base else None,
        },
        "finalize": args.finalize,
        "control_rss": mem(ctl_t[warm:], [v for _, v in ctl_pts][warm:])
        | {
            "per_run_mb": [round(v, 1) for _, v in ctl_pts],
            "hwm_mb": max((r.get("hwm_mb") or 0 for r in soak), default=None),
        },
        "finalizer_rss_mb": [r.get("finalizer_rss_mb") for r in soak if r.get("finalizer_rss_mb")],
        "dashboard_rss": mem([t for t, _ in dash_pts], [v for _, v in dash_pts]),
        "router_rss": mem([t for t, _ in samples["router"]], [v for _, v in samples["router"]]),
        "sim_target_rss": per_process_slopes(per_run["sim_target"]),
        "relay_rss": per_process_slopes(per_run["relay"]),
        "telemetry": {
            "rows_sent": rows_sent,
            "rows_received_by_dashboard": rows_got,
            "rows_not_received": None if rows_got is None else rows_sent - rows_got,
            "dashboard_lost_rows": dash_summary.get("lost_rows"),
            "dashboard_lost_batches": dash_summary.get("lost_batches"),
            "dashboard_restarts": dash_summary.get("restarts"),
            "failed_puts": sum(r.get("failed_puts") or 0 for r in soak),
            "relay_slots_lost": sum(r.get("slots_lost") or 0 for r in soak),
            "rows_skipped": sum(r.get("rows_skipped") or 0 for r in soak),
        },
        "ratios_soak_over_baseline": {},
        "files": str(out),
        "control_stderr_tail": ctl_err[-400:] if ctl.returncode else "",
        "dashboard_alive_at_end": dash_summary.get("alive_at_end"),
        "dashboard_stderr_tail": (dash_err or "")[-400:] if dash_rc else "",
    }
    # every process of a run, one line each: the slope after warm-up and whether it is flat
    slopes = {
        "control": result["control_rss"].get("slope_mb_per_h"),
        "dashboard": result["dashboard_rss"].get("slope_mb_per_h"),
        "router": result["router_rss"].get("slope_mb_per_h"),
        # a process per run: the median of their slopes within a life, and the slope of their
        # end-of-life RSS across the runs (what a leak would carry from run to run)
        "sim_target": result["sim_target_rss"]["slope_mb_per_h_median"],
        "sim_target_across_runs": result["sim_target_rss"]["end_rss_slope_across_runs_mb_per_h"],
        "relay": result["relay_rss"]["slope_mb_per_h_median"],
        "relay_across_runs": result["relay_rss"]["end_rss_slope_across_runs_mb_per_h"],
    }
    result["rss_slope_mb_per_h"] = slopes
    result["flat_bound_mb_per_h"] = FLAT_MB_PER_H
    # flat: it does not grow faster than the bound (a negative slope is the allocator giving
    # memory back after a peak, not growth)
    result["flat"] = {k: None if v is None else v <= FLAT_MB_PER_H for k, v in slopes.items()}
    for k, v in slopes.items():
        verdict = "n/a" if v is None else ("flat" if v <= FLAT_MB_PER_H else "GROWS")
        print(f"  rss slope {k:22s} {'n/a' if v is None else f'{v:+8.1f}'} MB/h  {verdict}", file=sys.stderr)
    b = result["baseline_telemetry_off"]
    for key, soak_v, base_v in (
        ("lateness_p99", result["lateness_p99_us_median_of_runs"], b["lateness_p99_us"]),
        ("missed_pct", result["missed_pct"], b["missed_pct"]),
    ):
        if soak_v is not None and base_v:
            result["ratios_soak_over_baseline"][key] = round(soak_v / base_v, 2)
    print(json.dumps(result))
    return 0


def router_probe(args: argparse.Namespace) -> int:
    """The router's RSS with a dashboard subscribed: one telemetry session of S x N seconds
    against N sessions of S seconds each (1 kHz rows, as a run publishes them)."""
    import numpy as np

    from hil.data.record import allocate
    from hil.telemetry.publisher import TelemetryPublisher
    from hil.telemetry.zenoh_config import ZenohOptions

    py = sys.executable
    out: dict = {"benchmark": "soak-router-probe", "session_s": args.session_s, "sessions": args.sessions}
    for mode in ("one", "many"):
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        router = _spawn([py, "-m", "hil", "router", "--listen", ep], stderr=subprocess.PIPE)
        _wait_line(router.stderr, "listening", 30)
        dash = _spawn(
            [py, "-m", "hil", "dashboard", "--rig", "probe", "--connect-zenoh", ep, "--save",
             str(Path(tempfile.mkdtemp()) / "probe.rrd"), "--quiet"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        rows = allocate(int(args.session_s * args.sessions * 1000) + 10)
        rows["t_s"] = np.arange(rows.shape[0]) * 1e-3
        opts = ZenohOptions(mode="client", connect=(ep,), listen=())
        total = args.session_s * args.sessions
        length = total if mode == "one" else args.session_s
        rss_series = []
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < total:
                pub = TelemetryPublisher.open(opts, "probe")
                if not rss_series:
                    time.sleep(3.0)  # the dashboard subscribes (its schema query finds the rig)
                t_start, k = time.monotonic(), 0
                while time.monotonic() - t_start < length and time.monotonic() - t0 < total + 3:
                    while time.monotonic() < t_start + k * 1e-3:
                        pass
                    pub.publish_cycle(rows, k)
                    pub.poll(dict)
                    k += 1
                    if k % 1000 == 0:
                        rss_series.append(rss_mb(router.pid))
                pub.close()
        finally:
            for p in (dash, router):
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
        vals = [v for v in rss_series if v is not None]
        out[mode] = {"router_rss_first_mb": round(vals[0], 1), "router_rss_last_mb": round(vals[-1], 1)}
    out["growth_per_session_mb"] = round(
        (out["many"]["router_rss_last_mb"] - out["many"]["router_rss_first_mb"]) / max(1, args.sessions - 1),
        1,
    )
    print(json.dumps(out))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="how long to run (default 10)")
    p.add_argument("--run-cycles", type=int, default=10, help="pick-and-place cycles per run (default 10)")
    p.add_argument("--out", help="folder for the recording and run records (default: a temp folder)")
    p.add_argument("--keep-runs", action="store_true", help="keep every run record")
    p.add_argument("--sample-s", type=float, default=1.0, help="RSS sampling period (default 1 s)")
    p.add_argument(
        "--feedback-loss-cycles",
        type=int,
        default=None,
        help="safety.feedback_loss_cycles of the runs (default: the product's, 3); a shared VM "
        "makes a few late samples in a row, which 3 turns into stops",
    )
    p.add_argument(
        "--finalize",
        choices=("child", "in-process"),
        default="child",
        help="who writes each run's Parquet record: a hil.data.finalizer child of the control "
        "process (default, as a long-lived service does) or the control process itself (as hil run)",
    )
    p.add_argument(
        "--router-probe",
        action="store_true",
        help="instead of the soak: the router's RSS for one long telemetry session vs many short ones",
    )
    p.add_argument("--sessions", type=int, default=9, help="--router-probe: short sessions (default 9)")
    p.add_argument("--session-s", type=float, default=4.0, help="--router-probe: seconds each (default 4)")
    p.add_argument(
        "--service",
        action="store_true",
        help="instead: one long-lived `hil serve` with jobs and live commands (benchmarks/_soak_service.py)",
    )
    p.add_argument("--commands-per-s", type=float, default=10.0, help="--service: gain changes per second")
    p.add_argument(
        "--idle-record-s", type=float, default=10.0, help="--service: hold-law record rotation [s]"
    )
    p.add_argument("--warm-min", type=float, default=2.0, help="--service: RSS slope after this [min]")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--router", help=argparse.SUPPRESS)
    p.add_argument("--can-port", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if not 0 < args.minutes <= 24 * 60:
        p.error(f"--minutes {args.minutes}: give 0 < minutes <= 1440")
    if not 1 <= args.run_cycles <= 1000:
        p.error(f"--run-cycles {args.run_cycles}: give 1..1000")
    if args.feedback_loss_cycles is not None and not 1 <= args.feedback_loss_cycles <= 1000:
        p.error(f"--feedback-loss-cycles {args.feedback_loss_cycles}: give 1..1000")
    if args.router_probe:
        return router_probe(args)
    if args.service:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import _soak_service

        return _soak_service.run(args, rss_mb, slope_per_hour, children_of, FLAT_MB_PER_H)
    return child(args) if args.child else monitor(args)


if __name__ == "__main__":
    sys.exit(main())
