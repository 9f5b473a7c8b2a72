"""RISE (eq. 9), TVF-RISE (eq. 18-19) and PD: formulas, equivalences, bounds, validation."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from hil.control import controllers
from hil.control.controllers import (
    PAPER_RISE,
    PAPER_TVF_RISE,
    PD,
    RISE,
    TVFRISE,
    GainError,
    GainWarning,
    PDGains,
    RISEGains,
    TVFRISEGains,
    alpha2_gain,
    ks_gain,
    make_controller,
)
from hil.data import record

DT = 1e-3


def _signals(n: int = 1500, seed: int = 3) -> tuple[np.ndarray, ...]:
    """Open-loop test signals: a smooth reference and a noisy 'measurement' around it, with
    errors large enough to cross both thresholds delta1 and delta2 of eq. 19."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    w = np.array([3.0, 5.0, 7.0])
    q_d = 0.3 * np.sin(w * t[:, None])
    qd_d = 0.3 * w * np.cos(w * t[:, None])
    err = 0.004 * np.sin(11.0 * t[:, None] + np.array([0.0, 1.0, 2.0])) + 0.002
    err += 1e-4 * rng.standard_normal((n, 3))
    q = q_d - err
    qd = qd_d - 0.05 * np.cos(13.0 * t[:, None]) + 0.02 * rng.standard_normal((n, 3))
    return q_d, qd_d, q, qd


def _run(ctl, q_d, qd_d, q, qd) -> dict[str, np.ndarray]:
    n = q.shape[0]
    out = {k: np.zeros((n, 3)) for k in ("tau", "e1", "e2", "int_e2", "gain_ks", "gain_alpha")}
    ctl.reset(q_d[0], qd_d[0], q[0], qd[0])
    for k in range(n):
        out["tau"][k] = ctl.step(q_d[k], qd_d[k], q[k], qd[k], DT)
        for name in ("e1", "e2", "int_e2", "gain_ks", "gain_alpha"):
            out[name][k] = getattr(ctl.diag, name)
    return out


def _reference_rise(g: RISEGains, q_d, qd_d, q, qd) -> np.ndarray:
    """eq. 9 evaluated in one vectorised pass, trapezoidal integrals from scipy."""
    e2 = (qd_d - qd) + g.alpha1 * (q_d - q)
    s = cumulative_trapezoid(e2, dx=DT, axis=0, initial=0.0)
    b = cumulative_trapezoid(g.beta * np.sign(e2), dx=DT, axis=0, initial=0.0)
    return (g.ks + 1) * e2 - (g.ks + 1) * e2[0] + (g.ks + 1) * g.alpha2 * s + b


def _reference_tvf(g: TVFRISEGains, q_d, qd_d, q, qd) -> np.ndarray:
    """eq. 18 with eq. 19a-19b, vectorised; the integrand of eq. 18 uses alpha_2(∫e2)."""
    e2 = (qd_d - qd) + g.alpha1 * (q_d - q)
    s = cumulative_trapezoid(e2, dx=DT, axis=0, initial=0.0)
    ks = np.where(np.abs(e2) > g.delta1, g.ks0 * np.abs(e2) ** (g.eps1 - 1), 0.0)
    ks = np.where(np.abs(e2) <= g.delta1, g.ks0 * g.delta1 ** (g.eps1 - 1), ks)
    a2 = np.where(np.abs(s) > g.delta2, g.alpha20 * np.abs(s) ** (g.eps2 - 1), 0.0)
    a2 = np.where(np.abs(s) <= g.delta2, g.alpha20 * g.delta2 ** (g.eps2 - 1), a2)
    i_g = cumulative_trapezoid((g.ks0 + 1) * a2 * e2, dx=DT, axis=0, initial=0.0)
    b = cumulative_trapezoid(g.beta * np.sign(e2), dx=DT, axis=0, initial=0.0)
    return (ks + 1) * e2 - (ks[0] + 1) * e2[0] + i_g + b


