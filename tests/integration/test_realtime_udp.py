"""End to end in realtime: `hil run` as its own process, `sim-target` as another, talking CANopen
over python-can udp_multicast (the interface-local group ff11:...:6173 and a free port of
this test's own, so that other users of the group on this host are not on our bus).

What must hold on any machine, and is asserted: the run completes (exit code 0), the record
has every cycle (rows == cycles, cycle 0..n-1 without a gap), its timing fields are
physically consistent, the tracking error is the lockstep run's within the tolerance below,
and SIGTERM mid-run is a controlled stop (exit code 130, record intact, end reason naming the
signal). What this shared 2-core VM does not guarantee (p99 lateness, missed deadlines,
compute time) is not asserted here: benchmarks/bench_loop_realtime.py measures it.

What this machine does not always allow: a run that completes at all. Measured here (see
docs/performance.md): now and then a process is not run for 3-30 ms (the vCPU is not
running it: no involuntary context switch is counted, our loop and cyclictest see the same
tails, more of them when other users load the machine). When that hits the emulator for 3
cycles the loop stops on feedback loss, when it hits the loop itself the next sample looks
implausible; both stops are right. So each run has a stall probe beside it: one process per
CPU, pinned there just below the emulator's SCHED_FIFO priority, that wakes every millisecond
and measures how late it woke, as cyclictest does. It can run whenever the emulator could, so
a stall it measures is one the emulator would have had on that CPU: the vCPU not running, or
tasks at the emulator's priority or above holding it (ours hold it for a fraction of a
millisecond per cycle). A run that stops on such a stall is repeated once, and the test is skipped only when
both runs' records show a stall as the cause *and* the probe measured a stall of the machine
at least that long during the same run, named in the skip message. A stall in the record that
the probe did not see is a failure of ours, and fails the test, as does any other failure.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from drivers.bus import LOCAL_MULTICAST_GROUP
from hil.control.loop import LoopOptions
from hil.control.safety import EXIT_OK, EXIT_OPERATOR_STOP
from hil.data import runlog
from hil.data.record import RUN_STATE_DISABLE, RUN_STATE_STOPPING, RUN_STATE_TRACK
from hil.ports import free_udp_port

REPO = Path(__file__).resolve().parents[2]
EMULATOR_PRIORITY = 70  # realtime.priority 80 - 10 (hil.rig.runner)

# Realtime against lockstep, RMSE_x: realtime has the timing noise lockstep does not (the
# plant integrates the wall time between SYNCs, now and then a sample arrives after the read
# budget and the controller uses the previous one, or a torque one cycle late). Measured on
# this VM over 33 completed realtime runs of this configuration: median +0.5 % of the
# lockstep figure, worst +45 % (runs in which the emulator was starved for tens of ms).
# Noise cannot make tracking materially better than the deterministic run: lower bound -5 %.
RMSE_RATIO_RANGE = (0.95, 1.5)


def write_config(tmp_path: Path, cycles: int) -> Path:
    """The demo's realtime set-up (shared torque RPDO, drive SYNC watchdog 50 periods) on a
    bus of this test's own."""
    path = tmp_path / "rt-udp.toml"
    path.write_text(
        f"""
[rig]
name = "rt-udp-test"
target = "sim-target"

[loop]
mode = "realtime"

[can]
interface = "udp_multicast"
channel = "{LOCAL_MULTICAST_GROUP}"

[can.extra]
port = {free_udp_port()}

[drives]
layout = "shared_torque"

[controller]
kind = "tvf_rise"

[trajectory]
accel_g = 2.5
cycles = {cycles}

[emulator.drive]
sync_timeout_cycles = 50

[telemetry]
enabled = false
"""
    )
    return path


# ----------------------------------------------------------------------------- other users
def _stat(path: str) -> list[str] | None:
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    return text[text.rindex(")") + 2 :].split()


def foreign_rt_processes(root_pid: int, min_priority: int) -> dict[int, str]:
    """Processes outside `root_pid`'s tree with a SCHED_FIFO/RR thread at >= min_priority."""
    ppid, cmd = {}, {}
    for name in os.listdir("/proc"):
        if name.isdigit() and (f := _stat(f"/proc/{name}/stat")) is not None:
            ppid[int(name)] = int(f[1])
            try:
                with open(f"/proc/{name}/cmdline", "rb") as fh:
                    cmd[int(name)] = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                cmd[int(name)] = ""
    out = {}
    for pid, line in cmd.items():
        p, hops = pid, 0
        while p > 1 and p != root_pid and hops < 64:
            p, hops = ppid.get(p, 0), hops + 1
        if not line or p == root_pid:
            continue  # kernel thread, or ours
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            f = _stat(f"/proc/{pid}/task/{tid}/stat")
            if f is not None and int(f[38]) in (1, 2) and int(f[37]) >= min_priority:
                out[pid] = f"FIFO {f[37]}: {line[:100]}"
                break
    return out


