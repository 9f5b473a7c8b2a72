"""Safety supervisor of the control loop: limits checked every cycle, reactions as data.

Stop categories (IEC 60204-1), chosen for a Delta robot without brakes, where removing the
torque lets the arms and the plate drop to their rest (hanging) position:

- Category 1, controlled stop : used whenever the feedback is still
  trustworthy. The supervisor's own hold law (PD on the pose where the stop began, with the
  model's gravity compensation; independent of the controller under test, which may be the
  cause) brakes the robot to rest for `hold_s`, then the torque is ramped to zero over
  `ramp_s` so that the plate sinks slowly instead of falling, then the drives are disabled.
  Reasons: joint range, Cartesian workspace, tracking error, a non-finite value in the
  controller, too many consecutive overruns, an operator stop (Ctrl-C, SIGTERM).
- Category 0, immediate torque off : when the loop can no longer see or
  command the robot safely: feedback loss, heartbeat loss, a drive fault (EMCY: that drive
  has already cut its torque), a bus error or bus-off, a non-finite measurement. Every
  drive gets Quick stop then Disable voltage at once: the plate drops, which for this light
  robot is the lesser harm than acting on stale or missing feedback.

Torque saturation at the motor limit is not a stop: it is applied and counted.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numba
import numpy as np

from hil.robot import model


class Reason(enum.IntFlag):
    """Bits of `safety_flags` in the run record."""

    NONE = 0
    TORQUE_SATURATED = 1 << 0  # counted, no stop
    FEEDBACK_STALE = 1 << 1  # a drive's TPDO missing this cycle, below the threshold: no stop
    JOINT_RANGE = 1 << 2
    WORKSPACE = 1 << 3
    TRACKING_ERROR = 1 << 4
    NON_FINITE_COMMAND = 1 << 5
    OVERRUNS = 1 << 6
    OPERATOR_STOP = 1 << 7
    FEEDBACK_LOSS = 1 << 8
    HEARTBEAT_LOSS = 1 << 9
    DRIVE_FAULT = 1 << 10
    BUS_ERROR = 1 << 11
    NON_FINITE_FEEDBACK = 1 << 12
    DRIVE_DISABLED = 1 << 13  # a drive left Operation enabled without an EMCY
    IMPLAUSIBLE_FEEDBACK = 1 << 14  # an encoder sample that breaks the plausibility limits
    LAW_FAULT = 1 << 15  # the control law raised, or gave a torque of the wrong shape


CONTROLLED_STOP_REASONS = (
    Reason.JOINT_RANGE
    | Reason.WORKSPACE
    | Reason.TRACKING_ERROR
    | Reason.NON_FINITE_COMMAND
    | Reason.OVERRUNS
    | Reason.OPERATOR_STOP
    | Reason.LAW_FAULT
)
IMMEDIATE_STOP_REASONS = (
    Reason.FEEDBACK_LOSS
    | Reason.HEARTBEAT_LOSS
    | Reason.DRIVE_FAULT
    | Reason.BUS_ERROR
    | Reason.NON_FINITE_FEEDBACK
    | Reason.DRIVE_DISABLED
    | Reason.IMPLAUSIBLE_FEEDBACK
)
STOP_REASONS = CONTROLLED_STOP_REASONS | IMMEDIATE_STOP_REASONS


# Plain ints for the per-cycle checks (IntFlag arithmetic costs a microsecond per operation).
_STALE = int(Reason.FEEDBACK_STALE)
_LOSS = int(Reason.FEEDBACK_LOSS)
_IMPLAUSIBLE = int(Reason.IMPLAUSIBLE_FEEDBACK)
_NON_FINITE_FEEDBACK = int(Reason.NON_FINITE_FEEDBACK)
_NON_FINITE_COMMAND = int(Reason.NON_FINITE_COMMAND)
_JOINT_RANGE = int(Reason.JOINT_RANGE)
_WORKSPACE = int(Reason.WORKSPACE)
_TRACKING = int(Reason.TRACKING_ERROR)
_SATURATED = int(Reason.TORQUE_SATURATED)
_OVERRUNS = int(Reason.OVERRUNS)
_DRIVE_DISABLED = int(Reason.DRIVE_DISABLED)
_LAW_FAULT = int(Reason.LAW_FAULT)
_STOP = int(STOP_REASONS)
_IMMEDIATE = int(IMMEDIATE_STOP_REASONS)


def describe(flags: int) -> str:
    names = [r.name.lower() for r in Reason if r and flags & r]
    return ", ".join(names) if names else "none"


def stop_category(flags: int) -> int | None:
    """0 or 1 for a stop, None if no stop is needed. Category 0 wins over 1."""
    if flags & IMMEDIATE_STOP_REASONS:
        return 0
    if flags & CONTROLLED_STOP_REASONS:
        return 1
    return None


# Exit codes of `hil run`: 0 success; one per stop family so scripts can tell them apart.
EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_BRINGUP = 3
EXIT_CONTROLLED_STOP = 4
EXIT_IMMEDIATE_STOP = 5
EXIT_OPERATOR_STOP = 130


def exit_code(flags: int) -> int:
    if not flags & STOP_REASONS:
        return EXIT_OK
    if flags & IMMEDIATE_STOP_REASONS:
        return EXIT_IMMEDIATE_STOP
    if flags & ~Reason.OPERATOR_STOP & CONTROLLED_STOP_REASONS:
        return EXIT_CONTROLLED_STOP
    return EXIT_OPERATOR_STOP


def _r(lo: float, hi: float, help_: str, default: float) -> object:
    return field(default=default, metadata={"range": (lo, hi), "help": help_})


@dataclass(frozen=True)
class SafetyLimits:
    torque_limit_nm: float = _r(0.0, 1000.0, "saturate each motor torque at +- this [N m]", 23.0)
    joint_min_rad: float = _r(-math.pi, math.pi, "lowest rear-arm angle (up) [rad]", -0.70)
    joint_max_rad: float = _r(-math.pi, math.pi, "highest rear-arm angle (down) [rad]", 1.50)
    workspace_radius_m: float = _r(0.0, 2.0, "max horizontal distance of the plate from the axis [m]", 0.30)
    workspace_z_min_m: float = _r(-3.0, 0.0, "lowest plate height [m]", -0.70)
    workspace_z_max_m: float = _r(-3.0, 0.0, "highest plate height [m]", -0.20)
    tracking_error_limit_rad: float = _r(0.0, 3.2, "max |q_d - q| of any joint [rad]", 0.15)
    feedback_loss_cycles: int = field(
        default=3, metadata={"range": (1, 1000), "help": "consecutive cycles without a fresh TPDO -> stop"}
    )
    max_sample_jump_rad: float = _r(
        0.0,
        10.0,
        "plausibility: max |q_k - q_j - (t_k - t_j)(qd_k + qd_j)/2| between consecutive fresh "
        "samples j < k one period apart [rad]",
        0.02,
    )
    max_speed_rad_s: float = _r(0.0, 1000.0, "plausibility: max |qd| of any joint [rad/s]", 40.0)
    max_accel_rad_s2: float = _r(
        0.0, 1e6, "plausibility: joint acceleration bound for samples further apart [rad/s^2]", 2000.0
    )
    overrun_limit_cycles: int = field(
        default=20, metadata={"range": (1, 100000), "help": "consecutive missed deadlines -> stop"}
    )
    law_budget_s: float = _r(
        0.0, 10.0, "compute budget of one step of the control law [s]; 0: half the control period", 0.0
    )
    law_overrun_cycles: int = field(
        default=10,
        metadata={"range": (1, 100000), "help": "consecutive law steps over law_budget_s -> stop (overruns)"},
    )
    law_fault_category: int = field(
        default=1,
        metadata={
            "range": (0, 1),
            "help": "stop category when the law raises or returns a torque of the wrong shape: 1 "
            "(the supervisor's hold law brakes, then ramps the torque down) or 0 (torque off now)",
        },
    )
    hold_s: float = _r(0.0, 10.0, "controlled stop: time holding the pose before the ramp [s]", 0.3)
    ramp_s: float = _r(0.0, 10.0, "controlled stop and end of run: torque ramp to zero [s]", 0.5)
    blend_s: float = _r(0.0, 10.0, "blend from the last torque into the hold law, no step [s]", 0.1)
    hold_kp_nm_rad: float = _r(0.0, 1e4, "stop hold law: stiffness [N m/rad]", 120.0)
    hold_kd_nm_s_rad: float = _r(0.0, 1e3, "stop hold law: damping [N m s/rad]", 3.0)

    def __post_init__(self) -> None:
        if self.joint_min_rad >= self.joint_max_rad:
            raise ValueError(
                f"safety.joint_min_rad ({self.joint_min_rad}) must be < joint_max_rad ({self.joint_max_rad})"
            )
        if self.workspace_z_min_m >= self.workspace_z_max_m:
            raise ValueError("safety.workspace_z_min_m must be < workspace_z_max_m")


class SafetySupervisor:
    """Checks one cycle and chooses the reaction; saturates the torque in place; keeps counters.
    No allocation per cycle.

    The loop asks it every cycle (`check_feedback`, `check_cycle`, `check_command`) and, when
    a check returns a stop reason in `stop_mask`, lets it choose the reaction: `start_stop`
    (category 1 or 0) or, during a controlled stop, `escalate` (to torque off). The torque of
    a controlled stop and of the end of a run is its own law, `stop_law`, which needs the
    robot's parameters (`params`, `DeltaParams.as_array()`); without them there is none."""

    def __init__(
        self,
        limits: SafetyLimits,
        n: int = 3,
        *,
        period_s: float = 1e-3,
        params: np.ndarray | None = None,
    ) -> None:
        self.limits = limits
        self._n = n
        # The feedback kernel's state, limits and outputs, allocated once. Loss detection of a
        # drive starts with its first sample: before it, the enable timeout of the loop is what
        # catches a drive that never answers.
        # _fb_f[i] = q_prev, qd_prev, time since the last fresh sample [s];
        # _fb_i[i] = consecutive stale samples, armed, a fresh sample seen;
        # _fb_out[i] = 1 implausible (expected q in col 1) / 2 loss; _fb_out[n] = stale count,
        # 1 if the workspace check failed on a valid pose.
        self._fb_f = np.zeros((n, 3))
        self._fb_i = np.zeros((n, 3), dtype=np.int64)
        self._fb_out = np.zeros((n + 1, 2))
        self._fb_lim = np.array(
            [
                limits.max_sample_jump_rad,
                limits.max_accel_rad_s2,
                limits.max_speed_rad_s,
                limits.feedback_loss_cycles,
                limits.joint_min_rad,
                limits.joint_max_rad,
                limits.workspace_radius_m,
                limits.workspace_z_min_m,
                limits.workspace_z_max_m,
            ]
        )
        warmup()  # the first cycle must not compile it
        self.period_s = period_s
        self.stop_law = StopLaw(limits, params, period_s) if params is not None else None
        self.saturated_cycles = 0
        self.stale_samples = 0
        self.consecutive_overruns = 0
        self.law_overruns = 0  # law steps over the compute budget, in all
        self.consecutive_law_overruns = 0
        self.latched = Reason.NONE  # first stop reasons, kept for the record and the exit code
        self.latched_cycle = -1
        self.detail = ""
        self.last_note = ""
        self.last_note_cycle = -1
        self.escalation = ""  # why a controlled stop became a torque-off stop
        self.category: int | None = None  # the stop in progress: None, 1 or 0
        # The reasons that change the reaction now: any stop reason before a stop, an
        # immediate one during a controlled stop, none once the torque is off (or the run
        # has completed: nothing is left to stop). A plain int, tested every cycle.
        self.stop_mask = _STOP

    def check_feedback(
        self, k: int, q: np.ndarray, qd: np.ndarray, x: np.ndarray, fresh_mask: int, dt_s: float | None = None
    ) -> int:
        """Feedback checks, before the controller runs. `dt_s`: the measured time since the
        previous cycle (the samples are that far apart; a late cycle is longer than the period).
        The checks are one numba kernel (`_feedback_kernel`); the notes, which format text,
        are made here and only when a check fails."""
        dt = self.period_s if dt_s is None or not dt_s > 0.0 else dt_s
        flags = _feedback_kernel(
            q, qd, x, fresh_mask, dt, self._n, self._fb_f, self._fb_i, self._fb_lim, self._fb_out
        )
        if flags & _STALE:
            self.stale_samples += int(self._fb_out[self._n, 0])
        if flags & ~_STALE:
            self._feedback_notes(k, flags, q, qd, x)
        return flags

    def _feedback_notes(self, k: int, flags: int, q: np.ndarray, qd: np.ndarray, x: np.ndarray) -> None:
        """The notes of the failed checks, in the order they are checked."""
        out = self._fb_out
        for i in range(self._n):
            if out[i, 0] == 1.0:
                self._note(
                    k,
                    f"implausible sample of drive {i}: q {float(q[i]):.5f} rad where {out[i, 1]:.5f} was "
                    f"expected, qd {float(qd[i]):.3f} rad/s",
                )
            elif out[i, 0] == 2.0:
                self._note(k, f"no fresh feedback from drive {i} for {int(self._fb_i[i, 0])} cycles")
        if flags & _NON_FINITE_FEEDBACK:
            self._note(k, "non-finite measurement")
            return
        if flags & _JOINT_RANGE:
            self._note(k, f"joint range: q = {[round(float(v), 4) for v in q]} rad")
        if flags & _WORKSPACE:
            if out[self._n, 1] == 1.0:
                self._note(k, f"workspace: x = {[round(float(v), 4) for v in x]} m")
            else:  # FK failed: the pose is outside the assembly domain
                self._note(k, "workspace: forward kinematics has no solution")

    def check_command(self, k: int, e1: np.ndarray, tau_nm: np.ndarray, tracking: bool) -> int:
        """Command checks after the controller; saturates tau_nm in place."""
        lim = self.limits
        flags = 0
        t = (float(tau_nm[0]), float(tau_nm[1]), float(tau_nm[2]))
        if not (math.isfinite(t[0]) and math.isfinite(t[1]) and math.isfinite(t[2])):
            tau_nm[:] = 0.0
            self._note(k, "non-finite controller output")
            return _NON_FINITE_COMMAND
        if tracking:
            e = max(abs(float(e1[0])), abs(float(e1[1])), abs(float(e1[2])))
            if e > lim.tracking_error_limit_rad:
                flags |= _TRACKING
                self._note(k, f"tracking error {e:.4f} rad > {lim.tracking_error_limit_rad}")
        tl = lim.torque_limit_nm
        if max(abs(t[0]), abs(t[1]), abs(t[2])) > tl:
            for i in range(3):
                tau_nm[i] = max(-tl, min(tl, t[i]))
            self.saturated_cycles += 1
            flags |= _SATURATED
        return flags

    def check_cycle(
        self, k: int, missed: bool, drives_enabled: bool, statusword: np.ndarray, torque_phase: bool
    ) -> int:
        """The cycle's timing and drive states, after the feedback checks: too many
        consecutive missed deadlines (OVERRUNS), and, in a phase that applies torque
        (`torque_phase`), a drive out of Operation enabled without an EMCY (DRIVE_DISABLED:
        its torque is gone, the others would fight gravity alone). One call for both: it is
        on every cycle's path."""
        flags = 0
        if missed:
            self.consecutive_overruns += 1
            if self.consecutive_overruns >= self.limits.overrun_limit_cycles:
                self._note(k, f"{self.consecutive_overruns} consecutive missed deadlines")
                flags = _OVERRUNS
        else:
            self.consecutive_overruns = 0
        if torque_phase and not drives_enabled:
            self._note(k, f"a drive left Operation enabled (statusword {statusword.tolist()})")
            flags |= _DRIVE_DISABLED
        return flags

    def check_law_time(self, k: int, step_s: float, budget_s: float) -> int:
        """A law step that took longer than its budget is an overrun; `law_overrun_cycles` of
        them in a row stop the run (OVERRUNS)."""
        if step_s <= budget_s:
            self.consecutive_law_overruns = 0
            return 0
        self.law_overruns += 1
        self.consecutive_law_overruns += 1
        if self.consecutive_law_overruns >= self.limits.law_overrun_cycles:
            self._note(
                k,
                f"the control law's step took {step_s * 1e6:.0f} us > its {budget_s * 1e6:.0f} us budget "
                f"{self.consecutive_law_overruns} cycles in a row (safety.law_budget_s, law_overrun_cycles)",
            )
            return _OVERRUNS
        return 0

    def law_fault(self, k: int, text: str) -> int:
        """The law raised or broke its contract in cycle k: the reason, and the note (which
        becomes the stop's detail)."""
        self._note(k, text)
        return _LAW_FAULT

    def drives_not_enabled(self, k: int) -> int:
        """The drives did not reach Operation enabled in the time allowed: the reason (for
        `start_stop`, which makes it a torque-off stop) and its note."""
        self._note(k, f"drives not in Operation enabled after {k} cycles")
        return _DRIVE_DISABLED

    def latch(self, k: int, flags: int, detail: str = "") -> None:
        """Remember the first stop reasons (later ones are added, the first cycle kept)."""
        stop = flags & STOP_REASONS
        if not stop:
            return
        if self.latched_cycle < 0:
            self.latched_cycle = k
            # The stop's own words: the operator's, else the note of this very cycle (an older
            # note belongs to another check, e.g. a drive's state change at start-up).
            self.detail = detail or (self.last_note if self.last_note_cycle == k else "")
        self.latched |= Reason(stop)

    def start_stop(self, k: int, flags: int, detail: str = "", can_hold: bool = True) -> int:
        """A stop begins in cycle k: latch its reasons and choose its category. 1 (hold the
        pose, then ramp the torque down: `stop_law`) when every reason allows it and there is
        a pose to hold (`can_hold`: not before the drives are enabled); 0 (torque off now)
        otherwise. `detail`: the operator's words, if an operator stop is among the reasons."""
        category = stop_category(flags)
        if category is None:
            raise ValueError(f"start_stop without a stop reason (flags {describe(flags)})")
        if flags & (_LAW_FAULT | _NON_FINITE_COMMAND) and self.limits.law_fault_category == 0:
            category = 0
        if not can_hold:
            category = 0
        self.latch(k, flags, detail)
        self.category = category
        self.stop_mask = _IMMEDIATE if category == 1 else 0
        return category

    def escalate(self, k: int, flags: int, detail: str = "") -> int:
        """A controlled stop meets an immediate reason (it loses its feedback or a drive):
        torque off (category 0, returned). Latch the reasons and keep why, for the end reason."""
        self.latch(k, flags, detail)
        self.category = 0
        self.stop_mask = 0
        # Only a note of this cycle says why: an older one belongs to an earlier check.
        note = self.last_note if self.last_note_cycle == k else ""
        self.escalation = note or f"cycle {k}: {describe(flags & _IMMEDIATE)}"
        return 0

    def run_completed(self) -> None:
        """The run has ended without a stop and its torque is zero: no reason stops it any
        more (a drive that goes quiet while being disabled harms nothing)."""
        self.stop_mask = 0

    def describe_stop(self) -> str:
        """What stopped the run, for its end reason; "" if no stop reason was latched."""
        flags = int(self.latched)
        if not flags:
            return ""
        text = f"safety stop (category {self.category}): {describe(flags)}"
        if self.detail:
            text += f" [{self.detail}]"
        if self.escalation:
            text += f", then torque off: [{self.escalation}]"
        return text

    def on_io_event(self, k: int, reason: int, text: str) -> None:
        """An event of the drives' side (EMCY, heartbeat loss, bus error...) in cycle k: noted
        (so that an escalation it causes names it) and its reasons latched."""
        self._note(k, text)
        self.latch(k, reason, self.last_note)

    def _note(self, k: int, text: str) -> None:
        self.last_note = f"cycle {k}: {text}"
        self.last_note_cycle = k


