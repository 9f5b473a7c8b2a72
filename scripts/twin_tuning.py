"""Tune on the twin, deploy on the robot (issue 18, point 4): gains tuned on the plant that
`hil identify` found work on the true robot about as well as gains tuned on the true robot.

The true robot is the emulated one of scripts/identify_validation.py (rod forearms, actuator
inertia +30 %, 150 g, friction, a 0.5 ms current-loop lag, encoder noise). Steps:
1. excitation runs (the multisine, TVF-RISE) on the true plant, direct loop; identification
   from Table 1 and the default plant options;
2. `hil tune`'s staged TVF-RISE procedure (section 5.3.2), the same budget and sampler seed, on
   three plants: the identified twin, the truth, and Table 1's default plant (no identification);
3. each tuned gain set, and Table 2's, run on the TRUE plant on held-out seeds of the measurement
   noise: RMSE_x of each, and the twin's against the truth's.

    PYTHONPATH=. python scripts/twin_tuning.py [--trials 80] [--seeds 5]

The tunes run in one worker each (deterministic). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from identify_validation import SENSOR, TABLE1, TRUE_PARAMS, TRUE_PLANT, direct_excitation

from hil.robot.model import DeltaParams
from hil.robot.plant import PlantOptions
from hil.science import identify as idf
from hil.science import tune as tn

ACCEL_G = 7.5  # scenario 2's speed, with the true robot's 150 g
PLANT_KEYS = ("forearm", "viscous_nms", "coulomb_nm", "current_loop_lag_s")


def scenario(params: DeltaParams, plant: dict, seed: int) -> tn.Scenario:
    """A tuning scenario on the plant (params, plant options): 7.5 G, the plant's payload."""
    defaults = DeltaParams()
    extra = {
        f.name: getattr(params, f.name)
        for f in dataclasses.fields(DeltaParams)
        if f.name not in ("payload_kg", "forearm_elbow_share")
        and getattr(params, f.name) != getattr(defaults, f.name)
    }
    return tn.Scenario(
        ACCEL_G,
        params.payload_kg,
        forearm_elbow_share=params.forearm_elbow_share,
        params=extra,
        plant={**plant, **SENSOR},
        seed=seed,
    )


def plant_dict(po: PlantOptions) -> dict:
    out = {}
    for k in PLANT_KEYS:
        v = getattr(po, k)
        out[k] = list(v) if isinstance(v, tuple) else v
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=80, help="tuning budget per plant")
    ap.add_argument("--seeds", type=int, default=5, help="held-out noise seeds of the evaluation")
    args = ap.parse_args()
    t0 = time.perf_counter()

    runs = [idf.Run(direct_excitation(seed, periods=2), 1e-3, f"excite-{seed}") for seed in (5, 6)]
    found = idf.identify(runs, TABLE1, PlantOptions())
    plants = {
        "twin": (found.params, plant_dict(found.plant_options)),
        "truth": (TRUE_PARAMS, {k: TRUE_PLANT[k] for k in PLANT_KEYS}),
        "table1": (TABLE1.with_payload(0.0), {}),  # what a user without identification tunes on
    }
    tuned: dict[str, dict] = {"table2": tn.table2_gains("tvf_rise")}
    with tempfile.TemporaryDirectory(prefix="twin-tune-") as tmp:
        for name, (params, plant) in plants.items():
            opts = tn.TuneOptions(
                "tvf_rise", scenario=f"on-{name}", scenarios=(scenario(params, plant, 0),), trials=args.trials
            )
            doc = tn.tune(opts, Path(tmp) / name, workers=1, progress=False, figures=False)
            tuned[name] = doc["best"]["gains"]
            print(f"tuned on {name}: RMSE_x {doc['best']['rmse_x_mm']:.4f} mm on its own plant")
    truth_params, truth_plant = plants["truth"]
    results: dict[str, float | None] = {}
    failures: dict[str, str] = {}
    for name, gains in tuned.items():
        rmse = []
        for seed in range(101, 101 + args.seeds):
            r = tn.evaluate("tvf_rise", gains, scenario(truth_params, truth_plant, seed))
            if r.get("failed"):  # a result too: these gains do not hold the true robot
                failures[name] = str(r.get("reason"))
                break
            rmse.append(r["rmse_x_mm"])
        results[name] = statistics.mean(rmse) if name not in failures else None
        text = f"RMSE_x {results[name]:.4f} mm" if name not in failures else f"FAILS: {failures[name][:160]}"
        print(f"gains tuned on {name:6s} -> on the true robot: {text}")

    def ratio(name: str) -> float | None:
        v = results.get(name)
        return None if v is None or not results["truth"] else round(v / results["truth"], 4)

    out = {
        "trials": args.trials,
        "seeds": args.seeds,
        "rmse_x_mm_on_truth": {k: (round(v, 5) if v is not None else None) for k, v in results.items()},
        "fails_on_truth": failures,
        "twin_over_truth": ratio("twin"),
        "table1_over_truth": ratio("table1"),
        "table2_over_truth": ratio("table2"),
        "identified": {k: found.parameters[k]["value"] for k in ("actuator_inertia_kgm2", "payload_kg")},
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
