"""Wake-up lateness of hil.control.clock.RealtimeClock at 1 kHz, against cyclictest in the same run.

    python benchmarks/bench_clock.py [--seconds 30] [--rounds 3] [--cpu N] [--no-rt]

The measurement alternates `--rounds` blocks of ours and of cyclictest (Debian's rt-tests,
installed with apt-get when missing and we are root; skipped with a message otherwise), so a
change of the machine's load during the run hits both alike. Ours runs with
`hil.control.rt.realtime()` (SCHED_FIFO, mlockall, timer slack, gc paused) where permitted, as the
control loop will. Targets: p99 lateness <= 100 us and <= 2x cyclictest's p99, missed
deadlines <= 0.1 %. The last line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _cyclictest import find_cyclictest, merge_histograms, run_cyclictest

from hil.control.clock import RealtimeClock
from hil.control.rt import RtOptions, realtime


def run_ours(
    n: int, period_s: float, spin_s: float, rt: RtOptions | None
) -> tuple[np.ndarray, np.ndarray, dict]:
    """n cycles of RealtimeClock; lateness and period arrays [ns], counters, rt report."""
    late = np.zeros(n, dtype=np.int64)
    period = np.zeros(n, dtype=np.int64)
    clock = RealtimeClock(period_s, spin_s)
    ctx = realtime(rt) if rt is not None else None
    rep = ctx.__enter__() if ctx is not None else None
    try:
        clock.start()
        for i in range(n):
            _, lateness = clock.wait_next()
            late[i] = lateness
            period[i] = clock.last_period_ns
    finally:
        if ctx is not None:
            ctx.__exit__(None, None, None)
    counters = {"cycles": clock.cycles, "overruns": clock.overruns, "skipped": clock.skipped}
    return late, period, {"counters": counters, "rt": rep.as_dict() if rep else None}


def stats_us(x_ns: np.ndarray) -> dict:
    x = x_ns.astype(np.float64) / 1e3
    return {
        "median_us": float(np.median(x)),
        "p99_us": float(np.percentile(x, 99)),
        "p999_us": float(np.percentile(x, 99.9)),
        "max_us": float(x.max()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="per method, total [s]")
    ap.add_argument("--rounds", type=int, default=3, help="alternating blocks per method")
    ap.add_argument("--period-us", type=int, default=1000)
    ap.add_argument("--spin-us", type=float, default=150.0)
    ap.add_argument("--priority", type=int, default=80)
    ap.add_argument("--cpu", type=int, default=None, help="pin both to this CPU")
    ap.add_argument("--no-rt", action="store_true", help="ours without SCHED_FIFO/mlockall")
    ap.add_argument("--no-cyclictest", action="store_true")
    args = ap.parse_args()
    if args.seconds <= 0 or args.rounds < 1 or args.period_us < 50:
        ap.error("need --seconds > 0, --rounds >= 1, --period-us >= 50")

    period_s = args.period_us * 1e-6
    n_total = round(args.seconds / period_s)
    n_round = max(1, n_total // args.rounds)
    rt = None if args.no_rt else RtOptions(priority=args.priority, cpu=args.cpu)

    ct_bin, ct_msg = (None, "skipped (--no-cyclictest)")
    if not args.no_cyclictest:
        ct_bin, ct_msg = find_cyclictest(install=True)
    print(f"cyclictest: {ct_msg}", flush=True)
    load_before = os.getloadavg()
    print(
        f"{args.rounds} rounds x {n_round} cycles at {args.period_us} us, each method; "
        f"load average {load_before[0]:.2f} (other work on this machine counts)",
        flush=True,
    )

    lates, periods, ct_parts, counters, rt_rep = [], [], [], [], None
    for r in range(args.rounds):
        late, per, info = run_ours(n_round, period_s, args.spin_us * 1e-6, rt)
        lates.append(late)
        periods.append(per[1:])
        counters.append(info["counters"])
        rt_rep = rt_rep or info["rt"]
        s = stats_us(late)
        print(
            f"round {r + 1}: ours       median {s['median_us']:7.1f} p99 {s['p99_us']:7.1f} "
            f"max {s['max_us']:8.1f} us, overruns {info['counters']['overruns']}",
            flush=True,
        )
        if ct_bin:
            part = run_cyclictest(ct_bin, n_round * period_s, args.period_us, args.priority, args.cpu)
            ct_parts.append(part)
            print(
                f"round {r + 1}: cyclictest median {part['median_us']:7.1f} p99 "
                f"{part['p99_us']:7.1f} max {part['max_us']:8.1f} us",
                flush=True,
            )

    late = np.concatenate(lates)
    per = np.concatenate(periods)
    cycles = sum(c["cycles"] for c in counters)
    overruns = sum(c["overruns"] for c in counters)
    ours = stats_us(late)
    ours.update(
        {
            "cycles": cycles,
            "overruns": overruns,
            "skipped": sum(c["skipped"] for c in counters),
            "missed_pct": 100.0 * overruns / cycles,
            "late_over_100us_pct": 100.0 * float(np.mean(late > 100_000)),
            "period_median_us": float(np.median(per)) / 1e3,
            "period_p99_abs_dev_us": float(np.percentile(np.abs(per - args.period_us * 1000), 99)) / 1e3,
            "rt": rt_rep,
        }
    )
    result = {
        "bench": "clock",
        "period_us": args.period_us,
        "spin_us": args.spin_us,
        "seconds_per_method": n_round * args.rounds * period_s,
        "rounds": args.rounds,
        "load_avg_before": load_before[0],
        "load_avg_after": os.getloadavg()[0],
        "ours": ours,
    }
    print(
        f"ours:       median {ours['median_us']:.1f} p99 {ours['p99_us']:.1f} p99.9 "
        f"{ours['p999_us']:.1f} max {ours['max_us']:.1f} us; missed {overruns}/{cycles} "
        f"({ours['missed_pct']:.3f} %)"
    )
    if ct_parts:
        ct = merge_histograms(ct_parts)
        ct.pop("histogram")
        result["cyclictest"] = ct
        ratio = ours["p99_us"] / ct["p99_us"] if ct["p99_us"] not in (None, 0) else None
        result["ratio_p99_ours_over_cyclictest"] = ratio
        p99s = "n/a" if ct["p99_us"] is None else f"{ct['p99_us']:.0f}"
        med = "n/a" if ct["median_us"] is None else f"{ct['median_us']:.0f}"
        p999 = "n/a" if ct["p999_us"] is None else f"{ct['p999_us']:.0f}"
        print(f"cyclictest: median {med} p99 {p99s} p99.9 {p999} max {ct['max_us']:.0f} us (1 us buckets)")
        print(f"ratio p99 ours / cyclictest: {ratio:.2f}" if ratio else "ratio: n/a")
    else:
        result["cyclictest"] = None
        result["cyclictest_skipped"] = ct_msg
        ratio = None
    result["targets"] = {
        "p99_le_100us": ours["p99_us"] <= 100.0,
        "p99_le_2x_cyclictest": None if ratio is None else ratio <= 2.0,
        "missed_le_0.1pct": ours["missed_pct"] <= 0.1,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
