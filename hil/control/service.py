"""A live rig: commands and schedules applied at cycle boundaries, and jobs run one after another
while the 1 kHz loop goes on (`hil serve`; `hil run` is a service of one job).

The loop (`hil.control.loop.ControlLoop`) calls `Service.on_cycle(loop, k)` once per cycle,
after the supervisor's checks and before the phase's law. Everything a command changes takes
effect there, at the boundary of cycle k, and the reply says k:
- `gains`: validated against the running law's declared ranges (`Law.with_gains`), applied at
  k; a gain that declares `max_rate` ramps to its target at that rate (outcome
  "rate_limited", the reply gives the cycle where the ramp ends). The record holds the gains
  in force at every cycle (its `gains` field).
- `run`: a job (a law with gains, a trajectory, a number of cycles) prepared off the cycle
  (law import and compilation, the reference and its checks, the record file), then started
  at the first boundary after it is ready, bumpless (`ControlLoop.start_job`): from the hold
  law, or from the job that runs (a switch of law).
  A job may carry a `guard` (JobGuard: a tracking error, a margin around its plan's box) that
  ends it to the hold law instead of a safety stop, and `at_rest_rad_s` (it starts once every
  joint is that slow). Every job is scored off the loop from its record (the indices a tune
  scores), reported as a `job_result` event and in its history entry (`status` with `job`).
- `hold`: the job ends; the supervisor's hold law takes the robot at its current pose,
  blended in from the torque last sent. `resume`: the last job again, from where the robot
  is, with the gains in force when it was held.
- `stop` (category 1 or 0), `estop` (0): the supervisor's stop, as in any run; the service
  ends with it (re-arming after a safety stop is an operator's decision: start it again).
- `shutdown`: the job (if any) ends, the torque ramps down, the drives are disabled, exit 0.
Commands come from the control plane (`TelemetryPublisher.take_command`, fed by the relay
process: no Zenoh in this process) and from `[[schedule]]` entries of the config, which
replay a sequence at given cycles: the same command at the same cycle gives the same run,
sample for sample, in lockstep.

Nothing grows with the number of jobs or commands: the job history is a bounded deque, each
record (a job's, or the hold law's between jobs, rotated every `idle_record_s`) is its own
file, finalized off the loop, and the events of a record go to its own JSON-lines file.
"""

from __future__ import annotations

import collections
import json
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.control.laws import GainError
from hil.data.record import (
    RUN_STATE_APPROACH,
    RUN_STATE_HOLD,
    RUN_STATE_IDLE,
    RUN_STATE_NAMES,
    RUN_STATE_TRACK,
)

__all__ = [
    "OPS",
    "CommandError",
    "JobGuard",
    "PreparedJob",
    "ScheduleEntry",
    "Service",
    "ServiceOptions",
    "parse_command",
]

OPS = ("status", "run", "gains", "hold", "resume", "stop", "estop", "shutdown")
MAX_COMMAND_BYTES = 3900
# A lockstep loop waits this long (wall time) for a job's preparation before it goes on cycling
LOCKSTEP_PREPARE_WAIT_S = 0.1
AT_REST_TIMEOUT_S = 5.0  # a job that asks to start at rest is refused if the robot is not by then
_JOB_STATES = (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD)


class CommandError(ValueError):
    """A command refused: the message is the reply's reason."""


@dataclass(frozen=True)
class ServiceOptions:
    """`[service]`: a live rig's record layout and command handling."""

    max_diagnostics: int = field(
        default=8,
        metadata={"range": (1, 64), "help": "diagnostics a job's law may declare (the record's width)"},
    )
    max_gains: int = field(
        default=16, metadata={"range": (1, 64), "help": "gains a job's law may declare (the record's width)"}
    )
    idle_record_s: float = field(
        default=30.0,
        metadata={
            "range": (1.0, 3600.0),
            "help": "the hold law's record between jobs is rotated this often [s]",
        },
    )
    max_commands_per_cycle: int = field(
        default=2,
        metadata={"range": (1, 64), "help": "commands applied per control cycle (the rest wait their turn)"},
    )
    history: int = field(
        default=32, metadata={"range": (1, 10000), "help": "jobs and commands kept for the status reply"}
    )


@dataclass(frozen=True)
class ScheduleEntry:
    """One `[[schedule]]` entry: a command applied at the boundary of cycle `at_cycle` (or of
    the first cycle at or after `at_s` seconds)."""

    command: dict[str, Any]
    at_cycle: int | None = None
    at_s: float | None = None

    def cycle(self, period_s: float) -> int:
        if self.at_cycle is not None:
            return int(self.at_cycle)
        return math.ceil(float(self.at_s) / period_s - 1e-9)


