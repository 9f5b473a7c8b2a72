"""Process set-up for a steady 1 kHz loop: SCHED_FIFO, locked memory, CPU affinity, timer
slack, a low GIL switch interval, and the garbage collector out of the loop.

Every step is best effort. A step the system refuses (no privilege, a CPU that does not
exist, an rlimit) becomes a warning in the returned `RtReport` naming the step and the errno,
and is logged; it never raises, because a loop that runs with a worse tail is better than no
loop on a developer's laptop. What was changed is remembered so that `RtReport.restore()`
(or leaving `realtime()`) puts the process back as it was.

Scheduler, affinity and timer slack are per thread on Linux: call this from the thread that
runs the loop.

Locked memory: by default `mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)` (Linux >= 4.4),
which locks the pages the process has touched and every page it touches later, but faults in
nothing else. Without MCL_ONFAULT, mlockall populates and locks every page of every mapping:
the whole 152 MB text of libllvmlite (numba) where the loop runs ~68 MB of it, the two 64 MB
OpenBLAS buffers of numpy and scipy that a 3x3 loop never touches, 8 MB of stack per thread,
the record's memory map for the whole run, and the 1 GB that pyarrow's allocator reserves once
a run record has been written in the process. Measured (docs/performance.md, "Footprint";
benchmarks/bench_footprint.py): a control process at 540 MB resident in its first run and
1720 MB once a record was written in it (pyarrow in-process), against 201 MB with
MCL_ONFAULT and the records finalized by `hil.data.finalizer` (288 MB with MCL_ONFAULT
alone). The price: a page the loop touches for the first time after the lock faults once (a
minor fault, counted by the benchmark), as it would without locking; a page once touched is
never paged out. `lock_on_fault = false` gives the populate-everything behaviour back.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import gc
import logging
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field

log = logging.getLogger("hil.control.rt")

# <sys/mman.h>, <linux/prctl.h>
MCL_CURRENT = 1
MCL_FUTURE = 2
MCL_ONFAULT = 4  # Linux >= 4.4: lock pages as they are faulted in, populate nothing
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


@dataclass
class RtOptions:
    """The `[realtime]` section of a run config."""

    priority: int = field(
        default=80,
        metadata={
            "range": (0, 99),
            "help": "SCHED_FIFO priority of the loop thread (0: leave the scheduling alone, "
            "e.g. on a shared machine or to compare with and without)",
        },
    )
    cpu: int | None = field(
        default=None,
        metadata={"range": (0, 1023), "help": "pin the loop thread to this CPU (none: no pin)"},
    )
    lock_memory: bool = field(
        default=True,
        metadata={"help": "mlockall(MCL_CURRENT | MCL_FUTURE): what the process touches is never paged out"},
    )
    lock_on_fault: bool = field(
        default=True,
        metadata={
            "help": "with lock_memory: add MCL_ONFAULT, lock the pages the process touches and "
            "populate no others (false: fault in and lock every mapped page, the whole of "
            "every library and reserved heap: ~3x the resident memory)"
        },
    )
    timer_slack_ns: int = field(
        default=1, metadata={"range": (1, 50_000_000), "help": "prctl(PR_SET_TIMERSLACK) [ns]"}
    )
    switch_interval_s: float = field(
        default=100e-6,
        metadata={"range": (1e-6, 0.1), "help": "sys.setswitchinterval: GIL hand-over [s]"},
    )


@dataclass
class RtReport:
    """What `configure_realtime` did, what was refused (and why), and how to undo it."""

    applied: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    policy: str = "unknown"  # scheduler policy after the call: "SCHED_FIFO", "SCHED_OTHER"...
    priority: int = 0
    cpus: tuple[int, ...] = ()
    memory_locked: bool = False
    lock_flags: str = ""  # the mlockall flags in force, e.g. "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT"
    vm_locked_kb: int | None = None  # VmLck: the size of the locked mappings (MCL_ONFAULT: not all resident)
    locked_resident_kb: int | None = None  # resident memory of the locked mappings (locked_resident_kb())
    timer_slack_ns: int | None = None
    switch_interval_s: float = 0.0
    # previous state, for restore()
    _prev_sched: tuple[int, int] | None = field(default=None, repr=False)
    _prev_affinity: set[int] | None = field(default=None, repr=False)
    _prev_slack: int | None = field(default=None, repr=False)
    _prev_switch: float | None = field(default=None, repr=False)
    _locked: bool = field(default=False, repr=False)
    _restored: bool = field(default=False, repr=False)

    @property
    def ok(self) -> bool:
        """True when nothing was refused."""
        return not self.warnings

    def as_dict(self) -> dict:
        """JSON-able summary for the run record."""
        return {
            "applied": list(self.applied),
            "warnings": list(self.warnings),
            "policy": self.policy,
            "priority": self.priority,
            "cpus": list(self.cpus),
            "memory_locked": self.memory_locked,
            "lock_flags": self.lock_flags,
            "vm_locked_kb": self.vm_locked_kb,
            "locked_resident_kb": self.locked_resident_kb,
            "timer_slack_ns": self.timer_slack_ns,
            "switch_interval_s": self.switch_interval_s,
        }

    def restore(self) -> list[str]:
        """Undo what was applied; returns warnings for steps that could not be undone."""
        if self._restored:
            return []
        self._restored = True
        problems: list[str] = []
        if self._prev_sched is not None:
            policy, prio = self._prev_sched
            try:
                os.sched_setscheduler(0, policy, os.sched_param(prio))
            except OSError as exc:
                problems.append(_refused("restore scheduler policy", exc))
        if self._prev_affinity is not None:
            try:
                os.sched_setaffinity(0, self._prev_affinity)
            except OSError as exc:
                problems.append(_refused("restore CPU affinity", exc))
        if self._locked:
            libc = _libc()
            if libc is None or libc.munlockall() != 0:
                err = ctypes.get_errno() if libc is not None else errno.ENOSYS
                problems.append(_refused("munlockall", OSError(err, os.strerror(err))))
        if self._prev_slack is not None:
            err = _prctl(PR_SET_TIMERSLACK, self._prev_slack)
            if err:
                problems.append(_refused("restore timer slack", OSError(err, os.strerror(err))))
        if self._prev_switch is not None:
            sys.setswitchinterval(self._prev_switch)
        for p in problems:
            log.warning(p)
        return problems


def _refused(step: str, exc: OSError) -> str:
    code = errno.errorcode.get(exc.errno or 0, str(exc.errno))
    return f"{step} refused: {code} ({exc.strerror or exc})"


_LIBC: ctypes.CDLL | bool | None = False


def _libc() -> ctypes.CDLL | None:
    global _LIBC
    if _LIBC is False:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        except OSError:
            _LIBC = None
    return _LIBC  # type: ignore[return-value]


def _prctl(option: int, arg: int) -> int:
    """prctl(option, arg); returns 0 or the errno."""
    libc = _libc()
    if libc is None:
        return errno.ENOSYS
    rc = libc.prctl(ctypes.c_int(option), ctypes.c_ulong(arg), ctypes.c_ulong(0),
                    ctypes.c_ulong(0), ctypes.c_ulong(0))  # fmt: skip
    return ctypes.get_errno() if rc < 0 else 0


def get_timer_slack_ns() -> int | None:
    """The calling thread's timer slack (prctl PR_GET_TIMERSLACK), None where unavailable."""
    libc = _libc()
    if libc is None:
        return None
    rc = libc.prctl(ctypes.c_int(PR_GET_TIMERSLACK), ctypes.c_ulong(0), ctypes.c_ulong(0),
                    ctypes.c_ulong(0), ctypes.c_ulong(0))  # fmt: skip
    return None if rc < 0 else int(rc)


