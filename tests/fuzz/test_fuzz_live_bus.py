"""Random frames on the live bus between master and emulator during a complete lockstep run
(`hil.rig.runner.run_rig`, virtual bus, emulator in-process): a third node on the same channel sends
garbage every cycle, from harmless unknown ids to NMT commands, foreign SYNCs, SDO writes and
RPDOs on the drives' own ids. Whatever it does, the run either completes or stops safely: a
defined exit code, a record that reads back with every cycle and says why the run ended, an
emulator without a handler error, and an end within a bounded wall time (never a hang)."""

from __future__ import annotations

import itertools
import os
import random
import time

import can
from hypothesis import given
from hypothesis import strategies as st

from hil.control.safety import EXIT_CONTROLLED_STOP, EXIT_IMMEDIATE_STOP, EXIT_OK
from hil.data import runlog
from hil.rig import rigconfig
from hil.rig import runner as rig

from ._profile import fuzz

_ch = itertools.count()
MAX_WALL_S = 30.0
# Where garbage does the most harm: NMT, SYNC, EMCY and TPDO ids the master reads, the drives'
# RPDOs, SDO servers and heartbeats; plus anything.
HOT_IDS = [0x000, 0x080, 0x081, 0x082, 0x083, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203, 0x281, 0x601, 0x701]


# Ids no CANopen function uses (the pre-defined connection set leaves them free).
BENIGN_IDS = [*range(0x001, 0x080), *range(0x101, 0x180)]


class Garbage:
    """Sends `per_cycle` random frames before each SYNC of the loop, from cycle `start` on:
    ids from `space` ("benign": unused ids and 29-bit ids; "any": any 11-bit id, a few
    29-bit; "hot": HOT_IDS half of the time)."""

    def __init__(self, channel: str, seed: int, per_cycle: int, start: int, space: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.rng = random.Random(seed)
        self.per_cycle, self.start, self.space = per_cycle, start, space
        self.sent = 0
        self.t0 = time.monotonic()

    def frame(self) -> can.Message:
        r = self.rng
        kind = r.random()
        if self.space == "benign":
            cid, ext = (r.choice(BENIGN_IDS), False) if kind < 0.8 else (r.randrange(0x2000_0000), True)
        elif self.space == "hot" and kind < 0.5:
            cid, ext = r.choice(HOT_IDS), False
        elif kind < 0.9:
            cid, ext = r.randrange(0x800), False
        else:
            cid, ext = r.randrange(0x2000_0000), True
        data = bytes(r.randrange(256) for _ in range(r.randrange(9)))
        if r.random() < 0.05:
            return can.Message(
                arbitration_id=cid, is_extended_id=ext, is_remote_frame=True, dlc=len(data), check=False
            )
        return can.Message(arbitration_id=cid, data=data, is_extended_id=ext, check=False)

    def on_cycle(self, k: int) -> None:
        """run_rig's cycle hook: before SYNC k, the garbage of this cycle goes on the bus."""
        if time.monotonic() - self.t0 > MAX_WALL_S:
            raise AssertionError(f"the run is still going after {MAX_WALL_S} s (cycle {k}): a hang")
        if k >= self.start:
            for _ in range(self.per_cycle):
                self.bus.send(self.frame())
                self.sent += 1


@fuzz(8)
@given(
    seed=st.integers(0, 2**32 - 1),
    per_cycle=st.integers(1, 6),
    start=st.sampled_from([0, 300, 900]),
    space=st.sampled_from(["benign", "any", "hot"]),
)
def test_random_frames_on_the_live_bus_end_in_a_completed_run_or_a_safe_stop(
    tmp_path_factory, seed: int, per_cycle: int, start: int, space: str
) -> None:
    channel = f"fuzz-live-{os.getpid()}-{next(_ch)}"
    cfg = rigconfig.build(
        {
            # the emulator is pumped after SYNC: nothing comes after the wait, which then only
            # costs time in cycles where the garbage silenced a drive (50 ms, not less: a
            # preempted thread does not read what is queued past its deadline, see
            # test_fault_matrix.py)
            "loop": {
                "mode": "lockstep",
                "settle_s": 0.2,
                "hold_s": 0.1,
                "lockstep_timeout_s": 0.05,
                "disable_timeout_s": 0.05,
            },
            "can": {"interface": "virtual", "channel": channel},
            "trajectory": {"cycles": 1},
            "telemetry": {"enabled": False},
        }
    )
    g = Garbage(channel, seed, per_cycle, start, space)
    emus = []
    out_dir = tmp_path_factory.mktemp("live")
    t0 = time.monotonic()
    try:
        out = rig.run_rig(
            cfg,
            out_dir=out_dir,
            run_id="fuzz",
            log=lambda s: None,
            install_signals=False,
            cycle_hook=g.on_cycle,
            on_target=emus.append,
        )
    finally:
        g.bus.shutdown()
    wall = time.monotonic() - t0
    r = out.result
    assert r.exit_code in (EXIT_OK, EXIT_CONTROLLED_STOP, EXIT_IMMEDIATE_STOP), r.end_reason
    assert (r.exit_code == EXIT_OK) == (r.end_reason == "completed")
    records, meta = runlog.read_run(out.record_path)
    assert len(records) == r.cycles and meta["end_reason"] == r.end_reason
    assert emus[0].stats.handler_errors == 0 and emus[0].loop_error is None
    assert g.sent > 0 and wall < MAX_WALL_S
    if space == "benign":
        assert r.exit_code == EXIT_OK, r.end_reason  # frames nobody consumes change nothing
    if r.exit_code != EXIT_OK:
        # a stop: the drives got no torque from the stop's last cycle on
        assert (records["tau_applied_nm"][-1] == 0.0).all()
