"""The fault matrix: every fault of docs/faults.md injected into a complete run, its reaction
measured from the run record and checked against what is expected.

Each case is one `hil.rig.runner.run_rig` in lockstep over a python-can `virtual` bus with the
emulator in this process (pumped by the loop, so a case is deterministic); the faults are
`sim_target.faults` specs, which the emulator installs as its frame tap from the case's
[emulator.faults], or master-side faults (bus-off, the interface going away): the master's bus
is a `hil.rig.bus_faults.FaultableBus` (run_rig's `wrap_bus`) and the fault is applied to it
from run_rig's `cycle_hook` at the start of its cycle. One more case, `sim-target killed`,
runs realtime across processes on udp_multicast (interface-local group) and SIGKILLs the
emulator process at cycle 800.

For each case: the reaction (stop category and reasons, end reason, exit code), the cycles
and the wall time from the fault to the safe stop (the first cycle whose record carries a
stop reason), the samples lost (cycles run minus rows in the record read back: must be 0),
whether the run ended cleanly (no exception escaped, the record was finalized and reads back
with the same end reason, the emulator raised nothing), the master's frame counters, and
whether all of that matches the expectation.

`run_matrix(cases, out_dir)` runs them; `write_outputs` writes faults.md and faults.json;
`hil faults --out DIR` is the command. Cycle numbers of the specs here are the loop's
cycles (the injector's origin is set to the loop's first SYNC).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.control import safety
from hil.control.safety import Reason
from hil.ports import free_udp_port
from hil.rig import rigconfig
from hil.rig.bus_faults import FaultableBus

PROCESS_LOSS_CYCLES = 10  # the realtime cross-process case: see run_case
FAULT_CYCLE = 900  # mid-track: the approach and settle of the default plan end near 700
MATRIX_CONFIG: dict[str, dict[str, Any]] = {
    "loop": {
        "mode": "lockstep",
        "settle_s": 0.3,
        "hold_s": 0.1,
        # The emulator is pumped right after SYNC in this thread: everything it sends is
        # queued before the master collects and nothing can come later, so the wait only
        # matters for a missing frame. 50 ms, not 2 ms: past its deadline the master takes
        # only a few of the frames already queued (CyclicMaster.collect), and the cases with
        # extra traffic queue more than that ahead of the TPDOs; a thread pre-empted for a
        # few milliseconds must not turn that into a missing sample.
        "lockstep_timeout_s": 0.05,
        "disable_timeout_s": 0.05,
    },
    "trajectory": {"cycles": 1},
    "telemetry": {"enabled": False},
}


class MatrixError(ValueError):
    """A matrix that cannot run as asked (unknown case name, bad output folder)."""


@dataclass(frozen=True)
class Expect:
    """What a case must show. `stop`: a safety stop must (True) or must not (False) happen.
    `reasons`: bits that must be among the stop reasons; `category`: the stop category;
    `max_cycles`: fault to stop at most this many cycles; `max_ms`: or this much wall time
    (heartbeat timeouts are wall-clock); `refused`: the run must be refused before anything
    moves (RigError whose message contains this text); `counters`: counter checks as
    (name, drive index or None, op, value) with op one of ">=", "==", "<="."""

    stop: bool | None = None
    reasons: int = 0
    category: int | None = None
    max_cycles: int | None = None
    max_ms: float | None = None
    refused: str | None = None
    counters: tuple[tuple[str, int | None, str, Any], ...] = ()


@dataclass(frozen=True)
class Case:
    name: str
    fault: str  # what is done, in words
    inject: tuple[str, ...] = ()  # sim_target.faults specs (cycles are loop cycles)
    master: str | None = None  # master-side fault: "bus_off" or "interface_gone"
    at_cycle: int = FAULT_CYCLE  # loop cycle of a master-side fault
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    expect: Expect = Expect()
    process: bool = False  # realtime, sim-target as its own process, SIGKILLed at at_cycle
    note: str = ""
    hang_s: float = 20.0  # a run still going this long after the fault is aborted as hung


F = FAULT_CYCLE
L = int(Reason.FEEDBACK_LOSS)

CASES: tuple[Case, ...] = (
    Case("baseline", "no fault", expect=Expect(stop=False, counters=(("missing", None, "==", 0),))),
    Case(
        "tpdo1 isolated losses",
        "2 % of node 2's TPDO1 lost at random for 600 cycles",
        ("loss:node=2,dir=tx,frames=tpdo1,rate=0.02,at_cycle=600,for_cycles=600,seed=11",),
        expect=Expect(stop=False, counters=(("missing", 1, ">=", 5), ("missing", 0, "==", 0))),
        note="the master holds the last value of a drive whose TPDO1 is missing",
    ),
    Case(
        "tpdo1 burst below threshold",
        "2 consecutive TPDO1 of node 2 lost (threshold 3)",
        (f"loss:node=2,dir=tx,frames=tpdo1,at_cycle={F},for_cycles=2",),
        expect=Expect(stop=False, counters=(("missing", 1, "==", 2),)),
    ),
    Case(
        "tpdo1 burst at threshold",
        "3 consecutive TPDO1 of node 2 lost",
        (f"loss:node=2,dir=tx,frames=tpdo1,at_cycle={F},burst=3,for_cycles=3",),
        expect=Expect(stop=True, reasons=L, category=0, max_cycles=2),
    ),
    Case(
        "rpdo isolated losses",
        "5 % of node 1's torque RPDOs lost from cycle 600 (the drive keeps the last torque)",
        ("loss:node=1,dir=rx,frames=rpdo,rate=0.05,at_cycle=600,seed=12",),
        expect=Expect(stop=False),
    ),
    Case(
        "rpdo timeout",
        "node 1 receives no RPDO from cycle 900: its RPDO timeout (10 SYNCs) faults it",
        (f"loss:node=1,dir=rx,frames=rpdo,at_cycle={F}",),
        expect=Expect(stop=True, reasons=int(Reason.DRIVE_FAULT), category=0, max_cycles=10),
    ),
    Case(
        "sync loss",
        "node 1 does not see SYNC for 12 cycles (so it sends no TPDO1)",
        (f"sync_loss:node=1,at_cycle={F},for_cycles=12",),
        expect=Expect(stop=True, reasons=L, category=0, max_cycles=2),
    ),
    Case(
        "heartbeat loss",
        "node 3's heartbeats lost from cycle 900 (producer 100 ms, consumer 300 ms)",
        (f"loss:node=3,dir=tx,frames=heartbeat,at_cycle={F}",),
        overrides={"trajectory": {"cycles": 3}},
        expect=Expect(stop=True, reasons=int(Reason.HEARTBEAT_LOSS), category=0, max_ms=300 + 10),
        note="wall-clock: the consumer time counts milliseconds, not cycles (lockstep runs faster "
        "than real time, so it takes more cycles than in realtime)",
    ),
    Case(
        "late tpdo1 (one)",
        "one TPDO1 of node 2 delayed by 1.5 periods",
        (f"delay:node=2,dir=tx,frames=tpdo1,delay_s=0.0015,at_cycle={F},for_cycles=1",),
        expect=Expect(stop=False, counters=(("missing", 1, "==", 1),)),
        note="released two SYNCs later: missing once; it then comes just before the fresh frame "
        "of cycle +2, is taken as that cycle's sample, the fresh one follows (duplicate, the newest "
        "values kept): the TPDO has no counter to tell them apart",
    ),
    Case(
        "late tpdo1 (constant)",
        "node 2's TPDO1 delayed by 0.5-0.9 periods (jitter) for 300 cycles",
        (f"delay:node=2,dir=tx,frames=tpdo1,delay_s=0.0005,jitter_s=0.0004,at_cycle={F},for_cycles=300",),
        expect=Expect(stop=False, counters=(("missing", 1, "==", 1),)),
        note="each one arrives with the next SYNC: one missing sample, then samples one period old",
    ),
    Case(
        "late tpdo1 beyond the threshold",
        "node 2's TPDO1 delayed by 4 periods for 10 cycles",
        (f"delay:node=2,dir=tx,frames=tpdo1,delay_s=0.004,at_cycle={F},for_cycles=10",),
        expect=Expect(stop=True, reasons=L, category=0, max_cycles=2),
    ),
    Case(
        "corrupt tpdo1 (large)",
        "one TPDO1 of node 1 with bit 23 of its position flipped (8.4e6 counts)",
        (f"corrupt:node=1,dir=tx,frames=tpdo1,xor=000080,at_cycle={F},for_cycles=1",),
        expect=Expect(stop=True, reasons=int(Reason.IMPLAUSIBLE_FEEDBACK), category=0, max_cycles=0),
    ),
    Case(
        "corrupt tpdo1 (small)",
        "one TPDO1 of node 1 with bit 0 of its position flipped (1 count)",
        (f"corrupt:node=1,dir=tx,frames=tpdo1,xor=01,at_cycle={F},for_cycles=1",),
        expect=Expect(stop=False),
    ),
    Case(
        "wrong dlc tpdo1",
        "one TPDO1 of node 3 with 5 data bytes instead of 8",
        (f"dlc:node=3,dir=tx,frames=tpdo1,dlc=5,at_cycle={F},for_cycles=1",),
        expect=Expect(stop=False, counters=(("malformed", 2, "==", 1), ("missing", 2, "==", 1))),
    ),
    Case(
        "wrong dlc rpdo",
        "10 % of node 2's RPDOs with 3 bytes instead of 4 (the drive drops them)",
        ("dlc:node=2,dir=rx,frames=rpdo,dlc=3,rate=0.1,at_cycle=600,seed=13",),
        expect=Expect(stop=False),
    ),
    Case(
        "unknown ids",
        "5 frames a cycle on ids nobody uses, random lengths, from cycle 600",
        ("unknown:per_cycle=5,at_cycle=600,seed=14",),
        expect=Expect(stop=False, counters=(("unexpected", None, ">=", 5 * 1000),)),
    ),
    Case(
        "garbage extended ids",
        "3 extended (29-bit) frames a cycle from cycle 600",
        ("unknown:per_cycle=3,extended=true,at_cycle=600,seed=15",),
        expect=Expect(stop=False, counters=(("unexpected", None, ">=", 3 * 1000),)),
    ),
    Case(
        "foreign node's emcy",
        "one EMCY of node 59, which is not a drive (an 8-byte frame on 0x0BB)",
        (f"unknown:id=0x0BB,dlc=8,per_cycle=1,at_cycle={F},for_cycles=1",),
        expect=Expect(stop=False, counters=(("emcy", None, "==", 1),)),
        note="reported in the events and counted; only the drives' EMCYs stop the run",
    ),
    Case(
        "babbling node",
        "a node floods id 0x001 with 20 frames a cycle for 12 cycles (saturates 1 Mbit/s)",
        (f"babble:id=0x001,per_cycle=20,at_cycle={F},for_cycles=12",),
        expect=Expect(stop=True, reasons=L, category=0, max_cycles=2),
    ),
    Case(
        "drive fault (emcy)",
        "node 2 faults with EMCY 0x2310 (overcurrent)",
        (f"emcy:node=2,code=0x2310,at_cycle={F}",),
        expect=Expect(stop=True, reasons=int(Reason.DRIVE_FAULT), category=0, max_cycles=1),
    ),
    Case(
        "encoder glitch (large)",
        "one position sample of joint 1 off by 0.05 rad (limit 0.02)",
        (f"glitch:node=1,rad=0.05,at_cycle={F}",),
        expect=Expect(stop=True, reasons=int(Reason.IMPLAUSIBLE_FEEDBACK), category=0, max_cycles=0),
    ),
    Case(
        "glitch after a loss",
        "node 1's TPDO1 lost at 900, its sample of 901 off by 0.05 rad",
        (
            f"loss:node=1,dir=tx,frames=tpdo1,at_cycle={F},for_cycles=1",
            f"glitch:node=1,rad=0.05,at_cycle={F + 1}",
        ),
        expect=Expect(stop=True, reasons=int(Reason.IMPLAUSIBLE_FEEDBACK), category=0, max_cycles=1),
        note="the sample after a gap is checked against the last fresh one over the time between them",
    ),
    Case(
        "encoder glitch (small)",
        "one position sample of joint 1 off by 0.005 rad (limit 0.02)",
        (f"glitch:node=1,rad=0.005,at_cycle={F}",),
        expect=Expect(stop=False),
    ),
    Case(
        "stuck drive",
        "node 2 stops answering anything for 20 cycles",
        (f"stuck:node=2,at_cycle={F},for_cycles=20",),
        expect=Expect(stop=True, reasons=L, category=0, max_cycles=2),
    ),
    Case(
        "emulator killed",
        "the emulator goes silent for good (in-process kill)",
        (f"kill:at_cycle={F}",),
        expect=Expect(stop=True, reasons=L, category=0, max_cycles=2),
    ),
    Case(
        "bus-off",
        "the master's controller goes bus-off (sends fail, state error, nothing received)",
        master="bus_off",
        expect=Expect(stop=True, reasons=int(Reason.BUS_ERROR), category=0, max_cycles=0),
    ),
    Case(
        "interface gone",
        "the master's bus is shut down under it (the interface went away)",
        master="interface_gone",
        expect=Expect(stop=True, reasons=int(Reason.BUS_ERROR), category=0, max_cycles=0),
    ),
    Case(
        "drive dead at power-on",
        "node 2 answers nothing from power-on",
        ("stuck:node=2",),
        expect=Expect(refused="node 2"),
    ),
    Case(
        "sim-target killed",
        "sim-target (its own process, udp_multicast, realtime) SIGKILLed mid-run",
        process=True,
        at_cycle=800,
        expect=Expect(stop=True, reasons=L, category=0, max_cycles=PROCESS_LOSS_CYCLES + 3),
        note=f"realtime on a shared VM: feedback_loss_cycles = {PROCESS_LOSS_CYCLES} here (a few late "
        "samples in a row happen under load); the kill takes effect a cycle or two after the signal",
    ),
)
REDUCED = (
    "baseline",
    "tpdo1 burst below threshold",
    "tpdo1 burst at threshold",
    "late tpdo1 (one)",
    "corrupt tpdo1 (large)",
    "babbling node",
    "drive fault (emcy)",
    "encoder glitch (large)",
    "stuck drive",
    "bus-off",
)


def select(names: Sequence[str] | None, *, process: bool = True) -> tuple[Case, ...]:
    """The cases with these names (all when None); MatrixError naming an unknown one."""
    by_name = {c.name: c for c in CASES}
    if names is None:
        return tuple(c for c in CASES if process or not c.process)
    out = []
    for n in names:
        if n not in by_name:
            import difflib

            close = difflib.get_close_matches(n, list(by_name), 1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise MatrixError(f"unknown fault case {n!r}{hint} (cases: {', '.join(by_name)})")
        out.append(by_name[n])
    return tuple(out)


# ------------------------------------------------------------------------------ running
@dataclass
class CaseResult:
    name: str
    fault: str
    refused: bool = False
    end_reason: str = ""
    exit_code: int | None = None
    stop_category: int | None = None
    reasons: str = "none"
    stop_flags: int = 0
    fault_cycle: int | None = None
    stop_cycle: int | None = None
    cycles_to_stop: int | None = None
    ms_to_stop: float | None = None
    cycles: int = 0
    rows: int = 0
    samples_lost: int | None = None
    clean_exit: bool = False
    counters: dict[str, Any] = field(default_factory=dict)
    faults: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    ok: bool = False
    problems: list[str] = field(default_factory=list)
    note: str = ""
    expected: str = ""
    record: str = ""  # the run record (Parquet) of the case

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _table(base: dict[str, dict[str, Any]], overrides: dict[str, dict[str, Any]]) -> dict:
    out = {k: dict(v) for k, v in base.items()}
    for k, v in overrides.items():
        out.setdefault(k, {}).update(v)
    return out


def _expected_text(e: Expect) -> str:
    if e.refused:
        return "refused before anything moves"
    if e.stop is False:
        return "no stop (tolerated, counted)"
    if e.stop:
        parts = [f"category {e.category} stop" if e.category is not None else "stop"]
        if e.reasons:
            parts.append(safety.describe(e.reasons))
        if e.max_cycles is not None:
            parts.append(f"<= {e.max_cycles} cycles")
        if e.max_ms is not None:
            parts.append(f"<= {e.max_ms:g} ms")
        return ", ".join(parts)
    return "-"


class HangError(RuntimeError):
    """Raised inside the loop of a case that is still running `hang_s` after its fault."""


class _Hooks:
    """The seams of one case's `run_rig`: `wrap_bus` (the master's bus, for the master-side
    faults), `on_target` (the emulator and its fault injector, or the sim-target process) and
    `cycle_hook` (times each cycle, applies the case's own fault at its cycle, aborts a run
    still going `hang_s` after it)."""

    def __init__(self, case: Case, n_max: int) -> None:
        self.case = case
        self.emu: Any = None
        self.proc: Any = None
        self.injector: Any = None
        self.bus: FaultableBus | None = None
        self.t_ns = np.zeros(n_max, dtype=np.int64)
        self.fault_cycle: int | None = None

    def wrap_bus(self, bus: Any) -> FaultableBus:
        self.bus = FaultableBus(bus)
        return self.bus

    def on_target(self, target: Any) -> None:
        if self.case.process:
            self.proc = target
            return
        self.emu = target
        if self.case.inject:
            # The emulator installs the faults of its [emulator.faults] (the case's specs) as its
            # frame tap when it is built: the injector to read the faults' report from.
            if target.tap is None:
                raise RuntimeError("the emulator did not install the case's faults as its frame tap")
            self.injector = target.tap

    def cycle_hook(self, k: int) -> None:
        if k == 0 and self.injector is not None:
            self.injector.origin = self.emu.stats.syncs  # loop cycle 0 = the next SYNC
        now = time.monotonic_ns()
        t_ns = self.t_ns
        if k < t_ns.shape[0]:
            t_ns[k] = now
        case = self.case
        fc = case.at_cycle
        if k > fc and 0 <= fc < t_ns.shape[0] and now - t_ns[fc] > case.hang_s * 1e9:
            raise HangError(f"still running {case.hang_s:g} s after the fault (cycle {k})")
        if k == fc:
            self._apply_fault(k)

    def _apply_fault(self, k: int) -> None:
        """The case's own fault, at the start of cycle k (before its SYNC)."""
        case, bus = self.case, self.bus
        if bus is not None and case.master == "bus_off":
            bus.go_bus_off()
            self.fault_cycle = k
        elif bus is not None and case.master == "interface_gone":
            bus.go_away()
            self.fault_cycle = k
        elif case.process and self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.fault_cycle = k


