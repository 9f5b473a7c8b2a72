"""How often `hil demo` completes, as a user runs it: N runs of the two-process demo
(sim-target on udp_multicast) and N of `hil demo --embedded`, interleaved, each with its
dashboard recording (the demo's default), each a fresh `hil demo` process.

    python benchmarks/bench_demo.py [--runs 20] [--modes two-process,embedded] [--cycles 3]

Per mode: completed runs (exit 0), the exit codes and end reasons of the others, stops per
minute of loop, and the wall time of a demo. The last line is one JSON object.
Target (issue 12): 19 of 20 in each mode on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_demo(mode: str, cycles: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "hil", "demo", "--out", str(out), "--cycles", str(cycles)]
    cmd += ["--zenoh-port", "0"]
    if mode == "embedded":
        cmd.append("--embedded")
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    end = re.search(r"^end: (.*)$", p.stdout, re.M)
    cyc = re.search(r"missed deadlines: \d+ of (\d+) cycles", p.stdout)
    return {
        "rc": p.returncode,
        "end": end.group(1) if end else (p.stderr.strip().splitlines() or ["?"])[-1],
        "cycles": int(cyc.group(1)) if cyc else 0,
        "wall_s": wall,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--cycles", type=int, default=3, help="pick-and-place cycles (the demo's default)")
    ap.add_argument("--modes", default="two-process,embedded")
    args = ap.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    if not set(modes) <= {"two-process", "embedded"} or args.runs < 1:
        ap.error("modes: two-process, embedded; --runs >= 1")
    la = os.getloadavg()
    print(f"load average before: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}", flush=True)
    res: dict[str, list[dict]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory(prefix="bench-demo-") as tmp:
        for i in range(args.runs):
            for m in modes:
                r = one_demo(m, args.cycles, Path(tmp) / f"{m}-{i}")
                res[m].append(r)
                line = f"{m:11s} run {i + 1:2d}: rc {r['rc']}, {r['end'][:90]} ({r['wall_s']:.0f} s)"
                print(line, flush=True)
    out: dict = {"bench": "demo", "runs": args.runs, "cycles": args.cycles}
    for m, rs in res.items():
        cycles = sum(r["cycles"] for r in rs)
        stops = sum(r["rc"] != 0 for r in rs)
        out[m] = {
            "completed": sum(r["rc"] == 0 for r in rs),
            "runs": len(rs),
            "stops_per_minute_of_loop": 60.0 * stops / (cycles * 1e-3) if cycles else None,
            "failures": [f"rc {r['rc']}: {r['end'][:120]}" for r in rs if r["rc"] != 0],
            "wall_s_median": statistics.median(r["wall_s"] for r in rs),
        }
        print(f"{m}: completed {out[m]['completed']} of {len(rs)}", flush=True)
    la = os.getloadavg()
    out["load_average_after"] = [round(x, 2) for x in la]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