def parse_schedule(entries: Any, where: str = "schedule") -> tuple[ScheduleEntry, ...]:
    """The `[[schedule]]` array of tables, validated (CommandError naming the entry)."""
    if entries is None:
        return ()
    if not isinstance(entries, list):
        raise CommandError(f"{where}: expected an array of tables [[schedule]]")
    out = []
    for i, e in enumerate(entries):
        w = f"{where}[{i}]"
        if not isinstance(e, dict):
            raise CommandError(f"{w}: expected a table")
        e = dict(e)
        at_cycle, at_s = e.pop("at_cycle", None), e.pop("at_s", None)
        if (at_cycle is None) == (at_s is None):
            raise CommandError(f"{w}: give exactly one of at_cycle or at_s")
        if at_cycle is not None and (
            isinstance(at_cycle, bool) or not isinstance(at_cycle, int) or at_cycle < 0
        ):
            raise CommandError(f"{w}.at_cycle: {at_cycle!r} is not a cycle number >= 0")
        if at_s is not None and (
            isinstance(at_s, bool) or not isinstance(at_s, int | float) or not at_s >= 0
        ):
            raise CommandError(f"{w}.at_s: {at_s!r} is not a time >= 0 [s]")
        try:
            cmd = parse_command(e)
        except CommandError as exc:
            raise CommandError(f"{w}: {exc}") from None
        if cmd["op"] == "status":
            raise CommandError(f"{w}: a status query changes nothing: not a schedule entry")
        out.append(ScheduleEntry(cmd, at_cycle, None if at_s is None else float(at_s)))
    return tuple(out)


