"""RerunLogger, blueprint, replay and CLI checks: real Rerun recordings read back."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from dashboards import blueprint as bp
from dashboards.replay import derived_events, load_run, read_parquet_records
from dashboards.rerun_dashboard import RerunLogger, SinkOptions, close_recording, open_recording
from hil.cli import main as hil_main
from hil.robot.model import DeltaParams, base_joint_positions, elbow_positions, plate_joint_positions
from tests.dashboards.helpers import LAW, column, read_rrd, synthetic_run, texts

pytestmark = pytest.mark.timeout(120)
N = 1234  # not a multiple of the 20-cycle pose step or of a flush


def finite_rows(values: np.ndarray) -> np.ndarray:
    """Rows (of (n, m) values) with a finite value: the ones the dashboard sends."""
    return np.isfinite(values.reshape(len(values), -1)).any(axis=1)


def check_series(ents: dict, path: str, rec: np.ndarray, want: np.ndarray) -> None:
    """The time series `path` holds the rows of `want` that have a value, and only those, at
    their cycles and times; an rr.Clear where each stretch without a value starts."""
    ok = finite_rows(want)
    e = ents[f"/{path}"]
    assert np.array_equal(e["cycle"], rec["cycle"][ok]), (
        f"{path}: cycles differ (gap, or rows without a value)"
    )
    got = column(e, "Scalars:scalars", (want.shape[1],)) if ok.any() else np.zeros((0, want.shape[1]))
    np.testing.assert_array_equal(got, want[ok], err_msg=path)
    assert np.all(np.isfinite(got).any(axis=1)), f"{path}: a row without a value was sent"
    starts = rec["cycle"][~ok & np.concatenate([[False], ok[:-1]])]
    assert e["clears"].tolist() == starts.tolist(), f"{path}: clears at {e['clears']}, gaps start at {starts}"


def check_recording(
    ents: dict, rec: np.ndarray, diagnostics: list | None = None, pose_every: int = 20
) -> None:
    """Every data entity of the blueprint holds exactly the rows of `rec`, converted, where
    they have a value; one entity per declared diagnostic (LAW's by default)."""
    diagnostics = LAW["diagnostics"] if diagnostics is None else diagnostics
    panels = bp.diagnostic_panels(diagnostics)
    cyc = rec["cycle"]
    for path in (*bp.TIME_SERIES, *bp.PATHS, *(e for p in panels for e in p.entities)):
        assert f"/{path}" in ents, f"entity {path} missing from the recording"
    expect = {
        bp.JOINT_ERRORS: np.degrees(rec["e1"]),
        bp.CART_ERRORS: rec["e_x"] * 1e3,
        bp.TAU_CMD: rec["tau_cmd_nm"],
        bp.TAU_APPLIED: rec["tau_applied_nm"],
        bp.TIMING: np.column_stack([rec["period_s"], rec["lateness_s"], rec["compute_s"]]) * 1e3,
    }
    for p in panels:
        expect[p.path] = rec["diag"][:, p.index]
    for path, want in expect.items():
        check_series(ents, path, rec, want)
    lim = column(ents[f"/{bp.TAU_LIMIT}"], "Scalars:scalars", (2,))
    assert np.all(lim == [23.0, -23.0])
    assert ents[f"/{bp.TAU_LIMIT}"]["cycle"].min() == cyc[0]
    assert ents[f"/{bp.TAU_LIMIT}"]["cycle"].max() == cyc[-1]
    # time line t equals the record's t_s (ns)
    t_ns = ents[f"/{bp.TAU_CMD}"]["t_ns"]
    assert np.all(np.abs(t_ns - rec["t_s"] * 1e9) <= 1)
    # scatter (panel b): (argument, value) per joint, float32 positions, where both have one
    for p in panels:
        if not p.scatter_path:
            continue
        pts = np.stack([rec["diag"][:, p.against_index], rec["diag"][:, p.index]], axis=-1)
        ok = np.isfinite(pts.reshape(len(rec), -1)).all(axis=1)
        e = ents[f"/{p.scatter_path}"]
        assert np.array_equal(e["cycle"], cyc[ok]), p.scatter_path
        got = column(e, "Points2D:positions", (3, 2), np.float32)
        np.testing.assert_array_equal(got, pts[ok].astype(np.float32), err_msg=p.scatter_path)
    for path, f in ((bp.PATH_DESIRED, "x_d"), (bp.PATH_ACTUAL, "x")):
        e = ents[f"/{path}"]
        ok = np.isfinite(rec[f]).all(axis=1)
        assert np.array_equal(e["cycle"], cyc[ok])
        got = column(e, "Points3D:positions", (3,), np.float32)
        np.testing.assert_array_equal(got, rec[f][ok].astype(np.float32), err_msg=path)
    # the robot every pose_every cycles, built from hil.robot.model's geometry helpers
    sel = rec[cyc % pose_every == 0]
    p = DeltaParams()
    b = base_joint_positions(p)
    arms = column(ents[f"/{bp.ROBOT_ARMS}"], "LineStrips3D:strips", (3, 2, 3), np.float32)
    fore = column(ents[f"/{bp.ROBOT_FOREARMS}"], "LineStrips3D:strips", (3, 2, 3), np.float32)
    plate = column(ents[f"/{bp.ROBOT_PLATE}"], "LineStrips3D:strips", (1, 4, 3), np.float32)
    assert np.array_equal(ents[f"/{bp.ROBOT_ARMS}"]["cycle"], sel["cycle"])
    assert len(arms) == len(fore) == len(plate) == len(sel)
    for j in range(len(sel)):
        el = elbow_positions(p, sel["q"][j])
        pj = plate_joint_positions(p, sel["x"][j])
        np.testing.assert_array_equal(arms[j], np.stack([b, el], 1).astype(np.float32))
        np.testing.assert_array_equal(fore[j], np.stack([el, pj], 1).astype(np.float32))
        np.testing.assert_array_equal(plate[j][0], np.vstack([pj, pj[:1]]).astype(np.float32))
        # the forearms keep their length: the drawing is a consistent Delta
        assert np.allclose(np.linalg.norm(el - pj, axis=1), p.forearm_length_m, atol=1e-6)
    assert f"/{bp.ROBOT_BASE}" in ents and ents[f"/{bp.ROBOT_BASE}"]["static"]


def test_logger_writes_every_blueprint_entity(tmp_path):
    rec = synthetic_run(N, idle=60)
    path = tmp_path / "direct.rrd"
    stream = open_recording(SinkOptions(save=str(path)), "test", diagnostics=LAW["diagnostics"])
    lg = RerunLogger(stream, diagnostics=LAW["diagnostics"])
    lg.log_static()
    lg.log_pose_styles()
    for i in range(0, N, 97):  # uneven blocks, as flushes of a live stream are
        lg.log_rows(rec[i : i + 97])
    lg.log_event({"kind": "safety", "k": 400, "t_s": 0.4, "reason": "torque_limit", "joint": 2})
    close_recording(stream)
    ents = read_rrd(path)
    check_recording(ents, rec)
    ev = ents[f"/{bp.EVENTS}"]
    assert texts(ev) == ['safety: {"reason"="torque_limit", "joint"=2}']
    assert ev["cycle"].tolist() == [400]
    assert ev["TextLog:level"][0] == [["WARN"]]
    from rerun.chunk import RrdReader

    assert RrdReader(str(path)).blueprints(), "the blueprint is not in the .rrd"


def test_blueprint_builds_and_names_all_entities():
    for diagnostics in ([], LAW["diagnostics"]):
        assert bp.build_blueprint(diagnostics) is not None
    assert len(set(bp.ALL_ENTITIES)) == len(bp.ALL_ENTITIES)
    assert set(bp.DATA_ENTITIES) <= set(bp.ALL_ENTITIES)
    panels = bp.diagnostic_panels(LAW["diagnostics"])
    paths = [e for p in panels for e in p.entities]
    assert len(set(paths)) == len(paths) and not set(paths) & set(bp.ALL_ENTITIES)


def test_panels_are_derived_from_the_declaration_alone():
    """One panel per declared diagnostic, whatever its name: the time series in the gains
    group for a gain, the unit in the panel's name, panel (b) for one drawn against another."""
    decl = [
        {"name": "zeta", "unit": "m", "help": "", "role": "signal", "against": ""},
        {"name": "kappa", "unit": "N/m", "help": "a gain", "role": "gain", "against": "zeta"},
        {"name": "omega", "unit": "", "help": "", "role": "gain", "against": ""},
    ]
    panels = bp.diagnostic_panels(decl)
    assert [(p.index, p.path) for p in panels] == [
        (0, "diagnostics/zeta"),
        (1, "gains/kappa"),
        (2, "gains/omega"),
    ]
    assert [p.title for p in panels] == ["zeta [m] vs time", "(a) kappa [N/m] vs time", "omega vs time"]
    k = panels[1]
    assert (k.against_index, k.scatter_path) == (0, "versus/kappa_vs_zeta/points")
    assert k.scatter_title == "(b) kappa [N/m] vs zeta [m]"
    assert not panels[0].scatter_path and not panels[2].scatter_path
    # the dashboard's modules know no law: no built-in law's name, no diagnostic's
    import hil.control.laws.registry as registry

    names = set(registry.BUILTIN_LAWS) | {"tvfrise", "TVF", "RISE"}
    for spec in registry.BUILTIN_LAWS:
        names |= {s.name for s in registry.find_law(spec)[0].diagnostics}
    names.add("tau_ff")  # the feedforward wrapper's
    for src in sorted(Path(bp.__file__).parent.glob("*.py")):
        text = src.read_text()
        for name in names:
            assert not re.search(rf"\b{name}\b", text), f"{src.name} knows {name!r}"


def test_derived_events():
    rec = synthetic_run(200)
    ev = derived_events(rec)
    kinds = [(e["kind"], e["k"]) for e in ev]
    assert ("state", 0) in kinds and ("state", 180) in kinds
    assert ("safety", 66) in kinds and ("safety", 71) in kinds
    assert ("overrun", 100) in kinds
    st = [e for e in ev if e["kind"] == "state"]
    assert [e["state"] for e in st] == ["track", "hold"]


def _write_runlog(tmp_path, rec, law: dict | None = None) -> str:
    from hil.data.runlog import RunLog

    law = LAW if law is None else law
    log = RunLog.create(tmp_path, "run-test", n_max=len(rec) + 10, metadata={"note": "test"}, law=law)
    for r in rec:
        log.append(r)
    return str(log.finalize("completed", {}))


def test_replay_through_the_cli(tmp_path, capsys):
    rec = synthetic_run(N, seed=3, idle=50)
    run = _write_runlog(tmp_path, rec)
    loaded = load_run(run)
    back, meta, reader, diagnostics = loaded.records, loaded.meta, loaded.reader, loaded.diagnostics
    assert reader == "hil.data.runlog" and back.tobytes() == rec.tobytes() and meta["run_id"] == "run-test"
    assert diagnostics == LAW["diagnostics"]
    assert [g["name"] for g in loaded.gains] == [g["name"] for g in LAW["gains"]]  # schema 4
    out = tmp_path / "replay.rrd"
    assert hil_main(["dashboard", "--replay", run, "--save", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["rows"] == N and summary["reader"] == "hil.data.runlog"
    assert summary["diagnostics"] == [d["name"] for d in LAW["diagnostics"]]
    ents = read_rrd(out)
    check_recording(ents, rec)
    lines = texts(ents[f"/{bp.EVENTS}"])
    assert lines[0] == 'state: {"state"="enable"}'
    assert any(t.startswith("overrun") for t in lines)
    assert any(t.startswith("safety") for t in lines)
    info = ents["/events/run"]["static"]["TextLog:text"][0][0]
    assert "run-test" in info and LAW["name"] in info


def test_own_reader_matches_the_documented_layout(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    rec = synthetic_run(300, seed=5)
    names = [d["name"] for d in LAW["diagnostics"]]
    cols, fields = {}, []
    for name in rec.dtype.names:
        if name == "diag":
            for i, d in enumerate(LAW["diagnostics"]):
                for j in range(3):
                    cols[f"diag_{d['name']}_{j}"] = np.ascontiguousarray(rec["diag"][:, i, j])
                    fields.append(
                        pa.field(f"diag_{d['name']}_{j}", pa.float64(), metadata={"unit": d["unit"]})
                    )
        elif name == "gains":  # schema 4: a column per gain in force, gain_<name>
            for i, g in enumerate(LAW["gains"]):
                cols[f"gain_{g['name']}"] = np.ascontiguousarray(rec["gains"][:, i])
                fields.append(pa.field(f"gain_{g['name']}", pa.float64()))
        elif rec.dtype[name].shape == ():
            cols[name] = rec[name]
            fields.append(pa.field(name, pa.from_numpy_dtype(rec.dtype[name])))
        else:
            for i in range(3):
                cols[f"{name}_{i}"] = np.ascontiguousarray(rec[name][:, i])
                fields.append(pa.field(f"{name}_{i}", pa.from_numpy_dtype(rec.dtype[name].base)))
    path = tmp_path / "foreign.parquet"
    pq.write_table(pa.table(cols, schema=pa.schema(fields)), path)  # no run metadata: another tool's export
    back, meta, diagnostics = read_parquet_records(path)
    assert back.tobytes() == rec.tobytes() and meta == {}
    assert [d["name"] for d in diagnostics] == names  # from the diag_<name>_<j> columns ...
    assert [d["unit"] for d in diagnostics] == [d["unit"] for d in LAW["diagnostics"]]  # ... and their units
    loaded = load_run(path)  # hil.data.runlog refuses it; our reader takes it
    assert loaded.reader == "dashboards.replay" and loaded.records.tobytes() == rec.tobytes()


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["dashboard", "--replay", "/nonexistent/run.parquet", "--save", "{tmp}/x.rrd"], "no such"),
        (["dashboard", "--replay", "{tmp}/notparquet.parquet", "--save", "{tmp}/x.rrd"], "Parquet"),
        (["dashboard", "--connect", "rerun+http://10.1.2.3:9876/proxy"], "not a loopback"),
        (["dashboard", "--connect", "http://127.0.0.1:9876"], "expected rerun+http"),
        (["dashboard", "--rig", "a/b", "--save", "{tmp}/x.rrd"], "rig name"),
        (["dashboard", "--connect-zenoh", "tcp/0.0.0.0:7448", "--save", "{tmp}/x.rrd"], "every interface"),
        (["dashboard", "--duration", "-1", "--save", "{tmp}/x.rrd"], "--duration"),
        (["dashboard", "--duration", "1"], "no sink"),
        (["router", "--listen", "tcp/0.0.0.0:7447"], "every interface"),
        (["router", "--listen", "tcp/192.168.3.4:7447"], "not a loopback"),
    ],
)
def test_cli_errors(tmp_path, capsys, argv, fragment):
    (tmp_path / "notparquet.parquet").write_text("hello")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert "PYTEST_CURRENT_TEST" in os.environ  # the no-sink case must never spawn a viewer
    assert hil_main(argv) == 2
    err = capsys.readouterr().err
    assert fragment in err, err


def test_a_schema_2_record_replays_its_gains_only_where_the_law_ran(tmp_path, capsys):
    """Records of schema version 2 held the RISE laws' diagnostics as fields of their own, with
    0 where no law ran: the replay draws them from the declaration runlog gives them, and not
    on those rows (the K_s+1 = 0 after tracking of the issue)."""
    import pyarrow.parquet as pq

    rec = synthetic_run(N, seed=8, idle=80)
    v3 = _write_runlog(tmp_path, rec)
    table = pq.read_table(v3)
    meta = json.loads(table.schema.metadata[b"delta_hil.run"])
    meta["record_schema_version"] = 2
    del meta["record_dtype"]
    legacy = table.rename_columns([c.removeprefix("diag_") for c in table.column_names])
    for c in legacy.column_names:  # a schema-2 record has 0, not NaN, where no law ran
        if c.split("_")[0] in ("e2", "int", "gain"):
            col = legacy.column(c).to_numpy().copy()
            col[np.isnan(col)] = 0.0
            legacy = legacy.set_column(legacy.column_names.index(c), c, [col])
    v2 = tmp_path / "v2.parquet"
    pq.write_table(legacy.replace_schema_metadata({b"delta_hil.run": json.dumps(meta).encode()}), v2)
    loaded = load_run(v2)
    assert [d["name"] for d in loaded.diagnostics] == [d["name"] for d in LAW["diagnostics"]]
    np.testing.assert_array_equal(loaded.records["diag"], rec["diag"])  # NaN again where no law ran
    out = tmp_path / "v2.rrd"
    assert hil_main(["dashboard", "--replay", str(v2), "--save", str(out), "--quiet"]) == 0
    check_recording(read_rrd(out), rec, loaded.diagnostics)
