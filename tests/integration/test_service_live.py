"""A live rig commanded over its real control plane (`hil ctl`'s client, a real Zenoh session,
the relay process, the shared-memory channel) in lockstep, replayed from a [[schedule]]:
the live run and its replay are equal sample for sample (issue 21, point 4)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hil.data import runlog
from hil.ports import free_tcp_port
from hil.rig import rigconfig
from hil.rig import runner as rig
from hil.telemetry.control_client import ControlClient

RIG = "live-lockstep"


def config(vchannel: str, port: int | None, schedule: list[dict]) -> rigconfig.RigConfig:
    table = {
        "rig": {"name": RIG},
        "loop": {"mode": "lockstep", "settle_s": 0.2, "hold_s": 0.1},
        "can": {"interface": "virtual", "channel": vchannel},
        "trajectory": {"cycles": 12},  # ~13 s of robot time: long enough to be commanded live
        "schedule": schedule,
    }
    if port is None:
        table["telemetry"] = {"enabled": False}
    else:
        table["telemetry"] = {"listen": [f"tcp/127.0.0.1:{port}"]}
        table["control"] = {"enabled": True}
    return rigconfig.build(table)


def records(out: Path) -> dict[str, np.ndarray]:
    parts = [runlog.read_run(p)[0] for p in sorted(out.glob("*.parquet"))]
    cols = ("cycle", "q", "qd", "tau_applied_nm", "tau_cmd_nm", "run_state", "job")
    merged = {c: np.concatenate([r[c] for r in parts]) for c in cols}
    order = np.argsort(merged["cycle"])
    merged = {c: v[order] for c, v in merged.items()}
    merged["alpha1"] = np.concatenate([r["gains"][:, 0] for r in parts])[order]
    return merged


def wait_for(pred, timeout_s: float = 60.0, every_s: float = 0.002):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(every_s)
    raise AssertionError("timed out")


def test_a_live_gain_change_equals_the_same_change_scheduled(tmp_path, vchannel):
    port = free_tcp_port()
    live_out = tmp_path / "live"
    outcome: dict = {}

    def serve() -> None:
        cfg = config(vchannel + "-live", port, [])
        outcome["o"] = rig.run_rig(
            cfg, out_dir=live_out, run_id="l", log=lambda s: None, install_signals=False, serving=True
        )

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    with ControlClient(RIG, f"tcp/127.0.0.1:{port}", timeout_s=20.0) as c:
        wait_for(lambda: _reachable(c), 60.0, 0.05)
        assert c.run()["ok"]
        job = wait_for(lambda: _running_job(c))
        assert job["job"] == 1
        k_run = job["start_cycle"]
        got = c.gains_set(alpha1=400.0)
        assert got["ok"], got
        k_gains = got["cycle"]
        wait_for(lambda: c.status()["cycle"] > k_gains + 200)  # the ramp done, the new gains at work
        down = c.shutdown()
        assert down["ok"], down
        k_down = down["cycle"]
    t.join(120.0)
    live = outcome["o"]
    assert live.result.exit_code == 0, live.result.end_reason
    assert k_run < k_gains < k_down

    schedule = [
        {"at_cycle": k_run, "op": "run"},
        {"at_cycle": k_gains, "op": "gains", "set": {"alpha1": 400.0}},
        {"at_cycle": k_down, "op": "shutdown"},
    ]
    replay_out = tmp_path / "replay"
    replay = rig.run_rig(
        config(vchannel + "-replay", None, schedule), out_dir=replay_out, run_id="r", log=lambda s: None,
        install_signals=False, serving=True,
    )  # fmt: skip
    assert replay.result.exit_code == 0 and replay.result.cycles == live.result.cycles
    a, b = records(live_out), records(replay_out)
    assert a["alpha1"][k_gains - 1] == 450.0 and a["alpha1"][k_gains + 100] == 400.0
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def _reachable(c: ControlClient) -> bool:
    try:
        return bool(c.status().get("ok"))
    except Exception:
        return False


def _running_job(c: ControlClient):
    svc = c.status()["status"]["service"]
    jobs = [j for j in svc["jobs"] if j.get("start_cycle") is not None]
    return jobs[-1] if svc["job"] and jobs else None


def test_a_thousand_commands_a_second_reach_the_running_loop_and_its_record(tmp_path, vchannel):
    """1000 gain changes a second for 2 s into the running loop (issue 21, point 6), sent as a
    client does without waiting for each reply (a raw Zenoh session's gets): every command gets
    exactly one reply; those the loop answered (a cycle in the reply) are each an event of the
    record at that cycle, in order; the relay's own refusals ("busy") never reached the loop;
    the run is unharmed."""
    import zenoh

    from hil.telemetry.control import client_config_json5

    port = free_tcp_port()
    out = tmp_path / "flood"
    cfg = tmp_path / "flood.toml"
    # the service as its own process (as `hil serve` runs): the sender here shares no GIL with it
    cfg.write_text(
        f'[rig]\nname = "{RIG}"\ntarget = "embedded"\n[loop]\nmode = "lockstep"\nsettle_s = 0.2\n'
        f'[can]\ninterface = "virtual"\nchannel = "{vchannel}"\n[trajectory]\ncycles = 60\n'
        f'[telemetry]\nlisten = ["tcp/127.0.0.1:{port}"]\n[control]\nenabled = true\n'
        f'[record]\nout_dir = "{out}"\n'
    )
    serve = subprocess.Popen(
        [sys.executable, "-m", "hil", "serve", "--config", str(cfg)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        with ControlClient(RIG, f"tcp/127.0.0.1:{port}", timeout_s=20.0) as c:
            wait_for(lambda: _reachable(c), 90.0, 0.1)
            assert c.run()["ok"]
            wait_for(lambda: _running_job(c))
            session = zenoh.open(zenoh.Config.from_json5(client_config_json5(f"tcp/127.0.0.1:{port}")))
            try:
                rate_hz, n = 1000, 2000
                pending = []
                t0 = time.monotonic()
                for i in range(n):
                    while time.monotonic() < t0 + i / rate_hz:
                        time.sleep(0.0002)
                    payload = json.dumps({"set": {"alpha1": 440.0 + (i % 2) * 10.0}, "id": f"f{i}"}).encode()
                    pending.append(session.get(f"hil/{RIG}/control/gains", payload=payload, timeout=20.0))
                sent_s = time.monotonic() - t0
                replies = [[json.loads(r.ok.payload.to_bytes()) for r in h if r.ok] for h in pending]
            finally:
                session.close()
            assert c.shutdown()["ok"]
        text, _ = serve.communicate(timeout=120)
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()
    assert serve.returncode == 0, text[-2000:]
    assert sent_s < 3.0, sent_s  # the rate held, roughly
    assert all(len(r) == 1 for r in replies), "a command without exactly one reply"
    every = [r[0] for r in replies]
    by_loop = [r for r in every if r.get("cycle") is not None]
    by_relay = [r for r in every if r.get("cycle") is None]
    assert all(r["error"].startswith("busy") for r in by_relay), by_relay[:3]
    assert all(r["ok"] for r in by_loop), [r for r in by_loop if not r["ok"]][:3]
    assert len(by_loop) > n / 2  # most of them reached the loop
    events = []
    for p in sorted(out.glob("*.events.jsonl")):
        events += [json.loads(line) for line in p.read_text().splitlines()]
    recorded = [(e["id"], e["cycle"]) for e in events if e["kind"] == "command" and e["op"] == "gains"]
    assert recorded == [(r["id"], r["cycle"]) for r in by_loop]  # each one, at its cycle, in order
