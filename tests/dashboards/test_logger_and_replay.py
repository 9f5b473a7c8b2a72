"""RerunLogger, blueprint, replay and CLI checks: real Rerun recordings read back."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from dashboards import blueprint as bp
from dashboards.replay import derived_events, load_run, read_parquet_records
from dashboards.rerun_dashboard import RerunLogger, SinkOptions, close_recording, open_recording
from hil.cli import main as hil_main
from hil.data.record import CYCLE_DTYPE
from hil.robot.model import DeltaParams, base_joint_positions, elbow_positions, plate_joint_positions
from tests.dashboards.helpers import column, read_rrd, synthetic_run, texts

pytestmark = pytest.mark.timeout(120)
N = 1234  # not a multiple of the 20-cycle pose step or of a flush


def check_recording(ents: dict, rec: np.ndarray, pose_every: int = 20) -> None:
    """Every data entity of the blueprint holds exactly the rows of `rec`, converted."""
    cyc = rec["cycle"]
    for path in (*bp.TIME_SERIES, *bp.SCATTERS, *bp.PATHS):
        assert f"/{path}" in ents, f"entity {path} missing from the recording"
    for path in bp.TIME_SERIES:
        if path == bp.TAU_LIMIT:
            continue
        assert np.array_equal(ents[f"/{path}"]["cycle"], cyc), f"{path}: cycles differ (gap?)"
    expect = {
        bp.JOINT_ERRORS: np.degrees(rec["e1"]),
        bp.CART_ERRORS: rec["e_x"] * 1e3,
        bp.TAU_CMD: rec["tau_cmd_nm"],
        bp.TAU_APPLIED: rec["tau_applied_nm"],
        bp.GAIN_KS: rec["gain_ks"],
        bp.GAIN_ALPHA: rec["gain_alpha"],
        bp.TIMING: np.column_stack([rec["period_s"], rec["lateness_s"], rec["compute_s"]]) * 1e3,
    }
    for path, want in expect.items():
        got = column(ents[f"/{path}"], "Scalars:scalars", (3,))
        np.testing.assert_array_equal(got, want, err_msg=path)
    lim = column(ents[f"/{bp.TAU_LIMIT}"], "Scalars:scalars", (2,))
    assert np.all(lim == [23.0, -23.0])
    assert ents[f"/{bp.TAU_LIMIT}"]["cycle"].min() == cyc[0]
    assert ents[f"/{bp.TAU_LIMIT}"]["cycle"].max() == cyc[-1]
    # time line t equals the record's t_s (ns)
    t_ns = ents[f"/{bp.JOINT_ERRORS}"]["t_ns"]
    assert np.all(np.abs(t_ns - rec["t_s"] * 1e9) <= 1)
    # scatter: (argument, gain) per joint, float32 positions
    for path, a, g in ((bp.KS_VS_E2, "e2", "gain_ks"), (bp.ALPHA_VS_INT, "int_e2", "gain_alpha")):
        e = ents[f"/{path}"]
        assert np.array_equal(e["cycle"], cyc)
        got = column(e, "Points2D:positions", (3, 2), np.float32)
        want = np.stack([rec[a], rec[g]], axis=-1).astype(np.float32)
        np.testing.assert_array_equal(got, want, err_msg=path)
    for path, f in ((bp.PATH_DESIRED, "x_d"), (bp.PATH_ACTUAL, "x")):
        e = ents[f"/{path}"]
        assert np.array_equal(e["cycle"], cyc)
        got = column(e, "Points3D:positions", (3,), np.float32)
        np.testing.assert_array_equal(got, rec[f].astype(np.float32), err_msg=path)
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
    rec = synthetic_run(N)
    path = tmp_path / "direct.rrd"
    stream = open_recording(SinkOptions(save=str(path)), "test")
    lg = RerunLogger(stream)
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
    b = bp.build_blueprint()
    assert b is not None
    assert len(set(bp.ALL_ENTITIES)) == len(bp.ALL_ENTITIES)
    assert set(bp.DATA_ENTITIES) <= set(bp.ALL_ENTITIES)


def test_derived_events():
    rec = synthetic_run(200)
    ev = derived_events(rec)
    kinds = [(e["kind"], e["k"]) for e in ev]
    assert ("state", 0) in kinds and ("state", 180) in kinds
    assert ("safety", 66) in kinds and ("safety", 71) in kinds
    assert ("overrun", 100) in kinds
    st = [e for e in ev if e["kind"] == "state"]
    assert [e["state"] for e in st] == ["track", "hold"]


def _write_runlog(tmp_path, rec) -> str:
    from hil.data.runlog import RunLog

    log = RunLog.create(tmp_path, "run-test", n_max=len(rec) + 10, metadata={"note": "test"})
    for r in rec:
        log.append(r)
    return str(log.finalize("completed", {}))


def test_replay_through_the_cli(tmp_path, capsys):
    rec = synthetic_run(N, seed=3)
    run = _write_runlog(tmp_path, rec)
    back, meta, reader = load_run(run)
    assert reader == "hil.data.runlog" and back.tobytes() == rec.tobytes() and meta["run_id"] == "run-test"
    out = tmp_path / "replay.rrd"
    assert hil_main(["dashboard", "--replay", run, "--save", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["rows"] == N and summary["reader"] == "hil.data.runlog"
    ents = read_rrd(out)
    check_recording(ents, rec)
    lines = texts(ents[f"/{bp.EVENTS}"])
    assert lines[0] == 'state: {"state"="track"}'
    assert any(t.startswith("overrun") for t in lines)
    assert any(t.startswith("safety") for t in lines)
    assert "run-test" in ents["/events/run"]["static"]["TextLog:text"][0][0]


def test_own_reader_matches_the_documented_layout(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    rec = synthetic_run(300, seed=5)
    cols = {}
    for name in CYCLE_DTYPE.names:
        if CYCLE_DTYPE[name].shape == ():
            cols[name] = rec[name]
        else:
            for i in range(3):
                cols[f"{name}_{i}"] = np.ascontiguousarray(rec[name][:, i])
    path = tmp_path / "foreign.parquet"
    pq.write_table(pa.table(cols), path)  # no run metadata: another tool's export
    back, meta = read_parquet_records(path)
    assert back.tobytes() == rec.tobytes() and meta == {}
    back2, _, reader = load_run(path)  # hil.data.runlog refuses it; our reader takes it
    assert reader == "dashboards.replay" and back2.tobytes() == rec.tobytes()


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
