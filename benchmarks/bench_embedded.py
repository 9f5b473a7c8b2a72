"""Whether the emulator in the master's process (rig `target = "embedded"`, realtime) holds a
run: its thread (the old way) against the loop pumping it right after each SYNC (the way the
runner does it now, `hil.rig.runner._pumped`), measured in the same invocation.

    python benchmarks/bench_embedded.py [--runs 5] [--cycles 2] [--configs demo,embedded]

Configs:
- `demo`: what `hil demo --embedded` runs (its table, hil.commands.demo.demo_table: telemetry
  on, feedback_loss_cycles 10) with the dashboard recording it (`hil dashboard --save`, its
  own process, subscribed before the run), as a user runs it;
- `embedded`: `configs/embedded.toml` as shipped (telemetry on through its relay process, no
  subscriber; the supervisor's default feedback_loss_cycles 3), as `hil run --config` does.

Variants: `thread` (the emulator's own thread answers every SYNC: `_pumped` patched back to
lockstep-only for the run, nothing else changed) and `pumped`. Per config and variant:
completed runs, stops per minute of loop, samples missing (not fresh) per cycle, the loop's
read time (SYNC -> samples in) and lateness. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.commands import demo
from hil.data import runlog
from hil.ports import free_tcp_port
from hil.rig import rigconfig
from hil.rig import runner as rig

ROOT = Path(__file__).resolve().parents[1]
PERIOD_S = 1e-3


def config(name: str, cycles: int, out: Path, zenoh_port: int) -> rigconfig.RigConfig:
    if name == "demo":
        args = argparse.Namespace(
            scenario="nominal", lockstep=False, controller="tvf_rise", cycles=cycles,
            no_dashboard=False, zenoh_port=zenoh_port, out=str(out),
        )  # fmt: skip
        return rigconfig.build(demo.demo_table(args, "virtual"), source="bench_embedded demo")
    cfg = rigconfig.load(ROOT / "configs" / "embedded.toml")
    traj = cfg.trajectory.__class__(**{**cfg.trajectory.__dict__, "cycles": cycles})
    tel = cfg.telemetry.__class__(**{**cfg.telemetry.__dict__, "listen": [f"tcp/127.0.0.1:{zenoh_port}"]})
    return cfg.replace(trajectory=traj, telemetry=tel)


def one_run(name: str, variant: str, cycles: int, out: Path, tag: str) -> dict[str, Any]:
    port = free_tcp_port()
    cfg = config(name, cycles, out, port)
    dash = None
    if name == "demo":
        cmd = [
            sys.executable, "-m", "hil", "dashboard", "--rig", cfg.rig.name, "--connect-zenoh",
            f"tcp/127.0.0.1:{port}", "--save", str(out / f"{tag}.rrd"), "--quiet",
        ]  # fmt: skip
        dash = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    saved = rig._pumped
    if variant == "thread":
        rig._pumped = lambda c: c.rig.target == "embedded" and c.loop.mode == "lockstep"
    try:
        o = rig.run_rig(
            cfg, out_dir=out, run_id=tag, log=lambda _m: None,
            wait_for_subscriber_s=15.0 if dash is not None else 0.0,
        )  # fmt: skip
    finally:
        rig._pumped = saved
        if dash is not None:
            dash.terminate()
            try:
                dash.wait(30)
            except subprocess.TimeoutExpired:
                dash.kill()
                dash.wait()
    rec, _meta = runlog.read_run(o.record_path)
    fresh = rec["fresh_mask"]
    return {
        "end": o.result.end_reason,
        "completed": o.result.end_reason == "completed",
        "cycles": len(rec),
        "samples_missing": int(sum(3 - bin(int(f)).count("1") for f in fresh)),
        "read_us": rec["read_s"] * 1e6,
        "lateness_us": rec["lateness_s"] * 1e6,
    }


def summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    cycles = sum(r["cycles"] for r in runs)
    read = np.concatenate([r["read_us"] for r in runs])
    late = np.concatenate([r["lateness_us"] for r in runs])
    stops = sum(not r["completed"] for r in runs)
    return {
        "runs": len(runs),
        "completed": sum(r["completed"] for r in runs),
        "cycles": cycles,
        "stops_per_minute_of_loop": 60.0 * stops / (cycles * PERIOD_S) if cycles else None,
        "samples_missing_per_1000_cycles": 1000.0 * sum(r["samples_missing"] for r in runs) / cycles,
        "cycles_per_run": [r["cycles"] for r in runs],
        "read_us": {"median": float(np.median(read)), "p99": float(np.percentile(read, 99))},
        "lateness_us": {"median": float(np.median(late)), "p99": float(np.percentile(late, 99))},
        "stops": sorted({r["end"][:90] for r in runs if not r["completed"]}),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5, help="runs per config and variant")
    ap.add_argument("--cycles", type=int, default=2, help="pick-and-place cycles per run")
    ap.add_argument("--configs", default="demo,embedded")
    ap.add_argument("--variants", default="thread,pumped")
    args = ap.parse_args()
    names = [c for c in args.configs.split(",") if c]
    variants = [v for v in args.variants.split(",") if v]
    if not set(names) <= {"demo", "embedded"} or not set(variants) <= {"thread", "pumped"}:
        ap.error("configs: demo, embedded; variants: thread, pumped")
    up = os.getloadavg()
    print(f"load average before: {up[0]:.2f} {up[1]:.2f} {up[2]:.2f}", flush=True)
    result: dict[str, Any] = {"bench": "embedded", "runs_per_case": args.runs, "cycles": args.cycles}
    with tempfile.TemporaryDirectory(prefix="bench-embedded-") as tmp:
        out = Path(tmp)
        # interleaved (run i of every case, then run i+1): a change of the machine's load
        # hits every case alike
        runs: dict[tuple[str, str], list[dict[str, Any]]] = {(n, v): [] for n in names for v in variants}
        for i in range(args.runs):
            for n in names:
                for v in variants:
                    t0 = time.monotonic()
                    r = one_run(n, v, args.cycles, out, f"{n}-{v}-{i}-{os.getpid()}")
                    runs[(n, v)].append(r)
                    print(
                        f"{n:8s} {v:6s} run {i + 1}: {r['end'][:70]}, {r['cycles']} cycles, "
                        f"{r['samples_missing']} samples missing ({time.monotonic() - t0:.0f} s)",
                        flush=True,
                    )
        for (n, v), rs in runs.items():
            s = summary(rs)
            result[f"{n}_{v}"] = s
            print(
                f"{n:8s} {v:6s}: completed {s['completed']}/{s['runs']}, stops/min "
                f"{s['stops_per_minute_of_loop']:.2f}, samples missing per 1000 cycles "
                f"{s['samples_missing_per_1000_cycles']:.1f}, read median {s['read_us']['median']:.0f} "
                f"p99 {s['read_us']['p99']:.0f} us, lateness p99 {s['lateness_us']['p99']:.0f} us",
                flush=True,
            )
    for n in names:
        if "thread" in variants and "pumped" in variants:
            a, b = result[f"{n}_thread"], result[f"{n}_pumped"]
            result[f"{n}_completed_pumped_vs_thread"] = [b["completed"], a["completed"]]
            result[f"{n}_read_p99_ratio_pumped_over_thread"] = b["read_us"]["p99"] / a["read_us"]["p99"]
    up = os.getloadavg()
    result["load_average_after"] = [round(x, 2) for x in up]
    result["median_cycles_per_run"] = statistics.median(
        c for k, s in result.items() if isinstance(s, dict) for c in s.get("cycles_per_run", [])
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