def run_case(
    case: Case,
    out_dir: Path,
    *,
    seed: int = 1,
    channel: str | None = None,
    controller: str | None = None,
    gains: dict[str, Any] | None = None,
) -> CaseResult:
    """Run one case and measure its reaction (never raises for the run's own failures).

    The realtime cross-process case runs on a machine that others share: when its run stops
    before the fault was applied (late frames under load), the fault was not tested, and the
    case is run again, at most 3 attempts; the earlier ends are kept in `note`."""
    earlier: list[str] = []
    for attempt in range(3 if case.process else 1):
        r = _run_case_once(
            case, out_dir, seed=seed, channel=channel, attempt=attempt, controller=controller, gains=gains
        )
        if not case.process or r.fault_cycle is not None or r.refused:
            break
        earlier.append(r.end_reason)
    if earlier:
        r.note = (
            (r.note + "; " if r.note else "")
            + "earlier attempts stopped before the fault: "
            + " | ".join(earlier)
        )
    return r


def _run_case_once(
    case: Case,
    out_dir: Path,
    *,
    seed: int,
    channel: str | None,
    attempt: int,
    controller: str | None = None,
    gains: dict[str, Any] | None = None,
) -> CaseResult:
    """One attempt of a case (see run_case): run it, read its record back, judge it."""
    res = CaseResult(case.name, case.fault, note=case.note, expected=_expected_text(case.expect))
    cfg = _case_config(case, seed, channel, controller, gains)
    run_id = "".join(ch if ch.isalnum() else "-" for ch in case.name).strip("-") or "case"
    if attempt:
        run_id += f"-attempt{attempt + 1}"
    hooks = _Hooks(case, 200_000)
    outcome = _run(case, cfg, Path(out_dir), run_id, hooks, res)
    if outcome is not None:
        _measure(outcome, hooks, res)
    if hooks.proc is not None:
        res.counters["sim_target_returncode"] = hooks.proc.poll()
    _judge(case.expect, res)
    return res


