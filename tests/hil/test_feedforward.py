"""ModelFeedforward: a law plus the model torque at the reference (the vcan guest's realtime
runs at tens of ms use it: scripts/vcan-vm.sh). Its torque against eq. 41 computed
independently (M, C qd, G of hil.robot.model), and a whole lockstep run at a 50 ms period:
held with the inverse-dynamics feedforward, stopped without it."""

from __future__ import annotations

import numpy as np
import pytest

from hil.control import controllers
from hil.rig import rigconfig, runner
from hil.robot import model

P = model.DeltaParams()
Q_D = model.ik(P, [0.01, -0.02, -0.42])


def test_gravity_feedforward_adds_g_at_the_reference() -> None:
    law = controllers.make_controller("pd", kp=5.0, kd=0.1)
    alone = controllers.make_controller("pd", kp=5.0, kd=0.1)
    ff = controllers.ModelFeedforward(law, P, "gravity")
    q, qd, qd_d = Q_D + 0.01, np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.2, -0.1])
    for c in (ff, alone):
        c.reset(Q_D, qd_d, q, qd)
    for _ in range(3):
        want = alone.step(Q_D, qd_d, q, qd, 0.05).copy() + model.gravity(P, Q_D)
        np.testing.assert_allclose(ff.step(Q_D, qd_d, q, qd, 0.05), want, rtol=0, atol=1e-12)
    assert ff.diag is law.diag and ff.name == "pd+gravity"


def test_inverse_dynamics_feedforward_uses_the_backward_difference_of_qd_d() -> None:
    ff = controllers.ModelFeedforward(
        controllers.make_controller("pd", kp=0.0, kd=0.0), P, "inverse_dynamics"
    )
    dt = 0.02
    qd_0, qd_1 = np.array([0.0, 0.1, -0.1]), np.array([0.3, -0.2, 0.4])
    ff.reset(Q_D, qd_0, Q_D, qd_0)
    # first step: no previous reference, qdd_d = 0
    M, cqd, g = model.dynamics_terms(P, Q_D, qd_0)
    np.testing.assert_allclose(ff.step(Q_D, qd_0, Q_D, qd_0, dt), cqd + g, atol=1e-12)
    M, cqd, g = model.dynamics_terms(P, Q_D, qd_1)
    want = M @ ((qd_1 - qd_0) / dt) + cqd + g
    np.testing.assert_allclose(ff.step(Q_D, qd_1, Q_D, qd_0, dt), want, atol=1e-12)


def test_unknown_terms_and_compiled_loops_are_refused() -> None:
    law = controllers.make_controller("pd")
    with pytest.raises(controllers.GainError, match="feedforward"):
        controllers.ModelFeedforward(law, P, "coriolis")
    with pytest.raises(TypeError, match="Python loops"):
        controllers.ModelFeedforward(law, P).kernel_args()


def _run_at_50_ms(tmp_path, feedforward: str):
    period, j_min = 0.05, 0.018  # the smallest eigenvalue of M at the start pose [kg m2]
    kp, kd = 0.1 * j_min / period**2, 0.5 * j_min / period  # kp dt^2/J = 0.1, kd dt/J = 0.5
    cfg = rigconfig.build(
        {
            "rig": {"name": f"ff-{feedforward}", "target": "embedded"},
            "loop": {"mode": "lockstep", "period_s": period},
            "drives": {"period_s": period},
            "can": {"interface": "virtual", "channel": f"ff-{feedforward}"},
            "controller": {"kind": "pd", "feedforward": feedforward, "pd": {"kp": kp, "kd": kd}},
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
