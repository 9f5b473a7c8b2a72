"""The control loop over the in-process SimIO: phases, record, and each safety reaction.

The same reactions are checked against the CAN emulator in tests/integration; here they run
in a fraction of a second so every branch of the loop is covered.
"""

import numpy as np
import pytest

from drivers import cia402
from hil.control import io as hio
from hil.control import plan, safety
from hil.control.clock import LockstepClock
from hil.control.laws import make_law
from hil.control.loop import ControlLoop, LoopOptions
from hil.control.safety import Reason
from hil.control.sim_io import SimIO
from hil.data.record import (
    RUN_STATE_APPROACH,
    RUN_STATE_DISABLE,
    RUN_STATE_ENABLE,
    RUN_STATE_STOPPING,
    RUN_STATE_TRACK,
    allocate,
)
from hil.robot import model, trajectory
from hil.robot.plant import DeltaPlant, PlantOptions

PERIOD = 1e-3
PARAMS = model.DeltaParams()


def make_loop(
    q0_offset=0.0, limits=None, kind="tvf_rise", accel_g=2.5, cycles=1, opts=None, clock=None, law=None
):
    traj = trajectory.PickAndPlace(PARAMS, accel_g, cycles=cycles, dwell_s=0.05)
    ref = traj.tabulate(PERIOD)
    plant = DeltaPlant(PARAMS, PlantOptions())
    q0 = ref.q_d[0] + q0_offset
    plant.reset(q0, np.zeros(3))
    io = SimIO(plant, PERIOD)
    rows = allocate(6000, len((law or make_law(kind)).diagnostics))
    committed = []
    loop = ControlLoop(
        io=io,
        clock=clock or LockstepClock(PERIOD),
        controller=law if law is not None else make_law(kind),
        params=PARAMS,
        limits=limits or safety.SafetyLimits(),
        options=opts or LoopOptions(mode="lockstep", settle_s=0.3, hold_s=0.1),
        rows=rows,
        commit=committed.append,
        plan_builder=lambda q: plan.build_plan(PARAMS, ref, q, PERIOD, settle_s=0.3, hold_s=0.1),
    )
    return loop, io, rows, committed


def test_completed_run_goes_through_every_phase_and_records_every_cycle():
    loop, _io, rows, committed = make_loop(q0_offset=0.05)
    res = loop.run()
    assert res.exit_code == 0 and res.end_reason == "completed", res.end_reason
    assert committed == list(range(res.cycles))  # every cycle, in order
    states = rows["run_state"][: res.cycles]
    seen = list(dict.fromkeys(states.tolist()))
    assert seen == [RUN_STATE_ENABLE, RUN_STATE_APPROACH, RUN_STATE_TRACK, 2, 3, RUN_STATE_DISABLE]
    track = rows[: res.cycles][states == RUN_STATE_TRACK]
    assert len(track) == len(loop.plan.q_d[loop.plan.track])
    rmse_mm = 1e3 * np.sqrt(np.mean(np.sum(track["e_x"] ** 2, axis=1)))
    assert 0.01 < rmse_mm < 5.0  # a controlled run, neither perfect nor lost
    # ramp down: torque goes to zero smoothly, never a step larger than the ramp slope allows
    tau = rows["tau_applied_nm"][: res.cycles]
    assert np.all(tau[states == RUN_STATE_DISABLE] == 0.0)
    ramp = tau[states == 3]
    assert np.abs(np.diff(ramp, axis=0)).max() < 0.2


def test_first_torque_is_zero_u0():
    loop, _io, rows, _ = make_loop(q0_offset=0.0)
    res = loop.run()
    first = np.flatnonzero(rows["run_state"][: res.cycles] != RUN_STATE_ENABLE)[0]
    assert np.allclose(rows["tau_cmd_nm"][first], 0.0)


