"""hil.data.runlog: the live memory-mapped record, the Parquet file, recovery, bad files, summary,
and `hil report`."""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hil import __version__
from hil.cli import main as hil_main
from hil.data.record import (
    RECORD_SCHEMA_VERSION,
    RUN_STATE_APPROACH,
    RUN_STATE_TRACK,
    cycle_dtype,
    dtype_from_json,
)
from hil.data.runlog import (
    META_KEY,
    RunLog,
    RunLogError,
    diag,
    diagnostics_of,
    find_orphans,
    read_live,
    read_run,
    recover,
    summarize,
)

ROOT = Path(__file__).resolve().parents[2]
CYCLE_DTYPE = cycle_dtype(0)  # the record of a run without a law: no diagnostics
# A law's declaration as the runner puts it in the record (Law.declaration()).
LAW = {
    "name": "toy",
    "gains_in_force": {"k": 2.0},
    "gains": [{"name": "k", "default": 2.0, "lo": 0.0, "hi": 10.0}],
    "diagnostics": [
        {"name": "s", "unit": "rad/s", "help": "sliding variable", "role": "signal", "against": ""},
        {"name": "k_eff", "unit": "1", "help": "effective gain", "role": "gain", "against": "s"},
    ],
}
LAW_DTYPE = cycle_dtype(2, 1)  # its diagnostics and its gain in force at every cycle
CONFIG_TOML = '[controller]\nkind = "tvf_rise"\nalpha1 = 1.5\n\n[trajectory]\naccel_g = 2.5\n'


def random_records(n: int, seed: int = 0, dtype: np.dtype = CYCLE_DTYPE) -> np.ndarray:
    """Every field of every row random (bytes-level), so a lost or mixed column shows."""
    rng = np.random.default_rng(seed)
    rec = np.zeros(n, dtype=dtype)
    for name in dtype.names:
        base = dtype[name].base
        shape = (n, *dtype[name].shape)
        if base.kind == "f":
            rec[name] = rng.normal(size=shape)
        else:
            info = np.iinfo(base)
            rec[name] = rng.integers(info.min, info.max, size=shape, dtype=base, endpoint=True)
    rec["cycle"] = np.arange(n)
    rec["t_s"][5] = np.nan  # NaN survives (a diverged run must be recorded as it was)
    if dtype == CYCLE_DTYPE:
        rec["diag"] = np.nan  # no diagnostics declared: the placeholder row, never stored
        rec["gains"] = np.nan  # no gains declared: the placeholder, never stored
    return rec


def fill(log: RunLog, rec: np.ndarray) -> None:
    for k in range(rec.shape[0]):
        r = log.row(k)
        for name in rec.dtype.names:
            r[name] = rec[k][name]
        log.commit(k)


