"""Entity paths of the dashboard and the Rerun blueprint that lays them out.

Timelines: `t` (controller time of the run, a duration) and `cycle` (the master's cycle
index). Every entity below is logged by `dashboards.rerun_dashboard.RerunLogger`.

The panels of the control law's diagnostics are not fixed here: they are derived from the
law's declaration (the `diagnostics` list of the telemetry schema, or of the run record's
metadata: `{name, unit, help, role, against}` each, see `hil.data.record`), one panel per
diagnostic, by `diagnostic_panels`:
- a time series per joint, `diagnostics/<name>` (role "signal") or `gains/<name>` (role
  "gain", in the gains group), its unit in the panel's name;
- a diagnostic that declares `against` (a gain K(.) against its argument) also gets panel (b),
  a scatter of (argument, value) per joint, `versus/<name>_vs_<against>/points`, accumulated
  up to the time cursor (the paper's Figs 9-b and 10-b come from this, for any law).
Nothing here knows a law or a diagnostic by name.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

# time series (rr.Scalars, one series per column, columnar per batch)
JOINT_ERRORS = "errors/joint_deg"  # e1 = q_d - q [deg], eq. 42
CART_ERRORS = "errors/cartesian_mm"  # e_x = x_d - x [mm]
TAU_CMD = "torque/cmd_nm"
TAU_APPLIED = "torque/applied_nm"
TAU_LIMIT = "torque/limit_nm"  # +limit, -limit (23 N m)
TIMING = "timing/ms"  # period, lateness, compute [ms]
LOST_ROWS = "telemetry/lost_rows"  # cumulative rows lost in transit (live only)

# the law's diagnostics (one entity each, derived from the declaration: `diagnostic_panels`)
DIAGNOSTICS = "diagnostics"  # role "signal": diagnostics/<name>
GAINS = "gains"  # role "gain": gains/<name>
VERSUS = "versus"  # a diagnostic against its argument: versus/<name>_vs_<against>/points

# the robot in 3D (z up, base plane z = 0, plate below)
ROBOT = "robot"
ROBOT_BASE = "robot/base"  # static triangle through the three motor axes
ROBOT_ARMS = "robot/arms"  # B_i -> E_i, one strip per arm
ROBOT_FOREARMS = "robot/forearms"  # E_i -> P_i
ROBOT_PLATE = "robot/plate"  # P_0 P_1 P_2 P_0
PATH_DESIRED = "robot/path/desired"  # x_d per cycle
PATH_ACTUAL = "robot/path/actual"  # x per cycle

EVENTS = "events"  # rr.TextLog

# the law's declared gains, the values in force per cycle (the record's `gains` field, schema
# 4): one scalar series each, gains_in_force/<name>, in a panel of its own (their scales
# differ by orders of magnitude within one law); the commands that asked for a value of it
# are points on the same panel, gains_in_force/<name>/<outcome> (`COMMAND_OUTCOMES`)
GAINS_IN_FORCE = "gains_in_force"

# a service (`hil serve`): its state and job, the commands it was given, its jobs
SERVICE = "service"
SERVICE_STATE = "service/state"  # the state's code (SERVICE_STATES) as a step line
SERVICE_JOB = "service/job"  # the record's `job` per cycle (0: the hold law between jobs)
COMMAND_MARKS = "commands/marks"  # commands/marks/<outcome>: a point per command on the time axis
COMMANDS_LOG = "commands/log"  # rr.TextLog: op, id, from, outcome, reason, args
JOBS_LOG = "jobs/log"  # rr.TextLog: each job's start and end
JOBS_TABLE = "jobs/table"  # rr.TextDocument (markdown): the latest jobs as a table

SERVICE_STATES = ("starting", "holding", "running", "stopping", "stopped", "shutting_down")
# outcome of a command -> (the y of its marker on COMMAND_MARKS, color)
COMMAND_OUTCOMES = {
    "accepted": (1.0, (60, 170, 80)),
    "rate_limited": (0.0, (230, 150, 40)),
    "refused": (-1.0, (220, 50, 50)),
}
SERVICE_ENTITIES = (
    SERVICE_STATE,
    SERVICE_JOB,
    *(f"{COMMAND_MARKS}/{o}" for o in COMMAND_OUTCOMES),
    COMMANDS_LOG,
    JOBS_LOG,
    JOBS_TABLE,
)

TIME_SERIES = (JOINT_ERRORS, CART_ERRORS, TAU_CMD, TAU_APPLIED, TAU_LIMIT, TIMING)
ROBOT_POSE = (ROBOT_ARMS, ROBOT_FOREARMS, ROBOT_PLATE)
PATHS = (PATH_DESIRED, PATH_ACTUAL)
# every entity of every run that the blueprint shows and that carries per-cycle (or per-pose)
# data; the law's diagnostics add theirs (`DiagPanel.entities`)
DATA_ENTITIES = (*TIME_SERIES, *ROBOT_POSE, *PATHS)
ALL_ENTITIES = (*DATA_ENTITIES, ROBOT_BASE, EVENTS, LOST_ROWS, *SERVICE_ENTITIES)

JOINT_NAMES = ("joint 1", "joint 2", "joint 3")
AXIS_NAMES = ("x", "y", "z")
JOINT_COLORS = ((230, 80, 60), (60, 170, 80), (60, 110, 230))
TIMING_NAMES = ("period", "lateness", "compute")

PATH_HISTORY_S = 10.0  # the 3D paths show the last seconds before the time cursor


@dataclass(frozen=True)
class DiagPanel:
    """The panel(s) of one declared diagnostic: row `index` of the record's `diag` field."""

    index: int
    name: str
    unit: str
    help: str
    role: str  # "signal" or "gain"
    path: str  # its time series entity
    title: str  # the time series panel's name (with the unit)
    against: str = ""  # the diagnostic it is drawn against in panel (b), "" for none
    against_index: int = -1
    against_unit: str = ""
    scatter_path: str = ""  # (argument, value) per joint, "" for none
    scatter_view: str = ""  # the scatter's view origin (parent of scatter_path)
    scatter_title: str = ""

    @property
    def entities(self) -> tuple[str, ...]:
        return (self.path, self.scatter_path) if self.scatter_path else (self.path,)

    def series_names(self) -> list[str]:
        return [f"{self.name} {j}" + (f" ({self.unit})" if self.unit else "") for j in JOINT_NAMES]