@pytest.mark.parametrize("drive", [0, 2])
def test_feedback_loss_leads_to_immediate_stop_within_the_threshold(drive):
    limits = safety.SafetyLimits(feedback_loss_cycles=3)
    loop, io, rows, _ = make_loop(limits=limits)

    def begin(k):
        if k == 800:
            io.drop(drive, 50)

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.stop_flags & Reason.FEEDBACK_LOSS and res.stop_category == 0
    assert res.exit_code == safety.EXIT_IMMEDIATE_STOP
    first_disable = np.flatnonzero(rows["run_state"][: res.cycles] == RUN_STATE_DISABLE)[0]
    assert first_disable == 800 + 3 - 1  # the 3rd missing sample stops it
    assert np.all(rows["tau_applied_nm"][first_disable : res.cycles] == 0.0)


def test_isolated_losses_below_threshold_do_not_stop():
    loop, io, _rows, _ = make_loop(limits=safety.SafetyLimits(feedback_loss_cycles=3))

    def begin(k):
        if k in (700, 900, 1100):
            io.drop(1, 2)

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.exit_code == 0, res.end_reason
    assert res.counters["stale_samples"] == 6


def test_tracking_error_limit_leads_to_controlled_stop_then_disable():
    limits = safety.SafetyLimits(tracking_error_limit_rad=0.002)
    loop, _io, rows, _ = make_loop(limits=limits, accel_g=5.0)
    res = loop.run()
    assert res.stop_flags & Reason.TRACKING_ERROR and res.stop_category == 1
    assert res.exit_code == safety.EXIT_CONTROLLED_STOP
    states = rows["run_state"][: res.cycles]
    assert RUN_STATE_STOPPING in states and states[-1] == RUN_STATE_DISABLE
    stop = rows[: res.cycles][states == RUN_STATE_STOPPING]
    # the hold law brings the robot to rest: speed at the end of the stop is small
    assert np.abs(stop["qd"][-1]).max() < np.abs(stop["qd"][0]).max() + 1e-9
    assert "tracking error" in res.end_reason


def test_drive_fault_event_stops_at_once():
    loop, io, rows, _ = make_loop()

    def begin(k):
        if k == 600:
            io.inject(Reason.DRIVE_FAULT, "EMCY 0x2310 overcurrent", node=2, fault_drive=1)

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.stop_flags & Reason.DRIVE_FAULT and res.stop_category == 0
    assert np.flatnonzero(rows["run_state"][: res.cycles] == RUN_STATE_DISABLE)[0] == 600
    assert "overcurrent" in res.end_reason


def test_non_finite_feedback_stops_at_once():
    loop, io, _rows, _ = make_loop()

    def begin(k):
        if k == 650:
            io.nan_feedback(1)

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.stop_flags & Reason.NON_FINITE_FEEDBACK and res.stop_category == 0


def test_operator_stop_is_controlled_and_exit_130():
    loop, io, rows, _ = make_loop()

    def begin(k):
        if k == 900:
            loop.request_stop("SIGTERM")

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.stop_flags == Reason.OPERATOR_STOP and res.stop_category == 1
    assert res.exit_code == safety.EXIT_OPERATOR_STOP
    tau = rows["tau_applied_nm"][: res.cycles]
    assert np.abs(np.diff(tau[890:], axis=0)).max() < 1.0  # no torque step on the way down


def test_joint_range_violation_is_a_controlled_stop():
    loop, _io, _rows, _ = make_loop(limits=safety.SafetyLimits(joint_max_rad=0.3))
    res = loop.run()
    assert res.stop_flags & Reason.JOINT_RANGE


def test_a_drive_that_never_answers_ends_at_the_enable_timeout():
    opts = LoopOptions(mode="lockstep", settle_s=0.3, hold_s=0.1, enable_timeout_s=0.05)
    loop, io, rows, _ = make_loop(opts=opts)
    io.drop(2, 10**6)
    io.force_statusword(2, hio.SW_NOT_READY_TO_SWITCH_ON)
    res = loop.run()
    assert res.stop_flags & Reason.DRIVE_DISABLED and not res.stop_flags & Reason.FEEDBACK_LOSS
    assert res.stop_category == 0 and res.exit_code == safety.EXIT_IMMEDIATE_STOP
    assert np.all(rows["run_state"][: res.cycles] != RUN_STATE_TRACK)
    assert "not in Operation enabled after 50 cycles" in res.end_reason


