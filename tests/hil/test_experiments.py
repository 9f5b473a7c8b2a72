"""`hil experiment paper`: the results.json contract, the report, determinism, bad options."""

from __future__ import annotations

import json
import math

import pytest

from hil import cli
from hil.data import runlog
from hil.science.experiments import ExperimentError, ExperimentOptions, plan_runs, run_paper

SCEN_KEYS = {"rmse_x_mm", "rmse_j_deg", "energy_nm", "peak_error_mm", "saturated_fraction"}
SWEEP_KEYS = {"accel_g", "payload_kg", "controller", "rmse_x_mm", "rmse_j_deg", "energy_nm"}


def _quick(**kw) -> ExperimentOptions:
    base = dict(accels_g=(2.5, 7.5), cycles=1, hold_s=0.2, ablation=False, sensitivity=False)
    base.update(kw)
    return ExperimentOptions(**base)


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    rc = cli.main(["experiment", "paper", "--quick", "--out", str(out), "--no-progress"])
    assert rc == 0
    return out


def test_results_json_shape(quick_out):
    doc = json.loads((quick_out / "results.json").read_text())
    assert set(doc["scenarios"]) == {"nominal", "payload_high_speed"}
    for name in ("nominal", "payload_high_speed"):
        s = doc["scenarios"][name]
        assert set(s) == {"rise", "tvf_rise", "improvement_pct"}
        for c in ("rise", "tvf_rise"):
            assert set(s[c]) == SCEN_KEYS
            for k in SCEN_KEYS:
                assert isinstance(s[c][k], float) and math.isfinite(s[c][k]), (name, c, k)
            assert s[c]["rmse_x_mm"] > 0 and 0.0 <= s[c]["saturated_fraction"] <= 1.0
        r, t = s["rise"]["rmse_x_mm"], s["tvf_rise"]["rmse_x_mm"]
        assert s["improvement_pct"]["rmse_x_mm"] == pytest.approx(100 * (r - t) / r)
    rows = doc["sweep"]
    assert len(rows) == 2 * 2 * 2  # accelerations x payloads x controllers
    assert all(set(r) == SWEEP_KEYS for r in rows)
    assert {(r["accel_g"], r["payload_kg"], r["controller"]) for r in rows} == {
        (a, p, c) for a in (2.5, 7.5) for p in (0.0, 0.225) for c in ("rise", "tvf_rise")
    }
    # the scenario entries are the matching sweep runs
    nom = next(r for r in rows if (r["accel_g"], r["payload_kg"], r["controller"]) == (2.5, 0.0, "rise"))
    assert nom["rmse_x_mm"] == doc["scenarios"]["nominal"]["rise"]["rmse_x_mm"]


def test_report_tables_and_figures(quick_out):
    md = (quick_out / "report.md").read_text()
    assert "Table 3" in md and "Table 4" in md and "Assumptions" in md
    for paper_figure in ("0.993", "0.2341", "0.8129", "0.192", "5.3985", "1.2577", "3.7542", "0.9012"):
        assert paper_figure in md, paper_figure
    assert "1.7692e4" in md and "1.4318e4" in md
    assert "run length" in md.lower()
    pngs = sorted(p.name for p in quick_out.glob("*.png"))
    for name in (
        "s1_path_3d.png",
        "s1_errors.png",
        "s1_gain_ks.png",
        "s2_gain_alpha.png",
        "sweep_payload.png",
    ):
        assert name in pngs
        assert (quick_out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name})" in md


def test_scenario_runs_saved_as_run_logs(quick_out):
    rec, meta = runlog.read_run(quick_out / "runs" / "nominal_tvf_rise.parquet")
    doc = json.loads((quick_out / "results.json").read_text())
    s = runlog.summarize(rec)
    assert s["rmse_x_mm"] == pytest.approx(doc["scenarios"]["nominal"]["tvf_rise"]["rmse_x_mm"], rel=1e-12)
    assert meta["metadata"]["scenario"] == "nominal"


def test_deterministic_across_reruns_and_worker_counts():
    opts = _quick(plant_effects="noise", workers=2)
    a, _ = run_paper(opts, progress=False)
    b, _ = run_paper(opts, progress=False)
    c, _ = run_paper(_quick(plant_effects="noise", workers=1), progress=False)
    assert a["scenarios"] == b["scenarios"] == c["scenarios"]
    assert a["sweep"] == b["sweep"] == c["sweep"]
    d, _ = run_paper(_quick(plant_effects="noise", seed=7, workers=1), progress=False)
    assert d["scenarios"] != a["scenarios"]  # the seed reaches the noise


