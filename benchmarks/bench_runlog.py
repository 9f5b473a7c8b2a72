"""Cost of recording a cycle in the live memory-mapped run log, and of finalizing a run.

    python benchmarks/bench_runlog.py [--seconds 60] [--rt] [--dir DIR]

Per cycle (every field of CYCLE_DTYPE written, then commit), timed one cycle at a time over a
run of `--seconds` at 1 kHz (60 000 rows by default, so every page of the file is touched
for the first time, as in a real run):
  - row view:     r = log.row(k); r[field] = ... for every field; log.commit(k)
  - column views: cols[field][k] = ... (views of log.rows made before the loop); commit
  - append:       log.append(scratch): copy a 0-d record that the loop filled in place (its
                  out= buffers being views of the scratch record's fields) and commit
  - baseline:     the same row-view filling into an ordinary in-memory numpy array
then finalize() of the whole run to Parquet and read_run() of it. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.control.laws import make_law
from hil.control.rt import RtOptions, realtime
from hil.data.record import allocate, cycle_dtype
from hil.data.runlog import RunLog, read_run

LAW = make_law("tvf_rise").declaration()  # the record of a TVF-RISE run: 4 diagnostics
CYCLE_DTYPE = cycle_dtype(len(LAW["diagnostics"]))

# The loops below pause (untimed) every 50 rows: a SCHED_FIFO task that runs flat out for
# 0.95 s of a second is throttled for 50 ms by the kernel (sched_rt_runtime_us), a stall the
# real loop, asleep most of each period, never sees.
PAUSE_S = 5e-4
sleep = time.sleep


def _law() -> dict:
    from hil.config import as_jsonable

    return as_jsonable(LAW)


VEC = [n for n in CYCLE_DTYPE.names if CYCLE_DTYPE[n].shape == (3,)]
SCALARS = [n for n in CYCLE_DTYPE.names if CYCLE_DTYPE[n].shape == ()]


def _stats(ns: np.ndarray) -> dict:
    us = ns.astype(np.float64) / 1e3
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "p999_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
    }


def _sources() -> tuple[dict, np.ndarray]:
    """Preallocated per-cycle values, as the loop's out= buffers would be."""
    vec = {n: np.full(3, 0.5) for n in VEC}
    vec["statusword"] = np.array([0x27, 0x27, 0x27], dtype=np.uint16)
    return vec, np.zeros(1)


def fill_rows(rows_row, commit, n: int) -> np.ndarray:
    """Write every field through a row view per cycle; time each cycle."""
    vec, _ = _sources()
    sw = vec["statusword"]
    dt = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        r = rows_row(k)
        r["cycle"] = k
        r["t_s"] = k * 1e-3
        r["run_state"] = 1
        for name in VEC:
            r[name] = vec[name]
        r["period_s"] = 1e-3
        r["lateness_s"] = 1e-6
        r["compute_s"] = 5e-5
        r["missed"] = 0
        r["fresh_mask"] = 7
        r["statusword"] = sw
        r["safety_flags"] = 0
        commit(k)
        dt[k] = clock() - t0
        if k % 50 == 49:
            sleep(PAUSE_S)
    return dt


def fill_columns(log: RunLog, n: int) -> np.ndarray:
    vec, _ = _sources()
    cols = {name: log.rows[name] for name in CYCLE_DTYPE.names}
    vec_cols = [(cols[name], vec[name]) for name in VEC]
    c_cycle, c_t, c_state = cols["cycle"], cols["t_s"], cols["run_state"]
    c_per, c_late, c_comp = cols["period_s"], cols["lateness_s"], cols["compute_s"]
    c_missed, c_fresh, c_sw, c_flags = (
        cols["missed"], cols["fresh_mask"], cols["statusword"], cols["safety_flags"],
    )  # fmt: skip
    sw = vec["statusword"]
    commit = log.commit
    dt = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        c_cycle[k] = k
        c_t[k] = k * 1e-3
        c_state[k] = 1
        for col, v in vec_cols:
            col[k] = v
        c_per[k] = 1e-3
        c_late[k] = 1e-6
        c_comp[k] = 5e-5
        c_missed[k] = 0
        c_fresh[k] = 7
        c_sw[k] = sw
        c_flags[k] = 0
        commit(k)
        dt[k] = clock() - t0
        if k % 50 == 49:
            sleep(PAUSE_S)
    return dt