def test_encoder_glitch_beyond_plausibility_stops_at_once():
    loop, io, rows, _ = make_loop()

    def begin(k):
        if k == 750:
            io.glitch(1, 0.05)  # a 2.9 deg spike in one sample

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.stop_flags & Reason.IMPLAUSIBLE_FEEDBACK and res.stop_category == 0
    assert np.flatnonzero(rows["run_state"][: res.cycles] == RUN_STATE_DISABLE)[0] == 750


def test_small_glitch_within_plausibility_is_tolerated():
    loop, io, _rows, _ = make_loop()

    def begin(k):
        if k == 750:
            io.glitch(1, 0.002)

    io.set_cycle_hook(begin)
    assert loop.run().exit_code == 0


def test_feedback_loss_while_disabling_at_the_end_of_a_completed_run_is_not_a_stop():
    loop, io, _rows, _ = make_loop()
    lost = []

    def begin(k):
        if loop.state == RUN_STATE_DISABLE and not lost:
            lost.append(k)
            io.drop(0, 50)  # torque is already zero: the run has completed

    io.set_cycle_hook(begin)
    res = loop.run()
    assert lost and res.exit_code == 0 and res.end_reason.startswith("completed"), res.end_reason


def test_feedback_loss_during_a_controlled_stop_escalates_and_says_why():
    loop, io, _rows, _ = make_loop()

    def begin(k):
        if k == 900:
            loop.request_stop("SIGTERM received")
        if k == 950:
            io.drop(0, 50)

    io.set_cycle_hook(begin)
    res = loop.run()
    assert (
        res.stop_category == 0
        and res.stop_flags & Reason.OPERATOR_STOP
        and res.stop_flags & Reason.FEEDBACK_LOSS
    )
    assert res.exit_code == safety.EXIT_IMMEDIATE_STOP
    assert "[SIGTERM received], then torque off: [cycle 952: no fresh feedback from drive 0" in res.end_reason


class _LateClock(LockstepClock):
    """Realtime-mode stand-in: every 3rd cycle wakes 400 us after its deadline."""

    def wait_next(self):
        deadline, _ = super().wait_next()
        late = 400_000 if self.cycles % 3 == 0 else 0
        return deadline + late, late


def test_realtime_read_budget_counts_from_the_deadline_not_the_wake_up():
    budget_s = 0.6e-3
    clock = _LateClock(PERIOD)
    loop, io, rows, _ = make_loop(
        opts=LoopOptions(mode="realtime", read_budget_s=budget_s, settle_s=0.3, hold_s=0.1), clock=clock
    )
    seen = []
    read = io.read

    def spy(deadline_ns, fb):
        seen.append((clock.deadline_ns - clock.period_ns, deadline_ns))  # this cycle's deadline
        read(deadline_ns, fb)

    io.read = spy
    result = loop.run()
    assert result.end_reason == "completed"
    assert np.count_nonzero(rows["lateness_s"][: result.cycles] > 0) >= result.cycles // 3
    # A late wake-up shortens the wait: the read ends at deadline + budget all the same.
    assert [r for _, r in seen] == [d + round(budget_s * 1e9) for d, _ in seen]


@pytest.mark.parametrize(
    ("word", "state"),
    [
        (hio.SW_NOT_READY_TO_SWITCH_ON, cia402.State.NOT_READY_TO_SWITCH_ON),
        (hio.SW_SWITCH_ON_DISABLED, cia402.State.SWITCH_ON_DISABLED),
        (hio.SW_READY_TO_SWITCH_ON, cia402.State.READY_TO_SWITCH_ON),
        (hio.SW_SWITCHED_ON, cia402.State.SWITCHED_ON),
        (hio.SW_OPERATION_ENABLED, cia402.State.OPERATION_ENABLED),
        (hio.SW_QUICK_STOP_ACTIVE, cia402.State.QUICK_STOP_ACTIVE),
        (hio.SW_FAULT, cia402.State.FAULT),
    ],
)
def test_statuswords_of_the_simulations_are_the_cia402_table_s(word, state):
    assert cia402.decode_state(word) is state
    powered = (
        0 if state is cia402.State.NOT_READY_TO_SWITCH_ON else cia402.SW_VOLTAGE_ENABLED | cia402.SW_REMOTE
    )
    assert word == cia402.STATUSWORD_OF_STATE[state] | powered