def _proc_kb(path: str, key: str) -> int | None:
    """The `key:` line of a /proc file in kB, None where unavailable."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def vm_locked_kb() -> int | None:
    """VmLck of this process from /proc/self/status [kB]: the size of its locked mappings.
    Under MCL_ONFAULT that counts pages not faulted in yet: see `locked_resident_kb`."""
    return _proc_kb("/proc/self/status", "VmLck:")


def locked_resident_kb(pid: int | str = "self") -> int | None:
    """The resident memory of a process's locked mappings [kB]: what mlockall actually holds,
    with or without MCL_ONFAULT (the Rss of every mapping flagged "lo" in /proc/PID/smaps;
    the "Locked" line of smaps_rollup is a proportional share of pages shared with other
    processes, not this). None where unavailable. Reads every mapping: milliseconds, never
    for a loop's cycle."""
    total, rss = 0, 0
    try:
        with open(f"/proc/{pid}/smaps") as f:
            for line in f:
                if line.startswith("Rss:"):
                    rss = int(line.split()[1])
                elif line.startswith("VmFlags:") and " lo" in line:  # the last line of a mapping
                    total += rss
    except (OSError, ValueError, IndexError):
        return None
    return total


def lock_flag_names(flags: int) -> str:
    """'MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT' for the bits of `flags`."""
    names = (("MCL_CURRENT", MCL_CURRENT), ("MCL_FUTURE", MCL_FUTURE), ("MCL_ONFAULT", MCL_ONFAULT))
    return "|".join(n for n, bit in names if flags & bit)


_POLICY_NAMES = {
    getattr(os, n): n
    for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, n)
}