def assert_records_equal(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape
    for name in a.dtype.names:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# -- round trip ----------------------------------------------------------------------
def test_round_trip_every_field_and_metadata(tmp_path):
    rec = random_records(1500)
    log = RunLog.create(tmp_path, "run-1", n_max=2000,
                        metadata={"config_toml": CONFIG_TOML, "operator": "test"})  # fmt: skip
    assert log.path_live.name == "run-1.live.npy" and log.path_live.exists()
    assert log.path_sidecar.name == "run-1.live.json"
    t_before = dt.datetime.now(dt.UTC)
    fill(log, rec)
    assert log.count == 1500
    path = log.finalize("completed", {"rmse_x_mm": 0.81})
    assert path == tmp_path / "run-1.parquet"
    assert not log.path_live.exists() and not log.path_sidecar.exists()

    back, meta = read_run(path)
    assert_records_equal(back, rec)
    assert meta["run_id"] == "run-1" and meta["end_reason"] == "completed"
    assert meta["n_cycles"] == 1500 and meta["n_max"] == 2000
    assert meta["config_toml"] == CONFIG_TOML
    assert meta["config"] == {"controller": {"kind": "tvf_rise", "alpha1": 1.5},
                              "trajectory": {"accel_g": 2.5}}  # fmt: skip
    assert meta["software_version"] == __version__
    assert meta["record_schema_version"] == RECORD_SCHEMA_VERSION
    assert meta["summary"] == {"rmse_x_mm": 0.81} and meta["metadata"] == {"operator": "test"}
    start = dt.datetime.fromisoformat(meta["start_time_utc"])
    assert start.tzinfo is not None and abs((start - t_before).total_seconds()) < 60
    assert dtype_from_json(json.dumps(meta["record_dtype"])) == CYCLE_DTYPE


def test_parquet_columns_are_flat_and_named(tmp_path):
    log = RunLog.create(tmp_path, "cols", n_max=10)
    fill(log, random_records(10))
    path = log.finalize("completed")
    table = pq.read_table(path)
    names = table.schema.names
    assert "cycle" in names and "t_s" in names and "safety_flags" in names
    for v in ("q", "qd", "e_x", "tau_applied_nm", "statusword"):
        assert [f"{v}_{i}" for i in range(3)] == [n for n in names if n.startswith(v + "_")
                                                   and n[len(v) + 1:].isdigit()]  # fmt: skip
    assert "q" not in names
    assert table.schema.field("statusword_1").type == pa.uint16()
    assert table.schema.field("run_state").type == pa.int8()
    # any Parquet reader gets the metadata; the git version is there where there is a checkout
    meta = json.loads(table.schema.metadata[META_KEY])
    assert "git_describe" in meta and meta["format"] == "delta-hil.run"


def test_column_views_of_the_live_map_write_the_file(tmp_path):
    """The loop may keep column views of `log.rows` and write with out= / index stores."""
    log = RunLog.create(tmp_path, "views", n_max=100)
    q = log.rows["q"]
    for k in range(50):
        q[k] = (k, -k, 0.5 * k)
        log.rows["cycle"][k] = k
        log.commit(k)
    live, _ = read_live(log.path_live)  # an independent reader of the file
    assert live.shape == (50,) and live["q"][49].tolist() == [49.0, -49.0, 24.5]
    back, _ = read_run(log.finalize("completed"))
    np.testing.assert_array_equal(back["cycle"], np.arange(50))


def test_live_file_is_a_standard_npy_with_the_count_in_a_trailer(tmp_path):
    log = RunLog.create(tmp_path, "npy", n_max=64)
    fill(log, random_records(7))
    arr = np.load(log.path_live)  # numpy reads it as is and ignores the trailer
    assert arr.shape == (64,) and arr.dtype == CYCLE_DTYPE
    rows, doc = read_live(log.path_live)
    assert rows.shape == (7,) and doc["n_max"] == 64 and doc["pid"] == os.getpid()
    log.finalize("completed")


# -- writer errors --------------------------------------------------------------------
@pytest.mark.parametrize("run_id", ["", "../evil", "a/b", ".hidden", "x" * 200, "r.live", 7])
def test_bad_run_id(tmp_path, run_id):
    with pytest.raises(RunLogError, match="run_id"):
        RunLog.create(tmp_path, run_id, n_max=10)


@pytest.mark.parametrize("n_max", [0, -5, 2.5, True, "10"])
def test_bad_n_max(tmp_path, n_max):
    with pytest.raises(RunLogError, match="n_max"):
        RunLog.create(tmp_path, "r", n_max=n_max)


def test_unserialisable_metadata_is_refused_before_anything_is_created(tmp_path):
    with pytest.raises(RunLogError, match="not JSON serialisable"):
        RunLog.create(tmp_path, "r", n_max=10, metadata={"x": object()})
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RunLogError, match="not valid TOML"):
        RunLog.create(tmp_path, "r", n_max=10, metadata={"config_toml": "a = = 1"})


