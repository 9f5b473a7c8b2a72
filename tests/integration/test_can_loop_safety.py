"""The control process over CAN (lockstep, virtual bus) against the emulator: a complete run,
and each safety reaction triggered through the emulator, with the record read back."""

from __future__ import annotations

import numpy as np
import pytest

from drivers import objects as obj
from hil.control.laws.tvf_rise import TVFRISE
from hil.control.safety import EXIT_CONTROLLED_STOP, EXIT_IMMEDIATE_STOP, EXIT_OK, EXIT_OPERATOR_STOP, Reason
from hil.data import runlog
from hil.data.record import RUN_STATE_DISABLE, RUN_STATE_STOPPING, RUN_STATE_TRACK
from hil.rig import rigconfig
from hil.rig import runner as rig


def config(vchannel, **sections):
    base = {
        "loop": {"mode": "lockstep", "settle_s": 0.3, "hold_s": 0.1},
        "can": {"interface": "virtual", "channel": vchannel},
        "trajectory": {"cycles": 1},
        "telemetry": {"enabled": False},
    }
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return rigconfig.build(base)


class AtCycle:
    """Calls fn(emulator) when the loop starts cycle k (run_rig's cycle_hook)."""

    def __init__(self, k, fn):
        self.k, self.fn, self.emu = k, fn, None

    def target(self, emu):
        self.emu = emu

    def cycle(self, k):
        if k == self.k:
            self.fn(self.emu)


def run(cfg, tmp_path, hook=None, controller=None):
    out = rig.run_rig(
        cfg,
        out_dir=tmp_path,
        run_id="t",
        log=lambda s: None,
        install_signals=False,
        on_target=hook.target if hook else None,
        cycle_hook=hook.cycle if hook else None,
        controller=controller,
    )
    records, meta = runlog.read_run(out.record_path)
    assert len(records) == out.result.cycles  # every cycle is in the record
    assert meta["end_reason"] == out.result.end_reason
    return out, records


def first(records, state):
    idx = np.flatnonzero(records["run_state"] == state)
    return int(idx[0]) if idx.size else None


def test_completed_lockstep_run_over_can(vchannel, tmp_path):
    out, rec = run(config(vchannel), tmp_path)
    assert out.result.exit_code == EXIT_OK, out.result.end_reason
    track = rec[rec["run_state"] == RUN_STATE_TRACK]
    assert len(track) > 1000
    assert 0.05 < out.summary["rmse_x_mm"] < 3.0
    assert out.result.counters["missing"] == [0, 0, 0]
    # the drives end disabled (statusword: switch on disabled)
    assert all(sw & 0x4F == 0x40 for sw in rec["statusword"][-1])


class DropTx:
    """Frame tap: drops TPDO1 frames of one node for a number of SYNCs, or every n-th."""

    def __init__(self, node, start_sync, count, every=None, cob_base=obj.TPDO1_BASE):
        self.node, self.start, self.count, self.every, self.base = node, start_sync, count, every, cob_base
        self.dropped = 0

    def attach(self, emulator):
        self.emu = emulator

    def rx(self, node_id, can_id, data, now, deliver):
        deliver(data, now)

    def tx(self, node_id, can_id, data, now, send):
        s = self.emu.stats.syncs
        if node_id == self.node and can_id == self.base + self.node and s >= self.start:
            if self.every is None and s < self.start + self.count:
                self.dropped += 1
                return
            if self.every is not None and (s - self.start) % self.every == 0:
                self.dropped += 1
                return
        send(can_id, data)


# A cycle whose sample was dropped waits lockstep_timeout_s for it (the default 0.2 s: 50 drops
# took 10 s); the embedded emulator answers a SYNC at once, so a quarter of it, as in
# test_fault_matrix, changes nothing but the wait for the frames that never come.
DROPS_WAIT = {"lockstep_timeout_s": 0.05}


@pytest.mark.parametrize("node", [1, 3])
def test_tpdo_loss_stops_within_the_loss_threshold(vchannel, tmp_path, node):
    tap = DropTx(node, start_sync=900, count=50)
    hook = AtCycle(0, lambda emu: emu.set_tap(tap))
    cfg = config(vchannel, safety={"feedback_loss_cycles": 3}, loop=DROPS_WAIT)
    out, rec = run(cfg, tmp_path, hook)
    assert out.result.stop_flags & Reason.FEEDBACK_LOSS and out.result.stop_category == 0
    assert out.result.exit_code == EXIT_IMMEDIATE_STOP
    lost = np.flatnonzero((rec["fresh_mask"] & (1 << (node - 1))) == 0)
    lost = lost[lost > 100]
    stop = first(rec, RUN_STATE_DISABLE)
    assert stop - lost[0] == 2  # the 3rd consecutive missing sample stops the run
    assert np.all(rec["tau_applied_nm"][stop:] == 0.0)


