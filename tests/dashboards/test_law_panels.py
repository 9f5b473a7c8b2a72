"""Issue 17, item 4 (and 10): the dashboard draws one panel per diagnostic the run's law
declares, from the declaration alone, only where the law ran, and opens a finished recording
on the whole run.

Real runs: the control loop in lockstep over the in-process plant (enable, approach, track,
hold, ramp-down, disable), recorded in a run log, replayed with `hil dashboard --replay
--save`, and a live `hil dashboard --save` fed by a publisher whose schema is the law's; the
.rrd files read back with Rerun's own reader (rerun.chunk.RrdReader).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import pytest

from dashboards import blueprint as bp
from hil.cli import main as hil_main
from hil.control.laws import Law, Signal, gain, make_law
from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_RAMP_DOWN, RUN_STATE_TRACK
from hil.data.runlog import diagnostics_of, read_run
from hil.ports import free_tcp_port
from hil.telemetry.zenoh_config import ZenohOptions
from tests.dashboards.helpers import (
    LAW,
    column,
    law_run,
    open_publisher,
    read_blueprint,
    read_rrd,
    synthetic_run,
)
from tests.dashboards.test_dashboard_live import paced, wait_subscribed
from tests.dashboards.test_logger_and_replay import check_recording

pytestmark = pytest.mark.timeout(180)
CLI = "import sys; from hil.cli import main; sys.exit(main())"
LAW_STATES = (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD)


# ---------------------------------------------------------------------------- a user's law
@dataclass(frozen=True)
class SlidingPDGains:
    kp: float = gain(400.0, 0.0, 1e5, "proportional gain", unit="N m/rad")
    kd: float = gain(2.0, 0.0, 1e3, "derivative gain", unit="N m s/rad")
    lam: float = gain(20.0, 0.1, 1e3, "sliding-surface slope", unit="1/s")


class SlidingPD(Law):
    """A PD whose derivative gain grows with the sliding variable s = e1dot + lam e1: written
    against the public API only, with diagnostics of its own (none of the paper's)."""

    name = "sliding_pd"
    Gains = SlidingPDGains
    diagnostics = (
        Signal("s", "rad/s", "sliding variable e1dot + lam e1"),
        Signal("k_eff", "N m s/rad", "effective derivative gain kd (1 + s^2)", role="gain", against="s"),
    )

    def reset(self, t, q_d, qd_d, qdd_d, q, qd) -> None:
        pass

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt) -> None:
        g = self.gains
        e1, e1dot = q_d - q, qd_d - qd
        s = e1dot + g.lam * e1
        k_eff = g.kd * (1.0 + s * s)
        self.tau[:] = g.kp * e1 + k_eff * e1dot
        self.diag[0] = s
        self.diag[1] = k_eff


LAWS = {
    "rise": lambda: make_law("rise"),
    "tvf_rise": lambda: make_law("tvf_rise"),
    "sliding_pd": lambda: SlidingPD(),
}


