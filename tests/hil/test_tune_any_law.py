"""hil tune, fair and their reproducibility for any law: the generic search over a law's
declared gain ranges (the two examples: computed torque in numpy, the super-twisting plugin
with a compiled form), a law's own declared stages (TuningStage, SetFromMeasured), the same
tune and the same fair numbers with 1 and 2 workers. Small budgets."""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path

import pytest

from hil.control.laws import find_law, gain_specs
from hil.rig import rigconfig
from hil.science import fair
from hil.science import tune as tn
from hil.science.tune import Scenario

ROOT = Path(__file__).resolve().parents[2]
ST_SRC = ROOT / "examples" / "plugin_super_twisting" / "src"
CT = f"{ROOT}/examples/laws/computed_torque.py:ComputedTorque"
ST = "hil_super_twisting:SuperTwisting"


@pytest.fixture(autouse=True)
def _plugin_on_path(monkeypatch):
    """The super-twisting example importable as an installed plugin would be (the pool's
    spawned processes get the same sys.path)."""
    monkeypatch.syspath_prepend(str(ST_SRC))


def _in_ranges(spec: str, gains: dict[str, float]) -> None:
    for g in gain_specs(find_law(spec)[0].Gains):
        if g.tunable:
            lo, hi = g.search_range
            assert lo <= gains[g.name] <= hi, (g.name, gains[g.name])


@pytest.mark.parametrize("spec", [ST, CT], ids=["super_twisting", "computed_torque"])
def test_generic_tune_of_an_example_law(tmp_path: Path, spec: str) -> None:
    stages = tn.stages_for(spec)
    assert [s.name for s in stages] == ["explore", "refine"]
    assert [tn.sampler_name(s) for s in stages] == ["TPE", "CMA-ES"]
    law = find_law(spec)[0]
    declared = {g.name for g in gain_specs(law.Gains) if g.tunable}
    assert set(stages[0].moves) == declared
    for g in gain_specs(law.Gains):  # log or linear as the gain declares
        if g.tunable:
            assert stages[0].moves[g.name] == (*g.search_range, g.scale == "log")
    opts = tn.TuneOptions(spec, scenario="nominal", trials=12, patience=100)
    doc = tn.tune(opts, tmp_path, progress=False, figures=False)
    assert doc["trials"] == 12
    assert doc["baseline"]["gains"] == tn.default_gains(spec)
    assert doc["best"]["objective"] <= doc["baseline"]["objective"]  # the start point is a trial
    _in_ranges(spec, doc["best"]["gains"])
    assert {s["sampler"] for s in doc["stages"]} == {"TPE", "CMA-ES"}
    # gains.toml is a config section for that law
    table = tomllib.loads((tmp_path / "gains.toml").read_text())
    cfg = rigconfig.build(table)
    for k, v in doc["best"]["gains"].items():
        assert getattr(cfg.controller.gains, k) == pytest.approx(v)


def test_cli_tunes_a_plugin_law(tmp_path: Path, monkeypatch, capsys) -> None:
    from hil import cli

    assert cli.main(["tune", "--controller", ST, "--scenario", "nominal", "--trials", "8",
                     "--out", str(tmp_path), "--no-progress"]) == 0  # fmt: skip
    assert "tuned:" in capsys.readouterr().out
    assert cli.main(["tune", "--controller", "no_such_law", "--trials", "8", "--out", str(tmp_path)]) == 2
    assert "unknown controller 'no_such_law'" in capsys.readouterr().err


# A law of a user with a procedure of its own: a PD whose second step sets kd from a measured
# maximum (the mechanism of TVF-RISE's step 4).
from hil.control.laws.api import SetFromMeasured, TuningStage  # noqa: E402
from hil.control.laws.pd import PD  # noqa: E402


class StagedPD(PD):
    name = "staged_pd"
    tuning = (
        TuningStage("kp", "1", "kp alone", moves={"kp": (50.0, 5000.0, True)}, share=0.5),
        TuningStage(
            "kd", "2", "kd = 0.1 max |e1dot|", measure=(SetFromMeasured("kd", "e1dot", 0.1, floor=0.01),)
        ),
        TuningStage(
            "both", "3", "both", moves={"kp": (50.0, 5000.0, True), "kd": (0.01, 100.0, True)}, share=0.5
        ),
    )


