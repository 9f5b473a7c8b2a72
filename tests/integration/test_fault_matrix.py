"""The fault matrix (hil.science.faultmatrix), reduced: each case is a complete lockstep run with a
fault injected, its reaction read back from the run record and checked against the bound of
docs/faults.md; the emulator process SIGKILLed mid-run; `hil faults` itself; and reactions at
the edges of the matrix (each test's docstring says what is expected and why)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers import objects as obj
from hil.control.safety import EXIT_IMMEDIATE_STOP, EXIT_OK, Reason
from hil.data import runlog
from hil.ports import free_tcp_port
from hil.rig import rigconfig
from hil.rig import runner as rig
from hil.rig.bus_faults import FaultableBus
from hil.science import faultmatrix as fm

ROOT = Path(__file__).resolve().parents[2]

# (case, exact cycles from the fault to the stop or None for no stop, reason that must be there)
REDUCED = [  # (a run without a fault: test_can_loop_safety.py::test_completed_lockstep_run_over_can)
    ("tpdo1 burst below threshold", None, None),
    ("tpdo1 burst at threshold", 2, Reason.FEEDBACK_LOSS),  # the 3rd missing sample stops
    ("late tpdo1 (one)", None, None),
    ("corrupt tpdo1 (large)", 0, Reason.IMPLAUSIBLE_FEEDBACK),
    ("babbling node", 2, Reason.FEEDBACK_LOSS),
    # (an EMCY and a large glitch: test_can_loop_safety.py and the glitch-after-a-loss test below)
    ("stuck drive", 2, Reason.FEEDBACK_LOSS),
]


def _check_record(r: fm.CaseResult, out: Path) -> None:
    """The record of the case reads back: every cycle, and it says why the run ended."""
    assert Path(r.record).parent == out
    records, meta = runlog.read_run(r.record)
    assert len(records) == r.cycles == r.rows and r.samples_lost == 0
    assert meta["end_reason"] == r.end_reason
    assert np.array_equal(records["cycle"], np.arange(len(records)))


@pytest.mark.parametrize(("name", "cycles", "reason"), REDUCED, ids=[c[0] for c in REDUCED])
def test_reduced_matrix_case_reacts_as_documented(tmp_path: Path, name: str, cycles, reason) -> None:
    (case,) = fm.select([name])
    r = fm.run_case(case, tmp_path)
    assert r.ok, r.problems
    assert r.clean_exit
    _check_record(r, tmp_path)
    if cycles is None:
        assert r.stop_cycle is None and r.exit_code == EXIT_OK, r.end_reason
    else:
        assert r.stop_category == 0 and r.exit_code == EXIT_IMMEDIATE_STOP
        assert r.stop_flags & reason, r.reasons
        assert r.cycles_to_stop == cycles, r.end_reason
        assert r.fault_cycle == case.at_cycle == fm.FAULT_CYCLE
    if name == "tpdo1 burst below threshold":
        assert r.counters["missing"] == [0, 2, 0]  # counted, held, tolerated
    if name == "late tpdo1 (one)":
        assert r.counters["missing"][1] == 1 and r.counters["duplicate"][1] == 1


def test_sim_target_process_sigkilled_mid_run_is_a_feedback_loss_stop(tmp_path: Path) -> None:
    (case,) = fm.select(["sim-target killed"])
    r = fm.run_case(case, tmp_path)
    assert r.ok, r.problems
    assert r.counters["sim_target_returncode"] == -9  # it really was SIGKILLed
    assert r.stop_flags & Reason.FEEDBACK_LOSS and r.stop_category == 0
    assert 0 <= r.cycles_to_stop <= case.expect.max_cycles
    _check_record(r, tmp_path)
    assert "feedback_loss" in r.end_reason


def test_hil_faults_command_writes_the_table(tmp_path: Path) -> None:
    out = tmp_path / "m"
    cmd = [sys.executable, "-m", "hil", "faults", "--out", str(out), "--only", "bus-off"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "bus-off" in p.stdout and "bus_error" in p.stdout and "1 cases in" in p.stdout
    doc = json.loads((out / "faults.json").read_text())
    assert doc["all_ok"] and [c["name"] for c in doc["cases"]] == ["bus-off"]
    (off,) = doc["cases"]
    assert off["samples_lost"] == 0 and off["cycles_to_stop"] == 0 and off["clean_exit"]
    assert off["stop_category"] == 0 and "bus_error" in off["reasons"]
    md = (out / "faults.md").read_text()
    assert "| bus-off |" in md and "All 1 cases as expected." in md
    assert runlog.read_run(off["record"])[0].shape[0] == off["cycles"]


# ------------------------------------------------------------------ reactions at the edges
def _cfg(channel: str, **sections):
    base = {
        "loop": {"mode": "lockstep", "settle_s": 0.3, "hold_s": 0.1},
        "can": {"interface": "virtual", "channel": channel},
        "trajectory": {"cycles": 1},
        "telemetry": {"enabled": False},
    }
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return rigconfig.build(base)


def test_lockstep_run_whose_target_died_ends_promptly(tmp_path: Path) -> None:
    """In DISABLE, once no drive has sent a fresh sample for feedback_loss_cycles cycles, the
    run ends (no one can confirm), with '; drives did not confirm disable' in the end reason.
    Waiting out the disable limit instead (10 x disable_timeout_s = 2000 cycles, each waiting
    lockstep_timeout_s = 0.2 s for samples) would take 400 s with the defaults. Here
    lockstep_timeout_s is 0.05 s (a quarter of the default), disable_timeout_s the default
    0.2 s; the case is aborted as hung 1 s after the kill."""
    case = fm.Case(
        "dead target, default disable",
        "the emulator dies at 900",
        ("kill:at_cycle=900",),
        overrides={"loop": {"lockstep_timeout_s": 0.05, "disable_timeout_s": 0.2}},
        expect=fm.Expect(stop=True, reasons=int(Reason.FEEDBACK_LOSS), category=0, max_cycles=2),
        hang_s=1.0,
    )
    r = fm.run_case(case, tmp_path)
    assert r.ok, r.problems
    assert "did not confirm" in r.end_reason


class _SlowGC:
    """hil.control.rt's view of the gc module with a start-up collection of 150 ms (this VM
    measured ~60 ms in the small `hil faults` process; a long-lived process with a larger heap
    takes longer)."""

    def __init__(self):
        import gc

        self._gc = gc

    def collect(self, *a):
        time.sleep(0.15)
        return self._gc.collect(*a)

    def __getattr__(self, name):
        return getattr(self._gc, name)


def test_startup_collection_is_not_a_heartbeat_loss(vchannel: str, tmp_path: Path, monkeypatch) -> None:
    """The heartbeat consumer is armed after the start-up collection (hil.rig.runner): a
    collection longer than the consumer time must not be a HEARTBEAT_LOSS at cycle 0, with the
    emulator in the same process, which cannot send heartbeats meanwhile."""
    import hil.control.rt

    monkeypatch.setattr(hil.control.rt, "gc", _SlowGC())
    cfg = _cfg(vchannel, drives={"heartbeat_ms": 20, "heartbeat_timeout_ms": 100.0})
    out = rig.run_rig(cfg, out_dir=tmp_path, run_id="t", log=lambda s: None, install_signals=False)
    assert out.result.exit_code == EXIT_OK, out.result.end_reason


def test_embedded_emulator_applies_the_faults_of_its_config(vchannel: str, tmp_path: Path) -> None:
    """DeltaEmulator installs the faults of its options: the [emulator.faults] of an embedded
    run apply as they do in the sim-target process."""
    cfg = _cfg(vchannel, emulator={"faults": {"inject": ["glitch:node=1,rad=0.05,at_cycle=901"]}})
    out = rig.run_rig(cfg, out_dir=tmp_path, run_id="t", log=lambda s: None, install_signals=False)
    assert out.result.stop_flags & Reason.IMPLAUSIBLE_FEEDBACK, out.result.end_reason


def test_glitch_right_after_a_lost_sample_is_refused_in_its_own_cycle(tmp_path: Path) -> None:
    """After a gap the sample is checked against the last fresh one over the time between them
    (hil/control/safety.py): the glitch stops the run in its own cycle, not a cycle later on
    the good sample that follows."""
    case = fm.Case(
        "glitch after a loss",
        "TPDO1 of node 1 lost at 900, its sample of 901 off by 0.05 rad",
        ("loss:node=1,dir=tx,frames=tpdo1,at_cycle=900,for_cycles=1", "glitch:node=1,rad=0.05,at_cycle=901"),
        expect=fm.Expect(stop=True, reasons=int(Reason.IMPLAUSIBLE_FEEDBACK), category=0),
    )
    r = fm.run_case(case, tmp_path)
    assert r.stop_flags & Reason.IMPLAUSIBLE_FEEDBACK
    assert r.stop_cycle == 901, f"stopped at {r.stop_cycle}: {r.end_reason}"


def test_emcy_of_a_node_that_is_not_a_drive_is_reported_not_a_drive_fault(tmp_path: Path) -> None:
    """EMCY / boot-up / NMT state events of nodes that are not drives (an I/O module on the same
    bus) are reported and counted, no stop (hil/rig/can_io.py)."""
    case = fm.Case(
        "foreign emcy",
        "one EMCY of node 59 (not a drive) at cycle 900",
        ("unknown:id=0x0BB,dlc=8,per_cycle=1,at_cycle=900,for_cycles=1",),
        expect=fm.Expect(stop=False, counters=(("emcy", None, "==", 1),)),
    )
    r = fm.run_case(case, tmp_path)
    assert r.ok, r.problems


def test_dashboard_started_before_any_rig_waits_for_one(tmp_path: Path) -> None:
    """The dashboard waits for a rig instead of dying on its schema query's closed channel
    (dashboards/rerun_dashboard.py): a dashboard may well be started before the rig."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "hil", "router", "--listen", ep, "--duration", "30"],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "listening" in router.stderr.readline()
        dash = subprocess.run(
            [sys.executable, "-m", "hil", "dashboard", "--rig", "nobody", "--connect-zenoh", ep,
             "--save", str(tmp_path / "d.rrd"), "--duration", "2", "--quiet"],
            capture_output=True, text=True, cwd=ROOT, timeout=60,
        )  # fmt: skip
    finally:
        router.terminate()
        router.wait(10)
    # It waited its 2 s, then said that it recorded nothing and why (exit 1: an empty
    # recording is not a success), instead of dying on the closed channel.
    assert "Traceback" not in dash.stderr, dash.stderr[-600:]
    assert dash.returncode == 1 and "recorded no rows" in dash.stderr, dash.stderr[-600:]
    assert "no rig publishes here" in dash.stderr


