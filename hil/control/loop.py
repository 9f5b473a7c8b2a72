"""The 1 kHz control loop: read -> update -> write, with the safety supervisor and the record.

One cycle k (the CiA 402 synchronous pattern, identical in realtime and lockstep):
  wait for the deadline (the clock) -> begin_cycle (SYNC k) -> read the drives' samples of
  t_k -> forward kinematics, feedback checks -> controller (or the stop/hold law) -> command
  checks, saturation -> write (the drives apply it from SYNC k+1) -> record row k ->
  telemetry (a copy per ~20 cycles, never blocking).

Phases (`run_state` of the record): enable (zero torque while the drives are walked to
Operation enabled) -> approach + settle -> track -> hold -> ramp down -> disable. A
category 1 stop (see `hil.control.safety`) replaces the phases by stopping (hold, then ramp) ->
disable; a category 0 stop goes straight to disable with quick stop.

The supervisor (`hil.control.safety.SafetySupervisor`) makes every safety decision: the
checks, the stop category, the escalation to torque off, the law that holds and ramps the
torque down. The loop carries them out: it switches phases and asks the IO for drive states.

The control law (`hil.control.laws.Law`, the paper's or the user's) gets the cycle's time,
the reference and the measurement as arrays, never the bus or the drives; it reads no time
but the one passed in (the monotonic stamps only fill the record's timing fields). Its
failures are faults of the run like any other (`_law_step`): an exception in `reset` or
`step`, a torque of the wrong shape (LAW_FAULT) or a non-finite one (NON_FINITE_COMMAND) is a
controlled stop of `safety.law_fault_category`, with the exception and the law's file:line in
the end reason; `law_overrun_cycles` steps in a row over `law_budget_s` stop it (OVERRUNS).
Nothing allocates per cycle except what the IO layer needs to send frames (and what a law in
plain numpy allocates for itself).
"""

from __future__ import annotations

import inspect
import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from hil.control import io as hio
from hil.control import safety
from hil.control.plan import Plan
from hil.control.safety import Reason
from hil.data import record
from hil.data.record import (
    RUN_STATE_APPROACH,
    RUN_STATE_DISABLE,
    RUN_STATE_ENABLE,
    RUN_STATE_HOLD,
    RUN_STATE_IDLE,
    RUN_STATE_NAMES,
    RUN_STATE_RAMP_DOWN,
    RUN_STATE_STOPPING,
    RUN_STATE_TRACK,
)
from hil.robot import model

_STOP = int(safety.STOP_REASONS)  # plain ints in the cycle: IntFlag arithmetic is slow
_OPERATOR_STOP = int(Reason.OPERATOR_STOP)


def _kernel_array(a: np.ndarray) -> np.ndarray:
    """The plan's array as the record kernel was compiled for (float64, C order, writable):
    another type would compile a new version of it in the middle of the run."""
    if a.dtype == np.float64 and a.ndim == 2 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


@dataclass(frozen=True)
class LoopOptions:
    mode: Literal["realtime", "lockstep"] = field(
        default="realtime", metadata={"choices": ("realtime", "lockstep"), "help": "timing mode"}
    )
    period_s: float = field(default=1e-3, metadata={"range": (1e-4, 0.1), "help": "control period [s]"})
    read_budget_s: float = field(
        default=0.65e-3,
        metadata={
            "range": (1e-5, 0.1),
            "help": "realtime: collect the drives' samples until the cycle's deadline + this [s]",
        },
    )
    read_spin_s: float = field(
        default=0.65e-3,
        metadata={
            "range": (0.0, 0.1),
            "help": "realtime: poll the bus without blocking for the last this much of the read "
            "budget (a blocking wait pays the wake-up of an idle CPU when the samples come) [s]",
        },
    )
    lockstep_timeout_s: float = field(
        default=0.2,
        metadata={
            "range": (1e-3, 10.0),
            "help": "lockstep: wall time to wait for the samples of a cycle [s]",
        },
    )
    enable_timeout_s: float = field(
        default=2.0, metadata={"range": (0.01, 60.0), "help": "time allowed to reach Operation enabled [s]"}
    )
    disable_timeout_s: float = field(
        default=0.2, metadata={"range": (0.0, 10.0), "help": "cycles spent disabling at the end [s]"}
    )
    settle_s: float = field(
        default=0.5, metadata={"range": (0.0, 60.0), "help": "rest at the start pose before tracking [s]"}
    )
    hold_s: float = field(default=0.3, metadata={"range": (0.0, 60.0), "help": "hold the last pose [s]"})
    approach_speed_rad_s: float = field(
        default=0.5, metadata={"range": (0.01, 10.0), "help": "peak joint speed of the approach [rad/s]"}
    )