def test_isolated_tpdo_losses_are_tolerated_and_counted(vchannel, tmp_path):
    tap = DropTx(2, start_sync=600, count=0, every=97)
    hook = AtCycle(0, lambda emu: emu.set_tap(tap))
    out, _ = run(config(vchannel, loop=DROPS_WAIT), tmp_path, hook)
    assert out.result.exit_code == EXIT_OK, out.result.end_reason
    assert out.result.counters["missing"][1] == tap.dropped > 10


def test_emcy_from_a_drive_stops_at_once(vchannel, tmp_path):
    hook = AtCycle(800, lambda emu: emu.inject_fault(2, obj.EMCY_OVERCURRENT_DEVICE_OUTPUT))
    out, rec = run(config(vchannel), tmp_path, hook)
    assert out.result.stop_flags & Reason.DRIVE_FAULT and out.result.stop_category == 0
    assert "0x2310" in out.result.end_reason
    assert first(rec, RUN_STATE_DISABLE) - 800 <= 3


def test_heartbeat_loss_stops(vchannel, tmp_path):
    tap = DropTx(3, start_sync=500, count=10**9, cob_base=obj.HEARTBEAT_BASE)
    hook = AtCycle(0, lambda emu: emu.set_tap(tap))
    cfg = config(
        vchannel, drives={"heartbeat_ms": 20, "heartbeat_timeout_ms": 60.0}, trajectory={"cycles": 2}
    )
    out, _ = run(cfg, tmp_path, hook)
    assert out.result.stop_flags & Reason.HEARTBEAT_LOSS and out.result.stop_category == 0, (
        out.result.end_reason
    )


def test_tracking_error_limit_is_a_controlled_stop(vchannel, tmp_path):
    cfg = config(vchannel, safety={"tracking_error_limit_rad": 0.002}, trajectory={"accel_g": 5.0})
    out, rec = run(cfg, tmp_path)
    assert out.result.stop_flags & Reason.TRACKING_ERROR and out.result.stop_category == 1
    assert out.result.exit_code == EXIT_CONTROLLED_STOP
    s = first(rec, RUN_STATE_STOPPING)
    assert s is not None and first(rec, RUN_STATE_DISABLE) > s
    tau = rec["tau_applied_nm"]
    assert np.abs(np.diff(tau[s - 1 : first(rec, RUN_STATE_DISABLE)], axis=0)).max() < 0.5  # no torque step


class NanAt(TVFRISE):
    kernels = None  # its own step, in Python: the compiled form would bypass it

    def __init__(self, k):
        super().__init__()
        self.k, self.n = k, 0

    def step(self, *a):
        super().step(*a)
        self.n += 1
        if self.n == self.k:
            self.tau[1] = np.nan


def test_non_finite_command_is_a_controlled_stop(vchannel, tmp_path):
    out, rec = run(config(vchannel), tmp_path, controller=NanAt(700))
    assert out.result.stop_flags & Reason.NON_FINITE_COMMAND and out.result.stop_category == 1
    assert np.all(np.isfinite(rec["tau_applied_nm"]))  # never sent


def test_operator_stop_mid_run(vchannel, tmp_path):
    loop_holder = {}
    hook = AtCycle(900, lambda emu: loop_holder["loop"].request_stop("SIGTERM received"))
    out = rig.run_rig(
        config(vchannel),
        out_dir=tmp_path,
        run_id="t",
        log=lambda s: None,
        install_signals=False,
        on_loop=lambda loop: loop_holder.setdefault("loop", loop),
        on_target=hook.target,
        cycle_hook=hook.cycle,
    )
    assert out.result.exit_code == EXIT_OPERATOR_STOP
    rec, meta = runlog.read_run(out.record_path)
    assert "operator_stop" in meta["end_reason"] and len(rec) == out.result.cycles


def test_trajectory_beyond_the_torque_limit_is_refused_before_anything_moves(vchannel, tmp_path):
    cfg = config(vchannel, trajectory={"accel_g": 10.0}, emulator={"payload_kg": 5.0})
    with pytest.raises(rig.RigError, match="torque limit"):
        rig.run_rig(cfg, out_dir=tmp_path, run_id="t", log=lambda s: None, install_signals=False)
    assert not list(tmp_path.iterdir())  # no record: nothing started


def test_master_can_log_holds_every_frame_of_the_run(vchannel, tmp_path):
    import can

    log = tmp_path / "master.blf"
    out = rig.run_rig(
        config(vchannel),
        out_dir=tmp_path,
        run_id="log",
        log=lambda s: None,
        install_signals=False,
        can_log=log,
    )
    assert out.result.exit_code == EXIT_OK
    frames = list(can.LogReader(log))
    syncs = [f for f in frames if f.arbitration_id == obj.SYNC_COB_ID and not f.is_rx]
    tpdo1 = [f for f in frames if f.arbitration_id in (0x181, 0x182, 0x183) and f.is_rx]
    assert len(syncs) >= out.result.cycles  # one SYNC per cycle (+ the pose read before the loop)
    assert len(tpdo1) >= 3 * (out.result.cycles - 10)
    assert any(f.arbitration_id == 0x601 for f in frames)  # the SDO of bring-up is in it too
