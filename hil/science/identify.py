"""Identification of the Delta plant from run records (issue 18).

The model is eq. 41 of the paper as `hil.robot.model` builds it (masses lumped at the elbows
and on the plate, or uniform-rod forearms), plus the joint friction and the current loop of
`hil.robot.plant`:

    tau_act = M(q) qdd + C(q, qd) qd + G(q) + tau_f(qd) + tau_0                     (eq. 41 +)

eq. 41 is linear in five base parameters of the model's packed vector (`model._pack`):

    I_b   qdd_i                                  (arm inertia about the motor axis)
    m_n   J_i . xdd                              (plate-side inertial mass), xdd = J qdd + Jdot qd
    m_x   E_i' . xdd + J_i . sum_k a_E,k         (rod forearms: elbow-plate coupling, m_f / 6)
    GARM  -cos q_i                               (arm gravity moment, (m_b L / 2 + m_eg L) g)
    m_ng  g J_zi                                 (plate-side gravitational mass)

with J_i the i-th column of the Jacobian (xd = J qd), E_i' = dE_i/dq_i and a_E,k = E_k' qdd_k +
E_k'' qd_k^2 the acceleration of elbow k. Written in the physical parameters (all linear):

- rod forearms: I_b = I_m + (m_b + m_f) L^2/3, m_n = m_load + m_f, m_x = m_f/6,
  GARM = (m_b + m_f) L g / 2, m_ng = m_load + 3 m_f / 2: actuator inertia I_m, rear-arm mass
  m_b, forearm mass m_f and plate load m_load = plate + payload are all identifiable;
- lumped forearms (share s): I_b = I_m + m_b L^2/3 + s m_f L^2, m_n = m_ng = m_load +
  3 (1 - s) m_f, GARM = (m_b / 2 + s m_f) L g: only three base parameters, so m_f and s are not
  identifiable (structurally) and are held at the configured values; I_m, m_b, m_load are.

The payload is m_load minus the configured plate mass. Friction per joint (the plant's
model): b qd + (c + s exp(-(qd / v_s)^2)) tanh(qd / v_c), linear in b, c, s for the plant's
v_c and v_s; a constant torque offset per joint.

Timing (CiA 402 cyclic synchronous torque, as `hil.science.sim` and the emulator run it): the
torque recorded in cycle k (`tau_applied_nm`, as sent) is latched at SYNC k+1 and held over
[t_k+1, t_k+2); a current loop of time constant T filters it (tau_act' = (u - tau_act) / T).
The mean acting torque over each period is computed exactly for a given T, and the torque at
t_k is the mean over [t_k-1, t_k+1) (second order in dt).

Estimation (Gautier's IDIM with parallel filtering; Khalil & Dombre ch. 12): q and qd are
low-passed zero-phase (Butterworth, forward-backward), qdd is the central difference of the
filtered qd; the regressor and the torque are then filtered by the same zero-phase low pass
(parallel filtering: the equation is linear in the parameters, so it holds for the filtered
signals) and decimated; the torque is filtered as often as the motion and the regressor were.
A joint's equations are dropped where it moves slower than `min_speed_radps` (at rest, friction
is stiction, not a function of the speed). Weighted least squares (one weight per joint from its residual
variance of an ordinary first pass), bounded (`scipy.optimize.lsq_linear`) for physical
consistency. The lag T enters nonlinearly: variable projection, a bounded scalar search
(`scipy.optimize.minimize_scalar`) of the weighted residual over T with the linear
parameters solved at each T; the covariance of all parameters together comes from the
Jacobian of the weighted residual in (theta, T) at the optimum. Parameters that the data
cannot separate (a singular value of the column-scaled regressor below `rank_tol` times the
largest) are named, held at their configured value and reported without a value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize, signal, stats

from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_TRACK
from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.plant import PlantOptions

__all__ = [
    "FIELDS_NEEDED",
    "Identification",
    "IdentifyError",
    "IdentifyOptions",
    "Run",
    "base_parameters",
    "base_regressor",
    "friction_columns",
    "identify",
    "parameter_columns",
]

FIELDS_NEEDED = ("run_state", "q", "qd", "tau_applied_nm")
CONTROLLED_STATES = (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD)

BASE_NAMES = ("I_b", "m_n", "m_x", "GARM", "m_ng")
_COS = np.array([math.cos(a) for a in model.ARM_AZIMUTHS_RAD])
_SIN = np.array([math.sin(a) for a in model.ARM_AZIMUTHS_RAD])


class IdentifyError(ValueError):
    """Input that cannot be identified from (bad records, too few samples, no excitation)."""


@dataclass(frozen=True)
class Run:
    """One record to identify from: the rows (CYCLE_DTYPE or any structured array with
    FIELDS_NEEDED), the period and a name for the report."""

    records: np.ndarray
    dt_s: float = 1e-3
    name: str = "run"


@dataclass(frozen=True)
class IdentifyOptions:
    forearm: str = field(default="auto", metadata={"help": "auto | lumped | rod"})
    stribeck: str = field(default="auto", metadata={"help": "auto | on | off"})
    cutoff_hz: float = field(
        default=60.0, metadata={"help": "zero-phase low pass of q, qd and parallel filter"}
    )
    decimate: int = field(default=0, metadata={"help": "keep every n-th filtered sample; 0: fs / (4 fc)"})
    edge_s: float = field(default=0.25, metadata={"help": "dropped at each end of a segment (filter edges)"})
    lag_bounds_s: tuple[float, float] = (0.0, 5e-3)
    identify_lag: bool = True
    delay_cycles: int = field(default=1, metadata={"help": "periods from the record's torque to the drives"})
    coulomb_smoothing_radps: float | None = None  # None: the plant's (PlantOptions default)
    stribeck_velocity_radps: float | None = None
    min_speed_radps: float = field(
        default=0.2,
        metadata={
            "help": "drop a joint's equation where its speed is lower (at rest, friction is "
            "stiction, not tau_f(qd))"
        },
    )
    rank_tol: float = 1e-6
    hac_lags: int = field(
        default=10, metadata={"help": "Newey-West lags (decimated samples) of the covariance"}
    )
    min_samples: int = 200


# ----------------------------------------------------------------------------- regressor


def _kinematics(p: np.ndarray, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """J (N, 3, 3) and Jdot qd (N, 3) from the model's own kernel, row by row."""
    n = q.shape[0]
    J = np.empty((n, 3, 3))
    jd = np.empty((n, 3))
    x = np.empty(3)
    xd = np.empty(3)
    qc = np.ascontiguousarray(q, dtype=np.float64)
    qdc = np.ascontiguousarray(qd, dtype=np.float64)
    kern = model.kinematics_kernel
    for k in range(n):
        st = kern(p, qc[k], qdc[k], x, xd, J[k], jd[k])
        if st != model.ST_OK:
            raise IdentifyError(
                f"sample {k}: q = {np.round(qc[k], 6).tolist()} rad is outside what the model "
                f"represents (kinematics status {st})"
            )
    return J, jd


