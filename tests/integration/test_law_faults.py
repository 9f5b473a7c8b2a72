"""The user's law is code inside the 1 kHz loop: each way it can fail is a fault of the run,
with a controlled stop, never a crash. Each case with a deliberately broken law, in lockstep
over CAN against the emulator (issue 17, point 6)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest

from hil.control.laws import Law, Signal, gain
from hil.control.laws.pd import PD
from hil.control.safety import EXIT_CONTROLLED_STOP, Reason
from hil.data import runlog
from hil.data.record import RUN_STATE_DISABLE, RUN_STATE_STOPPING
from hil.rig import runner as rig
from tests.integration.test_can_loop_safety import config

BROKEN_AT = 900  # the law's step that goes wrong (after the approach and settle)


def run(cfg, tmp_path, law):
    events = []

    def on_loop(loop):
        loop.on_event = lambda kind, fields: events.append((kind, fields))

    out = rig.run_rig(
        cfg, out_dir=tmp_path, run_id="t", log=lambda s: None, install_signals=False,
        controller=law, on_loop=on_loop,
    )  # fmt: skip
    records, meta = runlog.read_run(out.record_path)
    assert len(records) == out.result.cycles  # every cycle kept
    assert meta["end_reason"] == out.result.end_reason == meta["summary"]["end_reason"]
    return out, records, events


@dataclass(frozen=True)
class PDishGains:
    kp: float = gain(486.0, 0.0, 1e5, "proportional gain", unit="N m/rad")
    kd: float = gain(1.35, 0.0, 1e3, "derivative gain", unit="N m s/rad")


class Broken(Law):
    """A joint PD in plain Python (no compiled form) that goes wrong at its step BROKEN_AT in
    the way `mode` says."""

    name = "broken"
    Gains = PDishGains
    diagnostics = (Signal("e1dot", "rad/s"),)
    mode = "raise"

    def setup(self) -> None:
        self.n = 0
        self.arg_types: set[type] = set()

    def reset(self, t, q_d, qd_d, qdd_d, q, qd) -> None:
        self.n = 0
        if self.mode == "raise_in_reset":
            raise RuntimeError("the reset of this law is broken")

    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt) -> None:
        self.arg_types.update(type(a) for a in (q_d, qd_d, qdd_d, q, qd))
        self.n += 1
        g = self.gains
        self.tau[:] = g.kp * (q_d - q) + g.kd * (qd_d - qd)
        self.diag[0] = qd_d - qd
        if self.n >= BROKEN_AT:
            if self.mode == "raise":
                raise ZeroDivisionError("the law divided by zero")  # LINE-OF-THE-RAISE
            if self.mode == "wrong_shape":
                self.tau = np.zeros(2)
            if self.mode == "nan":
                self.tau[2] = np.nan
            if self.mode == "slow":
                time.sleep(0.002)  # 2 ms: four times the half-period budget


def broken(mode: str) -> Broken:
    law = Broken()
    law.mode = mode
    return law


def _line_of_the_raise() -> int:
    import inspect

    lines, start = inspect.getsourcelines(Broken.step)
    return start + next(i for i, ln in enumerate(lines) if "LINE-OF-THE-RAISE" in ln)


def test_an_exception_in_step_is_a_controlled_stop_naming_it_and_its_line(vchannel, tmp_path):
    law = broken("raise")
    out, rec, events = run(config(vchannel), tmp_path, law)
    r = out.result
    assert r.stop_flags & Reason.LAW_FAULT and r.stop_category == 1 and r.exit_code == EXIT_CONTROLLED_STOP
    where = f"{__file__}:{_line_of_the_raise()}"
    for text in (r.end_reason, out.summary["end_reason"]):
        assert "control law broken raised ZeroDivisionError: the law divided by zero" in text
        assert f"(in step, at {where})" in text
        assert "Switch on disabled" not in text  # no unrelated older note
    stop = next(f for kind, f in events if kind == "safety_stop")
    assert "ZeroDivisionError" in stop["detail"] and where in stop["detail"]
    # the supervisor's hold law took over: a controlled stop, then the drives disabled
    s = int(np.flatnonzero(rec["run_state"] == RUN_STATE_STOPPING)[0])
    assert rec["run_state"][-1] == RUN_STATE_DISABLE
    assert np.isnan(rec["tau_cmd_nm"][s - 1]).all()  # the cycle of the fault: the law gave nothing
    assert np.all(np.isfinite(rec["tau_applied_nm"]))  # ... and nothing non-finite was sent
    assert np.abs(np.diff(rec["tau_applied_nm"][s - 5 : s + 200], axis=0)).max() < 0.5  # no torque step
    assert law.arg_types == {np.ndarray}  # the law got arrays, never the bus or the drives


def test_an_exception_in_reset_is_a_controlled_stop(vchannel, tmp_path):
    out, _rec, _ = run(config(vchannel), tmp_path, broken("raise_in_reset"))
    r = out.result
    assert r.stop_flags & Reason.LAW_FAULT and r.stop_category == 1
    assert "raised RuntimeError: the reset of this law is broken (in reset, at" in r.end_reason
    assert __file__ in r.end_reason


def test_a_torque_of_the_wrong_shape_is_the_same_stop(vchannel, tmp_path):
    out, rec, _ = run(config(vchannel), tmp_path, broken("wrong_shape"))
    r = out.result
    assert r.stop_flags & Reason.LAW_FAULT and r.stop_category == 1
    assert "control law broken gave tau of shape (2,), expected (3,)" in r.end_reason
    assert np.all(np.isfinite(rec["tau_applied_nm"]))


def test_a_non_finite_torque_is_the_same_stop_and_never_sent(vchannel, tmp_path):
    out, rec, _ = run(config(vchannel), tmp_path, broken("nan"))
    r = out.result
    assert r.stop_flags & Reason.NON_FINITE_COMMAND and r.stop_category == 1
    assert "cycle " in r.end_reason and "non-finite controller output" in r.end_reason
    assert "Switch on disabled" not in r.end_reason  # issue 17: the stop named a cycle-0 event
    assert np.all(np.isfinite(rec["tau_applied_nm"]))


def test_steps_over_the_compute_budget_are_overruns_and_n_in_a_row_stop(vchannel, tmp_path):
    cfg = config(vchannel, safety={"law_budget_s": 0.0005, "law_overrun_cycles": 5})
    out, rec, _ = run(cfg, tmp_path, broken("slow"))
    r = out.result
    assert r.stop_flags & Reason.OVERRUNS and r.stop_category == 1
    assert "the control law's step took" in r.end_reason and "5 cycles in a row" in r.end_reason
    assert rec["compute_s"][rec["run_state"] != RUN_STATE_DISABLE].max() > 0.0015


def test_the_fault_category_is_configurable(vchannel, tmp_path):
    out, _rec, _ = run(config(vchannel, safety={"law_fault_category": 0}), tmp_path, broken("raise"))
    r = out.result
    assert r.stop_flags & Reason.LAW_FAULT and r.stop_category == 0  # torque off at once
    assert r.exit_code == EXIT_CONTROLLED_STOP  # the exit code names the reason: the law


def test_a_law_that_is_not_a_law_is_refused_before_anything_moves(vchannel, tmp_path):
    class NotALaw:
        def step(self, *a):
            return np.zeros(3)

    with pytest.raises(rig.RigError, match=r"not a hil\.control\.laws\.Law"):
        rig.run_rig(config(vchannel), out_dir=tmp_path, controller=NotALaw(), log=lambda s: None,
                    install_signals=False)  # fmt: skip
    assert not list(tmp_path.iterdir())


def test_a_healthy_python_law_completes(vchannel, tmp_path):
    """The same harness with the law left whole completes: the checks above can fail."""
    law = broken("none")
    out, _rec, _ = run(config(vchannel), tmp_path, law)
    assert out.result.exit_code == 0, out.result.end_reason
    assert out.summary["rmse_x_mm"] < 5.0 and law.n > BROKEN_AT
    assert isinstance(PD(), Law)