# A late cycle, modelled deterministically: the loop wakes up `extra` periods late (as a
# realtime clock that moves its deadline on) and the robot has moved for all that time (the
# realtime emulator integrates the wall time since the previous SYNC, as a real robot moves).
class _LateOnceClock:
    def __init__(self, period_s: float, at: int, extra: int) -> None:
        from hil.control.clock import LockstepClock

        self._c = LockstepClock(period_s)
        self.at, self.extra = at, extra
        self.missed = False
        self.overruns = 0

    def start(self, t0_ns: int | None = None) -> None:
        self._c.start(t0_ns)

    def wait_next(self) -> tuple[int, int]:
        now, late = self._c.wait_next()
        self.missed = self._c.index == self.at
        if self.missed:
            shift = self.extra * self._c.period_ns
            self._c.t0_ns += shift
            self._c.deadline_ns += shift
            self.overruns += self.extra
            return now + shift, late + shift
        return now, late


def _sim_loop(clock_for, late_at: int | None, extra: int):
    from hil.control import plan, safety
    from hil.control.laws import make_law
    from hil.control.loop import ControlLoop, LoopOptions
    from hil.control.sim_io import SimIO
    from hil.data.record import allocate
    from hil.robot import model, trajectory
    from hil.robot.plant import DeltaPlant, PlantOptions

    period = 1e-3
    params = model.DeltaParams()
    ref = trajectory.PickAndPlace(params, 2.5, cycles=1, dwell_s=0.05).tabulate(period)
    plant = DeltaPlant(params, PlantOptions())
    plant.reset(ref.q_d[0], np.zeros(3))

    io = SimIO(plant, period)

    def late(k: int) -> None:
        if k == late_at:  # the extra time the robot moved, then its sample
            io.sample_late(extra * period)

    io.set_cycle_hook(late)
    law = make_law("tvf_rise")
    rows = allocate(6000, len(law.diagnostics))
    loop = ControlLoop(
        io=io,
        clock=clock_for(period),
        controller=law,
        params=params,
        limits=safety.SafetyLimits(),
        options=LoopOptions(mode="realtime", settle_s=0.3, hold_s=0.1),
        rows=rows,
        commit=lambda k: None,
        plan_builder=lambda q: plan.build_plan(params, ref, q, period, settle_s=0.3, hold_s=0.1),
    )
    return loop.run(), rows


