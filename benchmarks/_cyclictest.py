"""Run Debian's rt-tests `cyclictest` as the latency floor of this machine.

`find_cyclictest(install=True)` returns the binary's path, installing the `rt-tests` package
with apt-get when we are root and it is missing; otherwise (None, why). `run_cyclictest`
runs one measurement thread at the given interval and returns its latency statistics, read
from cyclictest's JSON output and its histogram (1 us buckets).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path


def find_cyclictest(install: bool = True) -> tuple[str | None, str]:
    """(path, message): the cyclictest binary, installing rt-tests where we may."""
    path = shutil.which("cyclictest")
    if path:
        return path, f"using {path}"
    if not install:
        return None, "cyclictest not found (install Debian's rt-tests: apt-get install rt-tests)"
    if os.geteuid() != 0:
        return None, "cyclictest not found and not root: cannot apt-get install rt-tests"
    if not shutil.which("apt-get"):
        return None, "cyclictest not found and no apt-get to install rt-tests"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    try:
        res = subprocess.run(
            ["apt-get", "install", "-y", "rt-tests"],
            capture_output=True,
            text=True,
            timeout=600,
            env=env,
            check=False,
        )
    except (OSError, subprocess.SubprocessError) as exc:
        return None, f"apt-get install rt-tests failed: {exc}"
    path = shutil.which("cyclictest")
    if path:
        return path, f"installed rt-tests: {path}"
    tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
    return None, f"apt-get install rt-tests failed (exit {res.returncode}): {tail[0]}"


def _may_use_fifo(priority: int) -> bool:
    if os.geteuid() == 0:
        return True
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        return soft == resource.RLIM_INFINITY or soft >= priority
    except (ImportError, OSError, AttributeError):
        return False


def _percentile_from_hist(hist: dict[int, int], total: int, q: float) -> float | None:
    """Smallest latency bucket [us] at or below which q % of the cycles lie; None if it is in
    the overflow (above the histogram's range)."""
    if total <= 0:
        return None
    target = q / 100.0 * total
    acc = 0
    for us in sorted(hist):
        acc += hist[us]
        if acc >= target:
            return float(us)
    return None


def run_cyclictest(
    binary: str,
    seconds: float,
    interval_us: int = 1000,
    priority: int | None = 80,
    cpu: int | None = None,
    histogram_us: int = 10_000,
) -> dict:
    """One cyclictest thread at `interval_us` for `seconds`; latency statistics in us."""
    loops = max(1, round(seconds * 1e6 / interval_us))
    fifo = priority is not None and _may_use_fifo(priority)
    with tempfile.TemporaryDirectory(prefix="cyclictest-") as tmp:
        jpath = Path(tmp) / "out.json"
        cmd = [binary, "-t1", f"-i{interval_us}", "-l", str(loops), "-q", f"-h{histogram_us}"]
        cmd.append(f"--json={jpath}")
        if fifo:
            cmd += ["-p", str(priority)]
        if os.geteuid() == 0:
            cmd.append("-m")
        if cpu is not None:
            cmd += ["-a", str(cpu)]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds * 3 + 60, check=False)
        if res.returncode != 0 or not jpath.exists():
            raise RuntimeError(f"cyclictest failed (exit {res.returncode}): {res.stderr.strip()[-300:]}")
        doc = json.loads(jpath.read_text())
    th = doc["thread"]["0"]
    hist = {int(k): int(v) for k, v in th.get("histogram", {}).items()}
    cycles = int(th["cycles"])
    in_hist = sum(hist.values())
    overflows = max(0, cycles - in_hist)
    return {
        "cmd": " ".join(cmd[:1] + [c for c in cmd[1:] if not c.startswith("--json")]),
        "cycles": cycles,
        "sched_fifo": fifo,
        "median_us": _percentile_from_hist(hist, cycles, 50),
        "p99_us": _percentile_from_hist(hist, cycles, 99),
        "p999_us": _percentile_from_hist(hist, cycles, 99.9),
        "max_us": float(th["max"]),
        "avg_us": float(th["avg"]),
        "min_us": float(th["min"]),
        "overflows": overflows,
        "histogram": hist,
    }


def merge_histograms(parts: list[dict]) -> dict:
    """Combine several run_cyclictest results (same histogram range) into one."""
    hist: dict[int, int] = {}
    for p in parts:
        for k, v in p["histogram"].items():
            hist[k] = hist.get(k, 0) + v
    cycles = sum(p["cycles"] for p in parts)
    return {
        "cmd": parts[0]["cmd"] if parts else "",
        "cycles": cycles,
        "sched_fifo": all(p["sched_fifo"] for p in parts),
        "median_us": _percentile_from_hist(hist, cycles, 50),
        "p99_us": _percentile_from_hist(hist, cycles, 99),
        "p999_us": _percentile_from_hist(hist, cycles, 99.9),
        "max_us": max((p["max_us"] for p in parts), default=None),
        "avg_us": (sum(p["avg_us"] * p["cycles"] for p in parts) / cycles) if cycles else None,
        "overflows": sum(p["overflows"] for p in parts),
        "histogram": hist,
    }