def base_regressor(params: DeltaParams, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """(N, 3, 5): tau_i = sum_c Y[:, i, c] * (I_b, m_n, m_x, GARM, m_ng)[c] (eq. 41, module doc).

    Only the kinematics of `params` are used (lengths, radii, g)."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    qd = np.atleast_2d(np.asarray(qd, dtype=np.float64))
    qdd = np.atleast_2d(np.asarray(qdd, dtype=np.float64))
    p = params.as_array("lumped")
    L = params.rear_arm_length_m
    g = params.gravity_mps2
    J, jd = _kinematics(p, q, qd)
    xdd = np.einsum("nrc,nc->nr", J, qdd) + jd
    s, c = np.sin(q), np.cos(q)
    # E_i' = L (-sin q u_i - cos q e_z), E_i'' = L (-cos q u_i + sin q e_z): (N, 3 chains, 3 xyz)
    Ep = np.stack([-L * s * _COS, -L * s * _SIN, -L * c], axis=2)
    Epp = np.stack([-L * c * _COS, -L * c * _SIN, L * s], axis=2)
    a_e = (Ep * qdd[:, :, None] + Epp * (qd * qd)[:, :, None]).sum(axis=1)  # sum of elbow accels
    Y = np.empty((q.shape[0], 3, 5))
    Y[:, :, 0] = qdd
    Y[:, :, 1] = np.einsum("nri,nr->ni", J, xdd)
    Y[:, :, 2] = np.einsum("nir,nr->ni", Ep, xdd) + np.einsum("nri,nr->ni", J, a_e)
    Y[:, :, 3] = -c
    Y[:, :, 4] = g * J[:, 2, :]
    return Y


def base_parameters(params: DeltaParams, forearm: str) -> np.ndarray:
    """(I_b, m_n, m_x, GARM, m_ng) of `params` as the model packs them."""
    p = params.as_array(forearm)
    return np.array([p[model.P_IB], p[model.P_MN], p[model.P_MX], p[model.P_GARM], p[model.P_MNG]])


def parameter_columns(params: DeltaParams, forearm: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The physical inertial parameters identifiable under `forearm`, as a linear map from them
    to the base parameters: base = A @ phys + b0 (b0: the contribution held at the configured
    values). Returns (names, A (5, n), b0 (5,))."""
    L = params.rear_arm_length_m
    g = params.gravity_mps2
    if forearm == "rod":
        names = ["actuator_inertia_kgm2", "rear_arm_mass_kg", "forearm_mass_kg", "plate_load_kg"]
        A = np.zeros((5, 4))
        A[0] = [1.0, L * L / 3.0, L * L / 3.0, 0.0]
        A[1] = [0.0, 0.0, 1.0, 1.0]
        A[2] = [0.0, 0.0, 1.0 / 6.0, 0.0]
        A[3] = [0.0, L * g / 2.0, L * g / 2.0, 0.0]
        A[4] = [0.0, 0.0, 1.5, 1.0]
        return names, A, np.zeros(5)
    if forearm == "lumped":
        sh = params.forearm_elbow_share
        m_f = params.forearm_mass_kg
        names = ["actuator_inertia_kgm2", "rear_arm_mass_kg", "plate_load_kg"]
        A = np.zeros((5, 3))
        A[0] = [1.0, L * L / 3.0, 0.0]
        A[1] = [0.0, 0.0, 1.0]
        A[3] = [0.0, L * g / 2.0, 0.0]
        A[4] = [0.0, 0.0, 1.0]
        b0 = np.array(
            [sh * m_f * L * L, 3.0 * (1.0 - sh) * m_f, 0.0, sh * m_f * L * g, 3.0 * (1.0 - sh) * m_f]
        )
        return names, A, b0
    raise IdentifyError(f"forearm = {forearm!r}: lumped or rod")


def friction_columns(qd: np.ndarray, v_c: float, v_s: float, stribeck: bool) -> np.ndarray:
    """(N, 3, k): per joint viscous qd, Coulomb tanh(qd / v_c), [Stribeck exp(-(qd/v_s)^2)
    tanh(qd / v_c)], offset 1 (the same joint's row only; the other joints' columns are 0
    in the full regressor)."""
    th = np.tanh(qd / v_c)
    cols = [qd, th]
    if stribeck:
        cols.append(np.exp(-((qd / v_s) ** 2)) * th)
    cols.append(np.ones_like(qd))
    return np.stack(cols, axis=2)


# ----------------------------------------------------------------------------- data


@dataclass
class _Segment:
    q: np.ndarray
    qd: np.ndarray
    u: np.ndarray  # torque held over [t_k, t_k+1): the record's torque of cycle k - delay


def _segments(run: Run, delay: int, edge: int, min_len: int) -> list[_Segment]:
    rec = run.records
    names = rec.dtype.names or ()
    missing = [f for f in FIELDS_NEEDED if f not in names]
    if missing:
        raise IdentifyError(
            f"{run.name}: the record lacks the field(s) {', '.join(missing)} "
            f"(needed: {', '.join(FIELDS_NEEDED)})"
        )
    ok = np.isin(rec["run_state"], CONTROLLED_STATES)
    ok &= np.isfinite(rec["q"]).all(axis=1) & np.isfinite(rec["qd"]).all(axis=1)
    ok &= np.isfinite(rec["tau_applied_nm"]).all(axis=1)
    if "fresh_mask" in names:  # a stale sample (the drive's TPDO missing) is not the robot's
        ok &= rec["fresh_mask"] == 0b111
    if "period_s" in names:  # a late cycle (realtime) held the torque longer: cut there
        ok &= np.abs(rec["period_s"] - run.dt_s) <= 0.1 * run.dt_s
    # row k needs the torque of row k - delay from a controlled cycle too
    good = ok.copy()
    for d in range(1, delay + 1):
        good[d:] &= ok[:-d]
        good[:d] = False
    out = []
    idx = np.flatnonzero(np.diff(np.concatenate([[0], good.astype(np.int8), [0]])))
    for a, b in zip(idx[::2], idx[1::2], strict=True):
        if b - a < min_len + 2 * edge:
            continue
        sl = slice(a, b)
        u = rec["tau_applied_nm"][a - delay : b - delay]
        out.append(
            _Segment(rec["q"][sl].astype(np.float64), rec["qd"][sl].astype(np.float64), u.astype(np.float64))
        )
    return out


def _lagged(u: np.ndarray, lag_s: float, dt: float) -> np.ndarray:
    """Torque at t_k (mean over [t_k-1, t_k+1)) of the current loop driven by u held over each
    period (u: (N, 3), u[k] over [t_k, t_k+1))."""
    if lag_s > 0.0:
        e = math.exp(-dt / lag_s)
        c = (lag_s / dt) * (1.0 - e)
        # a_k = e a_k-1 + (1 - e) u_k-1, a_0 = u_0 (the segment's start transient is trimmed)
        zi = (e * u[0])[None, :] * 1.0
        a = signal.lfilter([0.0, 1.0 - e], [1.0, -e], u, axis=0, zi=zi)[0]
        a[0] = u[0]
        mean = u + (a - u) * c
    else:
        mean = u
    out = mean.copy()
    out[1:] = 0.5 * (mean[1:] + mean[:-1])
    return out


@dataclass
class _Prepared:
    Yb: np.ndarray  # (n, 3, 5) filtered, decimated base regressor
    F: np.ndarray  # (n, 3, kf) filtered friction columns
    FFu: list[np.ndarray]  # per segment, the twice-filtered held torque at full rate
    keep: list[np.ndarray]  # per segment, the kept indices
    speed: np.ndarray  # (n, 3) filtered qd at the kept samples
    mask: np.ndarray  # (n, 3) equations used: joint speed at least min_speed_radps
    dt: float


def _prepare(runs: list[Run], params: DeltaParams, opt: IdentifyOptions, v_c: float, v_s: float) -> _Prepared:
    """Filter, build the regressor (base and friction columns, Stribeck included) and decimate."""
    dts = {round(float(r.dt_s), 12) for r in runs}
    if len(dts) != 1:
        raise IdentifyError(f"the runs have different periods {sorted(dts)}: identify them separately")
    dt = float(runs[0].dt_s)
    fs = 1.0 / dt
    if not 0.0 < opt.cutoff_hz < 0.45 * fs:
        raise IdentifyError(f"cutoff_hz = {opt.cutoff_hz} must be in (0, {0.45 * fs:g}) Hz at {fs:g} Hz")
    sos = signal.butter(4, opt.cutoff_hz, fs=fs, output="sos")

    def filt(a: np.ndarray, times: int = 1) -> np.ndarray:
        for _ in range(times):
            a = signal.sosfiltfilt(sos, a, axis=0)
        return a

    dec = opt.decimate or max(1, int(fs / (4.0 * opt.cutoff_hz)))
    edge = max(round(opt.edge_s * fs), 1)
    Yb, F, FFu, keep, speed = [], [], [], [], []
    for run in runs:
        for seg in _segments(run, opt.delay_cycles, edge, opt.min_samples):
            # q, qd (and, below, the torque) low-passed zero-phase: the equation of the
            # filtered motion; qdd the central difference of the filtered qd
            qf = filt(seg.q)
            qdf = filt(seg.qd)
            qddf = np.gradient(qdf, dt, axis=0)
            n = qf.shape[0]
            k = np.arange(edge, n - edge, dec)
            # parallel filtering: the regressor once more, as the torque; the friction
            # columns (sharp at a reversal, of the unfiltered motion) twice, as the torque
            Yb.append(filt(base_regressor(params, qf, qdf, qddf))[k])
            F.append(filt(friction_columns(qdf, v_c, v_s, True), 2)[k])
            FFu.append(filt(seg.u, 2))
            keep.append(k)
            speed.append(qdf[k])
    if not Yb:
        raise IdentifyError(
            "no segment of controlled motion long enough to identify from (need "
            f"{opt.min_samples} samples + {2 * edge} of filter edges in approach/track/hold)"
        )
    sp = np.concatenate(speed)
    return _Prepared(
        np.concatenate(Yb), np.concatenate(F), FFu, keep, sp, np.abs(sp) >= opt.min_speed_radps, dt
    )


def _torque(prep: _Prepared, lag_s: float) -> np.ndarray:
    """(n, 3): the filtered acting torque at the kept samples for a current-loop lag (the lag
    and the filters are linear and time-invariant: they commute)."""
    return np.concatenate([_lagged(u, lag_s, prep.dt)[k] for u, k in zip(prep.FFu, prep.keep, strict=True)])


# ----------------------------------------------------------------------------- estimation


@dataclass
class Identification:
    """The result: `parameters` {name: {value, ci95, unit, std}} (value None: not identifiable
    from these data), the plant it implies, fit figures."""

    parameters: dict[str, dict[str, Any]]
    forearm: str
    params: DeltaParams
    plant_options: PlantOptions
    condition_number: float
    residual_rms_nm: list[float]
    not_identifiable: list[str]
    forearm_test: dict[str, Any]
    weights: list[float]
    n_samples: int
    notes: list[str]
    lag_s: float
    measured: np.ndarray | None = None  # (n, 3) filtered torque at the kept samples
    predicted: np.ndarray | None = None


@dataclass
class _Fit:
    theta: np.ndarray
    names: list[str]
    units: list[str]
    lag: float
    rss: float
    cov: np.ndarray
    sigma: np.ndarray
    cond: float
    dropped: list[str]
    resid_rms: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    n: int
    fixed: dict[str, float]
    weights: np.ndarray
    joint_n: list[int]
    joint_ms: list[float]
    rank_dropped: list[str] = field(default_factory=list)


_UNITS = {
    "actuator_inertia_kgm2": "kg m2",
    "rear_arm_mass_kg": "kg",
    "forearm_mass_kg": "kg",
    "plate_load_kg": "kg",
    "viscous_nms": "N m s/rad",
    "coulomb_nm": "N m",
    "stribeck_nm": "N m",
    "offset_nm": "N m",
}


def _design(
    prep: _Prepared, A: np.ndarray, b0: np.ndarray, fr_cols: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Full regressor (n, 3, n_phys + 3 kf) and the torque of the held parameters (n, 3)."""
    n = prep.Yb.shape[0]
    n_phys = A.shape[1]
    kf = len(fr_cols)
    X = np.zeros((n, 3, n_phys + 3 * kf))
    X[:, :, :n_phys] = prep.Yb @ A
    for j in range(3):
        X[:, j, n_phys + j * kf : n_phys + (j + 1) * kf] = prep.F[:, j, fr_cols]
    return X, prep.Yb @ b0


def _fit(prep: _Prepared, params, forearm, opt, fr_names, fr_cols, priors) -> _Fit:
    names_phys, A, b0 = parameter_columns(params, forearm)
    X3, known3 = _design(prep, A, b0, fr_cols)
    names = list(names_phys) + [f"{fn}_{j}" for j in range(3) for fn in fr_names]
    units = [_UNITS[nm] if nm in _UNITS else _UNITS[nm[:-2]] for nm in names]
    mask = prep.mask.reshape(-1)
    joint = np.tile(np.arange(3), prep.Yb.shape[0])[mask]
    sample = np.repeat(np.arange(prep.Yb.shape[0]), 3)
    X = X3.reshape(-1, X3.shape[2])[mask]
    known = known3.reshape(-1)[mask]
    if X.shape[0] < 3 * len(names):
        raise IdentifyError(f"{X.shape[0]} equations for {len(names)} parameters: record more motion")
    p = X.shape[1]
    lb = np.array([-np.inf if nm.startswith("offset_nm") else 0.0 for nm in names])  # no negative mass
    ub = np.full(p, np.inf)
    # identifiability: singular values of the column-scaled regressor; a parameter in the
    # direction of a singular value below rank_tol of the largest is not identifiable
    norms = np.linalg.norm(X, axis=0)
    active = norms > 1e-12 * max(norms.max(), 1e-300)
    while True:
        sv, Vt = np.linalg.svd(X[:, active] / norms[active], full_matrices=False)[1:]
        if sv.size == 0 or sv[-1] >= opt.rank_tol * sv[0]:
            break
        active[np.flatnonzero(active)[int(np.argmax(np.abs(Vt[-1])))]] = False
    rank_dropped = [nm for i, nm in enumerate(names) if not active[i]]

    def estimate(active: np.ndarray) -> _Fit:
        if not active.any():
            raise IdentifyError("the records excite none of the parameters (no motion, no torque)")
        fixed = {nm: float(priors.get(nm, 0.0)) for i, nm in enumerate(names) if not active[i]}
        fixed_vec = np.array([fixed.get(nm, 0.0) for nm in names])
        cols = np.flatnonzero(active)
        Xa = X[:, cols]
        scale = norms[cols]
        sv_a = np.linalg.svd(Xa / scale, compute_uv=False)
        cond = float(sv_a[0] / sv_a[-1])
        base = known + X @ fixed_vec

        def solve(tau: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            W = w[joint]
            rhs = tau - base
            res = optimize.lsq_linear(
                (Xa / scale) * W[:, None], rhs * W, bounds=(lb[cols] * scale, ub[cols] * scale), method="bvls"
            )
            th = res.x / scale
            return th, rhs - Xa @ th

        def weights_for(r: np.ndarray) -> np.ndarray:
            s = np.array(
                [np.sqrt(np.mean(r[joint == j] ** 2)) if np.any(joint == j) else 1.0 for j in range(3)]
            )
            return 1.0 / np.maximum(s, 1e-12)

        def tau_at(lag: float) -> np.ndarray:
            return _torque(prep, lag).reshape(-1)[mask]

        # weights from an ordinary fit at the configured lag
        _, r0 = solve(tau_at(float(priors.get("current_loop_lag_s", 0.0))), np.ones(3))
        w = weights_for(r0)
        if opt.identify_lag:
            # variable projection: the weighted residual of the linear problem at each lag
            # (unconstrained inside the search, by one QR of the fixed weighted regressor)
            W = w[joint]
            Qm = np.linalg.qr(Xa * W[:, None] / scale)[0]

            def obj(lag: float) -> float:
                b = (tau_at(lag) - base) * W
                return float(b @ b - np.sum((Qm.T @ b) ** 2))

            lo, hi = opt.lag_bounds_s
            grid = np.linspace(lo, hi, 21)
            vals = [obj(g) for g in grid]
            i = int(np.argmin(vals))
            res = optimize.minimize_scalar(
                obj, bounds=(grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]), method="bounded",
                options={"xatol": 1e-8},
            )  # fmt: skip
            lag = float(res.x) if res.fun <= vals[i] else float(grid[i])
        else:
            lag = float(priors.get("current_loop_lag_s", 0.0))
        tau = tau_at(lag)
        th, r = solve(tau, w)
        w = weights_for(r)
        th, r = solve(tau, w)
        W = w[joint]
        rss = float(np.sum((r * W) ** 2))
        # covariance of (theta_active, lag) from the Jacobian of the weighted residual
        Jfull = -Xa * W[:, None]
        if opt.identify_lag:
            h = 1e-6
            lo_h = max(lag - h, 0.0)
            d = (tau_at(lag + h) - tau_at(lo_h)) / (lag + h - lo_h)
            Jfull = np.hstack([Jfull, (d * W)[:, None]])
        cov = _hac_covariance(Jfull, r * W, sample[mask], opt.hac_lags, len(r))
        theta = fixed_vec.copy()
        theta[cols] = th
        sig = np.full(len(names), np.nan)
        sig[cols] = np.sqrt(np.maximum(np.diag(cov)[: len(cols)], 0.0))
        lag_sig = float(np.sqrt(max(cov[-1, -1], 0.0))) if opt.identify_lag else float("nan")
        pred_all = (known3 + X3 @ theta).reshape(-1)
        meas_all = _torque(prep, lag).reshape(-1)
        resid = np.where(mask, meas_all - pred_all, np.nan).reshape(-1, 3)
        return _Fit(
            theta=theta,
            names=names,
            units=units,
            lag=lag,
            rss=rss,
            cov=cov,
            sigma=np.append(sig, lag_sig),
            cond=cond,
            dropped=[nm for i, nm in enumerate(names) if not active[i]],
            resid_rms=_rms_columns(resid),
            measured=meas_all.reshape(-1, 3),
            predicted=pred_all.reshape(-1, 3),
            n=int(mask.sum()),
            fixed=fixed,
            weights=w,
            joint_n=[int(np.sum(joint == j)) for j in range(3)],
            joint_ms=[float(np.mean(r[joint == j] ** 2)) if np.any(joint == j) else 1.0 for j in range(3)],
        )

    # a parameter the data cannot tell within its own size (95 % half-width above the
    # scale of such parameters) is not identified either: held, and the rest fitted again
    fit = estimate(active)
    for _ in range(len(names)):
        half = 1.96 * fit.sigma[: len(names)]
        ratio = np.array([half[i] / _scale(nm, priors) if active[i] else 0.0 for i, nm in enumerate(names)])
        ratio[~np.isfinite(ratio)] = np.inf
        worst = int(np.argmax(ratio))
        if not ratio[worst] > 0.5:  # a relative standard error above about 25 %
            break
        active[worst] = False  # the worst first: without it, others may be told apart
        fit = estimate(active)
    fit.rank_dropped = rank_dropped
    return fit


_SCALES = {"kg m2": 1e-3, "kg": 0.05, "N m s/rad": 0.05, "N m": 0.05}


def _scale(name: str, priors: dict[str, float]) -> float:
    """The size of a parameter, its configured value or a typical one for its kind (this
    robot's Table 1 scale): identified only if its 95 % half-width stays below half of it."""
    unit = _UNITS[name] if name in _UNITS else _UNITS[name[:-2]]
    return max(abs(priors.get(name, 0.0)), _SCALES[unit])


def _rms_columns(a: np.ndarray) -> np.ndarray:
    """RMS of each column over its finite entries (NaN for a column with none)."""
    out = np.full(a.shape[1], np.nan)
    for j in range(a.shape[1]):
        c = a[:, j][np.isfinite(a[:, j])]
        if c.size:
            out[j] = float(np.sqrt(np.mean(c * c)))
    return out


def _hac_covariance(J: np.ndarray, r: np.ndarray, sample: np.ndarray, lags: int, n_eq: int) -> np.ndarray:
    """Covariance of the least-squares estimate with residuals correlated in time (the
    filtered, decimated residuals are, and so are model errors): Newey-West, Bartlett weights
    over `lags` samples, the scores of one sample's three joint equations summed. With
    lags = 0 it is White's heteroskedasticity-consistent estimate."""
    nrm = np.linalg.norm(J, axis=0)
    nrm[nrm == 0] = 1.0
    Js = J / nrm
    try:
        bread = np.linalg.inv(Js.T @ Js)
    except np.linalg.LinAlgError:
        return np.full((J.shape[1],) * 2, np.nan)
    G = np.zeros((int(sample.max()) + 1, J.shape[1]))
    np.add.at(G, sample, Js * r[:, None])
    meat = G.T @ G
    for lag in range(1, lags + 1):
        g = G[lag:].T @ G[:-lag]
        meat += (1.0 - lag / (lags + 1.0)) * (g + g.T)
    dof = n_eq / max(n_eq - J.shape[1], 1)
    cov_s = dof * bread @ meat @ bread
    return cov_s / np.outer(nrm, nrm)


def _priors(params: DeltaParams, plant: PlantOptions) -> dict[str, float]:
    def j(v: Any, i: int) -> float:
        return float(v[i] if isinstance(v, tuple) else v)

    pr = {
        "actuator_inertia_kgm2": params.actuator_inertia_kgm2,
        "rear_arm_mass_kg": params.rear_arm_mass_kg,
        "forearm_mass_kg": params.forearm_mass_kg,
        "plate_load_kg": params.plate_mass_kg + params.payload_kg,
        "current_loop_lag_s": plant.current_loop_lag_s,
    }
    for i in range(3):
        pr[f"viscous_nms_{i}"] = j(plant.viscous_nms, i)
        pr[f"coulomb_nm_{i}"] = j(plant.coulomb_nm, i)
        pr[f"stribeck_nm_{i}"] = j(plant.stribeck_nm, i)
        pr[f"offset_nm_{i}"] = 0.0
    return pr


def identify(
    runs: list[Run],
    params: DeltaParams | None = None,
    plant: PlantOptions | None = None,
    options: IdentifyOptions | None = None,
) -> Identification:
    """Identify the plant from `runs`. `params` gives the kinematics (lengths, radii, g) and
    the configured masses (the priors of what the data cannot identify, the nominal plate
    mass the payload is counted from); `plant` the friction smoothing v_c, the Stribeck
    velocity v_s and the configured friction and lag."""
    params = params or DeltaParams()
    plant = plant or PlantOptions()
    opt = options or IdentifyOptions()
    if not runs:
        raise IdentifyError("no run to identify from")
    v_c = float(opt.coulomb_smoothing_radps or np.max(plant.coulomb_smoothing_radps))
    v_s = float(opt.stribeck_velocity_radps or np.max(plant.stribeck_velocity_radps))
    notes: list[str] = []
    prep = _prepare(runs, params, opt, v_c, v_s)
    stribeck = opt.stribeck == "on"
    if opt.stribeck == "auto":
        sp = np.abs(prep.speed)[prep.mask]
        slow = float(np.mean((sp > 0.2 * v_s) & (sp < 2.0 * v_s))) if sp.size else 0.0
        stribeck = slow >= 0.05
        if not stribeck:
            notes.append(
                f"Stribeck not identified: {100 * slow:.2g} % of the equations move at 0.2-2 v_s "
                f"(v_s = {v_s:g} rad/s), too few to tell it from Coulomb friction"
            )
    fr_names = ["viscous_nms", "coulomb_nm"] + (["stribeck_nm"] if stribeck else []) + ["offset_nm"]
    fr_cols = [0, 1] + ([2] if stribeck else []) + [3]
    pri = _priors(params, plant)
    forearms = ("lumped", "rod") if opt.forearm == "auto" else (opt.forearm,)
    fits = {f: _fit(prep, params, f, opt, fr_names, fr_cols, pri) for f in forearms}
    test: dict[str, Any] = {}
    if len(fits) == 2:
        lu, ro = fits["lumped"], fits["rod"]
        # lumped forearms are the rod model's m_f = 0 boundary (the same three base
        # parameters), one parameter fewer: likelihood ratio with a variance per joint
        # (each fit has its own weights, so weighted sums of squares do not compare)
        lr = float(
            sum(n * math.log(a / b) for n, a, b in zip(lu.joint_n, lu.joint_ms, ro.joint_ms, strict=True))
        )
        p_val = float(stats.chi2.sf(max(lr, 0.0), 1))
        chosen = "rod" if (lr > 0.0 and p_val < 0.05) else "lumped"
        test = {"likelihood_ratio": lr, "p_value": p_val, "chosen": chosen,
                "residual_rms_lumped_nm": [math.sqrt(x) for x in lu.joint_ms],
                "residual_rms_rod_nm": [math.sqrt(x) for x in ro.joint_ms]}  # fmt: skip
        notes.append(
            f"forearm model: {chosen} (likelihood ratio rod vs lumped {lr:.4g}, p = {p_val:.3g}; "
            "the paper's lumped model unless the data reject it at 5 %)"
        )
        fit = fits[chosen]
    else:
        chosen = forearms[0]
        fit = fits[chosen]
    if chosen == "lumped":
        notes.append(
            "lumped forearms: forearm mass and elbow share are not identifiable (they enter only "
            "through I_b, m_n and GARM); held at the configured values"
        )
    return _result(fit, chosen, params, plant, opt, fr_names, notes, test, pri)


def _result(fit: _Fit, forearm, params, plant, opt, fr_names, notes, test, pri) -> Identification:
    z = stats.norm.ppf(0.975)
    out: dict[str, dict[str, Any]] = {}
    for i, nm in enumerate(fit.names):
        v = fit.theta[i]
        s = fit.sigma[i]
        if nm in fit.fixed:
            out[nm] = {"value": None, "ci95": None, "unit": fit.units[i], "std": None}
        else:
            out[nm] = {
                "value": float(v),
                "ci95": [float(v - z * s), float(v + z * s)],
                "unit": fit.units[i],
                "std": float(s),
            }
    if "plate_load_kg" in out and out["plate_load_kg"]["value"] is not None:
        pl = out["plate_load_kg"]
        out["payload_kg"] = {
            "value": pl["value"] - params.plate_mass_kg,
            "ci95": [pl["ci95"][0] - params.plate_mass_kg, pl["ci95"][1] - params.plate_mass_kg],
            "unit": "kg",
            "std": pl["std"],
        }
    lag = fit.lag
    if opt.identify_lag:
        s = fit.sigma[-1]
        if not 1.96 * s <= 0.5 * max(pri.get("current_loop_lag_s", 0.0), 5e-4):
            lag = float(pri.get("current_loop_lag_s", 0.0))
            fit.dropped.append("current_loop_lag_s")
            notes.append(
                f"current-loop lag not identifiable from these records (95 % half-width "
                f"{1.96 * s:.3g} s); held at the configured {lag:g} s"
            )
            out["current_loop_lag_s"] = {"value": None, "ci95": None, "unit": "s", "std": None}
    if opt.identify_lag and "current_loop_lag_s" not in fit.dropped:
        out["current_loop_lag_s"] = {
            "value": fit.lag,
            "ci95": [max(fit.lag - z * s, 0.0), fit.lag + z * s],
            "unit": "s",
            "std": float(s),
        }
    if fit.dropped:
        rank = [nm for nm in fit.dropped if nm in fit.rank_dropped]
        loose = [nm for nm in fit.dropped if nm not in fit.rank_dropped]
        if rank:
            notes.append(
                "not identifiable from these records (the regressor's columns are dependent: a "
                f"singular value of the column-scaled regressor below {opt.rank_tol:g} of the "
                f"largest): {', '.join(rank)}; held at the configured values"
            )
        if loose:
            notes.append(
                "not identifiable from these records (95 % interval wider than half the "
                f"parameter's size): {', '.join(loose)}; held at the configured values"
            )

    def val(nm: str) -> float:
        e = out.get(nm)
        return float(e["value"]) if e and e["value"] is not None else float(pri.get(nm, 0.0))

    load = val("plate_load_kg")
    plate = params.plate_mass_kg
    payload = load - plate
    up = (out.get("payload_kg") or {}).get("ci95") or [0.0, 0.0]
    if payload < 0.0 and up[1] >= 0.0:
        payload = 0.0  # no payload, within the interval
    elif payload < 0.0:
        plate, payload = load, 0.0
        notes.append(f"plate load {load:.4g} kg is below the configured plate mass: written as plate_mass_kg")
    new_params = DeltaParams(
        rear_arm_length_m=params.rear_arm_length_m,
        rear_arm_mass_kg=val("rear_arm_mass_kg"),
        forearm_length_m=params.forearm_length_m,
        forearm_mass_kg=val("forearm_mass_kg") if forearm == "rod" else params.forearm_mass_kg,
        actuator_inertia_kgm2=val("actuator_inertia_kgm2"),
        plate_mass_kg=plate,
        payload_kg=payload,
        base_radius_m=params.base_radius_m,
        plate_radius_m=params.plate_radius_m,
        forearm_elbow_share=params.forearm_elbow_share,
        gravity_mps2=params.gravity_mps2,
        torque_limit_nm=params.torque_limit_nm,
    )

    def per_joint(base: str) -> tuple[float, float, float]:
        return tuple(max(val(f"{base}_{j}"), 0.0) for j in range(3))  # type: ignore[return-value]

    kw: dict[str, Any] = {
        "forearm": forearm,
        "viscous_nms": per_joint("viscous_nms"),
        "coulomb_nm": per_joint("coulomb_nm"),
        "current_loop_lag_s": min(max(lag, 0.0), 0.1),
    }
    if "stribeck_nm" in fr_names:
        kw["stribeck_nm"] = per_joint("stribeck_nm")
    from dataclasses import replace

    new_plant = replace(plant, **kw)
    return Identification(
        parameters=out,
        forearm=forearm,
        params=new_params,
        plant_options=new_plant,
        condition_number=fit.cond,
        residual_rms_nm=[float(x) for x in fit.resid_rms],
        not_identifiable=fit.dropped,
        forearm_test=test,
        weights=[float(x) for x in fit.weights],
        n_samples=fit.n,
        notes=notes,
        lag_s=fit.lag,
        measured=fit.measured,
        predicted=fit.predicted,
    )
