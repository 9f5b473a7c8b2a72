"""The direct closed loop: the CiA 402 timing pattern, determinism, record content, errors."""

from __future__ import annotations

import numpy as np
import pytest

from hil.control.laws import make_law
from hil.data.record import RUN_STATE_HOLD, RUN_STATE_TRACK, cycle_dtype, diag_field
from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.plant import DeltaPlant, PlantOptions
from hil.robot.trajectory import PickAndPlace
from hil.science.sim import SimError, SimInputError, SimOptions, hold_then, simulate, warmup

PARAMS = DeltaParams()
NOISY = PlantOptions(position_noise_counts=3.0, velocity_noise_counts_s=2000.0, seed=42)


@pytest.fixture(scope="module", autouse=True)
def _warm():
    warmup()


@pytest.fixture(scope="module")
def ref():
    return PickAndPlace(PARAMS, 2.5, cycles=1, dwell_s=0.05).tabulate(1e-3)


def test_same_inputs_same_record_bit_for_bit(ref):
    a = simulate(PARAMS, ref, make_law("tvf_rise"), NOISY)
    b = simulate(PARAMS, ref, make_law("tvf_rise"), NOISY)
    assert a.dtype == cycle_dtype(4) and a.shape == (len(ref),)
    assert a.tobytes() == b.tobytes()
    c = simulate(PARAMS, ref, make_law("tvf_rise"), PlantOptions(position_noise_counts=3.0, seed=43))
    assert not np.array_equal(a["q"], c["q"])  # the seed matters


def _replay(ref, tau_over_period: np.ndarray, options: PlantOptions) -> np.ndarray:
    """An independent plant driven by a given torque per period; returns its samples."""
    plant = DeltaPlant(PARAMS, options)
    plant.reset(ref.q_d[0])
    q, qd = np.zeros(3), np.zeros(3)
    out = np.zeros((len(ref), 3))
    for k in range(len(ref)):
        plant.measure(q, qd)
        out[k] = q
        plant.advance(np.ascontiguousarray(tau_over_period[k]), ref.dt_s)
    return out


def test_torque_of_cycle_k_acts_over_the_next_period(ref):
    rec = simulate(PARAMS, ref, make_law("rise"), NOISY)
    sent = rec["tau_applied_nm"]
    delayed = np.vstack([np.zeros((1, 3)), sent[:-1]])  # zero until the first RPDO
    np.testing.assert_array_equal(_replay(ref, delayed, NOISY), rec["q"])
    # the same replay without the delay gives another trajectory: the check can fail
    assert not np.array_equal(_replay(ref, sent, NOISY), rec["q"])