@dataclass(frozen=True)
class GainPanel:
    """The panel of one declared gain: entry `index` of the record's `gains` field."""

    index: int
    name: str
    unit: str
    help: str
    path: str  # its time series entity, gains_in_force/<name>
    title: str  # the panel's name (with the unit)

    def marker_path(self, outcome: str) -> str:
        """Where the commands that asked for a value of this gain are drawn."""
        return f"{self.path}/{outcome}"

    @property
    def entities(self) -> tuple[str, ...]:
        return (self.path, *(self.marker_path(o) for o in COMMAND_OUTCOMES))

    def series_name(self) -> str:
        return self.name + (f" ({self.unit})" if self.unit else "")


def gain_panels(gains: Iterable[Any]) -> list[GainPanel]:
    """One `GainPanel` per declared gain, in declaration order ({name, unit, help} dicts)."""
    out = []
    for i, g in enumerate(gains):
        name, unit = str(g["name"]), str(g.get("unit", "") or "")
        out.append(
            GainPanel(
                index=i, name=name, unit=unit, help=str(g.get("help", "") or ""),
                path=f"{GAINS_IN_FORCE}/{name}", title=f"{name}{_unit(unit)} in force",
            )
        )  # fmt: skip
    return out


def _unit(unit: str) -> str:
    return f" [{unit}]" if unit else ""


def diagnostic_panels(diagnostics: Iterable[Any]) -> list[DiagPanel]:
    """One `DiagPanel` per declared diagnostic, in declaration order (dicts {name, unit, help,
    role, against} or objects with those attributes, e.g. `hil.control.laws.Signal`)."""
    decl = [d if isinstance(d, dict) else d.as_dict() for d in diagnostics]
    names = [str(d["name"]) for d in decl]
    out = []
    for i, d in enumerate(decl):
        name, unit = str(d["name"]), str(d.get("unit", "") or "")
        role = "gain" if d.get("role") == "gain" else "signal"
        against = str(d.get("against", "") or "")
        path = f"{GAINS if role == 'gain' else DIAGNOSTICS}/{name}"
        title = f"{name}{_unit(unit)} vs time"
        kw: dict[str, Any] = {}
        if against and against in names:
            j = names.index(against)
            a_unit = str(decl[j].get("unit", "") or "")
            view = f"{VERSUS}/{name}_vs_{against}"
            title = f"(a) {title}"
            kw = dict(
                against=against,
                against_index=j,
                against_unit=a_unit,
                scatter_path=f"{view}/points",
                scatter_view=view,
                scatter_title=f"(b) {name}{_unit(unit)} vs {against}{_unit(a_unit)}",
            )
        out.append(
            DiagPanel(
                index=i, name=name, unit=unit, help=str(d.get("help", "") or ""), role=role,
                path=path, title=title, **kw,
            )
        )  # fmt: skip
    return out


def _whole_run() -> Any:
    """The time axis of a time series view: the whole recording, on whichever timeline. Left
    to itself the viewer (rerun 0.41, its TimeAxis view_range fallback) shows only the cursor
    +- 1000 on a sequence timeline spanning more than 2000 (cycle) and +- 30 s on a time
    timeline spanning more than a minute: a finished run opened on its last second (the
    hold). Independent: not the shared global range, which the viewer may also narrow."""
    import rerun.blueprint as rrb
    from rerun.encodings import TimeRange

    everything = TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.TimeAxis(link="Independent", view_range=everything)