@pytest.fixture(scope="module", params=list(LAWS))
def replayed(request, tmp_path_factory):
    """A real run of the law, replayed by `hil dashboard --replay --save`: (records, metadata,
    its diagnostics, the .rrd read back, the .rrd path)."""
    d = tmp_path_factory.mktemp(request.param)
    run = law_run(d, LAWS[request.param](), run_id=f"run-{request.param}")
    out = d / "replay.rrd"
    done = subprocess.run(
        [sys.executable, "-c", CLI, "dashboard", "--replay", str(run), "--save", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    rec, meta = read_run(run)
    return rec, meta, diagnostics_of(meta), read_rrd(out), out


def test_one_entity_per_diagnostic_with_its_name_and_unit(replayed):
    rec, _, diagnostics, ents, _ = replayed
    assert diagnostics, "the law declares diagnostics"
    panels = bp.diagnostic_panels(diagnostics)
    assert len(panels) == len(diagnostics)
    logged = {e for e in ents if e.startswith(("/diagnostics/", "/gains/", "/versus/"))}
    want = {f"/{e}" for p in panels for e in p.entities}
    assert logged == want, (logged, want)  # one per diagnostic (and its panel b), nothing else
    for p, d in zip(panels, diagnostics, strict=True):
        assert p.path == f"{'gains' if d['role'] == 'gain' else 'diagnostics'}/{d['name']}"
        names = ents[f"/{p.path}"]["static"]["SeriesLines:names"][0]
        assert names == [f"{d['name']} joint {j} ({d['unit']})" for j in (1, 2, 3)], names
        assert bool(p.scatter_path) == bool(d["against"])
    check_recording(ents, rec, diagnostics)  # every value, at its cycle, where it has one


def test_diagnostics_drawn_only_where_the_law_ran(replayed):
    """No row after the law stopped (ramp-down, disable) nor before it started (enable): not
    a 0, not a NaN, just absent, and a Clear breaks the line where the law stopped."""
    rec, _, diagnostics, ents, _ = replayed
    ran = np.isin(rec["run_state"], LAW_STATES)
    assert ran.any() and not ran.all() and np.isnan(rec["diag"][~ran, : len(diagnostics)]).all()
    last = int(rec["cycle"][ran][-1])
    stop = int(rec["cycle"][rec["run_state"] == RUN_STATE_RAMP_DOWN][0])
    assert stop == last + 1
    for p in bp.diagnostic_panels(diagnostics):
        e = ents[f"/{p.path}"]
        assert np.array_equal(e["cycle"], rec["cycle"][ran]), p.path
        values = column(e, "Scalars:scalars", (3,))
        assert np.isfinite(values).all()
        np.testing.assert_array_equal(values[-1], rec["diag"][ran][-1, p.index])  # the hold's value, last
        if p.role == "gain":
            assert (values > 0).all(), f"{p.path}: a gain drawn at or below 0"
        assert e["clears"].tolist() == [stop], (p.path, e["clears"])  # the line ends where the law stopped
        if p.scatter_path:
            assert np.array_equal(ents[f"/{p.scatter_path}"]["cycle"], rec["cycle"][ran])


def _views(blueprint: dict) -> dict[str, dict]:
    """Per view entity: its class, name, origin and (if any) its TimeAxis / VisibleTimeRanges."""
    out = {}
    for path, comps in blueprint.items():
        if path.startswith("/view/") and path.count("/") == 2:
            v = {
                k.split(":")[1]: comps[k].to_pylist()[-1][0] for k in comps if k.startswith("ViewBlueprint:")
            }
            v["time_axis"] = blueprint.get(f"{path}/TimeAxis", {})
            v["time_ranges"] = blueprint.get(f"{path}/VisibleTimeRanges", {})
            out[path] = v
    return out


def _boundary_kinds(col) -> list[tuple[str, str]]:
    """(start, end) kinds (CursorRelative, Absolute, Infinite: the union's variant names) of
    each TimeRange of a TimeAxis:view_range column."""
    items = col.flatten()  # list<struct<start: union, end: union>> -> the structs
    out = []
    for i in range(len(items)):
        pair = []
        for side in ("start", "end"):
            u = items.field(side)
            child = list(u.type.type_codes).index(u.type_codes[i].as_py())
            pair.append(u.type.field(child).name)
        out.append((pair[0], pair[1]))
    return out


def test_blueprint_is_the_declarations_and_shows_the_whole_run(replayed):
    rec, meta, diagnostics, _, out = replayed
    assert len(rec) > 2000  # the viewer's own default would show the cursor +- 1000 cycles
    views = _views(read_blueprint(out))
    series = {v["display_name"]: v for v in views.values() if v["class_identifier"] == "TimeSeries"}
    scatters = {v["display_name"]: v for v in views.values() if v["class_identifier"] == "2D"}
    for p in bp.diagnostic_panels(diagnostics):
        v = series[p.title]  # its own panel, the unit in its name
        assert v["space_origin"] == p.path and (f"[{p.unit}]" in p.title) == bool(p.unit)
        if p.scatter_path:
            assert scatters[p.scatter_title]["space_origin"] == p.scatter_view
    n_gains = len(meta["record_dtype"]["gain_names"])  # a panel per gain in force (schema 4)
    assert n_gains == len(meta["law"]["gains"]) > 0
    assert len(series) == 6 + len(diagnostics) + n_gains  # errors x2, torques x2, timing, lost rows
    for name, v in series.items():
        axis = v["time_axis"]
        assert axis, f"{name}: no TimeAxis: the viewer would pick its own (partial) range"
        assert axis["TimeAxis:link"].to_pylist()[-1] == [1], name  # independent of the global range
        assert _boundary_kinds(axis["TimeAxis:view_range"]) == [("Infinite", "Infinite")], name


# ---------------------------------------------------------------------------- live
def _dashboard(rig: str, port: int, rrd) -> subprocess.Popen:
    argv = [sys.executable, "-c", CLI, "dashboard", "--rig", rig, "--connect-zenoh", f"tcp/127.0.0.1:{port}"]
    argv += ["--save", str(rrd), "--duration", "60"]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen) -> tuple[dict, str]:
    time.sleep(1.0)  # the dashboard flushes every 0.1 s
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1]), err


