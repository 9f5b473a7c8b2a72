"""Cycle clocks for the control loop: a realtime clock on absolute CLOCK_MONOTONIC deadlines and
a lockstep clock that only advances simulated time.

Both have the same interface, so the loop takes a clock by injection and never reads time
itself (the controller never does either: t and dt are passed in).

    clock.start()
    while running:
        t_now_ns, lateness_ns = clock.wait_next()
        ... one control cycle, nominal time clock.t_s ...

Overrun policy (why): a 1 kHz loop that falls behind must not try to catch up with a burst of
back-to-back cycles, which would send the drives a burst of set-points; it counts the overrun
and moves its deadline to the next period boundary after "now" instead.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import time

CLOCK_MONOTONIC = 1  # <linux/time.h>
TIMER_ABSTIME = 1

_NS = 1_000_000_000


class ClockError(ValueError):
    """Bad clock parameters (a non-positive period, a negative spin time...)."""


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_clock_nanosleep():
    """ctypes `clock_nanosleep` from libc, or None where it does not exist (non-Linux)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


_clock_nanosleep = _load_clock_nanosleep()


def _check_period(period_s: float) -> int:
    try:
        period_ns = round(float(period_s) * _NS)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ClockError(f"period_s must be a number of seconds, got {period_s!r}") from exc
    if not period_ns > 0:
        raise ClockError(f"period_s must be > 0 (at least 1 ns), got {period_s!r}")
    return period_ns


class RealtimeClock:
    """Absolute deadlines on CLOCK_MONOTONIC, hybrid sleep-then-spin.

    `wait_next()` sleeps (clock_nanosleep TIMER_ABSTIME) until `spin_s` before the deadline,
    then spins on `time.monotonic_ns()` (the same CLOCK_MONOTONIC) until the deadline: the sleep
    leaves the CPU to others, the spin removes the timer wake-up latency (tens of us on a VM,
    FIELD-NOTES). It returns `(t_now_ns, lateness_ns)`, the wake-up time and how late it is.

    A cycle is an overrun (`missed`) when the deadline had already passed when `wait_next` was
    called (the previous cycle's work ran too long) or when the wake-up came a whole period or
    more late (pre-empted). Then the cycle runs at once and the next deadline is the first
    period boundary after now; the boundaries skipped are counted in `skipped`, and `index`
    (the boundary number since start, the SYNC counter) jumps over them.
    """

    def __init__(self, period_s: float, spin_s: float = 150e-6, *, use_nanosleep: bool = True):
        self.period_ns = _check_period(period_s)
        try:
            spin_ns = round(float(spin_s) * _NS)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ClockError(f"spin_s must be a number of seconds, got {spin_s!r}") from exc
        if spin_ns < 0:
            raise ClockError(f"spin_s must be >= 0, got {spin_s!r}")
        self.spin_ns = spin_ns
        self.period_s = self.period_ns / _NS
        # ctypes objects allocated once: the 1 kHz path only stores into them.
        self._ts = _Timespec()
        self._ts_ptr = ctypes.pointer(self._ts)
        self._nanosleep = _clock_nanosleep if use_nanosleep else None
        self.uses_clock_nanosleep = self._nanosleep is not None
        self._started = False
        self._next_index = 0
        self.reset_counters()

    # -- interface shared with LockstepClock ---------------------------------------------
    def reset_counters(self) -> None:
        self.cycles = 0  # wait_next() calls that returned
        self.overruns = 0  # cycles that missed their deadline (see class doc)
        self.skipped = 0  # period boundaries jumped over after overruns
        self.missed = False  # whether the cycle just returned was an overrun
        self.index = -1  # boundary number of the current cycle since start
        self.last_period_ns = 0  # wake-up to wake-up of the last two cycles
        self._last_wake_ns = 0

    def start(self, t0_ns: int | None = None) -> None:
        """Set the first deadline: `t0_ns` (CLOCK_MONOTONIC), default one period from now."""
        now = time.monotonic_ns()
        self.t0_ns = int(t0_ns) if t0_ns is not None else now + self.period_ns
        self.deadline_ns = self.t0_ns
        self._started = True
        self.reset_counters()
        self._next_index = 0

    def now_ns(self) -> int:
        """The clock's time: CLOCK_MONOTONIC in ns."""
        return time.monotonic_ns()

    @property
    def t_s(self) -> float:
        """Nominal time of the current cycle since the first deadline: index * period."""
        return self.index * self.period_ns / _NS

    def wait_next(self) -> tuple[int, int]:
        """Wait for the next deadline; return (t_now_ns, lateness_ns)."""
        if not self._started:
            self.start()
        deadline = self.deadline_ns
        period = self.period_ns
        now = time.monotonic_ns()
        overrun = now >= deadline
        if not overrun:
            wake = deadline - self.spin_ns
            if now < wake:
                self._sleep_until(wake)
            now = time.monotonic_ns()
            while now < deadline:  # spin: the last spin_ns without timer latency
                now = time.monotonic_ns()
        lateness = now - deadline
        if lateness >= period:
            overrun = True
        if overrun:
            # Next deadline: first boundary strictly after now; never a catch-up burst.
            jump = lateness // period + 1
            self.overruns += 1
            self.skipped += jump - 1
        else:
            jump = 1
        self.index = self._next_index  # this cycle belongs to the boundary it waited for
        self._next_index += jump
        self.deadline_ns = deadline + jump * period
        self.missed = overrun
        if self.cycles:
            self.last_period_ns = now - self._last_wake_ns
        self._last_wake_ns = now
        self.cycles += 1
        return now, lateness

    # -- internals -------------------------------------------------------------------
    def _sleep_until(self, t_ns: int) -> None:
        fn = self._nanosleep
        if fn is not None:
            ts = self._ts
            ts.tv_sec = t_ns // _NS
            ts.tv_nsec = t_ns % _NS
            # clock_nanosleep returns the error number; EINTR (a signal) -> sleep again, the
            # deadline is absolute so nothing drifts.
            while True:
                rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ts_ptr, None)
                if rc != errno.EINTR:
                    break
            if rc == 0:
                return
            # Any other error (ENOTSUP on an odd platform): use time.sleep from now on.
            self._nanosleep = None
            self.uses_clock_nanosleep = False
        dt = t_ns - time.monotonic_ns()
        if dt > 0:
            time.sleep(dt / _NS)