class StopLaw:
    """The supervisor's torque law for a controlled stop and for the end of a run.

    Hold a pose (`hold_torque`: PD on `q_hold` plus the model's gravity, independent of the
    controller under test, which may be the cause of the stop), entered by a blend from the
    torque last sent over `blend_s` so that the switch is no torque step, rest there, then ramp
    the torque to zero over `ramp_s` so that the plate sinks slowly instead of falling.
    Buffers are allocated here; `step` allocates nothing."""

    def __init__(self, limits: SafetyLimits, params: np.ndarray, period_s: float) -> None:
        self.limits = limits
        self._p = params
        self.hold_cycles = round(limits.hold_s / period_s)
        self.blend_cycles = max(1, round(limits.blend_s / period_s))
        self.ramp_cycles = max(1, round(limits.ramp_s / period_s))
        self.q_hold = np.zeros(3)
        self._offset = np.zeros(3)  # torque last sent - the hold law, at the blend's start
        self._scratch = np.zeros(3)
        self._zero = np.zeros(3)
        self._M = np.zeros((3, 3))
        self._cqd = np.zeros(3)
        self._gravity = np.zeros(3)
        self._tl = limits.torque_limit_nm
        self._pending = False
        self._k0 = 0
        self._rest = self.blend_cycles

    def start(self, q_hold: np.ndarray, stop: bool) -> None:
        """Hold `q_hold` from the next `step` on. `stop`: a controlled stop, which rests for
        `hold_s` (at least the blend) before the ramp; else the end of a run (`q_hold` its last
        reference, where the robot already is), which ramps as soon as the blend is done."""
        self.q_hold[:] = q_hold
        self._pending = True
        self._rest = max(self.hold_cycles, self.blend_cycles) if stop else self.blend_cycles

    def start_hold(self, q_hold: np.ndarray) -> None:
        """Hold `q_hold` from the next `step` on, blended in as `start` does, with no ramp: a
        service between jobs (`hil.control.service`)."""
        self.q_hold[:] = q_hold
        self._pending = True
        self._rest = 1 << 62

    def step(self, k: int, q: np.ndarray, qd: np.ndarray, tau_cmd: np.ndarray, tau: np.ndarray) -> float:
        """The torque of cycle k. On entry `tau` holds the torque last sent (the blend starts
        from it in the first cycle); on return the law's torque is in `tau_cmd`, and in `tau`
        too, or zero if it is not finite. Returns the ramp's scale: 0 when the torque is zero."""
        lim = self.limits
        g = self._gravity
        model.dynamics_terms_kernel(self._p, q, self._zero, self._M, self._cqd, g)
        if self._pending:
            self._pending = False
            self._k0 = k
            hold_torque(lim, self.q_hold, q, qd, g, 1.0, self._scratch)
            np.subtract(tau, self._scratch, out=self._offset)
        j = k - self._k0
        rest = self._rest
        if j < rest:
            scale = 1.0
        else:
            scale = 1.0 - (j - rest) / self.ramp_cycles
            scale = scale if scale > 0.0 else 0.0
        w = 1.0 - j / self.blend_cycles
        w = w if w > 0.0 else 0.0
        hold_torque(lim, self.q_hold, q, qd, g, scale, tau)
        np.multiply(self._offset, w, out=self._scratch)
        tau += self._scratch
        # Saturate (the ufuncs themselves: np.clip's Python wrappers cost more than the work).
        np.maximum(tau, -self._tl, out=tau)
        np.minimum(tau, self._tl, out=tau)
        tau_cmd[:] = tau
        t0, t1, t2 = tau
        if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)):
            tau[:] = 0.0
        return scale