def test_live_panels_come_from_the_schema(tmp_path):
    """A law the dashboard has never heard of, live: its panels are built from the schema it
    publishes, after the schema came; the rows where it did not run are not drawn."""
    law = SlidingPD().declaration()
    decl = law["diagnostics"]
    port, rig, n = free_tcp_port(), "user-law", 2500
    rec = synthetic_run(n, seed=7, law=law, idle=200)
    pub = open_publisher(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), rig, law=law)
    assert pub.enabled, pub.off_reason
    rrd = tmp_path / "live.rrd"
    proc = _dashboard(rig, port, rrd)
    try:
        wait_subscribed(pub, proc)
        paced(pub, rec, 0, n)
        pub.close()
        summary, _ = _finish(proc)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    assert summary["rows"] == n and summary["lost_rows"] == 0, summary
    assert summary["laws"] == ["sliding_pd"] and summary["diagnostics"] == ["s", "k_eff"], summary
    ents = read_rrd(rrd)
    check_recording(ents, rec, decl)
    assert ents["/gains/k_eff"]["clears"].tolist() == [n - 200]  # where the law stopped
    views = _views(read_blueprint(rrd))
    names = {v["display_name"]: v["space_origin"] for v in views.values()}
    assert names["s [rad/s] vs time"] == "diagnostics/s"
    assert names["(a) k_eff [N m s/rad] vs time"] == "gains/k_eff"
    assert names["(b) k_eff [N m s/rad] vs s [rad/s]"] == "versus/k_eff_vs_s"


def test_hil_dashboard_replay_of_a_user_law_in_process(tmp_path, capsys):
    """The same through `hil dashboard --replay` in this process (the CLI's own summary)."""
    run = law_run(tmp_path, SlidingPD(), run_id="user-law")
    out = tmp_path / "replay.rrd"
    assert hil_main(["dashboard", "--replay", str(run), "--save", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["diagnostics"] == ["s", "k_eff"]
    rec, meta = read_run(run)
    check_recording(read_rrd(out), rec, diagnostics_of(meta))


def test_a_new_run_with_another_law_gets_its_own_panels(tmp_path):
    """Two runs one after the other on one rig (through a router), the paper's TVF-RISE then a
    user's law: each run's rows are drawn with its own law's panels, and the second schema
    brings a second blueprint, built from its declaration."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [sys.executable, "-c", CLI, "router", "--listen", ep, "--duration", "120"],
        stderr=subprocess.PIPE,
        text=True,
    )
    user = SlidingPD().declaration()
    runs = [(LAW, synthetic_run(600, seed=1, idle=40)), (user, synthetic_run(700, seed=2, law=user, idle=50))]
    rrd = tmp_path / "two.rrd"
    dash = None
    try:
        assert "listening on" in router.stderr.readline()
        argv = [sys.executable, "-c", CLI, "dashboard", "--rig", "two", "--connect-zenoh", ep]
        dash = subprocess.Popen(
            [*argv, "--save", str(rrd), "--duration", "100"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for law, rec in runs:
            pub = open_publisher(ZenohOptions(mode="client", connect=(ep,), listen=()), "two", law=law)
            try:
                wait_subscribed(pub, dash, timeout=40.0)
                paced(pub, rec, 0, len(rec))
            finally:
                pub.close()
            time.sleep(0.8)
        summary, _ = _finish(dash)
    finally:
        if dash is not None and dash.poll() is None:
            dash.kill()
        router.send_signal(signal.SIGINT)
        router.wait(timeout=20)
    assert summary["rows"] == 1300 and summary["laws"] == ["tvf_rise", "sliding_pd"], summary
    assert summary["diagnostics"] == ["s", "k_eff"]
    ents = read_rrd(rrd)
    for law, rec in runs:
        for p in bp.diagnostic_panels(law["diagnostics"]):
            ran = np.isfinite(rec["diag"][:, p.index]).any(axis=1)
            assert np.array_equal(ents[f"/{p.path}"]["cycle"], rec["cycle"][ran]), p.path
            np.testing.assert_array_equal(
                column(ents[f"/{p.path}"], "Scalars:scalars", (3,)), rec["diag"][ran, p.index]
            )
    names = {v["display_name"] for v in _views(read_blueprint(rrd)).values()}
    assert {"(b) gain_ks [1] vs e2 [rad/s]", "(b) k_eff [N m s/rad] vs s [rad/s]"} <= names
