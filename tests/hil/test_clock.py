"""hil.control.clock: absolute deadlines, overrun policy, lockstep time."""

from __future__ import annotations

import signal
import sys
import time

import numpy as np
import pytest

from hil.control.clock import ClockError, LockstepClock, RealtimeClock

P_NS = 1_000_000


def test_lockstep_advances_exactly_one_period_without_waiting():
    clock = LockstepClock(1e-3)
    clock.start(t0_ns=5_000)
    t_wall = time.perf_counter()
    out = [clock.wait_next() for _ in range(10_000)]
    assert time.perf_counter() - t_wall < 1.0  # 10 s of simulated time, no waiting
    times = np.array([t for t, _ in out])
    np.testing.assert_array_equal(times, 5_000 + np.arange(10_000) * P_NS)
    assert all(late == 0 for _, late in out)
    assert clock.cycles == 10_000 and clock.index == 9_999
    assert clock.overruns == 0 and clock.skipped == 0 and not clock.missed
    assert clock.t_s == pytest.approx(9.999)
    assert clock.now_ns() == 5_000 + 9_999 * P_NS
    assert clock.last_period_ns == P_NS


def test_lockstep_is_deterministic_and_restartable():
    a, b = LockstepClock(2.5e-4), LockstepClock(2.5e-4)
    seq_a = [a.wait_next() for _ in range(50)]  # implicit start at 0
    seq_b = [b.wait_next() for _ in range(50)]
    assert seq_a == seq_b and seq_a[0] == (0, 0)
    a.start()
    assert a.wait_next() == (0, 0) and a.cycles == 1


@pytest.mark.parametrize("bad", [0, -1e-3, float("nan"), "fast", None, 1e-12])
def test_bad_period_is_a_clock_error(bad):
    with pytest.raises(ClockError, match="period_s"):
        RealtimeClock(bad)
    with pytest.raises(ClockError, match="period_s"):
        LockstepClock(bad)


def test_bad_spin_is_a_clock_error():
    with pytest.raises(ClockError, match="spin_s"):
        RealtimeClock(1e-3, spin_s=-1e-6)
    with pytest.raises(ClockError, match="spin_s"):
        RealtimeClock(1e-3, spin_s="a while")


def _run(clock, n):
    clock.start()
    rows = []
    for _ in range(n):
        t, late = clock.wait_next()
        rows.append((t, late, clock.index, clock.missed))
    return rows


@pytest.mark.parametrize("use_nanosleep", [True, False])
def test_realtime_deadlines_are_absolute(use_nanosleep):
    clock = RealtimeClock(1e-3, spin_s=150e-6, use_nanosleep=use_nanosleep)
    if not use_nanosleep:
        assert not clock.uses_clock_nanosleep
    elif sys.platform.startswith("linux"):
        assert clock.uses_clock_nanosleep
    t0_wall = time.monotonic_ns()
    rows = _run(clock, 300)
    t = np.array([r[0] for r in rows])
    late = np.array([r[1] for r in rows])
    idx = np.array([r[2] for r in rows])
    # Invariant of absolute deadlines: wake-up = t0 + index * period + lateness, exactly.
    np.testing.assert_array_equal(t, clock.t0_ns + idx * P_NS + late)
    assert np.all(late >= 0)  # never woken before the deadline (the spin guarantees it)
    assert np.all(np.diff(idx) >= 1)
    assert idx[0] == 0 and clock.cycles == 300
    assert clock.index == idx[-1] and clock.t_s == pytest.approx(idx[-1] * 1e-3)
    # No drift: the index advances one boundary a cycle except where an overrun skipped some,
    # and the run lasts exactly those periods (not n x (1 ms + sleep overhead)).
    assert idx[-1] == 299 + clock.skipped
    elapsed_ms = (t[-1] - t0_wall) / 1e6
    assert (idx[-1] + 1) <= elapsed_ms < (idx[-1] + 1) + late[-1] / 1e6 + 5.0
    # the spin puts the median wake-up within a few us of the deadline even on a busy VM
    assert np.median(late) < 100_000


def test_overrun_moves_the_deadline_on_without_a_burst():
    clock = RealtimeClock(1e-3)
    clock.start()
    clock.wait_next()
    clock.wait_next()
    k0, overruns0, skipped0 = clock.index, clock.overruns, clock.skipped
    time.sleep(3.5e-3)  # the "work" of cycle k0 overruns by 2.5 periods
    t1, late1 = clock.wait_next()
    assert clock.missed and clock.overruns == overruns0 + 1
    assert late1 >= 2_500_000  # time.sleep never returns early
    jump = late1 // P_NS + 1
    assert clock.index == k0 + 1  # this late cycle still belongs to boundary k0 + 1
    assert clock.skipped - skipped0 == jump - 1 >= 2
    t2, _ = clock.wait_next()
    # the next cycle waits for the next boundary: no back-to-back catch-up cycle
    assert clock.index == k0 + 1 + jump
    assert t2 >= clock.t0_ns + clock.index * P_NS
    assert t2 - t1 >= P_NS - (late1 % P_NS)


def test_late_wakeup_of_a_whole_period_is_an_overrun():
    clock = RealtimeClock(1e-3)
    clock.start(t0_ns=time.monotonic_ns() - 5 * P_NS - 10_000)  # first deadline long past
    t, late = clock.wait_next()
    assert late >= 5 * P_NS and clock.missed and clock.overruns == 1
    assert clock.index == 0 and clock.skipped == late // P_NS
    assert clock.deadline_ns > t  # next deadline is in the future
    assert clock.deadline_ns - t <= P_NS


def test_signals_during_sleep_do_not_break_the_schedule():
    hits = []
    old = signal.signal(signal.SIGALRM, lambda *_: hits.append(1))
    signal.setitimer(signal.ITIMER_REAL, 3.1e-4, 3.1e-4)
    try:
        clock = RealtimeClock(1e-3, spin_s=50e-6)
        rows = _run(clock, 150)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0, 0)
        signal.signal(signal.SIGALRM, old)
    assert len(hits) > 50  # the sleeps really were interrupted
    t = np.array([r[0] for r in rows])
    late = np.array([r[1] for r in rows])
    idx = np.array([r[2] for r in rows])
    assert np.all(late >= 0)
    np.testing.assert_array_equal(t, clock.t0_ns + idx * P_NS + late)
    if sys.platform.startswith("linux"):
        assert clock.uses_clock_nanosleep  # EINTR is retried, not taken as a failure


def test_both_clocks_drive_the_same_loop():
    def loop(clock, n):
        clock.start()
        seen = []
        for _ in range(n):
            clock.wait_next()
            seen.append(clock.index)
        return seen, clock.cycles

    seen_l, n_l = loop(LockstepClock(1e-3), 20)
    seen_r, n_r = loop(RealtimeClock(1e-3), 20)
    assert n_l == n_r == 20
    assert seen_l == list(range(20))
    assert seen_r[0] == 0 and bool(np.all(np.diff(seen_r) > 0))