class ForeignRtWatch:
    """Samples foreign realtime processes every 0.25 s while a run goes on (a thread of the
    test process, which only waits for its subprocess meanwhile)."""

    def __init__(self) -> None:
        self.seen: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.seen.update(foreign_rt_processes(os.getpid(), EMULATOR_PRIORITY))
            self._stop.wait(0.25)

    def __enter__(self) -> ForeignRtWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)


# ----------------------------------------------------------------------------- the machine's stalls
# One probe process, pinned to CPU argv[1] at SCHED_FIFO priority argv[4]: wakes every `period`
# ns (argv[2]) and reports every wake-up at least `least` ns late (argv[3]) as (CLOCK_MONOTONIC
# ns it was due, lateness ns), in one JSON line when SIGTERM ends it.
PROBE_SCRIPT = r"""
import json, os, signal, sys, time
cpu, period, least, prio = (int(a) for a in sys.argv[1:5])
os.sched_setaffinity(0, {cpu})
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    policy = f"SCHED_FIFO {prio}"
except OSError as exc:
    policy = f"SCHED_OTHER (SCHED_FIFO refused: {exc.strerror})"
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
stalls = []
due = time.monotonic_ns()
print("ready", flush=True)
while not stop:
    due += period
    wait = due - time.monotonic_ns()
    if wait > 0:
        time.sleep(wait * 1e-9)
    now = time.monotonic_ns()
    if now - due >= least:
        stalls.append((due, now - due))
        due = now  # no burst of catch-up wake-ups
print(json.dumps({"cpu": cpu, "policy": policy, "stalls": stalls}), flush=True)
"""
PROBE_PERIOD_NS = 1_000_000
PROBE_REPORT_NS = 500_000  # normal wake-ups are well below (tens of microseconds)
PROBE_PRIORITY = EMULATOR_PRIORITY - 1


