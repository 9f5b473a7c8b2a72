"""Per-call cost of the robot model and the plant: numba kernels against plain numpy.

Measured in the same run: the numba kernels as the loop calls them (one Python call with
preallocated outputs), the cost inside compiled code (a jitted loop of calls, no Python
dispatch), and the same computation written in plain numpy (np.linalg for the 3x3 work),
the way a first Python version would. Each figure is the median over repeats of a batch of
calls, divided by the batch size. Also: first-import compile time of the kernels with an
empty numba cache, and the start-up time with the cache filled (both in fresh processes).

    python benchmarks/bench_model.py [--quick]

Last line: one JSON object with all figures (microseconds unless named otherwise).
Target: a plant step <= 50 us per 1 ms period (the emulator's budget), also with the plant's
fidelity options (rod forearms, friction with Stribeck, current-loop lag, all together);
and, not a timing, the rod forearms' change of the forward dynamics (`rod_vs_lumped`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.robot import model, plant  # noqa: E402
from hil.robot.model import DeltaParams  # noqa: E402

# ---------------------------------------------------------------------------------------
# Plain numpy baseline: same equations, numpy arrays and np.linalg
# ---------------------------------------------------------------------------------------

_PHI = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
_U = np.stack([np.cos(_PHI), np.sin(_PHI), np.zeros(3)], axis=1)  # (3, 3) rows u_i
_EZ = np.array([0.0, 0.0, 1.0])


class NumpyDelta:
    def __init__(self, params: DeltaParams) -> None:
        self.L = params.rear_arm_length_m
        self.lf = params.forearm_length_m
        self.Rr = params.base_radius_m - params.plate_radius_m
        self.r = params.plate_radius_m
        self.R = params.base_radius_m
        self.ib = params.arm_inertia_kgm2
        self.mn = params.lumped_plate_mass_kg
        m_e = params.forearm_elbow_share * params.forearm_mass_kg
        self.garm = (params.rear_arm_mass_kg * self.L / 2 + m_e * self.L) * params.gravity_mps2
        self.g = params.gravity_mps2

    def centres(self, q: np.ndarray) -> np.ndarray:
        a = self.Rr + self.L * np.cos(q)
        return a[:, None] * _U - (self.L * np.sin(q))[:, None] * _EZ

    def fk(self, q: np.ndarray) -> np.ndarray:
        c = self.centres(q)
        ex = c[1] - c[0]
        d = np.linalg.norm(ex)
        ex = ex / d
        w = c[2] - c[0]
        i = ex @ w
        ey = w - i * ex
        j = np.linalg.norm(ey)
        ey = ey / j
        ez = np.cross(ex, ey)
        X = d / 2
        Y = (i * i + j * j - 2 * i * X) / (2 * j)
        h = np.sqrt(self.lf**2 - X * X - Y * Y)
        if ez[2] > 0:
            h = -h
        return c[0] + X * ex + Y * ey + h * ez

    def ik(self, x: np.ndarray) -> np.ndarray:
        xl = _U @ x
        yl = np.array([-np.sin(p) * x[0] + np.cos(p) * x[1] for p in _PHI])
        a = self.Rr - xl
        A = 2 * a * self.L
        B = 2 * x[2] * self.L
        K = self.lf**2 - self.L**2 - a * a - yl * yl - x[2] ** 2
        return np.arctan2(B, A) + np.arccos(K / np.hypot(A, B))

    def jac_parts(self, q: np.ndarray):
        x = self.fk(q)
        s = x - self.centres(q)  # rows s_i
        dE = -self.L * (np.sin(q)[:, None] * _U + np.cos(q)[:, None] * _EZ)
        b = np.einsum("ij,ij->i", s, dE)
        return x, s, dE, b

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        _, s, _, b = self.jac_parts(q)
        return np.linalg.solve(s, np.diag(b))

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        _, s, dE, b = self.jac_parts(q)
        J = np.linalg.solve(s, np.diag(b))
        xd = J @ qd
        sd = xd - dE * qd[:, None]
        ddE = -self.L * (np.cos(q)[:, None] * _U - np.sin(q)[:, None] * _EZ)
        c = np.einsum("ij,ij->i", s, ddE) * qd * qd - np.einsum("ij,ij->i", sd, sd)
        jd = np.linalg.solve(s, c)
        M = self.ib * np.eye(3) + self.mn * J.T @ J
        G = -self.garm * np.cos(q) + self.mn * self.g * J[2]
        return np.linalg.solve(M, tau - self.mn * J.T @ jd - G)

    def advance(self, q, qd, tau, h, n):
        for _ in range(n):
            a1 = self.forward_dynamics(q, qd, tau)
            v2 = qd + 0.5 * h * a1
            a2 = self.forward_dynamics(q + 0.5 * h * qd, v2, tau)
            v3 = qd + 0.5 * h * a2
            a3 = self.forward_dynamics(q + 0.5 * h * v2, v3, tau)
            v4 = qd + h * a3
            a4 = self.forward_dynamics(q + h * v3, v4, tau)
            q = q + h / 6 * (qd + 2 * v2 + 2 * v3 + v4)
            qd = qd + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        return q, qd


# ---------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------


def per_call_us(fn, batch: int, repeats: int) -> float:
    """Median over `repeats` of (time of `batch` calls) / batch, in microseconds."""
    fn()
    times = np.empty(repeats)
    for r in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(batch):
            fn()
        times[r] = (time.perf_counter_ns() - t0) / batch
    return float(np.median(times) / 1e3)


# The inputs change every iteration so that the compiler cannot hoist the call out of the loop.
@njit(cache=False)
def _loop_fd(p, q, qd, tau, out, n):
    q0 = q[0]
    for i in range(n):
        q[0] = q0 + 1e-12 * i
        model.forward_dynamics_kernel(p, q, qd, tau, out)
    q[0] = q0


@njit(cache=False)
def _loop_ik(p, x, out, n):
    x0 = x[0]
    for i in range(n):
        x[0] = x0 + 1e-12 * i
        model.ik_kernel(p, x, out)
    x[0] = x0


@njit(cache=False)
def _loop_fk(p, q, out, n):
    q0 = q[0]
    for i in range(n):
        q[0] = q0 + 1e-12 * i
        model.fk_kernel(p, q, out)
    q[0] = q0


@njit(cache=False)
def _loop_jac(p, q, out, n):
    q0 = q[0]
    for i in range(n):
        q[0] = q0 + 1e-12 * i
        model.jacobian_kernel(p, q, out)
    q[0] = q0


def inside_us(loop, args, n: int, repeats: int) -> float:
    """Per-call cost inside compiled code (no Python dispatch)."""
    loop(*args, 10)
    times = np.empty(repeats)
    for r in range(repeats):
        t0 = time.perf_counter_ns()
        loop(*args, n)
        times[r] = (time.perf_counter_ns() - t0) / n
    return float(np.median(times) / 1e3)


def startup_seconds(cache_dir: str) -> float:
    code = (
        "import time; t = time.perf_counter(); import hil.robot.plant as p; p.warmup(); "
        "import hil.robot.trajectory; print(time.perf_counter() - t)"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True, cwd=ROOT
    )
    return float(out.stdout.strip().splitlines()[-1])


def rod_vs_lumped() -> dict[str, dict[str, float | int]]:
    """Not a timing: how much the rod forearms change the forward dynamics along the paper's
    paths (scenario 1: 2.5 G, no payload; scenario 2: 7.5 G, 225 g). At each sample with
    |qdd| >= 20 % of its peak, the torque the lumped model needs (inverse dynamics) drives the
    rod model: |qdd_rod - qdd| / |qdd|. Gravity is the same in both, so this is the inertial
    difference. Also |tau_rod - tau| / |tau - G| and |M_rod - M|_F / |M|_F."""
    from hil.robot.trajectory import PickAndPlace

    out = {}
    for name, accel, payload in (("scenario1", 2.5, 0.0), ("scenario2", 7.5, 0.225)):
        P = DeltaParams(payload_kg=payload)
        ref = PickAndPlace(P, accel, cycles=1, dwell_s=0.0).tabulate(1e-3)
        peak = np.abs(ref.qdd_d).max()
        d_qdd, d_tau, d_m = [], [], []
        for q, qd, qdd in zip(ref.q_d, ref.qd_d, ref.qdd_d, strict=True):
            if np.linalg.norm(qdd) < 0.2 * peak:
                continue
            tau = model.inverse_dynamics(P, q, qd, qdd)
            a_rod = model.forward_dynamics(P, q, qd, tau, forearm="rod")
            d_qdd.append(np.linalg.norm(a_rod - qdd) / np.linalg.norm(qdd))
            tau_rod = model.inverse_dynamics(P, q, qd, qdd, forearm="rod")
            d_tau.append(np.linalg.norm(tau_rod - tau) / np.linalg.norm(tau - model.gravity(P, q)))
            m_l = model.mass_matrix(P, q)
            d_m.append(np.linalg.norm(model.mass_matrix(P, q, forearm="rod") - m_l) / np.linalg.norm(m_l))
        row: dict[str, float | int] = {"samples": len(d_qdd)}
        for key, v in (("qdd", d_qdd), ("inertial_tau", d_tau), ("M", d_m)):
            row[f"{key}_median_pct"] = round(100 * float(np.median(v)), 2)
            row[f"{key}_p95_pct"] = round(100 * float(np.percentile(v, 95)), 2)
        out[name] = row
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, no compile-time runs")
    args = ap.parse_args()
    batch, repeats = (50, 20) if args.quick else (200, 50)

    params = DeltaParams()
    p = params.as_array()
    ref = NumpyDelta(params)
    plant.warmup()

    x = np.array([0.04, -0.03, -0.42])
    q = model.ik(params, x)
    qd = np.array([3.0, -2.0, 1.5])
    tau = np.array([1.0, -2.0, 0.5])
    out3 = np.empty(3)
    out33 = np.empty((3, 3))

    # the baseline computes the same thing
    np.testing.assert_allclose(ref.ik(x), q, atol=1e-12)
    np.testing.assert_allclose(ref.fk(q), x, atol=1e-12)
    np.testing.assert_allclose(ref.jacobian(q), model.jacobian(params, q), atol=1e-12)
    np.testing.assert_allclose(
        ref.forward_dynamics(q, qd, tau), model.forward_dynamics(params, q, qd, tau), rtol=1e-9
    )

    res: dict[str, float | int | str] = {}

    def pair(name: str, numba_fn, numpy_fn, loop=None, loop_args=None) -> None:
        nb = per_call_us(numba_fn, batch, repeats)
        npy = per_call_us(numpy_fn, max(batch // 10, 5), repeats)
        res[f"{name}_numba_us"] = round(nb, 3)
        res[f"{name}_numpy_us"] = round(npy, 2)
        res[f"{name}_speedup"] = round(npy / nb, 1)
        line = f"{name:18s} numba {nb:8.3f} us   numpy {npy:8.2f} us   ratio {npy / nb:6.1f}x"
        if loop is not None:
            ins = inside_us(loop, loop_args, 20000, repeats)
            res[f"{name}_in_jit_us"] = round(ins, 4)
            line += f"   (inside jit {ins:.3f} us)"
        print(line)

    pair(
        "forward_dynamics",
        lambda: model.forward_dynamics_kernel(p, q, qd, tau, out3),
        lambda: ref.forward_dynamics(q, qd, tau),
        _loop_fd,
        (p, q, qd, tau, out3),
    )
    pair("ik", lambda: model.ik_kernel(p, x, out3), lambda: ref.ik(x), _loop_ik, (p, x, out3))
    pair("fk", lambda: model.fk_kernel(p, q, out3), lambda: ref.fk(q), _loop_fk, (p, q, out3))
    pair(
        "jacobian",
        lambda: model.jacobian_kernel(p, q, out33),
        lambda: ref.jacobian(q),
        _loop_jac,
        (p, q, out33),
    )

    # Plant: one 1 ms period, default options (4 RK4 substeps), through the public method.
    opts = plant.PlantOptions()
    dp = plant.DeltaPlant(params, opts)
    q_hold = model.ik(params, [0.0, 0.0, -0.4])
    tau_hold = model.gravity(params, q_hold)  # holds still: the state stays in range forever
    dp.reset(q_hold, np.zeros(3))
    mq = np.empty(3)
    mqd = np.empty(3)
    h = opts.period_s / opts.substeps
    nb = per_call_us(lambda: dp.advance(tau_hold, 1e-3), batch, repeats)
    npy = per_call_us(lambda: ref.advance(q_hold, np.zeros(3), tau_hold, h, opts.substeps), 5, repeats)
    meas = per_call_us(lambda: dp.measure(mq, mqd), batch, repeats)
    res.update(
        plant_substeps=opts.substeps,
        plant_advance_1ms_us=round(nb, 3),
        plant_advance_1ms_numpy_us=round(npy, 1),
        plant_advance_speedup=round(npy / nb, 1),
        plant_measure_us=round(meas, 3),
        plant_target_us=50.0,
        plant_meets_target=bool(nb <= 50.0),
        plant_realtime_factor=round(1000.0 / nb, 1),
    )
    print(
        f"plant advance 1 ms ({opts.substeps} RK4 substeps): numba {nb:.3f} us   "
        f"numpy {npy:.1f} us   ratio {npy / nb:.1f}x   (target <= 50 us)   measure {meas:.3f} us"
    )

    # The fidelity options (issue 13 point 4), each against the default plant of this run.
    p_rod = params.as_array("rod")
    fd_rod = per_call_us(lambda: model.forward_dynamics_kernel(p_rod, q, qd, tau, out3), batch, repeats)
    res["forward_dynamics_rod_numba_us"] = round(fd_rod, 3)
    print(f"forward_dynamics (rod forearms) numba {fd_rod:.3f} us")
    fidelity = {
        "rod": plant.PlantOptions(forearm="rod"),
        "friction": plant.PlantOptions(
            viscous_nms=0.02, coulomb_nm=0.1, coulomb_smoothing_radps=0.05, stribeck_nm=0.05
        ),
        "lag": plant.PlantOptions(current_loop_lag_s=1e-3),
        "all": plant.PlantOptions(
            forearm="rod",
            viscous_nms=0.02,
            coulomb_nm=0.1,
            coulomb_smoothing_radps=0.05,
            stribeck_nm=0.05,
            current_loop_lag_s=1e-3,
        ),
    }
    for name, o in fidelity.items():
        fp = plant.DeltaPlant(params, o)
        fp.reset(q_hold, np.zeros(3))
        # hold still: gravity of the plant's own model (plus friction at rest: none)
        t_hold = model.gravity(params, q_hold, forearm=o.forearm)
        us = per_call_us(lambda fp=fp, t_hold=t_hold: fp.advance(t_hold, 1e-3), batch, repeats)
        res[f"plant_advance_1ms_{name}_us"] = round(us, 3)
        res[f"plant_advance_1ms_{name}_vs_default"] = round(us / nb, 2)
        res[f"plant_{name}_meets_target"] = bool(us <= 50.0)
        print(f"plant advance 1 ms, {name:8s}: {us:.3f} us   ({us / nb:.2f}x the default)")

    if not args.quick:
        with tempfile.TemporaryDirectory() as tmp:
            cold = startup_seconds(tmp)
            warm = startup_seconds(tmp)
        res["startup_cold_cache_s"] = round(cold, 2)
        res["startup_warm_cache_s"] = round(warm, 2)
        print(f"import + warmup of model/plant kernels: empty cache {cold:.2f} s, cached {warm:.2f} s")

    fid = rod_vs_lumped()
    for name, row in fid.items():
        print(
            f"rod vs lumped forearms, {name}: qdd differs by {row['qdd_median_pct']} % (median; p95 "
            f"{row['qdd_p95_pct']} %), inertial torque {row['inertial_tau_median_pct']} %, "
            f"M {row['M_median_pct']} %"
        )
        res.update({f"rod_vs_lumped_{name}_{k}": v for k, v in row.items()})

    res["medians_over"] = f"{repeats} repeats of batches of {batch} calls (numpy: fewer calls)"
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
