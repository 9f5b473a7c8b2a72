"""Issue 12, item 7: the CLI's smaller defects, each reproduced as a user meets it (real lockstep
runs, real files, a real killed writer process) and checked fixed."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest

from hil import cli
from hil.data import runlog
from hil.data.record import (
    RUN_STATE_TRACK,
)
from hil.rig import rigconfig

ROOT = Path(__file__).resolve().parents[2]
LOCKSTEP = ROOT / "configs" / "lockstep-virtual.toml"
PY_ENV = {**os.environ, "PYTHONPATH": str(ROOT)}

pytestmark = pytest.mark.timeout(60)


def _config(tmp_path: Path, extra: str = "", channel: str = "") -> Path:
    """The lockstep config with its own virtual channel (the registry is global) and extras."""
    text = LOCKSTEP.read_text()
    if channel:
        text = text.replace('channel = "delta-hil-lockstep"', f'channel = "{channel}"')
    p = tmp_path / "rig.toml"
    p.write_text(text + extra)
    return p


EPS1 = "\n[controller.tvf_rise]\neps1 = 1.8\n"  # the README's own example


# ----------------------------------------------------------------------------- one real run
@pytest.fixture(scope="module")
def eps_run(tmp_path_factory):
    """`hil run` of the README's eps1 = 1.8 example, with --can-log into a --out folder that
    does not exist yet: the run's stdout, stderr, exit code and folder."""
    tmp = tmp_path_factory.mktemp("eps")
    cfg = _config(tmp, EPS1, channel=f"cli-defects-{os.getpid()}")
    out = tmp / "not" / "yet" / "runs"
    argv = [
        "run",
        "--config",
        str(cfg),
        "--cycles",
        "1",
        "--out",
        str(out),
        "--can-log",
        str(out / "bus.log"),
    ]
    proc = subprocess.run(
        [sys.executable, "-m", "hil", *argv], capture_output=True, text=True, env=PY_ENV, timeout=120, cwd=tmp
    )
    return proc, out


def test_gain_warning_once_as_one_clean_line(eps_run):
    proc, _ = eps_run
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if "eps1" in ln]
    assert lines == [
        "hil run: warning: TVF-RISE eps1 = 1.8 outside [0.5, 1]: eq. 19a/20a (Theorem 3.1) assume it;"
        " eps1 > 1 makes K_s(.) unbounded"
    ], proc.stderr
    assert "dataclasses.py" not in proc.stderr and "GainWarning:" not in proc.stderr


def test_can_log_into_the_out_folder_that_does_not_exist_yet(eps_run):
    proc, out = eps_run
    assert proc.returncode == 0, proc.stderr
    log = (out / "bus.log").read_text().splitlines()
    assert len(log) > 1000  # every frame of a 2600-cycle run: SYNCs alone are one per cycle
    syncs = [ln for ln in log if " 080#" in ln]  # candump lines: (time) channel 080#counter
    assert len(syncs) > 2000, log[:3]
    assert len(list(out.glob("*.parquet"))) == 1


def test_telemetry_off_said_once(eps_run):
    proc, _ = eps_run
    both = proc.stdout + proc.stderr
    assert both.count("telemetry off") == 1, (proc.stdout, proc.stderr)
    assert "telemetry off: disabled in the configuration" in proc.stdout


def test_gain_warning_registry_still_lets_each_test_see_it():
    # The once-only registry must not swallow the warning from a later, reset filter context.
    from hil.control.laws import GainWarning
    from hil.control.laws.tvf_rise import TVFRISEGains

    for _ in range(2):
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("default")
            g = TVFRISEGains(eps1=1.8)
            dataclasses.replace(g, beta=2.5)  # a second build with the same message
        assert [w.category for w in got] == [GainWarning]