def _case_config(
    case: Case,
    seed: int,
    channel: str | None,
    controller: str | None = None,
    gains: dict[str, Any] | None = None,
) -> rigconfig.RigConfig:
    """MATRIX_CONFIG on the case's bus, with the case's overrides and faults, and the law
    `controller` (any spec: a built-in, 'pkg.mod:Class', 'file.py:Class' relative to the
    working directory, an entry point; None: the config's default) with `gains`."""
    if case.process:
        base = _table(
            MATRIX_CONFIG,
            {
                "rig": {"target": "sim-target"},
                "loop": {"mode": "realtime", "lockstep_timeout_s": 0.2},
                "can": {
                    "interface": "udp_multicast",
                    "channel": rigconfig.LOCAL_MULTICAST_GROUP,
                    "extra": {"port": free_udp_port()},
                },
                # A shared 2-core VM stalls a process for milliseconds now and then: no false
                # SYNC loss in the emulator, and a few late samples in a row are not a loss.
                "emulator": {"drive": {"sync_timeout_cycles": 50}},
                "drives": {"layout": "shared_torque"},
                "safety": {"feedback_loss_cycles": PROCESS_LOSS_CYCLES},
            },
        )
    else:
        name = channel or f"hil-faults-{os.getpid()}-{time.monotonic_ns()}"
        base = _table(MATRIX_CONFIG, {"can": {"interface": "virtual", "channel": name}})
    table = _table(base, case.overrides)
    table.setdefault("emulator", {})["faults"] = {"inject": list(case.inject), "seed": seed}
    if controller is not None:
        table["controller"] = {"kind": controller, **({"gains": dict(gains)} if gains else {})}
    return rigconfig.build(table, source=f"fault case {case.name!r}", base_dir=Path.cwd())