def _history() -> list:
    """Everything up to the time cursor (the scatter panels accumulate, as in Figs 9-b, 10-b)."""
    import rerun.blueprint as rrb

    return [
        rrb.VisibleTimeRange(
            tl, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
        )
        for tl in ("t", "cycle")
    ]


def _diagnostic_views(panels: Sequence[DiagPanel]) -> list:
    """The middle column: the signals, then the gains group (each gain (a), and (b) if any)."""
    import rerun.blueprint as rrb

    def views(p: DiagPanel) -> list:
        v = [rrb.TimeSeriesView(origin=p.path, name=p.title, axis_x=_whole_run())]
        if p.scatter_path:
            v.append(rrb.Spatial2DView(origin=p.scatter_view, name=p.scatter_title, time_ranges=_history()))
        return v

    groups = []
    for role, label in (("signal", "Diagnostics"), ("gain", "Gains")):
        members = [v for p in panels if p.role == role for v in views(p)]
        if members:
            groups.append(rrb.Vertical(*members, name=label))
    return groups


def _gains_in_force_views(gains: Sequence[GainPanel]) -> list:
    """One small time series per declared gain: a live change is a step of its line."""
    import rerun.blueprint as rrb

    if not gains:
        return []
    views = [rrb.TimeSeriesView(origin=g.path, name=g.title, axis_x=_whole_run()) for g in gains]
    return [rrb.Grid(*views, name="Gains in force", grid_columns=2 if len(views) > 3 else 1)]


def _service_views() -> Any:
    """The service's column: state and job, the commands on the time axis, their log, the jobs."""
    import rerun.blueprint as rrb

    return rrb.Vertical(
        rrb.TimeSeriesView(origin=SERVICE, name=service_state_title(), axis_x=_whole_run()),
        rrb.TimeSeriesView(
            origin=COMMAND_MARKS,
            name="Commands (accepted 1, rate-limited 0, refused -1)",
            axis_x=_whole_run(),
        ),
        rrb.TextLogView(origin=COMMANDS_LOG, name="Commands"),
        rrb.TextLogView(origin=JOBS_LOG, name="Jobs"),
        rrb.TextDocumentView(origin=JOBS_TABLE, name="Job history"),
        row_shares=[2, 1, 2, 2, 2],
        name="Service",
    )


def service_state_title() -> str:
    codes = ", ".join(f"{i} {s}" for i, s in enumerate(SERVICE_STATES))
    return f"Service state ({codes}) and job"


def build_blueprint(
    diagnostics: Iterable[Any] = (),
    path_history_s: float = PATH_HISTORY_S,
    gains: Iterable[Any] = (),
    service: bool = False,
) -> Any:
    """The dashboard layout: errors and torques | the law's diagnostics and gains (from its
    declaration: `diagnostics`, and `gains` for the values in force of a record that has
    them) | robot, events and timing | with `service`, the service's state, commands and jobs.
    Every time series view shows the whole run."""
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

    def series(**kw: Any) -> Any:
        return rrb.TimeSeriesView(axis_x=_whole_run(), **kw)

    left = rrb.Vertical(
        series(origin=JOINT_ERRORS, name="Joint errors e1 (deg)"),
        series(origin=CART_ERRORS, name="Cartesian errors (mm)"),
        series(origin="torque", contents=[f"/{TAU_APPLIED}", f"/{TAU_LIMIT}"], name="Torques applied (N m)"),
        series(origin="torque", contents=[f"/{TAU_CMD}", f"/{TAU_LIMIT}"], name="Torques commanded (N m)"),
    )
    right = rrb.Vertical(
        rrb.Spatial3DView(
            origin=ROBOT,
            name="Delta robot (measured pose, desired and actual paths)",
            overrides={f"/{PATH_DESIRED}": trail, f"/{PATH_ACTUAL}": trail},
        ),
        series(origin=TIMING, name="Loop timing (ms): period, lateness, compute"),
        rrb.TextLogView(origin=EVENTS, name="Events"),
        series(origin=LOST_ROWS, name="Telemetry rows lost in transit"),
        row_shares=[3, 2, 2, 1],
    )
    middle = _diagnostic_views(diagnostic_panels(diagnostics)) + _gains_in_force_views(gain_panels(gains))
    columns = [left, rrb.Vertical(*middle), right] if middle else [left, right]
    if service:
        columns.append(_service_views())
    return rrb.Blueprint(
        rrb.Horizontal(*columns, column_shares=[3] * len(columns)),
        rrb.TimePanel(timeline="t"),
        collapse_panels=False,
    )
