"""Speed of the plant identification (issue 18: 60 s of 1 kHz records in at most 10 s).

Three 20 s multisine runs of the direct loop (hil.science.sim) on a true plant unlike Table 1
(rod forearms, actuator inertia +30 %, 150 g payload, friction, 0.5 ms current-loop lag,
encoder noise), 60 s of 1 kHz records together, identified by hil.science.identify.identify
with its defaults (both forearm models fitted, the lag searched). Prints one JSON line:
the wall time of the identification alone (the runs are made first), best and median of
`--repeat` identifications.

    PYTHONPATH=. python benchmarks/bench_identify.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from hil.robot.model import DeltaParams
from hil.robot.paths.multisine import Multisine, MultisineOptions
from hil.robot.plant import PlantOptions
from hil.science import identify as idf
from hil.science import sim


def make_controller(kind: str = "tvf_rise"):
    """The one place this benchmark builds a control law (the law API is being reworked)."""
    from hil.control.laws import make_law

    return make_law(kind)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    table1 = DeltaParams()
    truth = DeltaParams(actuator_inertia_kgm2=1.3 * 1.82e-3, payload_kg=0.15)
    runs = []
    for seed in (1, 2, 3):
        ms = MultisineOptions(
            f_min_hz=0.2, f_max_hz=3.0, amplitude_rad=0.2, lines_per_joint=6, period_s=9.0, periods=2,
            fade_s=1.0, phases="random", seed=seed,
        )  # fmt: skip
        ref = Multisine(table1, ms).tabulate(1e-3)  # 2 x 9 s + 2 x 1 s = 20 s
        plant = PlantOptions(
            forearm="rod", viscous_nms=0.05, coulomb_nm=0.1, current_loop_lag_s=5e-4,
            position_noise_counts=2.0, velocity_noise_counts_s=200.0, seed=seed,
        )  # fmt: skip
        rec = sim.simulate(truth, ref, make_controller(), plant)
        runs.append(idf.Run(rec, 1e-3, f"run-{seed}"))
    n = sum(len(r.records) for r in runs)
    times = []
    res = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = idf.identify(runs, table1, PlantOptions())
        times.append(time.perf_counter() - t0)
    print(
        json.dumps(
            {
                "bench": "identify",
                "records_s": n * 1e-3,
                "rows": n,
                "best_s": round(min(times), 3),
                "median_s": round(statistics.median(times), 3),
                "limit_s": 10.0,
                "forearm": res.forearm,
                "equations": res.n_samples,
            }
        )
    )


if __name__ == "__main__":
    main()
