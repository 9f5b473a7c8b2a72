"""`hil dashboard`: the rig's Zenoh telemetry (or a saved run) logged to Rerun.

Columnar logging: rows are gathered for `flush_s` (0.1 s by default) and each multi-series
entity gets one `send_columns` per flush, so the cost is per flush, not per sample. The
robot pose is drawn every `pose_every` cycles (50 Hz by default). The dashboard is its own
process, so it may block: its Zenoh subscribers are ring channels drained in a loop.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dashboards import blueprint as bp
from dashboards.robot3d import DeltaDrawing
from dashboards.telemetry_decode import (
    PADDED_SCHEMA_VERSION,
    BatchDecoder,
    LawPanels,
    TelemetryDecodeError,
    keys_for,
    parse_law,
)
from hil.robot.model import DeltaParams

APP_ID = "delta-hil"
SCHEMA_RETRY_S = 0.5
OPEN_RETRY_S = 0.5
# rows of a job whose job_start has not come wait this long before they are drawn with the
# schema's law (events and telemetry are separate keys: their order between them is not kept)
JOB_LABEL_WAIT_S = 1.0
LAWS_LISTED = 64  # the summary's "laws": the latest changes of law


class DashboardError(Exception):
    """A dashboard that cannot start (sinks, Zenoh); the message says what to change."""


# --------------------------------------------------------------------------------------
# Rerun side
JOB_LAWS_KEPT = 64  # declarations of the latest jobs kept (a service runs for days)
JOB_TABLE_ROWS = 50  # the job history table shows the latest jobs
TEXT_MAX = 600  # characters of a log line: a command may carry 3900 bytes of arguments
_EVENT_BASE_KEYS = ("kind", "seq", "k", "t_s", "wall_time")


def _int(v: Any) -> int | None:
    return int(v) if isinstance(v, int) and not isinstance(v, bool) else None


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if np.isfinite(f) else None


def _text(v: Any, limit: int = 64) -> str:
    """A field of an event as one short line of text (events come from the network)."""
    s = v if isinstance(v, str) else json.dumps(v, default=str)
    s = " ".join(s.split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _cell(v: Any) -> str:
    """A markdown table cell."""
    return "" if v is None else _text(v, 48).replace("|", "\\|")


class RerunLogger:
    """Logs record rows, events and link statistics to one Rerun recording stream.

    The law's diagnostics (`diagnostics`: the declaration of the schema or of the run's
    metadata) are drawn one entity each (`dashboards.blueprint.diagnostic_panels`), and only
    where the law ran: the record holds NaN in every diagnostic on the rows where no law ran
    (enable, stopping, ramp-down, disable). Rows with no finite value are not sent (rerun 0.41
    passes a NaN scalar through to the plot as it is: no gap is promised), and the first row
    of each such stretch gets an `rr.Clear` on the entity, which the viewer's time series draw
    as a break in the line (not a line to 0, nor one across the gap). The same holds for every
    time series (e1 and e_x are NaN there too) and for the 3D paths and the scatter panels.

    A record with a `gains` field (schema 4) also has its law's gains in force drawn, one
    series each (`blueprint.gain_panels`), so a live change is a step of the line. A record
    with a `job` field (a service: jobs one after another, each with its law) is drawn with
    the law of each row's job: the declaration a job_start event brought (`log_event`), or
    else the schema's (`set_law`), which a service re-puts at each job (also for job 0: a plain
    run, or the hold law between jobs, NaN in the law's fields). Where the law changes, the previous law's
    lines end (an `rr.Clear`) and the new law's begin; `law_key()` changes, and the caller
    sends the blueprint of the new law (`blueprint()`).
    """

    def __init__(
        self, rec: Any, params: DeltaParams | None = None, pose_every: int = 20, diagnostics: Any = ()
    ) -> None:
        if pose_every < 1:
            raise ValueError(f"pose_every must be >= 1, got {pose_every}")
        self.rec = rec
        self.params = params if params is not None else DeltaParams()
        self.limit_nm = float(self.params.torque_limit_nm)
        self.drawing = DeltaDrawing(self.params)
        self.pose_every = pose_every
        self.rows_logged = 0
        self.events_logged = 0
        self.poses_logged = 0
        self.gaps_logged = 0
        self.commands_logged = 0
        self.jobs_started = 0
        self.jobs_ended = 0
        self.bad_events = 0  # events with a field the dashboard cannot use (logged as a warning)
        self.law_switches = 0
        self.diagnostics: list[dict] = []
        self.panels: list[bp.DiagPanel] = []
        self.gains: list[dict] = []
        self.gain_panels: list[bp.GainPanel] = []
        self.law_name = ""
        self.service = False  # a service's record or events: the blueprint gets its column
        self.fallback: LawPanels | None = None  # the schema's (or record's) law
        self.job_laws: OrderedDict[int, LawPanels] = OrderedDict()
        self.jobs: OrderedDict[int, dict] = OrderedDict()  # the job history table's rows
        self.record_dtype: np.dtype | None = None  # to check a job's law against (live)
        self.record_version = PADDED_SCHEMA_VERSION
        self._ran: dict[str, bool] = {}  # per time series: its last row had a finite value
        self._styled: set[str] = set()  # marker entities whose style is logged
        self._state: int | None = None  # the service state's code last drawn
        self._job_drawn: int | None = None
        self._dt_s = 1e-3  # the cycle period seen in the rows (places events given by cycle)
        self._static_done = False
        self._shown = LawPanels("", [], [])
        self.set_diagnostics(diagnostics, log=False)

    # -- the law in force ------------------------------------------------------------------
    def set_diagnostics(self, diagnostics: Any, log: bool = True) -> bool:
        """Take the law's declaration ({name, unit, help, role, against} each); log the static
        parts of its panels (when `log` and the static entities are already logged). True if
        it changed."""
        decl = [d if isinstance(d, dict) else d.as_dict() for d in (diagnostics or ())]
        return self.set_law(LawPanels(self.law_name, decl, self.gains), log=log)

    def set_law(self, law: LawPanels | None, log: bool = True, switch: bool = True) -> bool:
        """The law of the schema (live) or of the record (replay): drawn for rows without a
        `job` field, and for a job whose own declaration has not come. `switch`: draw the
        next rows with it now (False for a service's record: its rows say their job, and the
        switch is made at the first row of the job). True if the panels changed."""
        self.fallback = law
        if switch:
            return self._use(law, log=log)
        if law is not None and not (self._shown.diagnostics or self._shown.gains):
            self._shown = law  # nothing drawn yet: the blueprint shows the schema's law
        return False

    def set_job_law(self, job: int, law: LawPanels) -> None:
        """The law of job `job` (its job_start event, or its record in a replay)."""
        self.job_laws[job] = law
        self.job_laws.move_to_end(job)
        while len(self.job_laws) > JOB_LAWS_KEPT:
            self.job_laws.popitem(last=False)

    def law_of_job(self, job: int) -> LawPanels | None:
        """Job 0 (a plain run, or the hold law between a service's jobs, whose rows hold NaN
        in the law's fields) and a job whose start is unknown: the schema's (record's) law."""
        if job in self.job_laws:
            return self.job_laws[job]
        return self.fallback

    def first_unlabelled(self, rows: np.ndarray) -> int | None:
        """Index of the first row of a job (not 0) whose declaration has not come, or None.
        The live loop holds such rows back a moment: the job_start event may be on its way."""
        if "job" not in (rows.dtype.names or ()) or len(rows) == 0:
            return None
        job = rows["job"]
        known = np.isin(job, np.fromiter(self.job_laws, dtype=np.int64, count=len(self.job_laws)))
        bad = np.flatnonzero(~known & (job != 0))
        return int(bad[0]) if bad.size else None

    def adopt_fallback(self, job: int) -> None:
        """Draw job `job` with the schema's law: its job_start never came (a late start)."""
        self.set_job_law(job, self.fallback if self.fallback is not None else LawPanels("", [], []))

    @property
    def shown(self) -> LawPanels:
        """The law the blueprint shows: the last one drawn (the hold between jobs, job 0,
        draws none, and its panels stay up meanwhile)."""
        return self._shown

    def law_key(self) -> tuple:
        """What the blueprint is built from: changes when a new law's panels are drawn."""
        law = self._shown
        return (
            tuple((d["name"], d["unit"], d["role"], d["against"]) for d in law.diagnostics),
            tuple((g["name"], g["unit"]) for g in law.gains),
            self.service,
        )

    def blueprint(self, diagnostics: Any = None, gains: Any = None) -> Any:
        """The blueprint of the law shown (or of the given declarations)."""
        return bp.build_blueprint(
            self._shown.diagnostics if diagnostics is None else diagnostics,
            gains=self._shown.gains if gains is None else gains,
            service=self.service,
        )

    def _use(
        self, law: LawPanels | None, t_s: float | None = None, cycle: int | None = None, log: bool = True
    ) -> bool:
        """Draw the next rows with `law`'s panels; the lines of the law before end at
        (t_s, cycle) when given (a switch inside the record)."""
        diagnostics = list(law.diagnostics) if law else []
        gains = list(law.gains) if law else []
        name = law.name if law else ""
        if diagnostics == self.diagnostics and gains == self.gains:
            self.law_name = name or self.law_name
            return False
        if cycle is not None:
            ended = [p.path for p in self.panels] + [g.path for g in self.gain_panels]
            ended = [p for p in ended if self._ran.get(p)]
            if ended:
                import rerun as rr

                idx = self._index(np.array([t_s]), np.array([cycle]))
                for path in ended:
                    self.rec.send_columns(path, indexes=idx, columns=rr.Clear.columns(is_recursive=[False]))
                    self._ran[path] = False
                self.gaps_logged += len(ended)
            self.law_switches += 1
        self.diagnostics, self.gains, self.law_name = diagnostics, gains, name
        if law is not None:
            self._shown = LawPanels(name, diagnostics, gains)
        self.panels = bp.diagnostic_panels(diagnostics)
        self.gain_panels = bp.gain_panels(gains)
        if log and self._static_done:
            self._log_diag_static()
        return True

    # -- static ----------------------------------------------------------------------------
    def log_static(self) -> None:
        import rerun as rr

        rec = self.rec
        colors = [list(c) for c in bp.JOINT_COLORS]
        joint = [f"{n}" for n in bp.JOINT_NAMES]
        for path, names in (
            (bp.JOINT_ERRORS, [f"e1 {n} (deg)" for n in joint]),
            (bp.CART_ERRORS, [f"e_{a} (mm)" for a in bp.AXIS_NAMES]),
            (bp.TAU_CMD, [f"tau_cmd {n} (N m)" for n in joint]),
            (bp.TAU_APPLIED, [f"tau {n} (N m)" for n in joint]),
        ):
            rec.log(path, rr.SeriesLines(names=names, colors=colors), static=True)
        rec.log(
            bp.TAU_LIMIT,
            rr.SeriesLines(
                names=[f"+{self.limit_nm:g} N m limit", f"-{self.limit_nm:g} N m limit"],
                colors=[[120, 120, 120], [120, 120, 120]],
                widths=[1.0, 1.0],
            ),
            static=True,
        )
        rec.log(
            bp.TIMING,
            rr.SeriesLines(
                names=[f"{n} (ms)" for n in bp.TIMING_NAMES],
                colors=[[90, 90, 230], [230, 120, 40], [60, 170, 80]],
            ),
            static=True,
        )
        rec.log(bp.LOST_ROWS, rr.SeriesLines(names=["rows lost"], colors=[[230, 60, 60]]), static=True)
        # the service's (harmless when there is none: nothing is logged on them then)
        step = rr.components.InterpolationMode.StepAfter
        rec.log(
            bp.SERVICE_STATE,
            rr.SeriesLines(names=["state"], colors=[[90, 90, 230]], interpolation_mode=step),
            static=True,
        )
        rec.log(
            bp.SERVICE_JOB,
            rr.SeriesLines(names=["job"], colors=[[230, 120, 40]], interpolation_mode=step),
            static=True,
        )
        for outcome, (_, color) in bp.COMMAND_OUTCOMES.items():
            rec.log(
                f"{bp.COMMAND_MARKS}/{outcome}",
                rr.SeriesPoints(
                    names=[outcome], colors=[list(color)], markers=["Diamond"], marker_sizes=[5.0]
                ),
                static=True,
            )
        self.drawing.log_static(rec)
        self._static_done = True
        self._styled.clear()  # a new segment has its own static entities
        self._log_diag_static()

    def _log_diag_static(self) -> None:
        import rerun as rr

        rec = self.rec
        colors = [list(c) for c in bp.JOINT_COLORS]
        for p in self.panels:
            rec.log(p.path, rr.SeriesLines(names=p.series_names(), colors=colors), static=True)
            if p.scatter_path:
                # the 2D views draw y downwards: mirror so that a larger value is drawn higher
                rec.log(p.scatter_path, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
                rec.log(p.scatter_path, rr.Points2D.from_fields(colors=colors, radii=[-2.0]), static=True)
        step = rr.components.InterpolationMode.StepAfter
        for g in self.gain_panels:
            rec.log(
                g.path,
                rr.SeriesLines(names=[g.series_name()], colors=[[90, 90, 230]], interpolation_mode=step),
                static=True,
            )

    # -- rows ------------------------------------------------------------------------------
    @staticmethod
    def _index(t: np.ndarray, cyc: np.ndarray, sel: Any = slice(None)) -> list:
        import rerun as rr

        return [rr.TimeColumn("t", duration=t[sel]), rr.TimeColumn("cycle", sequence=cyc[sel])]

    def _series(self, path: str, t: np.ndarray, cyc: np.ndarray, values: np.ndarray) -> None:
        """Rows of (n, m) values as m series; rows with no finite value are left out, and an
        rr.Clear marks where each such stretch starts (a break in the line)."""
        import rerun as rr

        values = np.ascontiguousarray(values, dtype=np.float64)
        ok = np.isfinite(values).any(axis=1)
        before = self._ran.get(path, False)
        if ok.all():
            sel: Any = slice(None)
        else:
            prev = np.concatenate([[before], ok[:-1]])
            starts = np.flatnonzero(prev & ~ok)
            if starts.size:
                self.rec.send_columns(
                    path,
                    indexes=self._index(t, cyc, starts),
                    columns=rr.Clear.columns(is_recursive=np.zeros(starts.size, dtype=bool)),
                )
                self.gaps_logged += int(starts.size)
            sel = np.flatnonzero(ok)
        self._ran[path] = bool(ok[-1])
        shown = values[sel]
        k, m = shown.shape
        if k == 0:
            return
        self.rec.send_columns(
            path,
            indexes=self._index(t, cyc, sel),
            columns=rr.Scalars.columns(scalars=shown.reshape(-1)).partition([m] * k),
        )

    def _points(self, kind: Any, path: str, t: np.ndarray, cyc: np.ndarray, pts: np.ndarray) -> None:
        """(n, p, d) positions, p points per row; rows with a non-finite coordinate left out."""
        n, per = pts.shape[0], pts.shape[1]
        ok = np.isfinite(pts.reshape(n, -1)).all(axis=1)
        sel = np.flatnonzero(ok)
        if sel.size == 0:
            return
        flat = np.ascontiguousarray(pts[sel]).reshape(sel.size * per, -1)
        cols = kind.columns(positions=flat)
        self.rec.send_columns(
            path, indexes=self._index(t, cyc, sel), columns=cols.partition([per] * sel.size)
        )

    def log_rows(self, rows: np.ndarray) -> None:
        """Log a block of consecutive record rows (any number), columnar."""
        import rerun as rr

        n = len(rows)
        if n == 0:
            return
        names = set(rows.dtype.names or ())
        t = np.ascontiguousarray(rows["t_s"], dtype=np.float64)
        cyc = np.ascontiguousarray(rows["cycle"], dtype=np.int64)
        if n > 1 and cyc[-1] > cyc[0]:
            dt = (t[-1] - t[0]) / (cyc[-1] - cyc[0])
            if np.isfinite(dt) and dt > 0:
                self._dt_s = float(dt)

        def have(*fields: str) -> bool:
            return all(f in names for f in fields)

        if have("e1"):
            self._series(bp.JOINT_ERRORS, t, cyc, np.degrees(rows["e1"]))
        if have("e_x"):
            self._series(bp.CART_ERRORS, t, cyc, rows["e_x"] * 1e3)
        if have("tau_cmd_nm"):
            self._series(bp.TAU_CMD, t, cyc, rows["tau_cmd_nm"])
        if have("tau_applied_nm"):
            self._series(bp.TAU_APPLIED, t, cyc, rows["tau_applied_nm"])
        if have("period_s", "lateness_s", "compute_s"):
            timing = np.column_stack([rows["period_s"], rows["lateness_s"], rows["compute_s"]]) * 1e3
            self._series(bp.TIMING, t, cyc, timing)
        # the limits as two flat lines over the span of this block
        ends = np.array([0, n - 1] if n > 1 else [0])
        self._series(
            bp.TAU_LIMIT, t[ends], cyc[ends], np.tile([self.limit_nm, -self.limit_nm], (len(ends), 1))
        )
        job = rows["job"].astype(np.int64) if have("job") else None
        if job is not None and (self.service or bool(job.any())):
            # a service (a job other than 0): each stretch of one job with that job's law
            self.service = True
            starts = np.concatenate([[0], np.flatnonzero(np.diff(job)) + 1])
            for a, b in zip(starts, [*starts[1:], n], strict=True):
                self._use(self.law_of_job(int(job[a])), float(t[a]), int(cyc[a]))
                self._log_law(rows[a:b], t[a:b], cyc[a:b])
            # the job as a step line: a point where it changes, and the block's last row
            marks = starts[1:] if self._job_drawn == int(job[0]) else starts
            marks = np.unique(np.concatenate([marks, [n - 1]]))
            self._series(bp.SERVICE_JOB, t[marks], cyc[marks], job[marks, None].astype(np.float64))
            self._job_drawn = int(job[-1])
        else:
            self._log_law(rows, t, cyc)
        if have("x_d"):
            self._points(rr.Points3D, bp.PATH_DESIRED, t, cyc, rows["x_d"][:, None, :])
        if have("x"):
            self._points(rr.Points3D, bp.PATH_ACTUAL, t, cyc, rows["x"][:, None, :])
        if have("q", "x"):
            self._log_poses(rows, t, cyc)
        self.rows_logged += n

    def _log_law(self, rows: np.ndarray, t: np.ndarray, cyc: np.ndarray) -> None:
        """The diagnostics (and gains in force) of the law in force, by their declaration."""
        import rerun as rr

        names = rows.dtype.names or ()
        if "diag" in names and self.panels:
            diag = rows["diag"]
            for p in self.panels:
                if p.index >= diag.shape[1]:
                    continue
                self._series(p.path, t, cyc, diag[:, p.index])
                if p.scatter_path and p.against_index < diag.shape[1]:
                    pts = np.stack([diag[:, p.against_index], diag[:, p.index]], axis=-1)  # (n, 3, 2)
                    self._points(rr.Points2D, p.scatter_path, t, cyc, pts)
        if "gains" in names and self.gain_panels:
            gains = rows["gains"].reshape(len(rows), -1)
            for g in self.gain_panels:
                if g.index < gains.shape[1]:
                    self._series(g.path, t, cyc, gains[:, g.index : g.index + 1])

    def _log_poses(self, rows: np.ndarray, t: np.ndarray, cyc: np.ndarray) -> None:
        import rerun as rr

        sel = np.flatnonzero(cyc % self.pose_every == 0)
        if sel.size == 0:
            return
        arms, fore, plate = [], [], []
        for i in sel:
            p = self.drawing.pose(rows["q"][i], rows["x"][i])
            arms.extend(p["arms"])
            fore.extend(p["forearms"])
            plate.append(p["plate"])
        m = len(sel)
        pidx = [rr.TimeColumn("t", duration=t[sel]), rr.TimeColumn("cycle", sequence=cyc[sel])]
        send = self.rec.send_columns
        send(bp.ROBOT_ARMS, indexes=pidx, columns=rr.LineStrips3D.columns(strips=arms).partition([3] * m))
        send(bp.ROBOT_FOREARMS, indexes=pidx, columns=rr.LineStrips3D.columns(strips=fore).partition([3] * m))
        send(bp.ROBOT_PLATE, indexes=pidx, columns=rr.LineStrips3D.columns(strips=plate).partition([1] * m))
        self.poses_logged += m

    def log_pose_styles(self) -> None:
        """Colors and radii of the pose strips (static, joined to every pose)."""
        import rerun as rr

        from dashboards import robot3d as r3

        for path, color, radius in (
            (bp.ROBOT_ARMS, r3.ARM_COLOR, 0.006),
            (bp.ROBOT_FOREARMS, r3.FOREARM_COLOR, 0.003),
            (bp.ROBOT_PLATE, r3.PLATE_COLOR, 0.004),
        ):
            self.rec.log(path, rr.LineStrips3D.from_fields(colors=[color], radii=[radius]), static=True)

    # -- events ----------------------------------------------------------------------------
    def _at(self, doc: dict) -> tuple[float | None, int | None]:
        """(t_s, cycle) of an event: its `cycle` (where a command or job took effect) when it
        has one, else its `k`; the time follows the cycle at the period seen in the rows."""
        k, t_s = _int(doc.get("k")), _num(doc.get("t_s"))
        cycle = _int(doc.get("cycle"))
        if cycle is not None and cycle >= 0 and cycle != k:
            t_s = t_s + (cycle - k) * self._dt_s if (t_s is not None and k is not None) else None
            return t_s, cycle
        return t_s, (k if k is not None and k >= 0 else None)

    def _log_at(self, when: tuple[float | None, int | None], path: str, archetype: Any) -> None:
        rec = self.rec
        rec.reset_time()
        t_s, cycle = when
        if t_s is not None:
            rec.set_time("t", duration=t_s)
        if cycle is not None:
            rec.set_time("cycle", sequence=cycle)
        rec.log(path, archetype)
        rec.reset_time()

    def log_event(self, doc: dict) -> None:
        """One event (the JSON of hil/<rig>/events) as a text log line at its cycle/time; a
        service's (service, job_start, job_end, command, gains) on its panels too."""
        import rerun as rr

        kind = str(doc.get("kind", "event"))
        rest = {k: v for k, v in doc.items() if k not in _EVENT_BASE_KEYS}
        if kind == "job_start" and isinstance(rest.get("law"), dict):
            rest["law"] = rest["law"].get("name")  # the declaration goes to the panels, not here
        text = kind + (": " + json.dumps(rest, separators=(", ", "="), default=str) if rest else "")
        if len(text) > TEXT_MAX:
            text = text[: TEXT_MAX - 3] + "..."
        level = rr.TextLogLevel.INFO
        lowered = kind.lower()
        if any(w in lowered for w in ("fault", "error", "emcy")):
            level = rr.TextLogLevel.ERROR
        elif (
            lowered == "io"
            or any(w in lowered for w in ("safety", "stop", "warn", "limit", "overrun"))
            or (kind == "command" and doc.get("outcome") != "accepted")
        ):
            level = rr.TextLogLevel.WARN
        when = (
            self._at(doc) if kind in _SERVICE_KINDS else self._at({"k": doc.get("k"), "t_s": doc.get("t_s")})
        )
        self._log_at(when, bp.EVENTS, rr.TextLog(text, level=level))
        self.events_logged += 1
        handler = _SERVICE_KINDS.get(kind)
        if handler is not None:
            self.service = True
            getattr(self, handler)(doc, when)

    def _warn(self, when: tuple, path: str, text: str) -> None:
        import rerun as rr

        self.bad_events += 1
        self._log_at(when, path, rr.TextLog(text[:TEXT_MAX], level=rr.TextLogLevel.WARN))

    def _on_service(self, doc: dict, when: tuple) -> None:
        import rerun as rr

        state, job = doc.get("state"), _int(doc.get("job"))
        if state not in bp.SERVICE_STATES:
            self._warn(when, bp.JOBS_LOG, f"service: unknown state {_text(state)}")
            return
        code = bp.SERVICE_STATES.index(state)
        line = f"service {state}" + (f" (job {job})" if job else "")
        self._log_at(when, bp.JOBS_LOG, rr.TextLog(line, level=rr.TextLogLevel.INFO))
        if code != self._state:
            self._log_at(when, bp.SERVICE_STATE, rr.Scalars([float(code)]))
            self._state = code

    def _on_job_start(self, doc: dict, when: tuple) -> None:
        import rerun as rr

        job = _int(doc.get("job"))
        if job is None:
            self._warn(when, bp.JOBS_LOG, f"job_start without a job number: {_text(doc.get('job'))}")
            return
        try:
            law = parse_law(doc.get("law"), self.record_dtype, self.record_version)
        except TelemetryDecodeError as exc:
            self._warn(when, bp.JOBS_LOG, f"job {job}: its law's declaration is unusable, not drawn: {exc}")
        else:
            self.set_job_law(job, law)
        controller = doc.get("controller")
        self.jobs_started += 1
        line = f"job {job} started at cycle {when[1]}: {_text(controller)}"
        if doc.get("trajectory") is not None:
            line += f" on {_text(doc.get('trajectory'))}"
        if doc.get("record") is not None:
            line += f", record {_text(doc.get('record'), 200)}"
        self._log_at(when, bp.JOBS_LOG, rr.TextLog(line, level=rr.TextLogLevel.INFO))
        self._job_row(job, controller=controller, trajectory=doc.get("trajectory"), start=when[1])
        self._log_table(when)

    def _on_job_end(self, doc: dict, when: tuple) -> None:
        import rerun as rr

        job = _int(doc.get("job"))
        if job is None:
            self._warn(when, bp.JOBS_LOG, f"job_end without a job number: {_text(doc.get('job'))}")
            return
        rmse = _num(doc.get("rmse_x_mm"))
        reason = doc.get("end_reason")
        self.jobs_ended += 1
        line = f"job {job} ended at cycle {when[1]}: {_text(reason)}"
        line += f", RMSE_x {rmse:.4g} mm" if rmse is not None else ", no RMSE_x"
        level = rr.TextLogLevel.INFO if reason == "completed" else rr.TextLogLevel.WARN
        self._log_at(when, bp.JOBS_LOG, rr.TextLog(line, level=level))
        self._job_row(job, end=when[1], end_reason=reason, rmse_x_mm=rmse)
        self._log_table(when)

    def _job_row(self, job: int, **fields: Any) -> None:
        row = self.jobs.setdefault(job, {"job": job})
        row.update({k: v for k, v in fields.items() if v is not None})
        self.jobs.move_to_end(job)
        while len(self.jobs) > JOB_TABLE_ROWS:
            self.jobs.popitem(last=False)

    def job_table(self) -> str:
        """The latest jobs as a markdown table (what JOBS_TABLE shows)."""
        head = "| job | controller | trajectory | start cycle | end cycle | end reason | RMSE_x [mm] |"
        lines = [head, "|---:|---|---|---:|---:|---|---:|"]
        for r in self.jobs.values():
            rmse = r.get("rmse_x_mm")
            cells = [
                r["job"], r.get("controller"), r.get("trajectory"), r.get("start"), r.get("end"),
                r.get("end_reason"), None if rmse is None else f"{rmse:.4g}",
            ]  # fmt: skip
            lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
        return "\n".join(lines)

    def _log_table(self, when: tuple) -> None:
        import rerun as rr

        self._log_at(when, bp.JOBS_TABLE, rr.TextDocument(self.job_table(), media_type=rr.MediaType.MARKDOWN))

    def _on_command(self, doc: dict, when: tuple) -> None:
        import rerun as rr

        op, outcome = doc.get("op"), doc.get("outcome")
        args = doc.get("args") if isinstance(doc.get("args"), dict) else {}
        who = f" #{_text(doc.get('id'))}" if doc.get("id") is not None else ""
        who += f" from {_text(doc.get('from'))}" if doc.get("from") is not None else ""
        line = f"{_text(op)}{who}: {_text(outcome)} at cycle {when[1]}"
        if doc.get("reason"):
            line += f": {_text(doc.get('reason'), 300)}"
        if args:
            line += f" {_text(args, 300)}"
        levels = {"accepted": rr.TextLogLevel.INFO, "rate_limited": rr.TextLogLevel.WARN}
        self.commands_logged += 1
        self._log_at(
            when, bp.COMMANDS_LOG, rr.TextLog(line, level=levels.get(outcome, rr.TextLogLevel.ERROR))
        )
        if outcome not in bp.COMMAND_OUTCOMES:
            self._warn(when, bp.COMMANDS_LOG, f"command {_text(op)}: unknown outcome {_text(outcome)}")
            return
        y, _ = bp.COMMAND_OUTCOMES[outcome]
        self._log_at(when, f"{bp.COMMAND_MARKS}/{outcome}", rr.Scalars([y]))
        asked = args.get("set") if op == "gains" else None
        if isinstance(asked, dict):
            for name, value in list(asked.items())[:64]:
                panel = self._gain_panel(name)
                v = _num(value)
                if panel is not None and v is not None:
                    self._mark(panel, outcome, when, v)

    def _gain_panel(self, name: Any) -> bp.GainPanel | None:
        """The panel of a declared gain `name`: of the law drawn, else of the latest job's."""
        if not isinstance(name, str):
            return None
        laws = [self.gain_panels]
        if self.job_laws:
            laws.append(bp.gain_panels(next(reversed(self.job_laws.values())).gains))
        for panels in laws:
            for g in panels:
                if g.name == name:
                    return g
        return None

    def _mark(self, panel: bp.GainPanel, outcome: str, when: tuple, value: float) -> None:
        """A point on the gain's panel at the value a command asked for."""
        import rerun as rr

        path = panel.marker_path(outcome)
        if path not in self._styled and len(self._styled) < 1024:
            _, color = bp.COMMAND_OUTCOMES[outcome]
            style = rr.SeriesPoints(
                names=[f"{outcome} command"], colors=[list(color)], markers=["Diamond"], marker_sizes=[6.0]
            )
            self.rec.log(path, style, static=True)
            self._styled.add(path)
        self._log_at(when, path, rr.Scalars([value]))

    def _on_gains(self, doc: dict, when: tuple) -> None:
        import rerun as rr

        gains = doc.get("gains")
        if not isinstance(gains, dict):
            self._warn(when, bp.COMMANDS_LOG, f"gains event without a gains object: {_text(gains)}")
            return
        shown = ", ".join(f"{_text(k, 32)}={_text(v, 24)}" for k, v in list(gains.items())[:32])
        line = f"gains in force from cycle {when[1]}: {shown}"
        self._log_at(when, bp.COMMANDS_LOG, rr.TextLog(line, level=rr.TextLogLevel.INFO))

    def log_lost(self, t_s: float, cycle: int, lost_rows: int) -> None:
        import rerun as rr

        self.rec.send_columns(
            bp.LOST_ROWS,
            indexes=[rr.TimeColumn("t", duration=[t_s]), rr.TimeColumn("cycle", sequence=[cycle])],
            columns=rr.Scalars.columns(scalars=[float(lost_rows)]),
        )


# event kind -> its handler (a service's events also go to their own panels)
_SERVICE_KINDS = {
    "service": "_on_service",
    "job_start": "_on_job_start",
    "job_end": "_on_job_end",
    "command": "_on_command",
    "gains": "_on_gains",
}


# --------------------------------------------------------------------------------------
# sinks
# Rerun's FileSink holds memory in proportion to what went through it (measured with
# rerun-sdk 0.41: about 25 MB more RSS per 150 000 rows, given back only when the sink is
# replaced). A long live recording is therefore written in segments: after `segment_rows`
# rows the file is closed and the next one opened (FILE.rrd, FILE.001.rrd, FILE.002.rrd, ...),
# one recording id for all, each segment with its own static entities (the blueprint is in the
# first). `rerun FILE.rrd FILE.*.rrd` shows them as one recording.
DEFAULT_SEGMENT_ROWS = 120_000  # 2 minutes at 1 kHz


@dataclass
class SinkOptions:
    save: str | None = None
    serve: bool = False
    port: int = 9876
    connect_url: str | None = None
    spawn_allowed: bool = True
    serve_memory_limit: str = "1GiB"
    viewer_memory_limit: str = "1GiB"  # a spawned native viewer drops its oldest data beyond it
    segment_rows: int | None = DEFAULT_SEGMENT_ROWS  # None: one file, however long
    described: list[str] = field(default_factory=list)


def segment_path(save: str | os.PathLike, index: int) -> str:
    """FILE.rrd for segment 0, FILE.001.rrd, FILE.002.rrd, ... after it."""
    p = str(save)
    if index == 0:
        return p
    stem = p[:-4] if p.endswith(".rrd") else p
    return f"{stem}.{index:03d}.rrd"


def recording_segments(save: str | os.PathLike) -> list[str]:
    """The files of a --save recording, in order (segment 0 first): the ones that exist."""
    out = []
    i = 0
    while os.path.exists(segment_path(save, i)):
        out.append(segment_path(save, i))
        i += 1
    return out


class Segmenter:
    """Rotates the --save file every `rows` rows (only when the file is the only sink: a
    gRPC server or viewer connection is not re-made mid-run)."""

    def __init__(self, opts: SinkOptions, recording_name: str) -> None:
        only_file = bool(opts.save) and not opts.serve and not opts.connect_url
        self.rows = opts.segment_rows if only_file else None
        self.save = opts.save
        self.name = recording_name
        self.index = 0
        self._since = 0
        self.paths = [opts.save] if opts.save else []

    def after(self, logger: RerunLogger, n: int) -> bool:
        """Count n rows just logged; start the next segment when this one is full (True)."""
        if self.rows is None:
            return False
        self._since += n
        if self._since < self.rows:
            return False
        import rerun as rr

        rec = logger.rec
        rec.flush(timeout_sec=10.0)
        self.index += 1
        path = segment_path(self.save, self.index)
        for stale in (path,):
            if os.path.exists(stale):
                os.unlink(stale)  # a segment of an older recording of the same name
        # No default_blueprint here: passing one to every set_sinks kept ~1 MB per rotation
        # (measured, rerun-sdk 0.41); the first segment carries the blueprint, and the viewer
        # applies it to all the segments of the recording.
        rec.set_sinks(rr.FileSink(path))
        rec.send_recording_name(self.name)
        logger.log_static()
        logger.log_pose_styles()
        self.paths.append(path)
        self._since = 0
        return True


def display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def send_blueprint(rec: Any, diagnostics: Any = (), blueprint: Any = None) -> None:
    """The dashboard's blueprint for a law declaring `diagnostics` (or `blueprint` as it is),
    sent on `rec` (and made the active and default one): live, once the schema has said what
    the diagnostics are, and again at each change of law."""
    blueprint = bp.build_blueprint(diagnostics) if blueprint is None else blueprint
    rec.send_blueprint(blueprint, make_active=True, make_default=True)


def open_recording(opts: SinkOptions, recording_name: str, diagnostics: Any = None) -> Any:
    """A recording stream with the requested sinks and the dashboard's blueprint for a law
    declaring `diagnostics` (None: not known yet, live; `send_blueprint` once it is)."""
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=None)
    sinks = []
    if opts.save:
        sinks.append(rr.FileSink(opts.save))
        opts.described.append(f"file {opts.save}")
    if opts.serve:
        server = rr.GrpcServerSink(
            bind_ip="127.0.0.1", port=opts.port, server_memory_limit=opts.serve_memory_limit
        )
        sinks.append(server)
        opts.described.append(f"gRPC server {server.uri} (open with: rerun --connect {server.uri})")
    if opts.connect_url:
        sinks.append(rr.GrpcSink(opts.connect_url))
        opts.described.append(f"viewer at {opts.connect_url}")
    blueprint = bp.build_blueprint(diagnostics) if diagnostics is not None else None
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    elif opts.spawn_allowed and display_available() and "PYTEST_CURRENT_TEST" not in os.environ:
        rec.spawn(default_blueprint=blueprint, memory_limit=opts.viewer_memory_limit)
        opts.described.append("native viewer (spawned)")
    else:
        raise DashboardError(
            "no sink: there is no display here for the native viewer; give --save FILE.rrd, "
            "--serve or --connect URL"
        )
    rec.send_recording_name(recording_name)
    return rec


def close_recording(rec: Any) -> None:
    try:
        rec.flush(timeout_sec=10.0)
    finally:
        rec.disconnect()


# --------------------------------------------------------------------------------------
# live: Zenoh -> Rerun
@dataclass
class LiveOptions:
    rig: str
    zenoh_json5: str
    endpoint_text: str
    duration_s: float | None = None
    flush_s: float = 0.1
    pose_every: int = 20
    ring_capacity: int = 4096
    quiet: bool = False
    silent_s: float = 5.0  # after this long with nothing on hil/<rig>/, say which rigs publish


class _Stop:
    def __init__(self) -> None:
        self.flag = False

    def __call__(self, *_: object) -> None:
        self.flag = True


def _say(msg: str, quiet: bool = False) -> None:
    if not quiet:
        print(f"hil dashboard: {msg}", file=sys.stderr, flush=True)


def _open_zenoh(opts: LiveOptions, stop: _Stop, t_end: float | None) -> Any:
    import zenoh

    cfg_text = opts.zenoh_json5
    warned = False
    while True:
        try:
            # hil.telemetry.zenoh_config: multicast scouting and gossip off, loopback endpoints
            return zenoh.open(zenoh.Config.from_json5(cfg_text))
        except Exception as exc:  # client mode raises at once when nothing listens
            if not warned:
                _say(
                    f"waiting for the rig at {opts.endpoint_text} ({str(exc).split(' at /')[0]})", opts.quiet
                )
                warned = True
        if stop.flag or (t_end is not None and time.monotonic() >= t_end):
            return None
        time.sleep(OPEN_RETRY_S)


def publishing_rigs(session: Any, timeout_s: float = 1.0) -> list[str]:
    """The rigs that publish where this session reaches: every publisher (or relay) declares
    the queryable hil/<rig>/schema, so one query on the key expression hil/*/schema finds
    them all. Sorted names; [] if none answered within `timeout_s`."""
    import zenoh

    rigs = set()
    try:
        replies = session.get("hil/*/schema", zenoh.handlers.FifoChannel(64), timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                if len(parts) == 3 and parts[0] == "hil" and parts[2] == "schema":
                    rigs.add(parts[1])
    except zenoh.ZError:
        pass
    return sorted(rigs)


def silent_rig_message(rig: str, rigs: list[str], waited_s: float, waiting: bool = True) -> str:
    """What the dashboard says when nothing comes on hil/<rig>/."""
    head = f"nothing on hil/{rig}/ after {waited_s:.0f} s"
    others = [r for r in rigs if r != rig]
    if others:
        return f"{head}; rigs publishing here: {', '.join(others)} (give --rig {others[0]})"
    if rig in rigs:
        return f"{head}, though rig {rig} answers: its run has not started its loop"
    return f"{head}, and no rig publishes here (no answer on hil/*/schema)" + (
        "; still waiting" if waiting else ""
    )


def run_live(opts: LiveOptions, sinks: SinkOptions, params: DeltaParams | None = None) -> dict:
    """Subscribe to hil/<rig>/ and log to Rerun until the duration elapses or SIGINT/SIGTERM."""
    import zenoh

    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.monotonic()
    t_end = None if opts.duration_s is None else t0 + opts.duration_s
    keys = keys_for(opts.rig)
    name = f"rig {opts.rig} (live)"
    if sinks.save:
        # segments of an earlier recording under this name would be shown with this one
        import glob

        stem = sinks.save[:-4] if sinks.save.endswith(".rrd") else sinks.save
        for old_part in glob.glob(glob.escape(stem) + ".[0-9][0-9][0-9].rrd"):
            os.unlink(old_part)
    rec = open_recording(sinks, name)  # the blueprint comes with the schema (the law's panels)
    segmenter = Segmenter(sinks, name)
    logger = RerunLogger(rec, params, opts.pose_every)
    logger.log_static()
    logger.log_pose_styles()
    _say(f"logging to {', '.join(sinks.described)}", opts.quiet)
    decoder = BatchDecoder()
    session = None
    summary: dict[str, Any] = {}
    try:
        session = _open_zenoh(opts, stop, t_end)
        if session is None:
            raise DashboardError(f"no Zenoh session: nothing answered at {opts.endpoint_text}")
        ring = zenoh.handlers.RingChannel
        sub_tel = session.declare_subscriber(keys["telemetry"], ring(opts.ring_capacity))
        sub_ev = session.declare_subscriber(keys["events"], ring(1024))
        sub_schema = session.declare_subscriber(keys["schema"], ring(8))
        _say(f"subscribed to hil/{opts.rig}/ via {opts.endpoint_text}", opts.quiet)
        summary = _live_loop(
            session, keys, sub_tel, sub_ev, sub_schema, decoder, logger, opts, stop, t_end, segmenter
        )
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if session is not None:
            session.close()
        close_recording(rec)
    summary.update(
        rows=logger.rows_logged,
        poses=logger.poses_logged,
        events=logger.events_logged,
        batches=decoder.batches,
        lost_batches=decoder.lost_batches,
        lost_rows=decoder.lost_rows,
        missed_start_rows=decoder.missed_start_rows,
        missed_start_batches=decoder.missed_start_batches,
        first_seen=list(decoder.first_seen) if decoder.first_seen else None,
        restarts=decoder.restarts,
        bad_samples=decoder.bad_samples,
        segments=segmenter.paths,
        wall_s=round(time.monotonic() - t0, 3),
    )
    if decoder.missed_start_rows:
        _say(
            f"joined late: the first {decoder.missed_start_rows} rows ({decoder.missed_start_batches} "
            f"batches) of the run went by before it subscribed; counted in lost_rows (the run "
            "record RUN.parquet has them all)",
            opts.quiet,
        )
    return summary


def _live_loop(
    session, keys, sub_tel, sub_ev, sub_schema, decoder, logger, opts, stop, t_end, segmenter=None
) -> dict:
    import zenoh

    pending: list[np.ndarray] = []
    early: deque = deque(maxlen=512)  # batches that came before the schema
    schema_query = None
    next_query = 0.0
    last_flush = time.monotonic()
    last_lost = -1  # log the count at the first flush (0), then whenever it changes
    last_t, last_cycle = 0.0, 0
    t_open = time.monotonic()
    next_silent = t_open + opts.silent_s
    said_rigs: list[str] | None = None
    rigs_seen: list[str] = []
    blueprint_for: tuple | None = None  # the law key (RerunLogger.law_key) of the blueprint sent
    laws_seen: deque = deque(maxlen=LAWS_LISTED)
    unknown_since: dict[int, float] = {}  # job -> when its first row came without its declaration

    union_diag: dict[str, dict] = {}  # every diagnostic and gain any law of this run has drawn
    union_gains: dict[str, dict] = {}
    sent = {"n": 0, "service": None}

    def maybe_blueprint() -> None:
        """The blueprint shows every law's panels seen so far, and is sent again only when a
        law brings a panel it does not have: a service alternating laws for days sends it a
        few times, not at each job (each send kept about 1 MB in the dashboard process:
        1.5 GB over a 31-minute soak of 706 jobs, benchmarks/soak.py --service)."""
        nonlocal blueprint_for
        key = logger.law_key()
        if decoder.schema is None or key == blueprint_for:
            return
        if blueprint_for is None or key[:2] != blueprint_for[:2]:
            laws_seen.append(logger.shown.name or None)
        blueprint_for = key
        grew = sent["n"] == 0 or sent["service"] != logger.service
        for union, decls in ((union_diag, logger.shown.diagnostics), (union_gains, logger.shown.gains)):
            for d in decls:
                if d["name"] not in union:
                    union[d["name"]] = d
                    grew = True
        if grew:
            bp_all = logger.blueprint(list(union_diag.values()), list(union_gains.values()))
            send_blueprint(logger.rec, blueprint=bp_all)
            sent["n"] += 1
            sent["service"] = logger.service

    def flush(now: float, final: bool = False) -> np.ndarray | None:
        """Log the pending rows; rows of a job whose declaration has not come wait up to
        JOB_LABEL_WAIT_S (its job_start event may come after them), then take the schema's."""
        if not pending:
            return None
        rows = pending[0] if len(pending) == 1 else np.concatenate(pending)
        pending.clear()
        while (cut := logger.first_unlabelled(rows)) is not None:
            job = int(rows["job"][cut])
            since = unknown_since.setdefault(job, now)
            if final or now - since >= JOB_LABEL_WAIT_S:
                logger.adopt_fallback(job)
                unknown_since.pop(job, None)
                continue
            pending.append(rows[cut:])
            rows = rows[:cut]
            break
        if len(unknown_since) > JOB_LAWS_KEPT:
            unknown_since.clear()
        if len(rows) == 0:
            return None
        logger.log_rows(rows)
        maybe_blueprint()
        return rows

    while not stop.flag:
        now = time.monotonic()
        if t_end is not None and now >= t_end:
            break
        busy = False
        if decoder.batches == 0 and decoder.schema is None and now >= next_silent:
            # the rig asked for is silent: say which rigs do publish (again only if that changes)
            rigs_seen = publishing_rigs(session)
            if rigs_seen != said_rigs:
                _say(silent_rig_message(opts.rig, rigs_seen, now - t_open), opts.quiet)
                said_rigs = rigs_seen
            next_silent = time.monotonic() + max(opts.silent_s, 5.0)
        # schema: from the key (put at open) or from the queryable (a late start)
        s = sub_schema.try_recv()
        if s is None and schema_query is not None:
            try:
                r = schema_query.try_recv()
            except zenoh.ZError:  # the query ended without a reply: no rig yet, ask again later
                r = None
                schema_query = None
            s = r.ok if r is not None else None
        if s is not None:
            before = decoder.schema
            try:
                schema = decoder.set_schema(s.payload.to_bytes())
                schema_query = None
            except TelemetryDecodeError as exc:
                _say(f"ignoring a schema: {exc}", opts.quiet)
            else:
                if not schema.has_jobs or (before is not None and before.dtype != schema.dtype):
                    # the rows so far were decoded with the schema before: log them with its law
                    flush(now, final=True)
                logger.record_dtype, logger.record_version = schema.dtype, schema.version
                law = LawPanels(str(schema.law.get("name", "") or ""), schema.diagnostics, schema.gains)
                # a service's rows say their job: its law is taken at its first row
                logger.set_law(law, switch=not schema.has_jobs)
                logger.service = logger.service or schema.has_jobs
                maybe_blueprint()
        if decoder.schema is None and now >= next_query:
            schema_query = session.get(keys["schema"], zenoh.handlers.FifoChannel(4), timeout=SCHEMA_RETRY_S)
            next_query = now + SCHEMA_RETRY_S
        # telemetry
        while True:
            sample = sub_tel.try_recv()
            if sample is None:
                break
            busy = True
            att = sample.attachment
            item = (sample.payload.to_bytes(), att.to_bytes() if att is not None else None)
            if decoder.schema is None:
                early.append(item)
                continue
            while early:
                _decode_into(decoder, early.popleft(), pending, opts)
            _decode_into(decoder, item, pending, opts)
        if decoder.schema is not None:
            while early:
                _decode_into(decoder, early.popleft(), pending, opts)
        # events
        while True:
            ev = sub_ev.try_recv()
            if ev is None:
                break
            busy = True
            try:
                doc = json.loads(ev.payload.to_bytes())
            except ValueError:
                decoder.bad_samples += 1
                continue
            if isinstance(doc, dict):
                logger.log_event(doc)
                maybe_blueprint()
            else:
                decoder.bad_samples += 1
        if pending and now - last_flush >= opts.flush_s:
            last_flush = now
            rows = flush(now)
            if rows is not None:
                last_t, last_cycle = float(rows["t_s"][-1]), int(rows["cycle"][-1])
                if decoder.lost_rows != last_lost:
                    last_lost = decoder.lost_rows
                    logger.log_lost(last_t, last_cycle, last_lost)
                if segmenter is not None and segmenter.after(logger, len(rows)):
                    last_lost = -1  # the new segment gets the count too
        if not busy:
            time.sleep(0.002)
    flush(time.monotonic(), final=True)
    if decoder.batches == 0:
        rigs_seen = publishing_rigs(session)
        waited = time.monotonic() - t_open
        # said even with --quiet: an empty recording must not pass unseen
        _say(f"recorded no rows: {silent_rig_message(opts.rig, rigs_seen, waited, waiting=False)}")
    return {
        "schema_version": decoder.schema.version if decoder.schema else None,
        "rigs_publishing": rigs_seen if decoder.batches == 0 else None,
        "laws": list(laws_seen),
        "diagnostics": [d["name"] for d in logger.shown.diagnostics],
        "gains": [g["name"] for g in logger.shown.gains],
        "jobs_started": logger.jobs_started,
        "jobs_ended": logger.jobs_ended,
        "commands": logger.commands_logged,
        "law_switches": logger.law_switches,
        "bad_events": logger.bad_events,
    }


def _decode_into(decoder: BatchDecoder, item: tuple, pending: list, opts: LiveOptions) -> None:
    try:
        pending.append(decoder.decode(*item))
    except TelemetryDecodeError as exc:
        decoder.bad_samples += 1
        if decoder.bad_samples <= 3:
            _say(f"dropping a telemetry sample: {exc}", opts.quiet)


def wait_for_stop(duration_s: float | None) -> None:
    """Keep a gRPC server alive for its viewers until SIGINT/SIGTERM or the duration."""
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    t_end = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.flag and (t_end is None or time.monotonic() < t_end):
            time.sleep(0.05)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