def _run(
    case: Case, cfg: rigconfig.RigConfig, out_dir: Path, run_id: str, hooks: _Hooks, res: CaseResult
) -> Any:
    """The case's run_rig: its outcome, or None with what went wrong said in `res`."""
    from hil.rig import runner as rig

    logs: list[str] = []
    t0 = time.monotonic()
    outcome = None
    try:
        outcome = rig.run_rig(
            cfg,
            out_dir=out_dir,
            run_id=run_id,
            log=logs.append,
            install_signals=False,
            on_target=hooks.on_target,
            cycle_hook=hooks.cycle_hook,
            wrap_bus=hooks.wrap_bus if case.master is not None else None,
        )
    except rig.RigError as exc:
        res.refused = True
        res.end_reason = f"refused: {exc}"
        res.exit_code = exc.exit_code
        res.clean_exit = not list(out_dir.glob(f"{run_id}*"))  # nothing was recorded
    except HangError as exc:
        res.end_reason = f"hung: {exc}"
        res.problems.append(f"hung: {exc}")
    except Exception as exc:
        res.end_reason = f"crashed: {type(exc).__name__}: {exc}"
        res.problems.append("exception escaped run_rig:\n" + traceback.format_exc(limit=8))
    res.wall_s = round(time.monotonic() - t0, 3)
    if hooks.injector is not None:
        res.faults = hooks.injector.report()
    return outcome


