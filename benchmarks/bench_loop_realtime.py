"""Lateness of the whole 1 kHz control loop in realtime, with the emulator in another process,
against cyclictest (Debian's rt-tests) in the same run as the floor of this machine.

    python benchmarks/bench_loop_realtime.py [--seconds 30] [--rounds 3] [--profile auto|on|off]

What runs: `hil.rig.runner.run_rig` in this process (the loop thread gets SCHED_FIFO, mlockall, the
timer slack and the switch interval of `[realtime]`, as in `hil run`), `sim-target` as its own
process on python-can udp_multicast (interface-local group ff11:...:6173, a free port of its
own so that other users of the group on this host do not share the bus; SCHED_FIFO too),
TVF-RISE tracking the pick-and-place of section 5.1 at 2.5 G for as many trajectory cycles as
fill the block. The layout and drive watchdog are the demo's (`hil demo`): shared torque RPDO,
SYNC watchdog 50 periods. Telemetry is off unless --telemetry (its cost is measured by
bench_telemetry_impact.py).

`--rounds` blocks of the loop alternate with blocks of cyclictest of the same length, so a
change of the machine's load (other users share it) hits both alike. A run that the safety
supervisor stops early (on this VM: a stall of the machine starves the emulator for >= 3
cycles, feedback loss) is followed by another until the block holds its cycles; the stops
are counted and reported (stops per minute of loop), the supervisor's defaults unchanged.
Other users' SCHED_FIFO processes seen during each block (a watcher process samples /proc)
are reported with it.

`--probe-emulator RUNS` runs the rig RUNS times with the emulator started by this script,
which records when each SYNC datagram reached its socket (kernel timestamp) and when it was
handled: it shows who stalls when a run stops early (see docs/performance.md). `--seconds` is the total
time of the loop (and of cyclictest). Figures come from the run records read back with
`hil.data.runlog.read_run`, over every cycle of each run (enable, approach, track, hold, ramp,
disable: all of them are realtime cycles): lateness median/p99/p99.9/max, missed deadlines,
compute_s (samples in -> torques out) and read_s (SYNC -> samples in), period statistics;
pooled over the rounds, and the median over rounds of each.

Targets on the 2-core VM: p99 lateness <= 100 us and <= 2x cyclictest's p99, missed
<= 0.1 %, compute p99 <= 200 us. With `--profile auto` (default), when compute p99 misses its
target one more run is made with every call of the compute window timed
(time.monotonic_ns around each call, by wrapping the objects of that run only; nothing in the
repository is changed), and the breakdown is printed: per call, median / p99 / mean, and the
mean of each call over the slowest 1 % of cycles.

The last line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _cyclictest import find_cyclictest, merge_histograms, run_cyclictest

from drivers.bus import LOCAL_MULTICAST_GROUP
from hil.data import runlog
from hil.data.record import RUN_STATE_TRACK
from hil.ports import free_tcp_port, free_udp_port
from hil.rig import rigconfig
from hil.rig import runner as rig
from hil.robot import trajectory
from hil.robot.model import DeltaParams

PERIOD_S = 1e-3
# enable + approach (the emulator starts at the trajectory's start) + settle + hold + ramp +
# disable of a run, measured: ~1.6 s besides the trajectory itself
RUN_OVERHEAD_S = 1.6
MIN_RUN_S = 3.0  # one pick-and-place cycle and the fixed phases
MAX_RUNS_PER_BLOCK = 12
TARGETS = {"lateness_p99_us": 100.0, "ratio_p99": 2.0, "missed_pct": 0.1, "compute_p99_us": 200.0}


# ----------------------------------------------------------------------------- set-up
def trajectory_cycles(seconds: float, accel_g: float = 2.5) -> int:
    """Pick-and-place cycles (go and return) that fill `seconds` of loop time with the run's
    fixed phases around them."""
    one = trajectory.PickAndPlace(DeltaParams(), accel_g, cycles=1).tabulate(PERIOD_S).duration_s
    return max(1, math.floor((seconds - RUN_OVERHEAD_S) / one))


def rig_table(
    seconds: float,
    *,
    name: str = "rtbench",
    mode: str = "realtime",
    port: int | None = None,
    telemetry: dict | None = None,
    priority: int = 80,
) -> dict:
    """The rig config of one block: sim-target on udp_multicast, the demo's layout."""
    return {
        "rig": {"name": name, "target": "sim-target"},
        "loop": {"mode": mode},
        "realtime": {"priority": priority},
        "can": {
            "interface": "udp_multicast",
            "channel": LOCAL_MULTICAST_GROUP,
            "extra": {"port": port or free_udp_port()},
        },
        "drives": {"layout": "shared_torque"},
        "controller": {"kind": "tvf_rise"},
        "trajectory": {"accel_g": 2.5, "cycles": trajectory_cycles(seconds)},
        # as `hil demo`: shared VMs stall a process for milliseconds now and then
        "emulator": {"drive": {"sync_timeout_cycles": 50}},
        "telemetry": telemetry if telemetry is not None else {"enabled": False},
    }


def _stat_fields(path: str) -> list[str] | None:
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    return text[text.rindex(")") + 2 :].split()  # fields 3.. of proc_pid_stat(5)


def foreign_rt_tasks(root_pid: int) -> list[tuple[int, int, int, str]]:
    """Threads of other users' processes running SCHED_FIFO/SCHED_RR now: (pid, tid,
    rt priority, command line). Kernel threads and the process tree of `root_pid` (this
    benchmark, its sim-target, cyclictest, dashboard, relay) are left out. Other helpers'
    realtime loops on this 2-core machine pre-empt ours: the figures must say when."""
    ppid: dict[int, int] = {}
    cmd: dict[int, str] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        f = _stat_fields(f"/proc/{name}/stat")
        if f is None:
            continue
        ppid[int(name)] = int(f[1])
        try:
            with open(f"/proc/{name}/cmdline", "rb") as fh:
                cmd[int(name)] = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            cmd[int(name)] = ""

    def ours(pid: int) -> bool:
        seen = 0
        while pid > 1 and seen < 64:
            if pid == root_pid:
                return True
            pid = ppid.get(pid, 0)
            seen += 1
        return False

    out = []
    for pid, line in cmd.items():
        if not line or ours(pid):
            continue  # kernel thread (no command line) or ours
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            f = _stat_fields(f"/proc/{pid}/task/{tid}/stat")
            if f is None:
                continue
            policy, prio = int(f[38]), int(f[37])
            if policy in (1, 2) and prio > 1:  # SCHED_FIFO, SCHED_RR (prio 1: helper threads)
                out.append((pid, int(tid), prio, line[:120]))
    return out


