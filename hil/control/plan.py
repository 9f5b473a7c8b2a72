"""The reference of a whole run, computed before the loop: approach, settle, track, hold.

The control loop and the direct simulation both index one `Plan` row per cycle, so the
same run means the same reference in both. Metrics are taken over the `track` rows only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_TRACK
from hil.robot import model, trajectory


@dataclass(frozen=True)
class Plan:
    q_d: np.ndarray  # (N, 3) [rad]
    qd_d: np.ndarray
    qdd_d: np.ndarray
    x_d: np.ndarray  # (N, 3) [m]
    run_state: np.ndarray  # (N,) int8: approach (incl. settle), track, hold
    track_start: int
    track_stop: int  # exclusive

    @property
    def n(self) -> int:
        return int(self.q_d.shape[0])

    @property
    def track(self) -> slice:
        return slice(self.track_start, self.track_stop)


def build_plan(
    params: model.DeltaParams,
    reference,  # hil.robot.trajectory.Reference: arrays q_d, qd_d, qdd_d, x_d (N, 3)
    q_start: np.ndarray,
    period_s: float,
    *,
    settle_s: float = 0.5,
    hold_s: float = 0.3,
    approach_speed_rad_s: float = 0.5,
    approach_tolerance_rad: float = 1e-3,
) -> Plan:
    """Approach from q_start to the trajectory's first pose (skipped within the tolerance),
    rest there for settle_s (the controller's integral takes up gravity), track, then hold the
    last pose for hold_s."""
    q_start = np.asarray(q_start, dtype=np.float64)
    q0 = np.asarray(reference.q_d[0], dtype=np.float64)
    q_end = np.asarray(reference.q_d[-1], dtype=np.float64)
    parts_q, parts_qd, parts_qdd, states = [], [], [], []
    dist = float(np.abs(q0 - q_start).max())
    if dist > approach_tolerance_rad:
        move = trajectory.approach(
            params, q_start, q0, period_s, duration_s=0.2, max_speed_radps=approach_speed_rad_s
        )
        parts_q.append(move.q_d[:-1]), parts_qd.append(move.qd_d[:-1]), parts_qdd.append(move.qdd_d[:-1])
        states.append(np.full(len(move.q_d) - 1, RUN_STATE_APPROACH, np.int8))
    n_settle = round(settle_s / period_s)
    if n_settle:
        parts_q.append(np.tile(q0, (n_settle, 1)))
        parts_qd.append(np.zeros((n_settle, 3)))
        parts_qdd.append(np.zeros((n_settle, 3)))
        states.append(np.full(n_settle, RUN_STATE_APPROACH, np.int8))
    track_start = sum(len(s) for s in states)
    parts_q.append(np.asarray(reference.q_d))
    parts_qd.append(np.asarray(reference.qd_d))
    parts_qdd.append(np.asarray(reference.qdd_d))
    states.append(np.full(len(reference.q_d), RUN_STATE_TRACK, np.int8))
    track_stop = track_start + len(reference.q_d)
    n_hold = round(hold_s / period_s)
    if n_hold:
        parts_q.append(np.tile(q_end, (n_hold, 1)))
        parts_qd.append(np.zeros((n_hold, 3)))
        parts_qdd.append(np.zeros((n_hold, 3)))
        states.append(np.full(n_hold, RUN_STATE_HOLD, np.int8))
    q_d = np.ascontiguousarray(np.concatenate(parts_q))
    x_d = np.empty_like(q_d)
    # Cartesian reference: the trajectory's own where it exists (exact), FK elsewhere; the
    # settle and hold rows are constant poses.
    x_d[track_start:track_stop] = reference.x_d
    x_d[track_stop:] = reference.x_d[-1]
    n_move = track_start - n_settle
    x_d[n_move:track_start] = reference.x_d[0]
    p = params.as_array()
    for i in range(n_move):
        if model.fk_kernel(p, q_d[i], x_d[i]) != 0:
            raise model.AssemblyError(f"plan row {i}: no forward kinematics for q_d = {q_d[i]}")
    return Plan(
        q_d=q_d,
        qd_d=np.ascontiguousarray(np.concatenate(parts_qd)),
        qdd_d=np.ascontiguousarray(np.concatenate(parts_qdd)),
        x_d=x_d,
        run_state=np.concatenate(states),
        track_start=track_start,
        track_stop=track_stop,
    )