_COUNTERS = ("missing", "late", "duplicate", "malformed", "unexpected", "emcy", "send_errors", "recv_errors")


def _measure(outcome: Any, hooks: _Hooks, res: CaseResult) -> None:
    """The reaction of a run that ended, from its result and its record read back."""
    from hil.data import runlog

    r = outcome.result
    res.end_reason = r.end_reason
    res.exit_code = r.exit_code
    res.stop_category = r.stop_category
    res.stop_flags = int(r.stop_flags)
    res.reasons = safety.describe(r.stop_flags)
    res.cycles = r.cycles
    res.counters = {k: r.counters.get(k) for k in _COUNTERS if k in r.counters}
    res.record = str(outcome.record_path)
    try:
        records, meta = runlog.read_run(outcome.record_path)
    except runlog.RunLogError as exc:
        res.problems.append(f"the run record does not read back: {exc}")
        records, meta = None, {}
    if records is not None:
        res.rows = len(records)
        res.samples_lost = r.cycles - len(records)
        stops = np.flatnonzero(records["safety_flags"].astype(np.int64) & int(safety.STOP_REASONS))
        res.stop_cycle = int(stops[0]) if stops.size else None
        emu_ok = hooks.emu is None or (hooks.emu.loop_error is None and hooks.emu.stats.handler_errors == 0)
        res.clean_exit = meta.get("end_reason") == r.end_reason and emu_ok and res.samples_lost == 0
    # the fault's cycle: the injector's (relative to the loop), else the hook's
    fc = hooks.fault_cycle
    for f in res.faults:
        if f.get("started_cycle") is not None and f["started_cycle"] >= 0:
            fc = f["started_cycle"] if fc is None else min(fc, f["started_cycle"])
    res.fault_cycle = fc
    if res.stop_cycle is not None and fc is not None:
        res.cycles_to_stop = res.stop_cycle - fc
        if 0 <= fc < hooks.t_ns.shape[0] and res.stop_cycle < hooks.t_ns.shape[0]:
            res.ms_to_stop = round((hooks.t_ns[res.stop_cycle] - hooks.t_ns[fc]) / 1e6, 3)


