"""A live rig commanded over its real control plane (`hil ctl`'s client, a real Zenoh session,
the relay process, the shared-memory channel) in lockstep, replayed from a [[schedule]]:
the live run and its replay are equal sample for sample (issue 21, point 4)."""

from __future__ import annotations

import json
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


def test_a_flood_of_commands_from_two_clients_is_answered_and_recorded(tmp_path, vchannel):
    """Two clients command the running loop as fast as they can (issue 21 point 6: far above
    1000 commands per second in lockstep): every command gets exactly one reply; each one the
    loop answered (a cycle in the reply) is an event in the records; the relay's own refusals
    ("busy", cycle null) never reached the loop; the run is unharmed."""
    port = free_tcp_port()
    out = tmp_path / "flood"
    outcome: dict = {}

    def serve() -> None:
        outcome["o"] = rig.run_rig(
            config(vchannel, port, []), out_dir=out, run_id="f", log=lambda s: None,
            install_signals=False, serving=True,
        )  # fmt: skip

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    replies: list[list[dict]] = [[], []]
    with ControlClient(RIG, f"tcp/127.0.0.1:{port}", timeout_s=20.0) as c:
        wait_for(lambda: _reachable(c), 60.0, 0.05)
        assert c.run()["ok"]
        wait_for(lambda: _running_job(c))

        def flood(i: int) -> None:
            with ControlClient(RIG, f"tcp/127.0.0.1:{port}", timeout_s=20.0) as ci:
                end = time.monotonic() + 1.5
                n = 0
                while time.monotonic() < end:
                    n += 1
                    if n % 10 == 0:
                        replies[i].append(ci.status())
                    else:
                        replies[i].append(ci.gains_set(alpha1=440.0 + (n % 2) * 10.0))

        floods = [threading.Thread(target=flood, args=(i,)) for i in range(2)]
        t_flood = time.monotonic()
        for f in floods:
            f.start()
        for f in floods:
            f.join(60.0)
        flood_s = time.monotonic() - t_flood
        assert c.shutdown()["ok"]
    t.join(120.0)
    assert outcome["o"].result.exit_code == 0, outcome["o"].result.end_reason
    every = replies[0] + replies[1]
    assert len(every) / flood_s > 200  # what two clients of one host send, one at a time each
    by_loop = [r for r in every if r.get("cycle") is not None]
    assert all("ok" in r for r in every)
    assert all(r["ok"] for r in by_loop if r["op"] == "gains")  # within max_rate: applied at once
    events = []
    for p in out.glob("*.events.jsonl"):
        events += [json.loads(line) for line in p.read_text().splitlines()]
    gains_events = [e for e in events if e["kind"] == "command" and e["op"] == "gains"]
    assert len(gains_events) == sum(1 for r in by_loop if r["op"] == "gains")
    assert sorted(e["cycle"] for e in gains_events) == sorted(
        r["cycle"] for r in by_loop if r["op"] == "gains"
    )
