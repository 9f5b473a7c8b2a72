"""The plant's fidelity options: rod forearms, Stribeck/Coulomb/viscous friction, the drive's
current-loop lag. Each is checked against an independent computation: the rod's kinetic and
potential energy from point positions (FK only) and a Gauss quadrature along the rod, Lagrange's
equations by finite differences, the energy balance over a run, the friction law, and the
lag's exact first-order solution (and a tight scipy integration of the augmented ODE)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil.config import ConfigError, load_section
from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.plant import DeltaPlant, PlantError, PlantOptions
from sim_target.options import EmulatorOptions

P = DeltaParams(payload_kg=0.225)
FOREARMS = ("lumped", "rod")
# Configurations inside the usual workspace (plate centres), as joint angles.
X_POINTS = ([0.0, 0.0, -0.40], [0.06, -0.03, -0.36], [-0.08, 0.05, -0.45], [0.02, 0.09, -0.42])
Q_POINTS = [model.ik(P, x) for x in X_POINTS]


@pytest.fixture(scope="module", autouse=True)
def _warm():
    model.warmup()


# -- an independent kinetic and potential energy, from point positions only ------------------


def _points(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elbows (3, 3), plate joints (3, 3), plate centre (3,) by FK."""
    x = model.fk(P, q)
    return model.elbow_positions(P, q), model.plate_joint_positions(P, x), x


def _kinetic_reference(q: np.ndarray, qd: np.ndarray, forearm: str) -> float:
    """T from point velocities (central differences of positions along qd): rotor + rear-arm
    rods, the plate, and each forearm either as two lumped parts or as a uniform rod whose
    kinetic energy is integrated along its length (3-point Gauss-Legendre, exact for the
    quadratic integrand)."""
    eps = 1e-6
    Ep, Pp, xp = _points(q + eps * qd)
    Em, Pm, xm = _points(q - eps * qd)
    vE = (Ep - Em) / (2 * eps)
    vP = (Pp - Pm) / (2 * eps)
    xd = (xp - xm) / (2 * eps)
    L = P.rear_arm_length_m
    mf = P.forearm_mass_kg
    T = 0.5 * (P.actuator_inertia_kgm2 + P.rear_arm_mass_kg * L * L / 3.0) * float(qd @ qd)
    T += 0.5 * (P.plate_mass_kg + P.payload_kg) * float(xd @ xd)
    if forearm == "rod":
        nodes, weights = np.polynomial.legendre.leggauss(3)
        for s, w in zip((nodes + 1.0) / 2.0, weights / 2.0, strict=True):
            v = (1.0 - s) * vE + s * vP  # velocity of the rod's point at fraction s
            T += 0.5 * mf * w * float(np.sum(v * v))
    else:
        share = P.forearm_elbow_share
        T += 0.5 * mf * (share * float(np.sum(vE * vE)) + (1.0 - share) * float(np.sum(vP * vP)))
    return T


def _potential_reference(q: np.ndarray, forearm: str) -> float:
    E, _, x = _points(q)
    g = P.gravity_mps2
    L = P.rear_arm_length_m
    U = P.rear_arm_mass_kg * g * float(np.sum(-0.5 * L * np.sin(q)))  # rear-arm centres
    U += (P.plate_mass_kg + P.payload_kg) * g * x[2]
    share = 0.5 if forearm == "rod" else P.forearm_elbow_share  # the rod's centre is its middle
    U += P.forearm_mass_kg * g * float(np.sum(share * E[:, 2] + (1.0 - share) * x[2]))
    return U


@pytest.mark.parametrize("forearm", FOREARMS)
def test_mass_matrix_is_the_hessian_of_the_reference_kinetic_energy(forearm):
    for q in Q_POINTS:
        M = model.mass_matrix(P, q, forearm=forearm)
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0.0
        # polarisation: M_ij = T(e_i + e_j) - T(e_i) - T(e_j), T(v) = v.M.v / 2
        e = np.eye(3)
        M_ref = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                M_ref[i, j] = (
                    _kinetic_reference(q, e[i] + e[j], forearm)
                    - _kinetic_reference(q, e[i], forearm)
                    - _kinetic_reference(q, e[j], forearm)
                )
        np.testing.assert_allclose(M, M_ref, rtol=1e-7, atol=1e-10)


