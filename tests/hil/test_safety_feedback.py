"""The safety supervisor: its checks and its reactions, through its public methods.

SafetySupervisor.check_feedback (a numba kernel) is held against the same checks written in
plain Python, an independent reference: random sample streams with lost samples, glitches,
speed spikes, NaN, out-of-range joints and poses give the same flags, the same notes in the
same order and the same counters, cycle by cycle. Then the per-cycle checks of timing and
drive states, the choice of the stop category and its escalation, and the stop law."""

import math

import numpy as np
import pytest

from hil.control import safety
from hil.control.safety import SafetyLimits, SafetySupervisor
from hil.robot import model

_STALE = int(safety.Reason.FEEDBACK_STALE)
_LOSS = int(safety.Reason.FEEDBACK_LOSS)
_IMPLAUSIBLE = int(safety.Reason.IMPLAUSIBLE_FEEDBACK)
_NON_FINITE = int(safety.Reason.NON_FINITE_FEEDBACK)
_JOINT_RANGE = int(safety.Reason.JOINT_RANGE)
_WORKSPACE = int(safety.Reason.WORKSPACE)


class Reference:
    """The feedback checks in plain Python."""

    def __init__(self, lim: SafetyLimits, n: int = 3) -> None:
        self.lim, self.n = lim, n
        self.stale, self.armed = [0] * n, [False] * n
        self.q_prev, self.qd_prev, self.prev_ok, self.since = [0.0] * n, [0.0] * n, [False] * n, [0.0] * n
        self.stale_samples = 0
        self.notes: list[str] = []

    def check(self, k, q, qd, x, fresh_mask, dt):
        lim, flags = self.lim, 0
        qs = tuple(float(v) for v in q)
        qds = tuple(float(v) for v in qd)
        for i in range(self.n):
            self.since[i] += dt
            if fresh_mask & (1 << i):
                self.stale[i] = 0
                self.armed[i] = True
                qi, qdi = qs[i], qds[i]
                if self.prev_ok[i]:
                    span = self.since[i]
                    pred = self.q_prev[i] + 0.5 * span * (self.qd_prev[i] + qdi)
                    tol = lim.max_sample_jump_rad + 0.5 * lim.max_accel_rad_s2 * span * span
                    if abs(qi - pred) > tol or abs(qdi) > lim.max_speed_rad_s:
                        flags |= _IMPLAUSIBLE
                        self.notes.append(
                            f"cycle {k}: implausible sample of drive {i}: q {qi:.5f} rad where "
                            f"{pred:.5f} was expected, qd {qdi:.3f} rad/s"
                        )
                self.q_prev[i], self.qd_prev[i], self.prev_ok[i], self.since[i] = qi, qdi, True, 0.0
            elif self.armed[i]:
                self.stale[i] += 1
                self.stale_samples += 1
                flags |= _STALE
                if self.stale[i] >= lim.feedback_loss_cycles:
                    flags |= _LOSS
                    self.notes.append(
                        f"cycle {k}: no fresh feedback from drive {i} for {self.stale[i]} cycles"
                    )
        if not all(math.isfinite(v) for v in qs + qds):
            self.notes.append(f"cycle {k}: non-finite measurement")
            return flags | _NON_FINITE
        if min(qs) < lim.joint_min_rad or max(qs) > lim.joint_max_rad:
            flags |= _JOINT_RANGE
            self.notes.append(f"cycle {k}: joint range: q = {[round(v, 4) for v in qs]} rad")
        x0, x1, x2 = (float(v) for v in x)
        if math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2):
            if math.hypot(x0, x1) > lim.workspace_radius_m or not (
                lim.workspace_z_min_m <= x2 <= lim.workspace_z_max_m
            ):
                flags |= _WORKSPACE
                self.notes.append(f"cycle {k}: workspace: x = {[round(v, 4) for v in (x0, x1, x2)]} m")
        else:
            flags |= _WORKSPACE
            self.notes.append(f"cycle {k}: workspace: forward kinematics has no solution")
        return flags


