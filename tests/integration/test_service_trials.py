"""A live rig as a tuning rig (issue 19, point 4): a job's guard ends a diverging trial to the
hold law instead of a safety stop, every job is scored by the service from its own record (the
same indices as the direct loop's), and a lockstep service starts a job at the boundary of its
command. In lockstep over CAN against the emulator, from [[schedule]] entries."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.control.service import CommandError, JobGuard, parse_command
from hil.data import metrics, runlog
from hil.data.record import RUN_STATE_TRACK
from hil.rig import rigconfig
from hil.rig import runner as rig

BAD_RISE = {"alpha1": 20.0, "ks": 0.01}  # far too soft at 7.5 G: the error grows past 0.1 rad
FAST = {"accel_g": 7.5, "z_m": -0.40}


def config(vchannel: str, schedule: list[dict]) -> rigconfig.RigConfig:
    return rigconfig.build(
        {
            "loop": {"mode": "lockstep", "settle_s": 0.2, "hold_s": 0.1},
            "can": {"interface": "virtual", "channel": vchannel},
            "trajectory": {"cycles": 1},
            "telemetry": {"enabled": False},
            "schedule": schedule,
        }
    )


def serve(cfg, out: Path):
    loops = []
    outcome = rig.run_rig(
        cfg, out_dir=out, run_id="t", log=lambda s: None, install_signals=False, serving=True,
        on_loop=loops.append,
    )  # fmt: skip
    events = []
    for p in sorted(out.glob("*.events.jsonl")):
        events += [json.loads(line) for line in p.read_text().splitlines()]
    return outcome, events, loops[0].service


def job_record(out: Path, job: int) -> np.ndarray:
    (path,) = [
        p for p in out.glob("*.parquet") if runlog.read_run(p)[1].get("metadata", {}).get("job") == job
    ]
    return runlog.read_run(path)[0]


def test_a_guard_ends_a_diverging_trial_to_the_hold_law_and_the_next_one_runs(vchannel, tmp_path):
    guard = {"tracking_error_rad": 0.05}
    schedule = [
        {
            "at_cycle": 100,
            "op": "run",
            "controller": "rise",
            "gains": BAD_RISE,
            "trajectory": FAST,
            "guard": guard,
        },
        {"at_cycle": 2500, "op": "run", "controller": "rise", "trajectory": FAST, "guard": guard},
        {"at_cycle": 5000, "op": "shutdown"},
    ]
    outcome, events, svc = serve(config(vchannel, schedule), tmp_path)
    assert outcome.result.exit_code == 0, outcome.result.end_reason  # no safety stop
    ends = {e["job"]: e["end_reason"] for e in events if e["kind"] == "job_end"}
    assert ends[1].startswith("aborted by its guard: tracking error") and "> 0.05" in ends[1], ends[1]
    assert ends[2] == "completed"
    # each job scored from its own record, with the tune's indices
    results = {e["job"]: e["result"] for e in events if e["kind"] == "job_result"}
    assert set(results) == {1, 2}
    rows = job_record(tmp_path, 2)
    track = rows[rows["run_state"] == RUN_STATE_TRACK]
    want = metrics.tracking_indices(track, cfg_limit(), 1e-3)
    for key in ("rmse_x_mm", "energy_nm", "chatter_nm_s", "saturated_fraction"):
        assert results[2][key] == pytest.approx(want[key], rel=1e-12), key
    assert results[2]["track_cycles"] == track.shape[0] > 500
    assert svc.job_entry(2)["result"]["rmse_x_mm"] == results[2]["rmse_x_mm"]
    assert svc.job_entry(1)["end_reason"] == ends[1] and svc.job_entry(99) is None


def cfg_limit() -> float:
    return rigconfig.build({}).robot.torque_limit_nm


def test_without_its_guard_the_same_trial_is_a_safety_stop(vchannel, tmp_path):
    """The negative control: the guard, not the gains, kept the service running above."""
    schedule = [
        {"at_cycle": 100, "op": "run", "controller": "rise", "gains": BAD_RISE, "trajectory": FAST},
        {"at_cycle": 5000, "op": "shutdown"},
    ]
    outcome, _, _ = serve(config(vchannel, schedule), tmp_path)
    assert outcome.result.exit_code != 0
    assert "tracking_error" in outcome.result.end_reason


def test_a_box_guard_ends_a_job_that_leaves_the_box_of_its_path(vchannel, tmp_path):
    # 2.5 G tracks within a few tenths of a mm, not within 0.01 mm of the path's box. (At 7.5 G
    # such an abort at full speed near the top of the path is braked by the hold law, kp 120 N m/rad,
    # as a category 1 stop is, past the joint range: a safety stop. A guard for a trial is meant
    # for the error a diverging law grows, as above.)
    schedule = [
        {"at_cycle": 100, "op": "run", "guard": {"workspace_margin_m": 0.00001}},
        {"at_cycle": 2500, "op": "shutdown"},
    ]
    outcome, events, _ = serve(config(vchannel, schedule), tmp_path)
    assert outcome.result.exit_code == 0, outcome.result.end_reason
    (end,) = [e["end_reason"] for e in events if e["kind"] == "job_end"]
    assert end.startswith("aborted by its guard: x = [") and "left the job's box" in end


def test_guards_and_job_queries_are_validated():
    assert JobGuard.parse({"tracking_error_rad": 0.1}) == JobGuard(tracking_error_rad=0.1)
    for bad, msg in (
        ([0.1], "must be a table"),
        ({"tracking_error": 0.1}, "has no tracking_error"),
        ({"workspace_margin_m": 0}, "not a positive number"),
        ({"workspace_margin_m": float("nan")}, "not a positive number"),
        ({"tracking_error_rad": True}, "not a positive number"),
    ):
        with pytest.raises(CommandError, match=msg):
            parse_command({"op": "run", "guard": bad})
    with pytest.raises(CommandError, match="job number"):
        parse_command({"op": "status", "job": 0})
    with pytest.raises(CommandError, match="job number"):
        parse_command({"op": "status", "job": "1"})
