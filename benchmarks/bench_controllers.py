"""Controller step cost: the numba kernel (through `Controller.step`, as the loop calls it)
against a plain numpy implementation of the same discretised law, measured in the same run.

Prints one JSON object on its last line; times are medians over repeats, in microseconds.
Target: a controller step <= 20 us (2 % of the 1 ms period).
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np

from hil.control.controllers import PAPER_RISE, PAPER_TVF_RISE, RISE, TVFRISE, warmup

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


def _time_per_step_us(ctl, sig, repeats: int) -> tuple[float, np.ndarray]:
    q_d, qd_d, q, qd = sig
    n = q.shape[0]
    rows = [(q_d[k], qd_d[k], q[k], qd[k]) for k in range(n)]
    out = np.zeros((n, 3))
    times = []
    for _ in range(repeats):
        ctl.reset(*rows[0])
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
    warmup()
    n, repeats = 20000, 7
    sig = _signals(n)
    res: dict[str, float] = {}
    for name, fast, slow in (
        ("tvf_rise", TVFRISE(), NumpyTVFRISE()),
        ("rise", RISE(), NumpyRISE()),
    ):
        t_fast, tau_fast = _time_per_step_us(fast, sig, repeats)
        t_slow, tau_slow = _time_per_step_us(slow, sig, repeats)
        err = float(np.max(np.abs(tau_fast - tau_slow)))
        if err > 1e-9 * max(1.0, float(np.max(np.abs(tau_slow)))):
            raise SystemExit(f"{name}: numba and numpy disagree by {err}")
        res[f"{name}_numba_step_us"] = round(t_fast, 3)
        res[f"{name}_numpy_step_us"] = round(t_slow, 3)
        res[f"{name}_speedup_vs_numpy"] = round(t_slow / t_fast, 2)
        print(f"{name}: numba {t_fast:.2f} us/step, numpy {t_slow:.2f} us/step, max |diff| {err:.1e}")
    res["target_step_us"] = 20.0
    res["steps_per_repeat"] = n
    res["repeats"] = repeats
    print(json.dumps(res))


if __name__ == "__main__":
    main()