def parse_command(doc: Any) -> dict[str, Any]:
    """A command (JSON text, bytes or dict) checked for its shape; CommandError otherwise.
    The law-specific checks (gain names, ranges) happen when it is applied."""
    if isinstance(doc, bytes | bytearray | memoryview):
        raw = bytes(doc)
        if len(raw) > MAX_COMMAND_BYTES:
            raise CommandError(f"command of {len(raw)} bytes, at most {MAX_COMMAND_BYTES}")
        try:
            doc = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CommandError("command is not UTF-8 text") from None
    if isinstance(doc, str):
        try:
            doc = json.loads(doc)
        except ValueError as exc:
            raise CommandError(f"command is not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise CommandError(f"command must be a JSON object, got {type(doc).__name__}")
    op = doc.get("op")
    if op not in OPS:
        raise CommandError(f"unknown op {op!r}: one of {', '.join(OPS)}")
    cid = doc.get("id")
    if cid is not None and (not isinstance(cid, str) or len(cid) > 64):
        raise CommandError("id: a string of at most 64 characters")
    if op == "gains":
        changes = doc.get("set")
        if not isinstance(changes, dict) or not changes:
            raise CommandError('gains: give "set": {name: value, ...}')
        for name, v in changes.items():
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise CommandError(f"gains: {name} = {v!r} is not a finite number")
    elif op == "status":
        job = doc.get("job")
        if job is not None and (isinstance(job, bool) or not isinstance(job, int) or job < 1):
            raise CommandError(f"status: job {job!r} is not a job number >= 1")
    elif op == "stop":
        cat = doc.get("category", 1)
        if cat not in (0, 1) or isinstance(cat, bool):
            raise CommandError(f"stop: category {cat!r} is not 0 or 1")
    elif op == "run":
        ctl = doc.get("controller")
        if ctl is not None and not isinstance(ctl, str):
            raise CommandError("run: controller must be a law name or an import path")
        if doc.get("gains") is not None and not isinstance(doc["gains"], dict):
            raise CommandError("run: gains must be a table {name: value}")
        if doc.get("trajectory") is not None and not isinstance(doc["trajectory"], dict):
            raise CommandError("run: trajectory must be a table (the keys of [trajectory])")
        cyc = doc.get("cycles")
        if cyc is not None and (isinstance(cyc, bool) or not isinstance(cyc, int) or cyc < 1):
            raise CommandError(f"run: cycles {cyc!r} is not a positive integer")
        if doc.get("guard") is not None:
            JobGuard.parse(doc["guard"])
        rest = doc.get("at_rest_rad_s")
        if rest is not None and (
            isinstance(rest, bool)
            or not isinstance(rest, int | float)
            or not (math.isfinite(rest) and rest > 0)
        ):
            raise CommandError(f"run: at_rest_rad_s {rest!r} is not a positive joint speed [rad/s]")
    return doc


@dataclass(frozen=True)
class JobGuard:
    """A job's own envelope, narrower than the supervisor's (a tuning trial, a first run of a
    new law): leaving it ends the job and the hold law takes the robot where it is, bumpless,
    instead of a safety stop that ends the service. `workspace_margin_m`: the box of the job's
    plan (every x_d, approach included) grown by this margin; `tracking_error_rad`: the largest
    |q_d - q| of a joint in any phase of the job. The supervisor's limits still apply."""

    workspace_margin_m: float | None = None
    tracking_error_rad: float | None = None

    @staticmethod
    def parse(doc: Any) -> JobGuard:
        if not isinstance(doc, dict):
            raise CommandError("run: guard must be a table {workspace_margin_m, tracking_error_rad}")
        unknown = set(doc) - {"workspace_margin_m", "tracking_error_rad"}
        if unknown:
            raise CommandError(
                f"run: guard has no {', '.join(sorted(unknown))}: give workspace_margin_m, tracking_error_rad"
            )
        vals = {}
        for name, v in doc.items():
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise CommandError(f"run: guard {name} = {v!r} is not a positive number")
            vals[name] = float(v)
        return JobGuard(**vals)


class _ArmedGuard:
    """A JobGuard bound to one job's plan: the box and limit as plain floats, checked every
    cycle of the job (a few float comparisons: nothing allocated)."""

    __slots__ = ("box", "e_max", "from_k")

    def __init__(self, guard: JobGuard, x_d: np.ndarray, k: int) -> None:
        self.box = None
        if guard.workspace_margin_m is not None:
            m = guard.workspace_margin_m
            lo, hi = x_d.min(axis=0) - m, x_d.max(axis=0) + m
            self.box = (*(float(v) for v in lo), *(float(v) for v in hi))
        self.e_max = guard.tracking_error_rad
        self.from_k = k + 1  # the loop's e1 is of the cycle before: the job's own from k + 1

    def violated(self, k: int, x: np.ndarray, e1: np.ndarray) -> str:
        if k < self.from_k:
            return ""
        b = self.box
        if b is not None:
            x0, x1, x2 = float(x[0]), float(x[1]), float(x[2])
            if not (b[0] <= x0 <= b[3] and b[1] <= x1 <= b[4] and b[2] <= x2 <= b[5]):
                return f"x = [{x0:.4f}, {x1:.4f}, {x2:.4f}] m left the job's box"
        if self.e_max is not None:
            e = max(abs(float(e1[0])), abs(float(e1[1])), abs(float(e1[2])))
            if e > self.e_max:
                return f"tracking error {e:.4f} rad > {self.e_max:g}"
        return ""


@dataclass
class PreparedJob:
    """What a job needs before its first cycle, made off the loop by the rig's `prepare`."""

    job: int
    law: Any  # hil.control.laws.Law, warmed up
    record: Any  # hil.data.runlog.RunLog with the service's widths
    build_plan: Callable[[np.ndarray], Any]  # q_start -> hil.control.plan.Plan
    spec: dict[str, Any]
    plan: Any = None  # built in advance from `q_prepared` (None: built at the start)
    q_prepared: np.ndarray | None = None
    error: str = ""


@dataclass
class _Ramp:
    k0: int
    n: int
    names: tuple[str, ...]
    start: np.ndarray
    end: np.ndarray


class Service:
    """The command processor of one loop: see the module docstring.

    `prepare(job, spec, q_now, preloaded) -> PreparedJob` (the rig's: law, reference, record;
    may raise with a message for the user), `preload(spec)` (the heavy part of it, done before
    the loop for the schedule's jobs), `new_idle_record() -> RunLog`, `finalize(record, end_reason)`
    (both off the loop: the worker thread calls them) and `serving`: hold between jobs (hil
    serve) or end with the plan (hil run, which takes gains, stop and shutdown commands)."""

    def __init__(
        self,
        *,
        options: ServiceOptions,
        period_s: float,
        serving: bool,
        schedule: tuple[ScheduleEntry, ...] = (),
        telemetry: Any = None,
        prepare: Callable[[int, dict[str, Any], np.ndarray, Any], PreparedJob] | None = None,
        preload: Callable[[dict[str, Any]], Any] | None = None,
        new_idle_record: Callable[[], Any] | None = None,
        finalize: Callable[[Any, str], None] | None = None,
        summarize: Callable[[Any, Any], dict[str, Any]] | None = None,
        lockstep: bool = False,
        log: Callable[[str], None] = print,
    ) -> None:
        self.opt = options
        self.period_s = period_s
        self.serving = serving
        self.telemetry = telemetry
        self.lockstep = lockstep
        self.log = log
        self._prepare = prepare
        self._preload = preload
        self._preloaded: dict[int, Any] = {}
        self._new_idle = new_idle_record
        self._finalize = finalize
        self._summarize = summarize
        self._schedule = sorted(schedule, key=lambda e: e.cycle(period_s))
        self._sched_cycles = [e.cycle(period_s) for e in self._schedule]  # not recomputed per cycle
        self._sched_i = 0
        self._idle_rows = max(16, round(options.idle_record_s / period_s))
        self.record: Any = None  # the record the loop writes now
        self.record_kind = "idle"
        self.job = 0  # the running job (0: none)
        self._next_job = 1
        self.last_spec: dict[str, Any] | None = None
        self._pending_swap: Any = None  # an idle record to swap in at the next boundary
        self._preparing: dict[str, Any] | None = None  # the run command whose job is prepared
        self._ready: queue.Queue[PreparedJob] = queue.Queue()
        self._waiting: PreparedJob | None = None  # prepared, waiting for the robot to be at rest
        self._waiting_since = 0
        self._ramp: _Ramp | None = None
        self._guard: _ArmedGuard | None = None
        self._record_job = 0  # the job whose record the loop writes now (0: the hold law's)
        self._record_law: Any = None
        # scores from the worker: a deque (append and popleft are atomic), tested without a lock
        self._results: collections.deque[tuple[int, dict[str, Any]]] = collections.deque()
        self.jobs: collections.deque[dict[str, Any]] = collections.deque(maxlen=options.history)
        self.commands: collections.deque[dict[str, Any]] = collections.deque(maxlen=options.history)
        self.counts = collections.Counter()
        self.last_error = ""
        self.state = "starting"
        self._spare: Any = None
        self._spare_asked = False
        self._work: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._worker = threading.Thread(target=self._work_loop, name="hil-service-worker", daemon=True)
        self._worker_started = False
        self._events_file: Any = None
        self._events_path: Any = None
        self._record_end = "idle"  # the end reason of the record the loop writes now
        self.shutdown_reason = ""
        self._shutdown_asked = ""

    # ------------------------------------------------------------------ set-up, worker
    def start(self, record: Any) -> None:
        """Before the loop: the first record (the hold law's, or the one job's of `hil run`)."""
        self.record = record
        self.record_kind = "idle" if self.serving else "job"
        # The laws of the schedule's jobs are loaded (imported, compiled) now, before the loop,
        # so that each starts at its cycle without a pause: a replay is deterministic.
        last: dict[str, Any] | None = None
        for i, entry in enumerate(self._schedule):
            op = entry.command["op"]
            if self.serving and self._preload is not None and op in ("run", "resume"):
                spec = entry.command if op == "run" else last
                if spec is not None:
                    spec = {a: v for a, v in spec.items() if a not in ("op", "id", "from")}
                    self._preloaded[i] = self._preload(spec)
                    last = spec
        self._record_end = "idle" if self.serving else "completed"
        self._open_events(record)
        if self.serving:
            self._worker.start()
            self._worker_started = True
            self._ask_spare()

    def close(self) -> None:
        """After the loop: stop the worker once it has finished what it was given."""
        if self._worker_started:
            self._work.put(None)
            self._worker.join(timeout=120.0)
        spare, self._spare = self._spare, None
        if spare is not None:
            spare.discard()
        self._close_events()

    def _work_loop(self) -> None:
        while True:
            task = self._work.get()
            if task is None:
                return
            try:
                task()
            except Exception as exc:  # reported, never a dead worker
                self.last_error = f"{type(exc).__name__}: {exc}"
                self.log(f"service: background task failed: {self.last_error}")

    def _ask_spare(self) -> None:
        """The worker makes the next hold-law record ahead of its need (one at a time: a spare
        made twice would leave a live file nobody finalizes)."""
        if self._new_idle is None or self._spare is not None or self._spare_asked:
            return
        self._spare_asked = True

        def make() -> None:
            try:
                self._spare = self._new_idle()
            finally:
                self._spare_asked = False

        self._work.put(make)

    def _retire(self, record: Any, end_reason: str, job: int = 0, law: Any = None) -> None:
        """A record the loop no longer writes: finalized by the worker (off the loop); a job's
        is first scored (`summarize`: the indices of its tracking rows), and the result goes
        back to the loop, which reports it at a cycle boundary (`job_result`)."""
        if record is None or self._finalize is None:
            return
        summarize = self._summarize if job and self._worker_started else None
        if summarize is not None and self.lockstep:
            # No deadline: scored here (~1 ms), where a worker thread would wait for the GIL
            # the lockstep loop hardly lets go of (a tenth of a second and more).
            self._results.append((job, self._score(summarize, record, law)))
            summarize = None

        def task() -> None:
            if summarize is not None:
                self._results.append((job, self._score(summarize, record, law)))
            self._finalize(record, end_reason)

        if self._worker_started:
            self._work.put(task)
        else:
            task()

    @staticmethod
    def _score(summarize: Callable[[Any, Any], dict[str, Any]], record: Any, law: Any) -> dict[str, Any]:
        try:
            return summarize(record, law)
        except Exception as exc:  # a result that says why, never a job left without one
            return {"failed": True, "reason": f"scoring failed: {type(exc).__name__}: {exc}"}

    # ------------------------------------------------------------------ events
    def _open_events(self, record: Any) -> None:
        """The events of `record` go to its own file, opened at its first event."""
        self._close_events()
        self._events_path = getattr(record, "path_events", None)

    def _close_events(self) -> None:
        f, self._events_file = self._events_file, None
        if f is not None:
            f.close()

    def event(self, loop: Any, kind: str, **fields: Any) -> None:
        """An event to telemetry (and the dashboard) and to the current record's events file."""
        if self._events_file is None and self._events_path is not None:
            self._events_file = open(self._events_path, "a", buffering=1 << 16)  # noqa: SIM115 - one per record
        if self._events_file is not None:
            self._events_file.write(
                json.dumps({"kind": kind, "wall_time": time.time(), **fields}, default=str)
            )
            self._events_file.write("\n")
        loop._emit(kind, **fields)

    # ------------------------------------------------------------------ the cycle
    def on_cycle(self, loop: Any, k: int) -> None:
        """Called by the loop at the boundary of cycle k (see the module docstring)."""
        if self._pending_swap is not None:
            self._swap(loop, k, self._pending_swap, "idle")
            self._pending_swap = None
        if self.serving and self.record_kind == "idle" and k - loop._row0 >= self._idle_rows:
            self._rotate_idle(loop, k)
        if self._ramp is not None:
            self._ramp_step(loop, k)
        if self._guard is not None and self.job and loop.state in _JOB_STATES:
            why = self._guard.violated(k, loop._x, loop._e1)
            if why:
                self._end_job(loop, k, f"aborted by its guard: {why}")
                loop.enter_idle(k, loop.fb.q)
        while self._results:
            self._report_result(loop, *self._results.popleft())
        if self._shutdown_asked and not self.shutdown_reason:
            self._handle(loop, k, {"op": "shutdown"}, source=self._shutdown_asked, seq=-1)
        sched = self._schedule
        while self._sched_i < len(sched) and self._sched_cycles[self._sched_i] <= k:
            entry = sched[self._sched_i]
            pre = self._preloaded.pop(self._sched_i, None)
            self._sched_i += 1
            self._handle(loop, k, entry.command, source="schedule", seq=-1, preloaded=pre)
        if self._waiting is not None or not self._ready.empty():
            self._start_ready(loop, k)
        tel = self.telemetry
        if tel is not None:
            for _ in range(self.opt.max_commands_per_cycle):
                got = tel.take_command()
                if got is None:
                    break
                seq, raw = got
                try:
                    doc = parse_command(raw)
                except CommandError as exc:
                    self._answer(loop, k, seq, {"op": None}, ok=False, error=str(exc), source="control")
                    continue
                self._handle(loop, k, doc, source="control", seq=seq)

    def _answer(
        self, loop: Any, k: int, seq: int, doc: dict, *, ok: bool, error: str = "", source: str, **extra: Any
    ) -> dict[str, Any]:
        reply = {"ok": ok, "op": doc.get("op"), "cycle": k, "state": RUN_STATE_NAMES.get(loop.state, "?")}
        if doc.get("id") is not None:
            reply["id"] = doc["id"]
        if error:
            reply["error"] = error
        reply.update(extra)
        outcome = extra.pop("outcome", None) or ("accepted" if ok else "refused")
        self.counts[outcome] += 1
        if doc.get("op") != "status":
            args = {a: v for a, v in doc.items() if a not in ("op", "id", "from")}
            ev = {
                "op": doc.get("op"),
                "id": doc.get("id"),
                "from": doc.get("from"),
                "source": source,
                "cmd_seq": seq,  # the control plane's sequence number (-1: a schedule entry)
                "cycle": k,
                "outcome": outcome,
                "args": args,
            }
            if error:
                ev["reason"] = error
            self.commands.append(ev)
            self.event(loop, "command", **ev)
        if seq >= 0 and self.telemetry is not None:
            self.telemetry.answer_command(seq, json.dumps(reply, default=str).encode("utf-8"))
        elif not ok:
            self.log(f"service: {source} command {doc.get('op')} at cycle {k} refused: {error}")
        return reply

    def _handle(
        self, loop: Any, k: int, doc: dict, *, source: str, seq: int, preloaded: Any = None
    ) -> dict[str, Any]:
        op = doc["op"]
        sup = loop.supervisor
        try:
            if op == "status":
                if doc.get("job") is not None:  # one job's entry: small, whatever the history holds
                    return self._answer(
                        loop, k, seq, doc, ok=True, source=source, job=self.job_entry(doc["job"])
                    )
                return self._answer(loop, k, seq, doc, ok=True, source=source, status=loop.status())
            if op == "estop":
                loop.request_stop(f"emergency stop by {source} command", category=0)
                return self._answer(loop, k, seq, doc, ok=True, source=source)
            if sup.category is not None:
                raise CommandError(
                    f"a safety stop (category {sup.category}) is in progress: {sup.describe_stop()}"
                )
            if op == "stop":
                cat = int(doc.get("category", 1))
                loop.request_stop(f"stop (category {cat}) by {source} command", category=cat)
                return self._answer(loop, k, seq, doc, ok=True, source=source)
            if loop.state not in (*_JOB_STATES, RUN_STATE_IDLE):
                raise CommandError(
                    f"the loop is in {RUN_STATE_NAMES.get(loop.state)}: no command but stop, estop"
                )
            if op == "gains":
                return self._gains(loop, k, seq, doc, source)
            if op == "shutdown":
                if self.job:
                    self._end_job(loop, k, f"shutdown by {source} command")
                self.state = "shutting_down"
                self.shutdown_reason = f"shutdown at cycle {k} ({source})"
                loop.begin_shutdown(k)
                self.event(loop, "service", state=self.state, job=None)
                return self._answer(loop, k, seq, doc, ok=True, source=source)
            if not self.serving:
                raise CommandError(f"{op}: `hil run` runs one job; use `hil serve` for jobs, hold and resume")
            if op == "hold":
                if self._waiting is not None:
                    pj, self._waiting, self._preparing = self._waiting, None, None
                    self._refuse_job(loop, k, pj, f"cancelled by {source} hold")
                if self.job:
                    self._end_job(loop, k, f"held by {source} command")
                    loop.enter_idle(k, loop.fb.q)
                return self._answer(loop, k, seq, doc, ok=True, source=source)
            if op == "resume":
                if self.last_spec is None:
                    raise CommandError("resume: no job has run yet")
                if self.job:
                    raise CommandError(f"resume: job {self.job} is running")
                spec = dict(self.last_spec, op="run", id=doc.get("id"))
                return self._run(loop, k, seq, spec, source, preloaded=preloaded)
            if op == "run":
                return self._run(loop, k, seq, doc, source, preloaded=preloaded)
            raise CommandError(f"unknown op {op!r}")
        except CommandError as exc:
            return self._answer(loop, k, seq, doc, ok=False, error=str(exc), source=source)

    # ------------------------------------------------------------------ gains
    def _gains(self, loop: Any, k: int, seq: int, doc: dict, source: str) -> dict[str, Any]:
        law = loop.controller
        if loop.state == RUN_STATE_IDLE:
            raise CommandError("gains: no job runs (the hold law holds the robot); start one with run")
        changes = {str(n): float(v) for n, v in doc["set"].items()}
        try:
            target = law.with_gains(changes)
        except GainError as exc:
            raise CommandError(f"gains: {exc}") from None
        specs = {s.name: s for s in law.live_gains()}
        names = tuple(changes)
        start = np.array([float(getattr(law.gains, n)) for n in names])
        end = np.array([changes[n] for n in names])
        ramp_s = 0.0
        for i, n in enumerate(names):
            rate = specs[n].max_rate
            if rate is not None and rate > 0:
                ramp_s = max(ramp_s, abs(end[i] - start[i]) / rate)
        n_cycles = math.ceil(ramp_s / self.period_s - 1e-9)
        self._ramp = None  # a new change replaces a ramp in progress, from where it is
        if n_cycles <= 1:
            law.set_gains(target)
            loop.gains_changed()
            self.event(loop, "gains", cycle=k, gains=law.gains_dict())
            return self._answer(loop, k, seq, doc, ok=True, source=source, gains=law.gains_dict())
        self._ramp = _Ramp(k, n_cycles, names, start, end)
        self._ramp_step(loop, k)
        return self._answer(
            loop, k, seq, doc, ok=True, source=source, outcome="rate_limited", until_cycle=k + n_cycles,
            note=f"ramped at the law's max_rate over {n_cycles} cycles",
        )  # fmt: skip

    def _ramp_step(self, loop: Any, k: int) -> None:
        r = self._ramp
        assert r is not None
        if loop.state not in _JOB_STATES:
            self._ramp = None
            return
        w = min(1.0, (k - r.k0 + 1) / r.n)
        values = r.start + w * (r.end - r.start)
        law = loop.controller
        try:
            law.set_gains(law.with_gains(dict(zip(r.names, values.tolist(), strict=True))))
        except GainError as exc:  # the Gains' own cross-checks refuse a point of the ramp
            self._ramp = None
            self.last_error = f"gain ramp stopped at cycle {k}: {exc}"
            return
        loop.gains_changed()
        if w >= 1.0:
            self._ramp = None
            self.event(loop, "gains", cycle=k, gains=law.gains_dict())

    # ------------------------------------------------------------------ jobs
    def _run(
        self, loop: Any, k: int, seq: int, doc: dict, source: str, preloaded: Any = None
    ) -> dict[str, Any]:
        """A job: prepared off the loop (the worker thread) and started at the first boundary
        after it is ready, or, for a schedule entry whose law was loaded before the loop
        (`preloaded`), prepared here and started at this very boundary (deterministic)."""
        if self._prepare is None:
            raise CommandError("run: this rig cannot prepare jobs")
        if self._preparing is not None:
            raise CommandError(f"run: job {self._preparing['job']} is being prepared; wait for it")
        job = self._next_job
        self._next_job += 1
        spec = {a: v for a, v in doc.items() if a not in ("op", "id", "from")}
        self._preparing = {"job": job, "spec": spec, "cycle": k}
        q_now = loop.fb.q.copy()

        def prep() -> None:
            try:
                pj = self._prepare(job, spec, q_now, preloaded)
            except Exception as exc:
                pj = PreparedJob(job, None, None, lambda q: None, spec, error=str(exc) or type(exc).__name__)
            self._ready.put(pj)

        if preloaded is not None or not self._worker_started:
            prep()  # the law is loaded: a record file and a plan, a few ms
            reply = self._answer(loop, k, seq, doc, ok=True, source=source, job=job)
            self._start_ready(loop, k)
            return reply
        self._work.put(prep)
        if self.lockstep:
            # No deadline: the loop waits for the job (a law already loaded takes ~10 ms, with
            # the GIL to itself), so that it starts at this very boundary, as a replay does.
            # Bounded well under the heartbeat consumer time (300 ms by default, wall time: the
            # lockstep loop pumps the emulated drives, which send no heartbeat while it waits;
            # 0.3 s here lost heartbeats under load) and the lockstep drives' 1 s SYNC-loss
            # timeout: a law compiled first (seconds) starts at a later boundary.
            try:
                pj = self._ready.get(timeout=LOCKSTEP_PREPARE_WAIT_S)
            except queue.Empty:
                pj = None
            if pj is not None:
                self._ready.put(pj)
                reply = self._answer(loop, k, seq, doc, ok=True, source=source, job=job)
                self._start_ready(loop, k)
                return reply
        return self._answer(loop, k, seq, doc, ok=True, source=source, job=job, preparing=True)

    def _start_ready(self, loop: Any, k: int) -> None:
        pj = self._waiting if self._waiting is not None else self._ready.get_nowait()
        if pj.error:
            self._preparing = self._waiting = None
            self._refuse_job(loop, k, pj, pj.error)
            return
        if loop.supervisor.category is not None or loop.state not in (*_JOB_STATES, RUN_STATE_IDLE):
            self._preparing = self._waiting = None
            self._refuse_job(loop, k, pj, "the service was stopping")
            return
        rest = pj.spec.get("at_rest_rad_s")
        if rest is not None and float(np.abs(loop.fb.qd).max()) > rest:
            # A trial starts from rest, as one on a real robot: the hold law brings it there
            # (after a trial its guard aborted at speed, that takes a few hundred cycles).
            if self._waiting is None:
                self._waiting, self._waiting_since = pj, k
            elif (k - self._waiting_since) * self.period_s > AT_REST_TIMEOUT_S:
                self._preparing = self._waiting = None
                self._refuse_job(
                    loop,
                    k,
                    pj,
                    f"the robot did not come to rest (|qd| <= {rest:g} rad/s) in {AT_REST_TIMEOUT_S:g} s",
                )
            return
        self._preparing = self._waiting = None
        q = loop.fb.q
        plan = pj.plan
        # Lockstep (no deadline) builds the plan from the pose of this very cycle, so that a
        # replay gives the same run; realtime keeps the one built off the loop unless the robot
        # moved since (a plan costs about a millisecond).
        moved = pj.q_prepared is None or float(np.abs(q - pj.q_prepared).max()) > 1e-3
        if plan is None or self.lockstep or moved:
            plan = pj.build_plan(q.copy())
        previous = self.job
        sums = loop._sums.tolist()  # the job that runs: its RMSE so far (start_job resets them)
        error = loop.start_job(k, pj.law, plan, pj.job)  # changes nothing if it fails
        if error:
            self._refuse_job(loop, k, pj, error)
            return
        if previous:
            self._end_job(loop, k - 1, f"replaced by job {pj.job}", swap=False, sums=sums)
            loop.job = pj.job
        self._pending_swap = None
        self._swap(loop, k, pj.record, "job")
        self._record_job, self._record_law = pj.job, pj.law
        guard = pj.spec.get("guard")
        self._guard = None if guard is None else _ArmedGuard(JobGuard.parse(guard), plan.x_d, k)
        self.job = pj.job
        self.last_spec = pj.spec
        self.state = "running"
        self._record_end = "completed"
        self.jobs.append({"job": pj.job, "controller": pj.law.name, "start_cycle": k, "end_reason": None})
        self.event(
            loop, "job_start", job=pj.job, controller=pj.law.name, law=pj.law.declaration(), cycle=k,
            record=str(getattr(pj.record, "path_final", "")),
            trajectory=(pj.spec.get("trajectory") or {}).get("kind"),
        )  # fmt: skip
        self.event(loop, "service", state=self.state, job=pj.job)

    def _refuse_job(self, loop: Any, k: int, pj: PreparedJob, why: str) -> None:
        self.last_error = f"job {pj.job}: {why}"
        self.jobs.append({"job": pj.job, "start_cycle": None, "end_reason": f"refused: {why}"})
        self.event(loop, "job_end", job=pj.job, cycle=k, end_reason=f"refused: {why}", rmse_x_mm=None)
        if pj.record is not None:
            self._retire(pj.record, f"not started: {why}")

    def job_done(self, loop: Any, k: int, end_reason: str) -> None:
        """The loop reached the end of the job's plan at cycle k: hold where the plan ends."""
        self._end_job(loop, k, end_reason)
        loop.enter_idle(k, loop._plan_q_d[-1])

    def _end_job(
        self, loop: Any, k: int, end_reason: str, swap: bool = True, sums: list[float] | None = None
    ) -> None:
        """Job bookkeeping at its last cycle k: the events, and (unless a new job takes the
        loop at this boundary) the hold law's record from the next cycle on. A job's record
        ends with the cycle where it handed the robot over."""
        ssx, _ssj, n = sums if sums is not None else loop._sums.tolist()
        rmse = 1e3 * math.sqrt(ssx / n) if n else None
        job = self.job
        for j in reversed(self.jobs):
            if j.get("job") == job:
                j.update(end_cycle=k, end_reason=end_reason, rmse_x_mm=rmse)
                break
        self.event(loop, "job_end", job=job, cycle=k, end_reason=end_reason, rmse_x_mm=rmse)
        self.job = 0
        self._ramp = None
        self._guard = None
        self.state = "holding"
        self._record_end = end_reason
        if swap:
            self._pending_swap = self._take_spare()
            self.event(loop, "service", state=self.state, job=None)
        loop.job = 0

    def _report_result(self, loop: Any, job: int, result: dict[str, Any]) -> None:
        """A job's scored record (see `_retire`): in its history entry and a `job_result`
        event, which the `status` op's `job` query returns."""
        for j in reversed(self.jobs):
            if j.get("job") == job:
                j["result"] = result
                break
        self.event(loop, "job_result", job=job, result=result)

    def job_entry(self, job: int) -> dict[str, Any] | None:
        """The history entry of `job` (None: unknown, or older than the history keeps)."""
        for j in reversed(self.jobs):
            if j.get("job") == job:
                return dict(j)
        if self._preparing is not None and self._preparing.get("job") == job:
            return {"job": job, "start_cycle": None, "end_reason": None, "preparing": True}
        return None

    def _take_spare(self) -> Any:
        spare, self._spare = self._spare, None
        if spare is None and self._new_idle is not None:
            spare = self._new_idle()  # the worker was late: made now (a file and a map, ~1 ms)
        self._ask_spare()  # (if the late one is still being made, it becomes the next spare)
        return spare

    def _swap(self, loop: Any, k: int, record: Any, kind: str) -> None:
        """From cycle k on the loop writes `record`; the one before is finalized off the loop."""
        old, old_job, old_law = self.record, self._record_job, self._record_law
        loop.swap_record(k, record.rows, record.commit)
        self.record, self.record_kind = record, kind
        self._record_job, self._record_law = 0, None
        self._open_events(record)
        self._retire(old, self._record_end, old_job, old_law)
        self._record_end = "idle" if kind == "idle" else "completed"

    def _rotate_idle(self, loop: Any, k: int) -> None:
        self._swap(loop, k, self._take_spare(), "idle")

    def end_reason_of_current(self) -> str:
        """What ended the record the loop wrote last (the rig finalizes it after the loop)."""
        return self.shutdown_reason or self._record_end

    def request_shutdown(self, detail: str) -> None:
        """Ask for a shutdown at the next cycle boundary (signal handlers call this: a flag)."""
        self._shutdown_asked = detail

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        return {
            "service": {
                "state": self.state,
                "serving": self.serving,
                "job": self.job or None,
                "preparing": (self._preparing or {}).get("job"),
                "record": str(getattr(self.record, "path_final", "")),
                "jobs": list(self.jobs)[-8:],
                "commands": list(self.commands)[-8:],
                "counts": dict(self.counts),
                "last_error": self.last_error,
                "gain_ramp": None if self._ramp is None else {"until_cycle": self._ramp.k0 + self._ramp.n},
            }
        }