class RtWatch:
    """A small process that samples `foreign_rt_tasks` every `interval_s` for the whole
    benchmark; `seen(t0, t1)` says which foreign realtime tasks ran in a time window."""

    def __init__(self, interval_s: float = 0.5) -> None:
        self._fd, self.path = tempfile.mkstemp(prefix="rt-watch-", suffix=".jsonl")
        os.close(self._fd)
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--watch-rt", str(os.getpid()), self.path, str(interval_s)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
        )

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)

    def samples(self) -> list[dict]:
        out = []
        with contextlib.suppress(OSError):
            for line in Path(self.path).read_text().splitlines():
                with contextlib.suppress(ValueError):
                    out.append(json.loads(line))
        return out

    def seen(self, t0: float, t1: float) -> list[dict]:
        """Foreign realtime tasks seen between monotonic times t0 and t1, with the share of
        the samples of that window in which each was there."""
        win = [s for s in self.samples() if t0 <= s["t"] <= t1]
        count: dict[tuple, int] = {}
        for s in win:
            for pid, _tid, prio, line in s["tasks"]:
                key = (pid, prio, line)
                count[key] = count.get(key, 0) + 1
        return [
            {"pid": k[0], "rtprio": k[1], "cmd": k[2], "share_of_samples": round(v / max(1, len(win)), 2)}
            for k, v in sorted(count.items())
        ]

    def close(self) -> None:
        self.stop()
        with contextlib.suppress(OSError):
            os.unlink(self.path)


def _watch_main(root_pid: int, path: str, interval_s: float) -> int:
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    with open(path, "a") as f:
        while not stop[0]:
            try:
                os.kill(root_pid, 0)
            except OSError:
                break
            tasks = foreign_rt_tasks(root_pid)
            # one line per thread group is enough: keep the highest priority of each process
            best: dict[int, list] = {}
            for pid, tid, prio, line in tasks:
                if pid not in best or prio > best[pid][2]:
                    best[pid] = [pid, tid, prio, line]
            f.write(json.dumps({"t": time.monotonic(), "tasks": list(best.values())}) + "\n")
            f.flush()
            time.sleep(interval_s)
    return 0


def wait_quiet(seconds: float, quiet_for_s: float = 3.0) -> dict[str, Any]:
    """Wait (up to `seconds`) until no other user's realtime process has been seen for
    `quiet_for_s`; returns how long it waited and whether it got there. The block that
    follows still reports what it met."""
    t0 = time.monotonic()
    calm_since = None
    while True:
        busy = foreign_rt_tasks(os.getpid())
        now = time.monotonic()
        if busy:
            calm_since = None
        elif calm_since is None:
            calm_since = now
        if calm_since is not None and now - calm_since >= quiet_for_s:
            return {"waited_s": round(now - t0, 1), "quiet": True}
        if now - t0 >= seconds:
            return {"waited_s": round(now - t0, 1), "quiet": False}
        time.sleep(0.5)


