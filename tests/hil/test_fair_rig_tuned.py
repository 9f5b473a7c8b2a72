"""The fair comparison tuned on the robot (issue 19, point 4) at a tiny budget: every trial of
the rig tunes is a whole run_rig run on a lockstep virtual-CAN rig (its run records are there),
the direct tunes ran none, and the table's ranking is computed from the evaluations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.data import metrics, runlog
from hil.data.record import RUN_STATE_TRACK
from hil.rig import rigconfig
from hil.science import fair


def _rig_rmse(path: Path) -> float:
    rows, _ = runlog.read_run(path)
    return float(metrics.rmse_x_mm(rows[rows["run_state"] == RUN_STATE_TRACK]["e_x"]))


def test_rig_case_config_puts_the_payload_on_the_emulated_plate(tmp_path: Path) -> None:
    p = fair.rig_case_config({"accel_g": 9.0, "payload_kg": 0.3, "z_m": -0.44}, tmp_path / "c.toml", 1)
    cfg = rigconfig.load(p)
    assert cfg.loop.mode == "lockstep" and cfg.rig.target == "embedded" and cfg.can.interface == "virtual"
    assert cfg.emulator.payload_kg == cfg.robot.payload_kg == 0.3  # the plant carries it, not only the model
    assert (cfg.trajectory.accel_g, cfg.trajectory.z_m, cfg.trajectory.cycles) == (9.0, -0.44, 1)
    other = rigconfig.load(
        fair.rig_case_config({"accel_g": 9.0, "payload_kg": 0.3, "z_m": -0.44}, tmp_path / "d.toml", 1)
    )
    assert other.can.channel != cfg.can.channel


def test_tuning_trials_run_on_the_lockstep_rig(tmp_path: Path) -> None:
    case = {"accel_g": 3.5, "payload_kg": 0.0, "z_m": -0.38}
    opts = fair.RigTunedOptions(
        cases=(case,), trials=5, restarts=1, polish=0.0, final_polish=0, direct_seeds=(), trials_as="run"
    )
    doc = fair.run_rig_tuned(opts, tmp_path, progress=False)
    assert json.loads((tmp_path / "rig_tuned.json").read_text())["rows"] == json.loads(
        json.dumps(doc["rows"])
    )
    row = doc["rows"][0]
    for law, extra in (("rise", 1), ("tvf_rise", 3)):  # + the baseline run (+ tvf_rise's two step-4 runs)
        rig = json.loads((tmp_path / "case0" / f"rig_{law}" / "tune.json").read_text())
        assert rig["trials"] == 5 and rig["scenario"].startswith("config:")
        records = sorted((tmp_path / "case0" / f"rig_{law}" / "runs").glob("*.parquet"))
        assert len(records) == rig["trials"] + extra
        # the tune's best is one of those rig runs, computed from its record
        assert min(abs(_rig_rmse(p) - rig["best"]["rmse_x_mm"]) for p in records) < 1e-9
        assert not (tmp_path / "case0" / f"direct_{law}" / "runs").exists()  # the direct loop: no rig
        assert row[f"rig_tuned_{law}"]["gains"] == rig["best"]["gains"]
    for where in ("direct", "rig"):
        for loop in ("direct", "rig"):
            a = row[f"{where}_tuned_rise"][f"rmse_x_mm_{loop}"]
            b = row[f"{where}_tuned_tvf_rise"][f"rmse_x_mm_{loop}"]
            got = row[f"{where}_tuned_on_{loop}_improvement_pct"]
            assert got is None if None in (a, b) else got == pytest.approx(100 * (a - b) / a)
    d, r = row["direct_tuned_on_direct_improvement_pct"], row["rig_tuned_on_rig_improvement_pct"]
    assert row["same_ranking"] == (d is not None and r is not None and (d > 0) == (r > 0))
    alike = [
        (row[f"{w}_tuned_on_direct_improvement_pct"], row[f"{w}_tuned_on_rig_improvement_pct"])
        for w in ("direct", "rig")
    ]
    assert row["loops_rank_each_pair_alike"] == all(
        x is not None and y is not None and (x > 0) == (y > 0) for x, y in alike
    )
    assert doc["mean_rig_tuned_on_rig_pct"] == (None if r is None else pytest.approx(np.mean([r])))
    with pytest.raises(fair.FairError, match="trials"):
        fair.RigTunedOptions(trials=0)
    with pytest.raises(fair.FairError, match="trials_as"):
        fair.RigTunedOptions(trials_as="both")
    with pytest.raises(fair.FairError, match="repeat the sampler seed"):
        fair.RigTunedOptions(sampler_seed=1, direct_seeds=(1, 2))
    with pytest.raises(fair.FairError, match="keys"):
        fair.RigTunedOptions(cases=({"accel_g": 3.5},))


def test_tuning_trials_run_as_jobs_of_a_lockstep_hil_serve(tmp_path: Path) -> None:
    case = {"accel_g": 3.5, "payload_kg": 0.0, "z_m": -0.38}
    opts = fair.RigTunedOptions(
        cases=(case,), trials=5, restarts=1, polish=0.0, final_polish=0, direct_seeds=(1,)
    )
    doc = fair.run_rig_tuned(opts, tmp_path, progress=False)
    assert doc["trials_as"] == "job" and doc["trials_per_tune"] == 5
    row = doc["rows"][0]
    for law, extra in (("rise", 1), ("tvf_rise", 3)):  # + the baseline (+ tvf_rise's two step-4 runs)
        rig = json.loads((tmp_path / "case0" / f"rig_{law}" / "tune.json").read_text())
        assert rig["trials"] == 5 and rig["scenario"].startswith("serve-config:")
        assert rig["serve"]["trials"] == 5 + extra and rig["serve"]["rig_restarts"] == 0
        # every trial a job of one hil serve (brought up once), each with its own record
        (serve_dir,) = (tmp_path / "case0" / f"rig_{law}" / "serve").glob("serve-*/")
        jobs = [p for p in serve_dir.glob("*-job*.parquet")]
        assert len(jobs) == 5 + extra
        assert min(abs(_rig_rmse(p) - rig["best"]["rmse_x_mm"]) for p in jobs) < 1e-9
        assert row[f"rig_tuned_{law}"]["gains"] == rig["best"]["gains"]
    (other,) = row["direct_other_seeds"]
    assert other["sampler_seed"] == 1
    a, b = other["rmse_x_mm_rise"], other["rmse_x_mm_tvf_rise"]
    assert other["improvement_pct"] == (None if None in (a, b) else pytest.approx(100 * (a - b) / a))
    imps = [
        x for x in (row["direct_tuned_on_direct_improvement_pct"], other["improvement_pct"]) if x is not None
    ]
    assert row["direct_ranking_decided"] == (len(imps) == 2 and len({x > 0 for x in imps}) == 1)


def _doc(seed: int, tunes: dict) -> dict:
    """A run_rig_tuned document of one case: tunes[(loop, law)] = (train objective, RMSE_x)."""
    row = {"accel_g": 7.5, "payload_kg": 0.225, "z_m": -0.4}
    for (loop, law), (obj, rmse) in tunes.items():
        row[f"{loop}_tuned_{law}"] = {"train_objective": obj, f"rmse_x_mm_{loop}": rmse}
    for loop in ("direct", "rig"):
        a, b = (
            row[f"{loop}_tuned_rise"][f"rmse_x_mm_{loop}"],
            row[f"{loop}_tuned_tvf_rise"][f"rmse_x_mm_{loop}"],
        )
        row[f"{loop}_tuned_on_{loop}_improvement_pct"] = 100 * (a - b) / a
    return {"a": "rise", "b": "tvf_rise", "sampler_seed": seed, "rows": [row]}


def test_the_summary_takes_each_loops_best_tune_by_training_objective() -> None:
    docs = [
        # seed 0: rise in its worse basin on both loops (tvf_rise better in this pair)
        _doc(0, {("direct", "rise"): (0.29, 0.27), ("direct", "tvf_rise"): (0.28, 0.26),
                 ("rig", "rise"): (0.30, 0.28), ("rig", "tvf_rise"): (0.28, 0.265)}),
        # seed 1: rise finds the better basin on both loops
        _doc(1, {("direct", "rise"): (0.25, 0.235), ("direct", "tvf_rise"): (0.281, 0.2655),
                 ("rig", "rise"): (0.26, 0.24), ("rig", "tvf_rise"): (0.279, 0.266)}),
    ]  # fmt: skip
    s = fair.rig_tuned_summary(docs)
    (c,) = s["cases"]
    assert c["direct"]["rise"]["best"] == {"sampler_seed": 1, "train_objective": 0.25, "rmse_x_mm": 0.235}
    assert c["direct"]["tvf_rise"]["best"]["sampler_seed"] == 0  # its lower training objective
    assert c["rig"]["tvf_rise"]["best"]["sampler_seed"] == 1
    assert c["direct"]["improvement_pct"] == pytest.approx(100 * (0.235 - 0.26) / 0.235)
    assert c["rig"]["improvement_pct"] == pytest.approx(100 * (0.24 - 0.266) / 0.24)
    assert c["same_ranking"] and s["same_ranking_cases"] == 1 and s["same_ranking_on_mean"]
    assert c["seed_pairs_ranked_alike"] == 2
    assert c["direct"]["rise"]["spread_pct"] == pytest.approx(100 * (0.27 - 0.235) / 0.235)
    assert "| 7.5 | 0.225 | -0.4 | 0.2350 | 0.2600 | -10.6 |" in fair.rig_tuned_summary_markdown(s)
    # a rig best that ranks the other way is not the same ranking
    flipped = [_doc(0, {("direct", "rise"): (0.25, 0.235), ("direct", "tvf_rise"): (0.28, 0.26),
                        ("rig", "rise"): (0.30, 0.28), ("rig", "tvf_rise"): (0.28, 0.265)})]  # fmt: skip
    assert not fair.rig_tuned_summary(flipped)["cases"][0]["same_ranking"]
    with pytest.raises(fair.FairError, match="twice"):
        fair.rig_tuned_summary([docs[0], docs[0]])
    with pytest.raises(fair.FairError, match="no run"):
        fair.rig_tuned_summary([])
