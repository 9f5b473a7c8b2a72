"""Tuning trials as jobs of a live rig over its real control plane (issue 19, point 4): a
`hil serve` process in lockstep (embedded emulator behind CANopen on a virtual bus), commanded
by `hil.rig.serve_trials.ServeEvaluator` through Zenoh and the relay: each trial's result is
the service's score of that job's record; a diverging trial is aborted by its guard and the rig
goes on; a safety stop restarts a rig the tuner owns and ends a tune of a rig it only commands;
`hil tune` runs its whole procedure on such a rig."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.data import metrics, runlog
from hil.data.record import RUN_STATE_TRACK
from hil.ports import free_tcp_port
from hil.rig import rigconfig
from hil.rig.serve_trials import ServeEvaluator, ServeTarget, ServeTrialError
from hil.science import fair
from hil.science.tune import TuneError, TuneOptions, table2_gains, tune

CASE = {"accel_g": 7.5, "payload_kg": 0.225, "z_m": -0.40}
BAD_RISE = {**table2_gains("rise"), "alpha1": 20.0, "ks": 0.01}


def serve_config(tmp_path: Path) -> Path:
    return fair.rig_case_config(CASE, tmp_path / "serve.toml", 1, serve_port=free_tcp_port())


def test_trials_are_jobs_scored_from_their_records_and_a_bad_one_is_aborted(tmp_path: Path) -> None:
    ev = ServeEvaluator(ServeTarget(config=str(serve_config(tmp_path))), tmp_path / "ev")
    try:
        good = ev("rise", table2_gains("rise"))
        bad = ev("rise", BAD_RISE)
        again = ev("tvf_rise", table2_gains("tvf_rise"))
        unknown = ev("no_such_law", {})
    finally:
        ev.close()
    assert ev.proc.returncode == 0 and ev.restarts == 0  # shut down, never stopped
    assert not good["failed"] and not again["failed"]
    assert bad["failed"] and bad["reason"].startswith("aborted by its guard: tracking error"), bad
    assert unknown["failed"] and "no_such_law" in unknown["reason"]
    # the result of the first trial is the score of the first job's record
    jobs = {}
    for p in (tmp_path / "ev" / "serve-0").glob("*.parquet"):
        rows, meta = runlog.read_run(p)
        if meta.get("metadata", {}).get("job"):
            jobs[meta["metadata"]["job"]] = rows
    assert sorted(jobs) == [1, 2, 3]  # the unknown law was refused before a record was made
    # the trial after the aborted one started once the hold law had the robot at rest
    assert abs(jobs[3]["qd"][0]).max() <= ServeTarget.at_rest_rad_s < abs(jobs[2]["qd"][-1]).max()
    track = jobs[1][jobs[1]["run_state"] == RUN_STATE_TRACK]
    limit = rigconfig.load(tmp_path / "serve.toml").robot.torque_limit_nm
    assert good["rmse_x_mm"] == pytest.approx(
        metrics.tracking_indices(track, limit, 1e-3)["rmse_x_mm"], rel=1e-12
    )


def test_a_safety_stop_restarts_an_owned_rig_and_ends_a_commanded_one(tmp_path: Path) -> None:
    cfg = serve_config(tmp_path)
    ev = ServeEvaluator(ServeTarget(config=str(cfg), guard=None), tmp_path / "own")
    try:
        stopped = ev("rise", BAD_RISE)  # no guard: the supervisor's tracking error limit stops it
        after = ev("rise", table2_gains("rise"))
        # a stop before a trial begins (here an operator's estop between two trials) is not the
        # trial's: the rig is started again and the trial runs
        assert ev.client.estop()["ok"]
        retried = ev("rise", table2_gains("rise"))
    finally:
        ev.close()
    assert stopped["failed"] and stopped["reason"].startswith("supervisor:"), stopped
    assert not after["failed"] and not retried["failed"], retried
    assert ev.restarts == 2 and ev.trials == 3

    c = rigconfig.load(cfg)
    out = tmp_path / "theirs"
    log = open(tmp_path / "theirs.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "serve", "--config", str(cfg), "--out", str(out)],
        stdout=log,
        stderr=log,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                ev = ServeEvaluator(
                    ServeTarget(rig=c.rig.name, connect=c.telemetry.listen[0], guard=None), tmp_path / "cmd"
                )
                break
            except ServeTrialError:
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.2)
        with pytest.raises(ServeTrialError, match="stopped during a trial"):
            ev("rise", BAD_RISE)
        ev.close()
        assert proc.wait(timeout=60) != 0  # the service ended with the stop's exit code
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()


def test_hil_tune_runs_its_procedure_on_a_live_rig(tmp_path: Path) -> None:
    cfg = serve_config(tmp_path)
    opts = TuneOptions("rise", scenario="case", trials=6, serve=ServeTarget(config=str(cfg)), batch=2)
    doc = tune(opts, tmp_path / "t", progress=False, figures=False)
    assert doc["trials"] == 6 and doc["scenario"] == f"serve-config:{cfg}"
    assert doc["serve"]["trials"] == 7 and doc["serve"]["rig_restarts"] == 0  # + the baseline
    assert doc["best"] is not None and doc["best"]["rmse_x_mm"] > 0
    on_disk = json.loads((tmp_path / "t" / "tune.json").read_text())
    assert on_disk["best"] == json.loads(json.dumps(doc["best"]))
    with pytest.raises(TuneError, match="one at a time"):
        tune(opts, tmp_path / "t2", workers=2, progress=False, figures=False)
    with pytest.raises(TuneError, match="not both"):
        TuneOptions("rise", config=str(cfg), serve=ServeTarget(config=str(cfg)))


def test_serve_targets_are_validated(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="running rig"):
        ServeTarget()
    with pytest.raises(ValueError, match="running rig"):
        ServeTarget(rig="a", config="b.toml")
    with pytest.raises(ValueError, match="cycles"):
        ServeTarget(rig="a", cycles=0)
    with pytest.raises(ValueError, match="guard"):
        ServeTarget(rig="a", guard={"tracking_error_rad": -1.0})
    off = fair.rig_case_config(CASE, tmp_path / "off.toml", 1)  # telemetry (and control) off
    with pytest.raises(ValueError, match="control"):
        ServeEvaluator(ServeTarget(config=str(off)), tmp_path / "x")
    with pytest.raises(ServeTrialError, match="does not answer"):
        ServeEvaluator(ServeTarget(rig="nobody", connect=f"tcp/127.0.0.1:{free_tcp_port()}"), tmp_path / "y")