def load_text() -> str:
    """`uptime` of now (the machine is shared: the load at the time belongs to the figure)."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        la = os.getloadavg()
        return f"load average: {la[0]:.2f}, {la[1]:.2f}, {la[2]:.2f}"


# ----------------------------------------------------------------------------- statistics
def _us(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64) * 1e6


def dist_us(x_s: np.ndarray) -> dict[str, float]:
    x = _us(x_s)
    x = x[np.isfinite(x)]
    return {
        "median_us": float(np.median(x)),
        "p99_us": float(np.percentile(x, 99)),
        "p999_us": float(np.percentile(x, 99.9)),
        "max_us": float(x.max()),
    }


def record_stats(rec: np.ndarray) -> dict[str, Any]:
    """The timing figures of one run record (all its cycles)."""
    n = len(rec)
    per = _us(rec["period_s"][1:])
    dev = np.abs(per - PERIOD_S * 1e6)
    missed = int(np.count_nonzero(rec["missed"]))
    track = rec["run_state"] == RUN_STATE_TRACK
    # why a deadline was missed: the cycle before waited for a sample that did not come (read
    # budget + compute + record > 1 ms), or it did not (a stall of the loop itself)
    m = np.flatnonzero(rec["missed"][1:]) + 1
    after_wait = int(np.count_nonzero(rec["fresh_mask"][m - 1] != 7))
    return {
        "cycles": n,
        "track_cycles": int(track.sum()),
        "lateness": dist_us(rec["lateness_s"]),
        "lateness_track_p99_us": (
            float(np.percentile(_us(rec["lateness_s"][track]), 99)) if track.any() else None
        ),
        "missed": missed,
        "missed_pct": 100.0 * missed / n,
        "missed_after_a_cycle_missing_a_sample": after_wait,
        "compute": dist_us(rec["compute_s"]),
        "read": dist_us(rec["read_s"]),
        "period": {
            "median_us": float(np.median(per)),
            "mean_us": float(per.mean()),
            "std_us": float(per.std()),
            "min_us": float(per.min()),
            "max_us": float(per.max()),
            "p99_abs_dev_us": float(np.percentile(dev, 99)),
        },
    }


def pooled_stats(recs: list[np.ndarray]) -> dict[str, Any]:
    return record_stats(np.concatenate(recs))


def median_over(rounds: list[dict], *path: str) -> float | None:
    vals = []
    for r in rounds:
        v: Any = r
        for p in path:
            v = v[p]
        if v is not None:
            vals.append(float(v))
    return statistics.median(vals) if vals else None


# ----------------------------------------------------------------------------- one block
def run_block(
    table: dict,
    out_dir: Path,
    run_id: str,
    *,
    on_loop: Callable | None = None,
    wait_for_subscriber_s: float = 0.0,
    log: Callable[[str], None] | None = None,
) -> tuple[np.ndarray, dict, rig.RunOutcome]:
    """One complete `run_rig` of `table`; the record read back from disk."""
    cfg = rigconfig.build(table, source="bench_loop_realtime")
    msgs: list[str] = []
    outcome = rig.run_rig(
        cfg,
        out_dir=out_dir,
        run_id=run_id,
        log=log or msgs.append,
        install_signals=False,
        on_loop=on_loop,
        wait_for_subscriber_s=wait_for_subscriber_s,
    )
    rec, meta = runlog.read_run(outcome.record_path)
    if len(rec) != outcome.result.cycles:
        raise RuntimeError(f"record has {len(rec)} rows for {outcome.result.cycles} cycles")
    return rec, meta, outcome


# ----------------------------------------------------------------------------- profile
class CallTimer:
    """Times calls of the compute window of the loop, per cycle, by wrapping the attributes of
    this run's objects (instance attributes shadow the methods; module functions are put back
    after the run). Each wrapper adds two monotonic_ns calls and a store: `overhead_ns` is
    measured and reported, not subtracted."""

    def __init__(self, n_max: int) -> None:
        self.n_max = n_max
        self.t: dict[str, np.ndarray] = {}
        self.calls: dict[str, np.ndarray] = {}
        self.k = -1
        self.ctx = "sync"
        self._restore: list[tuple[Any, str, Any]] = []

    def _arrays(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self.t:
            self.t[name] = np.zeros(self.n_max, dtype=np.int64)
            self.calls[name] = np.zeros(self.n_max, dtype=np.int32)
        return self.t[name], self.calls[name]

    def wrap(self, obj: Any, attr: str, name: str, *, per_ctx: bool = False, module: bool = False) -> None:
        orig = getattr(obj, attr)
        mono = time.monotonic_ns
        me = self
        if per_ctx:
            arrs = {c: self._arrays(f"{c}.{name}") for c in ("sync", "write", "other")}

            def w(*a: Any, **kw: Any) -> Any:
                t = mono()
                try:
                    return orig(*a, **kw)
                finally:
                    tt, cc = arrs[me.ctx]
                    tt[me.k] += mono() - t
                    cc[me.k] += 1
        else:
            tt, cc = self._arrays(name)

            def w(*a: Any, **kw: Any) -> Any:
                t = mono()
                try:
                    return orig(*a, **kw)
                finally:
                    tt[me.k] += mono() - t
                    cc[me.k] += 1

        setattr(obj, attr, w)
        if module:
            self._restore.append((obj, attr, orig))

    def restore(self) -> None:
        for obj, attr, orig in self._restore:
            setattr(obj, attr, orig)
        self._restore.clear()

    def install(self, loop: Any) -> None:
        """Wrap what one cycle of `loop` calls between 'samples in' and 'torques out'."""
        import can.interfaces.udp_multicast.bus as udp_bus

        from hil.robot import model

        io, master, sup = loop.io, loop.io.master, loop.supervisor
        me = self
        orig_begin, orig_write = io.begin_cycle, io.write

        def begin_cycle() -> None:
            me.k += 1
            me.ctx = "sync"
            orig_begin()
            me.ctx = "other"

        # CPU time of the loop thread and its involuntary context switches over the compute
        # window (end of io.read -> end of io.write): wall time minus CPU time is time the
        # thread did not run (pre-empted, interrupts, or the vCPU not running)
        cpu = self.cpu_ns = np.zeros(self.n_max, dtype=np.int64)
        ivcs = self.nivcsw = np.zeros(self.n_max, dtype=np.int32)
        thread_ns = time.thread_time_ns
        rusage = resource.getrusage
        who = resource.RUSAGE_THREAD
        orig_read = io.read
        mark = [0, 0]

        def read(deadline_ns: int, fb: Any) -> None:
            orig_read(deadline_ns, fb)
            mark[0] = thread_ns()
            mark[1] = rusage(who).ru_nivcsw

        def write(tau: np.ndarray) -> None:
            me.ctx = "write"
            orig_write(tau)
            me.ctx = "other"
            cpu[me.k] = thread_ns() - mark[0]
            ivcs[me.k] = rusage(who).ru_nivcsw - mark[1]

        io.begin_cycle = begin_cycle
        io.read = read
        io.write = write
        # top level of the compute window (hil/control/loop.py, between t_read and t1)
        self.wrap(model, "fk_kernel", "fk_kernel", module=True)
        self.wrap(sup, "check_feedback", "supervisor.check_feedback")
        self.wrap(io, "poll_events", "io.poll_events")
        self.wrap(sup, "check_timing", "supervisor.check_timing")
        self.wrap(loop.controller, "step", "controller.step")
        self.wrap(sup, "check_command", "supervisor.check_command")
        self.wrap(io, "write", "io.write")
        # inside io.write -> CyclicMaster.send_torques
        self.wrap(master, "_step_walkers", "master._step_walkers")
        self.wrap(master, "_send", "master._send", per_ctx=True)
        bus = master.bus
        self.wrap(bus, "send", "bus.send (own-frame tag)", per_ctx=True)
        inner = getattr(bus, "inner", None)
        if inner is not None and hasattr(inner, "_multicast"):
            self.wrap(udp_bus, "pack_message", "pack_message (msgpack)", per_ctx=True, module=True)
            self.wrap(inner._multicast, "send", "socket.sendto", per_ctx=True)

    @staticmethod
    def overhead_ns(n: int = 20000) -> float:
        """Cost of one wrapped call of an empty function, minus the bare call [ns]."""
        tt = np.zeros(1, dtype=np.int64)
        mono = time.monotonic_ns

        def f() -> None:
            return None

        def w() -> None:
            t = mono()
            try:
                return f()
            finally:
                tt[0] += mono() - t

        t0 = time.perf_counter_ns()
        for _ in range(n):
            f()
        t1 = time.perf_counter_ns()
        for _ in range(n):
            w()
        t2 = time.perf_counter_ns()
        return ((t2 - t1) - (t1 - t0)) / n


TOP_LEVEL = (
    "fk_kernel",
    "supervisor.check_feedback",
    "io.poll_events",
    "supervisor.check_timing",
    "controller.step",
    "supervisor.check_command",
    "io.write",
)


def breakdown(timer: CallTimer, rec: np.ndarray) -> dict[str, Any]:
    """Per call: median / p99 / mean over the cycles, and the mean over the slowest 1 % of
    cycles (by compute_s). Rows of the compute window's top level add up, with the rest of the
    loop body ('loop body, not in a call'), to compute_s."""
    n = len(rec)
    compute_us = _us(rec["compute_s"])
    slow = compute_us >= np.percentile(compute_us, 99)
    ctl = rec["run_state"] <= 2  # approach, track, hold: the controller runs

    def row(us: np.ndarray, calls: np.ndarray) -> dict[str, float]:
        return {
            "median_us": round(float(np.median(us)), 2),
            "p99_us": round(float(np.percentile(us, 99)), 2),
            "mean_us": round(float(us.mean()), 2),
            "mean_us_slowest_1pct": round(float(us[slow].mean()), 2),
            "calls_per_cycle": round(float(calls.mean()), 3),
        }

    out: dict[str, Any] = {}
    top_sum = np.zeros(n)
    for name in TOP_LEVEL:
        us = timer.t[name][:n] / 1e3
        top_sum += us
        out[name] = row(us, timer.calls[name][:n])
    out["loop body, not in a call"] = row(compute_us - top_sum, np.ones(n))
    out["compute_s (record)"] = row(compute_us, np.ones(n))
    inner = {}
    for name in sorted(timer.t):
        if name in TOP_LEVEL or name.startswith(("sync.", "other.")):
            continue
        inner[name] = row(timer.t[name][:n] / 1e3, timer.calls[name][:n])
    sync = {
        name: row(timer.t[name][:n] / 1e3, timer.calls[name][:n])
        for name in sorted(timer.t)
        if name.startswith("sync.")
    }
    ctl_us = compute_us[ctl]
    cpu_us = timer.cpu_ns[:n] / 1e3
    off_cpu = np.maximum(0.0, compute_us - cpu_us)
    ivcs = timer.nivcsw[:n]
    return {
        "thread_cpu_in_compute_window": {
            "cpu_us": row(cpu_us, np.ones(n)),
            "wall_minus_cpu_us": row(off_cpu, np.ones(n)),
            "cycles_with_involuntary_switch": int(np.count_nonzero(ivcs)),
            "slowest_1pct_with_involuntary_switch": int(np.count_nonzero(ivcs[slow])),
            "slowest_1pct_cycles": int(slow.sum()),
            "note": "cpu_us includes 2 clock reads and 2 getrusage calls of this instrument",
        },
        "cycles": n,
        "compute_window": out,
        "inside_io_write": inner,
        "in_begin_cycle_sync_not_in_compute": sync,
        "compute_p99_us_controller_cycles": float(np.percentile(ctl_us, 99)) if ctl_us.size else None,
        "wrapper_overhead_ns_per_call": round(CallTimer.overhead_ns(), 1),
    }


def profile_run(seconds: float, out_dir: Path) -> dict[str, Any]:
    table = rig_table(seconds)
    holder: dict[str, CallTimer] = {}

    def on_loop(loop: Any) -> None:
        t = CallTimer(len(loop.rows))
        t.install(loop)
        holder["t"] = t

    # one run, repeated (up to 3 times) while a stall stops it before half its cycles
    best = None
    for attempt in range(3):
        try:
            rec, _meta, outcome = run_block(
                table, out_dir, f"profile{attempt}-{os.getpid()}", on_loop=on_loop
            )
        finally:
            if "t" in holder:
                holder["t"].restore()
        if best is None or len(rec) > len(best[0]):
            best = (rec, outcome, holder["t"])
        if len(rec) >= 0.5 * seconds / PERIOD_S:
            break
    rec, outcome, timer = best
    res = breakdown(timer, rec)
    res["end_reason"] = outcome.result.end_reason
    res["timing_of_the_profiled_run"] = record_stats(rec)
    return res


def print_breakdown(b: dict[str, Any]) -> None:
    print(
        f"profile ({b['cycles']} cycles; wrapper overhead {b['wrapper_overhead_ns_per_call']} ns a call, "
        "included): median / p99 / mean / mean over the slowest 1 % [us], calls per cycle"
    )
    tc = b["thread_cpu_in_compute_window"]
    for name in ("cpu_us", "wall_minus_cpu_us"):
        r = tc[name]
        print(
            f"  thread {name:27s} {r['median_us']:8.2f} {r['p99_us']:8.2f} {r['mean_us']:8.2f} "
            f"{r['mean_us_slowest_1pct']:8.2f}"
        )
    print(
        f"  involuntary context switches in the window: {tc['cycles_with_involuntary_switch']} cycles "
        f"({tc['slowest_1pct_with_involuntary_switch']} of the slowest {tc['slowest_1pct_cycles']})"
    )
    for section in ("compute_window", "inside_io_write", "in_begin_cycle_sync_not_in_compute"):
        print(f"  {section}:")
        for name, r in b[section].items():
            print(
                f"    {name:34s} {r['median_us']:8.2f} {r['p99_us']:8.2f} {r['mean_us']:8.2f} "
                f"{r['mean_us_slowest_1pct']:8.2f}   x{r['calls_per_cycle']}"
            )


# ----------------------------------------------------------------------------- emulator probe
def _sim_probe_main(npz_path: str, argv: list[str]) -> int:
    """`sim-target` with a record of every SYNC it handled: the kernel's receive timestamp
    of the datagram (SO_TIMESTAMPNS, as python-can gives it), the time its handler started
    and ended; saved at exit with the process's context switch counts (getrusage)."""
    import atexit
    import ctypes

    from sim_target import emulator as em
    from sim_target.cli import main as sim_main

    n = 1_000_000
    ncpu = os.cpu_count() or 1
    # Per handled SYNC, what the scheduler says of the emulator thread: its run time and its
    # run-queue wait (/proc/thread-self/schedstat: a runnable task not run counts as wait) at
    # the handler's start, the CPU it ran on, and every CPU's steal ticks (/proc/stat: time
    # the hypervisor ran something else) read after the handler (not delaying the reply).
    run_ns = np.zeros(n, dtype=np.int64)
    wait_ns = np.zeros(n, dtype=np.int64)
    cpu_of = np.zeros(n, dtype=np.int16)
    steal = np.zeros((n, ncpu), dtype=np.int64)
    libc = ctypes.CDLL(None, use_errno=True)
    sched_fd: list[int] = []
    stat_fd = os.open("/proc/stat", os.O_RDONLY)
    t_kernel = np.zeros(n)  # CLOCK_REALTIME [s]
    t_seen = np.zeros(n)  # CLOCK_REALTIME [s], when the emulator took the SYNC
    t_in = np.zeros(n, dtype=np.int64)  # CLOCK_MONOTONIC [ns], handler start
    t_out = np.zeros(n, dtype=np.int64)
    ks, kh = [0], [0]
    orig_on = em.DeltaEmulator._on_message
    orig_handler = em.DeltaEmulator._sync_handler

    def on_message(self: Any, msg: Any) -> Any:
        if msg.arbitration_id == 0x80 and ks[0] < n:
            t_kernel[ks[0]] = msg.timestamp
            t_seen[ks[0]] = time.time()
            ks[0] += 1
        return orig_on(self, msg)

    def sync_handler(self: Any, group: Any, *, steps_plant: bool) -> Any:
        h = orig_handler(self, group, steps_plant=steps_plant)
        if not steps_plant:
            return h
        mono = time.monotonic_ns

        def on_sync(data: bytes, now: float) -> None:
            i = kh[0]
            if i < n:
                t_in[i] = mono()
                if not sched_fd:  # the thread that handles SYNCs: open its own file
                    sched_fd.append(os.open("/proc/thread-self/schedstat", os.O_RDONLY))
                f = os.pread(sched_fd[0], 128, 0).split()
                run_ns[i], wait_ns[i] = int(f[0]), int(f[1])
                cpu_of[i] = libc.sched_getcpu()
            h(data, now)
            if i < n:
                t_out[i] = mono()
                kh[0] = i + 1
                lines = os.pread(stat_fd, 8192, 0).split(b"\n")
                for c in range(ncpu):
                    steal[i, c] = int(lines[1 + c].split()[8])

        return on_sync

    em.DeltaEmulator._on_message = on_message
    em.DeltaEmulator._sync_handler = sync_handler

    def save() -> None:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        np.savez(
            npz_path,
            t_kernel=t_kernel[: ks[0]],
            t_seen=t_seen[: ks[0]],
            t_in=t_in[: kh[0]],
            t_out=t_out[: kh[0]],
            nivcsw=ru.ru_nivcsw,
            nvcsw=ru.ru_nvcsw,
            run_ns=run_ns[: kh[0]],
            wait_ns=wait_ns[: kh[0]],
            cpu=cpu_of[: kh[0]],
            steal=steal[: kh[0]],
        )

    atexit.register(save)
    return sim_main(argv)


