"""Start-up cost of python-can in a fresh process: plain `import can` (python-can imports its
.mf4 writer's asammdf, and with it pandas, canmatrix, numexpr) against `import drivers, can`
(drivers.pycan defers asammdf until a .mf4 log is opened), and the import of a sim-target.

    python benchmarks/bench_startup.py [--runs 15]

Prints the median of each over fresh interpreters, alternated so that both see the same
machine, and the ratio. Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CASES = {
    "import can (python-can alone)": "import can",
    "import drivers, can (asammdf deferred)": "import drivers, can",
    "import sim_target.cli, sim_target.emulator (a sim-target)": "import sim_target.cli, sim_target.emulator",
}


def once(code: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args()
    base = once("pass")
    times: dict[str, list[float]] = {k: [] for k in CASES}
    empty: list[float] = []
    for _ in range(args.runs):
        empty.append(once("pass"))
        for name, code in CASES.items():
            times[name].append(once(code))
    e = statistics.median(empty)
    print(
        f"python -c pass (the interpreter alone): median {e * 1e3:.0f} ms over {args.runs} "
        f"(first {base * 1e3:.0f} ms)"
    )
    med = {k: statistics.median(v) for k, v in times.items()}
    for name, m in med.items():
        print(f"{name}: median {m * 1e3:.0f} ms, {(m - e) * 1e3:.0f} ms over the interpreter")
    plain, lean = (med[k] - e for k in list(CASES)[:2])
    print(f"ratio python-can alone / deferred (over the interpreter): {plain / lean:.2f}x")


if __name__ == "__main__":
    main()
