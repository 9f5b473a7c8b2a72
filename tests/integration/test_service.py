"""A live rig (`hil serve`, hil.control.service) in lockstep over CAN against the emulator:
jobs one after another while the loop never stops, bumpless hand-overs, live gain changes
validated and rate-limited, the supervisor's stops, commands during a stop, records that keep
every cycle (issue 21, points 1, 2, 4, 6, 8)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.config import ConfigError
from hil.control.laws.tvf_rise import TVFRISE
from hil.control.safety import EXIT_CONTROLLED_STOP, EXIT_IMMEDIATE_STOP, EXIT_OPERATOR_STOP
from hil.data import runlog
from hil.data.record import RUN_STATE_IDLE
from hil.rig import rigconfig
from hil.rig import runner as rig

# The largest torque change from one cycle to the next over a hand-over (hold law -> law, law
# -> law, law -> hold law: the hand-over cycle and the blend after it) [N m]: 0.4 % of the
# 23 N m limit. The laws' own tracking of the 2.5 G path changes the torque by up to 0.22 N m
# a cycle here (measured on this test's run); a hand-over without the bumpless start steps by
# the difference of the two laws' torques (the negative control below).
HANDOVER_STEP_BOUND_NM = 0.1


def config(vchannel: str, schedule: list[dict], **sections) -> rigconfig.RigConfig:
    base = {
        "loop": {"mode": "lockstep", "settle_s": 0.2, "hold_s": 0.1},
        "can": {"interface": "virtual", "channel": vchannel},
        "trajectory": {"cycles": 1},
        "telemetry": {"enabled": False},
        "schedule": schedule,
    }
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return rigconfig.build(base)


def serve(cfg, out: Path):
    outcome = rig.run_rig(
        cfg, out_dir=out, run_id="s", log=lambda s: None, install_signals=False, serving=True
    )
    files = sorted(out.glob("*.parquet"))
    parts = [runlog.read_run(p) for p in files]
    cols = ("cycle", "tau_applied_nm", "run_state", "job", "q")
    merged = {c: np.concatenate([r[c] for r, _ in parts]) for c in cols}
    order = np.argsort(merged["cycle"])
    merged = {c: v[order] for c, v in merged.items()}
    events = []
    for p in sorted(out.glob("*.events.jsonl")):
        events += [json.loads(line) for line in p.read_text().splitlines()]
    assert not list(out.glob("*.live.*")), "every record finalized, the spare discarded"
    return outcome, merged, parts, events


def commands(events, **match):
    return [e for e in events if e["kind"] == "command" and all(e.get(k) == v for k, v in match.items())]


def max_step(tau: np.ndarray, k: int, after: int) -> float:
    """The largest |tau[i] - tau[i-1]| for i in k-1 .. k+after (every joint)."""
    d = np.abs(np.diff(tau[k - 2 : k + after + 1], axis=0))
    return float(d.max())


def test_jobs_one_after_another_with_bumpless_hand_overs(vchannel, tmp_path):
    schedule = [
        {"at_cycle": 150, "op": "run"},  # hold law -> TVF-RISE
        {"at_cycle": 1300, "op": "run", "controller": "rise"},  # TVF-RISE -> RISE mid-path
        {"at_cycle": 2100, "op": "hold"},  # RISE -> hold law
        {"at_cycle": 2400, "op": "run", "controller": "pd"},  # hold law -> PD (no integral: blended)
        {"at_cycle": 2900, "op": "hold"},
        {"at_cycle": 3100, "op": "shutdown"},
    ]
    cfg = config(vchannel, schedule)
    outcome, rec, parts, events = serve(cfg, tmp_path)
    assert outcome.result.exit_code == 0, outcome.result.end_reason
    assert outcome.result.end_reason.startswith("shutdown at cycle 3100 (schedule)")
    # The loop never stopped: every cycle from 0 to the last is in exactly one record.
    n = outcome.result.cycles
    np.testing.assert_array_equal(rec["cycle"], np.arange(n))
    jobs = [m.get("metadata", {}).get("job") for _, m in parts]
    assert sorted(j for j in jobs if j) == [1, 2, 3]
    assert rec["job"][150] == 1 and rec["job"][1300] == 2 and rec["job"][2400] == 3
    assert rec["run_state"][149] == RUN_STATE_IDLE and rec["run_state"][2200] == RUN_STATE_IDLE
    tau = rec["tau_applied_nm"]
    blend = round(cfg.safety.blend_s / cfg.loop.period_s)
    for k in (150, 1300, 2100, 2400, 2900):
        step = max_step(tau, k, blend + 2)
        assert step <= HANDOVER_STEP_BOUND_NM, (k, step)
    # The RISE laws start their integral from the torque applied (Law.start_from): their first
    # torque is the last one sent, exactly.
    for k in (150, 1300):
        np.testing.assert_allclose(tau[k], tau[k - 1], rtol=0, atol=1e-12)
    ends = {e["job"]: e["end_reason"] for e in events if e["kind"] == "job_end"}
    assert ends == {1: "replaced by job 2", 2: "held by schedule command", 3: "held by schedule command"}
    starts = [(e["job"], e["controller"], e["cycle"]) for e in events if e["kind"] == "job_start"]
    assert starts == [(1, "tvf_rise", 150), (2, "rise", 1300), (3, "pd", 2400)]


class NaiveTVFRISE(TVFRISE):
    """TVF-RISE without the bumpless start: the negative control of the hand-over bound."""

    name = "naive_tvf_rise"

    def start_from(self, tau_now):
        return False


def test_the_hand_over_bound_fails_without_the_bumpless_start(vchannel, tmp_path):
    schedule = [
        {"at_cycle": 150, "op": "run", "controller": f"{__name__}:NaiveTVFRISE"},
        {"at_cycle": 400, "op": "shutdown"},
    ]
    cfg = config(vchannel, schedule, safety={"blend_s": 0.0})
    outcome, rec, _, _ = serve(cfg, tmp_path)
    assert outcome.result.exit_code == 0, outcome.result.end_reason
    step = max_step(rec["tau_applied_nm"], 150, 3)
    assert step > 3 * HANDOVER_STEP_BOUND_NM, step


def test_gain_changes_are_validated_rate_limited_and_recorded(vchannel, tmp_path):
    schedule = [
        {"at_cycle": 100, "op": "run"},
        {"at_cycle": 900, "op": "gains", "set": {"alpha1": 1e9}},  # out of range
        {"at_cycle": 950, "op": "gains", "set": {"nope": 1.0}},  # no such gain
        {"at_cycle": 1000, "op": "gains", "set": {"alpha1": 400.0}},  # 450 -> 400 at 2000 /s
        {"at_cycle": 1100, "op": "gains", "set": {"eps1": 0.6}},  # 0.65 -> 0.6 at 5 /s: 10 ms
        {"at_cycle": 1500, "op": "shutdown"},
    ]
    cfg = config(vchannel, schedule)
    outcome, _, parts, events = serve(cfg, tmp_path)
    assert outcome.result.exit_code == 0, outcome.result.end_reason
    bad = commands(events, outcome="refused")
    assert [e["cycle"] for e in bad] == [900, 950]
    assert "alpha1: 1000000000.0 is out of range" in bad[0]["reason"]
    assert "no gain 'nope'" in bad[1]["reason"]
    (job,) = [r for r, m in parts if m.get("metadata", {}).get("job") == 1]
    k0 = int(job["cycle"][0])
    alpha1 = job["gains"][:, 0]  # the declaration's order: alpha1 first
    at = lambda k: alpha1[k - k0]  # noqa: E731
    assert at(999) == 450.0 and at(900) == 450.0  # the refused changes changed nothing
    ramp = commands(events, outcome="rate_limited")
    assert [e["cycle"] for e in ramp] == [1000, 1100]
    n = 25  # |400 - 450| / 2000 per s = 25 ms
    np.testing.assert_allclose([at(1000 + i) for i in range(n)], 450.0 - 50.0 * np.arange(1, n + 1) / n)
    assert at(1000 + n) == 400.0 and at(1400) == 400.0
    eps1 = job["gains"][:, 4]
    assert eps1[1099 - k0] == 0.65 and eps1[1109 - k0] == pytest.approx(0.6) and eps1[1300 - k0] == 0.6
    gain_events = [e for e in events if e["kind"] == "gains"]
    assert [e["cycle"] for e in gain_events] == [1000 + n - 1, 1109]


def test_a_destabilising_gain_change_is_stopped_by_the_supervisor(vchannel, tmp_path):
    schedule = [
        {"at_cycle": 100, "op": "run", "controller": "pd"},
        {"at_cycle": 700, "op": "gains", "set": {"kp": 90000.0}},  # kp dt^2 / J far beyond 0.15
    ]
    cfg = config(vchannel, schedule)
    outcome, rec, _, events = serve(cfg, tmp_path)
    assert outcome.result.exit_code in (EXIT_CONTROLLED_STOP, EXIT_IMMEDIATE_STOP), outcome.result.end_reason
    assert "safety stop" in outcome.result.end_reason
    assert commands(events, op="gains")[0]["outcome"] == "accepted"
    stop = [e for e in events if e["kind"] == "job_end"]
    assert not stop  # the job did not end normally: the supervisor's stop ended the service
    assert int(rec["cycle"][-1]) == outcome.result.cycles - 1


def test_commands_during_a_stop_are_refused_and_change_nothing(vchannel, tmp_path):
    schedule = [
        {"at_cycle": 100, "op": "run"},
        {"at_cycle": 800, "op": "stop", "category": 1},
        {"at_cycle": 805, "op": "gains", "set": {"alpha1": 400.0}},
        {"at_cycle": 806, "op": "run", "controller": "rise"},
        {"at_cycle": 807, "op": "shutdown"},
    ]
    outcome, _, parts, events = serve(config(vchannel, schedule), tmp_path)
    assert outcome.result.exit_code == EXIT_OPERATOR_STOP, outcome.result.end_reason
    refused = commands(events, outcome="refused")
    assert [e["op"] for e in refused] == ["gains", "run", "shutdown"]
    assert all("a safety stop (category 1) is in progress" in e["reason"] for e in refused)
    (job,) = [r for r, m in parts if m.get("metadata", {}).get("job") == 1]
    assert (job["gains"][:, 0][~np.isnan(job["gains"][:, 0])] == 450.0).all()


def test_estop_takes_the_torque_off_at_once(vchannel, tmp_path):
    schedule = [{"at_cycle": 100, "op": "run"}, {"at_cycle": 800, "op": "estop"}]
    outcome, rec, _, _ = serve(config(vchannel, schedule), tmp_path)
    assert outcome.result.exit_code == EXIT_OPERATOR_STOP and "category 0" in outcome.result.end_reason
    assert (rec["tau_applied_nm"][800:] == 0.0).all()


def test_the_hold_law_record_rotates_and_nothing_grows(vchannel, tmp_path):
    schedule = [{"at_cycle": 100 + 300 * i, "op": "run", "cycles": 1} for i in range(4)]
    schedule += [{"at_cycle": 4600, "op": "shutdown"}]
    cfg = config(vchannel, schedule, service={"idle_record_s": 1.0, "history": 2})
    outcome, rec, parts, _ = serve(cfg, tmp_path)
    assert outcome.result.exit_code == 0, outcome.result.end_reason
    np.testing.assert_array_equal(rec["cycle"], np.arange(outcome.result.cycles))
    idle = [m for _, m in parts if m.get("metadata", {}).get("service_record") == "idle"]
    assert len(idle) >= 3  # ~3 s of hold law at the end, rotated every second
    svc = outcome.summary["service"]
    assert len(svc["jobs"]) == 2 and svc["jobs"][-1]["job"] == 4  # bounded history


def test_hil_run_is_a_service_of_one_job(vchannel, tmp_path):
    schedule = [
        {"at_cycle": 700, "op": "gains", "set": {"alpha1": 400.0}},
        {"at_cycle": 710, "op": "run", "controller": "rise"},
    ]
    cfg = config(vchannel, schedule)
    events = []
    out = rig.run_rig(
        cfg, out_dir=tmp_path, run_id="r", log=lambda s: None, install_signals=False,
        on_loop=lambda loop: setattr(loop, "on_event", lambda kind, f: events.append((kind, f))),
    )  # fmt: skip
    assert out.result.exit_code == 0
    records, _ = runlog.read_run(out.record_path)
    assert records["gains"][699, 0] == 450.0 and records["gains"][760, 0] == 400.0
    refused = [f for kind, f in events if kind == "command" and f["outcome"] == "refused"]
    assert len(refused) == 1 and "`hil run` runs one job" in refused[0]["reason"]


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"op": "gains", "set": {"alpha1": 1.0}}, "give exactly one of at_cycle or at_s"),
        ({"at_cycle": -1, "op": "hold"}, "at_cycle: -1 is not a cycle number"),
        ({"at_s": 1.0, "op": "fly"}, "unknown op 'fly'"),
        ({"at_s": 1.0, "op": "gains", "set": {}}, 'give "set"'),
        ({"at_s": 1.0, "op": "stop", "category": 2}, "category 2 is not 0 or 1"),
        ({"at_s": 1.0, "op": "status"}, "not a schedule entry"),
    ],
)
def test_schedule_errors_name_the_entry(entry, message):
    with pytest.raises(ConfigError) as err:
        rigconfig.build({"schedule": [{"at_cycle": 5, "op": "hold"}, entry]})
    assert "schedule[1]" in str(err.value) and message in str(err.value)
