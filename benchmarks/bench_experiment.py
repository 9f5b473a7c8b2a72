"""Direct closed loop real-time factor and the wall time of `hil experiment paper`.

1. Real-time factor of `hil.science.sim.simulate` (TVF-RISE, scenario 2: 225 g at 7.5 G, plus the
   nominal case), median of repeats, against a baseline measured in the same run: the same
   loop in plain numpy, the "plain numpy" loop of the issue (~0.2x real time): the
   bench_model.NumpyDelta plant (RK4, 4 substeps, np.linalg 3x3 solves) and the numpy
   TVF-RISE of bench_controllers, with the same one-period torque delay.
2. Wall time of the whole `hil experiment paper --out TMP` as a user runs it (a fresh
   process: imports, numba cache load, 2 worker processes, figures), median of 3.

Prints one JSON object on its last line. Targets: closed loop >= 20x real time,
`hil experiment paper` <= 30 s.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_controllers import NumpyTVFRISE
from bench_model import NumpyDelta

from hil.control.laws import make_law
from hil.robot.model import DeltaParams
from hil.robot.plant import PlantOptions
from hil.robot.trajectory import PickAndPlace
from hil.science import sim


def _numpy_loop(params: DeltaParams, ref, n_cycles: int) -> tuple[float, float]:
    """Plain numpy loop with the same timing pattern: the NumpyDelta plant of
    bench_model.py (RK4, 4 substeps, np.linalg 3x3 solves), the numpy TVF-RISE, FK for e_x.
    Returns (seconds per simulated second, RMSE_x [mm] over the cycles run)."""
    plant = NumpyDelta(params)
    ctl = NumpyTVFRISE()
    dt, sub = ref.dt_s, 4
    q, qd = ref.q_d[0].copy(), np.zeros(3)
    ctl.reset(ref.q_d[0], ref.qd_d[0], q, qd)
    tau_hold = np.zeros(3)
    e2 = 0.0
    t0 = time.perf_counter()
    for k in range(n_cycles):
        tau = np.clip(ctl.step(ref.q_d[k], ref.qd_d[k], q, qd, dt), -23.0, 23.0)
        q, qd = plant.advance(q, qd, tau_hold, dt / sub, sub)  # [t_k, t_k+1), latched torque
        e = ref.x_d[k] - plant.fk(q)
        e2 += float(e @ e)
        tau_hold = tau
    return (time.perf_counter() - t0) / (n_cycles * dt), 1e3 * (e2 / n_cycles) ** 0.5


def _rtf(params: DeltaParams, accel_g: float, repeats: int) -> tuple[float, int]:
    traj = PickAndPlace(params, accel_g, cycles=2)
    ref, states = sim.hold_then(traj.tabulate(1e-3), 0.5)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sim.simulate(params, ref, make_law("tvf_rise"), PlantOptions(), run_state=states)
        times.append(time.perf_counter() - t0)
    return len(ref) * 1e-3 / statistics.median(times), len(ref)


def main() -> None:
    t0 = time.perf_counter()
    sim.warmup()
    warm_s = time.perf_counter() - t0
    res: dict[str, float] = {"warmup_s": round(warm_s, 3)}
    p2 = DeltaParams(payload_kg=0.225)
    rtf2, n2 = _rtf(p2, 7.5, 7)
    rtf1, _ = _rtf(DeltaParams(), 2.5, 7)
    res["closed_loop_rtf_scenario2"] = round(rtf2, 1)
    res["closed_loop_rtf_nominal"] = round(rtf1, 1)
    res["closed_loop_us_per_cycle"] = round(1e3 / rtf2, 2)
    ref = PickAndPlace(p2, 7.5, cycles=1).tabulate(1e-3)
    slow = statistics.median(_numpy_loop(p2, ref, 300)[0] for _ in range(3))
    res["numpy_loop_rtf"] = round(1.0 / slow, 3)
    res["speedup_vs_numpy_loop"] = round(rtf2 * slow, 1)
    print(f"closed loop: {rtf2:.1f}x real time (scenario 2, {n2} cycles), numpy loop {1 / slow:.3f}x")

    walls = []
    for _ in range(3):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "hil.cli", "experiment", "paper", "--out", tmp, "--no-progress"],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            walls.append(time.perf_counter() - t0)
    res["experiment_paper_wall_s"] = round(statistics.median(walls), 2)
    res["experiment_paper_wall_s_max"] = round(max(walls), 2)
    print(f"hil experiment paper: {statistics.median(walls):.2f} s wall (median of {len(walls)})")
    res["target_rtf"] = 20.0
    res["target_experiment_wall_s"] = 30.0
    print(json.dumps(res))


if __name__ == "__main__":
    main()
