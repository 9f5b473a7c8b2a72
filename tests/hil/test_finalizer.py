"""hil.data.finalizer: run records finalized by a child process, the same file as in-process;
bad paths, a full disk, a stopped or dead child are errors, never a hang; the child dies
with its parent; a writer that hands its records off never imports pyarrow."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from hil.data import finalizer
from hil.data.finalizer import FinalizeError, Finalizer, FinalizeTimeoutError
from hil.data.runlog import RunLog, RunLogError, finalize_live, read_run, recover, summarize
from tests.hil.test_runlog import LAW, LAW_DTYPE, assert_records_equal, fill, random_records

ROOT = Path(__file__).resolve().parents[2]
EXTRA = {"exit_code": 0, "counters": {"cycles": 1200, "missing": [0, 1, 0]}, "rt_warnings": []}
# keys of the metadata that differ between two records of the same rows by design
PER_RUN_KEYS = ("run_id", "start_time_utc", "end_time_utc", "pid")


@pytest.fixture(scope="module")
def fin():
    f = Finalizer.start()
    yield f
    f.close()


def _log(d: Path, run_id: str, rec: np.ndarray) -> RunLog:
    law = LAW if rec.dtype == LAW_DTYPE else None
    log = RunLog.create(d, run_id, n_max=rec.shape[0] + 100, metadata={"operator": "test"}, law=law)
    fill(log, rec)
    return log


def _normal(doc: dict) -> dict:
    """A metadata or summary dict as JSON has it (NaN kept), without the per-run keys."""
    return json.loads(json.dumps({k: v for k, v in doc.items() if k not in PER_RUN_KEYS}))


def test_the_child_writes_the_same_record_as_the_writer_and_the_fallback(fin, tmp_path):
    rec = random_records(1200, seed=3, dtype=LAW_DTYPE)
    in_process = _log(tmp_path, "in-process", rec)
    expected_summary = summarize(np.asarray(in_process.rows[: in_process.count])) | EXTRA
    p_in = in_process.finalize("completed", expected_summary)

    child = _log(tmp_path, "child", rec)
    ticket = fin.submit(child, "completed", EXTRA)
    with pytest.raises(RunLogError, match="already finalized or handed off"):
        child.hand_off()  # the writer let go of it at submit
    res = fin.wait(ticket, timeout_s=60)
    assert res.path == tmp_path / "child.parquet" and res.live_path == tmp_path / "child.live.npy"
    assert not res.live_path.exists() and not (tmp_path / "child.live.json").exists()

    fallback = _log(tmp_path, "fallback", rec)
    p_fb, fb_summary = finalize_live(fallback.hand_off(), "completed", EXTRA)

    rec_in, meta_in = read_run(p_in)
    assert_records_equal(rec_in, rec)
    for path in (res.path, p_fb):
        back, meta = read_run(path)
        assert_records_equal(back, rec_in)
        assert _normal(meta) == _normal(meta_in)
    assert _normal(res.summary) == _normal(expected_summary) == _normal(fb_summary)
    assert res.summary["exit_code"] == 0 and res.summary["counters"]["missing"] == [0, 1, 0]


def test_bad_requests_are_clear_errors_and_the_child_goes_on(fin, tmp_path):
    with pytest.raises(FinalizeError, match="not a live run file"):
        fin.submit(tmp_path / "run.parquet", "completed")
    log = _log(tmp_path, "kept", random_records(50))
    with pytest.raises(FinalizeError, match="non-empty string"):
        fin.submit(log, "")
    with pytest.raises(FinalizeError, match="not JSON serialisable"):
        fin.submit(log, "completed", {"bad": object()})
    assert log.count == 50 and log.rows is not None  # refused before the hand-off: still its writer
    # a path that names no live file: the child says so (not a hang, not a timeout)
    t = fin.submit(tmp_path / "nothing.live.npy", "completed")
    with pytest.raises(FinalizeError, match="no such live run file") as ei:
        fin.wait(t, timeout_s=60)
    assert not isinstance(ei.value, FinalizeTimeoutError)
    with pytest.raises(FinalizeError, match="not pending"):
        fin.poll(t)  # an outcome is handed over once
    # the same child still finalizes a good record, and refuses it a second time
    done = fin.wait(fin.submit(log, "completed"), timeout_s=60)
    assert_records_equal(read_run(done.path)[0], random_records(50))
    again = fin.submit(done.live_path, "completed")
    with pytest.raises(FinalizeError, match=r"kept\.parquet already exists: .* was finalized before"):
        fin.wait(again, timeout_s=60)
    assert fin.alive


def test_a_full_disk_is_an_error_and_the_live_record_stays(tmp_path):
    with Finalizer.start() as f:
        soft, hard = resource.prlimit(f.pid, resource.RLIMIT_FSIZE)
        rec = random_records(2000, seed=5)
        log = _log(tmp_path, "full", rec)
        # The child may write no file larger than 4 kB: the Parquet write fails as on a full
        # disk (EFBIG instead of ENOSPC: the same error path, a write that the kernel refuses).
        resource.prlimit(f.pid, resource.RLIMIT_FSIZE, (4096, hard))
        t = f.submit(log, "completed", EXTRA)
        with pytest.raises(FinalizeError, match=r"cannot write .*full\.parquet") as ei:
            f.wait(t, timeout_s=60)
        assert "its live files stay" in str(ei.value)
        assert log.path_live.exists() and log.path_sidecar.exists()
        assert not (tmp_path / "full.parquet").exists() and not (tmp_path / "full.parquet.tmp").exists()
        resource.prlimit(f.pid, resource.RLIMIT_FSIZE, (soft, hard))
        done = f.wait(f.submit(log.path_live, "completed", EXTRA), timeout_s=60)  # the retry
        back, meta = read_run(done.path)
        assert_records_equal(back, rec)
        assert meta["end_reason"] == "completed" and meta["summary"]["exit_code"] == 0


def test_a_stopped_or_dead_child_is_an_error_not_a_hang(tmp_path):
    f = Finalizer.start()
    try:
        log = _log(tmp_path, "stuck", random_records(100))
        os.kill(f.pid, signal.SIGSTOP)
        t = f.submit(log, "completed")
        t0 = time.monotonic()
        with pytest.raises(FinalizeTimeoutError, match="still pending"):
            f.wait(t, timeout_s=0.5)
        assert time.monotonic() - t0 < 10.0
        assert f.poll(t) is None and f.pending == 1
        os.kill(f.pid, signal.SIGKILL)
        with pytest.raises(FinalizeError, match=r"exit code -9 before finalizing it: its live files stay"):
            f.wait(t, timeout_s=30)
        assert not f.alive
        with pytest.raises(FinalizeError, match="was not handed off"):
            f.submit(_log(tmp_path, "after", random_records(10)), "completed")
    finally:
        f.close()
    # nothing lost: the live record of the dead child's job recovers
    back, _ = read_run(recover(log.path_live, force=True))
    assert_records_equal(back, random_records(100))
    # and a run handed off in vain is still the writer's: finalized in-process
    late = RunLog.create(tmp_path, "late", n_max=10)
    assert read_run(late.finalize("completed"))[1]["end_reason"] == "completed"


_ORPHAN_PARENT = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {root!r})
    from hil.data.finalizer import Finalizer
    from hil.data.runlog import RunLog
    fin = Finalizer.start()
    log = RunLog.create({d!r}, "orphan", n_max=2000)
    for k in range(1500):
        log.row(k)["cycle"] = k
        log.commit(k)
    fin.submit(log, "completed", {{"exit_code": 0}})
    print(fin.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # dies before waiting for the answer
    """
)


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def test_the_child_finishes_what_it_was_given_and_dies_with_its_parent(tmp_path):
    parent = subprocess.run(
        [sys.executable, "-c", _ORPHAN_PARENT.format(root=str(ROOT), d=str(tmp_path))],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert parent.returncode == -signal.SIGKILL, parent.stderr
    child = int(parent.stdout.split()[0])
    deadline = time.monotonic() + 20.0
    while not _gone(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(child), f"finalizer {child} outlived its parent"
    back, meta = read_run(tmp_path / "orphan.parquet")  # the record it was given: finalized
    np.testing.assert_array_equal(back["cycle"], np.arange(1500))
    assert meta["end_reason"] == "completed" and meta["summary"]["exit_code"] == 0
    assert not (tmp_path / "orphan.live.npy").exists()


def test_results_never_collected_are_bounded(fin, tmp_path):
    n = finalizer.MAX_UNCOLLECTED + 6
    tickets = [fin.submit(_log(tmp_path, f"r{i}", random_records(8, seed=i)), "completed") for i in range(n)]
    last = fin.wait(tickets[-1], timeout_s=60)  # answered in order: every other one is done
    assert last.path == tmp_path / f"r{n - 1}.parquet"
    for t in tickets[:6]:  # the oldest results were dropped; their records are finalized
        with pytest.raises(FinalizeError, match="not pending"):
            fin.poll(t)
    assert fin.poll(tickets[6]).path == tmp_path / "r6.parquet"
    assert all((tmp_path / f"r{i}.parquet").exists() for i in range(n))


_RUNS_WITHOUT_PYARROW = textwrap.dedent(
    """
    import json, os, sys
    sys.path.insert(0, {root!r})
    from hil.data import finalizer
    from hil.rig import rigconfig, runner

    def run(i):
        cfg = rigconfig.build({{
            "rig": {{"name": "nopa", "target": "embedded"}}, "loop": {{"mode": "lockstep"}},
            "can": {{"interface": "virtual", "channel": f"nopa-{{os.getpid()}}-{{i}}"}},
            "trajectory": {{"cycles": 1}},
            "telemetry": {{"enabled": False}}, "record": {{"out_dir": {d!r}}},
        }}, source="test")
        out = runner.run_rig(cfg, run_id=f"run{{i}}", log=lambda _m: None, install_signals=False)
        return str(out.record_path), out.result.exit_code, out.summary.get("rmse_x_mm")

    fin = finalizer.Finalizer.start()
    finalizer.install(fin)
    first = run(0)
    with_finalizer = "pyarrow" in sys.modules
    finalizer.install(None)
    second = run(1)  # in-process, as `hil run` does: pyarrow comes in
    print(json.dumps({{"runs": [first, second], "pyarrow_with_finalizer": with_finalizer,
                       "pyarrow_in_process": "pyarrow" in sys.modules}}))
    fin.close()
    """
)


def test_a_run_finalized_by_the_child_leaves_no_pyarrow_in_the_control_process(tmp_path):
    code = _RUNS_WITHOUT_PYARROW.format(root=str(ROOT), d=str(tmp_path))
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["pyarrow_with_finalizer"] is False
    assert out["pyarrow_in_process"] is True  # the same check sees it when it is there
    (p0, code0, rmse0), (p1, code1, rmse1) = out["runs"]
    assert code0 == 0 == code1
    rec0, meta0 = read_run(p0)
    rec1, _ = read_run(p1)
    # the same lockstep run both ways: the same samples (timing fields aside), same summary figure
    for name in ("cycle", "run_state", "q", "qd", "tau_applied_nm", "e_x", "diag"):
        np.testing.assert_array_equal(rec0[name], rec1[name], err_msg=name)
    assert rmse0 == pytest.approx(rmse1) and rmse0 == pytest.approx(meta0["summary"]["rmse_x_mm"])
