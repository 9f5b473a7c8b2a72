"""Pick-and-place reference: peak acceleration, smoothness, exact joint references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.robot import model
from hil.robot import trajectory as tr

P = model.DeltaParams()
G = tr.STANDARD_G_MPS2


def test_sigma9_is_rest_to_rest_and_c4():
    s, ds, dds = tr.sigma9(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(s, [0.0, 0.5, 1.0], atol=1e-15)
    np.testing.assert_allclose(ds[[0, 2]], 0.0, atol=0)
    np.testing.assert_allclose(dds, 0.0, atol=1e-12)
    # third and fourth derivatives vanish at the ends: sigma'' ~ tau^3 near 0
    tau = 1e-3
    assert abs(tr.sigma9(tau)[2]) < 2600 * tau**3
    assert pytest.approx(630 / 256) == tr.SIGMA9_DS_MAX
    # derivatives are consistent with the function
    t = np.linspace(0, 1, 2001)
    s, ds, dds = tr.sigma9(t)
    np.testing.assert_allclose(np.gradient(s, t)[1:-1], ds[1:-1], atol=2e-5)
    np.testing.assert_allclose(np.gradient(ds, t)[1:-1], dds[1:-1], atol=2e-4)


@pytest.mark.parametrize("accel_g", [2.5, 5.0, 7.5, 10.0])
def test_peak_acceleration_matches_request(accel_g):
    traj = tr.PickAndPlace(P, accel_g)
    assert traj.peak_accel_g == pytest.approx(accel_g, rel=1e-9)
    ref = traj.tabulate(1e-3)
    peak_tab = np.linalg.norm(ref.xdd_d, axis=1).max() / G
    assert abs(peak_tab / accel_g - 1.0) < 0.01
    assert peak_tab <= accel_g * (1 + 1e-9)  # the sampled peak cannot exceed the true one
    v_tab = np.linalg.norm(ref.xd_d, axis=1).max()
    assert abs(v_tab / traj.peak_speed_mps - 1.0) < 0.01
    # exact 1/T^2 scaling: the speed grows with sqrt(a)
    base = tr.PickAndPlace(P, 2.5)
    assert traj.peak_speed_mps / base.peak_speed_mps == pytest.approx(math.sqrt(accel_g / 2.5))


def test_timeline_go_dwell_return_dwell():
    traj = tr.PickAndPlace(P, 5.0, dwell_s=0.2, cycles=3, center_xy=(0.02, -0.03), z_m=-0.45)
    T = traj.move_time_s
    assert traj.duration_s == pytest.approx(3 * 2 * (T + 0.2))
    left = np.array([0.02 - 0.1, -0.03, -0.45])
    right = np.array([0.02 + 0.1, -0.03, -0.45])
    t = np.array([0.0, T / 2, T + 0.1, T + 0.2 + T / 2, 2 * T + 0.3, traj.duration_s])
    x, xd, xdd = traj.cartesian(t)
    np.testing.assert_allclose(x[0], left, atol=1e-15)
    np.testing.assert_allclose(x[1], [0.02, -0.03, -0.40], atol=1e-12)  # top of the arc
    np.testing.assert_allclose(x[2], right, atol=1e-15)  # dwell at the place point
    assert xd[1, 0] > 0 and xd[3, 0] < 0  # go to +x, come back to -x
    np.testing.assert_allclose(x[4], left, atol=1e-15)
    np.testing.assert_allclose(x[5], left, atol=1e-15)
    np.testing.assert_allclose(xd[[0, 2, 4, 5]], 0.0, atol=0)
    np.testing.assert_allclose(xdd[[0, 2, 4, 5]], 0.0, atol=1e-12)
    np.testing.assert_allclose(x[:, 1], -0.03)  # stays in its x-z plane
    np.testing.assert_allclose(traj.start_x, left)
    np.testing.assert_allclose(traj.start_q, model.ik(P, left))


def _fd(a: np.ndarray, dt: float) -> np.ndarray:
    return (a[2:] - a[:-2]) / (2 * dt)


def test_cartesian_derivatives_continuous():
    dt = 1e-4
    traj = tr.PickAndPlace(P, 10.0, dwell_s=0.05)
    ref = traj.tabulate(dt)
    v_peak = np.abs(ref.xd_d).max()
    a_peak = np.abs(ref.xdd_d).max()
    assert np.abs(_fd(ref.x_d, dt) - ref.xd_d[1:-1]).max() < 1e-4 * v_peak
    assert np.abs(_fd(ref.xd_d, dt) - ref.xdd_d[1:-1]).max() < 1e-4 * a_peak
    # Jerk and snap by differences: no jumps anywhere, also at the joins with the dwells.
    # (A quintic law, C2 only, jumps in jerk at each join by about 30 % of its peak.)
    jerk = np.diff(ref.xdd_d, axis=0) / dt
    snap = np.diff(jerk, axis=0) / dt
    assert np.abs(np.diff(jerk, axis=0)).max() < 1e-2 * np.abs(jerk).max()
    assert np.abs(np.diff(snap, axis=0)).max() < 2e-2 * np.abs(snap).max()
    # ... and at each join jerk grows like dt^2 from zero (C4: jerk and snap vanish there):
    # doubling the distance to the join quadruples the jerk.
    T = traj.move_time_s

    def jerk_at(t: float) -> float:
        h = 1e-6
        return float(np.linalg.norm(traj.cartesian([t + h])[2] - traj.cartesian([t - h])[2]) / (2 * h))

    for t_join, side in ((0.0, 1), (T, -1), (T + 0.05, 1), (2 * T + 0.05, -1)):
        d = 0.002
        j1 = jerk_at(t_join + side * d)
        j2 = jerk_at(t_join + side * 2 * d)
        assert j2 / j1 == pytest.approx(4.0, rel=0.1)
        assert j1 < 1e-2 * np.abs(jerk).max()


def test_quintic_would_fail_the_jerk_check():
    """The smoothness check above can fail: a C2 law jumps in jerk at rest."""
    dt = 1e-4
    t = np.arange(0, 0.3, dt)
    tau = np.clip(t / 0.2, 0, 1)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    acc = np.diff(s, 2) / dt**2
    jerk = np.diff(acc) / dt
    assert np.abs(np.diff(jerk)).max() > 0.2 * np.abs(jerk).max()


def test_joint_references_agree_with_finite_differences_of_ik():
    dt = 2e-4
    traj = tr.PickAndPlace(P.with_payload(0.225), 7.5, dwell_s=0.02, cycles=1)
    ref = traj.tabulate(dt)
    # independent: IK point by point through the public wrapper, then differences
    q_ik = np.array([model.ik(P, x) for x in ref.x_d])
    np.testing.assert_allclose(ref.q_d, q_ik, atol=1e-13)
    qd_fd = _fd(q_ik, dt)
    qdd_fd = _fd(ref.qd_d, dt)
    assert np.abs(qd_fd - ref.qd_d[1:-1]).max() < 1e-4 * np.abs(ref.qd_d).max()
    assert np.abs(qdd_fd - ref.qdd_d[1:-1]).max() < 1e-4 * np.abs(ref.qdd_d).max()
    # second difference of IK positions, no use of the tabulated velocity
    qdd_fd2 = (q_ik[2:] - 2 * q_ik[1:-1] + q_ik[:-2]) / dt**2
    assert np.abs(qdd_fd2 - ref.qdd_d[1:-1]).max() < 1e-3 * np.abs(ref.qdd_d).max()


def test_reference_is_read_only_and_shaped():
    ref = tr.PickAndPlace(P, 2.5, cycles=1).tabulate(1e-3)
    assert len(ref) == ref.t.shape[0] and ref.q_d.shape == (len(ref), 3)
    assert ref.dt_s == 1e-3
    with pytest.raises(ValueError):
        ref.q_d[0, 0] = 1.0
    np.testing.assert_allclose(np.diff(ref.t), 1e-3)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"z_m": -0.71}, "leaves the workspace"),
        ({"length_m": 1.2}, "leaves the workspace"),
        ({"center_xy": (0.5, 0.0)}, "leaves the workspace"),
        ({"z_m": 0.3}, "leaves the workspace"),
    ],
)
def test_trajectory_leaving_workspace_is_refused(kwargs, word):
    with pytest.raises(tr.TrajectoryError, match=word):
        tr.PickAndPlace(P, 2.5, **kwargs)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"accel_g": -1.0}, "accel_g"),
        ({"accel_g": float("nan")}, "accel_g"),
        ({"accel_g": 2.5, "cycles": 0}, "cycles"),
        ({"accel_g": 2.5, "cycles": 1.5}, "cycles"),
        ({"accel_g": 2.5, "dwell_s": -0.1}, "dwell_s"),
        ({"accel_g": 2.5, "center_xy": (0.0,)}, "center_xy"),
        ({"accel_g": 2.5, "length_m": 0.0}, "length_m"),
    ],
)
def test_bad_requests_are_refused(kwargs, word):
    with pytest.raises(tr.TrajectoryError, match=word):
        tr.PickAndPlace(P, **kwargs)


def test_bad_dt_is_refused():
    traj = tr.PickAndPlace(P, 2.5, cycles=1)
    for dt in (0.0, -1e-3, float("inf"), 1.0, "1ms"):
        with pytest.raises(tr.TrajectoryError, match="dt"):
            traj.tabulate(dt)


def test_approach_is_smooth_and_respects_limits():
    q_from = model.ik(P, [0.05, 0.05, -0.35])
    traj = tr.PickAndPlace(P, 2.5)
    dt = 1e-3
    ref = tr.approach(P, q_from, traj.start_q, dt, max_speed_radps=1.0, max_accel_radps2=20.0)
    np.testing.assert_allclose(ref.q_d[0], q_from, atol=0)
    np.testing.assert_array_equal(ref.q_d[-1], traj.start_q)
    np.testing.assert_allclose(ref.qd_d[[0, -1]], 0.0, atol=0)
    np.testing.assert_allclose(ref.qdd_d[[0, -1]], 0.0, atol=1e-12)
    assert np.abs(ref.qd_d).max() <= 1.0 + 1e-9
    assert np.abs(ref.qdd_d).max() <= 20.0 + 1e-9
    # one of the two limits is active (within the rounding of T up to whole dt)
    assert max(np.abs(ref.qd_d).max() / 1.0, np.abs(ref.qdd_d).max() / 20.0) > 0.97
    np.testing.assert_allclose(ref.x_d[-1], traj.start_x, atol=1e-12)
    np.testing.assert_allclose(ref.x_d[5], model.fk(P, ref.q_d[5]), atol=1e-15)
    assert np.abs(_fd(ref.q_d, dt) - ref.qd_d[1:-1]).max() < 1e-4
    assert np.abs(_fd(ref.x_d, dt) - ref.xd_d[1:-1]).max() < 1e-4 * np.abs(ref.xd_d).max()
    assert np.abs(_fd(ref.xd_d, dt) - ref.xdd_d[1:-1]).max() < 1e-3 * np.abs(ref.xdd_d).max()


def test_approach_duration_and_errors():
    q0 = np.zeros(3)
    q1 = np.full(3, 0.2)
    ref = tr.approach(P, q0, q1, 1e-3, duration_s=0.5)
    assert ref.duration_s == pytest.approx(0.5)
    # a null move still yields a valid (short) hold
    hold = tr.approach(P, q1, q1, 1e-3, duration_s=0.0)
    assert len(hold) == 3 and np.all(hold.q_d == q1)
    with pytest.raises(tr.TrajectoryError, match="needs"):
        tr.approach(P, q0, q1, 1e-3)
    with pytest.raises(tr.TrajectoryError, match="q_to"):
        tr.approach(P, q0, [0.0, 1.0], 1e-3, duration_s=1.0)
    with pytest.raises(tr.TrajectoryError, match="max_speed_radps"):
        tr.approach(P, q0, q1, 1e-3, max_speed_radps=-1.0)
    short = model.DeltaParams(forearm_length_m=0.1)
    with pytest.raises(tr.TrajectoryError, match="model fails"):
        tr.approach(short, [1.2, -1.2, 0.0], [1.2, -1.2, 0.1], 1e-3, duration_s=0.1)
