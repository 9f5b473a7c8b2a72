"""Issue 20, item 4: the first-run check before the first tracking run on rig.target = "drives"
(hil.rig.first_run): zero set, limits plausible, a slow first run; skippable only explicitly.
The drives are the strict emulator on a virtual bus, started by the test (as real drives or a
sim-target in another terminal would be: the rig starts nothing)."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import can
import pytest

from hil.rig import first_run, rigconfig
from hil.rig import runner as rig
from sim_target.emulator import DeltaEmulator

REPO = Path(__file__).resolve().parents[2]
ZERO = "position_offset_counts = [0, 0, 0]\ndirection = [1, 1, 1]\n"


def write(tmp_path: Path, channel: str, drives: str = "", extra: str = "") -> Path:
    p = tmp_path / "real.toml"
    p.write_text(
        f'[rig]\nname = "first-run"\ntarget = "drives"\n[loop]\nmode = "lockstep"\n{extra}'
        f'[can]\ninterface = "virtual"\nchannel = "{channel}"\n[telemetry]\nenabled = false\n'
        f'[drives]\ncensus_s = 0.0\n{drives}[record]\nout_dir = "{tmp_path}"\n'
    )
    return p


def test_the_check_lists_every_problem(tmp_path: Path, vchannel: str) -> None:
    cfg = rigconfig.load(write(tmp_path, vchannel, "max_torque_nm = 10.0\n"))
    found = first_run.problems(cfg)
    assert any("the zero is not set" in p and "hil drives zero" in p for p in found), found
    assert any("safety.torque_limit_nm 23.0 is above the drives' limit" in p for p in found), found
    assert any("no slow run of this rig with this zero has completed yet" in p for p in found), found
    with pytest.raises(rig.RigError) as err:
        rig.run_rig(cfg, log=lambda m: None, install_signals=False)
    assert err.value.exit_code == 2 and "nothing moved" in str(err.value)
    assert first_run.problems(first_run.slow(rigconfig.load(write(tmp_path, vchannel, ZERO)))) == []
    skipped = rigconfig.load(write(tmp_path, vchannel, "first_run_check = false\n"))
    assert first_run.refusal(skipped) is None  # explicitly skipped
    embedded = cfg.replace(rig=cfg.rig.__class__(name="x", target="embedded"))
    assert first_run.refusal(embedded) is None  # the emulator in-process: not real drives


def test_cli_refuses_before_sending_anything(tmp_path: Path, vchannel: str) -> None:
    cfg = write(tmp_path, vchannel)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--config", str(cfg)], cwd=REPO, env=env, capture_output=True,
        text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert "first-run check" in r.stderr and "the zero is not set" in r.stderr and "Traceback" not in r.stderr
    assert not list(tmp_path.glob("*.parquet"))
    r = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--config", str(cfg), "--skip-first-run-check"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    # skipped: it goes on to the bus, where nothing answers (no drives on this channel)
    assert r.returncode == 3 and "first-run check" not in r.stderr, r.stdout + r.stderr


def test_slow_first_run_then_the_paper_trajectory(tmp_path: Path, vchannel: str) -> None:
    path = write(tmp_path, vchannel, ZERO)
    cfg = rigconfig.load(path)
    ebus = can.Bus(interface="virtual", channel=vchannel)
    emu = DeltaEmulator(ebus, rigconfig.build(tomllib.loads(path.read_text())).emulator)
    emu.start()
    try:
        with pytest.raises(rig.RigError, match="no slow run of this rig"):
            rig.run_rig(cfg, log=lambda m: None, install_signals=False)
        assert all(d.stats.transitions.get(4, 0) == 0 for d in emu.drives)  # nothing moved
        slow = first_run.slow(cfg)
        assert slow.trajectory.accel_g == 0.5 and slow.loop.approach_speed_rad_s == 0.2
        out = rig.run_rig(slow, run_id="first", log=lambda m: None, install_signals=False)
        assert out.result.exit_code == 0, out.result.end_reason
        stamp = first_run.stamp_path(cfg)
        assert stamp is not None and stamp.is_file()
        assert first_run.refusal(cfg) is None  # now the 2.5 G run may go
        # a new zero is a new rig: slow again
        moved = cfg.replace(drives=cfg.drives.__class__(census_s=0.0, position_offset_counts=(5, 0, 0),
                                                        direction=(1, 1, 1)))  # fmt: skip
        assert "no slow run" in (first_run.refusal(moved) or "")
    finally:
        emu.stop()
        ebus.shutdown()
