"""Benchmark of `hil tune` on the direct loop.

1. One tuning trial (`hil.science.tune.evaluate`: scenario 2, 7.5 G with 225 g; one
   pick-and-place cycle, go and return, after a 0.2 s hold: 0.90 s of robot time): median wall
   time and real-time factor, against the bare direct loop (`sim.simulate`) of the same run.
   Target: >= 100x real time.
2. A whole tune: `--trials` trials (default 200) of one controller with `--workers` processes
   (default 2) on a fresh SQLite study, the stages' no-improvement rule off so every trial runs.
   Target: <= 60 s wall for 200 trials with 2 workers on a 2-vCPU machine.

    python benchmarks/bench_tune.py [--trials 200] [--workers 2] [--controller rise] [--reps 20]

Prints one JSON object on its last line.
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
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--controller", default="rise", choices=["rise", "tvf_rise"])
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()

    from hil.control.laws import make_law
    from hil.science import sim
    from hil.science import tune as tn

    sim.warmup()
    sc = tn.SCENARIOS["payload_high_speed"]
    params, ref, states = tn._setup(sc)
    robot_s = len(ref) * sc.dt_s
    gains = tn.table2_gains(args.controller)
    t_trial, t_sim = [], []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        r = tn.evaluate(args.controller, gains, sc)
        t_trial.append(time.perf_counter() - t0)
        ctl = make_law(args.controller)
        t0 = time.perf_counter()
        sim.simulate(params, ref, ctl, run_state=states)
        t_sim.append(time.perf_counter() - t0)
    assert not r["failed"]
    trial_s = statistics.median(t_trial)
    sim_s = statistics.median(t_sim)

    with tempfile.TemporaryDirectory(prefix="bench-tune-") as d:
        opts = tn.TuneOptions(args.controller, trials=args.trials, patience=10**6)
        t0 = time.perf_counter()
        doc = tn.tune(opts, d, workers=args.workers, progress=False, figures=False)
        tune_wall = time.perf_counter() - t0
        # the trials the study holds, counted in the storage (complete ones of every stage)
        ran, _best = tn._count_and_best(opts, tn.storage_url(opts, Path(d)))
    out = {
        "bench": "tune",
        "controller": args.controller,
        "trial_robot_s": robot_s,
        "trial_wall_median_s": trial_s,
        "trial_realtime_factor": robot_s / trial_s,
        "simulate_wall_median_s": sim_s,
        "simulate_realtime_factor": robot_s / sim_s,
        "trial_over_simulate": trial_s / sim_s,
        "trial_target_realtime_factor": 100.0,
        "tune_trials_asked": doc["trials"],
        "tune_trials_complete": ran,
        "tune_workers": args.workers,
        "tune_wall_s": tune_wall,
        "tune_s_per_trial": tune_wall / max(1, ran),
        "tune_target_wall_s_for_200": 60.0,
        "best_rmse_x_mm": doc["best"]["rmse_x_mm"] if doc["best"] else None,
        "baseline_rmse_x_mm": doc["baseline"]["rmse_x_mm"],
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
