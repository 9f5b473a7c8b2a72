"""Delta robot model: kinematics and lumped-mass dynamics (paper section 4.1, eq. 41).

Geometry (the paper gives no figure dimensions beyond Table 1, so this is ours):

- Arm i sits at azimuth phi_i = 0, 120, 240 deg. Its motor axis is horizontal, tangent to
  the base circle of radius R, at B_i = R u_i with u_i = (cos phi_i, sin phi_i, 0).
- q_i is the rear-arm angle below the horizontal (positive down). The elbow is
  E_i = B_i + L (cos q_i u_i - sin q_i e_z).
- z points up, the base plane is z = 0, the travelling plate is below (z < 0). The plate
  joint of chain i is P_i = x + r u_i; the forearm closes |P_i - E_i| = l.
- Inverse kinematics takes the elbow-out branch (the elbow outside the base circle in the
  usual workspace); forward kinematics takes the lower of the two three-sphere solutions.

Dynamics (virtual work, as in Codourey's simplified model used by the paper):

- Each rear arm is a uniform rod (m_b L^2 / 3 about the motor axis) plus the actuator
  inertia plus the elbow share of its forearm mass (`forearm_elbow_share * m_f`) at L.
- The rest of the three forearm masses and the plate (+ payload) are a point mass m_n at x.
- Then with the constraint Jacobian J (xd = J qd):
  M(q) = I_b 1 + m_n J^T J, C(q, qd) qd = m_n J^T Jdot qd, G(q) = G_arm(q) + m_n J^T (0, 0, g)
  and tau = M qdd + C qd + G (eq. 41). For point masses this is exact (d'Alembert), so
  the total energy is conserved with zero torque: the tests check that.
- Two point masses m_f/2 at the ends give a forearm m_f l^2/4 of rotational inertia about its
  centre; a uniform rod has m_f l^2/12. `forearm="rod"` (`DeltaParams.as_array("rod")`, the
  plant option `PlantOptions.forearm`) models the rod exactly: a thin rod has the same kinetic
  energy, for every motion, as m_f/6 at each end plus 2 m_f/3 at its centre (same mass, centre
  and inertia tensor about perpendicular axes; a thin rod has none about its own axis). The
  pair of bars of a forearm is a parallelogram: both bars have the end velocities E_i', xd of
  the centre line, so the pair behaves as one rod of mass m_f. With the centre point
  (E_i + P_i) / 2, d'Alembert gives
    I_b = I_m + m_b L^2/3 + m_f L^2/3,  m_n = m_plate + m_payload + m_f  (inertia),
    M_ij += m_x (E_i' . J_j + E_j' . J_i),
    (C qd)_i += m_x (E_i' . Jdot qd + J_i . sum_k E_k'' qd_k^2),  m_x = m_f / 6,
  and gravity sees the rod at its centre: m_f/2 at the elbow, 3 m_f/2 on the plate side
  (the lumped share 1/2 gives the same G). `forearm_elbow_share` applies to "lumped" only.

Hot-path code calls the numba kernels (`*_kernel`) with `params.as_array()` and
preallocated outputs; the Python wrappers (`ik`, `fk`, ...) validate and raise.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields, replace

import numpy as np
from numba import njit

__all__ = [
    "FOREARM_MODELS",
    "N_FRICTION",
    "N_PACKED",
    "AssemblyError",
    "DeltaParams",
    "ModelError",
    "SingularityError",
    "UnreachableError",
    "base_joint_positions",
    "coriolis_qd",
    "dynamics_terms",
    "dynamics_terms_kernel",
    "elbow_positions",
    "energy",
    "fk",
    "fk_kernel",
    "forward_dynamics",
    "forward_dynamics_kernel",
    "gravity",
    "ik",
    "ik_derivatives_kernel",
    "ik_kernel",
    "integrate_kernel",
    "inverse_dynamics",
    "inverse_dynamics_kernel",
    "jacobian",
    "jacobian_kernel",
    "jdot_qd",
    "jdot_qd_kernel",
    "joint_references",
    "kinematics_kernel",
    "mass_matrix",
    "plate_joint_positions",
    "rows_margins_torque_kernel",
    "singularity_margins",
    "warmup",
    "workspace_check",
]


class ModelError(ValueError):
    """Bad input to the robot model."""


class UnreachableError(ModelError):
    """A Cartesian point outside the reach of at least one kinematic chain."""


class AssemblyError(ModelError):
    """Joint angles for which the three forearms cannot close on a plate (FK has no solution)."""


class SingularityError(ModelError):
    """A configuration where the Jacobian cannot be formed or inverted."""


# ---------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------

# Layout of the packed parameter vector given to the numba kernels.
P_L = 0  # rear-arm length [m]
P_LF = 1  # forearm length [m]
P_R = 2  # base radius [m]
P_RP = 3  # plate radius [m]
P_IB = 4  # rear-arm-side inertia about the motor axis [kg m2]
P_MN = 5  # lumped plate mass [kg]
P_GARM = 6  # rear-arm gravity torque amplitude (times cos q) [N m]
P_G = 7  # gravity [m/s2]
P_TAU_MAX = 8  # torque limit per motor [N m]
P_MB = 9
P_MF = 10
P_IM = 11
P_MPLATE = 12
P_PAYLOAD = 13
P_SHARE = 14
P_ME = 15  # forearm mass lumped at each elbow [kg]
P_MNG = 16  # plate-side mass that gravity acts on [kg] (= P_MN for lumped forearms)
P_MX = 17  # rod forearms: elbow-plate coupling mass m_f / 6 per chain [kg] (0: lumped)
N_PACKED = 18

FOREARM_MODELS = ("lumped", "rod")

# Arm azimuths 0, 120, 240 deg as constants (numba freezes global tuples).
_COS = (1.0, -0.5, -0.5)
_SIN = (0.0, math.sqrt(3.0) / 2.0, -math.sqrt(3.0) / 2.0)
ARM_AZIMUTHS_RAD = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)


def _meta(lo: float, hi: float, help_: str) -> dict:
    return {"range": (lo, hi), "help": help_}


@dataclass(frozen=True)
class DeltaParams:
    """Table 1 of the paper plus the geometry it does not give (documented as assumed)."""

    rear_arm_length_m: float = field(
        default=0.240, metadata=_meta(0.01, 5.0, "rear-arm length L (Table 1: 240 mm)")
    )
    rear_arm_mass_kg: float = field(
        default=0.22, metadata=_meta(0.0, 100.0, "rear-arm mass (Table 1: 0.22 kg)")
    )
    forearm_length_m: float = field(
        default=0.480, metadata=_meta(0.01, 5.0, "forearm length l (Table 1: 480 mm)")
    )
    forearm_mass_kg: float = field(
        default=0.084,
        metadata=_meta(0.0, 100.0, "mass of one forearm (pair of bars), Table 1: 0.084 kg"),
    )
    actuator_inertia_kgm2: float = field(
        default=1.82e-3,
        metadata=_meta(0.0, 10.0, "actuator (rotor) inertia, Table 1: 1.82e-3 kg m2"),
    )
    plate_mass_kg: float = field(
        default=0.305, metadata=_meta(0.0, 100.0, "travelling-plate mass (Table 1: 0.305 kg)")
    )
    payload_kg: float = field(
        default=0.0, metadata=_meta(0.0, 100.0, "payload carried by the plate (paper: 0.225 kg)")
    )
    base_radius_m: float = field(
        default=0.10,
        metadata=_meta(0.0, 5.0, "base radius R, ASSUMED: the paper does not give it"),
    )
    plate_radius_m: float = field(
        default=0.035,
        metadata=_meta(0.0, 5.0, "plate radius r, ASSUMED: the paper does not give it"),
    )
    forearm_elbow_share: float = field(
        default=0.5,
        metadata=_meta(0.0, 1.0, "share of forearm mass lumped at the elbow (2/3: Codourey)"),
    )
    gravity_mps2: float = field(default=9.81, metadata=_meta(0.0, 100.0, "gravity acceleration, along -z"))
    torque_limit_nm: float = field(
        default=23.0, metadata=_meta(0.0, 1000.0, "torque limit per motor (paper: 23 N m)")
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ModelError(f"DeltaParams.{f.name} must be a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise ModelError(f"DeltaParams.{f.name} must be finite, got {value!r}")
            lo, hi = f.metadata["range"]
            if not lo <= value <= hi:
                raise ModelError(f"DeltaParams.{f.name} = {value!r} is outside [{lo}, {hi}]")
        if self.torque_limit_nm <= 0.0:
            raise ModelError("DeltaParams.torque_limit_nm must be > 0")
        p = self._pack("lumped")
        if p[P_IB] <= 0.0:
            raise ModelError(
                "DeltaParams: the rear-arm side inertia is zero (actuator inertia, rear-arm "
                "mass and elbow mass all 0); the mass matrix would be singular"
            )
        # Not dataclass fields (so `fields()` lists only the parameters): cached, private
        # packed copies that the Python wrappers hand to the kernels.
        object.__setattr__(self, "_packed", p)
        object.__setattr__(self, "_packed_rod", self._pack("rod"))

    def _pack(self, forearm: str) -> np.ndarray:
        L = float(self.rear_arm_length_m)
        m_f = self.forearm_mass_kg
        m_load = self.plate_mass_kg + self.payload_kg
        if forearm == "rod":
            # See the module docstring: m_f/6 at each end plus 2 m_f/3 at the centre.
            m_e = m_f / 3.0  # inertial mass at the elbow
            m_n = m_load + m_f
            m_eg = 0.5 * m_f  # gravitational mass at the elbow (the rod's centre)
            m_ng = m_load + 1.5 * m_f
            m_x = m_f / 6.0
        else:
            m_e = self.forearm_elbow_share * m_f
            m_n = m_load + 3.0 * (1.0 - self.forearm_elbow_share) * m_f
            m_eg = m_e
            m_ng = m_n
            m_x = 0.0
        p = np.empty(N_PACKED, dtype=np.float64)
        p[P_L] = L
        p[P_LF] = self.forearm_length_m
        p[P_R] = self.base_radius_m
        p[P_RP] = self.plate_radius_m
        p[P_IB] = self.actuator_inertia_kgm2 + self.rear_arm_mass_kg * L * L / 3.0 + m_e * L * L
        p[P_MN] = m_n
        # U_arm = -(m_b L/2 + m_e L) g sin q, so dU/dq = -GARM cos q.
        p[P_GARM] = (self.rear_arm_mass_kg * L / 2.0 + m_eg * L) * self.gravity_mps2
        p[P_G] = self.gravity_mps2
        p[P_TAU_MAX] = self.torque_limit_nm
        p[P_MB] = self.rear_arm_mass_kg
        p[P_MF] = m_f
        p[P_IM] = self.actuator_inertia_kgm2
        p[P_MPLATE] = self.plate_mass_kg
        p[P_PAYLOAD] = self.payload_kg
        p[P_SHARE] = self.forearm_elbow_share
        p[P_ME] = m_e
        p[P_MNG] = m_ng
        p[P_MX] = m_x
        return p

    def as_array(self, forearm: str = "lumped") -> np.ndarray:
        """Packed float64 vector for the numba kernels (a fresh copy; make it once, up front).

        `forearm`: "lumped" (two point masses, `forearm_elbow_share`; the paper's model) or
        "rod" (uniform rods, see the module docstring)."""
        return _packed(self, forearm).copy()

    def with_payload(self, kg: float) -> DeltaParams:
        """The same robot carrying `kg` on the plate."""
        return replace(self, payload_kg=kg)

    @property
    def arm_inertia_kgm2(self) -> float:
        """I_b: actuator + rear-arm rod + elbow share of the forearm, about the motor axis."""
        return float(self._packed[P_IB])

    @property
    def lumped_plate_mass_kg(self) -> float:
        """m_n: plate + payload + the non-elbow share of the three forearms."""
        return float(self._packed[P_MN])


# ---------------------------------------------------------------------------------------
# Numba kernels. Inner helpers work on scalars and tuples (no heap allocation); the
# exported kernels take the packed parameters and write into caller-provided arrays.
# Status codes: 0 ok; IK 1..3 = chain i-1 cannot reach; FK_FAIL; PARALLEL; SERIAL.
# ---------------------------------------------------------------------------------------

ST_OK = 0
ST_FK_FAIL = 4  # the three spheres do not intersect: angles cannot be assembled
ST_PARALLEL = 5  # forearms (nearly) coplanar: J cannot be formed
ST_SERIAL = 6  # a forearm (nearly) aligned with its rear arm: J cannot be inverted
ST_NONFINITE = 7
ST_JOINT_RANGE = 8  # a joint left the range given to the integrator
ST_RUNAWAY = 9  # a joint speed above the bound given to the integrator

_DET_EPS = 1e-9  # |det(s_i / l)| below this is treated as a parallel singularity
_SER_EPS = 1e-9  # |b_i| / (L l) below this is treated as a serial singularity


@njit(cache=True)
def _dot(a0, a1, a2, b0, b1, b2):
    return a0 * b0 + a1 * b1 + a2 * b2


@njit(cache=True)
def _cross(a0, a1, a2, b0, b1, b2):
    return (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)


@njit(cache=True)
def _center(p, i, qi):
    """Sphere centre of chain i: the elbow moved by -r u_i (so the plate centre lies on it)."""
    a = p[P_R] - p[P_RP] + p[P_L] * math.cos(qi)
    return (a * _COS[i], a * _SIN[i], -p[P_L] * math.sin(qi))


@njit(cache=True)
def _fk_core(p, q0, q1, q2):
    """Three-sphere intersection, lower solution. Returns (status, x, y, z)."""
    c10, c11, c12 = _center(p, 0, q0)
    c20, c21, c22 = _center(p, 1, q1)
    c30, c31, c32 = _center(p, 2, q2)
    l_f = p[P_LF]
    d0, d1, d2 = c20 - c10, c21 - c11, c22 - c12
    d = math.sqrt(_dot(d0, d1, d2, d0, d1, d2))
    if not d > 1e-12:
        return ST_FK_FAIL, 0.0, 0.0, 0.0
    ex0, ex1, ex2 = d0 / d, d1 / d, d2 / d
    w0, w1, w2 = c30 - c10, c31 - c11, c32 - c12
    ii = _dot(ex0, ex1, ex2, w0, w1, w2)
    t0, t1, t2 = w0 - ii * ex0, w1 - ii * ex1, w2 - ii * ex2
    jj = math.sqrt(_dot(t0, t1, t2, t0, t1, t2))
    if not jj > 1e-12:
        return ST_FK_FAIL, 0.0, 0.0, 0.0
    ey0, ey1, ey2 = t0 / jj, t1 / jj, t2 / jj
    ez0, ez1, ez2 = _cross(ex0, ex1, ex2, ey0, ey1, ey2)
    # Equal radii: the circle of spheres 1-2 sits at d/2 along ex.
    X = 0.5 * d
    Y = (ii * ii + jj * jj - 2.0 * ii * X) / (2.0 * jj)
    h2 = l_f * l_f - X * X - Y * Y
    if not h2 >= 0.0:
        return ST_FK_FAIL, 0.0, 0.0, 0.0
    h = math.sqrt(h2)
    if ez2 > 0.0:  # take the point below the plane of the centres
        h = -h
    return (
        ST_OK,
        c10 + X * ex0 + Y * ey0 + h * ez0,
        c11 + X * ex1 + Y * ey1 + h * ez1,
        c12 + X * ex2 + Y * ey2 + h * ez2,
    )


@njit(cache=True)
def _ik_arm(p, i, x, y, z):
    """Elbow-out solution of chain i. Returns (ok, q_i)."""
    L = p[P_L]
    l_f = p[P_LF]
    xl = x * _COS[i] + y * _SIN[i]
    yl = -x * _SIN[i] + y * _COS[i]
    a = p[P_R] - p[P_RP] - xl
    # (a + L cos q)^2 + yl^2 + (z + L sin q)^2 = l^2  ->  A cos q + B sin q = K
    A = 2.0 * a * L
    B = 2.0 * z * L
    K = l_f * l_f - L * L - a * a - yl * yl - z * z
    rho = math.sqrt(A * A + B * B)
    if not rho > 0.0:
        return False, 0.0
    c = K / rho
    if not -1.0 <= c <= 1.0:
        return False, 0.0
    qi = math.atan2(B, A) + math.acos(c)
    if qi > math.pi:
        qi -= 2.0 * math.pi
    return True, qi


@njit(cache=True)
def _chain_vectors(p, i, qi, x0, x1, x2):
    """s_i = P_i - E_i (elbow to plate joint), E_i' = dE_i/dq_i, b_i = s_i . E_i'."""
    c0, c1, c2 = _center(p, i, qi)
    s0, s1, s2 = x0 - c0, x1 - c1, x2 - c2
    L = p[P_L]
    sq = math.sin(qi)
    cq = math.cos(qi)
    e0, e1, e2 = -L * sq * _COS[i], -L * sq * _SIN[i], -L * cq
    return s0, s1, s2, e0, e1, e2, _dot(s0, s1, s2, e0, e1, e2)


@njit(cache=True)
def _kin_core(p, q0, q1, q2, qd0, qd1, qd2):
    """FK, J (as columns), xd = J qd and Jdot qd.

    With s_i . s_i = l^2: s_i . xd = b_i qd_i, i.e. A xd = B qd, J = A^-1 B. Differentiating
    s_i . sdot_i = 0 once more: A xdd = B qdd + c, c_i = s_i . E_i'' qd_i^2 - |sdot_i|^2,
    so Jdot qd = A^-1 c. A^-1 has the columns (s1 x s2, s2 x s0, s0 x s1) / det.
    """
    st, x0, x1, x2 = _fk_core(p, q0, q1, q2)
    if st != ST_OK:
        z3 = (0.0, 0.0, 0.0)
        return st, (x0, x1, x2), z3, z3, z3, z3, z3
    a00, a01, a02, e00, e01, e02, b0 = _chain_vectors(p, 0, q0, x0, x1, x2)
    a10, a11, a12, e10, e11, e12, b1 = _chain_vectors(p, 1, q1, x0, x1, x2)
    a20, a21, a22, e20, e21, e22, b2 = _chain_vectors(p, 2, q2, x0, x1, x2)
    k00, k01, k02 = _cross(a10, a11, a12, a20, a21, a22)
    k10, k11, k12 = _cross(a20, a21, a22, a00, a01, a02)
    k20, k21, k22 = _cross(a00, a01, a02, a10, a11, a12)
    det = _dot(a00, a01, a02, k00, k01, k02)
    l_f = p[P_LF]
    if not abs(det) > _DET_EPS * l_f * l_f * l_f:
        z3 = (0.0, 0.0, 0.0)
        return ST_PARALLEL, (x0, x1, x2), z3, z3, z3, z3, z3
    inv = 1.0 / det
    f0 = b0 * inv
    f1 = b1 * inv
    f2 = b2 * inv
    J0 = (k00 * f0, k01 * f0, k02 * f0)
    J1 = (k10 * f1, k11 * f1, k12 * f1)
    J2 = (k20 * f2, k21 * f2, k22 * f2)
    xd0 = J0[0] * qd0 + J1[0] * qd1 + J2[0] * qd2
    xd1 = J0[1] * qd0 + J1[1] * qd1 + J2[1] * qd2
    xd2 = J0[2] * qd0 + J1[2] * qd1 + J2[2] * qd2
    L = p[P_L]
    # sdot_i = xd - E_i' qd_i ; E_i'' = L (-cos q u_i + sin q e_z)
    c0 = _jd_term(L, 0, q0, qd0, a00, a01, a02, e00, e01, e02, xd0, xd1, xd2)
    c1 = _jd_term(L, 1, q1, qd1, a10, a11, a12, e10, e11, e12, xd0, xd1, xd2)
    c2 = _jd_term(L, 2, q2, qd2, a20, a21, a22, e20, e21, e22, xd0, xd1, xd2)
    g0 = c0 * inv
    g1 = c1 * inv
    g2 = c2 * inv
    jd = (
        k00 * g0 + k10 * g1 + k20 * g2,
        k01 * g0 + k11 * g1 + k21 * g2,
        k02 * g0 + k12 * g1 + k22 * g2,
    )
    return ST_OK, (x0, x1, x2), J0, J1, J2, (xd0, xd1, xd2), jd


@njit(cache=True)
def _jd_term(L, i, qi, qdi, s0, s1, s2, e0, e1, e2, xd0, xd1, xd2):
    sd0 = xd0 - e0 * qdi
    sd1 = xd1 - e1 * qdi
    sd2 = xd2 - e2 * qdi
    cq = math.cos(qi)
    sq = math.sin(qi)
    ee0, ee1, ee2 = -L * cq * _COS[i], -L * cq * _SIN[i], L * sq
    return _dot(s0, s1, s2, ee0, ee1, ee2) * qdi * qdi - _dot(sd0, sd1, sd2, sd0, sd1, sd2)


@njit(cache=True)
def _dyn_core(p, q0, q1, q2, qd0, qd1, qd2):
    """M (upper triangle), C qd and G. Returns (status, M00, M01, M02, M11, M12, M22, cqd, G)."""
    st, _x, J0, J1, J2, _xd, jd = _kin_core(p, q0, q1, q2, qd0, qd1, qd2)
    ib = p[P_IB]
    mn = p[P_MN]
    m00 = ib + mn * _dot(J0[0], J0[1], J0[2], J0[0], J0[1], J0[2])
    m01 = mn * _dot(J0[0], J0[1], J0[2], J1[0], J1[1], J1[2])
    m02 = mn * _dot(J0[0], J0[1], J0[2], J2[0], J2[1], J2[2])
    m11 = ib + mn * _dot(J1[0], J1[1], J1[2], J1[0], J1[1], J1[2])
    m12 = mn * _dot(J1[0], J1[1], J1[2], J2[0], J2[1], J2[2])
    m22 = ib + mn * _dot(J2[0], J2[1], J2[2], J2[0], J2[1], J2[2])
    cqd0 = mn * _dot(J0[0], J0[1], J0[2], jd[0], jd[1], jd[2])
    cqd1 = mn * _dot(J1[0], J1[1], J1[2], jd[0], jd[1], jd[2])
    cqd2 = mn * _dot(J2[0], J2[1], J2[2], jd[0], jd[1], jd[2])
    mx = p[P_MX]
    if mx != 0.0:
        # Rod forearms: the elbow-plate coupling of the centre masses (module docstring).
        L = p[P_L]
        s0, c0 = math.sin(q0), math.cos(q0)
        s1, c1 = math.sin(q1), math.cos(q1)
        s2, c2 = math.sin(q2), math.cos(q2)
        # E_i' = L (-sin q u_i - cos q e_z), E_i'' = L (-cos q u_i + sin q e_z)
        E0 = (-L * s0 * _COS[0], -L * s0 * _SIN[0], -L * c0)
        E1 = (-L * s1 * _COS[1], -L * s1 * _SIN[1], -L * c1)
        E2 = (-L * s2 * _COS[2], -L * s2 * _SIN[2], -L * c2)
        w0, w1, w2 = qd0 * qd0, qd1 * qd1, qd2 * qd2
        a0 = -L * (c0 * _COS[0] * w0 + c1 * _COS[1] * w1 + c2 * _COS[2] * w2)
        a1 = -L * (c0 * _SIN[0] * w0 + c1 * _SIN[1] * w1 + c2 * _SIN[2] * w2)
        a2 = L * (s0 * w0 + s1 * w1 + s2 * w2)
        d00 = _dot(E0[0], E0[1], E0[2], J0[0], J0[1], J0[2])
        d01 = _dot(E0[0], E0[1], E0[2], J1[0], J1[1], J1[2])
        d02 = _dot(E0[0], E0[1], E0[2], J2[0], J2[1], J2[2])
        d10 = _dot(E1[0], E1[1], E1[2], J0[0], J0[1], J0[2])
        d11 = _dot(E1[0], E1[1], E1[2], J1[0], J1[1], J1[2])
        d12 = _dot(E1[0], E1[1], E1[2], J2[0], J2[1], J2[2])
        d20 = _dot(E2[0], E2[1], E2[2], J0[0], J0[1], J0[2])
        d21 = _dot(E2[0], E2[1], E2[2], J1[0], J1[1], J1[2])
        d22 = _dot(E2[0], E2[1], E2[2], J2[0], J2[1], J2[2])
        m00 += 2.0 * mx * d00
        m01 += mx * (d01 + d10)
        m02 += mx * (d02 + d20)
        m11 += 2.0 * mx * d11
        m12 += mx * (d12 + d21)
        m22 += 2.0 * mx * d22
        cqd0 += mx * (_dot(E0[0], E0[1], E0[2], jd[0], jd[1], jd[2]) + _dot(J0[0], J0[1], J0[2], a0, a1, a2))
        cqd1 += mx * (_dot(E1[0], E1[1], E1[2], jd[0], jd[1], jd[2]) + _dot(J1[0], J1[1], J1[2], a0, a1, a2))
        cqd2 += mx * (_dot(E2[0], E2[1], E2[2], jd[0], jd[1], jd[2]) + _dot(J2[0], J2[1], J2[2], a0, a1, a2))
    garm = p[P_GARM]
    wn = p[P_MNG] * p[P_G]
    grav = (
        -garm * math.cos(q0) + wn * J0[2],
        -garm * math.cos(q1) + wn * J1[2],
        -garm * math.cos(q2) + wn * J2[2],
    )
    return st, m00, m01, m02, m11, m12, m22, (cqd0, cqd1, cqd2), grav


@njit(cache=True)
def _solve_sym3(m00, m01, m02, m11, m12, m22, r0, r1, r2):
    """Solve a symmetric 3x3 system by the adjugate (M is SPD and well conditioned here)."""
    a00 = m11 * m22 - m12 * m12
    a01 = m02 * m12 - m01 * m22
    a02 = m01 * m12 - m02 * m11
    a11 = m00 * m22 - m02 * m02
    a12 = m01 * m02 - m00 * m12
    a22 = m00 * m11 - m01 * m01
    det = m00 * a00 + m01 * a01 + m02 * a02
    inv = 1.0 / det
    return (
        (a00 * r0 + a01 * r1 + a02 * r2) * inv,
        (a01 * r0 + a11 * r1 + a12 * r2) * inv,
        (a02 * r0 + a12 * r1 + a22 * r2) * inv,
    )


@njit(cache=True)
def _fd_core(p, q0, q1, q2, qd0, qd1, qd2, t0, t1, t2):
    """Forward dynamics: qdd = M^-1 (tau - C qd - G) (eq. 41). Returns (status, qdd)."""
    st, m00, m01, m02, m11, m12, m22, cqd, grav = _dyn_core(p, q0, q1, q2, qd0, qd1, qd2)
    if st != ST_OK:
        return st, 0.0, 0.0, 0.0
    a0, a1, a2 = _solve_sym3(
        m00,
        m01,
        m02,
        m11,
        m12,
        m22,
        t0 - cqd[0] - grav[0],
        t1 - cqd[1] - grav[1],
        t2 - cqd[2] - grav[2],
    )
    return ST_OK, a0, a1, a2


@njit(cache=True)
def ik_kernel(p, x, out_q):
    """IK of one point. Returns 0, or i+1 for the first chain i that cannot reach."""
    for i in range(3):
        ok, qi = _ik_arm(p, i, x[0], x[1], x[2])
        if not ok:
            return i + 1
        out_q[i] = qi
    return ST_OK


@njit(cache=True)
def fk_kernel(p, q, out_x):
    st, x0, x1, x2 = _fk_core(p, q[0], q[1], q[2])
    out_x[0] = x0
    out_x[1] = x1
    out_x[2] = x2
    return st


@njit(cache=True)
def fk_rows_kernel(p, q, out_x):
    """FK of every row of q (N, 3) into out_x; returns the first failing row or -1."""
    for k in range(q.shape[0]):
        if fk_kernel(p, q[k], out_x[k]) != 0:
            return k
    return -1


@njit(cache=True)
def kinematics_kernel(p, q, qd, out_x, out_xd, out_J, out_jdqd):
    """FK, velocity, Jacobian (xd = J qd, out_J is 3x3) and Jdot qd in one pass."""
    st, x, J0, J1, J2, xd, jd = _kin_core(p, q[0], q[1], q[2], qd[0], qd[1], qd[2])
    for r in range(3):
        out_x[r] = x[r]
        out_xd[r] = xd[r]
        out_jdqd[r] = jd[r]
        out_J[r, 0] = J0[r]
        out_J[r, 1] = J1[r]
        out_J[r, 2] = J2[r]
    return st


@njit(cache=True)
def jacobian_kernel(p, q, out_J):
    st, _x, J0, J1, J2, _xd, _jd = _kin_core(p, q[0], q[1], q[2], 0.0, 0.0, 0.0)
    for r in range(3):
        out_J[r, 0] = J0[r]
        out_J[r, 1] = J1[r]
        out_J[r, 2] = J2[r]
    return st


@njit(cache=True)
def jdot_qd_kernel(p, q, qd, out):
    st, _x, _J0, _J1, _J2, _xd, jd = _kin_core(p, q[0], q[1], q[2], qd[0], qd[1], qd[2])
    for r in range(3):
        out[r] = jd[r]
    return st


@njit(cache=True)
def dynamics_terms_kernel(p, q, qd, out_M, out_cqd, out_G):
    st, m00, m01, m02, m11, m12, m22, cqd, grav = _dyn_core(p, q[0], q[1], q[2], qd[0], qd[1], qd[2])
    out_M[0, 0] = m00
    out_M[0, 1] = m01
    out_M[0, 2] = m02
    out_M[1, 0] = m01
    out_M[1, 1] = m11
    out_M[1, 2] = m12
    out_M[2, 0] = m02
    out_M[2, 1] = m12
    out_M[2, 2] = m22
    for r in range(3):
        out_cqd[r] = cqd[r]
        out_G[r] = grav[r]
    return st


@njit(cache=True)
def forward_dynamics_kernel(p, q, qd, tau, out_qdd):
    st, a0, a1, a2 = _fd_core(p, q[0], q[1], q[2], qd[0], qd[1], qd[2], tau[0], tau[1], tau[2])
    out_qdd[0] = a0
    out_qdd[1] = a1
    out_qdd[2] = a2
    return st


@njit(cache=True)
def inverse_dynamics_kernel(p, q, qd, qdd, out_tau):
    """tau = M qdd + C qd + G (eq. 41)."""
    st, m00, m01, m02, m11, m12, m22, cqd, grav = _dyn_core(p, q[0], q[1], q[2], qd[0], qd[1], qd[2])
    out_tau[0] = m00 * qdd[0] + m01 * qdd[1] + m02 * qdd[2] + cqd[0] + grav[0]
    out_tau[1] = m01 * qdd[0] + m11 * qdd[1] + m12 * qdd[2] + cqd[1] + grav[1]
    out_tau[2] = m02 * qdd[0] + m12 * qdd[1] + m22 * qdd[2] + cqd[2] + grav[2]
    return st


@njit(cache=True)
def ik_derivatives_kernel(p, X, XD, XDD, Q, QD, QDD):
    """Exact joint references of a Cartesian path (N x 3 arrays).

    q = IK(x); qd_i = (s_i . xd) / b_i (= J^-1 xd); qdd_i = (s_i . xdd - c_i) / b_i
    (= J^-1 (xdd - Jdot qd)). Returns (row, status): row -1 when all rows are fine.
    """
    L = p[P_L]
    l_f = p[P_LF]
    for k in range(X.shape[0]):
        x0 = X[k, 0]
        x1 = X[k, 1]
        x2 = X[k, 2]
        for i in range(3):
            ok, qi = _ik_arm(p, i, x0, x1, x2)
            if not ok:
                return k, i + 1
            s0, s1, s2, e0, e1, e2, b = _chain_vectors(p, i, qi, x0, x1, x2)
            if not abs(b) > _SER_EPS * L * l_f:
                return k, ST_SERIAL
            qdi = _dot(s0, s1, s2, XD[k, 0], XD[k, 1], XD[k, 2]) / b
            ci = _jd_term(L, i, qi, qdi, s0, s1, s2, e0, e1, e2, XD[k, 0], XD[k, 1], XD[k, 2])
            Q[k, i] = qi
            QD[k, i] = qdi
            QDD[k, i] = (_dot(s0, s1, s2, XDD[k, 0], XDD[k, 1], XDD[k, 2]) - ci) / b
    return -1, ST_OK


@njit(cache=True)
def margins_kernel(p, q, out):
    """Distances to singularity: out[0..2] = |b_i| / (L l) = |sin| of the angle between the
    forearm and the elbow's path (0: serial singularity, forearm aligned with rear arm);
    out[3] = |det(s_0, s_1, s_2)| / l^3 (0: forearms coplanar, parallel singularity)."""
    st, x0, x1, x2 = _fk_core(p, q[0], q[1], q[2])
    if st != ST_OK:
        return st
    L = p[P_L]
    l_f = p[P_LF]
    a00, a01, a02, _e0, _e1, _e2, b0 = _chain_vectors(p, 0, q[0], x0, x1, x2)
    a10, a11, a12, _e0, _e1, _e2, b1 = _chain_vectors(p, 1, q[1], x0, x1, x2)
    a20, a21, a22, _e0, _e1, _e2, b2 = _chain_vectors(p, 2, q[2], x0, x1, x2)
    k0, k1, k2 = _cross(a10, a11, a12, a20, a21, a22)
    out[0] = abs(b0) / (L * l_f)
    out[1] = abs(b1) / (L * l_f)
    out[2] = abs(b2) / (L * l_f)
    out[3] = abs(_dot(a00, a01, a02, k0, k1, k2)) / (l_f * l_f * l_f)
    return ST_OK


@njit(cache=True)
def rows_margins_torque_kernel(p, Q, QD, QDD, out_margins, out_tau):
    """margins_kernel and inverse_dynamics_kernel over the rows of a reference (N x 3 arrays)
    into out_margins (N, 4) and out_tau (N, 3): the checks of a whole path before it runs
    (hil.robot.paths.checks) without a Python call per row. Returns (row, status) of the first
    row the model cannot take, (-1, ST_OK) when all rows are fine."""
    for k in range(Q.shape[0]):
        st = margins_kernel(p, Q[k], out_margins[k])
        if st != ST_OK:
            return k, st
        st = inverse_dynamics_kernel(p, Q[k], QD[k], QDD[k], out_tau[k])
        if st != ST_OK:
            return k, st
    return -1, ST_OK


# Columns of the per-joint friction table given to integrate_kernel (shape (3, N_FRICTION)).
F_VISCOUS = 0  # b [N m s/rad]
F_COULOMB = 1  # c [N m]
F_SMOOTH = 2  # v_c of tanh(qd / v_c) [rad/s], > 0
F_STRIBECK = 3  # extra breakaway torque s at rest [N m] (0: no Stribeck effect)
F_STRIBECK_V = 4  # Stribeck velocity v_s [rad/s], > 0
N_FRICTION = 5


@njit(cache=True)
def _friction(fr, i, v):
    """Joint friction torque of joint i at speed v (it opposes the motion):

        tau_f = b v + (c + s exp(-(v / v_s)^2)) tanh(v / v_c)

    Coulomb plus viscous, with the Stribeck bump s over the Coulomb level at low speed. The
    tanh is a regularised sign: the right-hand side stays smooth, which RK4 needs."""
    tf = fr[i, F_VISCOUS] * v
    c = fr[i, F_COULOMB]
    s = fr[i, F_STRIBECK]
    if s > 0.0:
        r = v / fr[i, F_STRIBECK_V]
        c = c + s * math.exp(-r * r)
    if c > 0.0:
        tf = tf + c * math.tanh(v / fr[i, F_SMOOTH])
    return tf


@njit(cache=True)
def _stage(p, fr, q0, q1, q2, v0, v1, v2, t0, t1, t2):
    """qdd at one RK4 stage with friction, and the input and friction powers there."""
    f0 = _friction(fr, 0, v0)
    f1 = _friction(fr, 1, v1)
    f2 = _friction(fr, 2, v2)
    st, a0, a1, a2 = _fd_core(p, q0, q1, q2, v0, v1, v2, t0 - f0, t1 - f1, t2 - f2)
    p_in = t0 * v0 + t1 * v1 + t2 * v2
    p_fr = -(f0 * v0 + f1 * v1 + f2 * v2)
    return st, a0, a1, a2, p_in, p_fr


# The integrator lives here, not in hil.robot.plant, on purpose: numba's on-disk cache is keyed on
# the defining file only, so a kernel in another module that inlines these helpers would
# keep running stale model code after an edit of this file.
@njit(cache=True)
def integrate_kernel(p, q, qd, tau, fr, lag_s, tau_act, h, n, q_min, q_max, min_parallel, max_speed, work):
    """n classical RK4 steps of size h with the command tau held constant (zero-order hold,
    as a drive latches it over a period), joint friction (`fr`, (3, N_FRICTION): see
    `_friction`) and an optional current loop. Updates q, qd, tau_act in place.

    Current loop: lag_s = 0 applies tau at once (tau_act := tau). lag_s = T > 0 is a
    first-order torque lag, tau_act' = (tau - tau_act) / T; under the hold it has the exact
    solution tau_act(t) = tau + (tau_act(0) - tau) exp(-t / T), which the stages sample, so
    the lag adds no stiffness to the integration.

    work[0] += the input work int tau_act . qd dt, work[1] += the friction work
    int -tau_f . qd dt (<= 0), both by the RK4 weights (with tau held and no lag the input work
    is tau . (q_end - q_start) exactly).

    After every step the state is checked, so that a robot driven out of its range fails
    cleanly instead of integrating through a singularity into garbage: every q_i within
    [q_min, q_max], the parallel margin |det(s_0, s_1, s_2)| / l^3 at least `min_parallel`,
    every |qd_i| at most `max_speed`. Returns 0, or a status (ST_*); on a failed check q, qd
    hold the offending state, on a failed evaluation the last good one.
    """
    if not (math.isfinite(tau[0]) and math.isfinite(tau[1]) and math.isfinite(tau[2])):
        return ST_NONFINITE
    t0 = tau[0]
    t1 = tau[1]
    t2 = tau[2]
    lag = lag_s > 0.0
    if lag:
        d0 = tau_act[0] - t0
        d1 = tau_act[1] - t1
        d2 = tau_act[2] - t2
        eh = math.exp(-0.5 * h / lag_s)
    else:
        d0 = d1 = d2 = 0.0
        eh = 0.0
    q0 = q[0]
    q1 = q[1]
    q2 = q[2]
    v0 = qd[0]
    v1 = qd[1]
    v2 = qd[2]
    hh = 0.5 * h
    w_in = 0.0
    w_fr = 0.0
    for _ in range(n):
        # stage torques: start, middle (twice), end of the step
        if lag:
            ta0, ta1, ta2 = t0 + d0, t1 + d1, t2 + d2
            d0 *= eh
            d1 *= eh
            d2 *= eh
            tm0, tm1, tm2 = t0 + d0, t1 + d1, t2 + d2
            d0 *= eh
            d1 *= eh
            d2 *= eh
            te0, te1, te2 = t0 + d0, t1 + d1, t2 + d2
        else:
            ta0, ta1, ta2 = t0, t1, t2
            tm0, tm1, tm2 = t0, t1, t2
            te0, te1, te2 = t0, t1, t2
        st, a10, a11, a12, pi1, pf1 = _stage(p, fr, q0, q1, q2, v0, v1, v2, ta0, ta1, ta2)
        if st != ST_OK:
            return st
        w10, w11, w12 = v0 + hh * a10, v1 + hh * a11, v2 + hh * a12
        st, a20, a21, a22, pi2, pf2 = _stage(
            p, fr, q0 + hh * v0, q1 + hh * v1, q2 + hh * v2, w10, w11, w12, tm0, tm1, tm2
        )
        if st != ST_OK:
            return st
        w20, w21, w22 = v0 + hh * a20, v1 + hh * a21, v2 + hh * a22
        st, a30, a31, a32, pi3, pf3 = _stage(
            p, fr, q0 + hh * w10, q1 + hh * w11, q2 + hh * w12, w20, w21, w22, tm0, tm1, tm2
        )
        if st != ST_OK:
            return st
        w30, w31, w32 = v0 + h * a30, v1 + h * a31, v2 + h * a32
        st, a40, a41, a42, pi4, pf4 = _stage(
            p, fr, q0 + h * w20, q1 + h * w21, q2 + h * w22, w30, w31, w32, te0, te1, te2
        )
        if st != ST_OK:
            return st
        s6 = h / 6.0
        q0 += s6 * (v0 + 2.0 * w10 + 2.0 * w20 + w30)
        q1 += s6 * (v1 + 2.0 * w11 + 2.0 * w21 + w31)
        q2 += s6 * (v2 + 2.0 * w12 + 2.0 * w22 + w32)
        v0 += s6 * (a10 + 2.0 * a20 + 2.0 * a30 + a40)
        v1 += s6 * (a11 + 2.0 * a21 + 2.0 * a31 + a41)
        v2 += s6 * (a12 + 2.0 * a22 + 2.0 * a32 + a42)
        w_in += s6 * (pi1 + 2.0 * pi2 + 2.0 * pi3 + pi4)
        w_fr += s6 * (pf1 + 2.0 * pf2 + 2.0 * pf3 + pf4)
        st = _check_state(p, q0, q1, q2, v0, v1, v2, q_min, q_max, min_parallel, max_speed)
        if st != ST_OK:
            _store(q, qd, q0, q1, q2, v0, v1, v2)
            _store_torque(tau_act, t0 + d0, t1 + d1, t2 + d2)
            work[0] += w_in
            work[1] += w_fr
            return st
    _store(q, qd, q0, q1, q2, v0, v1, v2)
    _store_torque(tau_act, t0 + d0, t1 + d1, t2 + d2)
    work[0] += w_in
    work[1] += w_fr
    return ST_OK


@njit(cache=True)
def _store_torque(tau_act, a0, a1, a2):
    tau_act[0] = a0
    tau_act[1] = a1
    tau_act[2] = a2


@njit(cache=True)
def _store(q, qd, q0, q1, q2, v0, v1, v2):
    q[0] = q0
    q[1] = q1
    q[2] = q2
    qd[0] = v0
    qd[1] = v1
    qd[2] = v2


@njit(cache=True)
def _check_state(p, q0, q1, q2, v0, v1, v2, q_min, q_max, min_parallel, max_speed):
    if not (
        math.isfinite(q0)
        and math.isfinite(q1)
        and math.isfinite(q2)
        and math.isfinite(v0)
        and math.isfinite(v1)
        and math.isfinite(v2)
    ):
        return ST_NONFINITE
    if not (q_min <= q0 <= q_max and q_min <= q1 <= q_max and q_min <= q2 <= q_max):
        return ST_JOINT_RANGE
    if abs(v0) > max_speed or abs(v1) > max_speed or abs(v2) > max_speed:
        return ST_RUNAWAY
    if min_parallel > 0.0:
        st, x0, x1, x2 = _fk_core(p, q0, q1, q2)
        if st != ST_OK:
            return st
        # s_i = x - c_i; the parallel margin is |s_0 . (s_1 x s_2)| / l^3 (see margins_kernel)
        c0 = _center(p, 0, q0)
        c1 = _center(p, 1, q1)
        c2 = _center(p, 2, q2)
        k0, k1, k2 = _cross(x0 - c1[0], x1 - c1[1], x2 - c1[2], x0 - c2[0], x1 - c2[1], x2 - c2[2])
        l_f = p[P_LF]
        det = _dot(x0 - c0[0], x1 - c0[1], x2 - c0[2], k0, k1, k2)
        if abs(det) < min_parallel * l_f * l_f * l_f:
            return ST_PARALLEL
    return ST_OK


# ---------------------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------------------


def _vec3(name: str, v: object) -> np.ndarray:
    try:
        a = np.ascontiguousarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{name} must be a 3-vector of numbers: {exc}") from None
    if a.shape != (3,):
        raise ModelError(f"{name} must have shape (3,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"{name} must be finite, got {a.tolist()}")
    return a


def _out(out: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if out is None:
        return np.empty(shape, dtype=np.float64)
    if out.shape != shape or out.dtype != np.float64 or not out.flags.c_contiguous:
        raise ModelError(f"out must be a C-contiguous float64 array of shape {shape}")
    return out


def _raise_for(status: int, q: np.ndarray) -> None:
    if status == ST_FK_FAIL:
        raise AssemblyError(
            f"joint angles q = {np.round(q, 6).tolist()} rad cannot be assembled: the forearms "
            "cannot meet at a plate (no three-sphere intersection)"
        )
    if status == ST_PARALLEL:
        raise SingularityError(
            f"parallel singularity at q = {np.round(q, 6).tolist()} rad: the forearms are "
            "coplanar, the Jacobian does not exist"
        )
    if status != ST_OK:
        raise ModelError(f"model kernel failed with status {status} at q = {q.tolist()}")


def ik(params: DeltaParams, x: object, out: np.ndarray | None = None) -> np.ndarray:
    """Inverse kinematics, elbow-out branch: plate centre x [m] -> q [rad]."""
    xv = _vec3("x", x)
    q = _out(out, (3,))
    st = ik_kernel(params._packed, xv, q)
    if st != ST_OK:
        raise UnreachableError(
            f"point x = ({xv[0]:.6g}, {xv[1]:.6g}, {xv[2]:.6g}) m is unreachable: chain "
            f"{st - 1} (azimuth {round(math.degrees(ARM_AZIMUTHS_RAD[st - 1]))} deg) cannot "
            "close its forearm"
        )
    return q


def fk(params: DeltaParams, q: object, out: np.ndarray | None = None) -> np.ndarray:
    """Forward kinematics (three-sphere intersection, lower solution): q [rad] -> x [m]."""
    qv = _vec3("q", q)
    x = _out(out, (3,))
    _raise_for(fk_kernel(params._packed, qv, x), qv)
    return x


def jacobian(params: DeltaParams, q: object, out: np.ndarray | None = None) -> np.ndarray:
    """J(q) with xd = J qd (3x3, m/rad)."""
    qv = _vec3("q", q)
    J = _out(out, (3, 3))
    _raise_for(jacobian_kernel(params._packed, qv, J), qv)
    return J


def jdot_qd(params: DeltaParams, q: object, qd: object, out: np.ndarray | None = None) -> np.ndarray:
    """The vector Jdot(q, qd) qd, so that xdd = J qdd + Jdot qd."""
    qv = _vec3("q", q)
    qdv = _vec3("qd", qd)
    o = _out(out, (3,))
    _raise_for(jdot_qd_kernel(params._packed, qv, qdv, o), qv)
    return o


def _packed(params: DeltaParams, forearm: str) -> np.ndarray:
    """The cached packed vector of `params` for a forearm model (not a copy: read only)."""
    if forearm == "lumped":
        return params._packed
    if forearm == "rod":
        return params._packed_rod
    raise ModelError(f"forearm = {forearm!r}; choose one of {FOREARM_MODELS}")


def dynamics_terms(
    params: DeltaParams, q: object, qd: object, forearm: str = "lumped"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M(q), C(q, qd) qd, G(q)) of eq. 41 (`forearm`: "lumped" or "rod")."""
    p = _packed(params, forearm)
    qv = _vec3("q", q)
    qdv = _vec3("qd", qd)
    M = np.empty((3, 3))
    cqd = np.empty(3)
    G = np.empty(3)
    _raise_for(dynamics_terms_kernel(p, qv, qdv, M, cqd, G), qv)
    return M, cqd, G


def mass_matrix(params: DeltaParams, q: object, forearm: str = "lumped") -> np.ndarray:
    """M(q) = I_b 1 + m_n J^T J (+ the rod coupling) (kg m2)."""
    return dynamics_terms(params, q, np.zeros(3), forearm)[0]


def coriolis_qd(params: DeltaParams, q: object, qd: object, forearm: str = "lumped") -> np.ndarray:
    """The vector C(q, qd) qd = m_n J^T Jdot qd (+ the rod coupling) (N m)."""
    return dynamics_terms(params, q, qd, forearm)[1]


def gravity(params: DeltaParams, q: object, forearm: str = "lumped") -> np.ndarray:
    """G(q) (N m): the torque that holds the robot still against gravity."""
    return dynamics_terms(params, q, np.zeros(3), forearm)[2]


def forward_dynamics(
    params: DeltaParams,
    q: object,
    qd: object,
    tau: object,
    out: np.ndarray | None = None,
    forearm: str = "lumped",
) -> np.ndarray:
    """qdd = M^-1 (tau - C qd - G) (eq. 41)."""
    p = _packed(params, forearm)
    qv = _vec3("q", q)
    qdv = _vec3("qd", qd)
    tv = _vec3("tau", tau)
    o = _out(out, (3,))
    _raise_for(forward_dynamics_kernel(p, qv, qdv, tv, o), qv)
    return o


def inverse_dynamics(
    params: DeltaParams,
    q: object,
    qd: object,
    qdd: object,
    out: np.ndarray | None = None,
    forearm: str = "lumped",
) -> np.ndarray:
    """tau = M qdd + C qd + G (eq. 41)."""
    p = _packed(params, forearm)
    qv = _vec3("q", q)
    qdv = _vec3("qd", qd)
    qddv = _vec3("qdd", qdd)
    o = _out(out, (3,))
    _raise_for(inverse_dynamics_kernel(p, qv, qdv, qddv, o), qv)
    return o


def energy(params: DeltaParams, q: object, qd: object, forearm: str = "lumped") -> tuple[float, float]:
    """(kinetic, potential) energy in J; potential is zero at q = 0 and z = 0."""
    p = _packed(params, forearm)
    qv = _vec3("q", q)
    qdv = _vec3("qd", qd)
    M, _, _ = dynamics_terms(params, qv, qdv, forearm)
    x = fk(params, qv)
    kinetic = 0.5 * float(qdv @ M @ qdv)
    potential = float(-p[P_GARM] * np.sin(qv).sum() + p[P_MNG] * p[P_G] * x[2])
    return kinetic, potential


def joint_references(
    params: DeltaParams, x: np.ndarray, xd: np.ndarray, xdd: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact q, qd, qdd (N x 3) of a Cartesian path through IK and the Jacobian."""
    X = np.ascontiguousarray(x, dtype=np.float64)
    XD = np.ascontiguousarray(xd, dtype=np.float64)
    XDD = np.ascontiguousarray(xdd, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or XD.shape != X.shape or XDD.shape != X.shape:
        raise ModelError("x, xd, xdd must be arrays of the same shape (N, 3)")
    if not (np.isfinite(X).all() and np.isfinite(XD).all() and np.isfinite(XDD).all()):
        raise ModelError("x, xd, xdd must be finite")
    Q = np.empty_like(X)
    QD = np.empty_like(X)
    QDD = np.empty_like(X)
    row, st = ik_derivatives_kernel(params._packed, X, XD, XDD, Q, QD, QDD)
    if row >= 0:
        pt = X[row]
        where = f"row {row}, x = ({pt[0]:.6g}, {pt[1]:.6g}, {pt[2]:.6g}) m"
        if st == ST_SERIAL:
            raise SingularityError(f"serial singularity at {where}: a forearm is aligned with its rear arm")
        raise UnreachableError(f"point unreachable at {where}: chain {st - 1} cannot close")
    return Q, QD, QDD


def singularity_margins(params: DeltaParams, q: object) -> np.ndarray:
    """[serial_0, serial_1, serial_2, parallel], each in [0, 1], 0 at a singularity.

    serial_i = |s_i . E_i'| / (L l) (sine of the angle between forearm and rear arm),
    parallel = |det(s_0, s_1, s_2)| / l^3.
    """
    qv = _vec3("q", q)
    out = np.empty(4)
    _raise_for(margins_kernel(params._packed, qv, out), qv)
    return out


def workspace_check(params: DeltaParams, x: object, min_margin: float = 0.05) -> np.ndarray:
    """IK of x, refusing points above the base plane or closer to a singularity than
    `min_margin` (see `singularity_margins`). Returns q."""
    xv = _vec3("x", x)
    if not xv[2] < 0.0:
        raise UnreachableError(
            f"point x = ({xv[0]:.6g}, {xv[1]:.6g}, {xv[2]:.6g}) m is not below the base plane z = 0"
        )
    q = ik(params, xv)
    m = singularity_margins(params, q)
    if m.min() < min_margin:
        kinds = []
        if m[:3].min() < min_margin:
            kinds.append("serial (a forearm aligned with its rear arm)")
        if m[3] < min_margin:
            kinds.append("parallel (forearms coplanar)")
        kind = " and a ".join(kinds)
        raise UnreachableError(
            f"point x = ({xv[0]:.6g}, {xv[1]:.6g}, {xv[2]:.6g}) m is within the margin "
            f"{min_margin} of a {kind} singularity (margins {np.round(m, 4).tolist()})"
        )
    return q


def base_joint_positions(params: DeltaParams) -> np.ndarray:
    """(3, 3): row i is the motor (shoulder) joint B_i = R u_i."""
    out = np.zeros((3, 3))
    out[:, 0] = params.base_radius_m * np.asarray(_COS)
    out[:, 1] = params.base_radius_m * np.asarray(_SIN)
    return out


def elbow_positions(params: DeltaParams, q: object) -> np.ndarray:
    """(3, 3): row i is the elbow E_i = B_i + L (cos q_i u_i - sin q_i e_z)."""
    qv = _vec3("q", q)
    radial = params.base_radius_m + params.rear_arm_length_m * np.cos(qv)
    out = np.empty((3, 3))
    out[:, 0] = radial * np.asarray(_COS)
    out[:, 1] = radial * np.asarray(_SIN)
    out[:, 2] = -params.rear_arm_length_m * np.sin(qv)
    return out


def plate_joint_positions(params: DeltaParams, x: object) -> np.ndarray:
    """(3, 3): row i is the plate joint P_i = x + r u_i."""
    xv = _vec3("x", x)
    out = np.empty((3, 3))
    out[:, 0] = xv[0] + params.plate_radius_m * np.asarray(_COS)
    out[:, 1] = xv[1] + params.plate_radius_m * np.asarray(_SIN)
    out[:, 2] = xv[2]
    return out


def warmup() -> None:
    """Compile (or load from the numba cache) every kernel, so no control cycle pays for it."""
    p = DeltaParams()._packed
    x = np.array([0.0, 0.0, -0.4])
    q = np.empty(3)
    qd = np.full(3, 0.1)
    v = np.empty(3)
    w = np.empty(3)
    J = np.empty((3, 3))
    ik_kernel(p, x, q)
    fk_kernel(p, q, v)
    fk_rows_kernel(p, q.reshape(1, 3).copy(), np.empty((1, 3)))
    kinematics_kernel(p, q, qd, v, w, J, np.empty(3))
    jacobian_kernel(p, q, J)
    jdot_qd_kernel(p, q, qd, v)
    dynamics_terms_kernel(p, q, qd, J, v, w)
    forward_dynamics_kernel(p, q, qd, qd, v)
    inverse_dynamics_kernel(p, q, qd, qd, v)
    margins_kernel(p, q, np.empty(4))
    fr = np.zeros((3, N_FRICTION))
    fr[:, F_SMOOTH] = 0.01
    fr[:, F_STRIBECK_V] = 0.1
    work = np.zeros(2)
    integrate_kernel(
        p, q.copy(), qd.copy(), np.zeros(3), fr, 0.0, np.zeros(3), 1e-4, 1, -9.0, 9.0, 0.0, 1e3, work
    )
    fr[:, :2] = 0.1
    integrate_kernel(
        p, q.copy(), qd.copy(), np.zeros(3), fr, 1e-3, np.zeros(3), 1e-4, 1, -9.0, 9.0, 1e-3, 1e3, work
    )
    X = x.reshape(1, 3).copy()
    ik_derivatives_kernel(p, X, X * 0.0, X * 0.0, X.copy(), X.copy(), X.copy())
    Q = q.reshape(1, 3).copy()
    rows_margins_torque_kernel(p, Q, Q * 0.0, Q * 0.0, np.empty((1, 4)), np.empty((1, 3)))
