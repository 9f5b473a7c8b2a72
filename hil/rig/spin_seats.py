"""Host-wide seats for masters that busy-poll the bus for their samples (`loop.read_spin_s`).

A realtime master polls without blocking for the last `read_spin_s` of each cycle's read
window (a blocking wait pays an idle CPU's wake-up, ~50-100 us here). One such master costs
a good part of a CPU at SCHED_FIFO; two of them, with their two emulators, on this 2-vCPU
host starve each other and one stops on feedback loss within a few hundred cycles. So a host
has one seat per two CPUs (at least one): a realtime rig takes a free seat and polls, or
finds them all taken and blocks on its reads for the whole window (`read_spin_s = 0`), and
says so.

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


def seat_count(cpus: int | None = None) -> int:
    """One seat per two CPUs this process may run on, at least one."""
    if cpus is None:
        try:
            cpus = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cpus = os.cpu_count() or 1
    return max(1, cpus // 2)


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
