"""Issue 21, point 7 (and the dashboard half of point 2): a service's schema-4 rows and events
on the dashboard, real Rerun recordings read back (rerun.chunk.RrdReader).

- the decoder reads schema 4 (NaN-padded `diag` and `gains`, `job`) by field names, and still
  schema 3;
- each job's rows are drawn with its own law's panels (diagnostics and gains in force), the
  previous law's lines end where the new job starts, a live gain change is a step of its line;
- every command is a marker on the time axis (and on its gain's panel) and a log line; the
  service state is a step line; the jobs are logged and tabled;
- a service's records (one per job) replay in cycle order, each with its law.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dashboards import blueprint as bp
from dashboards.replay import ReplayError, load_run, load_service, replay
from dashboards.rerun_dashboard import RerunLogger, SinkOptions, close_recording, open_recording
from dashboards.telemetry_decode import BatchDecoder, LawPanels, TelemetryDecodeError, parse_law, parse_schema
from hil.cli import main as hil_main
from hil.control.laws import make_law
from hil.telemetry.wire import pack_header
from tests.dashboards.helpers import column, read_blueprint, read_rrd, texts
from tests.dashboards.service_helpers import (
    Job,
    expected_series,
    service_dtype,
    service_run,
    service_schema,
)
from tests.dashboards.test_law_panels import SlidingPD, _views

pytestmark = pytest.mark.timeout(120)
RISE = make_law("rise").declaration()
TVF = make_law("tvf_rise").declaration()
USER = SlidingPD().declaration()


def script() -> list[Job]:
    """RISE (a live alpha1 change accepted, one refused, one rate-limited), then a user's law
    after a hold (kp changed), then TVF-RISE at once after it (no hold: a direct switch)."""
    return [
        Job(
            RISE,
            900,
            changes={400: {"alpha1": 400.0}},
            commands=[
                (500, "refused", {"set": {"alpha1": 1e9}}, "alpha1: 1e9 is out of range [0, 100000]"),
                (600, "rate_limited", {"set": {"ks": 0.9}}, "ks: at most 0.1 a second"),
            ],
            rmse_x_mm=0.25,
        ),
        Job(USER, 700, changes={300: {"kp": 600.0}}, hold_after=0, rmse_x_mm=None),
        Job(TVF, 600, changes={200: {"ks0": 0.5, "beta": 3.0}}),
    ]


def log_service(path, run, block: int = 97) -> RerunLogger:
    """The rows in uneven blocks, each cycle's events before the block that holds it (as the
    live loop sees them: events come at once, rows batched)."""
    stream = open_recording(SinkOptions(save=str(path)), "service")
    lg = RerunLogger(stream)
    lg.record_dtype = run.rec.dtype
    lg.set_law(LawPanels("", [], []), switch=False)
    lg.log_static()
    events = list(run.events)
    for a in range(0, len(run.rec), block):
        b = min(a + block, len(run.rec))
        while events and events[0]["k"] < b:
            lg.log_event(events.pop(0))
        lg.log_rows(run.rec[a:b])
    close_recording(stream)
    return lg


def check_law_series(ents: dict, run, kind: str) -> None:
    """Every entity of every law: its values at exactly the cycles of the jobs whose law
    declares it, and an rr.Clear wherever its line must end."""
    rec = run.rec
    expected = expected_series(run, kind)
    assert expected
    for path, (want, clears) in expected.items():
        ok = np.isfinite(want).any(axis=1)
        e = ents[f"/{path}"]
        assert np.array_equal(e["cycle"], rec["cycle"][ok]), path
        np.testing.assert_array_equal(column(e, "Scalars:scalars", (want.shape[1],)), want[ok], err_msg=path)
        assert e["clears"].tolist() == clears, (path, e["clears"], clears)


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    run = service_run(script(), seed=3)
    path = tmp_path_factory.mktemp("service") / "service.rrd"
    lg = log_service(path, run)
    return run, read_rrd(path), lg, path


# ------------------------------------------------------------------------------ decoder
def test_schema_4_decodes_by_field_names_with_padding():
    dtype = service_dtype()
    schema = parse_schema(service_schema(dtype, RISE))
    assert schema.version == 4 and schema.has_gains and schema.has_jobs
    assert [d["name"] for d in schema.diagnostics] == [d["name"] for d in RISE["diagnostics"]]  # 4 of 8 rows
    assert [g["name"] for g in schema.gains] == ["alpha1", "ks", "alpha2", "beta"]  # 4 of 16 slots
    assert schema.gains[0]["unit"] == "1/s" and schema.gains[1]["unit"] == ""
    run = service_run(script()[:1], seed=1)
    dec = BatchDecoder()
    dec.set_schema(service_schema(dtype, RISE))
    rows = dec.decode(run.rec[:40].tobytes(), pack_header(4, dtype.itemsize, 40, 0, 0))
    assert rows.tobytes() == run.rec[:40].tobytes() and rows["job"].dtype == np.int32


def schema_3(n_diag: int, law: dict) -> str:
    """A schema-3 text as a publisher before issue 21 put it: `diag` only, no gains, no job."""
    from hil.data.record import BASE_FIELDS, schema_dict

    doc = schema_dict(np.dtype([*BASE_FIELDS, ("diag", np.float64, (n_diag, 3))]), law)
    doc["version"] = 3
    doc.pop("gain_names", None)
    return json.dumps(doc, default=str)


def test_schema_3_still_decodes_and_has_no_gains():
    schema = parse_schema(schema_3(4, TVF))
    assert schema.version == 3 and not schema.has_gains and not schema.has_jobs
    assert schema.gains == []  # its law declares gains, but its rows do not carry them
    assert len(schema.diagnostics) == 4


@pytest.mark.parametrize(
    "law, fragment",
    [
        (
            {**RISE, "diagnostics": [{"name": f"d{i}"} for i in range(9)]},
            "9 diagnostics declared but the 'diag' field has 8",
        ),
        ({**RISE, "gains": [{"name": "a/b"}]}, "gain names ['a/b']"),
        ({**RISE, "gains": [{"name": "kp"}, {"name": "kp"}]}, "gains repeat a name"),
        ({**RISE, "gains": {"kp": 1.0}}, "'gains' is not a list"),
        ({**RISE, "diagnostics": [{"name": "", "unit": "m"}]}, "diagnostic names ['']"),
    ],
)
def test_bad_declarations_are_refused_with_the_reason(law, fragment):
    with pytest.raises(TelemetryDecodeError) as exc:
        parse_schema(service_schema(service_dtype(), law))
    assert fragment in str(exc.value), exc.value
    with pytest.raises(TelemetryDecodeError) as exc:
        parse_law(law, service_dtype())  # a job_start event's law, checked the same way
    assert fragment in str(exc.value)


def test_gains_beyond_the_fields_slots_are_not_drawn():
    """A record keeps the first n_gains of its law's gains (hil.data.record): the others
    have no values, and no panel."""
    law = {**RISE, "gains": [{"name": f"g{i}", "unit": "1/s"} for i in range(17)]}
    assert [g["name"] for g in parse_law(law, service_dtype()).gains] == [f"g{i}" for i in range(16)]
    assert len(parse_schema(service_schema(service_dtype(n_gains=2), law)).gains) == 2


def test_a_law_that_is_not_a_declaration_is_refused():
    for law, fragment in (
        ("rise", "a law declaration is a JSON object, got str"),
        ({"name": 3}, "the law's 'name' is not a string"),
        ({"name": "x", "diagnostics": [{"unit": "m"}]}, "'diagnostics' is not a list of {name, unit, ...}"),
        ({"name": "x", "gains": [1.0]}, "'gains' is not a list of {name, unit, ...}"),
    ):
        with pytest.raises(TelemetryDecodeError) as exc:
            parse_law(law, service_dtype())
        assert fragment in str(exc.value), (law, exc.value)


def test_a_schema_3_with_fewer_diagnostics_than_rows_is_refused():
    """Before schema 4 the `diag` field held exactly the declared diagnostics: a mismatch is
    a broken schema, not padding."""
    with pytest.raises(TelemetryDecodeError, match="2 diagnostics declared but the 'diag' field has 4"):
        parse_schema(schema_3(4, {**TVF, "diagnostics": TVF["diagnostics"][:2]}))


# ------------------------------------------------------------------------------ live logger
def test_each_job_is_drawn_with_its_own_laws_panels(logged):
    run, ents, lg, _ = logged
    check_law_series(ents, run, "diag")
    check_law_series(ents, run, "gains")
    # the user's law and TVF-RISE share no path but the RISE ones: a diagnostic of the law
    # before gets no row after its job
    k_user0, k_user1 = run.spans[2]
    assert (
        ents["/diagnostics/s"]["cycle"].min() == k_user0 and ents["/diagnostics/s"]["cycle"].max() == k_user1
    )
    assert lg.law_switches == 5  # hold -> RISE -> hold -> user -> TVF (directly) -> hold
    assert lg.bad_events == 0


def test_a_live_gain_change_is_a_step_of_its_line(logged):
    run, ents, _, _ = logged
    k0, _ = run.spans[1]
    e = ents["/gains_in_force/alpha1"]
    values = column(e, "Scalars:scalars", (1,))[:, 0]
    at = {int(c): v for c, v in zip(e["cycle"], values, strict=True)}
    assert at[k0 + 399] == 360.0 and at[k0 + 400] == 400.0  # the step at the cycle it took effect
    assert set(np.unique(values)) == {
        360.0,
        400.0,
        float(TVF["gains"][0]["default"]),
    }  # TVF's own alpha1 later
    assert ents["/gains_in_force/alpha1"]["static"]["SeriesLines:names"][0] == ["alpha1 (1/s)"]
    assert ents["/gains_in_force/alpha1"]["static"]["SeriesLines:interpolation_mode"][0] == [2]  # StepAfter
    # two gains changed by one command in TVF-RISE's job: both step at once
    t0, _ = run.spans[3]
    for name, before, after in (("ks0", 0.35, 0.5), ("beta", 2.0, 3.0)):
        e = ents[f"/gains_in_force/{name}"]
        at = dict(zip(e["cycle"].tolist(), column(e, "Scalars:scalars", (1,))[:, 0], strict=True))
        assert (at[t0 + 199], at[t0 + 200]) == (before, after), name


def test_every_command_is_a_marker_and_a_log_line(logged):
    run, ents, lg, _ = logged
    commands = [e for e in run.events if e["kind"] == "command"]
    for outcome, (y, _) in bp.COMMAND_OUTCOMES.items():
        e = ents[f"/{bp.COMMAND_MARKS}/{outcome}"]
        want = [c["cycle"] for c in commands if c["outcome"] == outcome]
        assert e["cycle"].tolist() == want, outcome
        assert np.all(column(e, "Scalars:scalars", (1,)) == y)
    k0, _ = run.spans[1]
    # on the gain's own panel, at the value asked for
    marks = {
        "accepted": ("alpha1", k0 + 400, 400.0),
        "refused": ("alpha1", k0 + 500, 1e9),
        "rate_limited": ("ks", k0 + 600, 0.9),
    }
    for outcome, (name, cycle, value) in marks.items():
        e = ents[f"/gains_in_force/{name}/{outcome}"]
        assert cycle in e["cycle"].tolist(), (outcome, e["cycle"])
        i = e["cycle"].tolist().index(cycle)
        assert column(e, "Scalars:scalars", (1,))[i, 0] == value
    log = ents[f"/{bp.COMMANDS_LOG}"]
    lines = texts(log)
    refused = [t for t in lines if ": refused" in t]
    reason = "alpha1: 1e9 is out of range [0, 100000]"
    args = json.dumps({"set": {"alpha1": 1e9}})
    assert refused == [f"gains #x1-500 from carol: refused at cycle {k0 + 500}: {reason} {args}"]
    assert any(t.startswith("run #run-2 from alice: accepted at cycle") for t in lines)
    assert any(t.startswith(f"gains in force from cycle {k0 + 400}: alpha1=400.0") for t in lines)
    levels = dict(zip(lines, [lv[0] for lv in column_levels(log)], strict=True))
    assert levels[refused[0]] == "ERROR" and levels[next(t for t in lines if "rate_limited" in t)] == "WARN"
    assert lg.commands_logged == len(commands)


def column_levels(entity: dict) -> list:
    items, order = entity["TextLog:level"]
    return [items[i] for i in order]


def test_service_state_and_job_history(logged):
    run, ents, _, _ = logged
    st = ents[f"/{bp.SERVICE_STATE}"]
    codes = column(st, "Scalars:scalars", (1,))[:, 0].astype(int).tolist()
    names = [bp.SERVICE_STATES[c] for c in codes]
    # one point per change (two "holding" events in a row draw one step)
    want = ["starting", "holding", "running", "holding", "running", "running", "holding", "stopping"]
    dedup = [s for i, s in enumerate(want) if i == 0 or want[i - 1] != s]
    assert names == dedup, names
    assert st["static"]["SeriesLines:interpolation_mode"][0] == [2]
    job = ents[f"/{bp.SERVICE_JOB}"]
    jobs = column(job, "Scalars:scalars", (1,))[:, 0]
    at = dict(zip(job["cycle"].tolist(), jobs, strict=True))
    for number, (k0, _) in run.spans.items():
        assert at[k0] == number  # the step where the job starts
    jl = texts(ents[f"/{bp.JOBS_LOG}"])
    k0, k1 = run.spans[1]
    assert f"job 1 started at cycle {k0}: rise on pick_and_place, record /srv/job-1.parquet" in jl
    assert f"job 1 ended at cycle {k1}: completed, RMSE_x 0.25 mm" in jl
    assert f"job 2 ended at cycle {run.spans[2][1]}: completed, no RMSE_x" in jl
    table = ents[f"/{bp.JOBS_TABLE}"]
    last = table["TextDocument:text"][0][table["TextDocument:text"][1][-1]][0]
    rows = [r for r in last.splitlines() if r.startswith("| ") and r[2].isdigit()]
    assert rows[0] == f"| 1 | rise | pick_and_place | {k0} | {k1} | completed | 0.25 |"
    assert rows[1].startswith("| 2 | sliding_pd | pick_and_place |") and rows[1].endswith("| completed |  |")
    assert len(rows) == 3


def test_blueprint_follows_the_law_in_force(tmp_path):
    """After a job_start the blueprint's panels are the new law's: its diagnostics and one
    panel per gain in force, with units; the service's column is there."""
    run = service_run(script(), seed=4)
    path = tmp_path / "bp.rrd"
    stream = open_recording(SinkOptions(save=str(path)), "bp")
    lg = RerunLogger(stream)
    lg.record_dtype = run.rec.dtype
    lg.log_static()
    k_user = run.spans[2][0]
    for e in run.events:
        if e["k"] <= k_user:
            lg.log_event(e)
    lg.log_rows(run.rec[: k_user + 50])
    assert lg.shown.name == "sliding_pd"
    stream.send_blueprint(lg.blueprint(), make_active=True, make_default=True)
    close_recording(stream)
    views = {v["display_name"]: v for v in _views(read_blueprint(path)).values()}
    assert views["kp [N m/rad] in force"]["space_origin"] == "gains_in_force/kp"
    assert views["lam [1/s] in force"]["space_origin"] == "gains_in_force/lam"
    assert "(b) k_eff [N m s/rad] vs s [rad/s]" in views
    assert not any("alpha1" in name for name in views)  # RISE's gains are not the law in force
    assert views["Commands"]["class_identifier"] == "TextLog"
    assert views["Job history"]["class_identifier"] == "TextDocument"
    assert views[bp.service_state_title()]["space_origin"] == bp.SERVICE