def _stream(rng: np.random.Generator, n_cycles: int):
    q = np.array([0.3, 0.4, 0.5])
    qd = np.zeros(3)
    for k in range(n_cycles):
        dt = 1e-3 if rng.random() > 0.05 else rng.uniform(1e-3, 8e-3)  # late cycles
        qd = qd + rng.normal(0.0, 0.5, 3)
        q = q + dt * qd
        qm, qdm = q.copy(), qd.copy()
        x = np.array([0.0, 0.05, -0.4])
        event = rng.random()
        if event < 0.02:
            qm[rng.integers(3)] += rng.choice([1e-3, 0.05])  # glitch, small or not
        elif event < 0.03:
            qdm[rng.integers(3)] = 100.0  # speed spike
        elif event < 0.035:
            (qm if rng.random() < 0.5 else qdm)[rng.integers(3)] = rng.choice([np.nan, np.inf])
        elif event < 0.045:
            qm[rng.integers(3)] = rng.choice([-1.0, 2.0])  # out of the joint range
        elif event < 0.06:
            x = rng.choice([np.array([0.4, 0.0, -0.4]), np.array([0.0, 0.0, -0.1]), np.full(3, np.nan)])
        fresh = int(rng.integers(0, 8)) if rng.random() < 0.15 else 7
        yield k, qm, qdm, x, fresh, dt


@pytest.mark.parametrize("seed", range(6))
def test_kernel_matches_the_python_reference_cycle_by_cycle(seed):
    lim = SafetyLimits(feedback_loss_cycles=2 + seed % 3)
    sup, ref = SafetySupervisor(lim), Reference(lim)
    notes = []
    seen = 0
    for k, q, qd, x, fresh, dt in _stream(np.random.default_rng(seed), 3000):
        note_before = sup.last_note
        got = sup.check_feedback(k, q, qd, x, fresh, dt)
        n_before = len(ref.notes)
        want = ref.check(k, q, qd, x, fresh, dt)
        assert got == want, f"cycle {k}"
        if len(ref.notes) > n_before:
            # The supervisor keeps the last note of the cycle.
            assert sup.last_note == ref.notes[-1], f"cycle {k}"
            notes.append(sup.last_note)
        else:
            assert sup.last_note == note_before, f"cycle {k}"  # no new note
        seen |= got
    assert sup.stale_samples == ref.stale_samples > 0
    assert sup.detail == ""  # nothing latched: a note alone is no stop's reason
    for flag in (_STALE, _LOSS, _IMPLAUSIBLE, _NON_FINITE, _JOINT_RANGE, _WORKSPACE):
        assert seen & flag, f"the stream never exercised flag {flag:#x}"


# --------------------------------------------------------------------------- the other checks

R = safety.Reason
SW = np.array([0x0237, 0x0233, 0x0237], dtype=np.uint16)


def test_overruns_stop_only_after_the_limit_of_consecutive_misses():
    sup = SafetySupervisor(SafetyLimits(overrun_limit_cycles=3))
    got = [sup.check_cycle(k, missed, True, SW, True) for k, missed in enumerate([1, 1, 0, 1, 1, 1, 1])]
    assert got == [0, 0, 0, 0, 0, int(R.OVERRUNS), int(R.OVERRUNS)]
    assert sup.last_note == "cycle 6: 4 consecutive missed deadlines"
    assert sup.detail == ""  # nothing latched yet
    sup.start_stop(6, int(R.OVERRUNS))
    assert sup.detail == "cycle 6: 4 consecutive missed deadlines"  # the note of the stop's cycle


def test_a_stop_carries_its_own_cycles_note_not_an_older_unrelated_one():
    """Issue 17: a NaN torque's stop said "cycle 0: drive state: node 1: 'Unknown' -> 'Switch
    on disabled'", the first note of the run. The stop's detail is its own cycle's note."""
    sup = SafetySupervisor(SafetyLimits())
    sup.on_io_event(0, 0, "drive state: node 1: 'Unknown' -> 'Switch on disabled'")  # no stop reason
    assert sup.detail == "" and sup.latched == R.NONE
    flags = sup.check_command(1500, np.zeros(3), np.array([np.nan, 0.0, 0.0]), True)
    assert flags == int(R.NON_FINITE_COMMAND)
    assert sup.start_stop(1500, flags) == 1
    assert sup.detail == "cycle 1500: non-finite controller output"
    assert "Switch on disabled" not in sup.describe_stop()