def _judge(e: Expect, res: CaseResult) -> None:
    p = res.problems
    if res.end_reason.startswith(("hung:", "crashed:")):
        res.ok = False  # the problem is already said; nothing else can be judged
        return
    if e.refused is not None:
        if not res.refused:
            p.append("expected the run to be refused before anything moves")
        elif e.refused not in res.end_reason:
            p.append(f"refusal does not name {e.refused!r}: {res.end_reason}")
        if not res.clean_exit:
            p.append("a refused run left files behind")
        res.ok = not p
        return
    if res.refused:
        p.append(f"unexpected refusal: {res.end_reason}")
    if res.samples_lost not in (0,):
        p.append(f"samples lost in the record: {res.samples_lost}")
    if not res.clean_exit:
        p.append("the run did not end cleanly")
    stopped = res.stop_cycle is not None
    if e.stop is True and not stopped:
        p.append("expected a safety stop, the run went on")
    if e.stop is False and stopped:
        p.append(f"expected no stop, got: {res.end_reason}")
    if e.stop and stopped:
        if e.reasons and not res.stop_flags & e.reasons:
            p.append(f"stop reasons {res.reasons} lack {safety.describe(e.reasons)}")
        if e.category is not None and res.stop_category != e.category:
            p.append(f"stop category {res.stop_category}, expected {e.category}")
        if e.max_cycles is not None and (
            res.cycles_to_stop is None or not 0 <= res.cycles_to_stop <= e.max_cycles
        ):
            p.append(f"{res.cycles_to_stop} cycles from the fault to the stop, bound {e.max_cycles}")
        if e.max_ms is not None and (res.ms_to_stop is None or res.ms_to_stop > e.max_ms):
            p.append(f"{res.ms_to_stop} ms from the fault to the stop, bound {e.max_ms} ms")
    if e.stop is False and res.exit_code != safety.EXIT_OK:
        p.append(f"exit code {res.exit_code}, expected 0")
    for name, idx, op, value in e.counters:
        v = res.counters.get(name)
        if isinstance(v, list):
            v = sum(v) if idx is None else v[idx]
        ok = v is not None and {"==": v == value, ">=": v >= value, "<=": v <= value}[op]
        if not ok:
            where = "" if idx is None else f"[{idx}]"
            p.append(f"counter {name}{where} = {v}, expected {op} {value}")
    res.ok = not p


