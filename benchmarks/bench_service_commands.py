"""Does a flood of commands cost the 1 kHz loop anything? (issue 21, point 6)

    python benchmarks/bench_service_commands.py [--windows 6] [--window-s 4] [--rate 100]

One `hil serve` (realtime, sim-target on udp_multicast, telemetry and the control plane on
loopback) runs one long TVF-RISE job; this script, over the real control plane
(`ControlClient`), alternates windows without commands and windows with `--rate` gain
changes per second (alpha1 between 440 and 450: each within the law's max_rate, so each is
applied at once), in the same run. From the job's record, per window: missed deadlines,
compute time (samples in -> torques out) median and p99, wake-up lateness p99, and the
ratio flood / quiet of the medians over the windows. Run it on a quiet machine: the figures
of a loaded one measure the load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _soak_service import config_text, wait_for_service  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", type=int, default=6, help="windows, alternating quiet and flood")
    ap.add_argument("--window-s", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=100.0, help="commands per second in a flood window")
    args = ap.parse_args()
    import numpy as np
    import pyarrow.parquet as pq

    from hil.ports import free_tcp_port
    from hil.telemetry.control_client import ControlClient

    out = Path(tempfile.mkdtemp(prefix="hil-bench-cmds-"))
    port = free_tcp_port()
    cycles = int(args.windows * args.window_s / 1.05) + 4  # path cycles of ~1.07 s each, and spare
    text = config_text("benchcmd", port, out / "runs", 30.0, 10).replace("cycles = 2", f"cycles = {cycles}")
    (out / "serve.toml").write_text(text)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    serve = subprocess.Popen(
        [sys.executable, "-m", "hil", "serve", "--config", str(out / "serve.toml")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(serve.stdout), daemon=True).start()
    windows: list[tuple[str, int, int, int]] = []  # kind, first cycle, last cycle, commands
    with ControlClient("benchcmd", f"tcp/127.0.0.1:{port}", timeout_s=10.0) as c:
        wait_for_service(c, serve, lines)
        assert c.run(controller="tvf_rise")["ok"]
        while c.status()["status"]["state"] != "track":
            time.sleep(0.05)
        time.sleep(1.0)
        for w in range(args.windows):
            kind = "quiet" if w % 2 == 0 else "flood"
            k_first = c.status()["cycle"]
            n = 0
            end = time.monotonic() + args.window_s
            next_t = time.monotonic()
            while time.monotonic() < end:
                if kind == "flood":
                    reply = c.gains_set(alpha1=440.0 if n % 2 else 450.0)
                    assert reply["ok"], reply
                    n += 1
                    next_t += 1.0 / args.rate
                    time.sleep(max(0.0, next_t - time.monotonic()))
                else:
                    time.sleep(0.05)
            k_last = c.status()["cycle"]
            windows.append((kind, k_first, k_last, n))
        c.shutdown()
    serve.wait(120)
    (job,) = sorted((out / "runs").glob("*-job0001-*.parquet"))
    t = pq.read_table(job, columns=["cycle", "missed", "compute_s", "lateness_s", "run_state"])
    cyc = t.column("cycle").to_numpy()
    missed = t.column("missed").to_numpy()
    comp = t.column("compute_s").to_numpy() * 1e6
    late = t.column("lateness_s").to_numpy() * 1e6
    rows = []
    for kind, k0, k1, n in windows:
        sel = (cyc >= k0) & (cyc <= k1)
        rows.append(
            {
                "window": kind,
                "cycles": int(sel.sum()),
                "commands": n,
                "commands_per_s": round(n / (sel.sum() * 1e-3), 1) if sel.sum() else 0.0,
                "missed": int(missed[sel].sum()),
                "compute_median_us": round(float(np.median(comp[sel])), 1),
                "compute_p99_us": round(float(np.percentile(comp[sel], 99)), 1),
                "lateness_p99_us": round(float(np.percentile(late[sel], 99)), 1),
            }
        )
    for r in rows:
        print(
            f"  {r['window']:5s}: {r['cycles']} cycles, {r['commands']} commands "
            f"({r['commands_per_s']}/s), missed {r['missed']}, compute median {r['compute_median_us']} us, "
            f"p99 {r['compute_p99_us']} us, lateness p99 {r['lateness_p99_us']} us"
        )
    summary = {}
    for key in ("compute_median_us", "compute_p99_us", "lateness_p99_us", "missed"):
        q = statistics.median(r[key] for r in rows if r["window"] == "quiet")
        f = statistics.median(r[key] for r in rows if r["window"] == "flood")
        summary[key] = {"quiet": q, "flood": f, "ratio": round(f / q, 3) if q else None}
        print(f"  {key}: quiet {q}, flood {f}, flood / quiet {summary[key]['ratio']}")
    print(json.dumps({"windows": rows, "summary": summary, "record": str(job)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