def test_a_law_fault_stops_in_the_configured_category_and_law_overruns_are_counted():
    for category in (1, 0):
        sup = SafetySupervisor(SafetyLimits(law_fault_category=category))
        flags = sup.law_fault(7, "control law x raised ValueError: boom (in step, at law.py:12)")
        assert flags == int(R.LAW_FAULT)
        assert sup.start_stop(7, flags) == category
        assert "ValueError: boom" in sup.describe_stop() and "law.py:12" in sup.describe_stop()
    sup = SafetySupervisor(SafetyLimits(law_overrun_cycles=3))
    got = [sup.check_law_time(k, s, 1e-3) for k, s in enumerate([2e-3, 2e-3, 0.0, 2e-3, 2e-3, 2e-3])]
    assert got == [0, 0, 0, 0, 0, int(R.OVERRUNS)] and sup.law_overruns == 5
    assert "3 cycles in a row" in sup.last_note


def test_a_drive_out_of_operation_enabled_stops_only_in_a_torque_phase():
    sup = SafetySupervisor(SafetyLimits())
    assert sup.check_cycle(1, False, False, SW, False) == 0  # enable or disable: expected
    assert sup.last_note == ""
    assert sup.check_cycle(2, False, True, SW, True) == 0
    assert sup.check_cycle(3, False, False, SW, True) == int(R.DRIVE_DISABLED)
    assert sup.last_note == "cycle 3: a drive left Operation enabled (statusword [567, 563, 567])"
    assert sup.drives_not_enabled(40) == int(R.DRIVE_DISABLED)
    assert sup.last_note == "cycle 40: drives not in Operation enabled after 40 cycles"


def test_the_stop_category_follows_the_reasons_and_whether_there_is_a_pose_to_hold():
    assert SafetySupervisor(SafetyLimits()).stop_mask == int(safety.STOP_REASONS)
    for flags, can_hold, category in [
        (R.TRACKING_ERROR, True, 1),
        (R.OPERATOR_STOP | R.TORQUE_SATURATED, True, 1),
        (R.TRACKING_ERROR | R.FEEDBACK_LOSS, True, 0),  # category 0 wins
        (R.BUS_ERROR, True, 0),
        (R.OPERATOR_STOP, False, 0),  # drives not enabled yet: nothing to hold with
    ]:
        sup = SafetySupervisor(SafetyLimits())
        assert sup.start_stop(12, int(flags), "why", can_hold=can_hold) == category
        assert sup.category == category and sup.latched_cycle == 12 and sup.detail == "why"
        assert sup.latched == flags & safety.STOP_REASONS  # saturation is no stop reason
        # During a controlled stop only an immediate reason changes the reaction; none after
        # torque off.
        assert sup.stop_mask == (int(safety.IMMEDIATE_STOP_REASONS) if category == 1 else 0)
    with pytest.raises(ValueError, match="without a stop reason"):
        SafetySupervisor(SafetyLimits()).start_stop(3, int(R.TORQUE_SATURATED))


def test_escalation_to_torque_off_keeps_both_reasons_and_says_why():
    sup = SafetySupervisor(SafetyLimits())
    tau = np.zeros(3)
    flags = sup.check_command(100, np.array([0.2, 0.0, 0.0]), tau, tracking=True)
    assert flags == int(R.TRACKING_ERROR)
    assert sup.start_stop(100, flags) == 1
    assert (
        sup.describe_stop()
        == "safety stop (category 1): tracking_error [cycle 100: tracking error 0.2000 rad > 0.15]"
    )
    flags = sup.check_cycle(150, False, False, SW, True)
    assert flags & sup.stop_mask
    assert sup.escalate(150, flags) == 0
    assert sup.category == 0 and sup.stop_mask == 0 and sup.latched_cycle == 100
    assert sup.latched == R.TRACKING_ERROR | R.DRIVE_DISABLED
    assert sup.describe_stop() == (
        "safety stop (category 0): tracking_error, drive_disabled [cycle 100: tracking error 0.2000 rad "
        "> 0.15], then torque off: [cycle 150: a drive left Operation enabled (statusword [567, 563, 567])]"
    )