def run_matrix(
    cases: Sequence[Case],
    out_dir: str | os.PathLike,
    *,
    seed: int = 1,
    progress: Callable[[CaseResult], None] | None = None,
    controller: str | None = None,
    gains: dict[str, Any] | None = None,
) -> list[CaseResult]:
    """Run the cases one after the other with the law `controller` (any spec; None: the
    config's default) and its `gains`; run records go to OUT/runs/."""
    runs = Path(out_dir) / "runs"
    try:
        runs.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MatrixError(f"cannot create {runs}: {exc.strerror}") from exc
    for old in runs.glob("*.parquet"):
        with contextlib.suppress(OSError):
            old.unlink()
    results = []
    for case in cases:
        r = run_case(case, runs, seed=seed, controller=controller, gains=gains)
        results.append(r)
        if progress is not None:
            progress(r)
    return results


# ------------------------------------------------------------------------------ output
COLUMNS = (
    ("fault", 34),
    ("reaction", 44),
    ("cycles", 6),
    ("ms", 7),
    ("lost", 4),
    ("clean", 5),
    ("ok", 3),
)


def _row(r: CaseResult) -> list[str]:
    if r.refused:
        reaction = "refused: " + r.end_reason.removeprefix("refused: ")[:120]
    elif r.stop_cycle is None:
        c = r.counters
        bits = []
        for k in ("missing", "late", "duplicate", "malformed"):
            v = c.get(k)
            if isinstance(v, list) and sum(v):
                bits.append(f"{k} {v}")
        if c.get("unexpected"):
            bits.append(f"unexpected {c['unexpected']}")
        reaction = "no stop" + (" (" + ", ".join(bits) + ")" if bits else "") + f", exit {r.exit_code}"
    else:
        reaction = f"cat {r.stop_category}: {r.reasons}, exit {r.exit_code}"
    return [
        r.name,
        reaction,
        "-" if r.cycles_to_stop is None else str(r.cycles_to_stop),
        "-" if r.ms_to_stop is None else f"{r.ms_to_stop:.1f}",
        "-" if r.samples_lost is None else str(r.samples_lost),
        "yes" if r.clean_exit else "NO",
        "ok" if r.ok else "NO",
    ]


