"""hil experiment fair and the sensitivity map, at tiny sizes."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from hil.science import fair, sensitivity
from hil.science.tune import SCENARIOS, Scenario, evaluate, table2_gains


def test_bootstrap_ci_brackets_the_mean_and_shrinks_with_n() -> None:
    rng = np.random.default_rng(1)
    small = rng.normal(5.0, 2.0, 10)
    big = rng.normal(5.0, 2.0, 400)
    lo, hi = fair.bootstrap_ci(small)
    assert lo < small.mean() < hi
    lo2, hi2 = fair.bootstrap_ci(big)
    assert hi2 - lo2 < hi - lo
    assert lo2 < 5.0 < hi2


def test_held_out_grid_and_bad_options() -> None:
    opts = fair.FairOptions(
        accels_g=(3.0, 6.0), payloads_kg=(0.0,), z_m=(-0.4, -0.42), plants=("lumped", "rod")
    )
    cases = fair.held_out_cases(opts)
    assert len(cases) == 8 and {c["plant"] for c in cases} == {"lumped", "rod"}
    with pytest.raises(fair.FairError, match="plant"):
        fair.FairOptions(plants=("beam",))
    with pytest.raises(fair.FairError, match="budget"):
        fair.FairOptions(budget_trials=1)


def test_seeds_change_noise_and_pose_the_same_for_both_controllers() -> None:
    case = {"accel_g": 6.0, "payload_kg": 0.1, "z_m": -0.4, "plant": "lumped"}
    a, b = fair._case_scenario(case, 0, 1), fair._case_scenario(case, 1, 1)
    assert a.seed != b.seed and a.q0_offset_rad != b.q0_offset_rad
    assert abs(a.q0_offset_rad) <= fair.OFFSET_RAD
    ra = evaluate("rise", table2_gains("rise"), a)
    rb = evaluate("rise", table2_gains("rise"), b)
    assert ra["rmse_x_mm"] != rb["rmse_x_mm"]


def test_rod_forearms_change_the_run() -> None:
    sc = SCENARIOS["payload_high_speed"]
    lumped = evaluate("rise", table2_gains("rise"), sc)
    rod = evaluate("rise", table2_gains("rise"), dataclasses.replace(sc, plant={"forearm": "rod"}))
    assert rod["rmse_x_mm"] != pytest.approx(lumped["rmse_x_mm"], rel=1e-6)


def test_extra_transport_delay_makes_tracking_worse() -> None:
    sc = Scenario(2.5, 0.0)
    r0 = evaluate("rise", table2_gains("rise"), sc)
    r1 = evaluate("rise", table2_gains("rise"), dataclasses.replace(sc, extra_delay_cycles=1))
    assert r1["rmse_x_mm"] > r0["rmse_x_mm"]


def test_sensitivity_point_matches_direct_runs() -> None:
    p = sensitivity._point(("z_m", -0.42))
    sc = dataclasses.replace(sensitivity.BASE, z_m=-0.42)
    a = evaluate("rise", table2_gains("rise"), sc)["rmse_x_mm"]
    b = evaluate("tvf_rise", table2_gains("tvf_rise"), sc)["rmse_x_mm"]
    assert p["improvement_pct"] == pytest.approx(100 * (a - b) / a)
    d = sensitivity._point(("transport_delay_ms", 1))  # 1 ms: the loop's own period only
    base = sensitivity._point(("z_m", -0.40))
    assert d["improvement_pct"] == pytest.approx(base["improvement_pct"])


def _rows(rise: list[float], tvf: list[float]) -> list[dict]:
    def ctl(rmse: float) -> dict:
        return {
            "rmse_x_mm": rmse,
            "rmse_x_mm_std": 0.0,
            "energy_nm": 1.0,
            "saturated_fraction": 0.0,
            "failed_seeds": 0,
        }

    case = {"accel_g": 3.0, "payload_kg": 0.0, "z_m": -0.4, "plant": "lumped"}
    return [
        {**case, "case": i, "rise": ctl(a), "tvf_rise": ctl(b), "improvement_pct": 100 * (a - b) / a}
        for i, (a, b) in enumerate(zip(rise, tvf, strict=True))
    ]


def test_pooled_interval_holds_the_spread_between_tunes() -> None:
    rng = np.random.default_rng(3)
    rise = list(1.0 + 0.1 * rng.random(12))
    same = [_rows(rise, [0.7 * x for x in rise])] * 3  # three tunes that agree: +30 %
    s = fair.pooled_summary(same)
    assert s["by_tune"] == pytest.approx([30.0] * 3) and s["spread_between_tunes_pct"] == pytest.approx(0.0)
    assert s["mean"] == pytest.approx(30.0)
    # tunes that disagree (+50 %, +30 %, +0 %): the same mean, a wider interval, the spread told
    split = [_rows(rise, [f * x for x in rise]) for f in (0.5, 0.7, 1.0)]
    d = fair.pooled_summary(split)
    assert d["by_tune"] == pytest.approx([50.0, 30.0, 0.0]) and d[
        "spread_between_tunes_pct"
    ] == pytest.approx(50.0)
    assert d["mean"] == pytest.approx(100 * (1 - (0.5 + 0.7 + 1.0) / 3))
    assert d["ci95"][1] - d["ci95"][0] > 5 * (s["ci95"][1] - s["ci95"][0])
    assert d["ci95"][0] < d["mean"] < d["ci95"][1]
    rows = fair.pooled_rows(split)
    assert rows[0]["rise"]["rmse_x_mm_by_tune"] == [rise[0]] * 3
    assert rows[0]["tvf_rise"]["rmse_x_mm"] == pytest.approx(rise[0] * (0.5 + 0.7 + 1.0) / 3)


def test_fair_tiny_writes_results_and_report(tmp_path: Path) -> None:
    opts = fair.FairOptions(
        budget_trials=5,
        accels_g=(6.0,),
        payloads_kg=(0.0, 0.3),
        z_m=(-0.42,),
        plants=("lumped", "rod"),
        seeds=2,
        tunes=2,
        cycles=1,
        workers=1,
        train=(Scenario(2.5, 0.0), Scenario(7.5, 0.225)),
        restarts=1,
        polish=0.0,
    )
    doc = fair.run_fair(opts, tmp_path, progress=False, sensitivity=False)
    got = json.loads((tmp_path / "results.json").read_text())
    assert got["budget_trials"] == 5 and len(got["train"]) == 2 and got["tunes"] == 2
    for k in ("budget_trials", "train", "held_out", "improvement_pct", "table2"):
        assert k in got
    assert len(got["held_out"]) == 4 and len(got["held_out_by_tune"]) == 2
    for i, r in enumerate(got["held_out"]):
        assert {"accel_g", "payload_kg", "z_m", "plant", "rise", "tvf_rise", "improvement_pct"} <= set(r)
        x, y = r["rise"]["rmse_x_mm"], r["tvf_rise"]["rmse_x_mm"]
        assert r["improvement_pct"] == pytest.approx(100 * (x - y) / x)
        by = [t[i]["rise"]["rmse_x_mm"] for t in got["held_out_by_tune"]]
        assert x == pytest.approx(np.mean(by)) and r["rise"]["rmse_x_mm_by_tune"] == by
    imp = [r["improvement_pct"] for r in got["held_out"]]
    assert got["improvement_pct"]["mean"] == pytest.approx(np.mean(imp))
    lo, hi = got["improvement_pct"]["ci95"]
    assert lo <= np.mean(imp) <= hi
    assert len(got["improvement_pct"]["by_tune"]) == 2
    # each tune with the same budget on the same training set, its own sampler seed
    for c in ("rise", "tvf_rise"):
        for r in range(2):
            t = json.loads((tmp_path / f"tune_{c}_seed{r}" / "tune.json").read_text())
            assert t["trials"] == 5 and t["scenario"] == "train" and len(t["scenario_def"]) == 2
        assert [x["sampler_seed"] for x in got["tuned"][c]] == [0, 1]
    assert any(got["tuned"][c][0]["gains"] != got["tuned"][c][1]["gains"] for c in ("rise", "tvf_rise"))
    # the tuned gains are the ones evaluated: re-run one held-out case with tune 1's gains
    case = got["held_out_by_tune"][1][0]
    g1 = doc["tuned"]["rise"][1]["gains"]
    r0 = evaluate("rise", g1, fair._case_scenario(case, 0, 1))
    r1 = evaluate("rise", g1, fair._case_scenario(case, 1, 1))
    assert case["rise"]["rmse_x_mm"] == pytest.approx((r0["rmse_x_mm"] + r1["rmse_x_mm"]) / 2)
    lin = got["ablation"]
    assert lin["law"] == "tvf_rise" and lin["set"] == {"eps1": 1.0, "eps2": 1.0}
    assert all(g["eps1"] == 1.0 and g["eps2"] == 1.0 for g in lin["gains"])
    for k, g in enumerate(doc["tuned"]["tvf_rise"]):
        assert lin["tuned_already"][k] == (g["gains"]["eps1"] == 1.0 and g["gains"]["eps2"] == 1.0)
    # the interval holds the seeds as well; per axis, each value its own interval
    assert "seed" in got["improvement_pct"]["ci_method"] and got["improvement_pct"]["ci_width"] > 0
    assert {c["value"] for c in got["by_axis"]["payload_kg"]} == {0.0, 0.3}
    for law in ("rise", "tvf_rise"):
        assert len(got["convergence"][law]["held_out_rmse_x_mm_by_tune"]) == 2
    assert [r["z_m"] for r in got["scenario2"]["rows"]] == list(fair.SCENARIO2_Z)
    text = (tmp_path / "report.md").read_text()
    assert "95 % CI" in text and "Table 2" in text and "| alpha1 |" in text
    assert "rise tune 1" in text and "spread between tunes" in text and "Scenario 2" in text
    assert not list(tmp_path.glob("*.tmp*"))  # written atomically, no temp file left


def test_cli_tunes_flag_reaches_the_options(tmp_path: Path, capsys) -> None:
    from hil import cli

    assert (
        cli.main(["experiment", "fair", "--quick", "--no-progress", "--tunes", "0", "--out", str(tmp_path)])
        == 2
    )
    assert "tunes = 0: an integer in [1, 20]" in capsys.readouterr().err


def test_sensitivity_map_of_any_pair(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setattr(sensitivity, "AXES", {"z_m": ("m", [-0.40, -0.42])})
    doc = sensitivity.run_sensitivity(1, ("rise", "pd"))
    assert doc["controllers"] == ["rise", "pd"] and set(doc["gains"]) == {"rise", "pd"}
    pts = doc["axes"]["z_m"]["points"]
    assert [p["rise"] is not None for p in pts] == [True, True] and "pd" in pts[0]
    sensitivity.plot_sensitivity(doc, tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 0
