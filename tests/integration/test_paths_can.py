"""Trajectory kinds end to end: a waypoint path and a multisine excitation run over CAN in
lockstep (virtual bus, the embedded emulator) and complete, tracking their reference; a path
over the torque limit is refused before anything moves."""

from __future__ import annotations

import numpy as np
import pytest

from hil.control.safety import EXIT_OK
from hil.data import runlog
from hil.data.record import RUN_STATE_TRACK
from hil.rig import rigconfig
from hil.rig import runner as rig

RIG = """
[rig]
target = "embedded"
[loop]
mode = "lockstep"
settle_s = 0.2
hold_s = 0.1
[can]
interface = "virtual"
channel = "{channel}"
[telemetry]
enabled = false
"""


def _run(tmp_path, channel: str, trajectory: str):
    p = tmp_path / "rig.toml"
    p.write_text(RIG.format(channel=channel) + trajectory)
    cfg = rigconfig.load(p)  # a file: the CSV is taken from its folder
    ref = rig.reference_for(cfg)
    out = rig.run_rig(cfg, out_dir=tmp_path / "runs", run_id="t", log=lambda s: None, install_signals=False)
    rec, meta = runlog.read_run(out.record_path)
    assert out.result.exit_code == EXIT_OK and out.result.end_reason == "completed", out.result.end_reason
    assert meta["config"]["trajectory"]["kind"] == cfg.trajectory.kind
    track = rec[rec["run_state"] == RUN_STATE_TRACK]
    # the whole reference was tracked, sample for sample
    assert len(track) == len(ref)
    np.testing.assert_array_equal(track["q_d"], ref.q_d)
    return cfg, ref, track


def test_a_waypoint_path_runs_over_can_in_lockstep(tmp_path, vchannel):
    (tmp_path / "square.csv").write_text(
        "x, y, z\n-0.04, -0.04, -0.40\n0.04, -0.04, -0.40\n0.04, 0.04, -0.37\n-0.04, 0.04, -0.40\n"
    )
    cfg, ref, track = _run(
        tmp_path,
        vchannel,
        '[trajectory]\nkind = "waypoints"\n[trajectory.waypoints]\nfile = "square.csv"\n'
        "max_speed = 0.3\nmax_accel = 3.0\n",
    )
    assert np.linalg.norm(ref.xd_d, axis=1).max() <= 0.3 * 1.002
    # it went through the corners: the measured plate passes within a millimetre of each
    pts = cfg.trajectory.options.file.read_text().splitlines()[1:]
    for line in pts:
        corner = np.array([float(v) for v in line.split(",")])
        assert np.linalg.norm(track["x"] - corner, axis=1).min() < 1e-3
    assert np.abs(track["e1"]).max() < 5e-3


def test_a_multisine_runs_over_can_in_lockstep(tmp_path, vchannel):
    _cfg, ref, track = _run(
        tmp_path,
        vchannel,
        '[trajectory]\nkind = "multisine"\n[trajectory.multisine]\nf_min_hz = 0.5\nf_max_hz = 3.0\n'
        "amplitude_rad = 0.06\nlines_per_joint = 3\nperiod_s = 4.0\nperiods = 1\nfade_s = 0.3\n",
    )
    assert ref.duration_s == pytest.approx(4.6)
    # the joints moved as excited: the measurement follows the reference closely
    for j in range(3):
        dev = ref.q_d[:, j] - ref.q_d[0, j]
        assert np.abs(dev).max() == pytest.approx(0.06, rel=5e-3)
        assert np.corrcoef(track["q"][:, j], ref.q_d[:, j])[0, 1] > 0.999


def test_a_path_over_the_torque_limit_is_refused_before_anything_moves(tmp_path, vchannel):
    p = tmp_path / "rig.toml"
    p.write_text(
        RIG.format(channel=vchannel)
        + '[trajectory]\nkind = "multisine"\n[trajectory.multisine]\nf_min_hz = 5.0\nf_max_hz = 20.0\n'
        "amplitude_rad = 0.3\nlines_per_joint = 3\nperiod_s = 2.0\nperiods = 1\nfade_s = 0.3\n"
    )
    cfg = rigconfig.load(p)
    with pytest.raises(
        rig.RigError, match=r"at t = \d\.\d{3} s joint \d needs [\d.]+ N m, above the 23\.0 N m"
    ) as e:
        rig.run_rig(cfg, out_dir=tmp_path / "runs", run_id="t", log=lambda s: None, install_signals=False)
    assert e.value.exit_code == 2
    assert not (tmp_path / "runs").exists()  # no record: nothing started


@pytest.mark.parametrize(
    ("trajectory", "csv", "expect"),
    [
        (
            '[trajectory]\nkind = "waypoints"\n[trajectory.waypoints]\nfile = "p.csv"\n',
            "t, x, y, z\n0, 0, 0, -0.4\n0.5, 0, 0.01, nan\n1.0, 0, 0, -0.4\n",
            "trajectory refused before anything moves: waypoints: p.csv line 3 (t = 0.500 s): z is not",
        ),
        (
            '[trajectory]\nkind = "waypoints"\n[trajectory.waypoints]\nfile = "p.csv"\n',
            "t, x, y, z\n0, 0, 0, -0.4\n0.6, 0.25, 0.25, -0.4\n1.2, 0, 0, -0.4\n",
            "before anything moves: at t = 0.468 s the plate is 0.3002 m from the axis, beyond the "
            "workspace radius 0.3 m (safety.workspace_radius_m)",
        ),
        (
            '[trajectory]\nkind = "waypoints"\n[trajectory.waypoints]\nfile = "p.csv"\nmax_sped = 1.0\n',
            "",
            "trajectory.waypoints.max_sped: unknown key; did you mean 'max_speed'?",
        ),
        ('[trajectory]\nkind = "spiral"\n', "", "trajectory.kind: unknown trajectory kind 'spiral'"),
    ],
    ids=["nan-in-csv", "outside-workspace", "unknown-key", "unknown-kind"],
)
def test_hil_run_refuses_a_bad_trajectory_with_exit_2_and_no_record(
    tmp_path, vchannel, trajectory, csv, expect
):
    import os
    import subprocess
    import sys

    (tmp_path / "p.csv").write_text(csv)
    cfg = tmp_path / "rig.toml"
    cfg.write_text(RIG.format(channel=vchannel) + trajectory)
    out = tmp_path / "runs"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--config", str(cfg), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    assert proc.returncode == 2, proc.stderr
    assert expect in proc.stderr
    assert not out.exists() or not any(out.iterdir())  # nothing started, no record