class StallProbe:
    """The machine's own stalls while a run goes on: one probe process per CPU of ours (see
    PROBE_SCRIPT), started before the run and read after it. `stalls` holds (cpu, CLOCK_MONOTONIC
    ns of the wake-up that was due, lateness ns) of every wake-up at least 0.5 ms late."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self.stalls: list[tuple[int, int, int]] = []
        self.policies: dict[int, str] = {}
        self.t_start_ns = self.t_end_ns = 0

    def __enter__(self) -> StallProbe:
        for cpu in sorted(os.sched_getaffinity(0)):
            args = (cpu, PROBE_PERIOD_NS, PROBE_REPORT_NS, PROBE_PRIORITY)
            argv = [sys.executable, "-c", PROBE_SCRIPT, *map(str, args)]
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
            self.procs.append(proc)
        for proc in self.procs:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready", "stall probe"
        self.t_start_ns = time.monotonic_ns()
        return self

    def __exit__(self, *exc: object) -> None:
        self.t_end_ns = time.monotonic_ns()
        for proc in self.procs:
            proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            out, _ = proc.communicate(timeout=10)
            lines = out.strip().splitlines()
            assert proc.returncode == 0 and lines, f"stall probe failed ({proc.returncode}): {out[-500:]}"
            doc = json.loads(lines[-1])
            self.policies[doc["cpu"]] = doc["policy"]
            self.stalls += [(doc["cpu"], due, late) for due, late in doc["stalls"]]

    def at_least(self, ms: float) -> list[tuple[int, int, int]]:
        """The stalls of at least `ms` milliseconds measured during the run."""
        return [s for s in self.stalls if s[2] >= ms * 1e6 and self.t_start_ns <= s[1] <= self.t_end_ns]

    def describe(self, stalls: list[tuple[int, int, int]]) -> str:
        worst = sorted(stalls, key=lambda s: -s[2])[:3]
        cells = [
            f"cpu {c} ({self.policies.get(c)}) woke {late / 1e6:.1f} ms late "
            f"{(due - self.t_start_ns) / 1e9:.2f} s into the run"
            for c, due, late in worst
        ]
        return f"{len(stalls)} stall(s), worst: " + "; ".join(cells)


# ----------------------------------------------------------------------------- running hil
def stall_evidence(rec: np.ndarray, meta: dict) -> tuple[str, float] | None:
    """Why a realtime run stopped, if its record shows a stall behind it: a drive's samples
    missing for >= feedback_loss_cycles cycles in a row before a feedback loss stop, or a cycle
    that woke a period late or waited > 2 ms for its samples just before an implausible-sample
    stop. Returns (what the record shows, the shortest stall in ms that explains it), None if
    the stop is anything else."""
    end = meta["end_reason"]
    m = re.search(r"\[cycle (\d+):", end)  # the supervisor names the cycle of the stop
    if m is None or not int(m.group(1)) < len(rec):
        return None
    k = int(m.group(1))
    period_ms = meta["config"]["loop"]["period_s"] * 1e3
    if "feedback_loss" in end:
        n = meta["config"]["safety"]["feedback_loss_cycles"]
        fm = rec["fresh_mask"][: k + 1]
        for d in range(3):
            stale = (fm >> d) & 1 == 0
            if stale[-n:].all():
                # n samples in a row missed their read budget: the emulator was not run for
                # at least the n - 1 periods between the first and the last of them
                text = f"drive {d} sent no sample in time for {n} cycles before cycle {k}: {end}"
                return text, (n - 1) * period_ms
        return None
    if "implausible_feedback" in end:
        w = rec[max(0, k - 3) : k + 1]
        worst = max(float(w["lateness_s"].max()), float(w["read_s"].max()))
        if (w["lateness_s"] >= 1e-3).any() or (w["read_s"] > 2e-3).any():
            return f"the loop itself was stalled {worst * 1e3:.1f} ms just before cycle {k}: {end}", period_ms
    return None


def realtime_attempts(make_run, attempts: int = 2):
    """Run `make_run()` -> (returncode, record path or None, output) up to `attempts` times
    while it stops on a stall of the machine that the stall probe measured (see the module
    docstring); skips when every attempt did. What the probe found is appended to the output
    the caller's assertions print."""
    why = []
    for _ in range(attempts):
        with ForeignRtWatch() as watch, StallProbe() as probe:
            rc, path, out = make_run()
        if rc in (EXIT_OK, EXIT_OPERATOR_STOP) or path is None or not path.exists():
            return rc, path, out
        rec, meta = read_record(path)  # complete and readable whatever the end
        evidence = stall_evidence(rec, meta)
        if evidence is None:
            return rc, path, out  # not a stall: the caller's assertions fail on it
        shown, least_ms = evidence
        measured = probe.at_least(least_ms)
        if not measured:  # the record shows a stall the machine did not have: ours
            seen = probe.describe(probe.at_least(0.5)) if probe.at_least(0.5) else "none >= 0.5 ms"
            note = f"\n[record: {shown}; stall probe, no stall >= {least_ms:g} ms in the run: {seen}]"
            return rc, path, out + note
        foreign = "; ".join(f"pid {p} {c}" for p, c in watch.seen.items())
        why.append(
            f"{shown}; stall probe: {probe.describe(measured)}"
            + (f" (other users' realtime processes meanwhile: {foreign})" if foreign else "")
        )
        warnings.warn(f"realtime run repeated after a stall of the machine: {why[-1]}", stacklevel=2)
        path.rename(path.with_name(f"{path.stem}-stalled-{len(why)}.parquet"))
    pytest.skip(f"{attempts} realtime runs stopped by stalls of this machine: " + " | ".join(why))


def hil_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "hil", "run", *args]


def run_hil(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        hil_cmd(*args),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        check=False,
    )


def read_record(path: Path) -> tuple[np.ndarray, dict]:
    rec, meta = runlog.read_run(path)
    # every cycle of the run, in order, none missing
    assert len(rec) == meta["n_cycles"]
    np.testing.assert_array_equal(rec["cycle"], np.arange(len(rec)))
    return rec, meta


def check_timing_fields(rec: np.ndarray, period_s: float = 1e-3) -> None:
    """What holds for any realtime run, however noisy the machine."""
    for name in ("period_s", "lateness_s", "compute_s", "read_s"):
        assert np.all(np.isfinite(rec[name])), name
    assert np.all(rec["lateness_s"] >= 0.0)  # never woken before the deadline
    assert np.all(rec["compute_s"] > 0.0) and np.all(rec["read_s"] > 0.0)
    per = rec["period_s"][1:]
    assert np.all(per > 0.0)
    # absolute deadlines: the periods add up to one period per boundary passed (boundaries
    # skipped after an overrun count), to within the first and last wake-up's lateness
    assert abs(np.median(per) - period_s) < 5e-6
    late = rec["lateness_s"]
    total = float(per.sum())
    assert total == pytest.approx((len(rec) - 1) * period_s, abs=late[0] + late[-1] + 0.05 * total)
    # a cycle that did not overrun woke less than a period late; one that did is flagged
    assert np.all(late[rec["missed"] == 0] < period_s)
    assert np.all(rec["missed"][late >= period_s] == 1)
    # most cycles: samples in within the read budget (after the deadline), compute within
    # the period (medians: a shared VM stalls a few cycles in a thousand)
    assert np.median(rec["read_s"]) < LoopOptions().read_budget_s
    assert np.median(rec["compute_s"]) < period_s
    assert np.median(late) < 50e-6


