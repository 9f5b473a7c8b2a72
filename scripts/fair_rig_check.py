"""The ranking of `hil experiment fair` on the lockstep CAN rig: every tune's gains of both laws
(from a fair's results.json) run as whole `run_rig` runs (master, CANopen PDOs on a python-can
virtual bus, emulated CiA 402 drives, the plant; approach, settle, track, hold) on a few cases,
beside the same gains on the direct loop. The two loops differ in their plan (the rig approaches
and settles, the direct loop holds), the wire's torque quantum and the record, so the RMSE_x
differ; the question is whether the ranking (the sign of the improvement, per tune pair and
on the mean over the tunes) is the same. The tunes themselves ran on the direct loop.

    PYTHONPATH=. python scripts/fair_rig_check.py /tmp/fair/results.json [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.data import metrics, runlog
from hil.data.record import RUN_STATE_TRACK
from hil.rig import rigconfig
from hil.rig import runner as rig
from hil.science.tune import Scenario, evaluate

CASES = (
    {"accel_g": 7.5, "payload_kg": 0.225, "z_m": -0.40},  # scenario 2
    {"accel_g": 9.0, "payload_kg": 0.30, "z_m": -0.44},  # the hardest held-out corner
    {"accel_g": 3.5, "payload_kg": 0.0, "z_m": -0.38},  # the easiest
)


def rig_rmse(spec: str, gains: dict, case: dict, out: Path) -> float | None:
    table = {
        "rig": {"name": "fair-rig-check", "target": "embedded"},
        "loop": {"mode": "lockstep"},
        "can": {"interface": "virtual", "channel": f"fair-rig-{os.getpid()}-{time.monotonic_ns()}"},
        "controller": {"kind": spec, "gains": dict(gains)},
        "trajectory": {"accel_g": case["accel_g"], "z_m": case["z_m"], "cycles": 2},
        "robot": {"payload_kg": case["payload_kg"]},
        "telemetry": {"enabled": False},
    }
    cfg = rigconfig.build(table, source="fair rig check", base_dir=Path.cwd())
    res = rig.run_rig(cfg, out_dir=out, log=lambda _m: None, install_signals=False)
    if res.result.end_reason != "completed":
        return None
    rows, _ = runlog.read_run(res.record_path)
    return float(metrics.rmse_x_mm(rows[rows["run_state"] == RUN_STATE_TRACK]["e_x"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results")
    ap.add_argument("--out", help="where to write rig_check.json (default: beside results.json)")
    args = ap.parse_args()
    doc = json.loads(Path(args.results).read_text())
    la, lb = doc["a"], doc["b"]
    specs = doc["controllers"]
    out = Path(args.out or Path(args.results).parent)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in CASES:
            row: dict = {**case}
            for loop in ("rig", "direct"):
                for law in (la, lb):
                    vals = []
                    for t in doc["tuned"][law]:
                        if loop == "rig":
                            vals.append(rig_rmse(specs[law], t["gains"], case, Path(tmp)))
                        else:
                            sc = Scenario(
                                case["accel_g"], case["payload_kg"], z_m=case["z_m"], cycles=2, hold_s=0.5
                            )
                            r = evaluate(specs[law], t["gains"], sc)
                            vals.append(None if r.get("failed") else r["rmse_x_mm"])
                    row[f"{loop}_{law}"] = vals
                a, b = row[f"{loop}_{la}"], row[f"{loop}_{lb}"]
                pairs = [
                    None if x is None or y is None else 100 * (x - y) / x for x, y in zip(a, b, strict=True)
                ]
                row[f"{loop}_improvement_by_tune_pair"] = pairs
                ok = None not in a and None not in b
                row[f"{loop}_improvement_pct"] = 100 * (np.mean(a) - np.mean(b)) / np.mean(a) if ok else None
            same = [
                x is not None and y is not None and (x > 0) == (y > 0)
                for x, y in zip(
                    row["rig_improvement_by_tune_pair"], row["direct_improvement_by_tune_pair"], strict=True
                )
            ]
            row["same_ranking_per_tune_pair"] = same
            print(
                f"{case}: rig {row['rig_improvement_pct']:+.1f} % (pairs "
                + ", ".join(f"{x:+.1f}" for x in row["rig_improvement_by_tune_pair"] if x is not None)
                + f"), direct {row['direct_improvement_pct']:+.1f} % (pairs "
                + ", ".join(f"{x:+.1f}" for x in row["direct_improvement_by_tune_pair"] if x is not None)
                + f"); same sign in {sum(same)} of {len(same)} tune pairs",
                flush=True,
            )
            rows.append(row)
    (out / "rig_check.json").write_text(json.dumps({"a": la, "b": lb, "rows": rows}, indent=1, default=float))


if __name__ == "__main__":
    main()
