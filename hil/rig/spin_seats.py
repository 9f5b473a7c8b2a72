"""Host-wide seats for realtime rigs whose samples come from another process (a sim-target or
real drives), and whether such a rig may busy-poll the bus for them (`loop.read_spin_s`).

Each such rig is two busy realtime processes, its master and its emulator (SCHED_FIFO 80 and
70). A host has one seat per two CPUs (at least one): `hil demo` takes one before it starts
and, when every seat is taken, steps its emulator in its own process instead (`--embedded`:
one realtime process), and says so. A rig without a seat runs as configured, without polling.

Polling (for the last `read_spin_s` of each read window, instead of a blocking wait that pays
a wake-up) keeps a CPU busy while the samples are awaited, so the master's own emulator and
every other rig must make do with the rest: measured on this 2-vCPU host, a polling demo
beside a second demo stopped (1 of 1 pairs with the other one blocking; in the suite, beside an
--embedded demo, 34 % of its samples came a cycle late). A lone demo did as well without it
(bench_loop_realtime 30 s x 2: 0 stops in 34,135 cycles, 0.044 % missed, as polling did). So a
seated rig polls only on a host with at least POLL_MIN_CPUS CPUs.

A seat is an `flock` on a file of a directory in the temporary directory shared by every user
(mode 1777, like /tmp), so that the rigs of all users count. The kernel drops the lock when
its process ends, however it ends (kill -9 included): no seat outlives its rig.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from pathlib import Path

SEAT_DIR = Path(tempfile.gettempdir()) / "delta-hil-spin-seats"


POLL_MIN_CPUS = 4  # a seated rig polls its bus only on a host with this many CPUs or more


def cpu_count() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def seat_count(cpus: int | None = None) -> int:
    """One seat per two CPUs, at least one."""
    return max(1, (cpu_count() if cpus is None else cpus) // 2)


def polling_allowed(cpus: int | None = None) -> bool:
    """Whether a seated rig may poll its bus: a CPU to spare for it."""
    return (cpu_count() if cpus is None else cpus) >= POLL_MIN_CPUS


class SpinSeat:
    """A taken seat; `release()` (or the end of the process) gives it back. A process that
    holds a seat gets the same one from `take_seat` again (counted: the last release frees
    it), so that a demo that took it before it starts its run keeps it through the run."""

    def __init__(self, held: _Held) -> None:
        self._held: _Held | None = held
        self.index = held.index
        self.of = held.of

    def release(self) -> None:
        h, self._held = self._held, None
        if h is None:
            return
        h.refs -= 1
        if h.refs == 0:
            _HELD.pop(h.root, None)
            with contextlib.suppress(OSError):
                os.close(h.fd)  # closing the descriptor drops the flock

    def __enter__(self) -> SpinSeat:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class _Held:
    def __init__(self, root: Path, fd: int, index: int, of: int) -> None:
        self.root, self.fd, self.index, self.of, self.refs = root, fd, index, of, 0


_HELD: dict[Path, _Held] = {}  # the seat this process holds, by seat directory


def _seat_dir(root: Path) -> Path:
    try:
        root.mkdir(mode=0o1777, exist_ok=True)
        if root.stat().st_uid == os.getuid():
            os.chmod(root, 0o1777)  # past the umask: every user's rigs take seats here
    except OSError:
        pass  # another user's directory: its mode is theirs; opening a seat says the rest
    return root


def take_seat(seats: int | None = None, root: Path | None = None) -> SpinSeat | None:
    """A free seat, or None when all `seats` are taken (or no seat file can be opened: then
    this rig takes none, and blocks on its reads: the safe side). `root`: SEAT_DIR."""
    n = seat_count() if seats is None else max(1, seats)
    r = SEAT_DIR if root is None else root
    held = _HELD.get(r)
    if held is None:
        held = _take(r, n)
        if held is None:
            return None
        _HELD[r] = held
    held.refs += 1
    return SpinSeat(held)


def _take(root: Path, n: int) -> _Held | None:
    d = _seat_dir(root)
    for i in range(n):
        path = d / f"seat-{i}.lock"
        try:
            fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        return _Held(root, fd, i, n)  # the descriptor is not inherited (O_CLOEXEC)
    return None