def test_a_late_cycle_is_not_an_implausible_sample() -> None:
    """The plausibility check predicts over the measured time between the two samples
    (hil/control/loop.py and hil/control/safety.py), not over the nominal period: a sample taken
    after 5 ms of motion at 7 rad/s is not implausible because the cycle before it was late."""
    from hil.control.clock import LockstepClock

    res, rows = _sim_loop(LockstepClock, None, 0)
    assert res.exit_code == EXIT_OK, res.end_reason
    k = int(np.argmax(np.abs(rows["qd"][: res.cycles]).max(axis=1)))  # the fastest cycle
    assert np.abs(rows["qd"][k]).max() > 7.0
    res, rows = _sim_loop(lambda p: _LateOnceClock(p, k, 4), k, 4)  # 5 ms between two samples
    assert rows["period_s"][k] == pytest.approx(5e-3) and rows["missed"][k] == 1
    assert not int(rows["safety_flags"][k]) & Reason.IMPLAUSIBLE_FEEDBACK, res.end_reason
    assert res.exit_code == EXIT_OK, res.end_reason


class _PreemptedRead(FaultableBus):
    """The master's bus, whose first read after the SYNC of loop cycle `at` returns 5 ms late:
    the loop's thread pre-empted inside it, past the cycle's deadline, while the emulator's
    TPDOs are already queued."""

    def __init__(self, bus, at: int) -> None:
        super().__init__(bus)
        self.at = at
        self.armed = self.late = False

    def cycle_hook(self, k: int) -> None:
        self.armed = k == self.at

    def send(self, msg, timeout=None) -> None:
        super().send(msg, timeout)
        if self.armed and msg.arbitration_id == obj.SYNC_COB_ID:
            self.armed, self.late = False, True

    def recv(self, timeout=None):
        if self.late:
            self.late = False
            time.sleep(0.005)
        return super().recv(timeout)