def test_rod_inertia_differs_from_lumped_by_the_rods_own_term():
    """Two halves at the ends give m_f l^2/4 about the centre, a rod m_f l^2/12: for a pure
    rotation of a forearm about its centre the kinetic energies differ by m_f l^2/6 w^2/2.
    A motion that only rotates a forearm does not exist on the robot, so check the
    decomposition: T_lumped - T_rod = m_f/12 sum_i |v_E - v_P|^2 (share 1/2)."""
    for q in Q_POINTS:
        for qd in (np.array([1.0, -0.5, 0.3]), np.array([-0.2, 0.9, 1.4])):
            eps = 1e-6
            Ep, Pp, _ = _points(q + eps * qd)
            Em, Pm, _ = _points(q - eps * qd)
            rel = (Ep - Em - (Pp - Pm)) / (2 * eps)
            t_l = 0.5 * qd @ model.mass_matrix(P, q) @ qd
            t_r = 0.5 * qd @ model.mass_matrix(P, q, forearm="rod") @ qd
            assert t_l - t_r == pytest.approx(P.forearm_mass_kg / 12.0 * np.sum(rel * rel), rel=1e-7)


@pytest.mark.parametrize("forearm", FOREARMS)
def test_potential_and_gravity_against_the_reference(forearm):
    eps = 1e-6
    for q in Q_POINTS:
        _, u_pot = model.energy(P, q, np.zeros(3), forearm=forearm)
        assert u_pot == pytest.approx(_potential_reference(q, forearm), rel=1e-12, abs=1e-12)
        grad = np.array(
            [
                (
                    _potential_reference(q + eps * np.eye(3)[k], forearm)
                    - _potential_reference(q - eps * np.eye(3)[k], forearm)
                )
                / (2 * eps)
                for k in range(3)
            ]
        )
        np.testing.assert_allclose(model.gravity(P, q, forearm=forearm), grad, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("forearm", FOREARMS)
def test_coriolis_is_lagranges_velocity_term_by_finite_differences(forearm):
    """C(q, qd) qd = (dM/dt) qd - dT/dq, T = qd.M(q).qd / 2 (Lagrange's equations)."""
    eps = 1e-6
    for q in Q_POINTS:
        for qd in (np.array([2.0, -1.0, 0.5]), np.array([-3.0, 1.5, 2.5])):
            mdot = (
                model.mass_matrix(P, q + eps * qd, forearm=forearm)
                - model.mass_matrix(P, q - eps * qd, forearm=forearm)
            ) / (2 * eps)
            dT = np.empty(3)
            for k in range(3):
                dq = eps * np.eye(3)[k]
                tp = qd @ model.mass_matrix(P, q + dq, forearm=forearm) @ qd
                tm = qd @ model.mass_matrix(P, q - dq, forearm=forearm) @ qd
                dT[k] = 0.5 * (tp - tm) / (2 * eps)
            ref = mdot @ qd - dT
            cqd = model.coriolis_qd(P, q, qd, forearm=forearm)
            np.testing.assert_allclose(cqd, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())


def test_rod_changes_the_forward_dynamics_lumped_is_the_default():
    q = Q_POINTS[1]
    qd = np.array([1.0, -2.0, 0.5])
    tau = np.array([1.0, 2.0, -0.5])
    a_default = model.forward_dynamics(P, q, qd, tau)
    assert np.array_equal(a_default, model.forward_dynamics(P, q, qd, tau, forearm="lumped"))
    a_rod = model.forward_dynamics(P, q, qd, tau, forearm="rod")
    assert np.linalg.norm(a_rod - a_default) > 1e-3 * np.linalg.norm(a_default)
    # inverse and forward dynamics of the rod model agree
    np.testing.assert_allclose(model.inverse_dynamics(P, q, qd, a_rod, forearm="rod"), tau, atol=1e-12)
    with pytest.raises(model.ModelError, match="forearm"):
        model.mass_matrix(P, q, forearm="beam")
    with pytest.raises(model.ModelError, match="forearm"):
        P.as_array("beam")


# -- runs of the plant ------------------------------------------------------------------------

Q0 = model.ik(P, [0.0, 0.0, -0.40])
DT = 1e-3


def _drive(plant: DeltaPlant, periods: int, seed: int = 1) -> tuple[float, float]:
    """Drive the plant with gravity hold plus smooth excitation; returns (E_end - E_0,
    sum tau_k . (q_k+1 - q_k)): the input work of a torque held over each period."""
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.5, 1.5, 3)
    freq = rng.uniform(2.0, 6.0, 3)
    e0 = plant.energy_j()
    work = 0.0
    tau = np.zeros(3)
    for k in range(periods):
        q, _ = plant.state
        tau[:] = model.gravity(P, q) + amp * np.sin(2 * math.pi * freq * k * DT)
        plant.advance(tau, DT)
        q1, _ = plant.state
        work += float(plant.tau_applied_nm @ (q1 - q))
    return plant.energy_j() - e0, work


