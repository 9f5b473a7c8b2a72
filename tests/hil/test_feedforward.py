"""ModelFeedforward: a law plus the model torque at the reference (the vcan guest's realtime
runs at tens of ms use it: scripts/vcan-vm.sh). Its torque against eq. 41 computed
independently (M, C qd, G of hil.robot.model), and a whole lockstep run at a 50 ms period:
held with the inverse-dynamics feedforward, stopped without it."""

from __future__ import annotations

import numpy as np
import pytest

from hil.control.laws import GainError, make_law
from hil.control.laws.feedforward import ModelFeedforward
from hil.rig import rigconfig, runner
from hil.robot import model

P = model.DeltaParams()
Q_D = model.ik(P, [0.01, -0.02, -0.42])
Z = np.zeros(3)


def test_gravity_feedforward_adds_g_at_the_reference() -> None:
    law = make_law("pd", kp=5.0, kd=0.1)
    alone = make_law("pd", kp=5.0, kd=0.1)
    ff = ModelFeedforward(law, "gravity", params=P)
    q, qd, qd_d = Q_D + 0.01, np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.2, -0.1])
    for c in (ff, alone):
        c.reset(0.0, Q_D, qd_d, Z, q, qd)
    for _ in range(3):
        alone.step(0.0, Q_D, qd_d, Z, q, qd, 0.05)
        ff.step(0.0, Q_D, qd_d, Z, q, qd, 0.05)
        want = alone.tau + model.gravity(P, Q_D)
        np.testing.assert_allclose(ff.tau, want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ff.diag[-1], model.gravity(P, Q_D), atol=1e-12)  # tau_ff
        np.testing.assert_array_equal(ff.diag[:-1], alone.diag)  # the inner law's diagnostics
    assert ff.name == "pd+gravity" and ff.diagnostic_names() == ("e1dot", "tau_ff")


def test_inverse_dynamics_feedforward_uses_the_references_acceleration() -> None:
    ff = ModelFeedforward(make_law("pd", kp=0.0, kd=0.0), "inverse_dynamics", params=P)
    qd_d, qdd_d = np.array([0.3, -0.2, 0.4]), np.array([2.0, -1.0, 0.5])
    ff.reset(0.0, Q_D, qd_d, qdd_d, Q_D, qd_d)
    ff.step(0.0, Q_D, qd_d, qdd_d, Q_D, qd_d, 0.02)
    M, cqd, g = model.dynamics_terms(P, Q_D, qd_d)
    np.testing.assert_allclose(ff.tau, M @ qdd_d + cqd + g, atol=1e-12)  # eq. 41 at the reference


def test_unknown_terms_are_refused_and_the_wrapper_has_no_compiled_form() -> None:
    law = make_law("pd")
    with pytest.raises(GainError, match="feedforward"):
        ModelFeedforward(law, "coriolis")
    assert ModelFeedforward(law).kernels is None  # the direct loop runs it in Python


def _run_at_50_ms(tmp_path, feedforward: str):
    period, j_min = 0.05, 0.018  # the smallest eigenvalue of M at the start pose [kg m2]
    kp, kd = 0.1 * j_min / period**2, 0.5 * j_min / period  # kp dt^2/J = 0.1, kd dt/J = 0.5
    cfg = rigconfig.build(
        {
            "rig": {"name": f"ff-{feedforward}", "target": "embedded"},
            "loop": {"mode": "lockstep", "period_s": period},
            "drives": {"period_s": period},
            "can": {"interface": "virtual", "channel": f"ff-{feedforward}"},
            "controller": {"kind": "pd", "feedforward": feedforward, "gains": {"kp": kp, "kd": kd}},
            "safety": {"hold_kp_nm_rad": kp, "hold_kd_nm_s_rad": kd},
            "trajectory": {"accel_g": 0.1, "cycles": 1},
            "telemetry": {"enabled": False},
        }
    )
    return runner.run_rig(cfg, out_dir=tmp_path, log=lambda s: None, install_signals=False)


def test_a_50_ms_loop_holds_the_robot_with_the_feedforward_and_not_without(tmp_path) -> None:
    held = _run_at_50_ms(tmp_path, "inverse_dynamics")
    assert held.result.exit_code == 0, held.result.end_reason
    assert held.summary["rmse_j_deg"] < 5.0
    # the same soft gains alone: gravity and the reference's inertia pull the joints off
    sagged = _run_at_50_ms(tmp_path, "none")
    assert sagged.result.exit_code != 0
    assert "tracking_error" in sagged.result.end_reason