@dataclass
class RunResult:
    end_reason: str  # "completed" or the stop description
    stop_flags: int
    stop_category: int | None
    exit_code: int
    cycles: int
    counters: dict[str, Any]


class ControlLoop:
    """Owns one run. Construct everything before `run()`: buffers, plan arrays, views.

    A cycle is read -> update -> write -> record. The update asks the supervisor for its
    checks and, on a stop reason, for its reaction (`_stop`), then runs the handler of the
    current phase, looked up by run state in `_phase`:
      `_enable` (zero torque while the drives are walked to Operation enabled),
      `_control` (approach, track, hold: the controller under test on the plan),
      `_stop_law` (stopping, ramp down: the supervisor's hold-then-ramp law),
      `_disable` (torque off while the drives are disabled).
    A handler takes (k, flags) and returns the flags with its own checks added; it writes the
    torque buffers and the cycle's record fields (`_row_state`, `_ref_row`, `_track`) and sets
    `state` when its phase ends. What the phases share lives in attributes allocated here.
    """

    def __init__(
        self,
        *,
        io: hio.RobotIO,
        clock: Any,  # hil.control.clock.RealtimeClock | LockstepClock
        controller: Any,  # hil.control.laws.Law
        params: model.DeltaParams,
        limits: safety.SafetyLimits,
        options: LoopOptions,
        rows: np.ndarray,  # CYCLE_DTYPE buffer (the run log's memory map), len >= max cycles
        commit: Callable[[int], None],
        plan_builder: Callable[[np.ndarray], Plan],
        telemetry: Any = None,  # hil.telemetry.publisher.TelemetryPublisher or None
        on_event: Callable[[str, dict], None] | None = None,
        service: Any = None,  # hil.control.service.Service: commands, schedules, jobs
    ) -> None:
        self.io = io
        self.clock = clock
        self.controller = controller
        self.params = params
        self.limits = limits
        self.opt = options
        self.rows = rows
        self.commit = commit
        self.plan_builder = plan_builder
        self.telemetry = telemetry
        self.on_event = on_event
        self.service = service
        self._p = params.as_array()
        self.supervisor = safety.SafetySupervisor(limits, period_s=options.period_s, params=self._p)
        self.fb = hio.Feedback()
        self._x = np.zeros(3)
        self._tau = np.zeros(3)  # the torque sent (after the safety limits)
        self._tau_cmd = np.zeros(3)  # the law's output, before them
        self.plan: Plan | None = None
        # The record (the run log's memory map) as a plain ndarray, the type the row kernel
        # was compiled for (`hil.data.record.warmup`).
        self._plain = rows.view(np.ndarray)
        self._sums = np.zeros(3)  # tracking: sum |x_d - x|^2, sum |e1|^2, cycles
        no_ref = np.zeros((1, 3))  # the kernel's reference arrays before a plan exists
        self._ref_q_d = self._ref_qd_d = self._ref_qdd_d = self._ref_x_d = no_ref
        n_diag_w, n_gains_w = record.widths(rows.dtype)
        record.warmup(n_diag_w, n_gains_w)
        # The gains in force, recorded every cycle (a live rig changes them: hil.control.service).
        self._gains_row = np.full(n_gains_w, math.nan)
        self._gains_view = self._gains_row[:0]
        self._row0 = 0  # cycle of row 0 of the current record (a service swaps records)
        self.job = 0  # the service's job of this cycle (0: none, or a plain run)
        self.stop_requested = False
        self.stop_detail = ""
        self.stop_category_asked = 1  # an operator's stop: 1 (hold, ramp) or 0 (torque off now)
        self._blend_j = -1  # cycles into a bumpless blend into a new law (-1: none)
        self._blend_cycles = max(1, round(limits.blend_s / options.period_s))
        self._blend_offset = np.zeros(3)
        self._blend_scratch = np.zeros(3)
        self.state = RUN_STATE_ENABLE
        self.k = 0
        self.max_cycles = len(rows)
        # The cycle's state shared by the handlers (set by run() and the handlers).
        self._period = options.period_s
        self._enable_cycles = self._disable_cycles = 1
        self._all_enabled = (1 << io.n_drives) - 1
        self._plan_i = 0  # row of the plan for the current cycle
        self._plan_n = 0
        self._plan_q_d = self._plan_qd_d = no_ref
        self._plan_states = np.zeros(1, dtype=np.int8)
        self._phase_k0 = 0  # first cycle of the disable phase
        self._row_state = RUN_STATE_ENABLE
        self._ref_row = -1  # the plan row recorded as this cycle's reference, -1: none
        self._track = False  # this cycle counts in the tracking RMSE
        self._e1 = np.zeros(3)  # q_d - q of this cycle (the loop's own, eq. 42)
        self._plan_qdd_d = no_ref
        self._bind_law()
        handlers = {
            RUN_STATE_ENABLE: self._enable,
            RUN_STATE_APPROACH: self._control,
            RUN_STATE_TRACK: self._control,
            RUN_STATE_HOLD: self._control,
            RUN_STATE_STOPPING: self._stop_law,
            RUN_STATE_RAMP_DOWN: self._stop_law,
            RUN_STATE_DISABLE: self._disable,
            RUN_STATE_IDLE: self._idle,
        }
        n_states = len(RUN_STATE_NAMES)
        if sorted(handlers) != list(range(n_states)):
            raise RuntimeError("run states must be 0..n-1 for the dispatch table")
        self._phase = tuple(handlers[s] for s in range(n_states))
        # The phases that apply torque: every drive must stay in Operation enabled.
        self._torque_phase = tuple(s not in (RUN_STATE_ENABLE, RUN_STATE_DISABLE) for s in range(n_states))

    def _bind_law(self) -> None:
        """The law's step, buffers and compute budget as this run uses them."""
        law = self.controller
        self._step = law.fast_step()
        self._law_tau = law.tau
        self._law_diag = law.diag
        self._law_file = inspect.getsourcefile(type(law)) or ""
        self._budget_s = self.limits.law_budget_s or 0.5 * self.opt.period_s
        # A record narrower than the law's gains (one built by hand with record.allocate(n, n_diag):
        # hil.rig always sizes it) keeps the first ones that fit, NaN-free, as many as it holds.
        n = len(law.live_gains())
        self._gains_all = np.zeros(n)
        self._gains_row[:] = math.nan
        self._gains_view = self._gains_row[: min(n, len(self._gains_row))]
        self.gains_changed()

    def gains_changed(self) -> None:
        """The law's gains were changed (a live command, a schedule): record them from now on."""
        self.controller.gain_vector(self._gains_all)
        m = len(self._gains_view)
        self._gains_view[:] = self._gains_all[:m]

    def _law_error(self, exc: BaseException, where: str) -> str:
        """'control law NAME: TYPE: message (in step, at file:line)': the innermost frame in
        the law's own file, else the innermost one."""
        frames = traceback.extract_tb(exc.__traceback__)
        own = [f for f in frames if f.filename == self._law_file]
        f = (own or frames or [None])[-1]
        at = f", at {f.filename}:{f.lineno}" if f is not None else ""
        msg = str(exc).splitlines()[0][:300] if str(exc) else ""
        return f"control law {self.controller.name} raised {type(exc).__name__}: {msg} (in {where}{at})"

    def _check_law_buffers(self, k: int) -> int:
        """The law rebound its `tau` or `diag`: adopt arrays of the right shape, else a fault."""
        law = self.controller
        tau, diag = law.tau, law.diag
        n = len(law.diagnostics)
        ok_tau = isinstance(tau, np.ndarray) and tau.shape == (3,) and tau.dtype.kind == "f"
        ok_diag = isinstance(diag, np.ndarray) and diag.shape == (n, 3) and diag.dtype == np.float64
        if ok_tau and ok_diag:
            self._law_tau = tau
            self._law_diag = diag
            return 0
        what = (
            f"tau of shape {getattr(tau, 'shape', type(tau).__name__)}, expected (3,)"
            if not ok_tau
            else f"diag of shape {getattr(diag, 'shape', type(diag).__name__)}, expected ({n}, 3)"
        )
        return self.supervisor.law_fault(k, f"control law {law.name} gave {what}")

    # ------------------------------------------------------------------ public
    def request_stop(self, detail: str = "operator stop", category: int = 1) -> None:
        """Ask for an operator stop (signal handlers call this; it only sets flags): category 1
        holds and ramps the torque down, 0 takes it off now (an emergency stop)."""
        if not self.stop_requested or category < self.stop_category_asked:
            self.stop_detail = detail
            self.stop_category_asked = category
        self.stop_requested = True

    def status(self) -> dict[str, Any]:
        """What `hil/<rig>/status` answers: cheap, built on demand."""
        ssx, ssj, n_track = self._sums.tolist()
        n = max(n_track, 1)
        return {
            "state": RUN_STATE_NAMES.get(self.state, str(self.state)),
            "cycle": self.k,
            "rmse_x_mm_running": 1e3 * math.sqrt(ssx / n) if n_track else None,
            "rmse_j_deg_running": math.degrees(math.sqrt(ssj / n)) if n_track else None,
            "overruns": int(getattr(self.clock, "overruns", 0)),
            "saturated_cycles": self.supervisor.saturated_cycles,
            "statusword": [int(s) for s in self.fb.statusword],
            "enabled_mask": int(self.fb.enabled_mask),
            "stop_flags": safety.describe(int(self.supervisor.latched)),
            "controller": self.controller.name,
            "gains": self.controller.gains_dict(),
            **(self.service.status() if self.service is not None else {}),
        }

    def run(self) -> RunResult:
        opt = self.opt
        period = opt.period_s
        clock = self.clock
        io = self.io
        fb = self.fb
        sup = self.supervisor
        sums = self._sums
        p = self._p
        x = self._x
        tau = self._tau
        tau_cmd = self._tau_cmd
        phase = self._phase
        torque_phase = self._torque_phase
        # The controller, IO and options as they are now (a hook of the caller may have
        # replaced them since the construction).
        self._bind_law()
        all_enabled = self._all_enabled = (1 << io.n_drives) - 1
        self._period = period
        self._enable_cycles = max(1, round(opt.enable_timeout_s / period))
        disable_cycles = self._disable_cycles = max(1, round(opt.disable_timeout_s / period))
        lockstep = opt.mode == "lockstep"
        budget_ns = int((opt.lockstep_timeout_s if lockstep else opt.read_budget_s) * 1e9)
        loss_cycles = self.limits.feedback_loss_cycles

        io.request(hio.TARGET_ENABLED)
        self._emit("state", state="enable")
        clock.start()
        prev_wake_ns = None
        end_reason = "completed"
        k = 0
        silent = 0  # consecutive cycles without a fresh sample from any drive, in disable
        svc = self.service
        while True:
            if k - self._row0 >= self.max_cycles:
                end_reason = "record full"
                sup.latch(k, Reason.OPERATOR_STOP, f"cycle {k}: run record full")
                break
            # ---------------- read
            now_ns, late_ns = clock.wait_next()
            io.begin_cycle()
            t0 = time.monotonic_ns()
            # Realtime: the budget counts from the cycle's deadline, not from the wake-up, so
            # that a cycle that starts late waits less and still ends in its period; waiting
            # the whole budget after a late start makes one overrun cascade into the next
            # cycles. Lockstep has no deadline: wall time from the SYNC.
            deadline = t0 + budget_ns if lockstep else now_ns - late_ns + budget_ns
            io.read(deadline, fb)
            t_read = time.monotonic_ns()
            if model.fk_kernel(p, fb.q, x) != 0:
                x[:] = math.nan
            dt_meas = (now_ns - prev_wake_ns) * 1e-9 if prev_wake_ns is not None else period

            # ---------------- update: the supervisor's checks and reaction, then the phase
            state = self.state
            flags = sup.check_feedback(k, fb.q, fb.qd, x, fb.fresh_mask, dt_meas)
            for ev in io.poll_events():
                flags |= ev.reason
                sup.on_io_event(k, ev.reason, ev.text)
                self._emit("io", reason=safety.describe(ev.reason), text=ev.text, node=ev.node)
            flags |= sup.check_cycle(
                k, clock.missed, fb.enabled_mask == all_enabled, fb.statusword, torque_phase[state]
            )
            if svc is not None:  # commands and schedules take effect at this cycle's boundary
                svc.on_cycle(self, k)
                state = self.state
            if self.stop_requested:
                flags |= _OPERATOR_STOP
                if self.stop_category_asked == 0 and sup.category == 1:  # an emergency stop now
                    state = self._stop(k, flags, state)
            if flags & sup.stop_mask:
                state = self._stop(k, flags, state)
            self._ref_row = -1
            self._track = False
            flags = phase[state](k, flags)

            # ---------------- write
            io.write(tau)
            t1 = time.monotonic_ns()

            # ---------------- record (row k), off the critical path: one kernel call
            row = k - self._row0
            record.store_row_kernel(
                self._plain, row, k, k * period, self._row_state, self._ref_row,
                self._ref_q_d, self._ref_qd_d, self._ref_qdd_d, self._ref_x_d, self._law_diag,
                self._gains_view, self.job, fb.q, fb.qd, x, tau_cmd, tau, fb.statusword,
                dt_meas, late_ns * 1e-9, (t1 - t_read) * 1e-9, (t_read - t0) * 1e-9,
                1 if clock.missed else 0, int(fb.fresh_mask), int(flags) | int(sup.latched),
                self._track, sums,
            )  # fmt: skip
            self.commit(row)
            prev_wake_ns = now_ns
            state = self.state
            self.k = k
            tel = self.telemetry
            if tel is not None:
                tel.publish_cycle(self.rows, row)
                tel.poll(self.status)
            k += 1
            if state == RUN_STATE_DISABLE:
                # Leave once the drives confirm the disable; or when no drive answers any
                # more, as nobody can confirm it; or after ten times the time allowed (the
                # record then says that they did not confirm).
                n = k - self._phase_k0
                silent = silent + 1 if fb.fresh_mask == 0 else 0
                if n >= disable_cycles and fb.enabled_mask == 0:
                    break
                if silent >= loss_cycles or n >= 10 * disable_cycles:
                    break
        self.k = k
        return self._result(k, end_reason)

    def _result(self, cycles: int, end_reason: str) -> RunResult:
        """The run's outcome: the supervisor's account of a stop, else `end_reason`."""
        sup = self.supervisor
        flags = int(sup.latched)
        if flags:
            end_reason = sup.describe_stop()
        if self.fb.enabled_mask:
            end_reason += "; drives did not confirm disable"
        counters = dict(self.io.counters())
        counters.update(
            overruns=int(getattr(self.clock, "overruns", 0)),
            saturated_cycles=sup.saturated_cycles,
            stale_samples=sup.stale_samples,
        )
        self._emit("end", reason=end_reason, cycles=cycles)
        return RunResult(
            end_reason=end_reason,
            stop_flags=flags,
            stop_category=sup.category,
            exit_code=safety.exit_code(flags),
            cycles=cycles,
            counters=counters,
        )

    # ------------------------------------------------------------------ reactions
    def _stop(self, k: int, flags: int, state: int) -> int:
        """Carry out the supervisor's reaction to this cycle's stop reasons (a new stop, or a
        controlled stop escalated to torque off); returns the phase to run now."""
        sup = self.supervisor
        detail = self.stop_detail if flags & _OPERATOR_STOP else ""
        if sup.category is None:
            can_hold = state != RUN_STATE_ENABLE and not (
                flags & _OPERATOR_STOP and self.stop_category_asked == 0
            )
            category = sup.start_stop(k, flags, detail, can_hold=can_hold)
        else:
            category = sup.escalate(k, flags, detail)
        if category == 0:
            # Torque off now: quick stop, then disable voltage.
            state = RUN_STATE_DISABLE
            self._phase_k0 = k
            self.io.request(hio.TARGET_QUICK_STOP)
        else:
            state = RUN_STATE_STOPPING
            sup.stop_law.start(self.fb.q, stop=True)
        self.state = state
        self._emit(
            "safety_stop",
            category=category,
            reasons=safety.describe(int(sup.latched)),
            detail=sup.detail,
            cycle=k,
        )
        return state

    # ------------------------------------------------------------------ phases
    def _enable(self, k: int, flags: int) -> int:
        """Zero torque while the IO walks the drives to Operation enabled. Once they are,
        build the plan from where the robot is and run its first row in this same cycle
        (the controller's u(0) = 0); if they are not in time, stop with torque off."""
        self._tau[:] = 0.0
        fb = self.fb
        if fb.enabled_mask == self._all_enabled and self.service is not None and self.service.serving:
            self.enter_idle(k, fb.q)  # a service holds the robot where it is, between jobs
            return self._idle(k, flags)
        if fb.enabled_mask == self._all_enabled:
            plan = self.plan = self.plan_builder(fb.q.copy())
            self._ref_q_d, self._ref_qd_d, self._ref_qdd_d, self._ref_x_d = (
                _kernel_array(a) for a in (plan.q_d, plan.qd_d, plan.qdd_d, plan.x_d)
            )
            if plan.n + k + self.supervisor.stop_law.ramp_cycles + self._disable_cycles + 8 > self.max_cycles:
                raise RuntimeError("run record too small for the plan")
            self._plan_n = plan.n
            self._plan_q_d = plan.q_d
            self._plan_qd_d = plan.qd_d
            self._plan_qdd_d = plan.qdd_d
            self._plan_states = plan.run_state
            self._plan_i = 0
            state = self.state = int(plan.run_state[0])
            try:
                self.controller.reset(k * self._period, plan.q_d[0], plan.qd_d[0], plan.qdd_d[0], fb.q, fb.qd)
            except Exception as exc:  # the user's code: a fault of the run, not a crash
                flags |= self.supervisor.law_fault(k, self._law_error(exc, "reset"))
                self._row_state = state
                self._stop(k, flags, state)
                return flags
            self._emit("state", state=RUN_STATE_NAMES[state], cycle=k)
            return self._control(k, flags)
        if k >= self._enable_cycles:
            flags |= self.supervisor.drives_not_enabled(k)
            self._stop(k, flags, RUN_STATE_ENABLE)
            return self._disable(k, flags)
        self._row_state = RUN_STATE_ENABLE
        return flags

    def _control(self, k: int, flags: int) -> int:
        """approach, track, hold: the controller on the plan's row, then the command checks
        (saturation, tracking error, finiteness); the plan's run states give the next phase,
        its end the ramp down."""
        state = self.state
        i = self._plan_i
        fb = self.fb
        tau = self._tau
        q_d = self._plan_q_d[i]
        sup = self.supervisor
        t0 = time.monotonic_ns()
        try:
            self._step(
                k * self._period, q_d, self._plan_qd_d[i], self._plan_qdd_d[i], fb.q, fb.qd, self._period
            )
        except Exception as exc:  # the user's code: a fault of the run, not a crash
            flags |= sup.law_fault(k, self._law_error(exc, "step"))
            self._tau_cmd[:] = math.nan  # the law gave nothing; the last torque stays sent
        else:
            flags |= sup.check_law_time(k, (time.monotonic_ns() - t0) * 1e-9, self._budget_s)
            law = self.controller
            if law.tau is not self._law_tau or law.diag is not self._law_diag:
                flags |= self._check_law_buffers(k)
            if not flags & _STOP:
                tau_c = self._law_tau
                j = self._blend_j
                if j >= 0:  # a bumpless hand-over into this law: blend from the torque last sent
                    if j == 0:
                        np.subtract(tau, tau_c, out=self._blend_offset)
                    np.multiply(self._blend_offset, 1.0 - j / self._blend_cycles, out=self._blend_scratch)
                    np.add(tau_c, self._blend_scratch, out=tau)
                    self._blend_j = j + 1 if j + 1 < self._blend_cycles else -1
                else:
                    tau[:] = tau_c
                self._tau_cmd[:] = tau
        np.subtract(q_d, fb.q, out=self._e1)
        flags |= sup.check_command(k, self._e1, tau, state == RUN_STATE_TRACK)
        self._row_state = state
        self._ref_row = i
        if flags & _STOP:
            if self._stop(k, flags, state) == RUN_STATE_DISABLE:
                tau[:] = 0.0
            return flags
        self._track = state == RUN_STATE_TRACK  # this cycle counts in the RMSE (the record adds it)
        i += 1
        self._plan_i = i
        if i >= self._plan_n:
            if self.service is not None and self.service.serving:
                self.service.job_done(self, k, "completed")
            else:
                self.state = RUN_STATE_RAMP_DOWN
                self.supervisor.stop_law.start(self._plan_q_d[-1], stop=False)
                self._emit("state", state="ramp_down", cycle=k)
        elif self._plan_states[i] != state:
            state = self.state = int(self._plan_states[i])
            self._emit("state", state=RUN_STATE_NAMES[state], cycle=k)
        return flags

    # ------------------------------------------------------------------ service (jobs)
    def enter_idle(self, k: int, q_hold: np.ndarray) -> None:
        """Hold `q_hold` with the supervisor's hold law (blended in from the torque last sent,
        no ramp) until the service starts a job or shuts down."""
        self.supervisor.stop_law.start_hold(q_hold)
        self.state = RUN_STATE_IDLE
        self._blend_j = -1
        self._emit("state", state="idle", cycle=k)

    def _idle(self, k: int, flags: int) -> int:
        """Between jobs: the hold law at the pose where the robot was left."""
        self._row_state = RUN_STATE_IDLE
        self.supervisor.stop_law.step(k, self.fb.q, self.fb.qd, self._tau_cmd, self._tau)
        return flags

    def start_job(self, k: int, law: Any, plan: Plan, job: int) -> str:
        """Hand the robot over to `law` on `plan` at this cycle's boundary (the service calls
        this from `on_cycle`, with its record already swapped in): reset at the current sample,
        then a bumpless start: the law starts its integral from the torque last sent if it can
        (`Law.start_from`), else the loop blends from that torque over `safety.blend_s`.
        Returns "" or the law's error (nothing changed then)."""
        fb = self.fb
        t = k * self._period
        try:
            law.reset(t, plan.q_d[0], plan.qd_d[0], plan.qdd_d[0], fb.q, fb.qd)
            bumpless = bool(law.start_from(self._tau.copy()))
        except Exception as exc:  # the user's code: refused, the robot stays held
            return f"control law {law.name} raised {type(exc).__name__} in reset: {exc}"
        self.controller = law
        self._bind_law()
        self.plan = plan
        self._ref_q_d, self._ref_qd_d, self._ref_qdd_d, self._ref_x_d = (
            _kernel_array(a) for a in (plan.q_d, plan.qd_d, plan.qdd_d, plan.x_d)
        )
        self._plan_n = plan.n
        self._plan_q_d = plan.q_d
        self._plan_qd_d = plan.qd_d
        self._plan_qdd_d = plan.qdd_d
        self._plan_states = plan.run_state
        self._plan_i = 0
        self._sums[:] = 0.0
        self.job = job
        self._blend_j = -1 if bumpless else 0
        self.state = int(plan.run_state[0])
        self._emit("state", state=RUN_STATE_NAMES[self.state], cycle=k)
        return ""

    def swap_record(self, k: int, rows: np.ndarray, commit: Callable[[int], None]) -> None:
        """From cycle k on, rows go to `rows` (row 0 = cycle k); the telemetry's partial batch
        of the old record is sent first."""
        if self.telemetry is not None:
            self.telemetry.flush()
            self.telemetry.cycle_base = k
        self.rows = rows
        self._plain = rows.view(np.ndarray)
        self.commit = commit
        self.max_cycles = len(rows)
        self._row0 = k

    def begin_shutdown(self, k: int) -> None:
        """End the service: from where the robot is, blend into the hold law and ramp the
        torque down, then disable (the end of a run's own path)."""
        self.supervisor.stop_law.start(self.fb.q, stop=False)
        self.state = RUN_STATE_RAMP_DOWN
        self._blend_j = -1
        self._emit("state", state="ramp_down", cycle=k)

    def _stop_law(self, k: int, flags: int) -> int:
        """stopping, ramp down: the supervisor's stop law (hold, then ramp); disable the drives
        once the torque is zero."""
        state = self.state
        self._row_state = state
        fb = self.fb
        sup = self.supervisor
        if sup.stop_law.step(k, fb.q, fb.qd, self._tau_cmd, self._tau) <= 0.0:
            self.state = RUN_STATE_DISABLE
            self._phase_k0 = k
            self.io.request(hio.TARGET_DISABLED)
            if sup.category is None:
                sup.run_completed()
            self._emit("state", state="disable", cycle=k)
        return flags

    def _disable(self, k: int, flags: int) -> int:
        """Torque off while the drives are disabled (run() ends the run when they confirm)."""
        self._tau[:] = 0.0
        self._tau_cmd[:] = 0.0
        self._row_state = RUN_STATE_DISABLE
        return flags

    def _emit(self, kind: str, **fields: Any) -> None:
        if self.telemetry is not None:
            self.telemetry.event(kind, **fields)
        if self.on_event is not None:
            self.on_event(kind, fields)