@pytest.mark.parametrize("forearm", FOREARMS)
def test_energy_balance_without_friction(forearm):
    """The input torque's work equals the change of kinetic + potential energy, to the
    integrator's tolerance, for both forearm models (a wrong coupling term breaks it)."""
    plant = DeltaPlant(P, PlantOptions(forearm=forearm))
    plant.reset(Q0)
    d_e, work = _drive(plant, 400)
    _, qd = plant.state
    assert abs(work) > 0.05 and np.abs(qd).max() > 0.5  # the run exchanged real energy
    assert d_e == pytest.approx(work, abs=1e-9)
    w_in, w_fr = plant.work_j
    assert w_in == pytest.approx(work, rel=1e-12, abs=1e-12)
    assert w_fr == 0.0


def test_energy_balance_detects_a_wrong_model():
    """The balance is sharp enough to fail: integrate with the rod dynamics but account the
    energy with the lumped model's, and it no longer closes."""
    plant = DeltaPlant(P, PlantOptions(forearm="rod"))
    plant.reset(Q0)
    e_lumped_0 = sum(model.energy(P, *plant.state))
    _, work = _drive(plant, 400)
    e_lumped_1 = sum(model.energy(P, *plant.state))
    assert abs((e_lumped_1 - e_lumped_0) - work) > 1e-3


FRICTION = {
    "viscous": PlantOptions(viscous_nms=0.02),
    "coulomb": PlantOptions(coulomb_nm=0.1, coulomb_smoothing_radps=0.05),
    "stribeck": PlantOptions(
        viscous_nms=0.01,
        coulomb_nm=0.08,
        coulomb_smoothing_radps=0.05,
        stribeck_nm=0.05,
        stribeck_velocity_radps=0.2,
    ),
}


def _friction_formula(o: PlantOptions, v: np.ndarray) -> np.ndarray:
    c = o.coulomb_nm + o.stribeck_nm * np.exp(-((v / o.stribeck_velocity_radps) ** 2))
    return o.viscous_nms * v + c * np.tanh(v / o.coulomb_smoothing_radps)


@pytest.mark.parametrize("name", list(FRICTION))
def test_friction_law_and_its_power(name):
    o = FRICTION[name]
    plant = DeltaPlant(P, o)
    fr = plant._friction
    v = np.linspace(-5.0, 5.0, 2001)
    got = np.array([model._friction(fr, i % 3, x) for i, x in enumerate(v)])
    np.testing.assert_allclose(got, _friction_formula(o, v), rtol=1e-13, atol=1e-15)
    assert np.all(-got * v <= 0.0)  # friction power never positive
    # the RK4 stage sees tau - tau_f(qd)
    q, qd, tau = Q_POINTS[2], np.array([0.3, -0.01, 1.2]), np.array([0.5, 1.0, -0.2])
    st, a0, a1, a2, p_in, p_fr = model._stage(P.as_array(), fr, *q, *qd, *tau)
    assert st == model.ST_OK
    ref = model.forward_dynamics(P, q, qd, tau - _friction_formula(o, qd))
    np.testing.assert_allclose([a0, a1, a2], ref, rtol=1e-12)
    assert p_in == pytest.approx(tau @ qd) and p_fr == pytest.approx(-_friction_formula(o, qd) @ qd)


@pytest.mark.parametrize("forearm", FOREARMS)
@pytest.mark.parametrize("name", list(FRICTION))
def test_friction_dissipates_and_closes_the_balance(name, forearm):
    o = FRICTION[name]
    plant = DeltaPlant(P, PlantOptions(**{**_fields(o), "forearm": forearm}))
    plant.reset(Q0, [2.0, -1.5, 1.0])
    e0 = plant.energy_j()
    last = 0.0
    for k in range(300):
        q, _ = plant.state
        plant.advance(model.gravity(P, q) + 0.5 * math.sin(0.02 * k), DT)
        w_fr = plant.work_j[1]
        assert w_fr <= last + 1e-15  # friction work only decreases
        last = w_fr
    w_in, w_fr = plant.work_j
    assert w_fr < -1e-3
    assert plant.energy_j() - e0 == pytest.approx(w_in + w_fr, abs=1e-9)


def _fields(o: PlantOptions) -> dict:
    return {k: getattr(o, k) for k in o.__dataclass_fields__}