def test_an_escalation_names_the_event_of_its_own_cycle_not_an_older_note():
    sup = SafetySupervisor(SafetyLimits())
    flags = sup.check_command(652, np.array([0.2, 0.0, 0.0]), np.zeros(3), tracking=True)
    assert sup.start_stop(652, flags) == 1
    # A bus error three cycles later, during the controlled stop: it is why the torque goes off.
    sup.on_io_event(655, int(R.BUS_ERROR), "bus error: the controller went bus-off")
    assert sup.escalate(655, int(R.BUS_ERROR)) == 0
    assert sup.escalation == "cycle 655: bus error: the controller went bus-off"
    assert sup.latched == R.TRACKING_ERROR | R.BUS_ERROR and sup.latched_cycle == 652
    # No note of the escalating cycle: the reasons themselves, never the older note.
    sup = SafetySupervisor(SafetyLimits())
    flags = sup.check_command(100, np.array([0.2, 0.0, 0.0]), np.zeros(3), tracking=True)
    sup.start_stop(100, flags)
    sup.escalate(120, int(R.HEARTBEAT_LOSS))
    assert sup.escalation == "cycle 120: heartbeat_loss"


def test_a_completed_run_has_nothing_left_to_stop():
    sup = SafetySupervisor(SafetyLimits())
    sup.run_completed()
    assert sup.stop_mask == 0 and sup.category is None and sup.describe_stop() == ""


# --------------------------------------------------------------------------- the stop law

P = model.DeltaParams()
Q_HOLD = np.array([0.3, 0.35, 0.4])


def _law(**limits) -> safety.StopLaw:
    lim = SafetyLimits(**limits)
    return SafetySupervisor(lim, period_s=1e-3, params=P.as_array()).stop_law


def test_the_stop_law_blends_from_the_last_torque_holds_then_ramps_to_zero():
    law = _law(hold_s=0.3, blend_s=0.1, ramp_s=0.5)
    assert (law.hold_cycles, law.blend_cycles, law.ramp_cycles) == (300, 100, 500)
    law.start(Q_HOLD, stop=True)
    q, qd = Q_HOLD.copy(), np.zeros(3)  # at rest on the pose held
    tau_last = np.array([5.0, -4.0, 2.0])
    tau, tau_cmd = tau_last.copy(), np.zeros(3)
    taus, scales = [], []
    for k in range(1000, 1000 + 300 + 500 + 2):
        scales.append(law.step(k, q, qd, tau_cmd, tau))
        assert np.array_equal(tau, tau_cmd)
        taus.append(tau.copy())
    taus = np.array(taus)
    np.testing.assert_allclose(taus[0], tau_last, atol=1e-12)  # no torque step at the switch
    g = model.gravity(P, Q_HOLD)
    np.testing.assert_allclose(taus[100:300], np.broadcast_to(g, (200, 3)), atol=1e-12)  # holds
    assert scales[:300] == [1.0] * 300
    np.testing.assert_allclose(scales[300:801], 1.0 - np.arange(501) / 500, atol=1e-15)
    assert scales[800] == 0.0 and np.all(taus[800:] == 0.0)
    assert np.abs(np.diff(taus, axis=0)).max() < 0.1  # smooth all the way down


def test_at_the_end_of_a_run_the_ramp_follows_the_blend_at_once():
    law = _law(hold_s=0.3, blend_s=0.02, ramp_s=0.05)
    law.start(Q_HOLD, stop=False)
    tau, tau_cmd = np.zeros(3), np.zeros(3)
    scales = [law.step(k, Q_HOLD, np.zeros(3), tau_cmd, tau) for k in range(80)]
    assert scales[:21] == [1.0] * 21 and scales[21] == 1.0 - 1 / 50 and scales[70] == 0.0


def test_the_stop_law_sends_no_non_finite_torque_and_saturates():
    law = _law(torque_limit_nm=1.0, blend_s=0.001)
    law.start(Q_HOLD, stop=True)
    tau, tau_cmd = np.array([np.nan, 0.0, 0.0]), np.zeros(3)  # a blend from garbage
    law.step(0, Q_HOLD, np.zeros(3), tau_cmd, tau)
    assert np.isnan(tau_cmd[0]) and np.all(tau == 0.0)
    law.start(Q_HOLD, stop=True)
    for k in (1, 2):  # the blend's one cycle, then the hold law alone
        law.step(k, Q_HOLD - 0.5, np.zeros(3), tau_cmd, tau)  # far from the pose: a large torque
    assert np.all(np.abs(tau) == 1.0)
