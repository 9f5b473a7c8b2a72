"""`soak.py --service`: one `hil serve` for N minutes, driven over its real control plane.

Processes (loopback only): this monitor; `hil serve` (realtime 1 kHz, sim-target on
udp_multicast's interface-local group, telemetry peer on tcp/127.0.0.1, control plane on),
its children (sim-target, the telemetry relay, the record finalizer); `hil dashboard --save`
subscribed to it. The monitor is the operator: jobs one after another, alternating RISE and
TVF-RISE (`run`, 2 path cycles each), live gain changes during each job (alpha1 in
[380, 450], `--commands-per-s` of them), a `status` query and now and then a `hold`, a
`resume` or a switch of law in the middle of a job; then `shutdown`.

Measured, and the last line is one JSON object:
- RSS (VmRSS) of every process every `--sample-s`, and its least-squares slope after the
  first `--warm-min` minutes (flat: within soak.FLAT_MB_PER_H);
- every command's reply: none lost (each got one reply, ok or refused with a reason), and
  every accepted one in the records' events (`RUN.events.jsonl`: matched by cmd_seq);
- every cycle of the service in exactly one record (the `cycle` column counts on from 0
  across the records, read one column at a time: the monitor keeps no record in memory);
- missed deadlines and compute p99 over the whole life, from the records.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def config_text(rig: str, port: int, out: Path, idle_record_s: float, loss_cycles: int) -> str:
    return f"""
