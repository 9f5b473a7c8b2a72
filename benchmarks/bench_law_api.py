"""The law API's cost (issue 17, point 9), each figure against a baseline measured in the same
run (this machine is noisy: medians and ratios).

1. `--baseline REV`: the built-in laws through the new API against the code before it (a git
   revision in a temporary worktree), alternated round by round, each in a fresh process:
   - trial: one `hil.science.tune.evaluate` of TVF-RISE on the tuning scenario (225 g, 7.5 G);
   - direct: `hil.science.sim.simulate` of the same reference (the fused loop);
   - lockstep: a whole lockstep `run_rig` over CAN (virtual bus, embedded emulator), per cycle.
2. A pure-Python law (examples/laws/computed_torque.py) in the direct loop and in tuning
   trials, against TVF-RISE's compiled form: trials per second.
3. `--realtime S`: the computed-torque example (numpy) and TVF-RISE in the realtime 1 kHz loop
   (`hil run`, the emulator in the loop's thread as configs/embedded.toml has it), alternated
   run by run: missed deadlines and compute p99 of each.

    python benchmarks/bench_law_api.py --baseline 917c010 --rounds 5 --realtime 20

Run it on a quiet machine (nothing else running). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CT_SPEC = f"{REPO}/examples/laws/computed_torque.py:ComputedTorque"

# Runs in a fresh interpreter in either tree: it must speak both the old and the new API.
PROBE = r"""
import json, sys, time, statistics, tempfile
import numpy as np
try:
    from hil.control.laws import make_law
except ImportError:  # before the law API
    from hil.control.controllers import make_controller as make_law
from hil.science import sim, tune as tn
from hil.rig import rigconfig, runner

reps = int(sys.argv[1])
sc = tn.SCENARIOS["payload_high_speed"]
params, ref, states = tn._setup(sc)
gains = tn.table2_gains("tvf_rise")
tn.evaluate("tvf_rise", gains, sc)  # compile / load the kernels first
trial, direct = [], []
for _ in range(reps):
    t0 = time.perf_counter()
    r = tn.evaluate("tvf_rise", gains, sc)
    trial.append(time.perf_counter() - t0)
    assert not r["failed"]
    law = make_law("tvf_rise")
    t0 = time.perf_counter()
    sim.simulate(params, ref, law, run_state=states)
    direct.append(time.perf_counter() - t0)
cfg = rigconfig.build({"loop": {"mode": "lockstep"}, "can": {"interface": "virtual", "channel": "bench-law"},
                       "trajectory": {"cycles": 1}, "telemetry": {"enabled": False}})
with tempfile.TemporaryDirectory() as d:
    runner.run_rig(cfg, out_dir=d, run_id="warm", log=lambda s: None, install_signals=False)
    t0 = time.perf_counter()
    out = runner.run_rig(cfg, out_dir=d, run_id="t", log=lambda s: None, install_signals=False)
    lock = (time.perf_counter() - t0) / out.result.cycles
print(json.dumps({"trial_s": statistics.median(trial), "direct_s": statistics.median(direct),
                  "lockstep_us_per_cycle": lock * 1e6, "cycles": len(ref)}))