def test_current_loop_lag_step_response():
    T = 2e-3
    plant = DeltaPlant(P, PlantOptions(current_loop_lag_s=T))
    plant.reset(Q0)
    g = model.gravity(P, Q0)
    step = g + np.array([1.0, -2.0, 0.5])
    for k in range(1, 11):
        plant.advance(step, DT)
        expected = step * (1.0 - math.exp(-k * DT / T))
        np.testing.assert_allclose(plant.tau_actual_nm, expected, rtol=1e-12, atol=1e-13)
        assert np.array_equal(plant.tau_applied_nm, step)  # the command, as latched
    # off: the command acts at once
    off = DeltaPlant(P, PlantOptions())
    off.reset(Q0)
    off.advance(step, DT)
    assert np.array_equal(off.tau_actual_nm, step)


@pytest.mark.parametrize("forearm", FOREARMS)
def test_current_loop_lag_dynamics_match_a_tight_ode_solution(forearm):
    """The plant with the lag against scipy's DOP853 on the augmented state (q, qd, tau_act)
    with tau_act' = (tau_cmd - tau_act) / T, command held per period."""
    T = 1.5e-3
    o = PlantOptions(current_loop_lag_s=T, forearm=forearm, viscous_nms=0.01)
    plant = DeltaPlant(P, o)
    plant.reset(Q0)
    g = model.gravity(P, Q0)
    # a torque step and its reversal, so the lag acts on large changes of the command
    cmds = [g + np.array([2.0, -1.0, 0.5]) * (1.0 if k < 20 else -1.0) for k in range(40)]
    y = np.concatenate([Q0, np.zeros(3), np.zeros(3)])

    def rhs(_t, s, cmd):
        qdd = model.forward_dynamics(P, s[:3], s[3:6], s[6:] - 0.01 * s[3:6], forearm=forearm)
        return np.concatenate([s[3:6], qdd, (cmd - s[6:]) / T])

    peak = 0.0
    for cmd in cmds:
        plant.advance(cmd, DT)
        y = solve_ivp(rhs, (0.0, DT), y, args=(cmd,), method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        peak = max(peak, float(np.abs(plant.state[1]).max()))
    q, qd = plant.state
    assert peak > 0.5  # the run moved the robot
    np.testing.assert_allclose(q, y[:3], atol=1e-9)
    np.testing.assert_allclose(qd, y[3:6], atol=2e-7)
    np.testing.assert_allclose(plant.tau_actual_nm, y[6:], atol=1e-9)


def test_energy_balance_with_the_lag():
    plant = DeltaPlant(P, PlantOptions(current_loop_lag_s=3e-3, forearm="rod"))
    plant.reset(Q0)
    e0 = plant.energy_j()
    _drive(plant, 300)
    w_in, w_fr = plant.work_j
    assert abs(w_in) > 0.05 and w_fr == 0.0
    assert plant.energy_j() - e0 == pytest.approx(w_in, abs=1e-9)


def test_hold_and_reset_clear_the_current_loop():
    plant = DeltaPlant(P, PlantOptions(current_loop_lag_s=1e-3))
    plant.reset(Q0)
    plant.advance(model.gravity(P, Q0), DT)
    assert np.abs(plant.tau_actual_nm).max() > 0.0
    plant.hold(DT)
    assert np.array_equal(plant.tau_actual_nm, np.zeros(3))
    plant.advance(model.gravity(P, Q0), DT)
    plant.reset(Q0)
    assert np.array_equal(plant.tau_actual_nm, np.zeros(3)) and plant.work_j == (0.0, 0.0)


# -- options and config ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"forearm": "beam"}, "forearm"),
        ({"current_loop_lag_s": -1e-3}, "current_loop_lag_s"),
        ({"current_loop_lag_s": 1.0}, "current_loop_lag_s"),
        ({"stribeck_nm": -0.1}, "stribeck_nm"),
        ({"stribeck_velocity_radps": 0.0}, "stribeck_velocity_radps"),
        ({"stribeck_nm": float("nan")}, "stribeck_nm"),
    ],
)
def test_bad_options_are_refused_by_name(kwargs, needle):
    with pytest.raises(PlantError, match=needle):
        PlantOptions(**kwargs)


def test_stiff_stribeck_is_refused():
    with pytest.raises(PlantError, match="too stiff"):
        DeltaPlant(P, PlantOptions(stribeck_nm=5.0, coulomb_smoothing_radps=1e-3))