def hold_torque(
    limits: SafetyLimits,
    q_hold: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    gravity_nm: np.ndarray,
    scale: float,
    out: np.ndarray,
) -> np.ndarray:
    """The stop hold law: tau = scale * (G(q) + kp (q_hold - q) - kd qd), saturated."""
    for i in range(out.shape[0]):
        v = gravity_nm[i] + limits.hold_kp_nm_rad * (q_hold[i] - q[i]) - limits.hold_kd_nm_s_rad * qd[i]
        v *= scale
        out[i] = max(-limits.torque_limit_nm, min(limits.torque_limit_nm, v))
    return out


@numba.njit(cache=True, nogil=True)
def _feedback_kernel(q, qd, x, fresh_mask, dt, n, st_f, st_i, lim, out):  # pragma: no cover - numba
    """SafetySupervisor.check_feedback's checks; returns the flags (see the state layout there).
    Comparisons with NaN are false, as in Python: a non-finite sample fails only the
    finiteness check."""
    flags = 0
    stale_count = 0
    finite = True
    q_min = math.inf
    q_max = -math.inf
    for i in range(n):
        out[i, 0] = 0.0
        st_f[i, 2] += dt
        qi = q[i]
        qdi = qd[i]
        if not (math.isfinite(qi) and math.isfinite(qdi)):
            finite = False
        q_min = min(q_min, qi)
        q_max = max(q_max, qi)
        if fresh_mask & (1 << i):
            st_i[i, 0] = 0
            st_i[i, 1] = 1
            if st_i[i, 2]:
                # Position must follow the velocities: trapezoid over the time since this
                # drive's last fresh sample (one period, more after a late cycle or a lost
                # sample), with the tolerance growing with that time.
                span = st_f[i, 2]
                pred = st_f[i, 0] + 0.5 * span * (st_f[i, 1] + qdi)
                # The trapezoid is exact at constant acceleration; over a longer span a
                # change of acceleration adds at most ~ a_max span^2 / 2.
                tol = lim[0] + 0.5 * lim[1] * span * span
                if abs(qi - pred) > tol or abs(qdi) > lim[2]:
                    flags |= _IMPLAUSIBLE
                    out[i, 0] = 1.0
                    out[i, 1] = pred
            st_f[i, 0] = qi
            st_f[i, 1] = qdi
            st_i[i, 2] = 1
            st_f[i, 2] = 0.0
        elif st_i[i, 1]:
            st_i[i, 0] += 1
            stale_count += 1
            flags |= _STALE
            if st_i[i, 0] >= lim[3]:
                flags |= _LOSS
                out[i, 0] = 2.0
    out[n, 0] = stale_count
    out[n, 1] = 0.0
    if not finite:
        return flags | _NON_FINITE_FEEDBACK
    if q_min < lim[4] or q_max > lim[5]:
        flags |= _JOINT_RANGE
    x0 = x[0]
    x1 = x[1]
    x2 = x[2]
    if math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2):
        if math.hypot(x0, x1) > lim[6] or not (lim[7] <= x2 <= lim[8]):
            flags |= _WORKSPACE
            out[n, 1] = 1.0
    else:
        flags |= _WORKSPACE  # FK failed: the pose is outside the assembly domain
    return flags


def warmup() -> None:
    """Compile (or load from the numba cache) the feedback kernel, off the control path."""
    z = np.zeros(3)
    _feedback_kernel(
        z, z, z, 0, 1e-3, 3, np.zeros((3, 3)), np.zeros((3, 3), dtype=np.int64), np.zeros(9), np.zeros((4, 2))
    )