def test_never_overwrites_a_run(tmp_path):
    RunLog.create(tmp_path, "r", n_max=10).finalize("completed")
    with pytest.raises(RunLogError, match="already exists"):
        RunLog.create(tmp_path, "r", n_max=10)


def test_commit_out_of_order_and_full(tmp_path):
    log = RunLog.create(tmp_path, "r", n_max=3)
    with pytest.raises(RunLogError, match="out of order"):
        log.commit(1)
    for k in range(3):
        log.commit(k)
    with pytest.raises(RunLogError, match="full"):
        log.commit(3)
    with pytest.raises(RunLogError, match="full"):
        log.append(np.zeros((), CYCLE_DTYPE))
    log.finalize("completed")
    with pytest.raises(RunLogError, match="already finalized"):
        log.finalize("completed")


def test_append_copies_a_scratch_record(tmp_path):
    log = RunLog.create(tmp_path, "r", n_max=5)
    scratch = np.zeros((), CYCLE_DTYPE)
    for k in range(5):
        scratch["cycle"] = 100 + k
        scratch["tau_cmd_nm"] = (k, k, k)
        assert log.append(scratch) == k
    back, _ = read_run(log.finalize("completed"))
    np.testing.assert_array_equal(back["cycle"], 100 + np.arange(5))
    np.testing.assert_array_equal(back["tau_cmd_nm"][:, 2], np.arange(5))


def test_exception_in_the_loop_still_writes_the_record(tmp_path):
    with pytest.raises(ZeroDivisionError), RunLog.create(tmp_path, "boom", n_max=100) as log:
        fill(log, random_records(42))
        _ = 1 / 0
    back, meta = read_run(tmp_path / "boom.parquet")
    assert back.shape == (42,)
    assert meta["end_reason"].startswith("error: ZeroDivisionError")


def test_empty_run_finalizes(tmp_path):
    back, meta = read_run(RunLog.create(tmp_path, "empty", n_max=10).finalize("aborted"))
    assert back.shape == (0,) and meta["end_reason"] == "aborted"


