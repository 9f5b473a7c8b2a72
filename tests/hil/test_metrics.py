"""eq. 43-45 and our two extra indices against hand-computed arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.data.metrics import (
    MetricsError,
    energy_nm,
    energy_per_s_nm,
    peak_error_mm,
    rmse_j_deg,
    rmse_x_mm,
    saturated_fraction,
)


def test_rmse_x_mm_eq43():
    # rows 3-4-0 mm and 0-0-0: squared norms 25 and 0 mm^2 -> mean 12.5
    e_x = np.array([[3e-3, 4e-3, 0.0], [0.0, 0.0, 0.0]])
    assert rmse_x_mm(e_x) == pytest.approx(math.sqrt(12.5))


def test_rmse_x_is_not_the_mean_of_axis_rmses():
    # sum over axes inside the root (eq. 43): a 1 mm error on each axis gives sqrt(3) mm
    assert rmse_x_mm(np.full((4, 3), 1e-3)) == pytest.approx(math.sqrt(3.0))


def test_rmse_j_deg_eq44():
    e1 = np.radians(np.array([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, 0.0]]))
    # per-row sums of squares: 9, 0, 9, 0 deg^2 -> mean 4.5
    assert rmse_j_deg(e1) == pytest.approx(math.sqrt(4.5))


def test_energy_eq45_and_per_second():
    tau = np.array([[1.0, -2.0, 0.5], [-0.5, 0.0, 3.0]])
    assert energy_nm(tau) == pytest.approx(7.0)
    assert energy_per_s_nm(tau, dt=1e-3) == pytest.approx(7.0 / 2e-3)


def test_peak_error_mm():
    e_x = np.array([[1e-3, 0, 0], [0, -3e-3, 4e-3], [2e-3, 2e-3, 0]])
    assert peak_error_mm(e_x) == pytest.approx(5.0)


def test_saturated_fraction_counts_cycles_with_any_joint_over_the_limit():
    tau = np.array([[23.0, 0, 0], [0, -23.5, 0], [24.0, 30.0, -40.0], [1.0, 2.0, 3.0]])
    # exactly at the limit is not saturated; rows 1 and 2 are
    assert saturated_fraction(tau, 23.0) == pytest.approx(0.5)


@pytest.mark.parametrize("fn", [rmse_x_mm, rmse_j_deg, energy_nm, peak_error_mm])
def test_bad_shapes_and_values(fn):
    with pytest.raises(MetricsError, match="N x 3"):
        fn(np.zeros((5, 2)))
    with pytest.raises(MetricsError, match="empty"):
        fn(np.zeros((0, 3)))
    with pytest.raises(MetricsError, match="non-finite"):
        fn(np.array([[np.nan, 0, 0]]))


def test_bad_scalars():
    with pytest.raises(MetricsError, match="limit_nm"):
        saturated_fraction(np.zeros((2, 3)), 0.0)
    with pytest.raises(MetricsError, match="dt"):
        energy_per_s_nm(np.zeros((2, 3)), -1.0)
