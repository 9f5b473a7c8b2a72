"""The control loop's lateness at 1 kHz with telemetry and a live `hil dashboard --save` on,
against telemetry off, side by side in the same run; the dashboard's CPU use and the rows it
lost.

    python benchmarks/bench_telemetry_impact.py [--runs 3] [--seconds 12]

The rig is bench_loop_realtime.py's (realtime, sim-target as its own process on udp_multicast,
interface-local group and a port of its own; TVF-RISE on the pick-and-place; the demo's
layout). Runs alternate off, on, off, on, ... (`--runs` of each, `--seconds` of loop each),
so that a change of the machine's load (other users share it) hits both alike. A rig run
that the safety supervisor stops early (a stall of this VM starves the emulator) is followed
by another of the same arm until the run holds its cycles; the stops are counted.

"on" is what `hil demo` runs: telemetry enabled (Zenoh peer on 127.0.0.1 and a free port,
published through the relay process, the default) and `hil dashboard --save FILE.rrd` in
its own process subscribed before the loop starts (the rig waits for it, as the demo does).
"off" is `[telemetry] enabled = false`.

Figures, from the run records read back: lateness median / p99 / p99.9 / max, missed
deadlines, compute p99, per run, and their medians over the runs of each arm. Criterion:
p99 with telemetry within 10 % (or 20 us) of p99 without. The dashboard's CPU use
is its utime + stime (/proc/<pid>/stat) over exactly the loop's wall time, in cores (target
< 0.5), the relay's alike; rows: what the dashboard logged against the cycles of the run,
and the rows it counted as lost (gaps in the batch sequence).

The last line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_loop_realtime import (
    MIN_RUN_S,
    PERIOD_S,
    RtWatch,
    free_tcp_port,
    load_text,
    pooled_stats,
    print_foreign,
    record_stats,
    rig_table,
    run_block,
    wait_quiet,
)

TICK = os.sysconf("SC_CLK_TCK")
RIG = "telbench"
P99_REL, P99_ABS_US, DASH_CPU_CORE = 0.10, 20.0, 0.5


def cpu_s(pid: int) -> float:
    """utime + stime of a process [s] (fields 14 and 15 of proc_pid_stat(5))."""
    text = Path(f"/proc/{pid}/stat").read_text()
    f = text[text.rindex(")") + 2 :].split()
    return (int(f[11]) + int(f[12])) / TICK


def one_run(on: bool, seconds: float, out_dir: Path, run_id: str) -> tuple[dict[str, Any], Any]:
    port = free_tcp_port()
    tel = {"enabled": True, "listen": [f"tcp/127.0.0.1:{port}"]} if on else {"enabled": False}
    table = rig_table(seconds, name=RIG, telemetry=tel)
    dash = None
    rrd = out_dir / f"{run_id}.rrd"
    if on:
        cmd = [
            sys.executable, "-m", "hil", "dashboard", "--rig", RIG,
            "--connect-zenoh", f"tcp/127.0.0.1:{port}", "--save", str(rrd), "--quiet",
        ]  # fmt: skip
        dash = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    window: dict[str, float] = {}

    def on_loop(loop: Any) -> None:
        orig = loop.run
        tel_pub = loop.telemetry

        def timed() -> Any:
            relay = (tel_pub.stats().get("relay_process") or {}).get("pid") if tel_pub is not None else None
            window["relay_pid"] = relay or 0
            if dash is not None:
                window["dash0"] = cpu_s(dash.pid)
            if relay:
                window["relay0"] = cpu_s(relay)
            window["w0"] = time.monotonic()
            try:
                return orig()
            finally:
                window["w1"] = time.monotonic()
                if dash is not None and dash.poll() is None:
                    window["dash1"] = cpu_s(dash.pid)
                if relay:
                    with contextlib.suppress(OSError):
                        window["relay1"] = cpu_s(relay)

        loop.run = timed

    try:
        rec, _meta, outcome = run_block(
            table, out_dir, run_id, on_loop=on_loop, wait_for_subscriber_s=30.0 if on else 0.0
        )
    finally:
        dash_summary: dict[str, Any] = {}
        if dash is not None:
            time.sleep(0.5)  # the last batches reach the dashboard
            dash.send_signal(signal.SIGINT)
            try:
                so, se = dash.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                dash.kill()
                so, se = dash.communicate()
            lines = [ln for ln in (so or "").strip().splitlines() if ln.startswith("{")]
            if lines:
                dash_summary = json.loads(lines[-1])
            else:
                dash_summary = {"error": f"no summary (exit {dash.returncode}): {(se or '')[-500:]}"}
    st = record_stats(rec)
    st["end_reason"] = outcome.result.end_reason
    st["telemetry"] = {
        k: outcome.telemetry.get(k) for k in ("enabled", "batches_sent", "rows_sent", "failed_puts")
    }
    if on:
        wall = window["w1"] - window["w0"]
        st["loop_wall_s"] = round(wall, 3)
        st["dashboard_cpu_s"] = window["dash1"] - window["dash0"] if "dash1" in window else None
        st["relay_cpu_s"] = window["relay1"] - window["relay0"] if "relay1" in window else None
        st["dashboard_cpu_core"] = (
            None if st["dashboard_cpu_s"] is None else round(st["dashboard_cpu_s"] / wall, 4)
        )
        if st["relay_cpu_s"] is not None:
            st["relay_cpu_core"] = round(st["relay_cpu_s"] / wall, 4)
        relay = outcome.telemetry.get("relay_process") or {}
        st["relay"] = {k: relay.get(k) for k in ("rows_put", "failed_puts", "slots_lost")}
        st["dashboard"] = {k: dash_summary.get(k) for k in ("rows", "lost_rows", "lost_batches", "batches")}
        if "error" in dash_summary:
            st["dashboard"]["error"] = dash_summary["error"]
        rows = dash_summary.get("rows")
        st["dashboard"]["cycles_not_logged"] = None if rows is None else len(rec) - rows
        st["rrd_bytes"] = rrd.stat().st_size if rrd.exists() else 0
    return st, rec


def filled_run(on: bool, seconds: float, out_dir: Path, run_id: str) -> tuple[dict[str, Any], Any]:
    """`one_run`, followed by more while a stall of the machine stopped it early, until the
    run holds `seconds` of cycles (at most 8 runs); the figures of the runs merged."""
    parts = []
    n = 0
    while n < seconds / PERIOD_S and len(parts) < 8:
        left = max(MIN_RUN_S, seconds - n * PERIOD_S)
        st, rec = one_run(on, left, out_dir, f"{run_id}-{len(parts)}")
        parts.append((st, rec))
        n += len(rec)
    rec = np.concatenate([r for _, r in parts])
    st = record_stats(rec)
    st["runs"] = len(parts)
    st["end_reasons"] = [p["end_reason"] for p, _ in parts]
    st["end_reason"] = (
        "completed"
        if all(e == "completed" for e in st["end_reasons"])
        else (f"{sum(e != 'completed' for e in st['end_reasons'])} of {len(parts)} runs stopped early")
    )
    if on:
        wall = sum(p["loop_wall_s"] for p, _ in parts)
        cpu = [p["dashboard_cpu_s"] for p, _ in parts]
        relay = [p["relay_cpu_s"] for p, _ in parts]
        st["loop_wall_s"] = round(wall, 3)
        st["dashboard_cpu_core"] = None if None in cpu else round(sum(cpu) / wall, 4)
        st["relay_cpu_core"] = None if None in relay else round(sum(relay) / wall, 4)
        d = [p["dashboard"] for p, _ in parts]

        def total(key: str) -> int | None:
            vals = [x.get(key) for x in d]
            return None if None in vals else int(sum(vals))

        st["dashboard"] = {
            k: total(k) for k in ("rows", "lost_rows", "lost_batches", "batches", "cycles_not_logged")
        }
        st["relay"] = [p["relay"] for p, _ in parts]
        st["rrd_bytes"] = sum(p["rrd_bytes"] for p, _ in parts)
    return st, rec


def med(runs: list[dict], *path: str) -> float | None:
    vals = []
    for r in runs:
        v: Any = r
        for p in path:
            v = v.get(p) if isinstance(v, dict) else None
        if v is not None:
            vals.append(float(v))
    return statistics.median(vals) if vals else None


def arm_summary(runs: list[dict]) -> dict[str, Any]:
    return {
        "runs": len(runs),
        "completed": sum(r["end_reason"] == "completed" for r in runs),
        "rig_runs": sum(r["runs"] for r in runs),
        "rig_runs_stopped_early": sum(e != "completed" for r in runs for e in r["end_reasons"]),
        "lateness_median_us": med(runs, "lateness", "median_us"),
        "lateness_p99_us": med(runs, "lateness", "p99_us"),
        "lateness_p999_us": med(runs, "lateness", "p999_us"),
        "lateness_max_us": med(runs, "lateness", "max_us"),
        "missed_pct": med(runs, "missed_pct"),
        "compute_p99_us": med(runs, "compute", "p99_us"),
        "read_p99_us": med(runs, "read", "p99_us"),
        "p99_per_run_us": [round(r["lateness"]["p99_us"], 2) for r in runs],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="runs of each arm (alternating)")
    ap.add_argument("--seconds", type=float, default=12.0, help="loop time of each run [s]")
    ap.add_argument("--out", help="folder of the records and recordings (default: temporary)")
    ap.add_argument(
        "--wait-quiet",
        type=float,
        default=60.0,
        help="before each run wait up to this long [s] for other users' realtime processes to end",
    )
    args = ap.parse_args()
    if args.runs < 1 or not 4.0 <= args.seconds <= 600.0:
        ap.error("need --runs >= 1 and --seconds in 4..600")
    tmp = tempfile.TemporaryDirectory(prefix="bench-telemetry-")
    out_dir = Path(args.out) if args.out else Path(tmp.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    up_before = load_text()
    print(f"machine (shared with other users): {up_before}", flush=True)
    watch = RtWatch()
    arms: dict[str, list[dict]] = {"off": [], "on": []}
    recs: dict[str, list] = {"off": [], "on": []}
    for i in range(args.runs):
        for name in ("off", "on"):
            if args.wait_quiet > 0 and not wait_quiet(args.wait_quiet)["quiet"]:
                print(f"         (other users' realtime processes still running after {args.wait_quiet} s)")
            t0 = time.monotonic()
            st, rec = filled_run(name == "on", args.seconds, out_dir, f"{name}{i}-{os.getpid()}")
            recs[name].append(rec)
            st["foreign_rt"] = watch.seen(t0, time.monotonic())
            arms[name].append(st)
            la = st["lateness"]
            extra = ""
            if name == "on":
                d = st["dashboard"]
                extra = (
                    f"; dashboard {st['dashboard_cpu_core']} core, rows {d['rows']} of {st['cycles']}, "
                    f"lost {d['lost_rows']}; relay {st.get('relay_cpu_core')} core"
                )
            print(
                f"run {i + 1} {name:3s}: lateness median {la['median_us']:5.1f} p99 {la['p99_us']:7.1f} "
                f"p99.9 {la['p999_us']:7.1f} max {la['max_us']:8.1f} us; missed {st['missed_pct']:.3f} %; "
                f"compute p99 {st['compute']['p99_us']:.1f} us; {st['end_reason'][:60]}{extra}",
                flush=True,
            )
            print_foreign(st["foreign_rt"])
    watch.close()
    off, on = arm_summary(arms["off"]), arm_summary(arms["on"])
    # the criterion on the median over runs, and on all cycles of an arm pooled (a run that
    # a stall of the machine stopped early counts with the cycles it ran)
    off["pooled"] = pooled_stats(recs["off"])
    on["pooled"] = pooled_stats(recs["on"])
    p99_off, p99_on = off["lateness_p99_us"], on["lateness_p99_us"]
    diff = p99_on - p99_off
    allowed = max(P99_REL * p99_off, P99_ABS_US)
    pp_off, pp_on = off["pooled"]["lateness"]["p99_us"], on["pooled"]["lateness"]["p99_us"]
    pooled_diff = pp_on - pp_off
    pooled_allowed = max(P99_REL * pp_off, P99_ABS_US)
    dash_cpu = [r["dashboard_cpu_core"] for r in arms["on"] if r.get("dashboard_cpu_core") is not None]
    lost = [r["dashboard"]["lost_rows"] for r in arms["on"] if r["dashboard"].get("lost_rows") is not None]
    not_logged = [
        r["dashboard"]["cycles_not_logged"]
        for r in arms["on"]
        if r["dashboard"].get("cycles_not_logged") is not None
    ]
    result = {
        "bench": "telemetry_impact",
        "runs_per_arm": args.runs,
        "seconds_per_run": args.seconds,
        "uptime_before": up_before,
        "off": off,
        "on": on,
        "p99_on_minus_off_us": diff,
        "p99_ratio_on_over_off": p99_on / p99_off if p99_off else None,
        "p99_allowed_difference_us": allowed,
        "pooled_p99_on_minus_off_us": pooled_diff,
        "pooled_p99_allowed_difference_us": pooled_allowed,
        "dashboard_cpu_core_median": statistics.median(dash_cpu) if dash_cpu else None,
        "dashboard_cpu_core_max": max(dash_cpu) if dash_cpu else None,
        "relay_cpu_core_median": med(arms["on"], "relay_cpu_core"),
        "dashboard_lost_rows_total": sum(lost) if lost else None,
        "dashboard_cycles_not_logged_total": sum(not_logged) if not_logged else None,
        "foreign_rt_any_run": any(r["foreign_rt"] for a in arms.values() for r in a),
        "targets": {
            "p99_within_10pct_or_20us": abs(diff) <= allowed,
            "pooled_p99_within_10pct_or_20us": abs(pooled_diff) <= pooled_allowed,
            "dashboard_cpu_lt_half_core": bool(dash_cpu) and max(dash_cpu) < DASH_CPU_CORE,
            "no_rows_lost": bool(lost) and sum(lost) == 0 and sum(not_logged) == 0,
        },
        "runs": arms,
        "uptime_after": load_text(),
    }
    print(
        f"lateness p99, median over runs: off {p99_off:.1f} us, on {p99_on:.1f} us "
        f"(difference {diff:+.1f} us, allowed +-{allowed:.1f} us); "
        f"p99.9 off {off['lateness_p999_us']:.1f} on {on['lateness_p999_us']:.1f} us; "
        f"missed off {off['missed_pct']:.3f} % on {on['missed_pct']:.3f} %"
    )
    print(
        f"dashboard: {result['dashboard_cpu_core_median']} core "
        f"(median; max {result['dashboard_cpu_core_max']}), "
        f"lost rows {result['dashboard_lost_rows_total']}, cycles not logged "
        f"{result['dashboard_cycles_not_logged_total']}; relay {result['relay_cpu_core_median']} core"
    )
    print(
        f"lateness p99, all cycles of an arm: off {pp_off:.1f} us, on {pp_on:.1f} us "
        f"(difference {pooled_diff:+.1f} us, allowed +-{pooled_allowed:.1f} us)"
    )
    print("targets: " + ", ".join(f"{k} {v}" for k, v in result["targets"].items()), flush=True)
    print(json.dumps(result))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
