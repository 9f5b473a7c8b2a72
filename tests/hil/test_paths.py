"""Trajectory kinds (hil.robot.paths): the multisine's spectrum and rest, the waypoints'
interpolation, hold, a user's kind, the loader and the checks before anything moves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.robot import paths
from hil.robot.model import DeltaParams
from hil.robot.paths.multisine import Multisine, MultisineOptions

P = DeltaParams()
DT = 1e-3


# ----------------------------------------------------------------------------- multisine
def _multisine(**kw) -> tuple[Multisine, object]:
    opts = MultisineOptions(**{"period_s": 4.0, "periods": 2, "fade_s": 0.5, "lines_per_joint": 6, **kw})
    m = Multisine(P, opts)
    return m, m.tabulate(DT)


def test_multisine_starts_and_ends_at_rest_at_its_centre():
    m, ref = _multisine()
    for k in (0, -1):
        np.testing.assert_allclose(ref.q_d[k], m.q_center, atol=1e-12)
        np.testing.assert_allclose(ref.qd_d[k], 0.0, atol=1e-9)
        np.testing.assert_allclose(ref.qdd_d[k], 0.0, atol=1e-6)
    assert ref.duration_s == pytest.approx(2 * 4.0 + 2 * 0.5)
    # and it moves in between: the peak deviation is the amplitude, on every joint
    np.testing.assert_allclose(np.abs(ref.q_d - m.q_center).max(axis=0), 0.05, rtol=3e-3)


def test_multisine_has_its_energy_on_its_own_lines_in_the_band():
    m, ref = _multisine(f_min_hz=0.5, f_max_hz=8.0)
    t0, t1 = m.steady_window_s
    i0 = round(t0 / DT)
    n = round((t1 - t0) / DT)  # whole periods: no leakage
    y = ref.q_d[i0 : i0 + n] - m.q_center
    spec = np.abs(np.fft.rfft(y, axis=0)) ** 2
    f = np.fft.rfftfreq(n, DT)
    for j in range(3):
        lines = np.isin(np.round(f, 9), np.round(m.frequencies_hz[j], 9))
        assert lines.sum() == 6
        assert spec[lines, j].sum() / spec[:, j].sum() > 1 - 1e-9
        assert (m.frequencies_hz[j] >= 0.5).all() and (m.frequencies_hz[j] <= 8.0).all()
        # a flat amplitude spectrum: every line carries the same power
        np.testing.assert_allclose(spec[lines, j], spec[lines, j].mean(), rtol=1e-6)
    # distinct lines per joint: the joints are uncorrelated over whole periods
    assert len(set(np.round(m.frequencies_hz.ravel(), 9))) == 18
    c = np.corrcoef(y.T)
    assert np.abs(c[np.triu_indices(3, 1)]).max() < 1e-9
    # the whole run, fades included, still has nearly all its energy in the band
    y = ref.q_d - m.q_center
    spec = np.abs(np.fft.rfft(y, axis=0)) ** 2
    f = np.fft.rfftfreq(len(y), DT)
    band = (f >= 0.5 - 0.25) & (f <= 8.0 + 0.25)
    assert (spec[band].sum(axis=0) / spec.sum(axis=0) > 0.98).all()


def _d4(y: np.ndarray, h: float) -> np.ndarray:
    """Fourth-order central difference (error h^4 / 30 of the 5th derivative), rows 2..N-3."""
    return (-y[4:] + 8.0 * y[3:-1] - 8.0 * y[1:-3] + y[:-4]) / (12.0 * h)


def test_multisine_derivatives_are_exact_and_continuous():
    _, ref = _multisine()
    assert np.abs(_d4(ref.q_d, DT) - ref.qd_d[2:-2]).max() < 1e-6
    assert np.abs(_d4(ref.qd_d, DT) - ref.qdd_d[2:-2]).max() < 1e-4
    # qdd is continuous (fade joins included): its largest change from one sample to the next
    # halves with the step (a jump would stay)
    m, _ = _multisine()
    half = m.tabulate(DT / 2)
    step1 = np.abs(np.diff(ref.qdd_d, axis=0)).max()
    step2 = np.abs(np.diff(half.qdd_d, axis=0)).max()
    assert step2 / step1 == pytest.approx(0.5, abs=0.05)


def test_multisine_phases_schroeder_or_seeded_random():
    a, _ = _multisine()
    b, _ = _multisine(phases="random", seed=1)
    c, _ = _multisine(phases="random", seed=1)
    d, _ = _multisine(phases="random", seed=2)
    k = np.arange(1, 7)
    np.testing.assert_allclose(a.phases_rad[0], -math.pi * k * (k - 1) / 6)
    np.testing.assert_array_equal(b.phases_rad, c.phases_rad)
    assert not np.allclose(b.phases_rad, d.phases_rad)


def test_multisine_refuses_a_band_too_narrow_for_its_lines():
    with pytest.raises(ValueError, match="holds 3 lines"):
        MultisineOptions(f_min_hz=1.0, f_max_hz=1.5, period_s=4.0, lines_per_joint=2)
    with pytest.raises(ValueError, match="below f_max_hz"):
        MultisineOptions(f_min_hz=2.0, f_max_hz=1.0)


def test_multisine_is_found_by_name():
    cls, info = paths.resolve("multisine")
    assert cls is Multisine and info.origin == "built-in"
