"""`kind = "multisine"`: a joint-space excitation for identification.

Each joint oscillates about a centre pose as a sum of sines,

    q_j(t) = c_j + A w(t) s_j(t - t_f) / S_j,   s_j(tau) = sum_k sin(2 pi f_jk tau + phi_jk),

- the frequencies f_jk are lines of the grid m / period_s (m integer) within [f_min, f_max],
  spread evenly over the band and dealt to the joints in turn, so no two joints share a line:
  over a whole period the joints' excitations are orthogonal (uncorrelated), and each covers the
  whole band;
- the phases are Schroeder's, phi_k = -pi k (k - 1) / L (a low crest factor for a flat
  spectrum: Schroeder, IEEE Trans. Inf. Theory 16, 1970), or uniform random from `seed`;
- S_j is the peak of |s_j| over a period, so A is the peak deviation of every joint;
- w(t) fades in over t_f = fade_s with the 9th-degree rest-to-rest law of section 5.1 and out
  the same way: the excitation starts and ends at rest with qd = qdd = 0 and stays C4.

Between the fades lie `periods` whole periods at full amplitude (`steady_window_s`): there the
signal is exactly periodic, so an FFT over whole periods has its energy on the excited lines
only, without leakage. qd and qdd are the exact derivatives (no differencing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from hil.robot import model
from hil.robot.paths.api import PathError, Trajectory, reference_from_joints, smooth_step, time_grid
from hil.robot.trajectory import Reference

__all__ = ["Multisine", "MultisineOptions"]

_PEAK_SAMPLES_PER_CYCLE = 64  # samples of the highest line when the peak S_j is searched
_PEAK_SAMPLES_MAX = 400_000


@dataclass(frozen=True)
class MultisineOptions:
    f_min_hz: float = field(
        default=0.2, metadata={"range": (0.0, 200.0), "help": "lowest excited frequency [Hz]"}
    )
    f_max_hz: float = field(
        default=5.0, metadata={"range": (0.0, 200.0), "help": "highest excited frequency [Hz]"}
    )
    amplitude_rad: float = field(
        default=0.05,
        metadata={"range": (0.0, 1.0), "help": "peak deviation of each joint from the centre [rad]"},
    )
    lines_per_joint: int = field(
        default=10, metadata={"range": (1, 500), "help": "sines per joint (distinct lines, none shared)"}
    )
    period_s: float = field(
        default=10.0,
        metadata={
            "range": (0.1, 600.0),
            "help": "period of the multisine [s]: its line spacing is 1/period_s",
        },
    )
    periods: int = field(
        default=2, metadata={"range": (1, 1000), "help": "whole periods at full amplitude, between the fades"}
    )
    fade_s: float = field(
        default=1.0,
        metadata={"range": (0.01, 60.0), "help": "fade in and fade out [s]: starts, ends at rest"},
    )
    phases: Literal["schroeder", "random"] = field(
        default="schroeder",
        metadata={
            "choices": ("schroeder", "random"),
            "help": "Schroeder (low crest factor) or random phases",
        },
    )
    seed: int = field(default=0, metadata={"range": (0, 2**63 - 1), "help": "seed of the random phases"})
    center_xyz_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, -0.40),
        metadata={"range": (-2.0, 2.0), "help": "plate position the joints move about [m]"},
    )
    center_q_rad: tuple[float, float, float] | None = field(
        default=None, metadata={"range": (-math.pi, math.pi), "help": "or this joint pose instead [rad]"}
    )

    def __post_init__(self) -> None:
        if not self.f_min_hz < self.f_max_hz:
            raise ValueError(f"f_min_hz ({self.f_min_hz}) must be below f_max_hz ({self.f_max_hz})")
        lines = _grid(self.f_min_hz, self.f_max_hz, self.period_s)
        need = 3 * self.lines_per_joint
        if lines.size < need:
            raise ValueError(
                f"the band [{self.f_min_hz}, {self.f_max_hz}] Hz holds {lines.size} lines of the "
                f"1/period_s = {1.0 / self.period_s:.4g} Hz grid, {need} are needed (3 joints x "
                f"lines_per_joint {self.lines_per_joint}): widen the band, lengthen period_s or "
                "take fewer lines"
            )


def _grid(f_min: float, f_max: float, period_s: float) -> np.ndarray:
    """The line numbers m >= 1 with m / period_s in [f_min, f_max]."""
    lo = max(1, math.ceil(f_min * period_s - 1e-9))
    hi = math.floor(f_max * period_s + 1e-9)
    return np.arange(lo, hi + 1, dtype=np.int64) if hi >= lo else np.zeros(0, dtype=np.int64)


class Multisine(Trajectory):
    """Sum-of-sines joint excitation in a band, distinct lines per joint, faded in and out.

    After construction, for an identification: `frequencies_hz` (3, L) the lines of each
    joint, `lines` (3, L) their numbers m on the grid m / period_s, `phases_rad` (3, L),
    `q_center` (3,), `scale` (3,) the peaks S_j, `steady_window_s` (t0, t1) the whole periods
    at full amplitude (t0 = fade_s), `duration_s`."""

    name = "multisine"
    Options = MultisineOptions

    def setup(self) -> None:
        o = self.options
        L = o.lines_per_joint
        grid = _grid(o.f_min_hz, o.f_max_hz, o.period_s)
        # 3L lines spread evenly over the band (a spacing of at least one grid line, so no
        # repeats), dealt in turn: joint j gets the lines j, j + 3, ... (each covers the band).
        idx = np.round(np.linspace(0, grid.size - 1, 3 * L)).astype(np.int64)
        chosen = grid[idx]
        self.lines = np.stack([chosen[j::3] for j in range(3)])  # (3, L) grid numbers
        self.frequencies_hz = self.lines / o.period_s
        k = np.arange(1, L + 1, dtype=np.float64)
        if o.phases == "schroeder":
            phi = -math.pi * k * (k - 1.0) / L
            self.phases_rad = np.tile(phi, (3, 1))
        else:
            rng = np.random.default_rng(o.seed)
            self.phases_rad = rng.uniform(-math.pi, math.pi, size=(3, L))
        if o.center_q_rad is not None:
            self.q_center = np.array(o.center_q_rad, dtype=np.float64)
        else:
            try:
                self.q_center = model.ik(self.params, np.array(o.center_xyz_m, dtype=np.float64))
            except model.ModelError as exc:
                raise PathError(f"multisine centre: {exc}") from None
        self.scale = self._peaks()  # S_j
        self.steady_window_s = (o.fade_s, o.fade_s + o.periods * o.period_s)
        self.duration_s = o.periods * o.period_s + 2.0 * o.fade_s

    def _peaks(self) -> np.ndarray:
        """max |s_j| over one period, on a grid of 64 samples per cycle of the highest line
        (within 0.2 % of the true peak)."""
        o = self.options
        n = int(
            min(_PEAK_SAMPLES_MAX, max(4096, math.ceil(o.period_s * o.f_max_hz * _PEAK_SAMPLES_PER_CYCLE)))
        )
        tau = np.arange(n) * (o.period_s / n)
        s, _, _ = self._sums(tau)
        peak = np.abs(s).max(axis=0)
        if not (peak > 0.0).all():
            raise PathError("multisine: a joint's sum of sines is zero everywhere")
        return peak

    def _sums(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """s_j, ds_j/dtau, d2s_j/dtau2 at tau (N x 3), one line at a time (no N x L array)."""
        n = tau.shape[0]
        s = np.zeros((n, 3))
        ds = np.zeros((n, 3))
        dds = np.zeros((n, 3))
        for j in range(3):
            for f, ph in zip(self.frequencies_hz[j], self.phases_rad[j], strict=True):
                w = 2.0 * math.pi * f
                arg = w * tau + ph
                sn = np.sin(arg)
                s[:, j] += sn
                ds[:, j] += w * np.cos(arg)
                dds[:, j] -= w * w * sn
        return s, ds, dds

    def window(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """w(t), w'(t), w''(t): 0 -> 1 over the fade-in, 1, 1 -> 0 over the fade-out."""
        tf = self.options.fade_s
        T = self.duration_s
        u_in = np.clip(t / tf, 0.0, 1.0)
        u_out = np.clip((T - t) / tf, 0.0, 1.0)
        a, da, dda = smooth_step(u_in)
        b, db, ddb = smooth_step(u_out)
        # a = 1 after the fade-in, b = 1 before the fade-out; the fades never overlap (periods
        # >= 1), so w = a b and only one factor moves at a time.
        w = a * b
        wd = da / tf * b - a * db / tf
        wdd = dda / (tf * tf) * b + a * ddb / (tf * tf)
        return w, wd, wdd

    def tabulate(self, dt: float) -> Reference:
        o = self.options
        if o.f_max_hz >= 0.5 / dt:
            raise PathError(f"multisine: f_max_hz = {o.f_max_hz} is not below the Nyquist {0.5 / dt} Hz")
        t = time_grid(self.duration_s, dt)
        s, ds, dds = self._sums(t - o.fade_s)
        w, wd, wdd = self.window(t)
        g = o.amplitude_rad / self.scale  # A / S_j per joint
        q = self.q_center + g * (w[:, None] * s)
        qd = g * (wd[:, None] * s + w[:, None] * ds)
        qdd = g * (wdd[:, None] * s + 2.0 * wd[:, None] * ds + w[:, None] * dds)
        return reference_from_joints(self.params, t, q, qd, qdd, dt)
