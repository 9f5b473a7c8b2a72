"""Start-up of a rig with its emulator as its own process: from `hil run` to the emulator's
"ready" (the master's "emulator: sim-target process ..." line), to the end of bring-up
("drives: ..."), and the whole run, of a short lockstep run on a udp_multicast bus of its own.

    python benchmarks/bench_rig_start.py [--runs 5] [--baseline REV]

`--baseline REV` runs the same at a git revision of this repository too (a temporary
worktree), alternated run by run with the working tree so that both see the same machine,
and prints the ratios. Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CONFIG = """
[rig]
name = "bench-start"
target = "sim-target"
[loop]
mode = "lockstep"
[can]
interface = "udp_multicast"
channel = ""
port = 0
[trajectory]
cycles = 1
[telemetry]
enabled = false
"""

MARKS = {"ready": "emulator: sim-target process", "brought up": "drives: nodes"}


def once(tree: Path, cfg: Path, out: Path) -> dict[str, float]:
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "run", "--config", str(cfg), "--out", str(out)],
        cwd=tree,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONPATH": str(tree)},
    )
    got: dict[str, float] = {}
    assert proc.stdout is not None
    for line in proc.stdout:
        for name, mark in MARKS.items():
            if line.startswith(mark) and name not in got:
                got[name] = time.perf_counter() - t0
    if proc.wait() != 0:
        raise SystemExit(f"the run in {tree} failed")
    got["whole run"] = time.perf_counter() - t0
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--baseline", help="a git revision to compare with (run alternately)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "rig.toml"
        cfg.write_text(CONFIG)
        trees = {"working tree": REPO}
        if args.baseline:
            wt = Path(tmp) / "baseline"
            subprocess.run(
                ["git", "-C", str(REPO), "worktree", "add", "-q", "--detach", str(wt), args.baseline],
                check=True,
            )
            trees[f"baseline {args.baseline}"] = wt
        try:
            res: dict[str, list[dict[str, float]]] = {k: [] for k in trees}
            for _ in range(args.runs):
                for name, tree in trees.items():
                    res[name].append(once(tree, cfg, Path(tmp) / "runs"))
            med = {n: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for n, rs in res.items()}
            for name, m in med.items():
                print(
                    f"{name}: "
                    + ", ".join(f"{k} {v:.2f} s" for k, v in m.items())
                    + f" (median of {args.runs})"
                )
            if args.baseline:
                new, old = med["working tree"], med[f"baseline {args.baseline}"]
                print(
                    "ratio baseline / working tree: " + ", ".join(f"{k} {old[k] / new[k]:.2f}x" for k in new)
                )
        finally:
            if args.baseline:
                subprocess.run(
                    ["git", "-C", str(REPO), "worktree", "remove", "--force", str(Path(tmp) / "baseline")],
                    check=False,
                )


if __name__ == "__main__":
    main()
