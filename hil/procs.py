"""Child processes that die with their parent, however the parent ends.

Every long-lived child we start (a rig's sim-target, the telemetry relay, the demo's
dashboard) is started with `child_popen_kwargs()`, and calls `watch_parent()` early:

- the parent-death signal: the child asks the kernel (prctl PR_SET_PDEATHSIG) for SIGTERM when
  its parent goes away, so a `kill -9` of the master still reaches it. The signal is SIGTERM,
  not SIGKILL, so the child's own shutdown runs (the relay unlinks its ring, the dashboard
  closes its recording, sim-target closes its bus and log);
- a watchdog: the parent's pid travels in `HIL_PARENT_PID`; `watch_parent()` starts a daemon
  thread that compares os.getppid() with it every `poll_s` and, once they differ, sends the
  same SIGTERM to its own process (once: see `watch_parent` for the kernel's repeats). It
  catches what the signal cannot: a parent that died before the prctl ran (the
  fork-to-prctl window), or a parent-death signal that was not set (a child started by hand
  with the variable).

The kernel sends the parent-death signal when the *thread* that started the child ends: start
long-lived children from the thread that outlives them (the main thread does).

`watch_parent()` removes the variable from the environment, so a grandchild started without
`child_popen_kwargs()` does not watch the wrong pid.

Pure: the standard library only (ctypes for prctl), so any folder may use it.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["PARENT_ENV", "child_env", "child_popen_kwargs", "parent_alive", "watch_parent"]

PARENT_ENV = "HIL_PARENT_PID"
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
PARENT_DEATH_SIGNAL = signal.SIGUSR2  # what watch_parent turns the kernel's signal into
WATCH_POLL_S = 0.25

_libc: Any = None


def _prctl_pdeathsig(sig: int) -> int:
    """prctl(PR_SET_PDEATHSIG, sig) in the calling process; 0 or the errno."""
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    rc = _libc.prctl(ctypes.c_int(PR_SET_PDEATHSIG), ctypes.c_ulong(sig), ctypes.c_ulong(0),
                     ctypes.c_ulong(0), ctypes.c_ulong(0))  # fmt: skip
    return ctypes.get_errno() if rc < 0 else 0


def _preexec(sig: int) -> Callable[[], None]:
    # Runs in the child between fork and exec: only async-signal-safe work (one syscall).
    # The library is loaded in the parent below, so nothing is dlopen'ed after the fork.
    def set_pdeathsig() -> None:
        _prctl_pdeathsig(sig)

    return set_pdeathsig


def child_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """`env` (default: this process's environment) with PARENT_ENV set to this process's pid."""
    out = dict(os.environ if env is None else env)
    out[PARENT_ENV] = str(os.getpid())
    return out


def child_popen_kwargs(env: dict[str, str] | None = None, sig: int = signal.SIGTERM) -> dict[str, Any]:
    """Keyword arguments for `subprocess.Popen` of a child that must not outlive this process:
    `preexec_fn` setting its parent-death signal, `env` carrying this process's pid."""
    global _libc
    if _libc is None:  # load libc now, in the parent (see _preexec)
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return {"preexec_fn": _preexec(int(sig)), "env": child_env(env)}


def stop_child(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> None:
    """Ask a child to end (`sig`), SIGKILL it after `timeout_s`, and reap it; nothing if it
    has ended."""
    if proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def parent_alive(parent_pid: int) -> bool:
    """Whether the process that started us is still our parent (a dead parent's children are
    re-parented to init or a subreaper, so getppid() changes)."""
    return os.getppid() == parent_pid


def watch_parent(
    poll_s: float = WATCH_POLL_S,
    sig: int = signal.SIGTERM,
    on_orphaned: Callable[[], None] | None = None,
) -> int | None:
    """In a child started with `child_popen_kwargs()`: end this process (`sig` to itself, once,
    so its handlers run) once its parent is gone. Returns the parent's pid, or None when this
    process was not started that way (PARENT_ENV unset or not a pid: nothing is watched).

    Call it from the main thread, early. The kernel sends the parent-death signal at every
    re-parenting: a multi-threaded parent that dies hands its children to each of its
    threads in turn before init, one signal each, the last one possibly after the child's
    own handler is gone (Python restores the default at exit, mid-cleanup). So here the
    parent-death signal becomes SIGUSR2, whose handler turns the signal off and sends `sig`
    once; the watchdog thread goes through the same door. `on_orphaned` replaces sending
    `sig` (for callers that stop in their own way)."""
    raw = os.environ.pop(PARENT_ENV, None)
    if raw is None:
        return None
    try:
        parent = int(raw)
    except ValueError:
        return None
    if parent <= 1:
        return None
    fired = threading.Lock()

    def orphaned() -> None:
        if not fired.acquire(blocking=False):
            return  # once
        with contextlib.suppress(OSError):
            _prctl_pdeathsig(0)
        if on_orphaned is not None:
            on_orphaned()
        else:
            os.kill(os.getpid(), sig)

    if threading.current_thread() is threading.main_thread():
        signal.signal(PARENT_DEATH_SIGNAL, lambda *_: orphaned())
        with contextlib.suppress(OSError, AttributeError):
            _prctl_pdeathsig(PARENT_DEATH_SIGNAL)
    # else: the SIGTERM of the preexec stays (repeated, see above) and the watchdog acts

    if not parent_alive(parent):  # it died before we got here (before the prctl)
        orphaned()
        return parent

    def watch() -> None:
        while parent_alive(parent):
            time.sleep(poll_s)
        orphaned()

    threading.Thread(target=watch, name="hil-watch-parent", daemon=True).start()
    return parent