def format_table(results: Sequence[CaseResult]) -> str:
    """The plain-text table `hil faults` prints."""
    rows = [_row(r) for r in results]
    widths = [max(w, *(len(row[i]) for row in rows)) if rows else w for i, (_, w) in enumerate(COLUMNS)]
    widths = [min(w, 90) for w in widths]
    head = "  ".join(name.ljust(w) for (name, _), w in zip(COLUMNS, widths, strict=True))
    lines = [head, "  ".join("-" * w for w in widths)]
    for row in rows:
        lines.append("  ".join(cell[:w].ljust(w) for cell, w in zip(row, widths, strict=True)))
    return "\n".join(lines)


def format_markdown(results: Sequence[CaseResult], command: str = "hil faults") -> str:
    lines = [
        "# Fault matrix",
        "",
        f"`{command}`: every case is a complete run (lockstep, virtual bus, emulator in-process, "
        "unless said otherwise), read back from its run record. *cycles*: from the fault to the "
        "first cycle with a stop reason in the record; *ms*: the same in wall time; *lost*: "
        "cycles run minus rows in the record; *clean*: no exception, record finalized with the "
        "same end reason, emulator without errors.",
        "",
        "| fault | what | expected | reaction | cycles | ms | lost | clean | ok |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        row = _row(r)
        cells = [r.name, r.fault, r.expected, row[1], row[2], row[3], row[4], row[5], row[6]]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    bad = [r for r in results if not r.ok]
    lines.append("")
    if bad:
        lines.append("## Not as expected")
        for r in bad:
            lines.append(f"- **{r.name}**: " + "; ".join(p.splitlines()[0] for p in r.problems))
    else:
        lines.append(f"All {len(results)} cases as expected.")
    lines.append("")
    lines.append("## End reasons")
    for r in results:
        lines.append(f"- **{r.name}**: {r.end_reason}")
    notes = [r for r in results if r.note]
    if notes:
        lines.append("")
        lines.append("## Notes")
        for r in notes:
            lines.append(f"- **{r.name}**: {r.note}")
    return "\n".join(lines) + "\n"


def write_outputs(
    results: Sequence[CaseResult],
    out_dir: str | os.PathLike,
    command: str = "hil faults",
    controller: str | None = None,
) -> tuple[Path, Path]:
    d = Path(out_dir)
    md = d / "faults.md"
    js = d / "faults.json"
    md.write_text(format_markdown(results, command))
    doc = {
        "command": command,
        "config": MATRIX_CONFIG,
        "controller": controller,
        "all_ok": all(r.ok for r in results),
        "cases": [r.as_dict() for r in results],
    }
    js.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    return md, js
