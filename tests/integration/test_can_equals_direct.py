"""The closed loop over CAN in lockstep (master, CANopen PDOs on a python-can virtual bus,
emulated CiA 402 drives, plant) reproduces the direct loop of hil.science.sim sample for sample.

The only difference allowed is the wire's: torques travel as INTEGER16 per mille of the
rated torque (0.01 N m here), so the direct loop is run with that quantum, and the torque
the CAN record holds (before the wire) differs from the one the plant got by at most half
a quantum. Position and velocity travel as encoder increments in both loops.
"""

import numpy as np
import pytest

from hil.control import plan as planmod
from hil.control.laws import make_law
from hil.data import runlog
from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_TRACK
from hil.rig import rigconfig
from hil.rig import runner as rig
from hil.robot.trajectory import Reference
from hil.science import sim

TORQUE_QUANTUM_NM = 10_000 * 1e-6  # rated torque 0x6076 = 10 000 mN m, 1 per mille


def run_both(vchannel, tmp_path, layout, kind, accel_g=5.0, payload_kg=0.0):
    cfg = rigconfig.build(
        {
            "loop": {"mode": "lockstep", "settle_s": 0.3, "hold_s": 0.1},
            "trajectory": {"cycles": 1, "accel_g": accel_g},
            "emulator": {"payload_kg": payload_kg},
            "telemetry": {"enabled": False},
            "can": {"interface": "virtual", "channel": vchannel},
            "drives": {"layout": layout, "rated_torque_mnm": 10_000},
            "controller": {"kind": kind},
        }
    )
    out = rig.run_rig(cfg, out_dir=tmp_path, run_id="can", log=lambda s: None, install_signals=False)
    assert out.result.exit_code == 0, out.result.end_reason
    rec, _ = runlog.read_run(out.record_path)
    can = rec[np.isin(rec["run_state"], (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD))]

    ref = rig.reference_for(cfg)
    plan = planmod.build_plan(cfg.robot, ref, ref.q_d[0], 1e-3, settle_s=0.3, hold_s=0.1)
    assert plan.track_start == round(0.3 / 1e-3)  # the emulator starts at the first pose: no approach
    xd_unused = np.zeros_like(plan.x_d)
    direct_ref = Reference(
        t=np.arange(plan.n) * 1e-3,
        x_d=plan.x_d,
        xd_d=xd_unused,
        xdd_d=xd_unused,
        q_d=plan.q_d,
        qd_d=plan.qd_d,
        qdd_d=plan.qdd_d,
        dt_s=1e-3,
    )
    direct = sim.simulate(
        cfg.robot.with_payload(payload_kg),  # the plant carries the payload, the controller knows nothing
        direct_ref,
        make_law(kind),
        cfg.emulator.plant,
        sim_options=sim.SimOptions(torque_quantum_nm=TORQUE_QUANTUM_NM),
        run_state=plan.run_state,
    )
    return can, direct, plan


@pytest.mark.parametrize(
    ("kind", "accel_g", "payload_kg"),
    [("tvf_rise", 5.0, 0.0), ("rise", 5.0, 0.0), ("tvf_rise", 7.5, 0.225)],  # the last: scenario 2
)
def test_lockstep_over_can_equals_the_direct_loop(vchannel, tmp_path, kind, accel_g, payload_kg):
    can, direct, plan = run_both(vchannel, tmp_path, "per_drive", kind, accel_g, payload_kg)
    assert len(can) == len(direct) == plan.n
    for name in ("q", "qd", "e1", "diag", "tau_cmd_nm", "e_x"):  # diag: every diagnostic of the law
        np.testing.assert_array_equal(can[name], direct[name], err_msg=name)
    dtau = np.abs(can["tau_applied_nm"] - direct["tau_applied_nm"])
    assert dtau.max() <= TORQUE_QUANTUM_NM / 2 + 1e-12
    assert dtau.max() > 0  # the wire really quantises (the comparison is not vacuous)


def test_shared_torque_layout_differs_only_by_the_enable_timing(vchannel, tmp_path):
    """With the shared torque RPDO the controlword travels in an event RPDO that the drives
    act on at once, so they reach Operation enabled (and release the brakes) one period
    before the master sees it: the robot falls for 1 ms before the first controlled cycle.
    The runs then differ by that start transient only."""
    can, direct, plan = run_both(vchannel, tmp_path, "shared_torque", "tvf_rise")
    assert len(can) == len(direct)
    track = plan.run_state == RUN_STATE_TRACK
    rmse = [1e3 * np.sqrt(np.mean(np.sum(r["e_x"][track] ** 2, axis=1))) for r in (can, direct)]
    assert rmse[0] == pytest.approx(rmse[1], rel=0.01)
    assert np.abs(can["q"][0] - direct["q"][0]).max() < 1e-3  # the 1 ms of free fall
