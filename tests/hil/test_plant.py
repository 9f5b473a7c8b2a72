"""Virtual plant: integration accuracy, saturation, encoder model, noise, friction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.robot import model
from hil.robot import plant as pl
from hil.robot import trajectory as tr

P = model.DeltaParams()
Q_CENTRE = model.ik(P, [0.0, 0.0, -0.4])
COUNT_RAD = 2 * math.pi / 2**20


def _tracking_run(params, options, traj_ref, tau_ff, n=None):
    """Feedforward + PD on the true state: a realistic, deterministic torque sequence."""
    plant = pl.DeltaPlant(params, options)
    plant.reset(traj_ref.q_d[0])
    n = len(traj_ref) - 1 if n is None else n
    out = np.empty((n, 6))
    u = np.empty(3)
    for k in range(n):
        q, qd = plant.state
        u[:] = tau_ff[k] + 300.0 * (traj_ref.q_d[k] - q) + 3.0 * (traj_ref.qd_d[k] - qd)
        plant.advance(u, 1e-3)
        out[k, :3], out[k, 3:] = plant.state
    return out


@pytest.fixture(scope="module")
def fast_case():
    params = P.with_payload(0.225)
    traj = tr.PickAndPlace(params, 10.0, dwell_s=0.05, cycles=1)
    ref = traj.tabulate(1e-3)
    tau = np.array(
        [model.inverse_dynamics(params, ref.q_d[k], ref.qd_d[k], ref.qdd_d[k]) for k in range(len(ref))]
    )
    return params, ref, tau


def test_default_substeps_accuracy_against_fine_reference(fast_case):
    """10 G with payload, 0.5 s: default (4 RK4 steps per ms) against 128 steps per ms."""
    params, ref, tau = fast_case
    default = _tracking_run(params, pl.PlantOptions(), ref, tau)
    fine = _tracking_run(params, pl.PlantOptions(substeps=128), ref, tau)
    err_q = np.abs(default[:, :3] - fine[:, :3]).max()
    err_qd = np.abs(default[:, 3:] - fine[:, 3:]).max()
    # measured here: ~3e-12 rad, i.e. ~5e-7 of one encoder count; demand < 1e-3 count
    assert err_q < 1e-3 * COUNT_RAD
    assert err_qd < 1e-6
    # the check can fail: one RK4 step per period is measurably worse
    coarse = _tracking_run(params, pl.PlantOptions(substeps=1), ref, tau)
    assert np.abs(coarse[:, :3] - fine[:, :3]).max() > 10 * err_q
    # the run really was fast
    assert np.abs(fine[:, 3:]).max() > 10.0


def test_variable_dt_uses_the_same_fine_step():
    a = pl.DeltaPlant(P)
    b = pl.DeltaPlant(P)
    a.reset(Q_CENTRE, [1.0, -0.5, 0.2])
    b.reset(Q_CENTRE, [1.0, -0.5, 0.2])
    tau = np.array([0.5, -0.3, 0.8])
    a.advance(tau, 2.5e-3)  # 10 steps of 0.25 ms
    for dt in (1e-3, 1e-3, 0.5e-3):
        b.advance(tau, dt)
    np.testing.assert_allclose(a.state[0], b.state[0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.state[1], b.state[1], rtol=0, atol=1e-12)
    assert a.time_s == pytest.approx(2.5e-3)


def test_energy_conserved_without_friction_at_plant_step():
    params = model.DeltaParams(gravity_mps2=0.0)
    plant = pl.DeltaPlant(params)
    plant.reset(model.ik(params, [0.0, 0.0, -0.4]), [0.5, -0.3, 0.2])
    e0 = plant.energy_j()
    tau = np.zeros(3)
    drift = 0.0
    for _ in range(1000):
        plant.advance(tau, 1e-3)
        drift = max(drift, abs(plant.energy_j() - e0))
    assert drift / e0 < 1e-6
    assert np.abs(plant.state[0] - model.ik(params, [0.0, 0.0, -0.4])).max() > 0.3


def test_saturation():
    plant = pl.DeltaPlant(P)
    plant.reset(Q_CENTRE)
    plant.advance(np.array([30.0, -40.0, 5.0]), 1e-3)
    assert plant.saturated
    np.testing.assert_array_equal(plant.tau_applied_nm, [23.0, -23.0, 5.0])
    plant.advance(np.array([1.0, -1.0, 5.0]), 1e-3)
    assert not plant.saturated
    # the saturated command moves the robot exactly as the limit does
    a = pl.DeltaPlant(P)
    b = pl.DeltaPlant(P)
    a.reset(Q_CENTRE)
    b.reset(Q_CENTRE)
    a.advance(np.array([100.0, -100.0, 0.0]), 1e-3)
    b.advance(np.array([23.0, -23.0, 0.0]), 1e-3)
    np.testing.assert_array_equal(a.state[1], b.state[1])
    # a custom limit from the options
    c = pl.DeltaPlant(P, pl.PlantOptions(torque_limit_nm=5.0))
    c.reset(Q_CENTRE)
    c.advance(np.array([6.0, 0.0, 0.0]), 1e-3)
    assert c.saturated and c.tau_applied_nm[0] == 5.0 and c.torque_limit_nm == 5.0


def test_encoder_quantisation():
    opts = pl.PlantOptions(velocity_resolution_counts_s=1000)
    plant = pl.DeltaPlant(P, opts)
    qd0 = np.array([0.123456, -2.5, 7.0])
    plant.reset(Q_CENTRE + np.array([1e-7, 3e-6, -2e-6]), qd0)
    q_true, qd_true = plant.state
    pos = np.empty(3, dtype=np.int64)
    vel = np.empty(3, dtype=np.int64)
    plant.measure_counts(pos, vel)
    np.testing.assert_array_equal(pos, np.round(q_true / COUNT_RAD).astype(np.int64))
    assert np.all(vel % 1000 == 0)
    np.testing.assert_array_equal(vel, 1000 * np.round(qd_true / COUNT_RAD / 1000).astype(np.int64))
    q = np.empty(3)
    qd = np.empty(3)
    plant.measure(q, qd)
    np.testing.assert_allclose(q, pos * COUNT_RAD, rtol=0, atol=0)
    assert np.abs(q - q_true).max() <= 0.5 * COUNT_RAD
    assert np.abs(qd - qd_true).max() <= 500 * COUNT_RAD
    assert np.abs(qd - qd_true).max() > 0  # really quantised
    coarse = pl.DeltaPlant(P, pl.PlantOptions(encoder_counts_per_rev=4096))
    coarse.reset(Q_CENTRE)
    coarse.measure(q, qd)
    assert np.abs(q - Q_CENTRE).max() <= math.pi / 4096 + 1e-15
    assert np.all(np.abs(q * 4096 / (2 * math.pi) - np.round(q * 4096 / (2 * math.pi))) < 1e-9)


def _measure_series(plant, n):
    q = np.empty(3)
    qd = np.empty(3)
    out = np.empty((n, 6))
    for k in range(n):
        plant.measure(q, qd)
        out[k, :3] = q
        out[k, 3:] = qd
    return out


def test_seeded_noise_reproducible_and_sized():
    opts = pl.PlantOptions(position_noise_counts=3.0, velocity_noise_counts_s=200.0, seed=7)
    a = pl.DeltaPlant(P, opts)
    b = pl.DeltaPlant(P, opts)
    c = pl.DeltaPlant(P, pl.PlantOptions(position_noise_counts=3.0, velocity_noise_counts_s=200.0, seed=8))
    for plant in (a, b, c):
        plant.reset(Q_CENTRE)
    n = 6000  # more than one refill of the noise block
    sa = _measure_series(a, n)
    sb = _measure_series(b, n)
    sc = _measure_series(c, n)
    np.testing.assert_array_equal(sa, sb)
    assert np.any(sa != sc)
    # reset restarts the stream: the run repeats
    a.reset(Q_CENTRE)
    np.testing.assert_array_equal(_measure_series(a, 50), sa[:50])
    # size: std of (reading - truth) in counts ~ sqrt(sigma^2 + 1/12) with the rounding
    err_counts = (sa[:, :3] - Q_CENTRE) / COUNT_RAD
    assert np.std(err_counts) == pytest.approx(math.sqrt(9 + 1 / 12), rel=0.05)
    assert abs(np.mean(err_counts)) < 0.2
    vel_counts = sa[:, 3:] / COUNT_RAD
    assert np.std(vel_counts) == pytest.approx(200.0, rel=0.05)
    # without noise, a reading is exact and constant
    quiet = pl.DeltaPlant(P)
    quiet.reset(Q_CENTRE)
    s = _measure_series(quiet, 10)
    assert np.all(s == s[0])


def test_friction_dissipates_energy():
    params = model.DeltaParams(gravity_mps2=0.0)
    q0 = model.ik(params, [0.0, 0.0, -0.4])
    qd0 = np.array([2.0, -1.0, 1.5])
    tau = np.zeros(3)
    results = {}
    for name, opts in {
        "none": pl.PlantOptions(),
        "viscous": pl.PlantOptions(viscous_nms=0.01),
        "coulomb": pl.PlantOptions(coulomb_nm=0.05),
    }.items():
        plant = pl.DeltaPlant(params, opts)
        plant.reset(q0, qd0)
        e = [plant.energy_j()]
        for _ in range(300):
            plant.advance(tau, 1e-3)
            e.append(plant.energy_j())
        results[name] = np.array(e)
    e0 = results["none"][0]
    assert abs(results["none"][-1] - e0) < 1e-9 * e0
    for name in ("viscous", "coulomb"):
        e = results[name]
        assert np.all(np.diff(e) < 1e-12)  # never gains energy
        assert e[-1] < 0.9 * e0  # and loses a real share
    # viscous power b |qd|^2: the first period loses about b |qd0|^2 dt
    lost = results["viscous"][0] - results["viscous"][1]
    assert lost == pytest.approx(0.01 * qd0 @ qd0 * 1e-3, rel=0.05)


def test_robot_driven_out_of_range_fails_cleanly():
    plant = pl.DeltaPlant(P)
    plant.reset(Q_CENTRE)
    tau = np.array([-23.0, -23.0, -23.0])  # all arms up, at full torque, no stops
    with pytest.raises(pl.PlantError, match="range") as info:
        for _ in range(1000):
            plant.advance(tau, 1e-3)
    assert "reset()" in str(info.value)
    q, _ = plant.state
    assert np.isfinite(q).all() and q.min() < -1.2 and q.min() > -1.3  # stopped at the edge
    with pytest.raises(pl.PlantError, match="before reset"):
        plant.advance(tau, 1e-3)
    plant.reset(Q_CENTRE)
    plant.advance(np.zeros(3), 1e-3)
    # down at full torque: the forearms approach coplanar (hanging vertical) before 90 deg
    plant.reset(Q_CENTRE)
    with pytest.raises(pl.PlantError, match="parallel singularity"):
        for _ in range(1000):
            plant.advance(-tau, 1e-3)


def test_bad_inputs_and_options():
    plant = pl.DeltaPlant(P)
    with pytest.raises(pl.PlantError, match="before reset"):
        plant.advance(np.zeros(3), 1e-3)
    plant.reset(Q_CENTRE)
    for dt in (0.0, -1e-3, float("nan"), 0.5, "1ms"):
        with pytest.raises(pl.PlantError, match="dt"):
            plant.advance(np.zeros(3), dt)
    with pytest.raises(pl.PlantError, match="not finite"):
        plant.advance(np.array([0.0, np.nan, 0.0]), 1e-3)
    with pytest.raises(pl.PlantError, match="shape"):
        plant.advance([0.0, 0.0, 0.0], 1e-3)
    with pytest.raises(pl.PlantError, match="int64"):
        plant.measure_counts(np.empty(3), np.empty(3))
    with pytest.raises(pl.PlantError, match="float64"):
        plant.measure(np.empty(3, dtype=np.int64), np.empty(3))
    with pytest.raises(pl.PlantError, match="q0"):
        plant.reset([0.0, 0.0])
    short = model.DeltaParams(forearm_length_m=0.1)
    with pytest.raises(pl.PlantError, match="cannot be assembled"):
        pl.DeltaPlant(short).reset([1.2, -1.2, 0.0])
    with pytest.raises(pl.PlantError, match="params"):
        pl.DeltaPlant("robot")


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"substeps": 0}, "substeps"),
        ({"substeps": 2.5}, "integer"),
        ({"integrator": "euler"}, "integrator"),
        ({"viscous_nms": -1.0}, "viscous_nms"),
        ({"encoder_counts_per_rev": 0}, "encoder_counts_per_rev"),
        ({"position_noise_counts": float("nan")}, "position_noise_counts"),
        ({"torque_limit_nm": 0.0}, "torque_limit_nm"),
        ({"q_min_rad": 1.0, "q_max_rad": 0.5}, "q_min_rad"),
    ],
)
def test_options_validation(kwargs, word):
    with pytest.raises(pl.PlantError, match=word):
        pl.PlantOptions(**kwargs)


def test_too_stiff_friction_is_refused():
    with pytest.raises(pl.PlantError, match="stiff"):
        pl.DeltaPlant(P, pl.PlantOptions(coulomb_nm=1.0, coulomb_smoothing_radps=1e-4))
    pl.DeltaPlant(P, pl.PlantOptions(coulomb_nm=1.0, coulomb_smoothing_radps=1e-3, substeps=200))


def test_options_metadata_for_config():
    import dataclasses

    for f in dataclasses.fields(pl.PlantOptions):
        assert "help" in f.metadata
        assert "range" in f.metadata or "choices" in f.metadata