def test_a_law_runs_its_own_declared_stages(tmp_path: Path) -> None:
    spec = "tests.hil.test_tune_any_law:StagedPD"
    assert [s.name for s in tn.stages_for(spec)] == ["kp", "kd", "both"]
    doc = tn.tune(tn.TuneOptions(spec, scenario="nominal", trials=6, patience=100), tmp_path,
                  progress=False, figures=False)  # fmt: skip
    kp = next(s for s in doc["stages"] if s["name"] == "kp")
    kd = next(s for s in doc["stages"] if s["name"] == "kd")
    gains = {**tn.default_gains(spec), **kp["best"]["gains"]}
    res = tn.evaluate(spec, gains, tn.SCENARIOS["nominal"])
    assert kd["derived"]["kd"] == pytest.approx(max(0.1 * res["e1dot_max"], 0.01))
    both = next(s for s in doc["stages"] if s["name"] == "both")
    assert both["start"] == {} or "kd" not in both["start"]  # kd is searched there, from the derived value
    assert doc["history"][-1]["stage"] == "both"


def _strip(doc):
    """A document without what may differ between two runs of the same options: wall times,
    the worker count, paths of the storage."""
    if isinstance(doc, dict):
        return {
            k: _strip(v)
            for k, v in doc.items()
            if k not in ("wall_time_s", "workers", "storage", "wall_s", "batch_wall_s", "pid")
        }
    if isinstance(doc, list):
        return [_strip(v) for v in doc]
    return doc


def test_tune_is_the_same_with_one_or_two_workers(tmp_path: Path) -> None:
    docs = []
    for w in (1, 2):
        opts = tn.TuneOptions("tvf_rise", scenario="nominal", trials=14, patience=100)
        docs.append(tn.tune(opts, tmp_path / f"w{w}", workers=w, progress=False, figures=False))
    assert docs[1]["workers"] == 2
    assert _strip(docs[0]) == _strip(docs[1])
    a = json.loads((tmp_path / "w1" / "tune.json").read_text())
    b = json.loads((tmp_path / "w2" / "tune.json").read_text())
    assert _strip(a) == _strip(b)


def _tiny(**kw) -> fair.FairOptions:
    base = {
        "budget_trials": 6,
        "accels_g": (6.0,),
        "payloads_kg": (0.0, 0.3),
        "z_m": (-0.42,),
        "plants": ("lumped",),
        "seeds": 2,
        "tunes": 2,
        "cycles": 1,
        "workers": 1,
        "train": (Scenario(2.5, 0.0),),
        "restarts": 1,
        "polish": 0.0,
    }
    return fair.FairOptions(**{**base, **kw})


def test_fair_is_the_same_with_one_or_two_workers(tmp_path: Path) -> None:
    got = []
    for w in (1, 2):
        fair.run_fair(
            _tiny(workers=w, budget_trials=5), tmp_path / f"w{w}", progress=False, sensitivity=False
        )
        got.append(json.loads((tmp_path / f"w{w}" / "results.json").read_text()))
    assert _strip(got[0]) == _strip(got[1])
    for c in ("rise", "tvf_rise"):
        a = json.loads((tmp_path / "w1" / f"tune_{c}_seed1" / "tune.json").read_text())
        b = json.loads((tmp_path / "w2" / f"tune_{c}_seed1" / "tune.json").read_text())
        assert _strip(a) == _strip(b)


def test_fair_compares_two_laws_not_in_the_paper(tmp_path: Path) -> None:
    doc = fair.run_fair(_tiny(controllers=(CT, ST)), tmp_path, progress=False, sensitivity=False)
    assert (doc["a"], doc["b"]) == ("computed_torque", "super_twisting")
    assert doc["controllers"] == {"computed_torque": CT, "super_twisting": ST}
    assert "ablation" not in doc  # no eps1/eps2 among super-twisting's gains
    for r in doc["held_out"]:
        x, y = r["computed_torque"]["rmse_x_mm"], r["super_twisting"]["rmse_x_mm"]
        assert r["improvement_pct"] == pytest.approx(100 * (x - y) / x)
    for c in ("computed_torque", "super_twisting"):
        assert len(doc["tuned"][c]) == 2
        assert (tmp_path / f"tune_{c}_seed0" / "tune.json").exists()
    text = (tmp_path / "report.md").read_text()
    assert "computed_torque vs super_twisting" in text and "| kp |" in text and "| lam |" in text
    with pytest.raises(fair.FairError, match="same name"):
        fair.FairOptions(controllers=("rise", "rise"))
    with pytest.raises(fair.FairError, match="no_such"):
        fair.FairOptions(controllers=("rise", "no_such"))


def test_plugin_path_reaches_spawned_workers(tmp_path: Path) -> None:
    """The pool's processes find a law the parent found through sys.path."""
    assert str(ST_SRC) in sys.path
    with tn.EvalPool(2) as pool:
        got = pool.evaluate_batch([(ST, tn.default_gains(ST), tn.SCENARIOS["nominal"])] * 2)
    assert got[0]["rmse_x_mm"] == got[1]["rmse_x_mm"] > 0


