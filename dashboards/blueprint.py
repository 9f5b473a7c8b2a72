"""Entity paths of the dashboard and the Rerun blueprint that lays them out.

Timelines: `t` (controller time of the run, a duration) and `cycle` (the master's cycle
index). Every entity below is logged by `dashboards.rerun_dashboard.RerunLogger`.
"""

from __future__ import annotations

from typing import Any

# time series (rr.Scalars, one series per column, columnar per batch)
JOINT_ERRORS = "errors/joint_deg"  # e1 = q_d - q [deg], eq. 42
CART_ERRORS = "errors/cartesian_mm"  # e_x = x_d - x [mm]
TAU_CMD = "torque/cmd_nm"
TAU_APPLIED = "torque/applied_nm"
TAU_LIMIT = "torque/limit_nm"  # +limit, -limit (23 N m)
GAIN_KS = "gains/ks_plus_1"  # K_s(.) + 1, eq. 19a
GAIN_ALPHA = "gains/ks0_plus_1_alpha2"  # (k_s0 + 1) alpha_2(.), eq. 19b
TIMING = "timing/ms"  # period, lateness, compute [ms]
LOST_ROWS = "telemetry/lost_rows"  # cumulative rows lost in transit (live only)

# gains against their arguments (Figs 9-b and 10-b of the paper): rr.Points2D, 3 per cycle
KS_VS_E2_VIEW = "gains_vs_args/ks_vs_e2"
KS_VS_E2 = "gains_vs_args/ks_vs_e2/points"  # (e2_i, K_s+1 of joint i)
ALPHA_VS_INT_VIEW = "gains_vs_args/alpha_vs_int_e2"
ALPHA_VS_INT = "gains_vs_args/alpha_vs_int_e2/points"  # (int e2_i, (k_s0+1) alpha_2 of joint i)

# the robot in 3D (z up, base plane z = 0, plate below)
ROBOT = "robot"
ROBOT_BASE = "robot/base"  # static triangle through the three motor axes
ROBOT_ARMS = "robot/arms"  # B_i -> E_i, one strip per arm
ROBOT_FOREARMS = "robot/forearms"  # E_i -> P_i
ROBOT_PLATE = "robot/plate"  # P_0 P_1 P_2 P_0
PATH_DESIRED = "robot/path/desired"  # x_d per cycle
PATH_ACTUAL = "robot/path/actual"  # x per cycle

EVENTS = "events"  # rr.TextLog

TIME_SERIES = (JOINT_ERRORS, CART_ERRORS, TAU_CMD, TAU_APPLIED, TAU_LIMIT, GAIN_KS, GAIN_ALPHA, TIMING)
SCATTERS = (KS_VS_E2, ALPHA_VS_INT)
ROBOT_POSE = (ROBOT_ARMS, ROBOT_FOREARMS, ROBOT_PLATE)
PATHS = (PATH_DESIRED, PATH_ACTUAL)
# every entity the blueprint shows that carries per-cycle (or per-pose) data
DATA_ENTITIES = (*TIME_SERIES, *SCATTERS, *ROBOT_POSE, *PATHS)
ALL_ENTITIES = (*DATA_ENTITIES, ROBOT_BASE, EVENTS, LOST_ROWS)

JOINT_NAMES = ("joint 1", "joint 2", "joint 3")
AXIS_NAMES = ("x", "y", "z")
JOINT_COLORS = ((230, 80, 60), (60, 170, 80), (60, 110, 230))
TIMING_NAMES = ("period", "lateness", "compute")

PATH_HISTORY_S = 10.0  # the 3D paths show the last seconds before the time cursor


def build_blueprint(path_history_s: float = PATH_HISTORY_S) -> Any:
    """The dashboard layout: errors and torques | gains | robot, events and timing."""
    import rerun.blueprint as rrb

    trail = rrb.VisibleTimeRanges(
        [
            rrb.VisibleTimeRange(
                "t",
                start=rrb.TimeRangeBoundary.cursor_relative(seconds=-path_history_s),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            ),
            rrb.VisibleTimeRange(
                "cycle",
                start=rrb.TimeRangeBoundary.cursor_relative(seq=-int(path_history_s * 1000)),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            ),
        ]
    )
    # the scatter plots accumulate everything up to the cursor, as in Figs 9-b and 10-b
    history = [
        rrb.VisibleTimeRange(
            tl, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
        )
        for tl in ("t", "cycle")
    ]
    left = rrb.Vertical(
        rrb.TimeSeriesView(origin=JOINT_ERRORS, name="Joint errors e1 (deg)"),
        rrb.TimeSeriesView(origin=CART_ERRORS, name="Cartesian errors (mm)"),
        rrb.TimeSeriesView(
            origin="torque", contents=[f"/{TAU_APPLIED}", f"/{TAU_LIMIT}"], name="Torques applied (N m)"
        ),
        rrb.TimeSeriesView(
            origin="torque", contents=[f"/{TAU_CMD}", f"/{TAU_LIMIT}"], name="Torques commanded (N m)"
        ),
    )
    middle = rrb.Vertical(
        rrb.TimeSeriesView(origin=GAIN_KS, name="(Ks+1) vs time (Fig 9-a)"),
        rrb.Spatial2DView(origin=KS_VS_E2_VIEW, name="(Ks+1) vs e2 (Fig 9-b)", time_ranges=history),
        rrb.TimeSeriesView(origin=GAIN_ALPHA, name="(ks0+1) alpha2 vs time (Fig 10-a)"),
        rrb.Spatial2DView(
            origin=ALPHA_VS_INT_VIEW, name="(ks0+1) alpha2 vs int e2 (Fig 10-b)", time_ranges=history
        ),
    )
    right = rrb.Vertical(
        rrb.Spatial3DView(
            origin=ROBOT,
            name="Delta robot (measured pose, desired and actual paths)",
            overrides={f"/{PATH_DESIRED}": trail, f"/{PATH_ACTUAL}": trail},
        ),
        rrb.TimeSeriesView(origin=TIMING, name="Loop timing (ms): period, lateness, compute"),
        rrb.TextLogView(origin=EVENTS, name="Events"),
        rrb.TimeSeriesView(origin=LOST_ROWS, name="Telemetry rows lost in transit"),
        row_shares=[3, 2, 2, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(left, middle, right, column_shares=[3, 3, 3]), collapse_panels=False)
