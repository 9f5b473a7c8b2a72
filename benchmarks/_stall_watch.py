"""The stall watcher of `bench_loop_realtime.py --probe-emulator`: a cyclictest that keeps
its samples, one process per CPU (only numpy imported: it starts in a fraction of a second).

    python benchmarks/_stall_watch.py OUT.npz CPU SECONDS     (SIGINT: save and stop)
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np


def main(npz_path: str, cpu: int, seconds: float) -> int:
    """A cyclictest of our own that keeps its samples: pinned to `cpu`, SCHED_FIFO 1 (above
    every normal task, below our loop and emulator), it wakes every 1 ms on an absolute
    deadline and records when and how late; a CPU that did not run for a while (a vCPU the
    hypervisor paused, or a task of higher priority) shows as one late wake-up that long."""
    import ctypes

    class Timespec(ctypes.Structure):
        _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]

    libc = ctypes.CDLL(None, use_errno=True)
    os.sched_setaffinity(0, {cpu})
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    n = int(seconds * 1000) + 10
    due = np.zeros(n, dtype=np.int64)
    late = np.zeros(n, dtype=np.int64)
    ts = Timespec()
    mono = time.monotonic_ns
    t = mono() + 1_000_000
    k = 0
    Path(f"{npz_path}.ready").touch()
    try:  # until SIGINT (the probe's end) or n samples
        while k < n:
            ts.tv_sec, ts.tv_nsec = divmod(t, 1_000_000_000)
            libc.clock_nanosleep(1, 1, ctypes.byref(ts), None)  # CLOCK_MONOTONIC, TIMER_ABSTIME
            now = mono()
            due[k], late[k] = t, now - t
            k += 1
            t += 1_000_000
            if now > t:  # after a stall: the next deadline from now, no burst
                t = now + 1_000_000
    except KeyboardInterrupt:
        pass
    np.savez(npz_path, due=due[:k], late=late[:k], cpu=cpu)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3])))
