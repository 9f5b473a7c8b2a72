"""hil tune: the staged procedure of section 5.3 on the direct loop, tiny budgets."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import optuna
import pytest

from hil.rig import rigconfig
from hil.science import tune as tn

ROOT = Path(__file__).resolve().parents[2]


def test_stages_follow_the_paper() -> None:
    rise = tn.stages_for("rise")
    assert [s.step for s in rise] == ["5.3.1 (1)", "5.3.1 (2)", "5.3.1 (3)", "5.3.1 (4)"]
    assert rise[0].sets == {"alpha2": 0.0, "beta": 0.0}
    assert set(rise[1].moves) == {"alpha1", "ks"} and set(rise[3].moves) == {"beta"}
    tvf = tn.stages_for("tvf_rise")
    assert tvf[0].sets == {"eps1": 1.0, "eps2": 1.0, "alpha20": 0.0, "beta": 0.0}
    measured = [s for s in tvf if s.measure]  # step 4 and its repeat (6)
    assert [s.name for s in measured] == ["s4", "s6a"]
    assert {(m.gain, m.diagnostic, m.fraction) for m in measured[0].measure} == {
        ("delta1", "e2", 0.5),
        ("delta2", "int_e2", 0.5),
    }
    s5 = next(s for s in tvf if s.name == "s5")
    assert s5.moves["eps1"][:2] == (0.5, 1.0) and s5.moves["eps2"][:2] == (1.0, 1.5)
    assert set(tvf[-1].moves) == {"beta"}
    # a law without a procedure of its own: the generic search over its declared ranges
    pd = tn.stages_for("pd")
    assert [s.name for s in pd] == ["explore", "refine"]
    assert pd[0].moves == {"kp": (1.0, 1e4, True), "kd": (0.01, 100.0, True)}
    with pytest.raises(tn.TuneError, match="unknown controller"):
        tn.stages_for("no_such_law")


def test_budget_shares_add_up() -> None:
    for kind in ("rise", "tvf_rise"):
        for n in (5, 7, 200):
            b = tn._stage_budget(tn.TuneOptions(kind, trials=n), tn.stages_for(kind))
            assert sum(b.values()) == n and min(b.values()) >= 1
    with pytest.raises(tn.TuneError, match="searching stages"):
        tn.TuneOptions("tvf_rise", trials=4)


def test_objective_weighs_chattering_and_saturation() -> None:
    r = {"rmse_x_mm": 2.0, "chatter_nm_s": 300.0, "saturated_fraction": 0.0}
    assert tn.objective_value(r, 300.0) == pytest.approx(2.0 * (1 + tn.W_CHATTER))
    assert tn.objective_value({**r, "saturated_fraction": 0.1}, 300.0) == pytest.approx(
        2.0 * (1 + tn.W_CHATTER + tn.W_SAT * 0.1)
    )
    assert tn.objective_value({**r, "chatter_nm_s": 600.0}, 300.0) > tn.objective_value(r, 300.0)


def test_bad_options_are_named() -> None:
    with pytest.raises(tn.TuneError, match="unknown controller"):
        tn.TuneOptions("no_such_law")
    with pytest.raises(tn.TuneError, match="scenario"):
        tn.TuneOptions("rise", scenario="moon")
    with pytest.raises(tn.TuneError, match="trials"):
        tn.TuneOptions("rise", trials=0)


def test_cli_bad_input_is_an_error_not_a_traceback(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil",
            "tune",
            "--controller",
            "rise",
            "--trials",
            "0",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode != 0
    assert "trials" in r.stderr and "Traceback" not in r.stderr


def test_tune_rise_writes_outputs_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "rise"
    opts = tn.TuneOptions("rise", scenario="nominal", trials=8, patience=100)
    doc = tn.tune(opts, out, progress=False)
    assert doc["trials"] == 8
    assert doc["storage"] == f"sqlite:///{(out / 'study.db').resolve()}"
    for k in ("controller", "scenario", "trials", "storage", "baseline", "best", "stages"):
        assert k in doc
    assert set(doc["baseline"]) >= {"gains", "rmse_x_mm", "energy_nm"}
    assert set(doc["best"]) >= {"gains", "rmse_x_mm", "energy_nm", "saturated_fraction"}
    assert doc["baseline"]["gains"] == tn.table2_gains("rise")
    values = [h["value"] for h in doc["history"] if h["value"] is not None]
    assert doc["best"]["objective"] == pytest.approx(min(values))
    # the best is re-evaluated to the same figures (the direct loop is deterministic)
    again = tn.evaluate("rise", doc["best"]["gains"], tn.SCENARIOS["nominal"])
    assert again["rmse_x_mm"] == pytest.approx(doc["best"]["rmse_x_mm"], rel=1e-12)
    # stage 2 ran with the values step 1 set
    s2 = next(s for s in doc["stages"] if s["name"] == "s2")
    assert s2["start"]["alpha2"] == 0.0 and s2["start"]["beta"] == 0.0
    for name in (
        "tune.json",
        "gains.toml",
        "history.png",
        "stages.png",
        "importance.png",
        "gains_evolution.png",
    ):
        assert (out / name).stat().st_size > 0, name
    # gains.toml loads through the rig config loader, as a config section
    table = tomllib.loads((out / "gains.toml").read_text())
    cfg = rigconfig.build(table)
    assert cfg.controller.kind == "rise"
    for k, v in doc["best"]["gains"].items():
        assert getattr(cfg.controller.gains, k) == pytest.approx(v)
    # resumable: the same study goes on, the earlier trials kept
    first = {(h["stage"], h["number"]): h["value"] for h in doc["history"]}
    doc2 = tn.tune(
        tn.TuneOptions("rise", scenario="nominal", trials=10, patience=100),
        out,
        progress=False,
        figures=False,
    )
    assert doc2["trials"] == 10
    second = {(h["stage"], h["number"]): h["value"] for h in doc2["history"]}
    assert all(second[k] == v for k, v in first.items())
    assert json.loads((out / "tune.json").read_text())["trials"] == 10


def test_tvf_rise_step4_sets_deltas_to_half_the_measured_maxima(tmp_path: Path) -> None:
    out = tmp_path / "tvf"
    opts = tn.TuneOptions("tvf_rise", scenario="nominal", trials=7, patience=100)
    doc = tn.tune(opts, out, progress=False, figures=False)
    s3 = next(s for s in doc["stages"] if s["name"] == "s3")
    s4 = next(s for s in doc["stages"] if s["name"] == "s4")
    # step 4 measures on the best trial so far: the best of step 3, with step 1's eps = 1
    gains = {**tn.table2_gains("tvf_rise"), **s3["start"], **s3["best"]["gains"]}
    res = tn.evaluate("tvf_rise", gains, tn.SCENARIOS["nominal"])
    assert s4["derived"]["delta1"] == pytest.approx(0.5 * res["e2_max"])
    assert s4["derived"]["delta2"] == pytest.approx(0.5 * res["int_e2_max"])
    s5 = next(s for s in doc["stages"] if s["name"] == "s5")
    assert s5["start"]["delta1"] == pytest.approx(s4["derived"]["delta1"])
    storage = tn.open_storage(doc["storage"])
    st = optuna.load_study(study_name=tn._study_name(opts, tn.stages_for("tvf_rise")[4]), storage=storage)
    for t in st.get_trials():
        assert 0.5 <= t.params["eps1"] <= 1.0 and 1.0 <= t.params["eps2"] <= 1.5


def test_journal_storage_url(tmp_path: Path) -> None:
    url = f"journal://{tmp_path / 'j.log'}"
    doc = tn.tune(
        tn.TuneOptions("rise", scenario="nominal", trials=4, storage=url),
        tmp_path,
        progress=False,
        figures=False,
    )
    assert doc["storage"] == url and doc["trials"] == 4 and (tmp_path / "j.log").stat().st_size > 0


def test_bad_storage_is_named(tmp_path: Path) -> None:
    with pytest.raises(tn.TuneError, match="storage"):
        tn.tune(tn.TuneOptions("rise", trials=3, storage="nosuchdb://x"), tmp_path, progress=False)