def test_frames_queued_before_the_deadline_are_not_missing(vchannel: str, tmp_path: Path) -> None:
    """When the deadline has passed, the master still takes what is already queued with
    non-blocking reads (recv(0)) until the queue is empty or every TPDO1 is in, then finishes
    the cycle: it never blocks past the deadline and no frame that arrived in time is lost."""
    cfg = _cfg(vchannel, loop={"lockstep_timeout_s": 0.002})
    buses: list[_PreemptedRead] = []

    def wrap(bus):
        buses.append(_PreemptedRead(bus, at=900))
        return buses[-1]

    out = rig.run_rig(
        cfg,
        out_dir=tmp_path,
        run_id="t",
        log=lambda s: None,
        install_signals=False,
        wrap_bus=wrap,
        cycle_hook=lambda k: buses[0].cycle_hook(k),
    )
    records, _ = runlog.read_run(out.record_path)
    assert not buses[0].armed and not buses[0].late  # the late read happened
    assert records["fresh_mask"][900] == 0b111, out.result.counters


@pytest.mark.parametrize(
    "spec",
    [f"{ROOT}/examples/laws/computed_torque.py:ComputedTorque", "hil_super_twisting:SuperTwisting"],
    ids=["computed_torque", "super_twisting"],
)
def test_fault_matrix_runs_on_a_law_not_in_the_paper(tmp_path: Path, monkeypatch, spec: str) -> None:
    """`hil faults --controller SPEC`: the case's config runs that law; the reaction is the
    supervisor's, whatever the law (a feedback loss stops in the same cycle count)."""
    monkeypatch.syspath_prepend(str(ROOT / "examples" / "plugin_super_twisting" / "src"))
    for name, cycles in (("baseline", None), ("tpdo1 burst at threshold", 2)):
        (case,) = fm.select([name])
        r = fm.run_case(case, tmp_path, controller=spec)
        assert r.ok, r.problems
        _check_record(r, tmp_path)
        _, meta = runlog.read_run(r.record)
        assert meta["law"]["name"] == ("computed_torque" if "computed" in spec else "super_twisting")
        if cycles is None:
            assert r.stop_cycle is None and r.exit_code == EXIT_OK, r.end_reason
        else:
            assert r.stop_flags & Reason.FEEDBACK_LOSS and r.cycles_to_stop == cycles


def test_hil_faults_refuses_an_unknown_law_before_any_case(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil",
            "faults",
            "--out",
            str(tmp_path),
            "--only",
            "baseline",
            "--controller",
            "nolaw",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "unknown controller 'nolaw'" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "runs").exists()