# ----------------------------------------------------------------------------- --out checks
def _no_bring_up(monkeypatch):
    """Fail the test if a rig run starts: the --out check must come before anything moves."""
    from hil.rig import runner

    def refuse(*_a, **_k):
        raise AssertionError("run_rig was called: the --out check came too late")

    monkeypatch.setattr(runner, "run_rig", refuse)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--config", str(LOCKSTEP), "--out", "{bad}"],
        ["experiment", "paper", "--quick", "--no-progress", "--out", "{bad}"],
        ["faults", "--only", "baseline", "--out", "{bad}"],
        ["tune", "--controller", "rise", "--trials", "2", "--no-progress", "--out", "{bad}"],
        ["demo", "--out", "{bad}"],
    ],
    ids=["run", "experiment", "faults", "tune", "demo"],
)
def test_unwritable_out_refused_before_anything_moves(argv, tmp_path, capsys, monkeypatch):
    _no_bring_up(monkeypatch)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    bad = str(blocker / "runs")  # under a regular file: no user (not even root) can write there
    t0 = time.monotonic()
    assert cli.main([a.replace("{bad}", bad) for a in argv]) == 2
    err = capsys.readouterr().err
    assert f"--out {bad}: cannot write there" in err and "Traceback" not in err, err
    assert time.monotonic() - t0 < 10  # refused at once, not after the runs


def test_out_writable_check_creates_and_leaves_no_probe(tmp_path):
    out = cli.check_out_dir(tmp_path / "a" / "b")
    assert out.is_dir() and list(out.iterdir()) == []


def test_faults_list_needs_no_out(capsys):
    assert cli.main(["faults", "--list"]) == 0
    assert "baseline" in capsys.readouterr().out
    assert cli.main(["faults"]) == 2
    assert "--out DIR is required" in capsys.readouterr().err


# ----------------------------------------------------------------------------- report | head
def _write_run(directory: Path, records: np.ndarray, run_id: str = "r", end: str = "completed") -> Path:
    log = runlog.RunLog.create(directory, run_id, n_max=len(records))
    for k in range(len(records)):
        log.rows[k] = records[k]
        log.commit(k)
    return log.finalize(end, runlog.summarize(records))


def _track_record(n: int = 400) -> np.ndarray:
    from hil.data.record import allocate

    rec = allocate(n, 0)
    rec["cycle"] = np.arange(n)
    rec["t_s"] = np.arange(n) * 1e-3
    rec["run_state"] = RUN_STATE_TRACK
    rec["e_x"] = 1e-4
    rec["period_s"] = 1e-3
    return rec


def test_report_into_a_closed_pipe_exits_quietly(tmp_path):
    path = _write_run(tmp_path, _track_record())
    # The reader end is closed before the command prints: every write hits a broken pipe.
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "report", str(path), "--no-plots", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=PY_ENV,
    )
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141  # 128 + SIGPIPE, as a shell reports `yes | head`
    assert err == "", err