class LockstepClock:
    """Simulated time: `wait_next()` returns at once and time advances by exactly one period.

    For deterministic runs (SYNC as soon as the cycle is done). Never late, never an overrun.
    """

    def __init__(self, period_s: float):
        self.period_ns = _check_period(period_s)
        self.period_s = self.period_ns / _NS
        self.spin_ns = 0
        self.uses_clock_nanosleep = False
        self.t0_ns = 0
        self.deadline_ns = 0
        self._started = False
        self.reset_counters()

    def reset_counters(self) -> None:
        self.cycles = 0
        self.overruns = 0
        self.skipped = 0
        self.missed = False
        self.index = -1
        self.last_period_ns = 0

    def start(self, t0_ns: int | None = None) -> None:
        """Set the simulated time of the first cycle (default 0)."""
        self.t0_ns = int(t0_ns) if t0_ns is not None else 0
        self.deadline_ns = self.t0_ns
        self._started = True
        self.reset_counters()

    def now_ns(self) -> int:
        """Simulated time of the current cycle (the time does not pass within a cycle)."""
        return self.t0_ns + max(self.index, 0) * self.period_ns

    @property
    def t_s(self) -> float:
        return self.index * self.period_ns / _NS

    def wait_next(self) -> tuple[int, int]:
        if not self._started:
            self.start()
        now = self.deadline_ns
        self.index += 1
        self.deadline_ns = now + self.period_ns
        if self.cycles:
            self.last_period_ns = self.period_ns
        self.cycles += 1
        return now, 0
