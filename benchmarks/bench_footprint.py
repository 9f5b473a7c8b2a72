"""Memory footprint of a long-lived control process: N runs one after another in one process,
with the old memory set-up and the new one, in the same invocation.

    python benchmarks/bench_footprint.py [--runs 5] [--cycles 1] [--mode realtime|held]
                                         [--variants old,onfault,finalizer,new] [--no-telemetry]

Each variant is a fresh control process (this script with --child) that does
`hil.rig.runner.run_rig` `--runs` times with the emulator embedded (python-can virtual bus, no
second process), the law TVF-RISE, telemetry on (shared-memory ring + relay process) unless
--no-telemetry:
  old        mlockall(MCL_CURRENT|MCL_FUTURE), each record finalized in the control process
             (pyarrow imported there): the code before issue 21;
  onfault    mlockall(... | MCL_ONFAULT) ([realtime] lock_on_fault, the new default), records
             finalized in-process;
  finalizer  mlockall without MCL_ONFAULT, records finalized by hil.data.finalizer's child;
  new        MCL_ONFAULT and the finalizer child: what `hil serve` is meant to run.
Modes: `realtime` (default): 1 kHz realtime runs, [realtime] priority 0 (the memory set-up of
a `hil run`, scheduling left alone on a shared host); the lock is taken and released by each run,
as `benchmarks/soak.py` does it. `held`: lockstep runs under one `hil.control.rt.realtime()`
held across all of them, as a service holds it for its life (the in-process finalizations then
run under the lock).

Measured in the control process, for every run: in the loop (cycle 1500, from the cycle hook)
VmRSS, VmLck (the size of the locked mappings), the resident memory of the locked mappings
(hil.control.rt.locked_resident_kb), threads, and its resident memory by library (from
/proc/self/smaps); after the run VmRSS and VmHWM; the minor page faults of the loop after its
first 200 cycles (getrusage): the price of MCL_ONFAULT, a count not a time; whether pyarrow is
imported; the finalizer child's VmRSS. Every run's record is read back by this (monitor)
process: all its cycles must be there. Memory figures, not timing: a loaded host changes them
little (but the realtime runs may end on a safety stop there; their footprint is measured all
the same). The last line is JSON, with the ratios new / old of the same invocation.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = {  # name: (lock_on_fault, finalizer child)
    "old": (False, False),
    "onfault": (True, False),
    "finalizer": (False, True),
    "new": (True, True),
}
SNAPSHOT_CYCLE = 1500  # in the track phase of the run (enable and approach are over)
FAULTS_FROM_CYCLE = 200


def _status(pid: int | str = "self") -> dict[str, float]:
    """VmRSS, VmHWM, VmLck, VmSize [MB] and Threads of a process."""
    out: dict[str, float] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key = line.split(":")[0]
                if key in ("VmRSS", "VmHWM", "VmLck", "VmSize"):
                    out[key] = round(int(line.split()[1]) / 1024.0, 1)
                elif key == "Threads":
                    out[key] = int(line.split()[1])
    except OSError:
        pass
    return out


def _category(name: str, size_kb: int) -> str:
    """What a mapping of /proc/self/smaps is, for the attribution."""
    base = os.path.basename(name)
    if "llvmlite" in base:
        return "numba/LLVM (libllvmlite.so)"
    if "openblas" in base or "gfortran" in base:
        return "OpenBLAS (numpy, scipy)"
    if "arrow" in base or "parquet" in base:
        return "pyarrow libraries"
    if base.endswith(".live.npy"):
        return "run record (memory map)"
    if name.startswith("/dev/shm/") or "hil-telemetry" in base:
        return "telemetry ring (shared memory)"
    if name == "[heap]":
        return "heap (brk: Python objects, malloc)"
    if name == "[stack]":
        return "main thread stack"
    if name == "":
        # thread stacks are 8 MB anonymous mappings (RLIMIT_STACK); pyarrow's allocator reserves 1 GB
        if size_kb == 8192:
            return "anon: 8 MB mappings (thread stacks)"
        if size_kb >= 512 * 1024:
            return "anon: >= 512 MB mappings (allocator reservations)"
        if size_kb == 65536:
            return "anon: 64 MB mappings (OpenBLAS buffers, malloc arenas)"
        return "anon: other (Python objects, numpy arrays, malloc)"
    if base.startswith("libpython") or base.startswith("python"):
        return "libpython"
    return "other files (libraries, extension modules)"


def _by_library(pid: int) -> dict[str, float]:
    """Resident memory of a process by category [MB], from /proc/PID/smaps."""
    rss: collections.Counter[str] = collections.Counter()
    name, size_kb = "", 0
    with open(f"/proc/{pid}/smaps") as f:
        for line in f:
            head = line.split(maxsplit=5)
            if "-" in head[0] and not head[0].endswith(":"):
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                size_kb = (hi - lo) // 1024
                name = head[5].strip() if len(head) > 5 else ""
            elif head[0] == "Rss:":
                rss[_category(name, size_kb)] += int(head[1])
    return {k: round(v / 1024.0, 1) for k, v in rss.most_common()}


# ------------------------------------------------------------------------------- child
def child(args: argparse.Namespace) -> int:
    """One control process: `--runs` runs, one JSON line each."""
    import contextlib

    from hil.control.rt import RtOptions, realtime
    from hil.data import finalizer
    from hil.ports import free_tcp_port
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    lock_on_fault, use_finalizer = VARIANTS[args.child]
    fin = finalizer.Finalizer.start() if use_finalizer else None
    finalizer.install(fin)
    held = args.mode == "held"
    print(
        json.dumps({"event": "start", "status": _status(), "finalizer_pid": fin.pid if fin else None}),
        flush=True,
    )

    snap: dict = {}
    # The monitor reads this process's /proc files when told: reading smaps here would stall
    # the loop for milliseconds (and count as its faults).
    in_loop = b'{"event": "in_loop"}\n'

    def hook(k: int) -> None:
        if k == FAULTS_FROM_CYCLE:
            snap["faults_from"] = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        elif k == SNAPSHOT_CYCLE:
            os.write(1, in_loop)
        snap["faults_to"] = resource.getrusage(resource.RUSAGE_SELF).ru_minflt

    rt_options = RtOptions(priority=0, lock_memory=True, lock_on_fault=lock_on_fault)
    with realtime(rt_options, pause_gc=False) if held else contextlib.nullcontext():
        for i in range(args.runs):
            table = {
                "rig": {"name": f"footprint-{args.child}", "target": "embedded"},
                "loop": {"mode": "lockstep" if held else "realtime"},
                "realtime": {"priority": 0, "lock_memory": True, "lock_on_fault": lock_on_fault},
                "can": {"interface": "virtual", "channel": f"footprint-{os.getpid()}-{i}"},
                "drives": {"layout": "shared_torque"},
                # a loaded host stalls the process now and then: a run that stops is measured too
                "emulator": {"drive": {"sync_timeout_cycles": 50}},
                "safety": {"feedback_loss_cycles": 50},
                "trajectory": {"cycles": args.cycles},
                "telemetry": {"enabled": args.telemetry, "listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
                "record": {"out_dir": args.out},
            }
            snap.clear()
            t0 = time.monotonic()
            line: dict = {"run": i, "variant": args.child}
            try:
                out = rig.run_rig(
                    rigconfig.build(table, source="bench_footprint"),
                    run_id=f"{args.child}-{i:03d}",
                    log=lambda _m: None,
                    install_signals=False,
                    cycle_hook=hook,
                )
            except rig.RigError as exc:
                line["error"] = str(exc)[:300]
                print(json.dumps(line), flush=True)
                continue
            line.update(
                exit_code=out.result.exit_code,
                end_reason=out.result.end_reason[:120],
                cycles=out.result.cycles,
                record=str(out.record_path),
                faults_in_loop=snap.get("faults_to", 0) - snap.get("faults_from", 0),
                faults_cycles=max(0, out.result.cycles - FAULTS_FROM_CYCLE),
                after=_status(),
                pyarrow_imported="pyarrow" in sys.modules,
                finalizer_rss_mb=_status(fin.pid).get("VmRSS") if fin else None,
                wall_s=round(time.monotonic() - t0, 2),
            )
            print(json.dumps(line), flush=True)
    if fin is not None:
        fin.close()
    return 0


# ------------------------------------------------------------------------------- monitor
def monitor(args: argparse.Namespace) -> int:
    from hil.control.rt import locked_resident_kb
    from hil.data.runlog import read_run

    out_dir = Path(args.out or tempfile.mkdtemp(prefix="hil-footprint-"))
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    results: dict[str, list[dict]] = {}
    for v in variants:
        cmd = [sys.executable, __file__, "--child", v, "--runs", str(args.runs), "--cycles", str(args.cycles),
               "--mode", args.mode, "--out", str(out_dir / v)]  # fmt: skip
        cmd += [] if args.telemetry else ["--no-telemetry"]
        print(f"footprint: {v} ({args.runs} runs, {args.mode})", file=sys.stderr, flush=True)
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        runs, loop_snap = [], {}
        for text in proc.stdout:
            if not text.startswith("{"):
                continue
            d = json.loads(text)
            if d.get("event") == "in_loop":  # the child is at cycle SNAPSHOT_CYCLE of a run
                locked = locked_resident_kb(proc.pid)
                loop_snap = {
                    "loop": _status(proc.pid) | {"locked_resident_mb": round((locked or 0) / 1024, 1)},
                    "by_library": _by_library(proc.pid),
                }
                continue
            if "run" not in d:
                continue
            d.update(loop_snap)
            loop_snap = {}
            if d.get("record"):
                rec, _ = read_run(d["record"])
                d["rows_in_record"] = int(rec.shape[0])
                d["samples_lost"] = d["cycles"] - int(rec.shape[0])
                Path(d["record"]).unlink()
            runs.append(d)
            lp = d.get("loop") or {}
            print(
                f"  run {d['run']}: exit {d.get('exit_code')}, cycles {d.get('cycles')}, in loop RSS "
                f"{lp.get('VmRSS')} MB, locked resident {lp.get('locked_resident_mb')} MB, VmLck "
                f"{lp.get('VmLck')} MB, after RSS {d.get('after', {}).get('VmRSS')} MB HWM "
                f"{d.get('after', {}).get('VmHWM')} MB, faults {d.get('faults_in_loop')}, pyarrow "
                f"{d.get('pyarrow_imported')}, finalizer RSS {d.get('finalizer_rss_mb')} MB"
                + (f", ERROR {d['error']}" if "error" in d else ""),
                file=sys.stderr,
                flush=True,
            )
        err = proc.stderr.read()
        if proc.wait() != 0:
            print(f"  {v}: exit {proc.returncode}: {err[-800:]}", file=sys.stderr)
        results[v] = runs

    def last(v: str, *keys: str) -> float | None:
        runs = [r for r in results.get(v, []) if "error" not in r]
        if not runs:
            return None
        d: object = runs[-1]
        for k in keys:
            d = (d or {}).get(k) if isinstance(d, dict) else None
        return d if isinstance(d, (int, float)) else None

    summary = {
        v: {
            "in_loop_rss_mb": [(r.get("loop") or {}).get("VmRSS") for r in runs],
            "in_loop_locked_resident_mb": [(r.get("loop") or {}).get("locked_resident_mb") for r in runs],
            "in_loop_vm_locked_mb": [(r.get("loop") or {}).get("VmLck") for r in runs],
            "after_rss_mb": [r.get("after", {}).get("VmRSS") for r in runs],
            "hwm_mb": [r.get("after", {}).get("VmHWM") for r in runs],
            "threads_in_loop": [(r.get("loop") or {}).get("Threads") for r in runs],
            "faults_in_loop": [r.get("faults_in_loop") for r in runs],
            "faults_cycles": [r.get("faults_cycles") for r in runs],
            "faults_per_1000_cycles": round(
                1000.0
                * sum(r.get("faults_in_loop") or 0 for r in runs)
                / max(1, sum(r.get("faults_cycles") or 0 for r in runs)),
                1,
            ),
            "finalizer_rss_mb": [r.get("finalizer_rss_mb") for r in runs],
            "pyarrow_imported": [r.get("pyarrow_imported") for r in runs],
            "exit_codes": [r.get("exit_code") for r in runs],
            "samples_lost": sum(r.get("samples_lost", 0) for r in runs),
            "errors": [r["error"] for r in runs if "error" in r],
            "by_library_last_run_mb": next(
                (r["by_library"] for r in reversed(runs) if r.get("by_library")), {}
            ),
        }
        for v, runs in results.items()
    }
    ratios = {}
    for key in (("loop", "VmRSS"), ("loop", "locked_resident_mb"), ("after", "VmHWM")):
        old, new = last("old", *key), last("new", *key)
        if old and new is not None:
            ratios["/".join(key)] = round(new / old, 3)
    print(
        json.dumps(
            {
                "benchmark": "footprint",
                "mode": args.mode,
                "runs": args.runs,
                "cycles": args.cycles,
                "telemetry": args.telemetry,
                "loadavg": os.getloadavg(),
                "variants": summary,
                "ratio_new_over_old_last_run": ratios,
            }
        )
    )
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5, help="runs per control process (default 5)")
    p.add_argument("--cycles", type=int, default=1, help="pick-and-place cycles per run (default 1)")
    p.add_argument("--mode", choices=("realtime", "held"), default="realtime")
    p.add_argument(
        "--variants", default="old,onfault,finalizer,new", help="comma-separated, of " + ",".join(VARIANTS)
    )
    p.add_argument("--no-telemetry", dest="telemetry", action="store_false", help="telemetry off")
    p.add_argument("--out", help="folder for the records (default: a temp folder)")
    p.add_argument("--child", choices=tuple(VARIANTS), help=argparse.SUPPRESS)
    args = p.parse_args()
    if not 1 <= args.runs <= 1000:
        p.error(f"--runs {args.runs}: give 1..1000")
    if not 1 <= args.cycles <= 100:
        p.error(f"--cycles {args.cycles}: give 1..100")
    unknown = [v for v in args.variants.split(",") if v.strip() and v.strip() not in VARIANTS]
    if unknown:
        p.error(f"--variants: unknown {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    if args.child:
        if not args.out:
            p.error("--child needs --out")
        return child(args)
    return monitor(args)


if __name__ == "__main__":
    sys.exit(main())