def test_rows_of_a_job_whose_start_is_unknown_take_the_schemas_law(tmp_path):
    """A dashboard that joined after a job_start: the job's rows are drawn with the schema's
    law (a service re-puts it at each job) once the live loop gives up waiting."""
    run = service_run(script()[:1], seed=5)
    stream = open_recording(SinkOptions(save=str(tmp_path / "late.rrd")), "late")
    lg = RerunLogger(stream)
    lg.record_dtype = run.rec.dtype
    lg.set_law(parse_law(RISE, run.rec.dtype), switch=False)
    lg.log_static()
    k0, _ = run.spans[1]
    block = run.rec[k0 - 10 : k0 + 100]
    assert lg.first_unlabelled(block) == 10  # the hold rows are not waiting
    lg.adopt_fallback(1)
    assert lg.first_unlabelled(block) is None
    lg.log_rows(block)
    close_recording(stream)
    ents = read_rrd(tmp_path / "late.rrd")
    assert ents["/gains_in_force/alpha1"]["cycle"].tolist() == list(range(k0, k0 + 100))


def test_malformed_events_are_warnings_not_crashes(tmp_path):
    path = tmp_path / "bad.rrd"
    stream = open_recording(SinkOptions(save=str(path)), "bad")
    lg = RerunLogger(stream)
    lg.record_dtype = service_dtype()
    lg.log_static()
    bad = [
        {"kind": "job_start", "k": 5, "t_s": 0.005, "job": "one", "law": RISE},
        {
            "kind": "job_start",
            "k": 6,
            "t_s": 0.006,
            "job": 7,
            "law": {"name": "x", "gains": [{"name": "a b"}]},
        },
        {"kind": "job_start", "k": 6, "t_s": 0.006, "job": 8, "law": "rise"},
        {"kind": "job_end", "k": 7, "job": None, "rmse_x_mm": "big"},
        {"kind": "service", "k": 8, "state": {"a": 1}},
        {"kind": "command", "k": 9, "op": ["x"], "outcome": "maybe", "args": "nope", "cycle": -3},
        {
            "kind": "command",
            "k": 9,
            "op": "gains",
            "outcome": "accepted",
            "args": {"set": {"alpha1": "NaN", 3: 1}},
        },
        {"kind": "gains", "k": 10, "gains": [1, 2]},
        {"kind": "command", "k": True, "t_s": "x", "op": "gains", "outcome": "refused", "reason": "r" * 5000},
    ]
    for doc in bad:
        lg.log_event(doc)
    close_recording(stream)
    assert lg.bad_events == 7 and lg.job_laws == {}  # nothing drawn from a law it cannot read
    ents = read_rrd(path)
    jl = texts(ents[f"/{bp.JOBS_LOG}"])
    assert any("job 7: its law's declaration is unusable, not drawn: gain names ['a b']" in t for t in jl)
    assert any("job_start without a job number: one" in t for t in jl)
    assert all(len(t) <= 600 for t in texts(ents[f"/{bp.COMMANDS_LOG}"]) + texts(ents[f"/{bp.EVENTS}"]))