def test_rise_matches_vectorised_eq9():
    sig = _signals()
    out = _run(RISE(), *sig)
    np.testing.assert_allclose(out["tau"], _reference_rise(PAPER_RISE, *sig), rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(out["gain_ks"], PAPER_RISE.ks + 1)
    np.testing.assert_allclose(out["gain_alpha"], (PAPER_RISE.ks + 1) * PAPER_RISE.alpha2)


def test_tvf_rise_matches_vectorised_eq18_19():
    sig = _signals()
    out = _run(TVFRISE(), *sig)
    ref = _reference_tvf(PAPER_TVF_RISE, *sig)
    np.testing.assert_allclose(out["tau"], ref, rtol=1e-10, atol=1e-10)
    # the run must exercise both branches of both gains, else the check above is weak
    e2, s = np.abs(out["e2"]), np.abs(out["int_e2"])
    assert (e2 > PAPER_TVF_RISE.delta1).any() and (e2 <= PAPER_TVF_RISE.delta1).any()
    assert (s > PAPER_TVF_RISE.delta2).any() and (s <= PAPER_TVF_RISE.delta2).any()


def test_tvf_with_unit_exponents_is_rise_sample_for_sample():
    sig = _signals()
    g = PAPER_TVF_RISE
    tvf = make_controller("tvf_rise", eps1=1.0, eps2=1.0)
    rise = make_controller("rise", alpha1=g.alpha1, ks=g.ks0, alpha2=g.alpha20, beta=g.beta)
    a, b = _run(tvf, *sig), _run(rise, *sig)
    scale = np.max(np.abs(b["tau"]))
    assert scale > 1.0  # a non-trivial run
    for name in ("tau", "e2", "int_e2", "gain_ks", "gain_alpha"):
        np.testing.assert_allclose(a[name], b[name], rtol=1e-12, atol=1e-12 * scale, err_msg=name)


@pytest.mark.parametrize("kind", ["rise", "tvf_rise"])
def test_u0_is_zero(kind):
    rng = np.random.default_rng(7)
    for _ in range(20):
        ctl = make_controller(kind)
        q_d, qd_d, q, qd = (rng.normal(scale=s, size=3) for s in (0.5, 2.0, 0.5, 2.0))
        ctl.reset(q_d, qd_d, q, qd)
        tau = ctl.step(q_d, qd_d, q, qd, DT)
        assert np.abs(ctl.diag.e2).min() > 0.0
        np.testing.assert_array_equal(tau, 0.0)


def test_tvf_gains_within_eq20_bounds():
    sig = _signals(n=3000, seed=11)
    g = PAPER_TVF_RISE
    out = _run(TVFRISE(), *sig)
    e2_inf = np.abs(out["e2"]).max()
    s_inf = max(np.abs(out["int_e2"]).max(), g.delta2)
    ks = out["gain_ks"] - 1.0
    a2 = out["gain_alpha"] / (g.ks0 + 1.0)
    tol = 1e-12
    # eq. 20a: k_s0 ||e2||^(eps1-1) <= K_s <= k_s0 delta1^(eps1-1)
    assert ks.min() >= g.ks0 * e2_inf ** (g.eps1 - 1) - tol
    assert ks.max() <= g.bound_ks_max() + tol
    assert np.isclose(ks.max(), g.bound_ks_max())  # reached inside the dead zone
    # eq. 20b: alpha20 delta2^(eps2-1) <= alpha_2 <= alpha20 ||∫e2||^(eps2-1)
    assert a2.min() >= g.bound_alpha2_min() - tol
    assert a2.max() <= g.alpha20 * s_inf ** (g.eps2 - 1) + tol
    assert (out["gain_ks"] > 1.0).all() and (out["gain_alpha"] > 0.0).all()


def test_rise_hand_computed_two_steps():
    # alpha1 = 2, ks = 1, alpha2 = 1, beta = 0.5, dt = 0.1
    ctl = RISE(RISEGains(alpha1=2.0, ks=1.0, alpha2=1.0, beta=0.5))
    z = np.zeros(3)
    q0 = np.array([0.1, -0.2, 0.0])
    ctl.reset(z, z, q0, z)
    np.testing.assert_array_equal(ctl.step(z, z, q0, z, 0.1), 0.0)
    np.testing.assert_allclose(ctl.diag.e2, [-0.2, 0.4, 0.0])
    # step 1: e1 = (0, .1, -.05), e1dot = (-1, 0, 1) -> e2 = (-1, .2, .9)
    # S = .05 (e2_0 + e2_1) = (-.06, .03, .045); B = .5 * .05 (sgn0 + sgn1) = (-.05, .05, .025)
    # u = 2 e2 - 2 e2_0 + 2 S + B
    tau = ctl.step(z, z, np.array([0.0, -0.1, 0.05]), np.array([1.0, 0.0, -1.0]), 0.1)
    np.testing.assert_allclose(ctl.diag.int_e2, [-0.06, 0.03, 0.045], atol=1e-15)
    np.testing.assert_allclose(tau, [-1.77, -0.29, 1.915], atol=1e-14)


def test_tvf_rise_hand_computed_two_steps():
    g = TVFRISEGains(alpha1=2.0, ks0=1.0, alpha20=1.0, beta=0.5, eps1=0.5, delta1=0.25, eps2=1.5, delta2=0.04)
    ctl = TVFRISE(g)
    z = np.zeros(3)
    q0 = np.array([0.1, -0.2, 0.0])
    ctl.reset(z, z, q0, z)
    np.testing.assert_array_equal(ctl.step(z, z, q0, z, 0.1), 0.0)
    # t0: e2_0 = (-.2, .4, 0); K_s(e2_0) = (0.25^-.5, 0.4^-.5, 0.25^-.5) = (2, 1.5811388, 2)
    np.testing.assert_allclose(ctl.diag.gain_ks, [3.0, 1.0 + 0.4**-0.5, 3.0])
    # S = 0 <= delta2 -> alpha2 = 0.04^.5 = 0.2, (ks0+1) alpha2 = 0.4
    np.testing.assert_allclose(ctl.diag.gain_alpha, [0.4, 0.4, 0.4])
    tau = ctl.step(z, z, np.array([0.0, -0.1, 0.05]), np.array([1.0, 0.0, -1.0]), 0.1)
    # step 1: e2 = (-1, .2, .9); S = (-.06, .03, .045)
    # alpha2(S) = (.06^.5, .2 [dead zone], .045^.5); g = 2 alpha2
    # I = .05 (g0 e2_0 + g1 e2_1) = .05 (-.08 - 2 .06^.5, .16 + .08, 0 + 1.8 .045^.5)
    # K_s(e2) = (1, 2 [dead zone], .9^-.5); B = (-.05, .05, .025)
    # u = (K_s+1) e2 - (K_s(t0)+1) e2_0 + I + B
    np.testing.assert_allclose(ctl.diag.gain_ks, [2.0, 3.0, 1.0 + 0.9**-0.5])
    np.testing.assert_allclose(ctl.diag.gain_alpha, [2 * 0.06**0.5, 0.4, 2 * 0.045**0.5])
    expected = [
        -2.0 - (-0.6) + 0.05 * (-0.08 - 2 * math.sqrt(0.06)) - 0.05,
        0.6 - (1.0 + 0.4**-0.5) * 0.4 + 0.05 * 0.24 + 0.05,
        (1.0 + 0.9**-0.5) * 0.9 - 0.0 + 0.05 * 1.8 * math.sqrt(0.045) + 0.025,
    ]
    np.testing.assert_allclose(tau, expected, rtol=1e-13)
    np.testing.assert_allclose(tau, [-1.4784949, -0.3704555, 1.8927752], atol=1e-7)


def test_pd_formula_and_diag():
    ctl = PD(PDGains(kp=100.0, kd=2.0))
    z = np.zeros(3)
    ctl.reset(z, z, z, z)
    tau = ctl.step(np.array([0.1, 0, 0]), np.array([0, 1.0, 0]), z, np.array([0, 0, 0.5]), DT)
    np.testing.assert_allclose(tau, [10.0, 2.0, -1.0])
    np.testing.assert_allclose(ctl.diag.gain_ks, 2.0)


def _joint_loop(ctl, n_s: float = 3.0, disturbance_nm: float = 2.0):
    """Three decoupled unit joints (J = 0.01 kg m2) under a constant load torque, a step of
    reference at t = 0 and a sine afterwards; semi-implicit Euler at 0.1 ms."""
    inertia, sub = 0.01, 10
    q, qd = np.zeros(3), np.zeros(3)
    n = int(n_s / DT)
    e1 = np.zeros((n, 3))
    ctl.reset(np.zeros(3), np.zeros(3), q, qd)
    for k in range(n):
        t = k * DT
        q_d = 0.05 * np.sin(2.0 * t) * np.ones(3)
        qd_d = 0.1 * np.cos(2.0 * t) * np.ones(3)
        tau = ctl.step(q_d, qd_d, q, qd, DT).copy()
        for _ in range(sub):
            qd += (tau - disturbance_nm) / inertia * (DT / sub)
            q += qd * (DT / sub)
        e1[k] = q_d - q
    return e1


@pytest.mark.parametrize("kind", ["rise", "tvf_rise"])
def test_rise_family_rejects_constant_load_where_pd_cannot(kind):
    e_pd = _joint_loop(make_controller("pd"))
    e = _joint_loop(make_controller(kind))
    pd_ss = np.abs(e_pd[-500:]).mean()
    assert pd_ss == pytest.approx(2.0 / 486.0, rel=0.2)  # PD: steady error d / kp
    assert np.abs(e[-500:]).mean() < 0.1 * pd_ss  # integral + robust terms remove it


def test_presets_are_table2_and_silent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r, t = RISEGains(), TVFRISEGains()
    assert (r.alpha1, r.ks, r.alpha2, r.beta) == (360.0, 0.35, 0.66, 1.5)
    assert (t.alpha1, t.ks0, t.alpha20, t.beta) == (450.0, 0.35, 0.66, 2.0)
    assert (t.eps1, t.delta1, t.eps2, t.delta2) == (0.65, 0.05, 1.45, 0.12)
    assert make_controller("tvf-rise").gains == t and make_controller("RISE").gains == r


@pytest.mark.parametrize(
    "cls,kw,match",
    [
        (RISEGains, {"ks": -0.1}, "negative"),
        (RISEGains, {"beta": float("nan")}, "finite"),
        (TVFRISEGains, {"alpha20": -1.0}, "negative"),
        (TVFRISEGains, {"delta1": 0.0}, "eq. 19a"),
        (TVFRISEGains, {"delta2": 0.0}, "eq. 19b"),
        (PDGains, {"kd": -1.0}, "negative"),
        (RISEGains, {"alpha1": "360"}, "number"),
    ],
)
def test_bad_gains_raise(cls, kw, match):
    with pytest.raises(GainError, match=match):
        cls(**kw)


@pytest.mark.parametrize(
    "cls,kw,match",
    [
        (TVFRISEGains, {"eps1": 0.3}, "eq. 19a"),
        (TVFRISEGains, {"eps1": 1.2}, "eq. 19a"),
        (TVFRISEGains, {"eps2": 0.9}, "eq. 19b"),
        (TVFRISEGains, {"eps2": 1.8}, "eq. 19b"),
        (TVFRISEGains, {"alpha1": 0.4}, "eq. 34a"),
        (RISEGains, {"alpha1": 0.4}, "eq. 14"),
        (RISEGains, {"alpha2": 0.3}, "eq. 14"),
        (TVFRISEGains, {"ks0": 1.0, "delta1": 0.01}, "eq. 34b"),
    ],
)
def test_doubtful_gains_warn_naming_the_equation(cls, kw, match):
    with pytest.warns(GainWarning, match=match):
        cls(**kw)


def test_make_controller_errors():
    with pytest.raises(GainError, match="unknown controller"):
        make_controller("lqr")
    with pytest.raises(GainError, match="unknown gain"):
        make_controller("rise", ks0=1.0)


def test_step_contract_errors():
    ctl = RISE()
    z = np.zeros(3)
    with pytest.raises(RuntimeError, match="before reset"):
        ctl.step(z, z, z, z, DT)
    ctl.reset(z, z, z, z)
    with pytest.raises(ValueError, match="dt"):
        ctl.step(z, z, z, z, 0.0)
    with pytest.raises(ValueError, match="3-vector"):
        ctl.reset(np.zeros(2), z, z, z)


def test_step_returns_internal_buffer_and_reset_clears_state():
    sig = _signals(n=200)
    ctl = TVFRISE()
    a = _run(ctl, *sig)["tau"]
    b = _run(ctl, *sig)["tau"]  # reset inside: identical second run
    np.testing.assert_array_equal(a, b)
    z = np.zeros(3)
    assert ctl.step(z, z, z, z, DT) is ctl.step(z, z, z, z, DT)


def test_gain_helpers_match_eq19():
    g = PAPER_TVF_RISE
    np.testing.assert_allclose(
        ks_gain([0.0, 0.05, 1.0, -2.0]), [g.bound_ks_max(), g.bound_ks_max(), 0.35, 0.35 * 2**-0.35]
    )
    np.testing.assert_allclose(
        alpha2_gain([0.0, -0.12, 1.0, -4.0]),
        [g.bound_alpha2_min(), g.bound_alpha2_min(), 0.66, 0.66 * 4**0.45],
    )


def test_the_diagnostics_rows_are_the_record_fields_of_the_same_names():
    ctl = TVFRISE()
    q_d, qd_d = np.array([[0.1, -0.2, 0.3]]), np.array([[0.5, 0.0, -0.5]])
    q, qd = np.array([0.02, 0.01, -0.03]), np.array([0.1, 0.2, 0.3])
    ctl.reset(q_d[0], qd_d[0], q, qd)
    ctl.step(q_d[0], qd_d[0], q, qd, DT)
    tau = ctl.step(q_d[0], qd_d[0], 0.5 * q, qd, DT)
    rows = record.allocate(1)
    z = np.zeros((1, 3))
    sw = np.zeros(3, dtype=np.uint16)
    record.store_row_kernel(
        rows, 0, 0.0, 1, 0, q_d, qd_d, z, z, ctl.diag.buf, q, qd, z[0], tau, tau, sw,
        DT, 0.0, 0.0, 0.0, 0, 7, 0, True, np.zeros(3),
    )  # fmt: skip
    assert len(record.DIAG_FIELDS) == record.N_DIAG == ctl.diag.buf.shape[0]
    for name in record.DIAG_FIELDS:
        np.testing.assert_array_equal(rows[name][0], getattr(ctl.diag, name), err_msg=name)
    np.testing.assert_allclose(ctl.diag.e1, q_d[0] - 0.5 * q)  # eq. 42, the row the kernel wrote


def test_a_compiled_kernel_that_differs_from_its_source_is_refused(monkeypatch):
    controllers.check_compiled_layout()  # the kernels as compiled now match their source
    real = controllers.controller_step

    class Stale:
        """A kernel compiled for another layout: e1 and e2 rows swapped."""

        py_func = staticmethod(real.py_func)

        def __call__(self, *args):
            real(*args)
            diag = args[-1]
            diag[[record.DIAG_E1, record.DIAG_E2]] = diag[[record.DIAG_E2, record.DIAG_E1]]

    monkeypatch.setattr(controllers, "controller_step", Stale())
    with pytest.raises(controllers.StaleKernelError, match="delete its __pycache__"):
        controllers.check_compiled_layout()