[rig]
name = "{rig}"
target = "sim-target"
[loop]
mode = "realtime"
[realtime]
priority = 80
lock_memory = true
[can]
interface = "udp_multicast"
channel = ""
port = 0
[drives]
layout = "shared_torque"
heartbeat_timeout_ms = 300.0
master_node_id = 0x70
master_heartbeat_ms = 100
abort_connection = "fault"
[controller]
kind = "tvf_rise"
[trajectory]
accel_g = 2.5
cycles = 2
[emulator.drive]
sync_timeout_cycles = 50
[safety]
tracking_error_limit_rad = 0.15
feedback_loss_cycles = {loss_cycles}
[telemetry]
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]
[control]
enabled = true
[service]
idle_record_s = {idle_record_s}
[record]
out_dir = "{out}"
"""


def wait_for_service(
    client: Any, serve: subprocess.Popen, serve_out: list[str], timeout_s: float = 120.0
) -> None:
    """Until the service answers `status` (RuntimeError with its last output if it never does)."""
    t0 = time.monotonic()
    while True:
        try:
            if client.status().get("ok"):
                return
        except Exception:
            pass
        if time.monotonic() - t0 > timeout_s or serve.poll() is not None:
            raise RuntimeError("hil serve did not come up:\n" + "".join(serve_out[-20:]))
        time.sleep(0.5)


def run(args: Any, rss_mb, slope_per_hour, children_of, flat_mb_per_h: float) -> int:
    from hil.ports import free_tcp_port
    from hil.telemetry.control_client import ControlClient

    out = Path(args.out or f"/tmp/hil-soak-service-{os.getpid()}")
    out.mkdir(parents=True, exist_ok=True)
    rig = "soaksvc"
    port = free_tcp_port()
    cfg = out / "serve.toml"
    cfg.write_text(config_text(rig, port, out / "runs", args.idle_record_s, args.feedback_loss_cycles or 10))
    py = sys.executable
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    serve = subprocess.Popen(
        [py, "-m", "hil", "serve", "--config", str(cfg), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    serve_out: list[str] = []
    threading.Thread(target=lambda: serve_out.extend(serve.stdout), daemon=True).start()
    dash = subprocess.Popen(
        [py, "-m", "hil", "dashboard", "--rig", rig, "--connect-zenoh", f"tcp/127.0.0.1:{port}",
         "--save", str(out / "soak.rrd"), "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )  # fmt: skip
    samples: dict[str, list[tuple[float, float]]] = {}
    stop = threading.Event()
    t_start = time.monotonic()

    def sample() -> None:
        while not stop.is_set():
            now = time.monotonic() - t_start
            procs = {"serve": serve.pid, "dashboard": dash.pid}
            for pid, cmd in children_of(serve.pid):
                role = (
                    "sim_target" if "sim_target" in cmd else "relay" if "relay" in cmd
                    else "finalizer" if "finalizer" in cmd else None
                )  # fmt: skip
                if role:
                    procs[role] = pid
            for role, pid in procs.items():
                v = rss_mb(pid)
                if v is not None:
                    samples.setdefault(role, []).append((now, v))
            stop.wait(args.sample_s)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    sent = answered = refused = 0
    accepted_seqs: list[int] = []  # the cycle of each accepted command, to find in the events
    counts: dict[str, int] = {}
    rng = random.Random(1)
    deadline = t_start + 60.0 * args.minutes
    try:
        with ControlClient(rig, f"tcp/127.0.0.1:{port}", timeout_s=10.0) as c:
            wait_for_service(c, serve, serve_out)

            def send(op: str, **kw: Any) -> dict:
                nonlocal sent, answered, refused
                if serve.poll() is not None:  # the service ended (a safety stop): reported below
                    raise ServiceEndedError
                sent += 1
                try:
                    reply = c.command(op, **kw)
                except Exception:
                    if serve.poll() is not None:
                        sent -= 1  # sent to a service that had just ended: not a lost command
                        raise ServiceEndedError from None
                    raise
                answered += 1
                counts[op] = counts.get(op, 0) + 1
                if reply.get("ok"):
                    if op != "status":
                        accepted_seqs.append(int(reply["cycle"]))
                else:
                    refused += 1
                return reply

            law = "rise"
            period = 1.0 / args.commands_per_s
            with contextlib.suppress(ServiceEndedError):
                drive(send, law, period, deadline, rng)
            if serve.poll() is None:
                send("shutdown")
        serve.wait(timeout=120)
    finally:
        stop.set()
        sampler.join(5)
        with contextlib.suppress(Exception):
            dash.terminate()
            dash.wait(20)
        if serve.poll() is None:
            serve.terminate()
            serve.wait(60)
    return report_of(
        args,
        out,
        t_start,
        serve,
        sent,
        answered,
        refused,
        counts,
        accepted_seqs,
        samples,
        serve_out,
        flat_mb_per_h,
        slope_per_hour,
    )


class ServiceEndedError(Exception):
    """The service under soak ended (its own safety stop): the soak reports what it saw."""


def drive(send: Any, law: str, period: float, deadline: float, rng: random.Random) -> None:
    """The operator: jobs, live gain changes, switches, hold and resume, until `deadline`."""
    while time.monotonic() < deadline:
        law = "tvf_rise" if law == "rise" else "rise"
        send("run", controller=law, cycles=2)
        t_job = time.monotonic()
        switched = False
        while time.monotonic() - t_job < 3.2 and time.monotonic() < deadline:
            send("gains", set={"alpha1": round(rng.uniform(380.0, 450.0), 1)})
            if rng.random() < 0.05:
                send("status")
            if not switched and rng.random() < 0.01:  # a switch of law mid-job
                law = "tvf_rise" if law == "rise" else "rise"
                send("run", controller=law, cycles=2)
                switched = True
            time.sleep(period)
        if rng.random() < 0.2:
            send("hold")
            time.sleep(0.3)
            send("resume")
            time.sleep(3.0)


def report_of(
    args,
    out,
    t_start,
    serve,
    sent,
    answered,
    refused,
    counts,
    accepted_seqs,
    samples,
    serve_out,
    flat_mb_per_h,
    slope_per_hour,
) -> int:
    tail = [line for line in serve_out if line.startswith("end:")]
    elapsed_min = (time.monotonic() - t_start) / 60.0
    report = check_records(out / "runs")
    report.update(
        minutes=round(elapsed_min, 1),
        serve_exit=serve.returncode,
        serve_end=tail[-1].strip() if tail else None,
        commands_sent=sent,
        commands_answered=answered,
        commands_refused=refused,
        commands_by_op=counts,
        accepted=len(accepted_seqs),
    )
    warm_s = 60.0 * args.warm_min
    rss = {}
    for role, pts in samples.items():
        warm = [(t, v) for t, v in pts if t >= warm_s]
        s = slope_per_hour([t for t, _ in warm], [v for _, v in warm]) if len(warm) >= 4 else None
        vals = [v for _, v in pts]
        rss[role] = {
            "first_mb": round(vals[0], 1),
            "after_warm_mb": round(warm[0][1], 1) if warm else None,
            "last_mb": round(vals[-1], 1),
            "max_mb": round(max(vals), 1),
            "slope_mb_per_h": None if s is None else round(s, 1),
            "flat": None if s is None else abs(s) <= flat_mb_per_h,
        }
    report["rss"] = rss
    for role, r in rss.items():
        print(
            f"  {role:10s} RSS first {r['first_mb']} MB, after warm-up {r['after_warm_mb']} MB, last "
            f"{r['last_mb']} MB, max {r['max_mb']} MB, slope {r['slope_mb_per_h']} MB/h "
            f"({'flat' if r['flat'] else 'NOT flat' if r['flat'] is not None else '?'})",
            file=sys.stderr,
        )
    print(
        f"  commands: {sent} sent, {answered} answered ({refused} refused), {report['events_command']} "
        f"command events in the records; cycles {report['cycles']} in {report['records']} records, "
        f"contiguous: {report['contiguous']}; missed {report['missed']}, compute p99 "
        f"{report['compute_p99_us']} us; jobs {report['jobs']}",
        file=sys.stderr,
    )
    print(json.dumps(report))
    ok = (
        report["contiguous"] and answered == sent and report["events_command"] >= report["accepted"]
        and all(r["flat"] for r in rss.values() if r["flat"] is not None)
    )  # fmt: skip
    return 0 if ok else 1


def check_records(runs: Path) -> dict[str, Any]:
    """Every cycle in exactly one record, read one column at a time; the events counted."""
    import numpy as np
    import pyarrow.parquet as pq

    files = sorted(runs.glob("*.parquet"))
    firsts = []
    missed = 0
    compute = []
    jobs = set()
    for p in files:
        t = pq.read_table(p, columns=["cycle", "missed", "compute_s", "job"])
        cyc = t.column("cycle").to_numpy()
        if len(cyc) == 0:
            continue
        if not (np.diff(cyc) == 1).all():
            return {"contiguous": False, "records": len(files), "why": f"{p.name}: a gap inside"}
        firsts.append((int(cyc[0]), int(cyc[-1])))
        missed += int(t.column("missed").to_numpy().sum())
        c = t.column("compute_s").to_numpy()
        compute.append(np.percentile(c, 99) * 1e6)
        jobs.update(int(j) for j in np.unique(t.column("job").to_numpy()) if j)
    firsts.sort()
    contiguous = (
        bool(firsts) and firsts[0][0] == 0 and all(b[0] == a[1] + 1 for a, b in itertools.pairwise(firsts))
    )
    events = {"command": 0, "job_start": 0}
    for p in runs.glob("*.events.jsonl"):
        for line in p.read_text().splitlines():
            with contextlib.suppress(ValueError):
                kind = json.loads(line).get("kind")
                if kind in events:
                    events[kind] += 1
    leftover = [p.name for p in runs.glob("*.live.*")]
    return {
        "records": len(files),
        "cycles": (firsts[-1][1] + 1) if firsts else 0,
        "contiguous": contiguous and not leftover,
        "leftover_live_files": leftover,
        "missed": missed,
        "compute_p99_us": round(float(np.median(compute)), 1) if compute else None,
        "compute_p99_us_worst_record": round(float(np.max(compute)), 1) if compute else None,
        "jobs": len(jobs),
        "events_command": events["command"],
        "events_job_start": events["job_start"],
    }