# ------------------------------------------------------------------------------ replay
def _write_job_records(directory, run, with_events: bool) -> list:
    """One record per job, as a service writes them (rows of the job and of the hold after
    it), in hil.data.runlog's layout of schema 4: the base columns, diag_<name>_<j> of the
    job's law, gain_<name>, job; the law in the metadata, the job's events in
    job-N.events.jsonl. TODO(issue 21): write them with hil.data.runlog.RunLog once merged."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hil.data.record import schema_dict
    from hil.data.runlog import META_KEY, RUN_FORMAT, RUN_FORMAT_VERSION, _base_columns

    paths = []
    jobs = sorted(run.spans)
    for idx, job in enumerate(jobs):
        k0 = run.spans[job][0] if idx else 0
        k1 = run.spans[jobs[idx + 1]][0] if idx + 1 < len(jobs) else len(run.rec)
        rows = run.rec[k0:k1]
        law = run.laws[job]
        cols = {}
        for col, name, i in _base_columns():
            cols[col] = np.ascontiguousarray(rows[name] if i is None else rows[name][:, i])
        for r, d in enumerate(law["diagnostics"]):
            for j in range(3):
                cols[f"diag_{d['name']}_{j}"] = np.ascontiguousarray(rows["diag"][:, r, j])
        for r, g in enumerate(law["gains"]):
            cols[f"gain_{g['name']}"] = np.ascontiguousarray(rows["gains"][:, r])
        cols["job"] = rows["job"]
        doc = schema_dict(service_dtype(), law)
        doc["version"] = 4
        doc["gain_names"] = [g["name"] for g in law["gains"]]  # as hil.data.record writes it
        meta = {
            "format": RUN_FORMAT, "run_format_version": RUN_FORMAT_VERSION, "record_schema_version": 4,
            "record_dtype": doc, "law": {k: v for k, v in law.items() if k != "diagnostics"},
            "run_id": f"job-{job}", "end_reason": "completed", "n_cycles": len(rows),
            "summary": {"rmse_x_mm": 0.1 * job}, "config": {"trajectory": {"kind": "waypoints"}},
        }  # fmt: skip
        table = pa.table(cols).replace_schema_metadata({META_KEY: json.dumps(meta, default=str).encode()})
        p = directory / f"job-{job}.parquet"
        if with_events:  # the record's events file, RUN.events.jsonl, and a torn last line
            lines = [json.dumps(e) for e in run.events if k0 <= e["k"] < k1]
            (directory / f"job-{job}.events.jsonl").write_text("\n".join(lines) + '\n{"kind": "comm')
        pq.write_table(table, p)
        paths.append(p)
    return paths


@pytest.mark.parametrize("with_events", [True, False], ids=["events-kept", "no-events"])
def test_replay_of_a_services_records_in_cycle_order(tmp_path, capsys, with_events):
    run = service_run(script(), seed=6)
    d = tmp_path / "out"
    d.mkdir()
    paths = _write_job_records(d, run, with_events)
    loaded = load_run(d)  # the directory: a service's records
    assert [p.path for p in loaded.parts] == [str(p) for p in paths]  # by first cycle
    assert [g["name"] for g in loaded.parts[0].gains] == ["alpha1", "ks", "alpha2", "beta"]
    out = tmp_path / "replay.rrd"
    assert hil_main(["dashboard", "--replay", str(d), "--save", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["rows"] == len(run.rec) and summary["jobs"] == 3
    assert summary["commands"] == (sum(e["kind"] == "command" for e in run.events) if with_events else 0)
    ents = read_rrd(out)
    check_law_series(ents, run, "diag")
    check_law_series(ents, run, "gains")
    jl = texts(ents[f"/{bp.JOBS_LOG}"])
    k0, k1 = run.spans[1]
    if with_events:
        assert f"job 1 ended at cycle {k1}: completed, RMSE_x 0.25 mm" in jl
        assert ents[f"/{bp.COMMAND_MARKS}/refused"]["cycle"].tolist() == [k0 + 500]
    else:  # from the rows and the metadata
        assert f"job 1 started at cycle {k0}: rise on waypoints, record {paths[0]}" in jl
        assert f"job 2 ended at cycle {run.spans[2][1]}: completed, RMSE_x 0.2 mm" in jl
    # the blueprint shows every law's panels
    names = {v["display_name"] for v in _views(read_blueprint(out)).values()}
    assert {"alpha1 [1/s] in force", "kp [N m/rad] in force", "ks0 in force", "Job history"} <= names


def test_records_that_overlap_are_not_one_service(tmp_path):
    run = service_run(script()[:2], seed=7)
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    pa_ = _write_job_records(a, run, False)
    pb_ = _write_job_records(b, run, False)
    with pytest.raises(ReplayError, match=r"overlaps .* not the records of one service"):
        load_service([*pa_, pb_[0]])
    with pytest.raises(ReplayError, match="no record"):
        load_service([])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert hil_main(["dashboard", "--replay", str(empty), "--save", str(tmp_path / "x.rrd")]) == 2


def test_a_single_schema_4_record_replays_with_its_gains(tmp_path):
    run = service_run(script()[:1], seed=8)
    (path,) = _write_job_records(tmp_path, run, True)
    loaded = load_run(path)
    assert loaded.reader in ("dashboards.replay", "hil.data.runlog")  # the latter once it reads schema 4
    assert "gains" in loaded.records.dtype.names and "job" in loaded.records.dtype.names
    out = tmp_path / "one.rrd"
    stream = open_recording(SinkOptions(save=str(out)), "one", diagnostics=loaded.diagnostics)
    summary = replay(path, RerunLogger(stream), loaded=loaded)
    close_recording(stream)
    assert summary["gains"] == ["alpha1", "ks", "alpha2", "beta"] and summary["jobs"] == 1
    check_law_series(read_rrd(out), run, "gains")