def test_restarts_keep_the_best_and_polish_runs_last(tmp_path: Path) -> None:
    opts = tn.TuneOptions(
        "rise", scenario="nominal", trials=8, patience=100, restarts=2, polish=0.25, sampler_seed=1
    )
    stages = opts.stages()
    assert stages[-1].name == "polish" and tn.sampler_name(stages[-1]) == "CMA-ES"
    assert set(stages[-1].moves) == {"alpha1", "ks", "alpha2", "beta"}
    assert tn._stage_budget(opts, stages)["polish"] == 2  # a quarter of the 8
    doc = tn.tune(opts, tmp_path, progress=False, figures=False)
    assert [r["sampler_seed"] for r in doc["restarts"]] == [2, 3]  # tune 1's own seeds: never tune 0's
    objs = [r["best"]["objective"] for r in doc["restarts"]]
    assert doc["best"]["objective"] == min(objs) and doc["best_restart"] == objs.index(min(objs))
    assert doc["trials"] == 16 and doc["budget_trials"] == 16
    assert doc["stages"][-1]["name"] == "polish" and doc["stages"][-1]["trials"] == 2
    assert json.loads((tmp_path / "tune.json").read_text())["best"] == doc["best"]
    assert (tmp_path / "r0" / "tune.json").exists() and (tmp_path / "r1" / "tune.json").exists()


def test_final_polish_starts_at_the_best_restart_with_small_steps(tmp_path: Path) -> None:
    opts = tn.TuneOptions(
        "rise", scenario="nominal", trials=8, patience=100, restarts=2, final_polish=6, sampler_seed=1
    )
    doc = tn.tune(opts, tmp_path / "a", progress=False, figures=False)
    objs = [r["best"]["objective"] for r in doc["restarts"]]
    top = doc["restarts"][objs.index(min(objs))]["best"]
    assert doc["final_polish"]["start_objective"] == min(objs)
    assert doc["final_polish"]["sampler_seed"] == tn.FINAL_SEED_BASE + 1
    assert doc["best"]["objective"] <= min(objs)
    assert doc["trials"] == doc["budget_trials"] == 2 * 8 + 6
    final = json.loads((tmp_path / "a" / "final" / "tune.json").read_text())
    assert [s["name"] for s in final["stages"]] == ["polish"] and final["trials"] == 6
    assert final["history"][0]["gains"] == top["gains"]  # its first trial: the best restart's gains
    for k, (lo, hi, log) in final["stages"][0]["moves"].items():  # log gains: within REFINE of it
        if log:
            assert lo == pytest.approx(max(lo, top["gains"][k] / tn.REFINE))
            assert hi == pytest.approx(min(hi, top["gains"][k] * tn.REFINE))
            assert lo < top["gains"][k] < hi

    # final_sigma0 is CMA-ES's first step: a tiny one keeps the polish's trials near the start
    def reach(sigma0: float, sub: str) -> float:
        o = tn.TuneOptions(
            "rise", scenario="nominal", trials=8, patience=100, restarts=2, final_polish=6,
            sampler_seed=1, final_sigma0=sigma0,
        )  # fmt: skip
        tn.tune(o, tmp_path / sub, progress=False, figures=False)
        h = json.loads((tmp_path / sub / "final" / "tune.json").read_text())["history"]
        return max(abs(math.log(t["gains"]["alpha1"] / top["gains"]["alpha1"])) for t in h[1:])

    assert reach(0.005, "near") < 0.05 < reach(0.5, "far")
    with pytest.raises(tn.TuneError, match="restarts >= 2"):
        tn.TuneOptions("rise", trials=8, final_polish=4)
    with pytest.raises(tn.TuneError, match="no gain nope"):
        tn.TuneOptions("rise", trials=8, start_gains={"nope": 1.0})
    with pytest.raises(tn.TuneError, match="final_sigma0"):
        tn.TuneOptions("rise", trials=8, restarts=2, final_polish=4, final_sigma0=0.0)


def test_final_polish_is_the_same_with_one_or_two_workers(tmp_path: Path) -> None:
    docs = []
    for w in (1, 2):
        opts = tn.TuneOptions(
            "tvf_rise", scenario="nominal", trials=6, patience=100, restarts=2, final_polish=8
        )
        docs.append(tn.tune(opts, tmp_path / f"w{w}", workers=w, progress=False, figures=False))
    assert docs[0]["final_polish"]["trials"] == 8
    assert _strip(docs[0]) == _strip(docs[1])
    a = json.loads((tmp_path / "w1" / "final" / "tune.json").read_text())
    b = json.loads((tmp_path / "w2" / "final" / "tune.json").read_text())
    assert _strip(a) == _strip(b)
