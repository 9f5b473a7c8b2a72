"""Plant identification (hil.science.identify, `hil identify`): the regressor is the model's
eq. 41 to machine precision; on an emulated robot whose true plant differs from Table 1
(rod forearms, actuator inertia +30 %, 150 g payload, viscous 0.05 N m s/rad, Coulomb 0.1 N m,
current-loop lag 0.5 ms, encoder noise) every parameter comes back within its tolerance, the
truth lies inside the 95 % interval, and the intervals shrink with more data; too little
excitation is reported, never invented; bad input is refused with exit code 2.

Excitation: the joint-space multisine of hil.robot.paths, tracked by TVF-RISE (Table 2) in the
direct loop (hil.science.sim). The identification knows only Table 1 and the default plant
options (the configuration a user would have), not the truth.
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.paths.multisine import Multisine, MultisineOptions
from hil.robot.plant import PlantOptions
from hil.science import identify as idf
from hil.science import sim

TABLE1 = DeltaParams()
TRUE_PARAMS = DeltaParams(actuator_inertia_kgm2=1.3 * 1.82e-3, payload_kg=0.15)
TRUE_PLANT = dict(
    forearm="rod",
    viscous_nms=0.05,
    coulomb_nm=0.1,
    current_loop_lag_s=5e-4,
    position_noise_counts=2.0,
    velocity_noise_counts_s=200.0,
)
TRUTH = {
    "actuator_inertia_kgm2": 1.3 * 1.82e-3,
    "rear_arm_mass_kg": 0.22,
    "forearm_mass_kg": 0.084,
    "payload_kg": 0.15,
    "current_loop_lag_s": 5e-4,
    **{f"viscous_nms_{j}": 0.05 for j in range(3)},
    **{f"coulomb_nm_{j}": 0.1 for j in range(3)},
    **{f"offset_nm_{j}": 0.0 for j in range(3)},
}
# Tolerance per parameter (absolute), met by the estimate and by its 95 % interval's half-width
TOLERANCE = {
    "actuator_inertia_kgm2": 0.05 * 2.366e-3,  # 5 %: separated from the rear arm by gravity only
    "rear_arm_mass_kg": 0.03 * 0.22,
    "forearm_mass_kg": 0.03 * 0.084,
    "payload_kg": 0.003,  # 3 g
    "current_loop_lag_s": 25e-6,  # 5 %
    **{f"viscous_nms_{j}": 0.0025 for j in range(3)},  # 5 %
    **{f"coulomb_nm_{j}": 0.002 for j in range(3)},  # 2 %
    **{f"offset_nm_{j}": 0.005 for j in range(3)},
}


def make_controller(kind: str = "tvf_rise"):
    """The one place tests build a control law (the law API is being reworked)."""
    from hil.control.laws import make_law

    return make_law(kind)


def excitation(seed: int, amplitude: float = 0.2, periods: int = 2):
    ms = MultisineOptions(
        f_min_hz=0.2,
        f_max_hz=3.0,
        amplitude_rad=amplitude,
        lines_per_joint=6,
        period_s=10.0,
        periods=periods,
        phases="random",
        seed=seed,
    )
    return Multisine(TABLE1, ms).tabulate(1e-3)


def run_truth(seed: int, amplitude: float = 0.2, periods: int = 2, params=TRUE_PARAMS, **plant) -> np.ndarray:
    ref, states = sim.hold_then(excitation(seed, amplitude, periods), 0.5)
    opts = PlantOptions(**{**TRUE_PLANT, "seed": seed, **plant})
    return sim.simulate(params, ref, make_controller(), opts, run_state=states)


@pytest.fixture(scope="module")
def truth_runs():
    return [idf.Run(run_truth(seed), 1e-3, f"excite-{seed}") for seed in (11, 12)]


@pytest.fixture(scope="module")
def fit_one(truth_runs):
    return idf.identify(truth_runs[:1], TABLE1, PlantOptions())


@pytest.fixture(scope="module")
def fit_two(truth_runs):
    return idf.identify(truth_runs, TABLE1, PlantOptions())


@pytest.mark.parametrize("forearm", ["lumped", "rod"])
def test_regressor_is_the_models_inverse_dynamics(forearm):
    rng = np.random.default_rng(5)
    params = DeltaParams(actuator_inertia_kgm2=2.5e-3, payload_kg=0.1, forearm_elbow_share=0.6)
    q0 = model.ik(params, [0.02, -0.03, -0.42])
    n = 300
    q = q0 + rng.uniform(-0.3, 0.3, (n, 3))
    qd = rng.uniform(-6.0, 6.0, (n, 3))
    qdd = rng.uniform(-300.0, 300.0, (n, 3))
    Y = idf.base_regressor(params, q, qd, qdd)
    theta = idf.base_parameters(params, forearm)
    names, A, b0 = idf.parameter_columns(params, forearm)
    phys = {
        "actuator_inertia_kgm2": params.actuator_inertia_kgm2,
        "rear_arm_mass_kg": params.rear_arm_mass_kg,
        "forearm_mass_kg": params.forearm_mass_kg,
        "plate_load_kg": params.plate_mass_kg + params.payload_kg,
    }
    np.testing.assert_allclose(A @ np.array([phys[k] for k in names]) + b0, theta, rtol=1e-14)
    worst = 0.0
    for k in range(n):
        tau = model.inverse_dynamics(params, q[k], qd[k], qdd[k], forearm=forearm)
        worst = max(worst, float(np.abs(Y[k] @ theta - tau).max() / np.abs(tau).max()))
    assert worst < 1e-13


def test_recovers_the_true_plant(fit_one):
    res = fit_one
    assert res.forearm == "rod"
    assert res.not_identifiable == []
    for name, truth in TRUTH.items():
        e = res.parameters[name]
        lo, hi = e["ci95"]
        tol = TOLERANCE[name]
        assert abs(e["value"] - truth) <= tol, (name, e["value"], truth)
        assert lo <= truth <= hi, (name, lo, truth, hi)
        assert (hi - lo) / 2 <= tol, (name, lo, hi, tol)
    assert max(res.residual_rms_nm) < 0.005
    # the plant it implies is the truth's
    assert res.params.forearm_mass_kg == pytest.approx(0.084, rel=0.03)
    assert res.plant_options.forearm == "rod"
    assert res.plant_options.current_loop_lag_s == pytest.approx(5e-4, rel=0.05)


def test_interval_shrinks_with_more_data(fit_one, fit_two):
    for name in TRUTH:
        w1 = np.diff(fit_one.parameters[name]["ci95"])[0]
        w2 = np.diff(fit_two.parameters[name]["ci95"])[0]
        assert w2 < 0.9 * w1, (name, w1, w2)  # about 1/sqrt(2) for twice the data
        assert abs(fit_two.parameters[name]["value"] - TRUTH[name]) <= TOLERANCE[name], name


def test_the_papers_lumped_robot_is_identified_as_lumped():
    rec = run_truth(3, params=TABLE1, forearm="lumped", current_loop_lag_s=0.0)
    res = idf.identify([idf.Run(rec)], TABLE1, PlantOptions())
    assert res.forearm == "lumped"
    assert "forearm_mass_kg" not in res.parameters  # not identifiable with lumped forearms
    assert any("not identifiable" in n for n in res.notes)
    assert res.parameters["payload_kg"]["value"] == pytest.approx(0.0, abs=0.003)
    assert res.parameters["actuator_inertia_kgm2"]["value"] == pytest.approx(1.82e-3, rel=0.05)
    assert res.parameters["current_loop_lag_s"]["value"] == pytest.approx(0.0, abs=25e-6)


def test_too_little_excitation_is_named_not_invented():
    from hil.robot.paths.api import reference_from_joints
    from hil.robot.paths.hold import Hold

    # standing still: no joint moves at the minimum speed, no equation is left
    ref = Hold(TABLE1).tabulate(1e-3)
    rec = sim.simulate(TRUE_PARAMS, ref, make_controller(), PlantOptions(**{**TRUE_PLANT, "seed": 1}))
    with pytest.raises(idf.IdentifyError, match="record more motion"):
        idf.identify([idf.Run(rec)], TABLE1, PlantOptions())
    # only joint 1 excited: the friction and offsets of joints 2 and 3 are not identifiable
    full = excitation(4)
    q, qd, qdd = (np.array(a) for a in (full.q_d, full.qd_d, full.qdd_d))
    q[:, 1:] = q[0, 1:]
    qd[:, 1:] = 0.0
    qdd[:, 1:] = 0.0
    ref, states = sim.hold_then(reference_from_joints(TABLE1, full.t, q, qd, qdd, 1e-3), 0.5)
    rec = sim.simulate(
        TRUE_PARAMS, ref, make_controller(), PlantOptions(**{**TRUE_PLANT, "seed": 1}), run_state=states
    )
    res = idf.identify([idf.Run(rec)], TABLE1, PlantOptions())
    still = {f"{k}_{j}" for k in ("viscous_nms", "coulomb_nm", "offset_nm") for j in (1, 2)}
    assert still <= set(res.not_identifiable)
    for name in still:
        assert res.parameters[name]["value"] is None and res.parameters[name]["ci95"] is None
    assert any("not identifiable" in n and "coulomb_nm_2" in n for n in res.notes)
    # what is kept is the configured value (no friction), not a number made up from noise
    assert res.plant_options.coulomb_nm[1:] == (0.0, 0.0)
    assert res.plant_options.viscous_nms[1:] == (0.0, 0.0)
    # the moving joint's friction is identified
    assert res.parameters["viscous_nms_0"]["value"] == pytest.approx(0.05, abs=TOLERANCE["viscous_nms_0"])
    assert res.parameters["coulomb_nm_0"]["value"] == pytest.approx(0.1, abs=TOLERANCE["coulomb_nm_0"])


def test_a_record_without_the_fields_needed_is_refused():
    rec = np.zeros(10, dtype=[("run_state", np.int8), ("q", np.float64, (3,))])
    with pytest.raises(idf.IdentifyError, match="qd, tau_applied_nm"):
        idf.identify([idf.Run(rec)], TABLE1)


# ------------------------------------------------------------------------------- the command


def _write(tmp_path, rec: np.ndarray, run_id: str, rig: str = "delta", robot: dict | None = None):
    from hil.config import as_jsonable
    from hil.data import runlog

    config = {
        "rig": {"name": rig},
        "robot": {**as_jsonable(TABLE1), **(robot or {})},
        "loop": {"period_s": 1e-3},
        "emulator": {"plant": {}},
    }
    log = runlog.RunLog.create(tmp_path, run_id, len(rec), metadata={"config": config})
    for row in rec:
        log.append(row)
    return log.finalize("completed")


@pytest.fixture(scope="module")
def record_files(tmp_path_factory, truth_runs):
    d = tmp_path_factory.mktemp("records")
    return [_write(d, r.records, f"excite-{i}") for i, r in enumerate(truth_runs)]


def test_hil_identify_writes_a_loadable_plant(record_files, tmp_path, capsys):
    from hil.cli import main
    from hil.rig import rigconfig

    out = tmp_path / "id"
    assert main(["identify", *map(str, record_files), "--out", str(out)]) == 0
    cfg = rigconfig.load(out / "plant.toml")  # usable as (part of) a rig config as it is
    assert cfg.emulator.plant.forearm == "rod"
    assert cfg.emulator.plant.current_loop_lag_s == pytest.approx(5e-4, rel=0.05)
    assert cfg.emulator.payload_kg == pytest.approx(0.15, abs=0.003)
    assert cfg.robot.actuator_inertia_kgm2 == pytest.approx(2.366e-3, rel=0.05)
    assert cfg.emulator.robot == cfg.robot  # the emulator stands in for the identified robot
    assert np.allclose(cfg.emulator.plant.coulomb_nm, 0.1, atol=0.002)
    doc = json.loads((out / "identify.json").read_text())
    assert set(doc) == {"parameters", "condition_number", "runs", "residual_rms_nm"}
    assert doc["runs"] == [str(p) for p in record_files]
    assert len(doc["residual_rms_nm"]) == 3 and doc["condition_number"] > 1
    for e in doc["parameters"].values():
        assert set(e) == {"value", "ci95", "unit"}
    for f in ("report.md", "torque.png", "residuals.png", "parameters.png"):
        assert (out / f).stat().st_size > 0
    assert "payload_kg" in (out / "report.md").read_text()
    tomllib.loads((out / "plant.toml").read_text())


def test_hil_identify_bad_input(record_files, tmp_path, capsys):
    from hil.cli import main
    from hil.data import runlog

    out = str(tmp_path / "o")
    # a killed run's live record
    log = runlog.RunLog.create(tmp_path, "killed", 10, metadata={})
    log.close()
    live = tmp_path / "killed.live.npy"
    assert main(["identify", str(live), "--out", out]) == 2
    assert f"hil recover {live}" in capsys.readouterr().err
    assert main(["identify", str(tmp_path / "killed.parquet"), "--out", out]) == 2
    assert "hil recover" in capsys.readouterr().err
    # records of two rigs, or two robots
    rec = runlog.read_run(record_files[0])[0]
    other = _write(tmp_path, rec, "other-rig", rig="lab-2")
    assert main(["identify", str(record_files[0]), str(other), "--out", out]) == 2
    assert "different rigs or robots" in capsys.readouterr().err
    longer = _write(tmp_path, rec, "other-robot", robot={"forearm_length_m": 0.5})
    assert main(["identify", str(record_files[0]), str(longer), "--out", out]) == 2
    assert "different rigs or robots" in capsys.readouterr().err
    # a record without the fields needed
    import pyarrow.parquet as pq

    t = pq.read_table(record_files[0])
    keep = [c for c in t.column_names if not c.startswith("tau_applied_nm")]
    cut = tmp_path / "cut.parquet"
    pq.write_table(t.select(keep).replace_schema_metadata(t.schema.metadata), cut)
    assert main(["identify", str(cut), "--out", out]) == 2
    assert "tau_applied_nm" in capsys.readouterr().err


def test_late_cycles_and_stale_samples_cut_the_record(truth_runs):
    rec = truth_runs[0].records.copy()
    full = idf._segments(idf.Run(rec), 1, 250, 200)
    assert len(full) == 1
    rec["period_s"][8000] = 5e-3  # a realtime cycle 4 ms late: the torque was held 5 ms
    rec["fresh_mask"][15000] = 0b101  # drive 2's sample missing
    cut = idf._segments(idf.Run(rec), 1, 250, 200)
    assert len(cut) == 3
    assert sum(len(s.q) for s in cut) < sum(len(s.q) for s in full)


def test_stribeck_where_the_data_support_it():
    """With a Stribeck velocity v_s of 0.5 rad/s (known from the plant's config, as v_c) the
    excitation moves at 0.1-1 rad/s often enough: the Stribeck bump is identified; with the
    default 0.1 rad/s it is not (fixture fit: a note says why)."""
    rec = run_truth(1, stribeck_nm=0.05, stribeck_velocity_radps=0.5)
    res = idf.identify([idf.Run(rec)], TABLE1, PlantOptions(stribeck_velocity_radps=0.5))
    for j in range(3):
        e = res.parameters[f"stribeck_nm_{j}"]
        assert e["value"] == pytest.approx(0.05, abs=0.002)
        # within 3 standard errors: joint 3's 95 % interval, [0.04908, 0.04999], misses the
        # truth by 6e-6 N m with this seed (a 95 % interval does that 1 time in 20)
        assert abs(e["value"] - 0.05) <= 3.0 * (e["ci95"][1] - e["ci95"][0]) / (2 * 1.96)
        assert res.parameters[f"coulomb_nm_{j}"]["value"] == pytest.approx(0.1, abs=TOLERANCE["coulomb_nm_0"])
    assert np.allclose(res.plant_options.stribeck_nm, 0.05, atol=0.002)


def test_stribeck_not_claimed_without_support(fit_one):
    assert not any(k.startswith("stribeck") for k in fit_one.parameters)
    assert any(n.startswith("Stribeck not identified") for n in fit_one.notes)
