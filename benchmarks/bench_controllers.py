"""Controller step cost: each built-in law's compiled form (`Law.fast_step`, as the loop calls
it) against its own Python form (`Law.step`, numpy) and against an independent plain numpy
implementation of the same discretised law, measured in the same run.

Prints one JSON object on its last line; times are medians over repeats, in microseconds.
Target: a controller step <= 20 us (2 % of the 1 ms period).
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np

from hil.control.laws import Law, make_law
from hil.control.laws.rise import PAPER_RISE
from hil.control.laws.tvf_rise import PAPER_TVF_RISE

DT = 1e-3


class NumpyTVFRISE:
    """eq. 18-19 with the same trapezoidal rule, written with numpy 3-vector operations."""

    def __init__(self, g=PAPER_TVF_RISE) -> None:
        self.g = g

    def reset(self, q_d0, qd_d0, q0, qd0) -> None:
        g = self.g
        self.e2_0 = (qd_d0 - qd0) + g.alpha1 * (q_d0 - q0)
        ks = g.ks0 * np.maximum(np.abs(self.e2_0), g.delta1) ** (g.eps1 - 1.0)
        self.p0 = (ks + 1.0) * self.e2_0
        self.s = np.zeros(3)
        self.i_g = np.zeros(3)
        self.b = np.zeros(3)
        self.first = True

    def step(self, q_d, qd_d, q, qd, dt) -> np.ndarray:
        g = self.g
        e2 = (qd_d - qd) + g.alpha1 * (q_d - q)
        sg = np.sign(e2)
        if not self.first:
            self.s = self.s + 0.5 * dt * (self.e2_prev + e2)
        ks = g.ks0 * np.maximum(np.abs(e2), g.delta1) ** (g.eps1 - 1.0)
        ga = (g.ks0 + 1.0) * g.alpha20 * np.maximum(np.abs(self.s), g.delta2) ** (g.eps2 - 1.0)
        ge2 = ga * e2
        if not self.first:
            self.i_g = self.i_g + 0.5 * dt * (self.ge2_prev + ge2)
            self.b = self.b + g.beta * 0.5 * dt * (self.sg_prev + sg)
        self.first = False
        self.e2_prev, self.ge2_prev, self.sg_prev = e2, ge2, sg
        return (ks + 1.0) * e2 - self.p0 + self.i_g + self.b


class NumpyRISE:
    """eq. 9 with the same trapezoidal rule, numpy 3-vector operations."""

    def __init__(self, g=PAPER_RISE) -> None:
        self.g = g

    def reset(self, q_d0, qd_d0, q0, qd0) -> None:
        self.e2_0 = (qd_d0 - qd0) + self.g.alpha1 * (q_d0 - q0)
        self.s = np.zeros(3)
        self.b = np.zeros(3)
        self.first = True

    def step(self, q_d, qd_d, q, qd, dt) -> np.ndarray:
        g = self.g
        e2 = (qd_d - qd) + g.alpha1 * (q_d - q)
        sg = np.sign(e2)
        if not self.first:
            self.s = self.s + 0.5 * dt * (self.e2_prev + e2)
            self.b = self.b + g.beta * 0.5 * dt * (self.sg_prev + sg)
        self.first = False
        self.e2_prev, self.sg_prev = e2, sg
        ks1 = g.ks + 1.0
        return ks1 * (e2 - self.e2_0) + ks1 * g.alpha2 * self.s + self.b


def _signals(n: int):
    t = np.arange(n) * DT
    q_d = 0.3 * np.sin(5.0 * t[:, None] + np.arange(3))
    qd_d = 1.5 * np.cos(5.0 * t[:, None] + np.arange(3))
    q = q_d - 0.003 * np.sin(17.0 * t[:, None])
    qd = qd_d - 0.2 * np.cos(17.0 * t[:, None])
    # per-row contiguous 3-vectors, as the loop hands them over
    return [np.ascontiguousarray(a) for a in (q_d, qd_d, q, qd)]


class _AsLaw:
    """A law behind the numpy baselines' (q_d, qd_d, q, qd, dt) -> tau interface."""

    def __init__(self, law: Law, compiled: bool) -> None:
        self.law, self.compiled, self.z = law, compiled, np.zeros(3)

    def reset(self, q_d0, qd_d0, q0, qd0) -> None:
        self.law.reset(0.0, q_d0, qd_d0, self.z, q0, qd0)
        self._step = self.law.fast_step() if self.compiled else self.law.step

    def step(self, q_d, qd_d, q, qd, dt) -> np.ndarray:
        self._step(0.0, q_d, qd_d, self.z, q, qd, dt)
        return self.law.tau


def _time_per_step_us(ctl, sig, repeats: int) -> tuple[float, np.ndarray]:
    q_d, qd_d, q, qd = sig
    n = q.shape[0]
    rows = [(q_d[k], qd_d[k], q[k], qd[k]) for k in range(n)]
    out = np.zeros((n, 3))
    times = []
    z = np.zeros(3)
    for _ in range(repeats):
        ctl.reset(*rows[0])
        if isinstance(ctl, _AsLaw):  # as the loop calls a law: its bound step, 7 arguments
            step = ctl._step
            t0 = time.perf_counter()
            for k in range(n):
                a, b, c, d = rows[k]
                step(0.0, a, b, z, c, d, DT)
        else:
            step = ctl.step
            t0 = time.perf_counter()
            for k in range(n):
                a, b, c, d = rows[k]
                step(a, b, c, d, DT)
        times.append((time.perf_counter() - t0) / n * 1e6)
    ctl.reset(*rows[0])
    for k in range(n):
        out[k] = ctl.step(*rows[k], DT)
    return statistics.median(times), out


def main() -> None:
    n, repeats = 20000, 7
    sig = _signals(n)
    res: dict[str, float] = {}
    for name, slow in (("tvf_rise", NumpyTVFRISE()), ("rise", NumpyRISE())):
        make_law(name).warmup()
        fast, python = _AsLaw(make_law(name), True), _AsLaw(make_law(name), False)
        t_fast, tau_fast = _time_per_step_us(fast, sig, repeats)
        t_py, tau_py = _time_per_step_us(python, sig, repeats)
        t_slow, tau_slow = _time_per_step_us(slow, sig, repeats)
        for other, label in ((tau_slow, "the numpy baseline"), (tau_py, "its Python form")):
            err = float(np.max(np.abs(tau_fast - other)))
            if err > 1e-9 * max(1.0, float(np.max(np.abs(other)))):
                raise SystemExit(f"{name}: the compiled form and {label} disagree by {err}")
        res[f"{name}_numba_step_us"] = round(t_fast, 3)
        res[f"{name}_python_form_step_us"] = round(t_py, 3)
        res[f"{name}_numpy_step_us"] = round(t_slow, 3)
        res[f"{name}_speedup_vs_numpy"] = round(t_slow / t_fast, 2)
        print(f"{name}: compiled {t_fast:.2f} us/step, Python form {t_py:.2f}, numpy baseline {t_slow:.2f}")
    res["target_step_us"] = 20.0
    res["steps_per_repeat"] = n
    res["repeats"] = repeats
    print(json.dumps(res))


if __name__ == "__main__":
    main()