def configure_realtime(
    priority: int | None = 80,
    cpu: int | None = None,
    lock_memory: bool = True,
    timer_slack_ns: int | None = 1,
    switch_interval_s: float | None = 100e-6,
    lock_on_fault: bool = True,
) -> RtReport:
    """Apply the realtime settings to the calling thread/process; never raises for refusals.

    priority: SCHED_FIFO priority (None: leave the policy alone). cpu: pin to this CPU.
    lock_memory: mlockall(MCL_CURRENT | MCL_FUTURE), with MCL_ONFAULT if `lock_on_fault`
    (see the module's docstring; a kernel without it gets the flags without it, and a
    warning). timer_slack_ns: prctl timer slack (None: leave). switch_interval_s:
    sys.setswitchinterval (None: leave).
    """
    rep = RtReport()

    def refuse(step: str, exc: OSError) -> None:
        msg = _refused(step, exc)
        rep.warnings.append(msg)
        log.warning(msg)

    # 1. scheduler
    if priority is not None:
        if hasattr(os, "sched_setscheduler"):
            try:
                prev = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
                rep._prev_sched = prev
                rep.applied.append(f"SCHED_FIFO priority {int(priority)}")
            except OSError as exc:
                refuse(f"SCHED_FIFO priority {priority}", exc)
        else:
            refuse("SCHED_FIFO", OSError(errno.ENOSYS, "sched_setscheduler not available"))
    # 2. CPU affinity
    if cpu is not None:
        try:
            prev_aff = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {int(cpu)})
            rep._prev_affinity = prev_aff
            rep.applied.append(f"CPU affinity {{{int(cpu)}}}")
        except (OSError, AttributeError) as exc:
            if not isinstance(exc, OSError):
                exc = OSError(errno.ENOSYS, "sched_setaffinity not available")
            refuse(f"CPU affinity {{{cpu}}}", exc)
    # 3. memory locking: no page fault in the loop (first touch of a page costs us)
    if lock_memory:
        libc = _libc()
        flags = MCL_CURRENT | MCL_FUTURE | (MCL_ONFAULT if lock_on_fault else 0)
        if libc is None:
            refuse("mlockall", OSError(errno.ENOSYS, "libc not found"))
        else:
            rc = libc.mlockall(flags)
            err = ctypes.get_errno() if rc != 0 else 0
            if rc != 0 and err == errno.EINVAL and flags & MCL_ONFAULT:
                # a kernel before 4.4: lock every mapped page (the ~3x footprint), and say so
                refuse("MCL_ONFAULT (every mapped page locked instead)", OSError(err, os.strerror(err)))
                flags &= ~MCL_ONFAULT
                rc = libc.mlockall(flags)
                err = ctypes.get_errno() if rc != 0 else 0
            if rc != 0:
                refuse(f"mlockall({lock_flag_names(flags)})", OSError(err, os.strerror(err)))
            else:
                rep._locked = True
                rep.lock_flags = lock_flag_names(flags)
                rep.applied.append(f"mlockall({rep.lock_flags})")
    # 4. timer slack: the kernel may otherwise delay our wake-up by up to 50 us to coalesce
    if timer_slack_ns is not None:
        prev_slack = get_timer_slack_ns()
        err = _prctl(PR_SET_TIMERSLACK, int(timer_slack_ns))
        if err:
            refuse(f"timer slack {timer_slack_ns} ns", OSError(err, os.strerror(err)))
        else:
            rep._prev_slack = prev_slack
            rep.applied.append(f"timer slack {int(timer_slack_ns)} ns")
    # 5. GIL switch interval: another thread holding the GIL delays us by at most this much
    if switch_interval_s is not None:
        prev_sw = sys.getswitchinterval()
        try:
            sys.setswitchinterval(float(switch_interval_s))
        except ValueError as exc:
            refuse(f"switch interval {switch_interval_s} s", OSError(errno.EINVAL, str(exc)))
        else:
            rep._prev_switch = prev_sw
            rep.applied.append(f"switch interval {sys.getswitchinterval():g} s")

    # what is in force now
    try:
        pol = os.sched_getscheduler(0)
        rep.policy = _POLICY_NAMES.get(pol, str(pol))
        rep.priority = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        pass
    with contextlib.suppress(OSError, AttributeError):
        rep.cpus = tuple(sorted(os.sched_getaffinity(0)))
    rep.memory_locked = rep._locked
    rep.vm_locked_kb = vm_locked_kb()
    rep.locked_resident_kb = locked_resident_kb()
    rep.timer_slack_ns = get_timer_slack_ns()
    rep.switch_interval_s = sys.getswitchinterval()
    return rep


def configure_from(options: RtOptions) -> RtReport:
    """`configure_realtime` with the fields of an `RtOptions`."""
    return configure_realtime(
        priority=options.priority,
        cpu=options.cpu,
        lock_memory=options.lock_memory,
        timer_slack_ns=options.timer_slack_ns,
        switch_interval_s=options.switch_interval_s,
        lock_on_fault=options.lock_on_fault,
    )


@contextlib.contextmanager
def gc_paused(collect: bool = True) -> Iterator[None]:
    """Collect, freeze what start-up allocated (gc.freeze) and disable the collector.

    A full collection takes milliseconds with numba/pyarrow loaded: it must never run inside a
    1 kHz cycle. Frozen objects are never scanned again. On exit the collector is re-enabled
    if it was enabled before and the frozen objects are handed back (gc.unfreeze).
    """
    was_enabled = gc.isenabled()
    if collect:
        gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


@contextlib.contextmanager
def realtime(options: RtOptions | None = None, *, pause_gc: bool = True) -> Iterator[RtReport]:
    """Context for the loop: configure realtime (+ gc paused); restore everything on exit."""
    rep = configure_from(options or RtOptions())
    try:
        if pause_gc:
            with gc_paused():
                yield rep
        else:
            yield rep
    finally:
        rep.restore()