def test_realtime_run_over_udp_multicast_completes_like_lockstep(tmp_path):
    cfg = write_config(tmp_path, cycles=1)
    record = tmp_path / "rt.parquet"

    def realtime_run():
        r = run_hil("--config", str(cfg), "--out", str(tmp_path), "--run-id", "rt", "--json")
        return r.returncode, record, r.stdout + r.stderr

    rc, _, out = realtime_attempts(realtime_run)
    assert rc == EXIT_OK, out[-3000:]
    assert "emulator: sim-target process pid" in out  # the emulator was its own process
    rec, meta = read_record(record)
    assert meta["end_reason"] == "completed"
    assert meta["config"]["loop"]["mode"] == "realtime"
    assert meta["config"]["can"]["interface"] == "udp_multicast"
    assert (rec["run_state"] == RUN_STATE_TRACK).sum() >= 1000  # the whole trajectory tracked
    check_timing_fields(rec)
    rmse_rt = meta["summary"]["rmse_x_mm"]

    # the same configuration in lockstep (sim-target follows: one period per SYNC)
    ls = run_hil("--config", str(cfg), "--lockstep", "--out", str(tmp_path), "--run-id", "ls", "--json")
    assert ls.returncode == EXIT_OK, ls.stdout[-3000:] + ls.stderr[-3000:]
    rec_ls, meta_ls = read_record(tmp_path / "ls.parquet")
    assert meta_ls["config"]["loop"]["mode"] == "lockstep"
    assert np.all(rec_ls["lateness_s"] == 0.0)
    rmse_ls = meta_ls["summary"]["rmse_x_mm"]
    assert math.isfinite(rmse_ls) and 0.05 < rmse_ls < 3.0
    lo, hi = RMSE_RATIO_RANGE
    assert lo * rmse_ls <= rmse_rt <= hi * rmse_ls, (rmse_rt, rmse_ls)


def test_sigterm_mid_run_is_a_controlled_stop_with_the_record_intact(tmp_path):
    cfg = write_config(tmp_path, cycles=3)
    live = tmp_path / "sig.live.npy"
    record = tmp_path / "sig.parquet"
    tracked = [0]

    def signalled_run():
        proc = subprocess.Popen(
            hil_cmd("--config", str(cfg), "--out", str(tmp_path), "--run-id", "sig"),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        try:
            # mid-run: 0.3 s into the tracking phase, read from the live record itself
            deadline = time.monotonic() + 40.0
            tracked[0] = 0
            while time.monotonic() < deadline and proc.poll() is None:
                if live.exists():
                    try:
                        rows, _ = runlog.read_live(live)
                        tracked[0] = int((rows["run_state"] == RUN_STATE_TRACK).sum())
                    except runlog.RunLogError:
                        pass  # the sidecar is written just after the file: next poll
                if tracked[0] >= 300:
                    proc.send_signal(signal.SIGTERM)
                    break
                time.sleep(0.05)
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        return proc.returncode, record, out

    rc, _, out = realtime_attempts(signalled_run)
    assert tracked[0] >= 300, out[-3000:]
    assert rc == EXIT_OPERATOR_STOP, out[-3000:]  # exited, not killed by the signal
    assert "SIGTERM received" in out

    rec, meta = read_record(record)  # finalized, readable
    assert not live.exists()  # the live files were replaced by the Parquet record
    assert "operator_stop" in meta["end_reason"] and "SIGTERM received" in meta["end_reason"]
    states = rec["run_state"]
    first_stop = int(np.flatnonzero(states == RUN_STATE_STOPPING)[0])
    assert states[first_stop - 1] == RUN_STATE_TRACK  # stopped from tracking, mid-trajectory
    assert (states == RUN_STATE_TRACK).sum() < 3 * 1066  # fewer cycles than the trajectory has
    # controlled stop: no torque step where the stop law takes over, then down to zero
    tau = rec["tau_applied_nm"]
    step = np.abs(np.diff(tau, axis=0)).max(axis=1)
    track_steps = step[(states[1:] == RUN_STATE_TRACK) & (states[:-1] == RUN_STATE_TRACK)]
    assert step[first_stop - 1 : first_stop + 100].max() <= track_steps.max()
    assert states[-1] == RUN_STATE_DISABLE
    np.testing.assert_array_equal(tau[-1], 0.0)
    assert all(int(sw) & 0x4F == 0x40 for sw in rec["statusword"][-1])  # switch on disabled
    check_timing_fields(rec)
    # the emulator process went with the run
    pid = int(out.split("emulator: sim-target process pid ")[1].split()[0])
    assert not Path(f"/proc/{pid}").exists() or "sim_target" not in Path(f"/proc/{pid}/cmdline").read_text()