def test_a_drive_that_leaves_operation_enabled_without_emcy_is_an_immediate_stop():
    loop, io, rows, _ = make_loop()

    def begin(k):
        if k == 700:
            io.force_statusword(1, hio.SW_SWITCHED_ON)  # disable operation, no EMCY

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.stop_flags == Reason.DRIVE_DISABLED and res.stop_category == 0, res.end_reason
    states = rows["run_state"][: res.cycles]
    assert np.flatnonzero(states == RUN_STATE_DISABLE)[0] == 700
    assert np.all(rows["tau_applied_nm"][700 : res.cycles] == 0.0)
    sw = [hio.SW_OPERATION_ENABLED, hio.SW_SWITCHED_ON, hio.SW_OPERATION_ENABLED]
    assert f"[cycle 700: a drive left Operation enabled (statusword {sw})]" in res.end_reason


def test_a_drive_lost_during_a_controlled_stop_escalates_to_torque_off_in_that_cycle():
    loop, io, rows, _ = make_loop()

    def begin(k):
        if k == 900:
            loop.request_stop("operator")
        if k == 1000:
            io.force_statusword(0, hio.SW_SWITCH_ON_DISABLED)

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.stop_category == 0 and res.stop_flags == Reason.OPERATOR_STOP | Reason.DRIVE_DISABLED
    states = rows["run_state"][: res.cycles]
    assert np.all(states[900:1000] == RUN_STATE_STOPPING) and np.all(states[1000:] == RUN_STATE_DISABLE)
    assert np.abs(rows["tau_applied_nm"][900:1000]).max() > 0.1  # holding, until the drive is gone
    assert np.all(rows["tau_applied_nm"][1000 : res.cycles] == 0.0)
    assert "[operator], then torque off: [cycle 1000: a drive left Operation enabled" in res.end_reason


def test_a_released_drive_walks_to_operation_enabled_and_the_run_completes():
    loop, io, rows, _ = make_loop()
    io.force_statusword(0, hio.SW_SWITCH_ON_DISABLED)

    def begin(k):
        if k == 10:
            io.release(0)

    io.set_cycle_hook(begin)
    res = loop.run()
    assert res.exit_code == 0, res.end_reason
    # Released in cycle 10, the drive takes one transition per cycle (ready, switched on,
    # enabled) and reports Operation enabled in cycle 13, where the plan starts.
    assert np.flatnonzero(rows["run_state"][: res.cycles] != RUN_STATE_ENABLE)[0] == 13
    assert rows["statusword"][12].tolist() == [hio.SW_SWITCHED_ON] + 2 * [hio.SW_OPERATION_ENABLED]


def test_a_late_sample_is_the_plant_moved_on_by_the_extra_time():
    q0 = trajectory.PickAndPlace(PARAMS, 2.5, cycles=1).tabulate(PERIOD).q_d[0]
    qd0 = np.array([0.5, -0.3, 0.2])
    plant, twin = DeltaPlant(PARAMS, PlantOptions()), DeltaPlant(PARAMS, PlantOptions())
    plant.reset(q0, qd0)
    twin.reset(q0, qd0)
    io = SimIO(plant, PERIOD)
    fb = hio.Feedback()
    io.begin_cycle()  # cycle 0: no torque yet
    io.sample_late(4e-3)  # as from the cycle hook: the robot moved on before the sample
    io.read(0, fb)
    q, qd = np.zeros(3), np.zeros(3)
    twin.measure(q, qd)  # the same draws of the sampling as the SimIO's plant
    twin.advance(np.zeros(3), 4e-3)
    twin.measure(q, qd)
    np.testing.assert_array_equal(fb.q, q)
    np.testing.assert_array_equal(fb.qd, qd)
    assert np.abs(fb.q - q0).max() > 1e-3  # it did move
