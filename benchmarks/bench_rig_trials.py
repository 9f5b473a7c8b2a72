"""Benchmark of a tuning trial on the lockstep CAN rig: as a job of a live rig (`hil serve`,
`hil.rig.serve_trials.ServeEvaluator`: the robot brought up once, each trial from rest, its
status asked over the control plane) against the baseline, a whole `run_rig` per trial
(`hil.science.tune.rig_evaluator`: bring-up, approach, settle, track, ramp-down, disable), and
the direct loop's trial of the same case for scale. The same case and gains for all: scenario 2
(7.5 G, 225 g on the emulated plate and in the model, z = -0.40 m), one pick-and-place cycle,
Table 2's gains.

    python benchmarks/bench_rig_trials.py [--trials 20] [--controller rise]

Run it alone (2 vCPUs: anything else running skews the figures). Prints the medians, the ratio
run_rig / job, the spread of the job trials' RMSE_x (the same gains every time: what a trial
from the hold law's rest adds), and one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--controller", default="rise", choices=["rise", "tvf_rise"])
    args = ap.parse_args()

    from hil.ports import free_tcp_port
    from hil.rig.serve_trials import ServeEvaluator, ServeTarget
    from hil.science import fair
    from hil.science.tune import Scenario, evaluate, rig_evaluator, table2_gains

    case = {"accel_g": 7.5, "payload_kg": 0.225, "z_m": -0.40}
    g = table2_gains(args.controller)
    out = Path(tempfile.mkdtemp(prefix="bench-rig-trials-"))
    sc = Scenario(case["accel_g"], case["payload_kg"], z_m=case["z_m"], cycles=1)

    evaluate(args.controller, g, sc)  # compiled and cached before timing
    direct = []
    for _ in range(args.trials):
        t0 = time.perf_counter()
        evaluate(args.controller, g, sc)
        direct.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    ev = ServeEvaluator(
        ServeTarget(
            config=str(fair.rig_case_config(case, out / "serve.toml", 1, serve_port=free_tcp_port()))
        ),
        out / "serve",
    )
    start_s = time.perf_counter() - t0
    job, job_rmse = [], []
    try:
        ev(args.controller, g)  # the first job loads the law's record layout: not timed
        for _ in range(args.trials):
            t0 = time.perf_counter()
            r = ev(args.controller, g)
            job.append(time.perf_counter() - t0)
            job_rmse.append(r["rmse_x_mm"])
    finally:
        ev.close()

    rig_ev, _ = rig_evaluator(str(fair.rig_case_config(case, out / "run.toml", 1)), out / "run", 120.0)
    rig_ev(args.controller, g, ())
    run, run_rmse = [], []
    for _ in range(args.trials):
        t0 = time.perf_counter()
        r = rig_ev(args.controller, g, ())
        run.append(time.perf_counter() - t0)
        run_rmse.append(r["rmse_x_mm"])

    med = {k: statistics.median(v) for k, v in (("direct", direct), ("job", job), ("run_rig", run))}
    spread = 100 * (max(job_rmse) - min(job_rmse)) / min(job_rmse)
    print(f"trial of {args.controller} at scenario 2, {args.trials} trials each (median wall time):")
    print(f"  direct loop:               {1e3 * med['direct']:8.1f} ms")
    print(f"  job of a hil serve:        {1e3 * med['job']:8.1f} ms  (its start-up, once: {start_s:.2f} s)")
    print(f"  a whole run_rig:           {1e3 * med['run_rig']:8.1f} ms")
    print(f"  run_rig / job:             {med['run_rig'] / med['job']:8.2f} x")
    print(
        f"  RMSE_x, job trials:        {min(job_rmse):.5f} .. {max(job_rmse):.5f} mm ({spread:.3f} %); "
        f"run_rig trials: {min(run_rmse):.5f} .. {max(run_rmse):.5f} mm"
    )
    print(
        json.dumps(
            {
                "trials": args.trials,
                "controller": args.controller,
                "median_s": med,
                "serve_start_s": start_s,
                "ratio_run_rig_over_job": med["run_rig"] / med["job"],
                "job_rmse_x_mm": [min(job_rmse), max(job_rmse)],
                "job_rmse_spread_pct": spread,
                "run_rig_rmse_x_mm": [min(run_rmse), max(run_rmse)],
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