# ----------------------------------------------------------------------------- dashboard replay
def test_replay_of_a_bad_file_leaves_no_recording(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("not a run\n")
    rrd = tmp_path / "x.rrd"
    assert cli.main(["dashboard", "--replay", str(bad), "--save", str(rrd), "--quiet"]) == 2
    assert "not a readable Parquet file" in capsys.readouterr().err
    assert not rrd.exists()
    # the same command on a run does write it (the check above can fail)
    good = _write_run(tmp_path, _track_record(200))
    assert cli.main(["dashboard", "--replay", str(good), "--save", str(rrd), "--quiet"]) == 0
    assert rrd.stat().st_size > 0


# ----------------------------------------------------------------------------- stopped early
@pytest.fixture(scope="module")
def early_run(tmp_path_factory):
    """A real lockstep run stopped (operator stop) at cycle 200, during the approach."""
    from hil.rig import runner

    tmp = tmp_path_factory.mktemp("early")
    cfg = rigconfig.load(_config(tmp, channel=f"cli-defects-early-{os.getpid()}"))
    box = {}

    def hook(k: int) -> None:
        if k == 200:
            box["loop"].request_stop("test: stopped before tracking")

    out = runner.run_rig(
        cfg, out_dir=tmp, run_id="early", on_loop=lambda lp: box.setdefault("loop", lp),
        cycle_hook=hook, install_signals=False, log=lambda _s: None,
    )  # fmt: skip
    return out.record_path


def test_run_stopped_before_tracking_says_so(early_run, capsys):
    rec, _ = runlog.read_run(early_run)
    assert not np.any(rec["run_state"] == RUN_STATE_TRACK)
    assert cli.main(["report", str(early_run), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "the run stopped before tracking began: no tracking figures" in out
    assert "non-finite" not in out and "diverged" not in out
    s = runlog.summarize(rec)
    assert s["rmse_x_mm"] is None and s["e_gamma_nm"] is None and s["metrics_cycles"] == 0


def test_gains_plotted_only_where_the_controller_ran(early_run, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.commands import report

    figs = []
    monkeypatch.setattr(plt, "close", lambda fig: figs.append(fig))  # keep them to look at
    rec, meta = runlog.read_run(early_run)
    report.write_plots(rec, meta, tmp_path, "early")
    gains = next(f for f in figs if f._suptitle.get_text().endswith(": diagnostics"))
    ax = gains.axes[0]
    ran = report.controller_ran(rec["run_state"])
    assert ran.any() and not ran.all()
    for line in ax.get_lines()[:3]:  # the three joints
        y = np.asarray(line.get_ydata(), dtype=float)
        assert np.all(np.isnan(y[~ran])), "a gain is drawn where the controller did not run"
        assert np.all(np.isfinite(y[ran])) and np.all(y[ran] >= 1.0)  # K_s + 1 >= 1 where it ran
    labels = ax.get_legend_handles_labels()[1]
    assert "stopping (no controller)" in labels and "disable (no controller)" in labels
    styles = {(ln.get_linestyle(), ln.get_linewidth()) for ln in ax.get_lines()[:3]}
    assert len(styles) == 3  # joint 2 cannot hide under joint 3
    monkeypatch.undo()
    plt.close("all")


# ----------------------------------------------------------------------------- recover
WRITER = r"""
import sys, time
import numpy as np
from hil.data import runlog
from hil.data.record import allocate, RUN_STATE_TRACK
log = runlog.RunLog.create(sys.argv[1], "killed", n_max=5000)
rec = allocate(1, 0)
for k in range(1234):
    rec["cycle"] = k; rec["t_s"] = k * 1e-3; rec["run_state"] = RUN_STATE_TRACK
    rec["e_x"] = 2e-4; rec["period_s"] = 1e-3
    log.rows[k] = rec[0]
    log.commit(k)
print("ready", flush=True)
time.sleep(60)
"""


def test_killed_run_recovered_and_reported(tmp_path, capsys):
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=PY_ENV
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        live = tmp_path / "killed.live.npy"
        # still being written: report and recover say so
        assert cli.main(["report", str(live)]) == 2
        assert f"still being written (process {proc.pid})" in capsys.readouterr().err
        assert cli.main(["recover", str(live)]) == 2
        assert "still running" in capsys.readouterr().err
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert cli.main(["report", str(live)]) == 2
    err = capsys.readouterr().err
    assert "live record of a killed run" in err and f"hil recover {live}" in err
    assert "not a readable Parquet file" not in err
    assert cli.main(["recover", str(live)]) == 0
    assert "1234 complete rows" in capsys.readouterr().out
    rec, meta = runlog.read_run(tmp_path / "killed.parquet")
    assert len(rec) == 1234 and meta["end_reason"] == "recovered"
    assert np.array_equal(rec["cycle"], np.arange(1234))
    assert not live.exists()
    assert cli.main(["report", str(tmp_path / "killed.parquet"), "--no-plots"]) == 0
    assert "RMSE_x" in capsys.readouterr().out


# ----------------------------------------------------------------------------- check, log level
def test_check_prints_a_resolved_config_that_reads_back_the_same(tmp_path, capsys):
    for name in ("demo.toml", "lockstep-virtual.toml", "real-drives.example.toml"):
        path = ROOT / "configs" / name
        assert cli.main(["check", "--config", str(path)]) == 0
        text = capsys.readouterr().out
        again = rigconfig.build(tomllib.loads(text))
        first = rigconfig.load(path)
        for f in dataclasses.fields(first):
            if f.name not in ("source", "text"):
                assert getattr(again, f.name) == getattr(first, f.name), (name, f.name)
        assert "[controller.gains]" in text and "alpha1 = 450.0" in text  # defaults filled in
        assert "# law: tvf_rise: hil.control.laws.tvf_rise:TVFRISE (built-in" in text


def test_check_refuses_a_bad_config_with_its_message(tmp_path, capsys):
    bad = _config(tmp_path, "\n[controller.tvf_rise]\neps1 = 3.0\n")
    assert cli.main(["check", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "controller.tvf_rise.eps1" in err and "[0, 2]" in err, err
    typo = _config(tmp_path, "\n[loop]\nperiodd_s = 0.001\n")
    assert cli.main(["check", "--config", str(typo)]) == 2


def test_check_moves_nothing(tmp_path, monkeypatch, capsys):
    import drivers.bus

    monkeypatch.setattr(drivers.bus, "open_bus", lambda *_a, **_k: pytest.fail("a bus was opened"))
    monkeypatch.setattr(subprocess, "Popen", lambda *_a, **_k: pytest.fail("a process was started"))
    assert cli.main(["check", "--config", str(ROOT / "configs" / "demo.toml")]) == 0
    assert "[can]" in capsys.readouterr().out


def test_log_level_option(eps_run, tmp_path):
    proc, _ = eps_run
    assert " INFO " not in proc.stderr  # the default level is WARNING
    cfg = _config(tmp_path, channel=f"cli-defects-log-{os.getpid()}")
    argv = ["--log-level", "info", "run", "--config", str(cfg), "--cycles", "1", "--out", str(tmp_path)]
    loud = subprocess.run(
        [sys.executable, "-m", "hil", *argv], capture_output=True, text=True, env=PY_ENV, timeout=120
    )
    assert loud.returncode == 0, loud.stderr
    assert "hil run INFO canopen.sdo.server: Expedited download for 0x1400:01" in loud.stderr
    assert loud.stdout.count("telemetry off") == 1 and "telemetry off" not in loud.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "hil", "--log-level", "loud", "check", "--config", str(LOCKSTEP)],
        capture_output=True, text=True, env=PY_ENV, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "--log-level" in bad.stderr


# ----------------------------------------------------------------------------- router hint
@pytest.mark.parametrize(
    "argv",
    [
        ["router", "--listen", "tcp/10.0.0.1:7447", "--duration", "0.1"],
        ["dashboard", "--connect-zenoh", "tcp/10.0.0.1:7448", "--duration", "0.1"],
    ],
    ids=["router", "dashboard"],
)
def test_non_loopback_hint_names_the_flag(argv, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "--allow-non-loopback" in err and "allow_non_loopback=true" not in err, err


def test_cli_main_leaves_no_logging_filter_behind(caplog):
    # CI once failed here: a `hil` command run in-process left its "telemetry off" filter on
    # the telemetry logger, and later tests (and embedders) lost those records.
    import logging

    assert cli.main(["check", "--config", str(LOCKSTEP)]) == 0
    tel = logging.getLogger("hil.telemetry")
    assert not [f for f in tel.filters if type(f).__name__ == "_ReportedByTheRun"]
    with caplog.at_level(logging.WARNING, logger="hil.telemetry"):
        tel.warning("telemetry off: a record after the command")
    assert any(r.getMessage().startswith("telemetry off: a record") for r in caplog.records)