"""


def _probe(tree: Path, reps: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, str(reps)], cwd=tree, capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(tree)}, check=True,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare_revisions(rev: str, rounds: int, reps: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-law-") as tmp:
        base = Path(tmp) / "base"
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "-q", "--detach", str(base), rev], check=True
        )
        try:
            got: dict[str, list[dict]] = {"baseline": [], "new": []}
            for _ in range(rounds):  # alternated: both see the same machine
                got["baseline"].append(_probe(base, reps))
                got["new"].append(_probe(REPO, reps))
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], check=False)
    res: dict = {"baseline_rev": rev, "rounds": rounds}
    for key in ("trial_s", "direct_s", "lockstep_us_per_cycle"):
        b = statistics.median(r[key] for r in got["baseline"])
        n = statistics.median(r[key] for r in got["new"])
        res[f"{key}_baseline"] = round(b, 6)
        res[f"{key}_new"] = round(n, 6)
        res[f"{key}_new_over_baseline"] = round(n / b, 3)
    cycles = got["new"][0]["cycles"]
    res["trial_rtf_new"] = round(cycles * 1e-3 / res["trial_s_new"], 1)
    res["trial_rtf_baseline"] = round(cycles * 1e-3 / res["trial_s_baseline"], 1)
    return res


def python_law_trials(reps: int) -> dict:
    import time

    from hil.control.laws import find_law, make_law
    from hil.science import sim
    from hil.science import tune as tn

    sc = tn.SCENARIOS["payload_high_speed"]
    params, ref, states = tn._setup(sc)
    ct, _ = find_law(CT_SPEC)
    out: dict = {}
    for name, build in (
        ("computed_torque_python", lambda: ct(params=params)),
        ("tvf_rise_compiled", lambda: make_law("tvf_rise")),
    ):
        sim.simulate(params, ref, build(), run_state=states)  # warm
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            sim.simulate(params, ref, build(), run_state=states)
            times.append(time.perf_counter() - t0)
        t = statistics.median(times)
        out[f"{name}_direct_trials_per_s"] = round(1.0 / t, 2)
        out[f"{name}_direct_rtf"] = round(len(ref) * 1e-3 / t, 1)
    gains = {"kp": 1600.0, "kd": 64.0}
    tn.evaluate(CT_SPEC, gains, sc)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        r = tn.evaluate(CT_SPEC, gains, sc)
        times.append(time.perf_counter() - t0)
    assert not r["failed"], r
    out["computed_torque_tune_trials_per_s"] = round(1.0 / statistics.median(times), 2)
    out["python_over_compiled_direct"] = round(
        out["tvf_rise_compiled_direct_trials_per_s"] / out["computed_torque_python_direct_trials_per_s"], 1
    )
    return out


RT_CONFIG = """
[rig]
name = "bench-law-rt"
target = "embedded"
[loop]
mode = "realtime"
[can]
interface = "virtual"
channel = "bench-law-rt"
[drives]
layout = "shared_torque"
[emulator.drive]
sync_timeout_cycles = 50
[trajectory]
accel_g = 2.5
cycles = {cycles}
[telemetry]
enabled = false
"""


def realtime(seconds: float, rounds: int) -> dict:
    import numpy as np

    from hil.data import runlog

    cycles = max(1, round(seconds / rounds / 1.07))  # one pick-and-place cycle ~1.07 s at 2.5 G
    per: dict[str, dict[str, list]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-law-rt-") as tmp:
        cfg = Path(tmp) / "rt.toml"
        cfg.write_text(RT_CONFIG.format(cycles=cycles))
        for r in range(rounds):
            for name, spec in (("tvf_rise", "tvf_rise"), ("computed_torque", CT_SPEC)):
                out = Path(tmp) / f"{name}-{r}"
                argv = [sys.executable, "-m", "hil", "run", "--config", str(cfg), "--controller", spec]
                proc = subprocess.run(
                    [*argv, "--out", str(out)],
                    capture_output=True,
                    text=True,
                    env={**os.environ, "PYTHONPATH": str(REPO)},
                )
                d = per.setdefault(name, {"missed": [], "cycles": [], "compute": [], "exit": []})
                d["exit"].append(proc.returncode)
                path = next(out.glob("*.parquet"), None)
                if path is None:
                    continue
                rec, _ = runlog.read_run(path)
                d["missed"].append(int(np.count_nonzero(rec["missed"])))
                d["cycles"].append(len(rec))
                d["compute"].append(rec["compute_s"])
    res: dict = {"realtime_rounds": rounds, "realtime_traj_cycles_per_run": cycles}
    for name, d in per.items():
        comp = np.concatenate(d["compute"]) if d["compute"] else np.zeros(1)
        n = sum(d["cycles"]) or 1
        res[f"{name}_missed"] = sum(d["missed"])
        res[f"{name}_missed_pct"] = round(100.0 * sum(d["missed"]) / n, 4)
        res[f"{name}_cycles"] = n
        res[f"{name}_compute_p99_us"] = round(float(np.percentile(comp, 99)) * 1e6, 1)
        res[f"{name}_compute_median_us"] = round(float(np.median(comp)) * 1e6, 1)
        res[f"{name}_exit_codes"] = d["exit"]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", metavar="REV", help="git revision before the law API (e.g. 917c010)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=15, help="trials per probe")
    ap.add_argument(
        "--realtime", type=float, default=0.0, metavar="S", help="seconds of realtime runs per law"
    )
    args = ap.parse_args()
    res: dict = {"bench": "law_api"}
    if args.baseline:
        res.update(compare_revisions(args.baseline, args.rounds, args.reps))
        ratios = [res[f"{k}_new_over_baseline"] for k in ("trial_s", "direct_s", "lockstep_us_per_cycle")]
        print("old vs new API (new / baseline time): trial x{}, direct x{}, lockstep x{}".format(*ratios))
    res.update(python_law_trials(args.reps))
    print(f"pure-Python law: {res['computed_torque_python_direct_trials_per_s']} direct trials/s, "
          f"{res['computed_torque_tune_trials_per_s']} tune trials/s")  # fmt: skip
    if args.realtime > 0:
        res.update(realtime(args.realtime, max(2, args.rounds)))
        for name in ("tvf_rise", "computed_torque"):
            print(
                f"realtime {name}: missed {res.get(f'{name}_missed')} of {res.get(f'{name}_cycles')}, "
                f"compute p99 {res.get(f'{name}_compute_p99_us')} us"
            )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