def test_defaults_are_the_papers_plant():
    o = PlantOptions()
    assert (o.forearm, o.current_loop_lag_s, o.stribeck_nm, o.viscous_nms, o.coulomb_nm) == (
        "lumped",
        0.0,
        0.0,
        0.0,
        0.0,
    )
    assert np.array_equal(DeltaPlant(P, o)._p, P.as_array())


def test_options_load_from_toml_tables():
    table = {"forearm": "rod", "current_loop_lag_s": 5e-4, "stribeck_nm": 0.02, "coulomb_nm": 0.05}
    o = load_section(PlantOptions, table, "plant")
    assert (o.forearm, o.current_loop_lag_s, o.stribeck_nm) == ("rod", 5e-4, 0.02)
    emu = load_section(EmulatorOptions, {"plant": table}, "emulator")
    assert emu.plant == o
    with pytest.raises(ConfigError, match="forearm"):
        load_section(PlantOptions, {"forearm": "beam"}, "plant")
    with pytest.raises(ConfigError, match="current_loop_lag_s"):
        load_section(PlantOptions, {"current_loop_lag_s": -1.0}, "plant")


def test_sensitivity_parameters_are_plain_ranged_fields():
    """What the sensitivity map varies is a plain number with a range (or a choice)."""
    import dataclasses

    robot = {f.name: f for f in dataclasses.fields(DeltaParams)}
    for name in ("base_radius_m", "plate_radius_m", "forearm_elbow_share"):
        lo, hi = robot[name].metadata["range"]
        assert lo <= getattr(DeltaParams(), name) <= hi and lo < hi
        assert robot[name].metadata["help"]
    plant = {f.name: f for f in dataclasses.fields(PlantOptions)}
    assert plant["forearm"].metadata["choices"] == ("lumped", "rod")
    # the rod model ignores the lumped split; the lumped one follows it
    a = DeltaParams(forearm_elbow_share=0.3)
    b = DeltaParams(forearm_elbow_share=0.7)
    assert not np.array_equal(a.as_array(), b.as_array())
    keep = np.arange(model.N_PACKED) != model.P_SHARE  # the share itself is only recorded
    assert np.array_equal(a.as_array("rod")[keep], b.as_array("rod")[keep])


def test_friction_per_joint():
    o = PlantOptions(coulomb_nm=(0.1, 0.0, 0.05), viscous_nms=[0.01, 0.02, 0.0], stribeck_nm=0.02)
    assert o.viscous_nms == (0.01, 0.02, 0.0)  # a list is kept as a tuple (frozen, hashable)
    plant = DeltaPlant(P, o)
    v = 0.3
    for i in range(3):
        expected = o.viscous_nms[i] * v + (o.coulomb_nm[i] + 0.02 * math.exp(-((v / 0.1) ** 2))) * math.tanh(
            v / o.coulomb_smoothing_radps
        )
        assert model._friction(plant._friction, i, v) == pytest.approx(expected, rel=1e-14)
    plant.reset(Q0, [1.0, -1.0, 0.5])
    e0 = plant.energy_j()
    for _ in range(100):
        plant.advance(model.gravity(P, plant.state[0]), DT)
    w_in, w_fr = plant.work_j
    assert w_fr < 0.0 and plant.energy_j() - e0 == pytest.approx(w_in + w_fr, abs=1e-9)
    loaded = load_section(PlantOptions, {"coulomb_nm": [0.1, 0.0, 0.05]}, "plant")
    assert loaded.coulomb_nm == (0.1, 0.0, 0.05)
    with pytest.raises(PlantError, match="coulomb_nm"):
        PlantOptions(coulomb_nm=(0.1, 0.2))
    with pytest.raises(PlantError, match="viscous_nms"):
        PlantOptions(viscous_nms=(0.1, -0.2, 0.0))
    with pytest.raises(ConfigError, match="coulomb_nm"):
        load_section(PlantOptions, {"coulomb_nm": [0.1, 0.2]}, "plant")


def test_options_round_trip_through_the_config_layer():
    """What the rig writes for a sim-target child (as_jsonable of [emulator]) reads back equal."""
    from hil.config import as_jsonable

    plant = PlantOptions(
        forearm="rod", coulomb_nm=(0.1, 0.0, 0.05), stribeck_nm=0.01, current_loop_lag_s=4e-4
    )
    emu = EmulatorOptions(plant=plant)

    def drop_none(d: dict) -> dict:  # TOML has no null: the writer leaves unset keys out
        return {k: drop_none(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None}

    back = load_section(EmulatorOptions, drop_none(as_jsonable(emu)), "emulator")
    assert back.plant == plant