def fill_append(log: RunLog, n: int) -> np.ndarray:
    scratch = np.zeros((), CYCLE_DTYPE)
    for name in VEC:
        scratch[name] = 0.5
    dt = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    append = log.append
    for k in range(n):
        t0 = clock()
        scratch["cycle"] = k
        append(scratch)
        dt[k] = clock() - t0
        if k % 50 == 49:
            sleep(PAUSE_S)
    return dt


def commit_only(log: RunLog, n: int) -> np.ndarray:
    dt = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    commit = log.commit
    for k in range(n):
        t0 = clock()
        commit(k)
        dt[k] = clock() - t0
        if k % 50 == 49:
            sleep(PAUSE_S)
    return dt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="run length at 1 kHz [s]")
    ap.add_argument("--rt", action="store_true", help="under hil.control.rt.realtime() (mlockall...)")
    ap.add_argument("--dir", default=None, help="where the files go (default: a temp dir)")
    args = ap.parse_args()
    n = round(args.seconds * 1000)
    if n < 10:
        ap.error("--seconds too small")
    base = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="bench-runlog-"))
    base.mkdir(parents=True, exist_ok=True)
    res: dict = {"bench": "runlog", "rows": n, "itemsize": CYCLE_DTYPE.itemsize, "dir": str(base)}
    # The loop part runs under realtime() with --rt; finalize runs after leaving it, as the
    # control process must (with mlockall(MCL_FUTURE) in force every pyarrow allocation is
    # locked and pre-faulted: seconds instead of a fraction of one).
    ctx = realtime(RtOptions()) if args.rt else None
    rep = ctx.__enter__() if ctx else None
    try:
        ram = allocate(n, len(LAW["diagnostics"]))
        res["baseline_ram_row_view"] = _stats(fill_rows(ram.__getitem__, lambda k: None, n))
        t0 = time.perf_counter()
        log_row = RunLog.create(base, "bench-row", n, metadata={"config_toml": "[x]\na = 1\n"}, law=_law())
        res["create_s"] = time.perf_counter() - t0
        res["memmap_row_view"] = _stats(fill_rows(log_row.row, log_row.commit, n))
        log_col = RunLog.create(base, "bench-col", n, law=_law())
        res["memmap_column_views"] = _stats(fill_columns(log_col, n))
        log_app = RunLog.create(base, "bench-append", n, law=_law())
        res["memmap_append"] = _stats(fill_append(log_app, n))
        log_com = RunLog.create(base, "bench-commit", n, law=_law())
        res["commit_only"] = _stats(commit_only(log_com, n))
    finally:
        if ctx:
            ctx.__exit__(None, None, None)
    # Realistic content for the Parquet writer: noisy floats compress like measurements do,
    # not like the constants the fill loops wrote.
    rng = np.random.default_rng(1)
    for name in CYCLE_DTYPE.names:
        if CYCLE_DTYPE[name].base.kind == "f":
            log_row.rows[name] = rng.normal(size=log_row.rows[name].shape)
    t0 = time.perf_counter()
    path = log_row.finalize("completed", {"bench": True})
    res["finalize_s"] = time.perf_counter() - t0
    res["parquet_bytes"] = path.stat().st_size
    t0 = time.perf_counter()
    rec, _ = read_run(path)
    res["read_run_s"] = time.perf_counter() - t0
    assert rec.shape == (n,) and int(rec["cycle"][-1]) == n - 1
    for log in (log_col, log_app, log_com):
        log.finalize("completed")
    res["rt"] = rep.as_dict() if rep else None
    b = res["baseline_ram_row_view"]["median_us"]
    res["ratio_memmap_row_view_over_ram"] = res["memmap_row_view"]["median_us"] / b
    res["ratio_append_over_ram_row_view"] = res["memmap_append"]["median_us"] / b
    if not args.dir:
        shutil.rmtree(base, ignore_errors=True)
    for key in ("baseline_ram_row_view", "memmap_row_view", "memmap_column_views",
                "memmap_append", "commit_only"):  # fmt: skip
        s = res[key]
        print(f"{key:<24} median {s['median_us']:6.2f}  p99 {s['p99_us']:6.2f}  "
              f"p99.9 {s['p999_us']:7.2f}  max {s['max_us']:8.1f} us per cycle")  # fmt: skip
    print(f"finalize {n} rows: {res['finalize_s']:.3f} s -> {res['parquet_bytes'] / 1e6:.1f} MB; "
          f"read_run {res['read_run_s']:.3f} s; create {res['create_s'] * 1e3:.1f} ms")  # fmt: skip
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