def test_plan_has_ablation_and_sensitivity():
    runs = plan_runs(ExperimentOptions())
    groups = {r.group for r in runs}
    assert {"main", "ablation", "sensitivity:realistic"} <= groups
    main = [r for r in runs if r.group == "main"]
    assert len(main) == 4 * 2 * 2 and sum(r.keep_record for r in main) == 4


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"accels_g": ()}, "accels_g"),
        ({"accels_g": (2.5, 2.5)}, "duplicates"),
        ({"accels_g": (50.0,)}, "outside"),
        ({"plant_effects": "wind"}, "plant_effects"),
        ({"cycles": 1.5}, "integer"),
        ({"payload_kg": -1.0}, "outside"),
    ],
)
def test_bad_options(kw, match):
    with pytest.raises(ExperimentError, match=match):
        ExperimentOptions(**kw)


def test_cli_reports_bad_options(tmp_path, capsys):
    rc = cli.main(["experiment", "paper", "--out", str(tmp_path), "--accels", "99", "--no-progress"])
    assert rc == 2
    assert "accels_g" in capsys.readouterr().err


# ----------------------------------------------------------------------------- issue 12, item 7
@pytest.fixture(scope="module")
def ablation_doc():
    return run_paper(_quick(ablation=True), progress=False)


def _pct_cells(line: str) -> list[float]:
    import re

    return [float(x) for x in re.findall(r"([+-]?\d+\.\d) %", line)]


def test_ablation_finding_has_the_tables_sign(ablation_doc):
    from hil.science import report

    doc, _ = ablation_doc
    table = report._ablation_table(doc["ablation"])
    for scen in ("nominal", "payload_high_speed"):
        rows = [ln for ln in table if ln.startswith(f"| {scen} |")]
        vs_rise = [float(r.rsplit("|", 2)[1].strip().rstrip(" %")) for r in rows]
        finding = next(f for f in doc["meta"]["findings"] if f.startswith(f"Ablation, {scen} "))
        first, _second, overall = _pct_cells(finding)
        # "RISE with alpha1 = 450, beta = 2" is the table's second row, TVF-RISE its last
        assert first == pytest.approx(vs_rise[1], abs=0.051), (finding, rows)
        assert overall == pytest.approx(vs_rise[-1], abs=0.051), (finding, rows)
        assert vs_rise[1] > 0 and first > 0  # the larger alpha1 lowers RMSE_x: positive in both


def test_gain_figure_joints_distinct_and_hold_band_labelled(ablation_doc):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hil.science import report

    _, records = ablation_doc
    rec = records["nominal"]["tvf_rise"]
    fig = report.gain_figure(rec, "diag_gain_ks", "diag_e2", "K_s+1", "e2", None, "t")
    try:
        ax_t, ax_a = fig.axes[:2]
        lines = [ln for ln in ax_t.get_lines() if ln.get_label().startswith("joint")]
        assert len(lines) == 3
        assert len({(ln.get_linestyle(), ln.get_linewidth(), ln.get_color()) for ln in lines}) == 3
        y2, y3 = lines[1].get_ydata(), lines[2].get_ydata()
        if np.allclose(y2, y3):  # the symmetric path: joint 2 drawn wider, under joint 3's dashes
            assert lines[1].get_linewidth() > 2 * lines[2].get_linewidth()
            assert lines[1].get_zorder() < lines[2].get_zorder()
        marks = [ln for ln in ax_a.get_lines() if ln.get_label().startswith("joint")]
        assert len({(ln.get_marker(), ln.get_markersize()) for ln in marks}) == 3
        assert report.HOLD_LABEL in ax_t.get_legend_handles_labels()[1]
    finally:
        plt.close(fig)


def test_results_json_written_atomically(tmp_path, monkeypatch):
    import os

    from hil.science import report

    target = tmp_path / "results.json"
    target.write_text('{"old": true}\n')

    def interrupted(*_a):
        raise KeyboardInterrupt  # Ctrl-C between the write and the rename

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        report.write_text_atomic(target, '{"new": true, "big": "' + "x" * 100_000 + '"}\n')
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"old": True}  # the previous file, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]  # no temp left
    report.write_text_atomic(target, '{"new": true}\n')
    assert json.loads(target.read_text()) == {"new": True}


def test_interrupted_experiment_keeps_the_previous_results_json(ablation_doc, tmp_path, monkeypatch):
    import os

    from hil.science.experiments import write_outputs

    doc, records = ablation_doc
    (tmp_path / "results.json").write_text('{"old": true}\n')

    def interrupted(*_a):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_outputs(tmp_path, doc, records, figures=False, save_runs=False)
    monkeypatch.undo()
    assert json.loads((tmp_path / "results.json").read_text()) == {"old": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    write_outputs(tmp_path, doc, records, figures=False, save_runs=False)
    assert json.loads((tmp_path / "results.json").read_text())["scenarios"] == json.loads(
        json.dumps(doc["scenarios"])
    )
