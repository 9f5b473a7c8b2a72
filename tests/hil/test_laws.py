"""The law API and the paper's laws written against it: RISE (eq. 9), TVF-RISE (eq. 18-19), PD,
the model feedforward. Formulas against vectorised references, equivalences, bounds,
validation, and the compiled form of every law against its Python form."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from hil.control.laws import (
    GainError,
    GainWarning,
    Law,
    LawError,
    Signal,
    find_law,
    gain,
    gain_specs,
    list_laws,
    make_law,
)
from hil.control.laws.pd import PD, PDGains
from hil.control.laws.rise import PAPER_RISE, RISE, RISEGains
from hil.control.laws.tvf_rise import PAPER_TVF_RISE, TVFRISE, TVFRISEGains, alpha2_gain, ks_gain
from hil.data import record
from hil.plugins import PluginError

DT = 1e-3
DIAGS = ("e2", "int_e2", "gain_ks", "gain_alpha")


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


def _run(law: Law, q_d, qd_d, q, qd, compiled: bool = False) -> dict[str, np.ndarray]:
    """The law over the samples; its torque and every diagnostic it declares, by name."""
    n = q.shape[0]
    names = law.diagnostic_names()
    out = {k: np.zeros((n, 3)) for k in ("tau", *names)}
    qdd = np.zeros(3)
    law.reset(0.0, q_d[0], qd_d[0], qdd, q[0], qd[0])
    step = law.fast_step() if compiled else law.step
    for k in range(n):
        step(k * DT, q_d[k], qd_d[k], qdd, q[k], qd[k], DT)
        out["tau"][k] = law.tau
        for i, name in enumerate(names):
            out[name][k] = law.diag[i]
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


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_rise_matches_vectorised_eq9(compiled):
    sig = _signals()
    out = _run(RISE(), *sig, compiled=compiled)
    np.testing.assert_allclose(out["tau"], _reference_rise(PAPER_RISE, *sig), rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(out["gain_ks"], PAPER_RISE.ks + 1)
    np.testing.assert_allclose(out["gain_alpha"], (PAPER_RISE.ks + 1) * PAPER_RISE.alpha2)


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_tvf_rise_matches_vectorised_eq18_19(compiled):
    sig = _signals()
    out = _run(TVFRISE(), *sig, compiled=compiled)
    ref = _reference_tvf(PAPER_TVF_RISE, *sig)
    np.testing.assert_allclose(out["tau"], ref, rtol=1e-10, atol=1e-10)
    # the run must exercise both branches of both gains, else the check above is weak
    e2, s = np.abs(out["e2"]), np.abs(out["int_e2"])
    assert (e2 > PAPER_TVF_RISE.delta1).any() and (e2 <= PAPER_TVF_RISE.delta1).any()
    assert (s > PAPER_TVF_RISE.delta2).any() and (s <= PAPER_TVF_RISE.delta2).any()


def _every_law() -> list[Law]:
    from hil.control.laws.feedforward import ModelFeedforward

    return [RISE(), TVFRISE(), PD(), ModelFeedforward(PD(), "inverse_dynamics")]


@pytest.mark.parametrize("name", ["rise", "tvf_rise", "pd"])
def test_compiled_form_equals_python_form_sample_for_sample(name):
    """The Python step is the reference: the compiled one must give the same torque, the
    same diagnostics and the same state over a run that crosses every branch, to the last
    bits of float rounding (the two forms order a few operations differently: x**y of numpy
    against the scalar power, dt/2 (a + b) against h (a + b))."""
    sig = _signals(n=800, seed=5)
    a, b = make_law(name), make_law(name)
    assert a.kernels is not None
    out_py, out_c = _run(a, *sig), _run(b, *sig, compiled=True)
    for key in out_py:
        scale = max(1.0, float(np.abs(out_py[key]).max()))
        np.testing.assert_allclose(out_py[key], out_c[key], rtol=1e-12, atol=1e-13 * scale, err_msg=key)
    np.testing.assert_allclose(a.kernel_state(), b.kernel_state(), rtol=1e-12, atol=1e-13)


def test_tvf_with_unit_exponents_is_rise_sample_for_sample():
    sig = _signals()
    g = PAPER_TVF_RISE
    tvf = make_law("tvf_rise", eps1=1.0, eps2=1.0)
    rise = make_law("rise", alpha1=g.alpha1, ks=g.ks0, alpha2=g.alpha20, beta=g.beta)
    a, b = _run(tvf, *sig), _run(rise, *sig)
    scale = np.max(np.abs(b["tau"]))
    assert scale > 1.0  # a non-trivial run
    for name in ("tau", *DIAGS):
        np.testing.assert_allclose(a[name], b[name], rtol=1e-12, atol=1e-12 * scale, err_msg=name)


@pytest.mark.parametrize("kind", ["rise", "tvf_rise"])
@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_u0_is_zero(kind, compiled):
    rng = np.random.default_rng(7)
    for _ in range(20):
        law = make_law(kind)
        q_d, qd_d, q, qd = (rng.normal(scale=s, size=3) for s in (0.5, 2.0, 0.5, 2.0))
        law.reset(0.0, q_d, qd_d, np.zeros(3), q, qd)
        (law.fast_step() if compiled else law.step)(0.0, q_d, qd_d, np.zeros(3), q, qd, DT)
        assert np.abs(law.diag[0]).min() > 0.0  # e2(0) != 0 ...
        np.testing.assert_array_equal(law.tau, 0.0)  # ... and still u(0) = 0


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


def _two_steps(law: Law, compiled: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = np.zeros(3)
    q0 = np.array([0.1, -0.2, 0.0])
    law.reset(0.0, z, z, z, q0, z)
    step = law.fast_step() if compiled else law.step
    step(0.0, z, z, z, q0, z, 0.1)
    tau0, diag0 = law.tau.copy(), law.diag.copy()
    step(0.1, z, z, z, np.array([0.0, -0.1, 0.05]), np.array([1.0, 0.0, -1.0]), 0.1)
    return tau0, diag0, law.tau.copy()


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_rise_hand_computed_two_steps(compiled):
    # alpha1 = 2, ks = 1, alpha2 = 1, beta = 0.5, dt = 0.1
    law = RISE(RISEGains(alpha1=2.0, ks=1.0, alpha2=1.0, beta=0.5))
    tau0, diag0, tau = _two_steps(law, compiled)
    np.testing.assert_array_equal(tau0, 0.0)
    np.testing.assert_allclose(diag0[0], [-0.2, 0.4, 0.0])
    # step 1: e1 = (0, .1, -.05), e1dot = (-1, 0, 1) -> e2 = (-1, .2, .9)
    # S = .05 (e2_0 + e2_1) = (-.06, .03, .045); B = .5 * .05 (sgn0 + sgn1) = (-.05, .05, .025)
    # u = 2 e2 - 2 e2_0 + 2 S + B
    np.testing.assert_allclose(law.diag[1], [-0.06, 0.03, 0.045], atol=1e-15)
    np.testing.assert_allclose(tau, [-1.77, -0.29, 1.915], atol=1e-14)


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_tvf_rise_hand_computed_two_steps(compiled):
    g = TVFRISEGains(alpha1=2.0, ks0=1.0, alpha20=1.0, beta=0.5, eps1=0.5, delta1=0.25, eps2=1.5, delta2=0.04)
    tau0, diag0, tau = _two_steps(TVFRISE(g), compiled)
    np.testing.assert_array_equal(tau0, 0.0)
    # t0: e2_0 = (-.2, .4, 0); K_s(e2_0) = (0.25^-.5, 0.4^-.5, 0.25^-.5) = (2, 1.5811388, 2)
    np.testing.assert_allclose(diag0[2], [3.0, 1.0 + 0.4**-0.5, 3.0])
    # S = 0 <= delta2 -> alpha2 = 0.04^.5 = 0.2, (ks0+1) alpha2 = 0.4
    np.testing.assert_allclose(diag0[3], [0.4, 0.4, 0.4])
    # step 1: e2 = (-1, .2, .9); S = (-.06, .03, .045)
    # alpha2(S) = (.06^.5, .2 [dead zone], .045^.5); g = 2 alpha2
    # I = .05 (g0 e2_0 + g1 e2_1) = .05 (-.08 - 2 .06^.5, .16 + .08, 0 + 1.8 .045^.5)
    # K_s(e2) = (1, 2 [dead zone], .9^-.5); B = (-.05, .05, .025)
    # u = (K_s+1) e2 - (K_s(t0)+1) e2_0 + I + B
    expected = [
        -2.0 - (-0.6) + 0.05 * (-0.08 - 2 * math.sqrt(0.06)) - 0.05,
        0.6 - (1.0 + 0.4**-0.5) * 0.4 + 0.05 * 0.24 + 0.05,
        (1.0 + 0.9**-0.5) * 0.9 - 0.0 + 0.05 * 1.8 * math.sqrt(0.045) + 0.025,
    ]
    np.testing.assert_allclose(tau, expected, rtol=1e-13)
    np.testing.assert_allclose(tau, [-1.4784949, -0.3704555, 1.8927752], atol=1e-7)


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_pd_formula_and_diag(compiled):
    law = PD(PDGains(kp=100.0, kd=2.0))
    z = np.zeros(3)
    law.reset(0.0, z, z, z, z, z)
    step = law.fast_step() if compiled else law.step
    step(0.0, np.array([0.1, 0, 0]), np.array([0, 1.0, 0]), z, z, np.array([0, 0, 0.5]), DT)
    np.testing.assert_allclose(law.tau, [10.0, 2.0, -1.0])
    np.testing.assert_allclose(law.diag[0], [0.0, 1.0, -0.5])  # e1dot


def _joint_loop(law: Law, n_s: float = 3.0, disturbance_nm: float = 2.0):
    """Three decoupled unit joints (J = 0.01 kg m2) under a constant load torque, a step of
    reference at t = 0 and a sine afterwards; semi-implicit Euler at 0.1 ms."""
    inertia, sub = 0.01, 10
    q, qd = np.zeros(3), np.zeros(3)
    n = int(n_s / DT)
    e1 = np.zeros((n, 3))
    z = np.zeros(3)
    law.reset(0.0, z, z, z, q, qd)
    step = law.fast_step()
    for k in range(n):
        t = k * DT
        q_d = 0.05 * np.sin(2.0 * t) * np.ones(3)
        qd_d = 0.1 * np.cos(2.0 * t) * np.ones(3)
        step(t, q_d, qd_d, z, q, qd, DT)
        tau = law.tau.copy()
        for _ in range(sub):
            qd += (tau - disturbance_nm) / inertia * (DT / sub)
            q += qd * (DT / sub)
        e1[k] = q_d - q
    return e1


@pytest.mark.parametrize("kind", ["rise", "tvf_rise"])
def test_rise_family_rejects_constant_load_where_pd_cannot(kind):
    e_pd = _joint_loop(make_law("pd"))
    e = _joint_loop(make_law(kind))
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
    assert make_law("tvf-rise").gains == t and make_law("RISE").gains == r


@pytest.mark.parametrize(
    "cls,kw,match",
    [
        (RISE, {"ks": -0.1}, r"outside its range \[0.0, 1000.0\]"),
        (RISE, {"beta": float("nan")}, "finite"),
        (TVFRISE, {"alpha20": -1.0}, "outside its range"),
        (TVFRISE, {"delta1": 0.0}, "eq. 19a"),
        (TVFRISE, {"delta2": 0.0}, "eq. 19b"),
        (PD, {"kd": -1.0}, "outside its range"),
        (RISE, {"alpha1": "360"}, "number"),
    ],
)
def test_bad_gains_raise(cls, kw, match):
    with pytest.raises(GainError, match=match), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cls(cls.Gains(**kw))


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


def test_make_law_errors():
    with pytest.raises(PluginError, match="unknown controller 'lqr'"):
        make_law("lqr")
    with pytest.raises(PluginError, match="did you mean 'tvf_rise'"):
        make_law("tvf_rse")
    with pytest.raises(GainError, match="unknown gain"):
        make_law("rise", ks0=1.0)
    with pytest.raises(LawError, match="wraps another law"):
        make_law("feedforward")


def test_reset_clears_state_and_buffers_are_the_laws_own():
    sig = _signals(n=200)
    law = TVFRISE()
    tau_buf, diag_buf = law.tau, law.diag
    a = _run(law, *sig, compiled=True)["tau"]
    b = _run(law, *sig, compiled=True)["tau"]  # reset inside: identical second run
    np.testing.assert_array_equal(a, b)
    assert law.tau is tau_buf and law.diag is diag_buf  # written in place, never rebound


def test_gain_helpers_match_eq19():
    g = PAPER_TVF_RISE
    np.testing.assert_allclose(
        ks_gain([0.0, 0.05, 1.0, -2.0]), [g.bound_ks_max(), g.bound_ks_max(), 0.35, 0.35 * 2**-0.35]
    )
    np.testing.assert_allclose(
        alpha2_gain([0.0, -0.12, 1.0, -4.0]),
        [g.bound_alpha2_min(), g.bound_alpha2_min(), 0.66, 0.66 * 4**0.45],
    )


def test_the_diagnostics_rows_reach_the_record_by_name():
    law = TVFRISE()
    q_d, qd_d = np.array([[0.1, -0.2, 0.3]]), np.array([[0.5, 0.0, -0.5]])
    q, qd = np.array([0.02, 0.01, -0.03]), np.array([0.1, 0.2, 0.3])
    z3 = np.zeros(3)
    law.reset(0.0, q_d[0], qd_d[0], z3, q, qd)
    law.step(0.0, q_d[0], qd_d[0], z3, q, qd, DT)
    law.step(DT, q_d[0], qd_d[0], z3, 0.5 * q, qd, DT)
    n_gains = len(law.live_gains())
    rows = record.allocate(1, len(law.diagnostics), n_gains + 2)  # wider than the law: NaN-padded
    z = np.zeros((1, 3))
    sw = np.zeros(3, dtype=np.uint16)
    gains = np.zeros(n_gains)
    law.gain_vector(gains)
    record.store_row_kernel(
        rows, 0, 41, 0.0, 1, 0, q_d, qd_d, z, z, law.diag, gains, 3, 0.5 * q, qd, z[0], law.tau, law.tau,
        sw, DT, 0.0, 0.0, 0.0, 0, 7, 0, True, np.zeros(3),
    )  # fmt: skip
    for i, name in enumerate(law.diagnostic_names()):
        np.testing.assert_array_equal(record.diag_field(rows, law.diagnostics, name)[0], law.diag[i])
    np.testing.assert_allclose(rows["e1"][0], q_d[0] - 0.5 * q)  # eq. 42, the loop's own
    assert rows["cycle"][0] == 41 and rows["job"][0] == 3  # the master's cycle, not the row
    np.testing.assert_array_equal(
        rows["gains"][0][:n_gains], [getattr(law.gains, s.name) for s in law.live_gains()]
    )
    assert np.isnan(rows["gains"][0][n_gains:]).all()
    # a row where no law ran: every diagnostic and gain NaN (a gain is drawn only where the law ran)
    record.store_row_kernel(
        rows, 0, 42, 0.0, 6, -1, q_d, qd_d, z, z, law.diag, gains, 0, q, qd, z[0], law.tau, law.tau,
        sw, DT, 0.0, 0.0, 0.0, 0, 7, 0, False, np.zeros(3),
    )  # fmt: skip
    assert np.isnan(rows["diag"][0]).all() and np.isnan(rows["gains"][0]).all()


def test_the_built_ins_are_found_like_plugins():
    found = {info.name: (info, cls) for info, cls, err in list_laws()}
    for name in ("rise", "tvf_rise", "pd", "feedforward"):
        info, cls = found[name]
        assert info.origin == "built-in" and cls is not None and cls.name == name
    cls, info = find_law("hil.control.laws.rise:RISE")  # the same class by its import path
    assert cls is RISE and info.origin == "import path"


def test_declarations_are_self_describing():
    doc = TVFRISE().declaration()
    assert doc["name"] == "tvf_rise" and doc["compiled"] is True
    assert [d["name"] for d in doc["diagnostics"]] == list(DIAGS)
    assert {d["name"]: d["unit"] for d in doc["diagnostics"]}["e2"] == "rad/s"
    assert {d["name"]: d["against"] for d in doc["diagnostics"]}["gain_ks"] == "e2"
    specs = {s.name: s for s in gain_specs(TVFRISEGains)}
    assert specs["alpha1"].scale == "log" and specs["eps1"].search_range == (0.5, 1.0)
    assert not specs["alpha1"].tunable  # a log scale from 0: not searchable as declared


@dataclass(frozen=True)
class _G:
    k: float = gain(1.0, 0.0, 10.0, "a gain")


def test_bad_law_declarations_are_refused_with_the_reason():
    class NoStep(Law):
        name = "no_step"
        Gains = _G

        def reset(self, *a):
            pass

    class BadName(Law):
        name = "Bad Name"
        Gains = _G

        def reset(self, *a):
            pass

        def step(self, *a):
            pass

    class Unfrozen(BadName):
        name = "unfrozen"

        @dataclass
        class Gains:
            k: float = 1.0

    class Against(BadName):
        name = "against"
        diagnostics = (Signal("a", "1", against="b"),)

    for cls, match in (
        (NoStep, "must define reset"),
        (BadName, "lower-case identifier"),
        (Unfrozen, "must be frozen"),
        (Against, "does not declare"),
    ):
        with pytest.raises(LawError, match=match):
            cls()
    with pytest.raises(LawError, match="lower-case"):
        Signal("Bad", "1")
    with pytest.raises(LawError, match="outside its range"):
        gain(20.0, 0.0, 10.0, "x")


def test_every_law_warms_up_without_touching_its_state():
    for law in _every_law():
        before = law.tau.copy(), np.array(law.diag, copy=True)
        law.warmup()
        np.testing.assert_array_equal(law.tau, before[0])
        np.testing.assert_array_equal(law.diag, before[1])