def _start_stall_watchers(tmp: Path, seconds: float) -> list[tuple[subprocess.Popen, Path]]:
    """One `_stall_watch.py` per CPU, started and sampling before this returns."""
    out = []
    script = Path(__file__).with_name("_stall_watch.py")
    for cpu in sorted(os.sched_getaffinity(0)):
        npz = tmp / f"stall-cpu{cpu}.npz"
        argv = [sys.executable, str(script), str(npz), str(cpu), str(seconds)]
        out.append((subprocess.Popen(argv, stdin=subprocess.DEVNULL), npz))
    t_end = time.monotonic() + 60
    while not all(Path(f"{npz}.ready").exists() for _p, npz in out):
        if time.monotonic() > t_end or any(p.poll() is not None for p, _n in out):
            raise RuntimeError("the stall watchers did not start")
        time.sleep(0.02)
    return out


def probe_emulator(seconds: float, out_dir: Path, tag: str, priority: int = 80) -> dict[str, Any]:
    """One run of the benchmark's rig with the emulator started by this script (the rig's
    `target = "drives"`: nothing spawned by the rig), with its SYNC handling recorded, to
    see who stalls when a run stops on feedback loss: the emulator (our loop on time) or our
    loop. Same bus, priorities (SCHED_FIFO priority - 10 for the emulator) and options."""
    table = rig_table(seconds, priority=priority)
    cfg = rigconfig.build(table, source="bench_loop_realtime --probe-emulator")
    tmp = Path(tempfile.mkdtemp(prefix="emu-probe-", dir=out_dir))
    toml = tmp / "sim-target.toml"
    toml.write_text(rig.sim_target_toml(cfg))
    npz = tmp / "emulator.npz"
    proc = subprocess.Popen(
        [sys.executable, __file__, "--sim-target-probe", str(npz), "--config", str(toml)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(proc.pid, os.SCHED_FIFO, os.sched_param(max(1, priority - 10)))
        buf, t_end = b"", time.monotonic() + 30
        os.set_blocking(proc.stdout.fileno(), False)
        while b"ready" not in buf:
            if proc.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"probe sim-target did not start: {buf.decode()[-500:]}")
            buf += proc.stdout.read() or b""
            time.sleep(0.02)
        sync_mono = np.zeros(round(2 * seconds / PERIOD_S) + 20_000, dtype=np.int64)
        sync_wall = np.zeros(len(sync_mono))
        k = [0]

        def on_loop(loop: Any) -> None:
            io = loop.io
            orig = io.begin_cycle

            def begin_cycle() -> None:
                j = k[0]
                if j < len(sync_mono):
                    sync_mono[j] = time.monotonic_ns()
                    sync_wall[j] = time.time()
                    k[0] = j + 1
                orig()

            io.begin_cycle = begin_cycle

        drives = dict(
            table,
            rig=dict(table["rig"], target="drives"),
            drives=dict(table.get("drives", {}), first_run_check=False),  # a sim-target (hil.rig.first_run)
        )
        watchers = _start_stall_watchers(tmp, seconds + 20.0)
        try:
            rec, _meta, outcome = run_block(drives, out_dir, f"probe{tag}-{os.getpid()}", on_loop=on_loop)
        finally:
            for w, _npz in watchers:
                w.send_signal(signal.SIGINT)  # the watcher saves its samples and ends
        stalls_by_cpu: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for w, npz_w in watchers:
            w.wait(timeout=30)
            with contextlib.suppress(OSError, ValueError):
                z = np.load(npz_w)
                stalls_by_cpu[int(z["cpu"])] = (z["due"], z["late"])
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    d = np.load(npz)
    return probe_figures(
        d, sync_mono[: k[0]], sync_wall[: k[0]], rec, outcome.result.end_reason, stalls_by_cpu
    )


def _watcher_stall_ms(
    watch: dict[int, tuple[np.ndarray, np.ndarray]], cpu: int, t0: int, t1: int
) -> float | None:
    """The longest time the stall watcher pinned to `cpu` was not run, over the watcher's
    deadlines in [t0, t1] (monotonic ns) [ms]; None without a watcher there."""
    if cpu not in watch:
        return None
    due, late = watch[cpu]
    sel = (due >= t0 - 1_000_000) & (due <= t1)
    return float(late[sel].max() / 1e6) if sel.any() else 0.0


def _transit(sent_wall: np.ndarray, kernel_wall: np.ndarray) -> dict[str, float] | None:
    """Our loop's SYNC sent -> in the emulator's socket [us], each received SYNC against the
    last one sent before it (both CLOCK_REALTIME)."""
    if not len(sent_wall) or not len(kernel_wall):
        return None
    m = np.searchsorted(sent_wall, kernel_wall) - 1
    ok = m >= 0
    us = (kernel_wall[ok] - sent_wall[m[ok]]) * 1e6
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def _in_window(w: tuple[np.ndarray, np.ndarray], t_in: np.ndarray, what: str) -> float | int | None:
    due, late = w
    if len(t_in) < 2:
        return None
    # from the second SYNC: the first gap is the start-up (our loop's mlockall at SCHED_FIFO
    # 80 held a watcher for 186 ms there, between the bring-up's first SYNC and the loop's)
    sel = (due >= t_in[1]) & (due <= t_in[-1])
    if what == "count":
        return int((late[sel] > 2_500_000).sum())
    return round(float(late[sel].max() / 1e6), 3) if sel.any() else None


def classify_gap(gap_ms: float, wait_ms: float, cpu_stall_ms: float | None, steal_ticks: int) -> str:
    """Why the emulator handled no SYNC for gap_ms while our loop sent them on time:
    - "runnable, not run": its run-queue wait grew by half the gap or more (another task of
      this machine had its CPU: contention we can act on);
    - "CPU not running": the stall watcher pinned to the CPU it woke on was itself not run
      for half the gap or more, or the hypervisor counted steal ticks meanwhile (the vCPU
      was paused: the machine's own stall);
    - "wake-up late": neither (the datagram's wake-up came late to a CPU that ran)."""
    if wait_ms >= 0.5 * gap_ms:
        return "runnable, not run"
    if (cpu_stall_ms is not None and cpu_stall_ms >= 0.5 * gap_ms) or steal_ticks > 0:
        return "CPU not running"
    return "wake-up late"


def probe_figures(
    d: Any,
    sync_mono: np.ndarray,
    sync_wall: np.ndarray,
    rec: np.ndarray,
    end: str,
    watch: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict:
    watch = watch or {}
    t_in = d["t_in"]
    has_sched = "wait_ns" in d and len(d["wait_ns"]) == len(t_in)
    gaps_us = np.diff(t_in) / 1e3
    wake_us = (d["t_seen"] - d["t_kernel"]) * 1e6  # datagram in the socket -> emulator takes it
    per_us = np.diff(sync_mono) / 1e3  # our loop's SYNC to SYNC
    stalls = []
    for j in np.flatnonzero(gaps_us[1:] > 2500.0) + 1:  # the first gap is the start-up
        # our loop's periods around the emulator's gap: was the loop on time meanwhile?
        m = int(np.searchsorted(sync_mono, t_in[j]))
        around = per_us[max(0, m - 6) : m + 2]
        g = {
            "gap_us": round(float(gaps_us[j]), 0),
            "loop_max_period_us_around": round(float(around.max()), 0) if around.size else None,
            "wake_delay_us_after": round(float(wake_us[j]), 0) if j < len(wake_us) else None,
        }
        if has_sched:
            cpu = int(d["cpu"][j])
            wait_ms = float(d["wait_ns"][j] - d["wait_ns"][j - 1]) / 1e6
            stall = _watcher_stall_ms(watch, cpu, int(t_in[j - 1]), int(t_in[j]))
            others = [_watcher_stall_ms(watch, c, int(t_in[j - 1]), int(t_in[j])) for c in watch if c != cpu]
            ticks = int((d["steal"][j] - d["steal"][j - 1]).sum())
            g.update(
                cpu_before=int(d["cpu"][j - 1]),
                cpu=cpu,
                run_queue_wait_ms=round(wait_ms, 3),
                watcher_stall_ms_same_cpu=None if stall is None else round(stall, 3),
                watcher_stall_ms_other_cpus=[round(x, 3) for x in others if x is not None],
                steal_ticks=ticks,
                cause=classify_gap(gaps_us[j] / 1e3, wait_ms, stall, ticks),
            )
        # The SYNC that ended the gap: when our loop sent it and when it reached the
        # emulator's socket (kernel timestamp), both CLOCK_REALTIME: a gap with the emulator
        # ready and the SYNC late on the way is the network stack's, not the emulator's.
        if j < len(d["t_kernel"]):
            m_sent = int(np.searchsorted(sync_wall, d["t_kernel"][j])) - 1
            if 0 <= m_sent < len(sync_wall):
                g["sync_in_socket_after_sent_us"] = round(
                    float((d["t_kernel"][j] - sync_wall[m_sent]) * 1e6), 0
                )
                # the loop's SYNCs sent during the gap, and how many reached the socket then
                t0w, t1w = d["t_kernel"][j - 1], d["t_kernel"][j]
                g["syncs_sent_in_gap"] = int(((sync_wall > t0w) & (sync_wall < t1w)).sum())
        stalls.append(g)
    on_time = [
        s
        for s in stalls
        if s["loop_max_period_us_around"] is not None and s["loop_max_period_us_around"] < 1100
    ]
    return {
        "end_reason": end,
        "cycles": len(rec),
        "emulator_syncs": len(t_in),
        "syncs_sent": len(sync_wall),
        "syncs_in_emulator_socket": len(d["t_kernel"]),
        "sync_transit_us": _transit(sync_wall, d["t_kernel"]),
        "emulator_involuntary_switches": int(d["nivcsw"]),
        "emulator_voluntary_switches": int(d["nvcsw"]),
        "wake_delay_us": {
            "median": float(np.median(wake_us)),
            "p99": float(np.percentile(wake_us, 99)),
            "max": float(wake_us.max()),
        },
        "handler_us": {
            "median": float(np.median((d["t_out"] - t_in) / 1e3)),
            "p99": float(np.percentile((d["t_out"] - t_in) / 1e3, 99)),
        },
        "emulator_gaps_over_2_5ms": len(stalls),
        "emulator_gaps_with_our_loop_on_time": len(on_time),
        "longest_gap_us": max((s["gap_us"] for s in stalls), default=0.0),
        "causes_of_gaps_with_our_loop_on_time": {
            c: sum(1 for s in on_time if s.get("cause") == c)
            for c in ("runnable, not run", "CPU not running", "wake-up late")
        },
        # over the emulator's SYNC handling only (see _in_window)
        "watcher_max_stall_ms": {c: _in_window(w, t_in, "max") for c, w in watch.items()},
        "watcher_stalls_over_2_5ms": {c: _in_window(w, t_in, "count") for c, w in watch.items()},
        "gaps": stalls[:20],
    }


# ----------------------------------------------------------------------------- main
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="loop time in total (and cyclictest's)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating blocks of each")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (ours and cyclictest)")
    ap.add_argument("--profile", choices=("auto", "on", "off"), default="auto")
    ap.add_argument("--profile-seconds", type=float, default=10.0)
    ap.add_argument("--telemetry", action="store_true", help="telemetry on (relay process, no subscriber)")
    ap.add_argument("--no-cyclictest", action="store_true")
    ap.add_argument(
        "--probe-emulator",
        type=int,
        default=0,
        metavar="RUNS",
        help="instead of the benchmark: RUNS runs of --seconds each with the emulator's SYNC handling "
        "recorded (who stalls when a run stops early)",
    )
    ap.add_argument(
        "--wait-quiet",
        type=float,
        default=60.0,
        help="before each block wait up to this long [s] for other users' realtime processes to end",
    )
    ap.add_argument("--out", help="folder of the run records (default: a temporary folder)")
    args = ap.parse_args()
    if not args.seconds > 0 or args.rounds < 1 or not 1 <= args.priority <= 99:
        ap.error("need --seconds > 0, --rounds >= 1, --priority 1..99")
    block_s = args.seconds / (1 if args.probe_emulator else args.rounds)
    if block_s < RUN_OVERHEAD_S + 1.2:
        ap.error(f"--seconds / --rounds = {block_s:.1f} s: give >= {RUN_OVERHEAD_S + 1.2:.1f} s a block")

    tmp = tempfile.TemporaryDirectory(prefix="bench-loop-rt-")
    out_dir = Path(args.out) if args.out else Path(tmp.name)
    if args.probe_emulator > 0:
        return probe_main(args, out_dir, tmp)
    ct_bin, ct_msg = (None, "skipped (--no-cyclictest)")
    if not args.no_cyclictest:
        ct_bin, ct_msg = find_cyclictest(install=True)
    up_before = load_text()
    print(f"cyclictest: {ct_msg}", flush=True)
    print(f"machine (shared with other users): {up_before}", flush=True)
    tel = {"enabled": True, "listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]} if args.telemetry else None
    print(
        f"{args.rounds} rounds: loop block of {block_s:.1f} s "
        f"({trajectory_cycles(block_s)} pick-and-place cycles) then cyclictest {block_s:.1f} s",
        flush=True,
    )

    watch = RtWatch()
    rounds, recs, ct_parts, rt_warn, ends = [], [], [], [], []
    rmse_runs: list[tuple[float, int]] = []
    for r in range(args.rounds):
        if args.wait_quiet > 0:
            q = wait_quiet(args.wait_quiet)
            if not q["quiet"]:
                print(f"         (other users' realtime processes still running after {q['waited_s']} s)")
        t0 = time.monotonic()
        # A run that the supervisor stops early (a stall of this machine starves the emulator
        # for >= 3 cycles: feedback loss) is followed by another until the block holds its
        # cycles: the defaults of the safety supervisor stay as they are, and the stops are
        # counted (a figure of their own).
        block_recs, block_ends, n = [], [], 0
        while n < block_s / PERIOD_S and len(block_ends) < MAX_RUNS_PER_BLOCK:
            left_s = max(MIN_RUN_S, block_s - n * PERIOD_S)
            rec, _meta, outcome = run_block(
                rig_table(left_s, priority=args.priority, telemetry=tel),
                out_dir,
                f"round{r}-{len(block_ends)}-{os.getpid()}",
            )
            block_recs.append(rec)
            block_ends.append(outcome.result.end_reason)
            if outcome.result.end_reason == "completed":
                rmse_runs.append((outcome.summary.get("rmse_x_mm"), _meta["config"]["trajectory"]["cycles"]))
            n += len(rec)
            rt_warn = outcome.rt_warnings
        rec = np.concatenate(block_recs)
        st = record_stats(rec)
        st["foreign_rt"] = watch.seen(t0, time.monotonic())
        st["runs"] = len(block_ends)
        st["end_reasons"] = block_ends
        st["stops"] = sum(e != "completed" for e in block_ends)
        rounds.append(st)
        recs.append(rec)
        ends.extend(block_ends)
        la, cp = st["lateness"], st["compute"]
        print(
            f"round {r + 1}: loop       lateness median {la['median_us']:6.1f} p99 {la['p99_us']:7.1f} "
            f"p99.9 {la['p999_us']:7.1f} max {la['max_us']:8.1f} us; missed {st['missed']} "
            f"({st['missed_pct']:.3f} %); compute p99 {cp['p99_us']:.1f} us, read p99 "
            f"{st['read']['p99_us']:.1f} us; {st['cycles']} cycles in {st['runs']} runs, "
            f"{st['stops']} stopped early",
            flush=True,
        )
        for e in block_ends:
            if e != "completed":
                print(f"         stop: {e}", flush=True)
        print_foreign(st["foreign_rt"])
        if ct_bin:
            t0 = time.monotonic()
            part = run_cyclictest(ct_bin, block_s, 1000, args.priority, None)
            part["foreign_rt"] = watch.seen(t0, time.monotonic())
            part["over_period_pct"] = over_period_pct(part)
            ct_parts.append(part)
            print(
                f"round {r + 1}: cyclictest latency median {part['median_us']:6.1f} p99 "
                f"{part['p99_us']:7.1f} p99.9 {part['p999_us']} max {part['max_us']:8.1f} us; "
                f">= 1 period late {part['over_period_pct']:.3f} %",
                flush=True,
            )
            print_foreign(part["foreign_rt"])

    pooled = pooled_stats(recs)
    result: dict[str, Any] = {
        "bench": "loop_realtime",
        "seconds": args.seconds,
        "rounds": args.rounds,
        "block_s": block_s,
        "trajectory_cycles_per_block": trajectory_cycles(block_s),
        "telemetry": bool(args.telemetry),
        "uptime_before": up_before,
        "rt_warnings": rt_warn,
        "pooled": pooled,
        "median_over_rounds": {
            "lateness_median_us": median_over(rounds, "lateness", "median_us"),
            "lateness_p99_us": median_over(rounds, "lateness", "p99_us"),
            "lateness_p999_us": median_over(rounds, "lateness", "p999_us"),
            "lateness_max_us": median_over(rounds, "lateness", "max_us"),
            "missed_pct": median_over(rounds, "missed_pct"),
            "compute_p99_us": median_over(rounds, "compute", "p99_us"),
            "read_p99_us": median_over(rounds, "read", "p99_us"),
        },
        "rounds_detail": rounds,
        "runs": len(ends),
        "runs_stopped_early": sum(e != "completed" for e in ends),
        "stops_per_minute_of_loop": 60.0
        * sum(e != "completed" for e in ends)
        / (pooled["cycles"] * PERIOD_S),
    }
    ratio = None
    if ct_parts:
        ct = merge_histograms(ct_parts)
        ct["over_period_pct"] = over_period_pct(ct)
        ct.pop("histogram")
        ct["rounds_p99_us"] = [p["p99_us"] for p in ct_parts]
        ct["rounds_over_period_pct"] = [p["over_period_pct"] for p in ct_parts]
        ct["rounds_foreign_rt"] = [p["foreign_rt"] for p in ct_parts]
        for p in ct_parts:
            p.pop("histogram", None)
        result["cyclictest"] = ct
        if ct["p99_us"]:
            ratio = pooled["lateness"]["p99_us"] / ct["p99_us"]
        per_round = [
            rr["lateness"]["p99_us"] / p["p99_us"]
            for rr, p in zip(rounds, ct_parts, strict=True)
            if p["p99_us"]
        ]
        result["ratio_p99_ours_over_cyclictest_per_round"] = per_round
        result["ratio_p99_ours_over_cyclictest_median_over_rounds"] = (
            statistics.median(per_round) if per_round else None
        )
    else:
        result["cyclictest"] = None
        result["cyclictest_skipped"] = ct_msg
    result["ratio_p99_ours_over_cyclictest"] = ratio
    result["targets"] = {
        "lateness_p99_le_100us": pooled["lateness"]["p99_us"] <= TARGETS["lateness_p99_us"],
        "lateness_p99_le_2x_cyclictest": None if ratio is None else ratio <= TARGETS["ratio_p99"],
        "missed_le_0.1pct": pooled["missed_pct"] <= TARGETS["missed_pct"],
        "compute_p99_le_200us": pooled["compute"]["p99_us"] <= TARGETS["compute_p99_us"],
    }
    pl = pooled["lateness"]
    print(
        f"loop (pooled, {pooled['cycles']} cycles): lateness median {pl['median_us']:.1f} "
        f"p99 {pl['p99_us']:.1f} "
        f"p99.9 {pl['p999_us']:.1f} max {pl['max_us']:.1f} us; missed {pooled['missed']} "
        f"({pooled['missed_pct']:.3f} %); compute median {pooled['compute']['median_us']:.1f} p99 "
        f"{pooled['compute']['p99_us']:.1f} us; read median {pooled['read']['median_us']:.1f} p99 "
        f"{pooled['read']['p99_us']:.1f} us; period median {pooled['period']['median_us']:.1f} us, "
        f"std {pooled['period']['std_us']:.1f} us, p99 |dev| {pooled['period']['p99_abs_dev_us']:.1f} us"
    )
    if result["cyclictest"]:
        ct = result["cyclictest"]
        print(
            f"cyclictest (pooled): median {ct['median_us']} p99 {ct['p99_us']} p99.9 {ct['p999_us']} "
            f"max {ct['max_us']} us; ratio p99 ours / cyclictest "
            f"{ratio if ratio is None else round(ratio, 2)}"
        )
    print("targets: " + ", ".join(f"{k} {v}" for k, v in result["targets"].items()), flush=True)

    # tracking against the deterministic run: the same rig in lockstep, per trajectory length
    ratios = []
    for cycles in sorted({c for _, c in rmse_runs}):
        ls = rig_table(3.0, mode="lockstep")
        ls["trajectory"]["cycles"] = cycles
        _r, _m, o = run_block(ls, out_dir, f"lockstep{cycles}-{os.getpid()}")
        ratios += [x / o.summary["rmse_x_mm"] for x, c in rmse_runs if c == cycles and x is not None]
    if ratios:
        result["rmse_x_realtime_over_lockstep"] = {
            "completed_runs": len(ratios),
            "median": statistics.median(ratios),
            "min": min(ratios),
            "max": max(ratios),
        }
        print(
            f"RMSE_x realtime / lockstep over {len(ratios)} completed runs: median "
            f"{statistics.median(ratios):.3f}, range {min(ratios):.3f}..{max(ratios):.3f}",
            flush=True,
        )
    compute_ok = result["targets"]["compute_p99_le_200us"]
    do_profile = args.profile == "on" or (args.profile == "auto" and not compute_ok)
    if do_profile:
        print(f"profiling one more run of {args.profile_seconds:.0f} s (compute window, call by call)")
        if args.wait_quiet > 0:
            wait_quiet(args.wait_quiet)
        t0 = time.monotonic()
        b = profile_run(args.profile_seconds, out_dir)
        b["foreign_rt"] = watch.seen(t0, time.monotonic())
        print_breakdown(b)
        print_foreign(b["foreign_rt"])
        result["profile"] = b
    watch.close()
    result["foreign_rt_any_block"] = any(rr["foreign_rt"] for rr in rounds) or any(
        p["foreign_rt"] for p in ct_parts
    )
    result["uptime_after"] = load_text()
    print(json.dumps(result))
    tmp.cleanup()
    return 0


def probe_main(args: argparse.Namespace, out_dir: Path, tmp: tempfile.TemporaryDirectory) -> int:
    up = load_text()
    print(f"machine (shared with other users): {up}", flush=True)
    watch = RtWatch()
    runs = []
    for i in range(args.probe_emulator):
        if args.wait_quiet > 0:
            wait_quiet(args.wait_quiet)
        t0 = time.monotonic()
        r = probe_emulator(args.seconds, out_dir, str(i), args.priority)
        r["foreign_rt"] = watch.seen(t0, time.monotonic())
        runs.append(r)
        w = r["wake_delay_us"]
        print(
            f"run {i + 1}: {r['cycles']} cycles, {r['end_reason'][:70]}; emulator: wake-up after the SYNC "
            f"datagram median {w['median']:.0f} p99 {w['p99']:.0f} max {w['max']:.0f} us, "
            f"{r['emulator_gaps_over_2_5ms']} SYNC gaps > 2.5 ms ({r['emulator_gaps_with_our_loop_on_time']} "
            f"with our loop on time), longest {r['longest_gap_us'] / 1e3:.1f} ms, involuntary switches "
            f"{r['emulator_involuntary_switches']}; SYNCs sent {r['syncs_sent']}, in its socket "
            f"{r['syncs_in_emulator_socket']}, transit {r['sync_transit_us']}; "
            f"causes {r['causes_of_gaps_with_our_loop_on_time']}; "
            f"stall watchers: max {r['watcher_max_stall_ms']} ms, > 2.5 ms {r['watcher_stalls_over_2_5ms']}",
            flush=True,
        )
        print_foreign(r["foreign_rt"])
    watch.close()
    gaps = sum(r["emulator_gaps_over_2_5ms"] for r in runs)
    result = {
        "bench": "loop_realtime_probe_emulator",
        "runs": runs,
        "uptime_before": up,
        "uptime_after": load_text(),
        "runs_stopped_early": sum(r["end_reason"] != "completed" for r in runs),
        "emulator_gaps_over_2_5ms": gaps,
        "emulator_gaps_with_our_loop_on_time": sum(r["emulator_gaps_with_our_loop_on_time"] for r in runs),
        "emulator_involuntary_switches_median": statistics.median(
            r["emulator_involuntary_switches"] for r in runs
        ),
        "loop_minutes": sum(r["cycles"] for r in runs) * PERIOD_S / 60.0,
        "causes_of_gaps_with_our_loop_on_time": {
            c: sum(r["causes_of_gaps_with_our_loop_on_time"][c] for r in runs)
            for c in ("runnable, not run", "CPU not running", "wake-up late")
        },
    }
    result["stops_per_minute_of_loop"] = (
        result["runs_stopped_early"] / result["loop_minutes"] if result["loop_minutes"] else None
    )
    print(json.dumps(result))
    tmp.cleanup()
    return 0


def over_period_pct(ct: dict, period_us: int = 1000) -> float:
    """Share of cyclictest's cycles that woke a whole period or more late (what our loop
    counts as a missed deadline), from its histogram and overflows [%]."""
    hist = ct["histogram"]
    late = sum(v for k, v in hist.items() if k >= period_us) + ct["overflows"]
    return 100.0 * late / ct["cycles"] if ct["cycles"] else 0.0


def print_foreign(seen: list[dict]) -> None:
    if seen:
        print(
            "         foreign realtime processes during this block: "
            + "; ".join(
                f"pid {s['pid']} FIFO {s['rtprio']} ({s['share_of_samples']:.0%}) {s['cmd'][:60]}"
                for s in seen
            ),
            flush=True,
        )


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--sim-target-probe":
        sys.exit(_sim_probe_main(sys.argv[2], sys.argv[3:]))
    if len(sys.argv) == 5 and sys.argv[1] == "--watch-rt":
        sys.exit(_watch_main(int(sys.argv[2]), sys.argv[3], float(sys.argv[4])))
    sys.exit(main())
