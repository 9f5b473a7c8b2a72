"""Delta model: kinematics against finite differences, dynamics against energy."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hil.robot import model as m
from hil.robot.plant import DeltaPlant, PlantOptions

P = m.DeltaParams()


def _workspace_grid() -> np.ndarray:
    """A 3D grid over the usable workspace (with margin from singularities)."""
    pts = []
    for z in np.linspace(-0.60, -0.25, 8):
        for xx in np.linspace(-0.20, 0.20, 9):
            for yy in np.linspace(-0.20, 0.20, 9):
                x = np.array([xx, yy, z])
                try:
                    m.workspace_check(P, x, min_margin=0.05)
                except m.UnreachableError:
                    continue
                pts.append(x)
    return np.array(pts)


GRID = _workspace_grid()


def _rk4(params: m.DeltaParams, q, qd, tau, h: float, n: int):
    """Plain RK4 on the forward dynamics (independent of the plant)."""
    q = np.array(q, dtype=float)
    qd = np.array(qd, dtype=float)
    for _ in range(n):
        a1 = m.forward_dynamics(params, q, qd, tau)
        v2 = qd + 0.5 * h * a1
        a2 = m.forward_dynamics(params, q + 0.5 * h * qd, v2, tau)
        v3 = qd + 0.5 * h * a2
        a3 = m.forward_dynamics(params, q + 0.5 * h * v2, v3, tau)
        v4 = qd + h * a3
        a4 = m.forward_dynamics(params, q + h * v3, v4, tau)
        q = q + h / 6.0 * (qd + 2 * v2 + 2 * v3 + v4)
        qd = qd + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        yield q, qd


def test_grid_covers_the_workspace():
    assert len(GRID) > 300
    assert GRID[:, 2].min() <= -0.55 and GRID[:, 2].max() >= -0.3


def test_params_table1_and_packing():
    assert P.rear_arm_length_m == 0.240 and P.forearm_length_m == 0.480
    assert P.rear_arm_mass_kg == 0.22 and P.forearm_mass_kg == 0.084
    assert P.actuator_inertia_kgm2 == 1.82e-3 and P.plate_mass_kg == 0.305
    assert P.torque_limit_nm == 23.0 and P.payload_kg == 0.0
    L = 0.24
    assert P.arm_inertia_kgm2 == pytest.approx(1.82e-3 + 0.22 * L * L / 3 + 0.042 * L * L)
    assert P.lumped_plate_mass_kg == pytest.approx(0.305 + 3 * 0.042)
    a = P.as_array()
    assert a.dtype == np.float64 and a.shape == (m.N_PACKED,)
    a[:] = 0.0  # a copy: the params are not affected
    assert P.as_array()[m.P_L] == 0.24
    heavy = P.with_payload(0.225)
    assert heavy.payload_kg == 0.225
    assert heavy.lumped_plate_mass_kg == pytest.approx(P.lumped_plate_mass_kg + 0.225)
    assert "_packed" not in {f.name for f in dataclasses.fields(P)}
    assert heavy == m.DeltaParams(payload_kg=0.225)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"rear_arm_length_m": -0.1}, "rear_arm_length_m"),
        ({"forearm_length_m": 0.0}, "forearm_length_m"),
        ({"payload_kg": -1.0}, "payload_kg"),
        ({"forearm_elbow_share": 1.5}, "forearm_elbow_share"),
        ({"gravity_mps2": float("nan")}, "gravity_mps2"),
        ({"torque_limit_nm": 0.0}, "torque_limit_nm"),
        ({"plate_mass_kg": "heavy"}, "plate_mass_kg"),
        (
            {"actuator_inertia_kgm2": 0.0, "rear_arm_mass_kg": 0.0, "forearm_mass_kg": 0.0},
            "inertia",
        ),
    ],
)
def test_params_validation(kwargs, word):
    with pytest.raises(m.ModelError, match=word):
        m.DeltaParams(**kwargs)
    with pytest.raises(ValueError):  # ModelError is a ValueError for generic handlers
        m.DeltaParams(**kwargs)


def test_ik_fk_round_trip_over_workspace():
    worst_x = 0.0
    worst_q = 0.0
    for x in GRID:
        q = m.ik(P, x)
        x2 = m.fk(P, q)
        worst_x = max(worst_x, float(np.abs(x2 - x).max()))
        worst_q = max(worst_q, float(np.abs(m.ik(P, x2) - q).max()))
    assert worst_x < 1e-12
    assert worst_q < 1e-10


def test_ik_geometry_closes_chains_elbow_out():
    x = np.array([0.07, -0.04, -0.45])
    q = m.ik(P, x)
    elbows = m.elbow_positions(P, q)
    joints = m.plate_joint_positions(P, x)
    base = m.base_joint_positions(P)
    np.testing.assert_allclose(np.linalg.norm(joints - elbows, axis=1), 0.48, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(elbows - base, axis=1), 0.24, atol=1e-12)
    # elbow-out: every elbow is farther from the vertical axis than its motor
    assert np.all(np.linalg.norm(elbows[:, :2], axis=1) > P.base_radius_m)
    # the centre pose is symmetric and the arms point down (q > 0)
    q0 = m.ik(P, [0.0, 0.0, -0.4])
    assert np.ptp(q0) < 1e-12 and q0[0] > 0


@pytest.mark.parametrize("x", [[0.0, 0.0, -0.9], [0.8, 0.0, -0.4], [0.0, -0.6, -0.2]])
def test_unreachable_points_raise_and_name_the_point(x):
    with pytest.raises(m.UnreachableError, match=r"unreachable") as info:
        m.ik(P, x)
    assert f"{x[2]:.6g}" in str(info.value)


def test_bad_inputs_raise_model_errors():
    with pytest.raises(m.ModelError, match="shape"):
        m.ik(P, [0.0, 0.0])
    with pytest.raises(m.ModelError, match="finite"):
        m.fk(P, [0.0, np.nan, 0.0])
    with pytest.raises(m.ModelError, match="numbers"):
        m.fk(P, ["a", "b", "c"])
    with pytest.raises(m.ModelError, match="out"):
        m.ik(P, [0, 0, -0.4], out=np.empty(4))


def test_fk_without_assembly_raises():
    # A short forearm: these angles put the sphere centres too far apart to meet.
    short = m.DeltaParams(forearm_length_m=0.1)
    with pytest.raises(m.AssemblyError, match="cannot be assembled"):
        m.fk(short, [1.2, -1.2, 0.0])


def test_jacobian_against_finite_differences():
    h = 1e-6
    worst = 0.0
    for x in GRID[::3]:
        q = m.ik(P, x)
        J = m.jacobian(P, q)
        Jfd = np.empty((3, 3))
        for j in range(3):
            e = np.zeros(3)
            e[j] = h
            Jfd[:, j] = (m.fk(P, q + e) - m.fk(P, q - e)) / (2 * h)
        worst = max(worst, float(np.abs(J - Jfd).max() / np.abs(J).max()))
    assert worst < 1e-7


def test_jdot_qd_against_finite_differences():
    rng = np.random.default_rng(1)
    h = 1e-6
    worst = 0.0
    for x in GRID[::5]:
        q = m.ik(P, x)
        qd = rng.uniform(-5, 5, 3)
        # d/dt (J(q(t)) qd) along q(t) = q + t qd
        fd = (m.jacobian(P, q + h * qd) - m.jacobian(P, q - h * qd)) @ qd / (2 * h)
        jd = m.jdot_qd(P, q, qd)
        worst = max(worst, float(np.abs(jd - fd).max() / max(np.abs(fd).max(), 1e-9)))
        # and the definition: second derivative of FK along a path with qdd = 0
        x_fd = (m.fk(P, q + 1e-4 * qd) - 2 * m.fk(P, q) + m.fk(P, q - 1e-4 * qd)) / 1e-8
        assert np.abs(x_fd - jd).max() < 1e-4 * max(np.abs(jd).max(), 1.0)
    assert worst < 1e-6


def test_kinematics_kernel_matches_wrappers():
    p = P.as_array()
    q = m.ik(P, [0.03, 0.08, -0.5])
    qd = np.array([1.0, -2.0, 0.5])
    x, xd, jd = np.empty(3), np.empty(3), np.empty(3)
    J = np.empty((3, 3))
    assert m.kinematics_kernel(p, q, qd, x, xd, J, jd) == 0
    np.testing.assert_allclose(x, m.fk(P, q), atol=1e-15)
    np.testing.assert_allclose(J, m.jacobian(P, q), atol=1e-15)
    np.testing.assert_allclose(xd, J @ qd, atol=1e-14)
    np.testing.assert_allclose(jd, m.jdot_qd(P, q, qd), atol=1e-14)


def test_mass_matrix_symmetric_positive_definite():
    min_eig = np.inf
    for x in GRID:
        q = m.ik(P, x)
        M = m.mass_matrix(P, q)
        np.testing.assert_allclose(M, M.T, atol=0, rtol=0)
        min_eig = min(min_eig, float(np.linalg.eigvalsh(M).min()))
    # M = I_b 1 + m_n J^T J: its eigenvalues are at least I_b
    assert min_eig >= P.arm_inertia_kgm2 * (1 - 1e-12)


def test_kinetic_energy_independent_of_jacobian_code():
    """1/2 qd^T M qd against the kinetic energy of the lumped masses built from FK alone."""
    rng = np.random.default_rng(2)
    for x in GRID[::17]:
        q = m.ik(P, x)
        qd = rng.uniform(-3, 3, 3)
        h = 1e-6
        xd = (m.fk(P, q + h * qd) - m.fk(P, q - h * qd)) / (2 * h)
        ke_ref = 0.5 * P.arm_inertia_kgm2 * qd @ qd + 0.5 * P.lumped_plate_mass_kg * xd @ xd
        ke, _ = m.energy(P, q, qd)
        assert ke == pytest.approx(ke_ref, rel=1e-8)


def test_gravity_is_the_gradient_of_potential():
    h = 1e-6
    for x in GRID[::11]:
        q = m.ik(P, x)
        g_fd = np.empty(3)
        for j in range(3):
            e = np.zeros(3)
            e[j] = h
            g_fd[j] = (m.energy(P, q + e, np.zeros(3))[1] - m.energy(P, q - e, np.zeros(3))[1]) / (2 * h)
        np.testing.assert_allclose(m.gravity(P, q), g_fd, rtol=1e-7, atol=1e-9)
    # holding the plate costs torque in the lifting (negative q) direction
    assert np.all(m.gravity(P, m.ik(P, [0, 0, -0.4])) < 0)


def test_inverse_forward_dynamics_round_trip():
    rng = np.random.default_rng(3)
    for x in GRID[::13]:
        q = m.ik(P, x)
        qd = rng.uniform(-4, 4, 3)
        tau = rng.uniform(-20, 20, 3)
        qdd = m.forward_dynamics(P, q, qd, tau)
        np.testing.assert_allclose(m.inverse_dynamics(P, q, qd, qdd), tau, rtol=1e-10, atol=1e-10)
        M, cqd, G = m.dynamics_terms(P, q, qd)
        np.testing.assert_allclose(M @ qdd + cqd + G, tau, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(cqd, m.coriolis_qd(P, q, qd), rtol=0, atol=0)
        J = m.jacobian(P, q)
        np.testing.assert_allclose(
            cqd, P.lumped_plate_mass_kg * J.T @ m.jdot_qd(P, q, qd), rtol=1e-12, atol=1e-14
        )


# The plant's default fine step: 4 RK4 substeps per 1 ms period (hil.robot.plant.PlantOptions).
PLANT_STEP_S = 0.25e-3


def test_energy_conserved_zero_gravity_zero_torque():
    params = m.DeltaParams(gravity_mps2=0.0)
    q0 = m.ik(params, [0.0, 0.0, -0.4])
    qd0 = np.array([0.5, -0.3, 0.2])
    e0 = sum(m.energy(params, q0, qd0))
    drift = 0.0
    qs = []
    for q, qd in _rk4(params, q0, qd0, np.zeros(3), PLANT_STEP_S, round(1.0 / PLANT_STEP_S)):
        drift = max(drift, abs(sum(m.energy(params, q, qd)) - e0))
        qs.append(q)
    qs = np.array(qs)
    assert np.ptp(qs, axis=0).max() > 0.3  # it really moved through the workspace
    assert drift / e0 < 1e-6


def test_energy_conserved_with_gravity_around_a_stable_pose():
    """Zero torque under gravity falls into a singular hanging pose within 1 s, so the
    gravity case holds a constant torque tau0 = G(q0) at a pose where that is a stable
    equilibrium: E = T + U - tau0 . q is then conserved and G is exercised fully."""
    q0 = m.ik(P, [0.1, 0.0, -0.5])
    tau0 = m.gravity(P, q0)
    qd0 = np.array([1.0, -0.6, 0.4])

    def total(q, qd):
        return sum(m.energy(P, q, qd)) - tau0 @ q

    e0 = total(q0, qd0)
    drift = 0.0
    ke_max = 0.0
    for q, qd in _rk4(P, q0, qd0, tau0, PLANT_STEP_S, round(1.0 / PLANT_STEP_S)):
        drift = max(drift, abs(total(q, qd) - e0))
        ke_max = max(ke_max, m.energy(P, q, qd)[0])
    # relative to the energy exchanged (the peak kinetic energy)
    assert drift / ke_max < 1e-6


def test_singularity_margins_and_workspace_check():
    mg = m.singularity_margins(P, m.ik(P, [0, 0, -0.4]))
    assert mg.shape == (4,) and np.all((mg > 0.5) & (mg <= 1.0))
    # near full stretch (reach 0.7171 m below the centre) the serial margin collapses:
    # at z = -0.715 the elbow is within 10 deg of straight, sin(9.3 deg) = 0.16
    q_str = m.ik(P, [0.0, 0.0, -0.715])
    assert m.singularity_margins(P, q_str)[:3].max() < 0.2
    # the elbow-out IK reaches points above the base, but the plate cannot go there
    m.ik(P, [0.0, 0.0, 0.3])
    with pytest.raises(m.UnreachableError, match="below the base plane"):
        m.workspace_check(P, [0.0, 0.0, 0.3])
    with pytest.raises(m.UnreachableError, match="serial"):
        m.workspace_check(P, [0.0, 0.0, -0.715], min_margin=0.2)


def test_joint_references_match_single_point_functions():
    rng = np.random.default_rng(4)
    X = GRID[::7]
    XD = rng.uniform(-2, 2, X.shape)
    XDD = rng.uniform(-50, 50, X.shape)
    Q, QD, QDD = m.joint_references(P, X, XD, XDD)
    for k in range(len(X)):
        np.testing.assert_allclose(Q[k], m.ik(P, X[k]), atol=1e-14)
        J = m.jacobian(P, Q[k])
        np.testing.assert_allclose(J @ QD[k], XD[k], atol=1e-10)
        np.testing.assert_allclose(J @ QDD[k] + m.jdot_qd(P, Q[k], QD[k]), XDD[k], atol=1e-8)
    with pytest.raises(m.UnreachableError, match="row 1"):
        m.joint_references(P, np.array([[0, 0, -0.4], [0, 0, -1.0]]), np.zeros((2, 3)), np.zeros((2, 3)))


KERNELS = sorted(name for name in dir(m) if name.endswith("_kernel"))


def test_warmup_compiles_every_kernel_for_the_types_the_callers_pass():
    m.warmup()
    compiled = {name: len(getattr(m, name).signatures) for name in KERNELS}
    assert len(compiled) >= 11 and min(compiled.values()) >= 1, compiled
    # What the control loop and its stop law pass (params.as_array(), float64 buffers), the
    # plant's integration and the public functions: none of them compiles anything more.
    p = P.as_array()
    q = m.ik(P, [0.05, -0.03, -0.45])
    qd = np.array([0.3, -0.2, 0.1])
    m.fk_kernel(p, q, np.zeros(3))
    m.dynamics_terms_kernel(p, q, np.zeros(3), np.zeros((3, 3)), np.zeros(3), np.zeros(3))
    plant = DeltaPlant(P, PlantOptions())
    plant.reset(q, qd)
    plant.advance(np.array([1.0, -1.0, 0.5]), 1e-3)
    plant.measure(np.zeros(3), np.zeros(3))
    m.fk(P, q), m.jacobian(P, q), m.jdot_qd(P, q, qd), m.dynamics_terms(P, q, qd)
    m.forward_dynamics(P, q, qd, np.ones(3)), m.inverse_dynamics(P, q, qd, np.ones(3))
    m.singularity_margins(P, q), m.energy(P, q, qd)
    m.joint_references(P, GRID[:3], np.zeros((3, 3)), np.zeros((3, 3)))
    assert {name: len(getattr(m, name).signatures) for name in KERNELS} == compiled


def test_compiled_kernels_compute_what_their_python_source_does():
    """The cached machine code against the same functions run by the interpreter (a stale
    numba cache or a miscompilation would show here)."""
    m.warmup()
    p = P.as_array()
    x = np.array([0.05, -0.03, -0.45])
    q = m.ik(P, x)
    qd = np.array([0.3, -0.2, 0.1])
    tau = np.array([1.0, -2.0, 0.5])
    calls = {
        "ik_kernel": (p, x, np.zeros(3)),
        "fk_kernel": (p, q, np.zeros(3)),
        "jacobian_kernel": (p, q, np.zeros((3, 3))),
        "jdot_qd_kernel": (p, q, qd, np.zeros(3)),
        "dynamics_terms_kernel": (p, q, qd, np.zeros((3, 3)), np.zeros(3), np.zeros(3)),
        "forward_dynamics_kernel": (p, q, qd, tau, np.zeros(3)),
        "inverse_dynamics_kernel": (p, q, qd, tau, np.zeros(3)),
        "margins_kernel": (p, q, np.zeros(4)),
    }
    for name, args in calls.items():
        kernel = getattr(m, name)
        jit_args = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        py_args = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        assert kernel(*jit_args) == kernel.py_func(*py_args), name
        for got, want in zip(jit_args, py_args, strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14, err_msg=name)
