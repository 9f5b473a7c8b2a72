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

Nothing here reads the time except through the injected clock; nothing allocates per cycle
except what the IO layer needs to send frames.
"""

from __future__ import annotations

import math
import time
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
    RUN_STATE_NAMES,
    RUN_STATE_RAMP_DOWN,
    RUN_STATE_STOPPING,
    RUN_STATE_TRACK,
)
from hil.robot import model

_CONTROLLER_STATES = (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD)
_STOP = int(safety.STOP_REASONS)  # plain ints in the cycle: IntFlag arithmetic is slow
_IMMEDIATE = int(safety.IMMEDIATE_STOP_REASONS)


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
    """Owns one run. Construct everything before `run()`: buffers, plan arrays, views."""

    def __init__(
        self,
        *,
        io: hio.RobotIO,
        clock: Any,  # hil.control.clock.RealtimeClock | LockstepClock
        controller: Any,  # hil.control.controllers.Controller
        params: model.DeltaParams,
        limits: safety.SafetyLimits,
        options: LoopOptions,
        rows: np.ndarray,  # CYCLE_DTYPE buffer (the run log's memory map), len >= max cycles
        commit: Callable[[int], None],
        plan_builder: Callable[[np.ndarray], Plan],
        telemetry: Any = None,  # hil.telemetry.publisher.TelemetryPublisher or None
        on_event: Callable[[str, dict], None] | None = None,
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
        self.supervisor = safety.SafetySupervisor(limits)
        self.supervisor.period_s = options.period_s
        self._p = params.as_array()
        self.fb = hio.Feedback()
        self._x = np.zeros(3)
        self._tau = np.zeros(3)
        self._tau_cmd = np.zeros(3)
        self._grav = np.zeros(3)
        self._q_hold = np.zeros(3)
        self._zero3 = np.zeros(3)
        self._tau_prev = np.zeros(3)
        self._offset = np.zeros(3)
        self._blend_pending = False
        self._M = np.zeros((3, 3))
        self._cqd = np.zeros(3)
        self.plan: Plan | None = None
        # The record (the run log's memory map) as a plain ndarray, the type the row kernel
        # was compiled for (`hil.data.record.warmup`).
        self._plain = rows.view(np.ndarray)
        self._sums = np.zeros(3)  # tracking: sum |x_d - x|^2, sum |e1|^2, cycles
        self._no_ref = np.zeros((1, 3))  # the kernel's reference arrays before a plan exists
        record.warmup()
        self.stop_requested = False
        self.stop_detail = ""
        self.state = RUN_STATE_ENABLE
        self.k = 0
        self.max_cycles = len(rows)

    # ------------------------------------------------------------------ public
    def request_stop(self, detail: str = "operator stop") -> None:
        """Ask for a controlled stop (signal handlers call this; it only sets a flag)."""
        self.stop_requested = True
        self.stop_detail = detail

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
        }

    def run(self) -> RunResult:
        opt = self.opt
        period = opt.period_s
        clock = self.clock
        io = self.io
        fb = self.fb
        sup = self.supervisor
        plain = self._plain
        sums = self._sums
        diag_buf = self.controller.diag.buf
        plan_q_d = plan_qd_d = plan_qdd_d = plan_x_d = self._no_ref
        p = self._p
        x = self._x
        tau = self._tau
        lockstep = opt.mode == "lockstep"
        budget_ns = int((opt.lockstep_timeout_s if lockstep else opt.read_budget_s) * 1e9)
        enable_cycles = max(1, round(opt.enable_timeout_s / period))
        disable_cycles = max(1, round(opt.disable_timeout_s / period))
        ramp_cycles = max(1, round(self.limits.ramp_s / period))
        hold_cycles = round(self.limits.hold_s / period)
        blend_cycles = max(1, round(self.limits.blend_s / period))

        io.request(hio.TARGET_ENABLED)
        self._emit("state", state="enable")
        clock.start()
        prev_wake_ns = None
        plan_i = 0  # row of the plan for the current cycle
        phase_k0 = 0  # first cycle of the current phase
        category: int | None = None
        end_reason = "completed"
        k = 0
        plan = None
        controller = self.controller
        silent = 0  # consecutive cycles without a fresh sample from any drive, in disable
        while True:
            if k >= self.max_cycles:
                end_reason = "record full"
                sup.latch(k, Reason.OPERATOR_STOP, f"cycle {k}: run record full")
                break
            now_ns, late_ns = clock.wait_next()
            io.begin_cycle()
            t0 = time.monotonic_ns()
            # Realtime: the budget counts from the cycle's deadline, not from the wake-up, so
            # that a cycle that starts late waits less and still ends in its period; waiting
            # the whole budget after a late start is what made one overrun cascade into the
            # next cycles. Lockstep has no deadline: wall time from the SYNC.
            deadline = t0 + budget_ns if lockstep else now_ns - late_ns + budget_ns
            io.read(deadline, fb)
            t_read = time.monotonic_ns()
            if model.fk_kernel(p, fb.q, x) != 0:
                x[:] = math.nan
            dt_meas = (now_ns - prev_wake_ns) * 1e-9 if prev_wake_ns is not None else period
            flags = sup.check_feedback(k, fb.q, fb.qd, x, fb.fresh_mask, dt_meas)
            for ev in io.poll_events():
                flags |= ev.reason
                sup.latch(k, ev.reason, f"cycle {k}: {ev.text}")
                self._emit("io", reason=safety.describe(ev.reason), text=ev.text, node=ev.node)
            flags |= sup.check_timing(k, bool(clock.missed))
            if self.stop_requested:
                flags |= Reason.OPERATOR_STOP
            state = self.state
            enabled_all = fb.enabled_mask == (1 << io.n_drives) - 1
            if state not in (RUN_STATE_ENABLE, RUN_STATE_DISABLE) and not enabled_all:
                flags |= Reason.DRIVE_DISABLED
                sup._note(k, f"a drive left Operation enabled (statusword {fb.statusword.tolist()})")

            # ---------------- update
            if state == RUN_STATE_DISABLE and category is None:
                pass  # the end of a completed run: torque is already zero, nothing to stop
            elif category is None and flags & _STOP:
                category, state = self._start_stop(k, flags, state, fb.q)
                phase_k0 = k
            elif category == 1 and flags & _IMMEDIATE:
                # A controlled stop that loses its feedback or a drive: escalate to torque off.
                category, state = self._start_stop(k, flags, RUN_STATE_ENABLE, fb.q)
                phase_k0 = k
                sup.escalation = sup.last_note or f"cycle {k}: {safety.describe(flags & _IMMEDIATE)}"
            ref_row = -1
            track = False
            if state == RUN_STATE_ENABLE:
                tau[:] = 0.0
                if enabled_all:
                    plan = self.plan = self.plan_builder(fb.q.copy())
                    plan_q_d, plan_qd_d, plan_qdd_d, plan_x_d = (
                        _kernel_array(a) for a in (plan.q_d, plan.qd_d, plan.qdd_d, plan.x_d)
                    )
                    if plan.n + k + ramp_cycles + disable_cycles + 8 > self.max_cycles:
                        raise RuntimeError("run record too small for the plan")
                    state = int(plan.run_state[0])
                    plan_i = 0
                    controller.reset(plan.q_d[0], plan.qd_d[0], fb.q, fb.qd)
                    self._emit("state", state=RUN_STATE_NAMES[state], cycle=k)
                elif k >= enable_cycles:
                    flags |= Reason.DRIVE_DISABLED
                    sup._note(k, f"drives not in Operation enabled after {k} cycles")
                    category, state = self._start_stop(k, flags, state, fb.q)
                    phase_k0 = k
            row_state = state
            if state in _CONTROLLER_STATES:
                ref_row = plan_i
                tau_c = controller.step(plan.q_d[plan_i], plan.qd_d[plan_i], fb.q, fb.qd, period)
                tau[:] = tau_c
                self._tau_cmd[:] = tau_c
                flags |= sup.check_command(k, controller.diag.e1, tau, state == RUN_STATE_TRACK)
                if flags & _STOP and category is None:
                    category, state = self._start_stop(k, flags, state, fb.q)
                    phase_k0 = k
                    if category == 0:
                        tau[:] = 0.0
                else:
                    track = state == RUN_STATE_TRACK  # this cycle counts in the RMSE (the record adds it)
                    plan_i += 1
                    if plan_i >= plan.n:
                        state = RUN_STATE_RAMP_DOWN
                        self._q_hold[:] = plan.q_d[-1]
                        self._blend_pending = True
                        self._emit("state", state="ramp_down", cycle=k)
                    elif plan.run_state[plan_i] != state:
                        state = int(plan.run_state[plan_i])
                        self._emit("state", state=RUN_STATE_NAMES[state], cycle=k)
            elif state in (RUN_STATE_STOPPING, RUN_STATE_RAMP_DOWN):
                row_state = state
                model.dynamics_terms_kernel(p, fb.q, self._zero3, self._M, self._cqd, self._grav)
                if self._blend_pending:
                    # First cycle of the hold law: blend into it from the last torque sent,
                    # so that the switch is no torque step.
                    self._blend_pending = False
                    phase_k0 = k
                    safety.hold_torque(self.limits, self._q_hold, fb.q, fb.qd, self._grav, 1.0, tau)
                    np.subtract(self._tau_prev, tau, out=self._offset)
                j = k - phase_k0
                rest = max(hold_cycles, blend_cycles) if state == RUN_STATE_STOPPING else blend_cycles
                scale = 1.0 if j < rest else max(0.0, 1.0 - (j - rest) / ramp_cycles)
                w = max(0.0, 1.0 - j / blend_cycles)
                safety.hold_torque(self.limits, self._q_hold, fb.q, fb.qd, self._grav, scale, tau)
                tau += w * self._offset
                np.clip(tau, -self.limits.torque_limit_nm, self.limits.torque_limit_nm, out=tau)
                self._tau_cmd[:] = tau
                if not np.all(np.isfinite(tau)):
                    tau[:] = 0.0
                if scale <= 0.0:
                    state = RUN_STATE_DISABLE
                    phase_k0 = k
                    io.request(hio.TARGET_DISABLED)
                    self._emit("state", state="disable", cycle=k)
            elif state == RUN_STATE_DISABLE:
                tau[:] = 0.0
                self._tau_cmd[:] = 0.0
            # ---------------- write
            io.write(tau)
            self._tau_prev[:] = tau
            t1 = time.monotonic_ns()

            # ---------------- record (row k), off the critical path: one kernel call
            record.store_row_kernel(
                plain, k, k * period, row_state, ref_row,
                plan_q_d, plan_qd_d, plan_qdd_d, plan_x_d, diag_buf,
                fb.q, fb.qd, x, self._tau_cmd, tau, fb.statusword,
                (now_ns - prev_wake_ns) * 1e-9 if prev_wake_ns is not None else period,
                late_ns * 1e-9, (t1 - t_read) * 1e-9, (t_read - t0) * 1e-9,
                1 if clock.missed else 0, int(fb.fresh_mask), int(flags) | int(sup.latched), track, sums,
            )  # fmt: skip
            self.commit(k)
            prev_wake_ns = now_ns
            self.state = state
            self.k = k
            tel = self.telemetry
            if tel is not None:
                tel.publish_cycle(self.rows, k)
                tel.poll(self.status)
            k += 1
            if state == RUN_STATE_DISABLE and k - phase_k0 >= disable_cycles and fb.enabled_mask == 0:
                break
            if state == RUN_STATE_DISABLE and fb.fresh_mask == 0:
                silent += 1
                if silent >= self.limits.feedback_loss_cycles:
                    break  # no drive answers any more: nobody can confirm the disable
            else:
                silent = 0
            if state == RUN_STATE_DISABLE and k - phase_k0 >= 10 * disable_cycles:
                break  # drives did not confirm: leave anyway, the record says so
        self.k = k
        flags = int(sup.latched)
        if flags:
            end_reason = f"safety stop (category {category}): {safety.describe(flags)}"
            if sup.detail:
                end_reason += f" [{sup.detail}]"
            if sup.escalation:
                end_reason += f", then torque off: [{sup.escalation}]"
        if fb.enabled_mask:
            end_reason += "; drives did not confirm disable"
        counters = dict(io.counters())
        counters.update(
            overruns=int(getattr(clock, "overruns", 0)),
            saturated_cycles=sup.saturated_cycles,
            stale_samples=sup.stale_samples,
        )
        self._emit("end", reason=end_reason, cycles=k)
        return RunResult(
            end_reason=end_reason,
            stop_flags=flags,
            stop_category=category,
            exit_code=safety.exit_code(flags),
            cycles=k,
            counters=counters,
        )

    def _start_stop(self, k: int, flags: int, state: int, q: np.ndarray) -> tuple[int, int]:
        """Latch the reasons and pick the reaction: (category, next state)."""
        sup = self.supervisor
        category = safety.stop_category(flags)
        sup.latch(k, flags, self.stop_detail if flags & Reason.OPERATOR_STOP else "")
        if state == RUN_STATE_ENABLE or category == 0:
            # Nothing to hold with: torque off now (quick stop, then disable voltage).
            category = 0
            next_state = RUN_STATE_DISABLE
            self.io.request(hio.TARGET_QUICK_STOP)
        else:
            next_state = RUN_STATE_STOPPING
            self._q_hold[:] = q
            self._blend_pending = True
        self._emit(
            "safety_stop",
            category=category,
            reasons=safety.describe(int(sup.latched)),
            detail=sup.detail,
            cycle=k,
        )
        return category, next_state

    def _emit(self, kind: str, **fields: Any) -> None:
        if self.telemetry is not None:
            self.telemetry.event(kind, **fields)
        if self.on_event is not None:
            self.on_event(kind, fields)
