import pytest

from drivers.busload import BusLoadError, check_fits, cycle_load, frame_bits
from drivers.layouts import PerDriveLayout, SharedTorqueLayout


def test_frame_bits_of_field_notes():
    assert frame_bits(0) == 55 and frame_bits(4) == 95 and frame_bits(8) == 135
    assert frame_bits(8, worst_case=False) == 111


def test_frame_bits_of_a_29_bit_id_frame():
    # 29-bit id: 67 + 8n bits, stuffing over 54 + 8n; the usual worst case of an 8-byte
    # extended frame is 160 bits.
    assert frame_bits(0, extended=True) == 80 and frame_bits(8, extended=True) == 160
    assert frame_bits(8, extended=True, worst_case=False) == 131


def test_design_figures_per_drive_and_shared():
    # DESIGN.md: SYNC + 3 x 8-byte TPDO + 3 x 4-byte RPDO ~ 75 %, shared torque RPDO ~ 58 %
    assert cycle_load(PerDriveLayout(sync_counter=False), 1_000_000, 1e-3).bits_worst == 55 + 3 * 135 + 3 * 95
    assert cycle_load(PerDriveLayout(sync_counter=False), 1_000_000, 1e-3).load_worst == pytest.approx(0.745)
    shared = cycle_load(SharedTorqueLayout(sync_counter=False), 1_000_000, 1e-3)
    assert shared.bits_worst == 55 + 3 * 135 + 115 and shared.load_worst == pytest.approx(0.575)


def test_layout_that_cannot_fit_is_refused_with_a_clear_message():
    load = cycle_load(PerDriveLayout(), 500_000, 1e-3)
    with pytest.raises(BusLoadError, match="shared torque"):
        check_fits(load)


def test_warning_above_80_percent():
    assert check_fits(cycle_load(PerDriveLayout(), 1_000_000, 1e-3)) is None
    assert "above 80%" in check_fits(cycle_load(PerDriveLayout(), 1_000_000, 0.9e-3))
