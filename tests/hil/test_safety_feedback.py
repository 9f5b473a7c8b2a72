"""SafetySupervisor.check_feedback (a numba kernel) against the plain-Python checks it
replaced, kept here as the reference: random sample streams with lost samples, glitches,
speed spikes, NaN, out-of-range joints and poses give the same flags, the same notes in the
same order and the same counters, cycle by cycle."""

import math

import numpy as np
import pytest

from hil.control import safety
from hil.control.safety import SafetyLimits, SafetySupervisor

_STALE = int(safety.Reason.FEEDBACK_STALE)
_LOSS = int(safety.Reason.FEEDBACK_LOSS)
_IMPLAUSIBLE = int(safety.Reason.IMPLAUSIBLE_FEEDBACK)
_NON_FINITE = int(safety.Reason.NON_FINITE_FEEDBACK)
_JOINT_RANGE = int(safety.Reason.JOINT_RANGE)
_WORKSPACE = int(safety.Reason.WORKSPACE)


class Reference:
    """The checks as they were written in Python (before the kernel)."""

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
        sup.last_note = ""
        got = sup.check_feedback(k, q, qd, x, fresh, dt)
        n_before = len(ref.notes)
        want = ref.check(k, q, qd, x, fresh, dt)
        assert got == want, f"cycle {k}"
        if len(ref.notes) > n_before:
            # The supervisor keeps the last note of the cycle (and the first one as detail).
            assert sup.last_note == ref.notes[-1], f"cycle {k}"
            notes.append(sup.last_note)
        else:
            assert sup.last_note == ""
        seen |= got
    assert sup.stale_samples == ref.stale_samples > 0
    assert sup.detail == ref.notes[0]
    for flag in (_STALE, _LOSS, _IMPLAUSIBLE, _NON_FINITE, _JOINT_RANGE, _WORKSPACE):
        assert seen & flag, f"the stream never exercised flag {flag:#x}"