# -- a killed process leaves its data -------------------------------------------------
_WRITER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {root!r})
    from hil.data.runlog import RunLog
    log = RunLog.create({d!r}, "killed", n_max=100_000, metadata={{"config_toml": "a = 1"}})
    k = 0
    while True:
        r = log.row(k)
        r["cycle"] = k
        r["q"] = (k, k + 0.5, k + 0.25)
        r["t_s"] = k * 1e-3
        log.commit(k)
        if k == 500:
            print("ready", flush=True)
        k += 1
        if k > 500:
            time.sleep(1e-4)
    """
)


def _start_writer(d: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _WRITER.format(root=str(ROOT), d=str(d))],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    line = p.stdout.readline()
    assert line.strip() == "ready", p.stderr.read() if p.poll() is not None else line
    return p


def test_recover_after_sigkill(tmp_path):
    p = _start_writer(tmp_path)
    live = tmp_path / "killed.live.npy"
    try:
        with pytest.raises(RunLogError, match="still running"):
            recover(live)  # its writer is alive: refuse
        assert find_orphans(tmp_path) == []
        time.sleep(0.1)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    assert find_orphans(tmp_path) == [live]
    path = recover(live)
    assert path == tmp_path / "killed.parquet"
    assert not live.exists() and not (tmp_path / "killed.live.json").exists()
    back, meta = read_run(path)
    n = back.shape[0]
    assert n > 501 and meta["end_reason"] == "recovered" and meta["n_cycles"] == n
    # every committed row is complete and in order: no sample lost, none torn
    np.testing.assert_array_equal(back["cycle"], np.arange(n))
    np.testing.assert_array_equal(back["q"][:, 1], np.arange(n) + 0.5)
    np.testing.assert_array_equal(back["q"][:, 2], np.arange(n) + 0.25)
    assert meta["config"] == {"a": 1}


def test_recover_refuses_what_is_not_a_live_run(tmp_path):
    with pytest.raises(RunLogError, match="not a live run file"):
        recover(tmp_path / "x.parquet")
    with pytest.raises(RunLogError, match="no such live run file"):
        recover(tmp_path / "x.live.npy")
    log = RunLog.create(tmp_path, "side", n_max=10)
    log.close()
    log.path_sidecar.unlink()
    with pytest.raises(RunLogError, match=r"sidecar .* is missing"):
        recover(log.path_live)
    log2 = RunLog.create(tmp_path, "trunc", n_max=1000)
    log2.close()
    os.truncate(log2.path_live, 2000)
    with pytest.raises(RunLogError, match=r"truncated|not a readable"):
        recover(log2.path_live, force=True)


def test_recover_in_process_with_force(tmp_path):
    log = RunLog.create(tmp_path, "mine", n_max=100)
    fill(log, random_records(30))
    log.close()  # as if the loop died without finalize
    back, meta = read_run(recover(log.path_live, force=True))
    assert_records_equal(back, random_records(30))
    assert meta["end_reason"] == "recovered"


# -- read_run refuses files that are not ours -----------------------------------------
@pytest.fixture
def good_run(tmp_path) -> Path:
    log = RunLog.create(tmp_path, "good", n_max=200, metadata={"config_toml": CONFIG_TOML})
    fill(log, random_records(200))
    return log.finalize("completed")


def test_read_run_missing_file(tmp_path):
    with pytest.raises(RunLogError, match="no such run file"):
        read_run(tmp_path / "nope.parquet")


def test_read_run_not_parquet(tmp_path):
    p = tmp_path / "x.parquet"
    p.write_text("time,q\n0,1\n")
    with pytest.raises(RunLogError, match="not a readable Parquet file"):
        read_run(p)


def test_read_run_truncated(tmp_path, good_run):
    data = good_run.read_bytes()
    for cut in (len(data) // 2, len(data) - 10, 3):
        p = tmp_path / f"cut{cut}.parquet"
        p.write_bytes(data[:cut])
        with pytest.raises(RunLogError, match="not a readable Parquet file"):
            read_run(p)


def test_read_run_corrupted_pages(tmp_path, good_run):
    data = bytearray(good_run.read_bytes())
    for i in range(200, min(len(data) - 2000, 60_000)):
        data[i] ^= 0x5A
    p = tmp_path / "corrupt.parquet"
    p.write_bytes(bytes(data))
    with pytest.raises(RunLogError):
        read_run(p)


def test_read_run_parquet_not_ours(tmp_path):
    p = tmp_path / "other.parquet"
    pq.write_table(pa.table({"a": [1, 2, 3]}), p)
    with pytest.raises(RunLogError, match="not a Delta HIL run record"):
        read_run(p)


def _rewrite_meta(src: Path, dst: Path, **changes) -> Path:
    table = pq.read_table(src)
    meta = json.loads(table.schema.metadata[META_KEY])
    meta.update(changes)
    pq.write_table(table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()}), dst)
    return dst


def test_read_run_wrong_schema_versions(tmp_path, good_run):
    p = _rewrite_meta(good_run, tmp_path / "v.parquet", record_schema_version=99)
    with pytest.raises(RunLogError, match="record schema version 99"):
        read_run(p)
    p = _rewrite_meta(good_run, tmp_path / "f.parquet", run_format_version=2)
    with pytest.raises(RunLogError, match="run format version 2"):
        read_run(p)
    p = _rewrite_meta(good_run, tmp_path / "n.parquet", format="someone-else")
    with pytest.raises(RunLogError, match="not a Delta HIL run record"):
        read_run(p)
    p = _rewrite_meta(good_run, tmp_path / "c.parquet", n_cycles=5000)
    with pytest.raises(RunLogError, match="200 rows but the metadata says 5000"):
        read_run(p)


def test_read_run_missing_column(tmp_path, good_run):
    table = pq.read_table(good_run)
    p = tmp_path / "col.parquet"
    pq.write_table(table.drop_columns(["e_x_1"]), p)
    with pytest.raises(RunLogError, match=r"columns missing.*e_x_1"):
        read_run(p)


# -- summary and hil report -----------------------------------------------------------
def synthetic_run(n_track: int = 2000, n_approach: int = 500) -> np.ndarray:
    n = n_track + n_approach
    rec = np.zeros(n, dtype=LAW_DTYPE)
    rec["diag"][:, 0] = np.sin(np.arange(n) * 1e-2)[:, None]
    rec["diag"][:, 1] = 10.0
    rec["cycle"] = np.arange(n)
    rec["t_s"] = np.arange(n) * 1e-3
    rec["run_state"][:n_approach] = RUN_STATE_APPROACH
    rec["run_state"][n_approach:] = RUN_STATE_TRACK
    rec["e_x"][n_approach:] = (3e-4, 0.0, 4e-4)  # |e| = 0.5 mm in every tracking cycle
    rec["e_x"][:n_approach] = (0.1, 0.1, 0.1)  # huge approach errors must not count
    rec["e1"][n_approach:] = np.radians((0.1, 0.0, 0.0))
    rec["tau_applied_nm"][n_approach:] = (1.0, -2.0, 0.5)
    rec["tau_cmd_nm"] = rec["tau_applied_nm"]
    rec["period_s"] = 1e-3
    rec["period_s"][0] = 0.0
    rec["lateness_s"] = np.linspace(0, 100e-6, n)
    rec["compute_s"] = 50e-6
    rec["missed"][[7, 8]] = 1
    return rec


def test_a_laws_diagnostics_round_trip_by_name_with_their_units(tmp_path):
    rec = random_records(300, seed=4, dtype=LAW_DTYPE)
    log = RunLog.create(tmp_path, "law", n_max=400, law=LAW)
    assert log.rows.dtype == LAW_DTYPE
    fill(log, rec)
    path = log.finalize("completed")
    back, meta = read_run(path)
    assert_records_equal(back, rec)
    assert meta["law"]["name"] == "toy" and meta["law"]["gains_in_force"] == {"k": 2.0}
    assert [d["name"] for d in diagnostics_of(meta)] == ["s", "k_eff"]
    np.testing.assert_array_equal(diag(back, meta, "k_eff"), rec["diag"][:, 1])
    with pytest.raises(KeyError, match="no diagnostic 'e2'"):
        diag(back, meta, "e2")
    schema = pq.read_schema(path)
    assert {n for n in schema.names if n.startswith("diag_")} == {
        f"diag_{d}_{j}" for d in ("s", "k_eff") for j in range(3)
    }
    assert schema.field("diag_s_2").metadata == {b"unit": b"rad/s"}
    assert schema.field("q_0").metadata == {b"unit": b"rad"}
    # an independent reader: pandas/pyarrow see plain named columns
    table = pq.read_table(path)
    np.testing.assert_array_equal(table.column("diag_k_eff_0").to_numpy(), rec["diag"][:, 1, 0])
    # the gains in force, a column per declared gain (schema 4), and the service's job
    np.testing.assert_array_equal(table.column("gain_k").to_numpy(), rec["gains"][:, 0])
    np.testing.assert_array_equal(table.column("job").to_numpy(), rec["job"])


def test_a_schema_2_record_still_reads_its_rise_diagnostics(tmp_path):
    """A record written before the law API (schema 2: e2, int_e2, gain_ks, gain_alpha as
    columns of their own) reads back with them as the declared diagnostics."""
    n = 20
    rec = random_records(n, seed=9)
    cols = {}
    for name in rec.dtype.names:
        if name == "diag":
            continue
        col = rec[name]
        if col.ndim == 1:
            cols[name] = col
        else:
            for i in range(col.shape[1]):
                cols[f"{name}_{i}"] = np.ascontiguousarray(col[:, i])
    names = ("e2", "int_e2", "gain_ks", "gain_alpha")
    old = {f"{d}_{j}": np.full(n, float(i + 1)) for i, d in enumerate(names) for j in range(3)}
    meta = {"format": "delta-hil.run", "run_format_version": 1, "record_schema_version": 2, "run_id": "old"}
    table = pa.table({**cols, **old}).replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    pq.write_table(table, tmp_path / "old.parquet")
    back, meta2 = read_run(tmp_path / "old.parquet")
    assert [d["name"] for d in diagnostics_of(meta2)] == ["e2", "int_e2", "gain_ks", "gain_alpha"]
    np.testing.assert_array_equal(diag(back, meta2, "gain_ks"), 3.0)
    np.testing.assert_array_equal(back["q"], rec["q"])


def test_summarize_known_figures():
    rec = synthetic_run()
    s = summarize(rec)
    assert s["cycles"] == 2500 and s["metrics_scope"] == "track" and s["metrics_cycles"] == 2000
    assert s["rmse_x_mm"] == pytest.approx(0.5)
    assert s["rmse_j_deg"] == pytest.approx(0.1)
    assert s["e_gamma_nm"] == pytest.approx(2000 * 3.5)
    t = s["timing"]
    assert t["period_s"]["median_us"] == pytest.approx(1000.0)
    assert t["lateness_s"]["median_us"] == pytest.approx(50.0, abs=0.1)
    assert t["lateness_s"]["p99_us"] == pytest.approx(99.0, abs=0.1)
    assert t["compute_s"]["p99_us"] == pytest.approx(50.0)
    assert t["missed"] == 2 and t["missed_pct"] == pytest.approx(0.08)


def test_hil_report_prints_and_plots(tmp_path, capsys):
    log = RunLog.create(tmp_path, "rep", n_max=3000, metadata={"config_toml": CONFIG_TOML}, law=LAW)
    rec = synthetic_run()
    for k in range(rec.shape[0]):
        log.rows[k] = rec[k]
        log.commit(k)
    path = log.finalize("completed")
    out_dir = tmp_path / "plots"
    assert hil_main(["report", str(path), "--out", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert "RMSE_x   0.5000 mm" in out and "RMSE_J   0.1000 deg" in out
    assert "E_Gamma  7000.0 N m" in out and "end reason: completed" in out
    assert "missed deadlines 2 (0.080 %)" in out and "2500 cycles" in out
    import matplotlib.image as mpimg

    assert "law toy (k = 2)" in out
    for name in ("errors", "torques", "diagnostics", "timing"):
        png = out_dir / f"rep_{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(png)
        assert img.shape[0] > 300 and img.shape[1] > 600
        assert img[..., :3].std() > 0.01  # something was drawn


def test_hil_report_json(tmp_path, capsys):
    log = RunLog.create(tmp_path, "js", n_max=3000, law=LAW)
    for k, r in enumerate(synthetic_run()):
        log.rows[k] = r
        log.commit(k)
    path = log.finalize("safety_stop: tracking error")
    assert hil_main(["report", str(path), "--json", "--no-plots"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["end_reason"] == "safety_stop: tracking error"
    assert doc["rmse_x_mm"] == pytest.approx(0.5)
    assert not list(tmp_path.glob("*.png"))


def test_hil_report_bad_files_exit_2(tmp_path, capsys):
    p = tmp_path / "x.parquet"
    p.write_bytes(b"PAR1 not really")
    assert hil_main(["report", str(p)]) == 2
    err = capsys.readouterr().err
    assert "hil report: error:" in err and "not a readable Parquet file" in err
    assert hil_main(["report", str(tmp_path / "missing.parquet")]) == 2
    assert "no such run file" in capsys.readouterr().err
    empty = RunLog.create(tmp_path, "e", n_max=5).finalize("aborted")
    assert hil_main(["report", str(empty)]) == 2
    assert "holds no cycles" in capsys.readouterr().err
