"""Trajectory kinds (hil.robot.paths): the multisine's spectrum and rest, the waypoints'
interpolation, hold, a user's kind, the loader and the checks before anything moves."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from hil.robot import paths
from hil.robot.model import DeltaParams
from hil.robot.paths.multisine import Multisine, MultisineOptions

P = DeltaParams()
DT = 1e-3


# ----------------------------------------------------------------------------- multisine
def _multisine(**kw) -> tuple[Multisine, object]:
    opts = MultisineOptions(**{"period_s": 4.0, "periods": 2, "fade_s": 0.5, "lines_per_joint": 6, **kw})
    m = Multisine(P, opts)
    return m, m.tabulate(DT)


def test_multisine_starts_and_ends_at_rest_at_its_centre():
    m, ref = _multisine()
    for k in (0, -1):
        np.testing.assert_allclose(ref.q_d[k], m.q_center, atol=1e-12)
        np.testing.assert_allclose(ref.qd_d[k], 0.0, atol=1e-9)
        np.testing.assert_allclose(ref.qdd_d[k], 0.0, atol=1e-6)
    assert ref.duration_s == pytest.approx(2 * 4.0 + 2 * 0.5)
    # and it moves in between: the peak deviation is the amplitude, on every joint
    np.testing.assert_allclose(np.abs(ref.q_d - m.q_center).max(axis=0), 0.05, rtol=3e-3)


def test_multisine_has_its_energy_on_its_own_lines_in_the_band():
    m, ref = _multisine(f_min_hz=0.5, f_max_hz=8.0)
    t0, t1 = m.steady_window_s
    i0 = round(t0 / DT)
    n = round((t1 - t0) / DT)  # whole periods: no leakage
    y = ref.q_d[i0 : i0 + n] - m.q_center
    spec = np.abs(np.fft.rfft(y, axis=0)) ** 2
    f = np.fft.rfftfreq(n, DT)
    for j in range(3):
        lines = np.isin(np.round(f, 9), np.round(m.frequencies_hz[j], 9))
        assert lines.sum() == 6
        assert spec[lines, j].sum() / spec[:, j].sum() > 1 - 1e-9
        assert (m.frequencies_hz[j] >= 0.5).all() and (m.frequencies_hz[j] <= 8.0).all()
        # a flat amplitude spectrum: every line carries the same power
        np.testing.assert_allclose(spec[lines, j], spec[lines, j].mean(), rtol=1e-6)
    # distinct lines per joint: the joints are uncorrelated over whole periods
    assert len(set(np.round(m.frequencies_hz.ravel(), 9))) == 18
    c = np.corrcoef(y.T)
    assert np.abs(c[np.triu_indices(3, 1)]).max() < 1e-9
    # the whole run, fades included, still has nearly all its energy in the band
    y = ref.q_d - m.q_center
    spec = np.abs(np.fft.rfft(y, axis=0)) ** 2
    f = np.fft.rfftfreq(len(y), DT)
    band = (f >= 0.5 - 0.25) & (f <= 8.0 + 0.25)
    assert (spec[band].sum(axis=0) / spec.sum(axis=0) > 0.98).all()


def _d4(y: np.ndarray, h: float) -> np.ndarray:
    """Fourth-order central difference (error h^4 / 30 of the 5th derivative), rows 2..N-3."""
    return (-y[4:] + 8.0 * y[3:-1] - 8.0 * y[1:-3] + y[:-4]) / (12.0 * h)


def test_multisine_derivatives_are_exact_and_continuous():
    _, ref = _multisine()
    assert np.abs(_d4(ref.q_d, DT) - ref.qd_d[2:-2]).max() < 1e-6
    assert np.abs(_d4(ref.qd_d, DT) - ref.qdd_d[2:-2]).max() < 1e-4
    # qdd is continuous (fade joins included): its largest change from one sample to the next
    # halves with the step (a jump would stay)
    m, _ = _multisine()
    half = m.tabulate(DT / 2)
    step1 = np.abs(np.diff(ref.qdd_d, axis=0)).max()
    step2 = np.abs(np.diff(half.qdd_d, axis=0)).max()
    assert step2 / step1 == pytest.approx(0.5, abs=0.05)


def test_multisine_phases_schroeder_or_seeded_random():
    a, _ = _multisine()
    b, _ = _multisine(phases="random", seed=1)
    c, _ = _multisine(phases="random", seed=1)
    d, _ = _multisine(phases="random", seed=2)
    k = np.arange(1, 7)
    np.testing.assert_allclose(a.phases_rad[0], -math.pi * k * (k - 1) / 6)
    np.testing.assert_array_equal(b.phases_rad, c.phases_rad)
    assert not np.allclose(b.phases_rad, d.phases_rad)


def test_multisine_refuses_a_band_too_narrow_for_its_lines():
    with pytest.raises(ValueError, match="holds 3 lines"):
        MultisineOptions(f_min_hz=1.0, f_max_hz=1.5, period_s=4.0, lines_per_joint=2)
    with pytest.raises(ValueError, match="below f_max_hz"):
        MultisineOptions(f_min_hz=2.0, f_max_hz=1.0)


def test_multisine_is_found_by_name():
    cls, info = paths.resolve("multisine")
    assert cls is Multisine and info.origin == "built-in"


# ----------------------------------------------------------------------------- waypoints
SQUARE = """# a square with a rise
t, x, y, z
0.0, -0.04, -0.04, -0.40
0.6,  0.04, -0.04, -0.40
1.2,  0.04,  0.04, -0.36
1.8, -0.04,  0.04, -0.40
2.4, -0.04, -0.04, -0.40
"""
JOINTS = """q1, q2, q3, t
0.50, 0.50, 0.50, 0.0
0.70, 0.40, 0.55, 0.7
0.45, 0.60, 0.50, 1.5
0.50, 0.50, 0.50, 2.0
"""


def _csv(tmp_path, text: str, name: str = "w.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _waypoints(tmp_path, text: str, **kw):
    from hil.robot.paths.waypoints import Waypoints, WaypointsOptions

    return Waypoints(P, WaypointsOptions(file=_csv(tmp_path, text), **kw))


@pytest.mark.parametrize("interpolation", ["spline", "stop"])
@pytest.mark.parametrize("text", [SQUARE, JOINTS], ids=["task", "joint"])
def test_waypoints_pass_through_the_points_at_their_times(tmp_path, text, interpolation):
    w = _waypoints(tmp_path, text, interpolation=interpolation)
    ref = w.tabulate(DT)
    idx = np.round(w.knots / DT).astype(int)
    np.testing.assert_allclose(w.knots, w.file.t)  # the file's times, on the 1 ms grid here
    side = ref.x_d if w.file.space == "task" else ref.q_d
    np.testing.assert_allclose(side[idx], w.file.points, atol=1e-12)
    for k in (0, -1):
        np.testing.assert_allclose(ref.qd_d[k], 0.0, atol=1e-9)
        np.testing.assert_allclose(ref.qdd_d[k], 0.0, atol=1e-6)
    if interpolation == "stop":  # at rest at every point
        np.testing.assert_allclose(ref.qd_d[idx], 0.0, atol=1e-9)
    else:  # a spline goes through without stopping
        assert np.abs(ref.qd_d[idx[1:-1]]).max() > 0.01


@pytest.mark.parametrize("interpolation", ["spline", "stop"])
def test_waypoints_give_exact_derivatives_and_a_continuous_qdd(tmp_path, interpolation):
    w = _waypoints(tmp_path, SQUARE, interpolation=interpolation)
    ref = w.tabulate(DT)
    assert np.abs(_d4(ref.q_d, DT) - ref.qd_d[2:-2]).max() < 1e-6
    assert np.abs(_d4(ref.qd_d, DT) - ref.qdd_d[2:-2]).max() < 1e-3
    # continuous qdd, through the joins at the points too: the largest change of qdd from one
    # sample to the next halves with the step (a jump in qdd would not)
    half = w.tabulate(DT / 2)
    step1 = np.abs(np.diff(ref.qdd_d, axis=0)).max()
    step2 = np.abs(np.diff(half.qdd_d, axis=0)).max()
    assert step2 / step1 == pytest.approx(0.5, abs=0.05)


def _untimed(text: str) -> str:
    lines = [ln for ln in text.splitlines() if not ln.startswith("#")]
    return "\n".join(", ".join(c.strip() for c in ln.split(",")[1:]) for ln in lines) + "\n"


@pytest.mark.parametrize("interpolation", ["spline", "stop"])
def test_untimed_waypoints_are_timed_from_the_speed_and_acceleration_limits(tmp_path, interpolation):
    text = _untimed(SQUARE)
    assert text.startswith("x, y, z")
    by_speed = _waypoints(tmp_path, text, interpolation=interpolation, max_speed=0.2, max_accel=100.0)
    ref = by_speed.tabulate(1e-4)
    assert np.linalg.norm(ref.xd_d, axis=1).max() == pytest.approx(0.2, rel=2e-3)  # binds, is met
    assert np.linalg.norm(ref.xdd_d, axis=1).max() < 100.0
    by_accel = _waypoints(tmp_path, text, interpolation=interpolation, max_speed=10.0, max_accel=1.0)
    ref = by_accel.tabulate(1e-4)
    assert np.linalg.norm(ref.xdd_d, axis=1).max() == pytest.approx(1.0, rel=2e-3)
    assert np.linalg.norm(ref.xd_d, axis=1).max() < 10.0
    np.testing.assert_allclose(by_accel.evaluate(by_accel.knots)[0], by_accel.file.points, atol=1e-12)


@pytest.mark.parametrize(
    ("text", "kw", "match"),
    [
        ("t, x, y\n0, 0, 0\n1, 0.01, 0\n", {}, r"line 1: missing column 'z'"),
        ("t, x, y, zz\n0, 0, 0, -0.4\n1, 0, 0, -0.4\n", {}, r"unknown column 'zz'"),
        ("t, x, y, z, q1\n", {}, r"not both"),
        (
            "t, x, y, z\n0, 0, 0, -0.4\n0.5, 0, nan, -0.4\n1, 0, 0, -0.4\n",
            {},
            r"line 3 \(t = 0\.500 s\): y is not a finite",
        ),
        (
            "t, x, y, z\n0, 0, 0, -0.4\n0.5, 0, 0.01, -0.4\n0.4, 0, 0, -0.4\n",
            {},
            r"line 4 \(t = 0\.400 s\): the times must increase",
        ),
        (
            "t, x, y, z\n0, 0, 0, -0.4\n0.5, 0, 0.01, -0.4\n0.5, 0, 0, -0.4\n",
            {},
            r"line 4 \(t = 0\.500 s\): the times must increase",
        ),
        ("t, x, y, z\n0, 0, 0, -0.4\n1, 0, abc, -0.4\n", {}, r"line 3: y = 'abc' is not a number"),
        ("t, x, y, z\n0, 0, 0, -0.4\n1, 0, -0.4\n", {}, r"line 3: 3 values for 4 columns"),
        ("t, x, y, z\n0, 0, 0, -0.4\n", {}, r"1 point\(s\)"),
        ("# nothing\n", {}, r"no header row"),
        ("x, y, z\n0, 0, -0.4\n0, 0, -0.4\n", {"max_speed": 0.1}, r"line 3: the same point"),
        ("x, y, z\n0, 0, -0.4\n0, 0.01, -0.4\n", {}, r"give max_speed and/or max_accel"),
        ("t, x, y, z\n0, 0, 0, -0.4\n1, 0, 0.01, -0.4\n", {"max_speed": 0.1}, r"has a t column"),
    ],
)
def test_a_bad_waypoint_file_is_refused_with_its_line_and_time(tmp_path, text, kw, match):
    with pytest.raises(paths.PathError, match=match):
        _waypoints(tmp_path, text, **kw)


def test_a_missing_waypoint_file_is_named(tmp_path):
    from hil.robot.paths.waypoints import Waypoints, WaypointsOptions

    with pytest.raises(paths.PathError, match=r"no such file .*nope\.csv"):
        Waypoints(P, WaypointsOptions(file=tmp_path / "nope.csv"))
    with pytest.raises(paths.PathError, match="needs its options"):
        Waypoints(P)


# ----------------------------------------------------------------------------- hold
def test_hold_stands_still_at_its_pose():
    from hil.robot.paths.hold import Hold, HoldOptions

    ref = Hold(P, HoldOptions(duration_s=0.5, xyz_m=(0.02, -0.01, -0.45))).tabulate(DT)
    assert len(ref) == 501
    np.testing.assert_allclose(ref.x_d, np.tile([0.02, -0.01, -0.45], (501, 1)), atol=1e-12)
    assert not ref.qd_d.any() and not ref.qdd_d.any()
    q = (0.4, 0.6, 0.5)
    ref = Hold(P, HoldOptions(duration_s=0.1, q_rad=q)).tabulate(DT)
    np.testing.assert_allclose(ref.q_d, np.tile(q, (101, 1)))


# ----------------------------------------------------------------------------- the checks
def _joint_move(q0, q1, T: float = 1.0):
    """A rest-to-rest joint move (the 9th-degree law) as a Reference, with its law."""
    from hil.robot.trajectory import approach

    return approach(P, q0, q1, DT, duration_s=T)


def _first_after(f, level: float, T: float) -> float:
    """The first sample time t = k DT with f(t / T) > level, f increasing on [0, 1/2] or [0, 1]
    (found by root finding on the law itself, not by the checker's code)."""
    from scipy.optimize import brentq

    tau = brentq(lambda u: f(u) - level, 1e-9, 0.5 if f(0.5) > level else 1.0, xtol=1e-14)
    return math.floor(tau * T / DT + 1e-9) * DT + DT


def _sig(u):
    from hil.robot.trajectory import sigma9

    return float(sigma9(u)[0])


def _dsig(u):
    from hil.robot.trajectory import sigma9

    return float(sigma9(u)[1])


def test_check_refuses_a_path_over_the_joint_range_at_its_first_time():
    from hil.robot.paths.checks import PathLimits, PathRefusedError, check_reference

    ref = _joint_move((0.5, 0.5, 0.5), (0.5, 0.9, 0.5))
    lim = PathLimits(torque_limit_nm=23.0, q_max_rad=0.8, keys={"q_max_rad": "safety.joint_max_rad"})
    with pytest.raises(PathRefusedError) as e:
        check_reference(P, ref, lim)
    expect = _first_after(_sig, (0.8 - 0.5) / 0.4, 1.0)
    assert e.value.t_s == pytest.approx(expect, abs=1e-12)
    assert f"at t = {expect:.3f} s joint 2 at " in str(e.value)
    assert "above its range limit 0.8 rad (safety.joint_max_rad)" in str(e.value)
    check_reference(P, ref, PathLimits(torque_limit_nm=23.0, q_max_rad=0.95))  # within: passes


def test_check_refuses_a_path_over_the_speed_limit_at_its_first_time():
    from hil.robot.paths.checks import PathLimits, PathRefusedError, check_reference

    ref = _joint_move((0.5, 0.5, 0.5), (0.5, 0.5, 0.9), T=0.5)
    peak = float(np.abs(ref.qd_d).max())
    with pytest.raises(PathRefusedError) as e:
        check_reference(P, ref, PathLimits(torque_limit_nm=23.0, qd_max_radps=0.8 * peak))
    # |qd| = 0.4 sigma'(t / T) / T
    expect = _first_after(_dsig, 0.8 * peak * 0.5 / 0.4, 0.5)
    assert e.value.t_s == pytest.approx(expect, abs=1e-12)
    assert "joint 3 moves at" in e.value.reason and "above the speed limit" in e.value.reason


def test_check_refuses_a_path_leaving_the_workspace_at_its_first_time():
    from hil.robot.paths.checks import PathLimits, PathRefusedError, check_reference
    from hil.robot.trajectory import sigma9

    T = 1.0
    t = paths.time_grid(T, DT)
    s, ds, dds = sigma9(t / T)
    x = np.zeros((len(t), 3))
    x[:, 0] = 0.1 * s  # 0 -> 0.1 m along x at z = -0.4
    x[:, 2] = -0.4
    xd = np.zeros_like(x)
    xdd = np.zeros_like(x)
    xd[:, 0] = 0.1 * ds / T
    xdd[:, 0] = 0.1 * dds / T**2
    ref = paths.reference_from_task(P, t, x, xd, xdd, DT)
    with pytest.raises(PathRefusedError) as e:
        check_reference(P, ref, PathLimits(torque_limit_nm=23.0, workspace_radius_m=0.07))
    assert e.value.t_s == pytest.approx(_first_after(_sig, 0.7, T), abs=1e-12)
    assert "beyond the workspace radius 0.07 m" in e.value.reason
    # the singularity margins: the same path, with a margin no pose of it has
    with pytest.raises(PathRefusedError, match=r"at t = 0\.000 s .* singularity"):
        check_reference(P, ref, PathLimits(torque_limit_nm=23.0, min_margin=0.99))


def test_check_refuses_a_path_over_the_torque_limit_at_its_first_time():
    from hil.robot import model
    from hil.robot.paths.checks import PathLimits, PathRefusedError, check_reference

    ref = _joint_move((0.3, 0.3, 0.3), (0.9, 0.3, 0.3), T=0.3)
    heavy = P.with_payload(2.0)
    tau = np.array(
        [
            model.inverse_dynamics(heavy, q, qd, qdd)
            for q, qd, qdd in zip(ref.q_d, ref.qd_d, ref.qdd_d, strict=True)
        ]
    )
    limit = 0.8 * float(np.abs(tau).max())
    k = int(np.argmax((np.abs(tau) > limit).any(axis=1)))
    assert 0 < k < len(ref) - 1
    lim = PathLimits(torque_limit_nm=limit, keys={"torque_limit_nm": "safety.torque_limit_nm"})
    with pytest.raises(PathRefusedError) as e:
        check_reference(heavy, ref, lim)
    assert e.value.t_s == pytest.approx(k * DT, abs=1e-12)
    j = int(np.argmax(np.abs(tau[k])))
    kp, jp = np.unravel_index(int(np.argmax(np.abs(tau))), tau.shape)
    assert e.value.reason == (
        f"joint {j + 1} needs {abs(tau[k, j]):.1f} N m with a 2.0 kg payload, above the {limit} N m "
        f"torque limit (safety.torque_limit_nm); the path's peak is {abs(tau[kp, jp]):.1f} N m (joint "
        f"{jp + 1} at t = {kp * DT:.3f} s)"
    )
    check_reference(P, ref, PathLimits(torque_limit_nm=float(np.abs(tau).max())))  # lighter: passes


def test_check_takes_the_earliest_of_several_faults():
    from hil.robot.paths.checks import PathLimits, PathRefusedError, check_reference

    ref = _joint_move((0.5, 0.5, 0.5), (0.5, 0.9, 0.5))
    speed = _first_after(_dsig, 0.1 / 0.4, 1.0)  # |qd| > 0.1 rad/s: early in the move
    joint = _first_after(_sig, 0.5, 1.0)  # q2 > 0.7 rad: at mid-move
    assert speed < joint
    with pytest.raises(PathRefusedError) as e:
        check_reference(P, ref, PathLimits(torque_limit_nm=23.0, q_max_rad=0.7, qd_max_radps=0.1))
    assert e.value.t_s == pytest.approx(speed, abs=1e-12) and "speed" in e.value.reason


def test_check_refuses_a_path_that_does_not_end_at_rest_or_is_off_the_period():
    from hil.robot.paths.checks import PathLimits, PathRefusedError, check_reference
    from hil.robot.trajectory import Reference

    ref = _joint_move((0.5, 0.5, 0.5), (0.5, 0.9, 0.5))
    n = len(ref) // 2  # cut mid-move
    cut = Reference(
        t=ref.t[:n].copy(), x_d=ref.x_d[:n].copy(), xd_d=ref.xd_d[:n].copy(), xdd_d=ref.xdd_d[:n].copy(),
        q_d=ref.q_d[:n].copy(), qd_d=ref.qd_d[:n].copy(), qdd_d=ref.qdd_d[:n].copy(), dt_s=DT,
    )  # fmt: skip
    with pytest.raises(
        PathRefusedError, match=rf"at t = {ref.t[n - 1]:.3f} s the path does not end at rest: joint 2"
    ):
        check_reference(P, cut, PathLimits(torque_limit_nm=23.0))
    with pytest.raises(PathRefusedError, match=r"not sampled at t = k x 0.002 s"):
        check_reference(P, ref, PathLimits(torque_limit_nm=23.0, period_s=0.002))


# ----------------------------------------------------------------------------- a user's kind
@dataclass(frozen=True)
class CircleOptions:
    radius_m: float = field(default=0.03, metadata={"range": (0.0, 0.3), "help": "radius [m]"})
    turns: int = field(default=1, metadata={"range": (1, 100), "help": "turns"})


class Circle(paths.Trajectory):
    """A user's kind, written against the public API only: a horizontal circle at z = -0.4 m,
    the angle on the rest-to-rest law."""

    name = "circle"
    Options = CircleOptions

    def setup(self):
        self.duration_s = 1.5 * self.options.turns

    def tabulate(self, dt):
        t = paths.time_grid(self.duration_s, dt)
        s, ds, dds = paths.smooth_step(t / self.duration_s)
        th, w, a = (
            2 * math.pi * self.options.turns * np.array([s, ds / self.duration_s, dds / self.duration_s**2])
        )
        r = self.options.radius_m
        x = np.stack([r * np.cos(th) - r, r * np.sin(th), np.full_like(th, -0.4)], axis=1)
        xd = np.stack([-r * np.sin(th) * w, r * np.cos(th) * w, 0 * th], axis=1)
        xdd = np.stack(
            [
                -r * np.cos(th) * w * w - r * np.sin(th) * a,
                -r * np.sin(th) * w * w + r * np.cos(th) * a,
                0 * th,
            ],
            axis=1,
        )
        return paths.reference_from_task(self.params, t, x, xd, xdd, dt)


class Broken(Circle):
    name = "broken"

    def tabulate(self, dt):
        raise ZeroDivisionError("the user's bug")


class NoTabulate(paths.Trajectory):
    name = "no_tabulate"
    Options = CircleOptions


def _cfg(**trajectory):
    from hil.rig import rigconfig

    return rigconfig.build({"trajectory": trajectory, "telemetry": {"enabled": False}})


def test_a_users_kind_by_import_path_runs_through_the_rig_checks():
    from hil.rig import runner

    cfg = _cfg(kind="tests.hil.test_paths:Circle", circle={"radius_m": 0.05, "turns": 2})
    assert cfg.trajectory.options == CircleOptions(radius_m=0.05, turns=2)
    ref = runner.reference_for(cfg)
    assert ref.duration_s == pytest.approx(3.0)
    np.testing.assert_allclose(ref.x_d[-1], [0.0, 0.0, -0.4], atol=1e-12)
    # [trajectory.options] is the generic name of the sub-table
    assert _cfg(kind="tests.hil.test_paths:Circle", options={"turns": 3}).trajectory.options.turns == 3


def test_a_users_kind_is_validated_and_its_failures_refused():
    from hil.config import ConfigError
    from hil.rig import runner

    with pytest.raises(ConfigError, match=r"trajectory\.circle\.radius_m: 0\.5 is out of range"):
        _cfg(kind="tests.hil.test_paths:Circle", circle={"radius_m": 0.5})
    with pytest.raises(
        ConfigError, match=r"trajectory\.circle\.radious_m: unknown key; did you mean 'radius_m'"
    ):
        _cfg(kind="tests.hil.test_paths:Circle", circle={"radious_m": 0.5})
    with pytest.raises(ConfigError, match=r"trajectory\.kind: .* must define tabulate"):
        _cfg(kind="tests.hil.test_paths:NoTabulate")
    with pytest.raises(
        ConfigError, match=r"trajectory\.kind: .* is not a subclass of hil\.robot\.paths\.Trajectory"
    ):
        _cfg(kind="tests.hil.test_paths:CircleOptions")
    with pytest.raises(ConfigError, match=r"has no attribute 'Nope'"):
        _cfg(kind="tests.hil.test_paths:Nope")
    with pytest.raises(
        runner.RigError, match=r"kind 'tests.hil.test_paths:Broken' raised ZeroDivisionError: the user's bug"
    ) as e:
        runner.reference_for(_cfg(kind="tests.hil.test_paths:Broken"))
    assert e.value.exit_code == 2
    # a circle too large for the workspace: refused by the rig's checks at its first time
    with pytest.raises(
        runner.RigError, match=r"before anything moves: at t = \d+\.\d{3} s the plate is .* workspace radius"
    ):
        runner.reference_for(_cfg(kind="tests.hil.test_paths:Circle", circle={"radius_m": 0.16}))


def test_a_kind_is_found_by_its_entry_point(tmp_path, monkeypatch):
    dist = tmp_path / "user_paths-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: user-paths\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[hil.trajectories]\ncircle = tests.hil.test_paths:Circle\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cls, info = paths.resolve("circle")
    assert cls is Circle and info.origin == "entry point of user-paths 1.0"
    names = {i.name: i.origin for i in paths.available()}
    assert names["circle"] == "entry point of user-paths 1.0" and names["multisine"] == "built-in"
    assert _cfg(kind="circle", circle={"turns": 2}).trajectory.options.turns == 2


# ----------------------------------------------------------------------------- the config
def test_todays_pick_and_place_keys_keep_working():
    from hil.rig import runner
    from hil.robot.paths.pick_and_place import PickAndPlaceOptions
    from hil.robot.trajectory import PickAndPlace

    cfg = _cfg(accel_g=5.0, cycles=1, z_m=-0.45)
    assert cfg.trajectory.kind == "pick_and_place" and cfg.trajectory.options is None
    assert cfg.trajectory.kind_options() == PickAndPlaceOptions(accel_g=5.0, cycles=1, z_m=-0.45)
    ref = runner.reference_for(cfg)
    old = PickAndPlace(P, 5.0, cycles=1, z_m=-0.45).tabulate(cfg.loop.period_s)
    np.testing.assert_array_equal(ref.q_d, old.q_d)
    np.testing.assert_array_equal(ref.qdd_d, old.qdd_d)
    assert _cfg(kind="pick_and_place", accel_g=5.0).trajectory.accel_g == 5.0


@pytest.mark.parametrize(
    ("table", "match"),
    [
        (
            {"kind": "multisin"},
            r"trajectory\.kind: unknown trajectory kind 'multisin'; did you mean 'multisine'",
        ),
        (
            {"kind": "multisine", "multisine": {"amplitude_rad": 2.0}},
            r"trajectory\.multisine\.amplitude_rad: 2 is out",
        ),
        ({"kind": "multisine", "accel_g": 5.0}, r"trajectory\.accel_g: an option of kind 'pick_and_place'"),
        (
            {"kind": "hold", "multisine": {}},
            r"trajectory\.multisine: the options of kind 'multisine', but trajectory\.kind = 'hold'",
        ),
        (
            {"multisine": {}},
            r"trajectory\.multisine: the options of kind 'multisine', but trajectory\.kind = 'pick_and",
        ),
        (
            {"options": {"accel_g": 3.0}},
            r"kind 'pick_and_place' takes its options directly in \[trajectory\]",
        ),
        ({"kind": "waypoints"}, r"trajectory\.waypoints\.file: missing required key"),
        (
            {"kind": "waypoints", "waypoints": {"file": "a.csv", "interpolation": "linear"}},
            r"'linear' is not one of",
        ),
    ],
)
def test_bad_trajectory_sections_are_config_errors_with_the_key(table, match):
    from hil.config import ConfigError

    with pytest.raises(ConfigError, match=match):
        _cfg(**table)


def test_a_relative_csv_is_taken_from_the_config_files_folder(tmp_path, monkeypatch):
    from hil.rig import rigconfig, runner

    folder = tmp_path / "cfgs"
    folder.mkdir()
    _csv(folder, SQUARE, "path.csv")
    (folder / "rig.toml").write_text(
        '[trajectory]\nkind = "waypoints"\n[trajectory.waypoints]\nfile = "path.csv"\n'
    )
    monkeypatch.chdir(tmp_path)  # not where the file is
    cfg = rigconfig.load("cfgs/rig.toml")
    assert cfg.trajectory.options.file == (folder / "path.csv").resolve()
    assert runner.reference_for(cfg).duration_s == pytest.approx(2.4)


def test_the_resolved_trajectory_reads_back_the_same():
    from hil.config import as_jsonable
    from hil.rig import rigconfig

    def no_none(v):
        return {k: no_none(x) for k, x in v.items() if x is not None} if isinstance(v, dict) else v

    for cfg in (_cfg(accel_g=3.0), _cfg(kind="multisine", multisine={"seed": 3, "phases": "random"})):
        again = rigconfig.build(no_none({"trajectory": as_jsonable(cfg.trajectory)}))
        assert again.trajectory == cfg.trajectory


def test_hil_check_prints_the_kind_its_options_and_refuses_a_bad_path(tmp_path):
    import subprocess
    import sys
    import tomllib

    _csv(tmp_path, SQUARE, "path.csv")
    good = tmp_path / "good.toml"
    good.write_text('[trajectory]\nkind = "waypoints"\n[trajectory.waypoints]\nfile = "path.csv"\n')
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[trajectory]\nkind = "hold"\n[trajectory.hold]\nxyz_m = [0.0, 0.0, -0.4]\n'
        "[safety]\nworkspace_z_max_m = -0.5\n"
    )
    run = [sys.executable, "-m", "hil", "check", "--config"]
    out = subprocess.run([*run, str(good)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert (
        "# trajectory: kind 'waypoints' (built-in, hil.robot.paths.waypoints:Waypoints), 2.400 s"
        in out.stdout
    )
    doc = tomllib.loads(out.stdout)
    assert doc["trajectory"] == {
        "kind": "waypoints",
        "waypoints": {"file": str((tmp_path / "path.csv").resolve()), "interpolation": "spline"},
    }
    out = subprocess.run([*run, str(bad)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert (
        "trajectory refused before anything moves: at t = 0.000 s the plate at z = -0.4 m is outside"
        in out.stderr
    )
    assert "(safety.workspace_z_max_m)" in out.stderr


def test_the_rig_checks_against_the_tightest_limit_and_names_its_key():
    from hil.rig import rigconfig, runner

    base = {"trajectory": {"kind": "hold"}, "telemetry": {"enabled": False}}
    lim = runner.path_limits(rigconfig.build(base))
    assert (lim.torque_limit_nm, lim.keys["torque_limit_nm"]) == (23.0, "safety.torque_limit_nm")
    assert (lim.q_max_rad, lim.keys["q_max_rad"]) == (1.5, "safety.joint_max_rad")  # tighter than the plant's
    cfg = rigconfig.build(
        {**base, "robot": {"torque_limit_nm": 0.1}, "emulator": {"plant": {"q_max_rad": 1.0}}}
    )
    lim = runner.path_limits(cfg)
    assert (lim.torque_limit_nm, lim.keys["torque_limit_nm"]) == (0.1, "robot.torque_limit_nm")
    assert (lim.q_max_rad, lim.keys["q_max_rad"]) == (1.0, "emulator.plant.q_max_rad")
    with pytest.raises(
        runner.RigError,
        match=r"at t = 0\.000 s joint 1 needs 0\.7 N m, above the 0\.1 N m torque limit "
        r"\(robot\.torque_limit_nm\)",
    ):
        runner.reference_for(cfg)
    # real drives: the emulator's plant is not the robot
    drives = rigconfig.build({**base, "rig": {"target": "drives"}, "emulator": {"plant": {"q_max_rad": 1.0}}})
    assert runner.path_limits(drives).q_max_rad == 1.5


@pytest.mark.parametrize("name", ["waypoints.toml", "multisine.toml"])
def test_the_shipped_example_configs_pass_the_checks(name):
    from pathlib import Path

    from hil.rig import rigconfig, runner

    cfg = rigconfig.load(Path(__file__).resolve().parents[2] / "configs" / name)
    assert cfg.trajectory.kind == name.removesuffix(".toml") and cfg.loop.mode == "lockstep"
    assert cfg.rig.target == "embedded" and cfg.can.interface == "virtual"
    assert runner.reference_for(cfg).duration_s > 2.0


def test_a_kind_set_in_code_without_options_gets_its_defaults():
    import dataclasses

    from hil.rig import runner
    from hil.robot.paths.hold import HoldOptions

    cfg = _cfg()
    cfg = cfg.replace(trajectory=dataclasses.replace(cfg.trajectory, kind="hold"))
    assert cfg.trajectory.kind_options() is None
    assert runner.reference_for(cfg).duration_s == pytest.approx(HoldOptions().duration_s)


@pytest.mark.parametrize(
    ("safety", "match"),
    [
        (
            {"joint_max_rad": 0.2},
            r"joint \d at 0\.2\d* rad is above its range limit 0\.2 rad \(safety\.joint_max_rad\)",
        ),
        (
            {"joint_min_rad": 0.05},
            r"joint \d at 0\.0\d* rad is below its range limit 0\.05 rad \(safety\.joint_min_rad\)",
        ),
        (
            {"max_speed_rad_s": 0.3},
            r"joint \d moves at 0\.3\d* rad/s, above the speed limit 0\.3 rad/s \(safety\.max_speed_rad_s\)",
        ),
    ],
)
def test_the_rig_refuses_a_path_over_its_joint_range_or_speed_with_the_key(safety, match):
    from hil.rig import rigconfig, runner
    from hil.robot.paths.checks import PathRefusedError, check_reference

    ms = {"amplitude_rad": 0.15, "period_s": 4.0, "periods": 1, "lines_per_joint": 4, "fade_s": 0.5}
    cfg = rigconfig.build({"trajectory": {"kind": "multisine", "multisine": ms}, "safety": safety})
    with pytest.raises(runner.RigError, match=r"before anything moves: at t = \d\.\d{3} s " + match) as e:
        runner.reference_for(cfg)
    assert e.value.exit_code == 2
    # the time is the first sample over the limit (the reference itself, without the rig)
    ref = Multisine(P, MultisineOptions(**ms)).tabulate(DT)
    with pytest.raises(PathRefusedError) as first:
        check_reference(P, ref, runner.path_limits(cfg))
    k = round(first.value.t_s / DT)
    lim = runner.path_limits(cfg)
    over = (ref.q_d > lim.q_max_rad) | (ref.q_d < lim.q_min_rad) | (np.abs(ref.qd_d) > lim.qd_max_radps)
    assert over[k].any() and not over[:k].any()
    assert f"at t = {first.value.t_s:.3f} s" in str(e.value)