def test_record_contents(ref):
    ref_h, states = hold_then(ref, 0.1)
    law = make_law("tvf_rise")
    rec = simulate(PARAMS, ref_h, law, NOISY, run_state=states)
    n = len(ref_h)
    assert n == len(ref) + 100
    np.testing.assert_array_equal(rec["cycle"], np.arange(n))
    np.testing.assert_allclose(rec["t_s"], np.arange(n) * 1e-3, atol=1e-12)
    assert (rec["run_state"][:100] == RUN_STATE_HOLD).all() and (
        rec["run_state"][100:] == RUN_STATE_TRACK
    ).all()
    np.testing.assert_array_equal(rec["q_d"], ref_h.q_d)
    np.testing.assert_array_equal(rec["e1"], rec["q_d"] - rec["q"])  # eq. 42, measured q
    for k in (0, 137, n // 2, n - 1):
        np.testing.assert_allclose(rec["x"][k], model.fk(PARAMS, rec["q"][k]), atol=1e-12)
    np.testing.assert_allclose(rec["e_x"], rec["x_d"] - rec["x"], atol=1e-15)
    np.testing.assert_array_equal(rec["tau_cmd_nm"][0], 0.0)  # u(0) = 0
    assert (diag_field(rec, law.diagnostics, "gain_ks") > 1.0).all()
    assert np.isfinite(diag_field(rec, law.diagnostics, "gain_alpha")).all()
    assert (rec["period_s"] == 1e-3).all() and (rec["fresh_mask"] == 0b111).all()
    # the hold holds: start-point reference, and the robot stays within a fraction of a mm
    assert np.abs(rec["e_x"][:100]).max() < 1e-3


def test_wire_quantisation_and_clip(ref):
    quantum, limit = 0.01, 3.0
    rec = simulate(
        PARAMS,
        ref,
        make_law("rise"),
        sim_options=SimOptions(torque_quantum_nm=quantum, torque_limit_nm=limit),
    )
    sent, cmd = rec["tau_applied_nm"], rec["tau_cmd_nm"]
    steps = sent / quantum
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert np.abs(sent).max() <= limit + 1e-12
    assert (np.abs(cmd) > limit).any()  # the clip was exercised
    np.testing.assert_array_less(np.abs(sent - np.clip(cmd, -limit, limit)), quantum / 2 + 1e-12)


def test_quantised_loop_stays_close_to_the_exact_one(ref):
    exact = simulate(PARAMS, ref, make_law("tvf_rise"))
    quant = simulate(PARAMS, ref, make_law("tvf_rise"), sim_options=SimOptions(torque_quantum_nm=0.01))
    assert not np.array_equal(exact["q"], quant["q"])
    assert np.abs(exact["e_x"] - quant["e_x"]).max() < 5e-5  # 0.05 mm


def test_both_laws_track_the_path(ref):
    for kind in ("rise", "tvf_rise"):
        rec = simulate(PARAMS, ref, make_law(kind), NOISY)
        err = np.linalg.norm(rec["e_x"], axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.01 * 0.20  # below 1 % of the 0.20 m path length


def test_unstable_loop_raises_with_partial_record(ref):
    with pytest.raises(SimError) as info:
        simulate(PARAMS, ref, make_law("pd", kp=2e5, kd=5.0))
    exc = info.value
    assert 0 < exc.cycle < len(ref)
    assert exc.record.shape == (exc.cycle,) and exc.record.dtype == cycle_dtype(1)
    assert "cycle" in str(exc)


def test_bad_inputs(ref):
    with pytest.raises(SimInputError, match="Reference"):
        simulate(PARAMS, "path", make_law("rise"))
    with pytest.raises(SimInputError, match="Law"):
        simulate(PARAMS, ref, object())
    with pytest.raises(SimInputError, match="run_state"):
        simulate(PARAMS, ref, make_law("rise"), run_state=np.zeros(3))
    with pytest.raises(SimInputError, match="torque_quantum_nm"):
        SimOptions(torque_quantum_nm=-1.0)
    with pytest.raises(SimInputError, match="hold_s"):
        hold_then(ref, -0.1)


def _python_loop(law):
    """The same law's compiled steps called from Python, in a subclass without `kernels`:
    `simulate` then runs its per-cycle Python loop, the reference the fused kernel is checked
    against (the same arithmetic, so bit for bit)."""
    base = type(law)

    class Stepped(base):
        kernels = None

        def reset(self, t, q_d, qd_d, qdd_d, q, qd):
            base.kernels.reset(self.kernel_params(), self.kernel_state(), t, q_d, qd_d, qdd_d, q, qd)

        def step(self, t, q_d, qd_d, qdd_d, q, qd, dt):
            p, st = self.kernel_params(), self.kernel_state()
            base.kernels.step(p, st, t, q_d, qd_d, qdd_d, q, qd, dt, self.tau, self.diag)

    return Stepped(law.gains)


@pytest.mark.parametrize("kind", ["rise", "tvf_rise", "pd"])
def test_fused_loop_equals_the_python_loop_bit_for_bit(ref, kind):
    # A 4.5 s hold first: more than 4096 measurements, so the noise crosses a refill block.
    long_ref, states = hold_then(ref, 4.5)
    assert len(long_ref) > 4096
    so = SimOptions(torque_quantum_nm=0.023)
    fused_ctl, py_ctl = make_law(kind), _python_loop(make_law(kind))
    a = simulate(PARAMS, long_ref, fused_ctl, NOISY, sim_options=so, run_state=states)
    b = simulate(PARAMS, long_ref, py_ctl, NOISY, sim_options=so, run_state=states)
    assert a.tobytes() == b.tobytes()
    assert fused_ctl.kernel_state().tobytes() == py_ctl.kernel_state().tobytes()  # the objects end alike
    np.testing.assert_array_equal(fused_ctl.diag, py_ctl.diag)


def test_fused_loop_fails_where_the_python_loop_fails(ref):
    errs = []
    for ctl in (make_law("pd", kp=2e5, kd=5.0), _python_loop(make_law("pd", kp=2e5, kd=5.0))):
        with pytest.raises(SimError) as info:
            simulate(PARAMS, ref, ctl, NOISY)
        errs.append(info.value)
    assert errs[0].cycle == errs[1].cycle and str(errs[0]) == str(errs[1])
    assert errs[0].record.tobytes() == errs[1].record.tobytes()


@pytest.mark.parametrize("extra", [1, 2])
def test_extra_transport_delay_holds_each_torque_later(ref, extra):
    rec = simulate(PARAMS, ref, make_law("rise"), NOISY, sim_options=SimOptions(extra_delay_cycles=extra))
    sent = rec["tau_applied_nm"]
    delayed = np.vstack([np.zeros((1 + extra, 3)), sent[: -1 - extra]])
    np.testing.assert_array_equal(_replay(ref, delayed, NOISY), rec["q"])
    one = np.vstack([np.zeros((1, 3)), sent[:-1]])  # the loop's own delay only: not this run
    assert not np.array_equal(_replay(ref, one, NOISY), rec["q"])


def test_extra_delay_needs_a_kernel_law_and_a_valid_count(ref):
    with pytest.raises(SimInputError, match="extra_delay_cycles"):
        SimOptions(extra_delay_cycles=-1)
    with pytest.raises(SimInputError, match="extra_delay_cycles"):
        SimOptions(extra_delay_cycles=1.5)
    with pytest.raises(SimInputError, match="extra_delay_cycles needs"):
        simulate(PARAMS, ref, _python_loop(make_law("rise")), sim_options=SimOptions(extra_delay_cycles=1))
