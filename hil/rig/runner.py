"""A whole run, wired: config -> bus -> target (emulator or drives) -> bring-up -> loop ->
record. `hil run` and `hil demo` are thin shells over `run_rig`.

Everything that can be checked before anything moves is checked first: the config, the
trajectory against the workspace and the torque limits, the bus load of the layout.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import itertools
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

import hil.rig.first_run as first_run
from drivers import census
from drivers.bringup import bring_up_from_config
from drivers.bus import open_bus
from drivers.cyclic import CyclicMaster
from drivers.errors import CyclicConfigError, DriverError
from hil.control import plan
from hil.control.clock import LockstepClock, RealtimeClock
from hil.control.laws import GainError, Law, LawError, find_law
from hil.control.laws.feedforward import ModelFeedforward
from hil.control.loop import ControlLoop, RunResult
from hil.control.rt import configure_realtime, gc_paused
from hil.plugins import source_location
from hil.ports import free_udp_port
from hil.procs import child_popen_kwargs, stop_child
from hil.rig.can_io import CanRobotIO, CycleHook, CycleHookedIO
from hil.rig.rigconfig import RigConfig
from hil.robot import model, paths, trajectory
from hil.robot.paths.checks import PathLimits, PathRefusedError, check_reference


class RigError(RuntimeError):
    """A run that cannot start: the message says what and why; nothing has moved."""

    def __init__(self, message: str, exit_code: int = 3) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class RunOutcome:
    result: RunResult
    record_path: Path
    summary: dict[str, Any]
    telemetry: dict[str, Any]
    rt_warnings: list[str]
    busload: str


# ----------------------------------------------------------------------------- checks
def path_limits(cfg: RigConfig) -> PathLimits:
    """The limits a reference must stay within on this rig, each the tightest of the
    supervisor's ([safety]: it would stop the run), the motors' ([robot] torque) and, on an
    emulated robot, the plant's ([emulator.plant]: it would fail); named by their config keys
    for the messages."""
    s = cfg.safety
    emulated = cfg.rig.target != "drives"
    plant = cfg.emulator.plant
    torque = [
        (s.torque_limit_nm, "safety.torque_limit_nm"),
        (cfg.robot.torque_limit_nm, "robot.torque_limit_nm"),
    ]
    q_min = [(s.joint_min_rad, "safety.joint_min_rad")]
    q_max = [(s.joint_max_rad, "safety.joint_max_rad")]
    speed = [(s.max_speed_rad_s, "safety.max_speed_rad_s")]
    if emulated:
        if plant.torque_limit_nm is not None:
            torque.append((plant.torque_limit_nm, "emulator.plant.torque_limit_nm"))
        q_min.append((plant.q_min_rad, "emulator.plant.q_min_rad"))
        q_max.append((plant.q_max_rad, "emulator.plant.q_max_rad"))
        speed.append((plant.max_speed_radps, "emulator.plant.max_speed_radps"))
    # min() of (value, key) takes the first key on a tie: the supervisor's, listed first
    tau, tau_key = min(torque, key=lambda v: v[0])
    lo, lo_key = max(q_min, key=lambda v: v[0])
    hi, hi_key = min(q_max, key=lambda v: v[0])
    qd, qd_key = min(speed, key=lambda v: v[0])
    return PathLimits(
        torque_limit_nm=tau,
        q_min_rad=lo,
        q_max_rad=hi,
        qd_max_radps=qd,
        workspace_radius_m=s.workspace_radius_m,
        z_min_m=s.workspace_z_min_m,
        z_max_m=s.workspace_z_max_m,
        period_s=cfg.loop.period_s,
        keys={
            "torque_limit_nm": tau_key,
            "q_min_rad": lo_key,
            "q_max_rad": hi_key,
            "qd_max_radps": qd_key,
            "workspace_radius_m": "safety.workspace_radius_m",
            "z_min_m": "safety.workspace_z_min_m",
            "z_max_m": "safety.workspace_z_max_m",
        },
    )


def reference_for(cfg: RigConfig) -> trajectory.Reference:
    """The tabulated trajectory of [trajectory] (any kind, hil.robot.paths), refused (RigError,
    exit 2) before anything moves at its first sample that leaves the workspace or a
    singularity margin, the joint range or speed, or needs more torque than the motors have
    (inverse dynamics of the exact reference, with the heaviest payload): `check_path`."""
    t = cfg.trajectory
    try:
        cls, _info = paths.resolve(t.kind)
        ref = cls(cfg.robot, t.kind_options()).tabulate(cfg.loop.period_s)
    except (trajectory.TrajectoryError, model.ModelError) as exc:
        raise RigError(f"trajectory refused before anything moves: {exc}", 2) from exc
    except Exception as exc:  # a user's kind that fails in its own code: not a crash
        raise RigError(
            f"trajectory refused before anything moves: kind {t.kind!r} raised {type(exc).__name__}: {exc}", 2
        ) from exc
    if not isinstance(ref, trajectory.Reference):
        raise RigError(
            f"trajectory refused before anything moves: kind {t.kind!r} returned "
            f"{type(ref).__name__}, not a hil.robot.trajectory.Reference",
            2,
        )
    check_path(cfg, ref)
    return ref


def check_path(cfg: RigConfig, ref: trajectory.Reference) -> None:
    """RigError (exit 2) at the first sample of `ref` that breaks this rig's limits
    (`path_limits`, hil.robot.paths.checks); the torque with the heaviest payload configured."""
    params = cfg.robot.with_payload(max(cfg.robot.payload_kg, cfg.emulator.payload_kg))
    try:
        check_reference(params, ref, path_limits(cfg))
    except PathRefusedError as exc:
        raise RigError(f"trajectory refused before anything moves: {exc}", 2) from exc


def busload_text(cfg: RigConfig) -> str:
    from drivers.bringup import check_bus_load

    try:
        load = check_bus_load(cfg.drives.to_layout(), cfg.can.bitrate, cfg.drives.period_s)
    except ValueError as exc:  # BusLoadError and layout errors
        raise RigError(f"PDO layout refused: {exc}", 2) from exc
    return load.summary()


def make_controller(cfg: RigConfig) -> Law:
    """The config's law with its gains (and the model feedforward if asked); a RigError (exit
    2) if a user's law cannot be built."""
    c = cfg.controller
    try:
        cls, _ = find_law(c.kind)
        law = cls(c.gains, params=cfg.robot)
        if c.feedforward != "none":
            law = ModelFeedforward(law, c.feedforward, params=cfg.robot)
    except (LookupError, LawError, GainError) as exc:
        raise RigError(f"controller: {exc}", 2) from exc
    except Exception as exc:  # the user's constructor or setup: refused before anything moves
        raise RigError(
            f"controller {c.kind!r} could not be built: {type(exc).__name__}: {exc} "
            f"({source_location(type(exc))})",
            2,
        ) from exc
    return law


# ----------------------------------------------------------------------------- timing scale
SIM_TARGET_READY_S = 30.0  # sim-target's start-up (imports, numba cache) on a normal host, with margin


def scaled_waits(cfg: RigConfig) -> RigConfig:
    """cfg with its wall-clock waits multiplied by `rig.timing_scale` (1: cfg itself).

    On a machine that runs everything N times slower (a software-emulated VM), what a wait
    guards (an SDO answer, a lockstep cycle's samples, a SYNC of a lockstep master) takes N
    times longer, and a wait tuned for a normal host expires while nothing is wrong. The
    control period, its deadlines and the drives' heartbeat supervision are not waits but the
    realtime contract under test: they are never scaled (a slow machine holds a longer period
    instead, set in the config)."""
    k = cfg.rig.timing_scale
    if k == 1.0:
        return cfg

    def up(value: float, owner: Any, name: str) -> float:
        hi = next(f for f in dataclasses.fields(owner) if f.name == name).metadata["range"][1]
        return min(value * k, hi)

    drives = dataclasses.replace(
        cfg.drives, sdo_timeout_s=up(cfg.drives.sdo_timeout_s, cfg.drives, "sdo_timeout_s")
    )
    loop = dataclasses.replace(
        cfg.loop, lockstep_timeout_s=up(cfg.loop.lockstep_timeout_s, cfg.loop, "lockstep_timeout_s")
    )
    d = cfg.emulator.drive
    drive = dataclasses.replace(
        d, lockstep_sync_timeout_s=up(d.lockstep_sync_timeout_s, d, "lockstep_sync_timeout_s")
    )
    emulator = dataclasses.replace(cfg.emulator, drive=drive)
    return cfg.replace(drives=drives, loop=loop, emulator=emulator)


# ----------------------------------------------------------------------------- target
@contextlib.contextmanager
def target_running(
    cfg: RigConfig, log: Callable[[str], None], started: subprocess.Popen | None = None
) -> Iterator[Any]:
    """Start what stands in for the robot (or nothing, for real drives) for the run.
    `started`: a sim-target process spawned already (`spawn_sim_target`), waiting for its
    config."""
    target = cfg.rig.target
    if target == "drives":
        yield None
        return
    if target == "embedded":
        from sim_target.emulator import DeltaEmulator

        bus = open_bus(cfg.can)
        emu = DeltaEmulator(bus, cfg.emulator)
        try:
            emu.start()
            log(f"emulator: in-process on {cfg.can.interface} {cfg.can.channel or ''}".rstrip())
            yield emu
        finally:
            emu.stop()
            bus.shutdown()
        return
    # sim-target: a child process with the same bus, emulator and realtime sections. The
    # config goes in on its stdin (no temporary file to leave behind if this process is
    # killed); the child dies with this process (hil.procs: parent-death signal + watchdog).
    proc = started or spawn_sim_target()
    try:
        assert proc.stdin is not None
        try:
            proc.stdin.write(sim_target_toml(cfg, realtime=True).encode())
            proc.stdin.close()
        except BrokenPipeError:
            pass  # it exited at once: _wait_ready reports its output
        before = _wait_ready(proc, timeout_s=SIM_TARGET_READY_S * cfg.rig.timing_scale)
        for line in before.splitlines():
            if "realtime" in line or "warning" in line.lower():
                log(line.strip())
        log(f"emulator: sim-target process pid {proc.pid} on {cfg.can.describe()}")
        yield proc
    finally:
        stop_child(proc)  # SIGTERM: its own shutdown prints its counters
        # Its last words: the emulator's counters (frames of other nodes, echoes, ...).
        with contextlib.suppress(OSError, ValueError, TypeError):
            rest = (proc.stdout.read() or b"").decode(errors="replace") if proc.stdout else ""
            for line in rest.splitlines():
                if line.startswith("sim-target: stopped") or "error" in line:
                    log(line.strip())


def spawn_sim_target() -> subprocess.Popen:
    """A sim-target process that imports its modules and loads its numba kernels, then waits
    for its config on stdin (it opens no bus before): started as early as the rig can, its
    set-up overlaps the master's own (3 s of each here, 3 minutes in the emulated vcan guest).
    It dies with this process (hil.procs)."""
    return subprocess.Popen(
        [sys.executable, "-m", "sim_target", "--config", "-"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        **child_popen_kwargs(),
    )


def _wait_ready(proc: subprocess.Popen, timeout_s: float) -> str:
    """Wait for sim-target's 'ready' line (it prints one when its drives have booted);
    returns what it printed before that line."""
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    os.set_blocking(proc.stdout.fileno(), False)
    buf = b""
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            rest = proc.stdout.read() or b""
            raise RigError(f"sim-target exited with code {proc.returncode}: {(buf + rest).decode()[-2000:]}")
        chunk = proc.stdout.read() or b""
        buf += chunk
        at = buf.find(b"ready")
        if at >= 0:
            return buf[: buf.rfind(b"\n", 0, at) + 1].decode(errors="replace")
        time.sleep(0.02)
    raise RigError(f"sim-target did not report ready within {timeout_s} s: {buf.decode()[-2000:]}")


def sim_target_toml(cfg: RigConfig, realtime: bool = False) -> str:
    """The [can] and [emulator] sections of cfg as a sim-target config file, and [realtime]
    if `realtime` (sim-target sets its own scheduling from it, one priority below the loop's;
    without it, sim-target takes the [realtime] defaults)."""
    from hil.config import as_jsonable

    def toml_value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list | tuple):
            return "[" + ", ".join(toml_value(x) for x in v) + "]"
        raise TypeError(f"cannot write {v!r} to TOML")

    def table(name: str, d: dict) -> list[str]:
        lines = [f"[{name}]"]
        nested = []
        for k, v in d.items():
            if v is None:
                continue
            if isinstance(v, dict):
                nested.append((f"{name}.{k}", v))
            else:
                lines.append(f"{k} = {toml_value(v)}")
        for n, sub in nested:
            lines += ["", *table(n, sub)]
        return lines

    out = [*table("can", as_jsonable(cfg.can)), "", *table("emulator", as_jsonable(cfg.emulator))]
    if realtime:
        out += ["", *table("realtime", as_jsonable(cfg.realtime))]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- run
def _n_max(cfg: RigConfig, ref: trajectory.Reference) -> int:
    lo, lim = cfg.loop, cfg.safety
    approach_worst_s = 1.875 * 2 * math.pi / lo.approach_speed_rad_s + 0.2
    seconds = (
        lo.enable_timeout_s
        + approach_worst_s
        + lo.settle_s
        + ref.duration_s
        + lo.hold_s
        + max(lim.hold_s, lim.blend_s)
        + lim.ramp_s
        + 10 * lo.disable_timeout_s
        + cfg.record.margin_s
    )
    return math.ceil(seconds / lo.period_s) + 16


_run_counter = itertools.count(1)


def default_run_id(cfg: RigConfig, law_name: str = "") -> str:
    """<rig>-<controller>-<UTC time to the ms>-<pid>-<n>: unique for runs of one process."""
    t = _dt.datetime.now(_dt.UTC)
    now = t.strftime("%Y%m%dT%H%M%S") + f".{t.microsecond // 1000:03d}"
    return f"{cfg.rig.name}-{law_name or cfg.controller.kind}-{now}-{os.getpid()}-{next(_run_counter)}"


def run_rig(
    cfg: RigConfig,
    *,
    out_dir: str | Path | None = None,
    run_id: str | None = None,
    log: Callable[[str], None] = print,
    install_signals: bool = True,
    on_loop: Callable[[ControlLoop], None] | None = None,
    on_target: Callable[[Any], None] | None = None,
    controller: Law | None = None,
    wait_for_subscriber_s: float = 0.0,
    can_log: str | Path | None = None,
    cycle_hook: CycleHook | None = None,
    wrap_bus: Callable[[can.BusABC], can.BusABC] | None = None,
    serving: bool = False,
) -> RunOutcome:
    """One complete run (`serving`: a service, `hil serve`: hold the robot and run the jobs the
    control plane and [[schedule]] ask for until shutdown; hil.control.service). Raises
    RigError (nothing moved) or returns the outcome; the run record (a service's last) is
    finalized whatever happens once the loop has started.

    The seams for harnesses (tests, the fault matrix, benchmarks), each optional:
    - `controller` replaces the one of the config (a `hil.control.laws.Law` built in code);
    - `wrap_bus(bus) -> bus` wraps the bus the run opened (after `can_log`'s logger): the
      wrapped bus is the one bring-up and the cyclic master are built with, and the one shut
      down at the end (hil.rig.bus_faults.FaultableBus: bus-off, the interface going away);
    - `on_target(target)` gets what stands in for the robot once it runs, before bring-up:
      the emulator (embedded), the sim-target process (a Popen) or None (drives);
    - `on_loop(loop)` gets the loop before it runs;
    - `cycle_hook(k)` is called at the start of each loop cycle k (0 first), before its SYNC
      (hil.rig.can_io.CycleHookedIO). An exception it raises ends the run like a loop error.
    """
    cfg = with_bus_port(scaled_waits(cfg))
    # The sim-target sets itself up while this process does (it waits for its config, sent
    # once the census below has heard a quiet bus); ended here if it never gets it.
    early = spawn_sim_target() if cfg.rig.target == "sim-target" else None
    cfg, seat = _take_spin_seat(cfg, log)
    own_finalizer = _start_finalizer(log) if serving else None
    try:
        outcome = _run_rig(
            cfg,
            early,
            out_dir,
            run_id,
            log,
            install_signals,
            on_loop,
            on_target,
            controller,
            wait_for_subscriber_s,
            can_log,
            cycle_hook,
            wrap_bus,
            serving,
        )
        first_run.record(cfg, outcome.result.exit_code)
        return outcome
    finally:
        if early is not None:
            stop_child(early)
        if seat is not None:
            seat.release()
        if own_finalizer is not None:
            from hil.data import finalizer

            finalizer.install(None)
            own_finalizer.close()


def _take_spin_seat(cfg: RigConfig, log: Callable[[str], None]) -> tuple[RigConfig, Any]:
    """A host-wide seat for a realtime rig whose samples come from another process
    (hil.rig.spin_seats), and cfg with read_spin_s = 0 unless the seat may poll (a host with
    a CPU to spare for it). An embedded emulator's samples come from the loop's own pump: no
    seat, nothing changed."""
    import hil.rig.spin_seats as spin_seats

    lo = cfg.loop
    if lo.mode != "realtime" or _pumped(cfg):
        return cfg, None
    seat = spin_seats.take_seat()
    if lo.read_spin_s <= 0:
        return cfg, seat
    if seat is None:
        why = (
            f"other realtime rigs run on this host ({spin_seats.seat_count()} seat(s), one per two "
            "CPUs, hil.rig.spin_seats)"
        )
    elif not spin_seats.polling_allowed():
        why = f"{spin_seats.cpu_count()} CPU(s): none to spare for polling (hil.rig.spin_seats)"
    else:
        return cfg, seat
    log(f"realtime: {why}: this master waits for its samples without polling (read_spin_s = 0)")
    return cfg.replace(loop=dataclasses.replace(lo, read_spin_s=0.0)), seat


def _run_rig(
    cfg: RigConfig,
    early: subprocess.Popen | None,
    out_dir: str | Path | None,
    run_id: str | None,
    log: Callable[[str], None],
    install_signals: bool,
    on_loop: Callable[[ControlLoop], None] | None,
    on_target: Callable[[Any], None] | None,
    controller: Law | None,
    wait_for_subscriber_s: float,
    can_log: str | Path | None,
    cycle_hook: CycleHook | None,
    wrap_bus: Callable[[can.BusABC], can.BusABC] | None,
    serving: bool = False,
) -> RunOutcome:
    ref = reference_for(cfg)
    load_text = busload_text(cfg)
    controller = controller or make_controller(cfg)
    if not isinstance(controller, Law):
        raise RigError(
            f"controller: {type(controller).__name__} is not a hil.control.laws.Law (see README, "
            "'Write your own controller')",
            2,
        )
    model.warmup()
    _warm_up_law(controller)  # numba kernels compiled (or loaded) now, not in the first cycle
    if serving:
        check_fits_service(cfg, controller)
    out = Path(out_dir or cfg.record.out_dir)
    rid = (
        run_id
        or cfg.record.run_id
        or default_run_id(cfg, "serve" if serving else controller.name.replace("+", "-"))
    )

    bus = _open_bus(cfg, can_log, wrap_bus)
    try:
        check_bus_quiet(bus, cfg)  # before anything of this rig is on the bus
        refused = first_run.refusal(cfg)  # real drives: zero, limits, a slow first run
        if refused:
            raise RigError(refused, 2)
        with target_running(cfg, log, early) as target:
            if target is not None and cfg.can.interface != "virtual":
                check_bus_quiet(bus, cfg, emulator_started=True)
            if on_target is not None:
                on_target(target)
            infos = _bring_up(bus, cfg, log)
            law_decl = _law_declaration(controller)
            if serving:
                record = _create_idle_record(cfg, out, f"{rid}-idle-0001", load_text)
            else:
                record = _create_record(cfg, out, rid, ref, load_text, law_decl)
            tel_decl = SERVICE_LAW if serving else law_decl
            telemetry = _open_telemetry(cfg, log, wait_for_subscriber_s, record.dtype, tel_decl)
            _check_control_plane(cfg, telemetry, record, serving, log)
            # The cyclic master arms the heartbeat consumer: built after the slow set-up above
            # (telemetry, record file), so that no heartbeat goes unread for its timeout.
            master = _build_master(bus, cfg, infos, record, telemetry)
            io = CanRobotIO(master) if cycle_hook is None else CycleHookedIO(master, cycle_hook)
            service = _make_service(cfg, serving, telemetry, out, rid, load_text, log)
            service.start(record)
            loop = ControlLoop(
                io=io,
                clock=_clock(cfg),
                controller=controller,
                params=cfg.robot,
                limits=cfg.safety,
                options=cfg.loop,
                rows=record.rows,
                commit=record.commit,
                plan_builder=_plan_builder(cfg, ref, io),
                telemetry=telemetry,
                service=service,
            )
            if on_loop is not None:
                on_loop(loop)
            # The emulator in this process: from here on the loop runs it right after each
            # SYNC, in one thread (no GIL hand-over in the cycle; see _pumped). Until now it
            # ran on its own: bring-up's SDO exchanges wait for its answers.
            take_pump = target.hand_over if _pumped(cfg) else None
            result: RunResult | None = None
            rt_warnings: list[str] = []
            aborted: str | None = None
            try:
                with (
                    _signals_stop(loop, install_signals, service if serving else None),
                    _realtime(cfg, log, rt_warnings),
                ):
                    if take_pump is not None:
                        io.set_pump(take_pump())
                    with gc_paused():
                        master.supervisor.arm(time.monotonic_ns())  # heartbeat clocks start now
                        result = loop.run()
            except BaseException as exc:
                aborted = f"aborted by an error: {type(exc).__name__}: {exc}"
                raise
            finally:
                service.close()  # the worker finalizes the records handed to it before
                last = service.record
                if serving and result is not None and not result.stop_flags:
                    rest = result.end_reason.removeprefix("completed")  # e.g. "; drives did not ..."
                    result.end_reason = service.end_reason_of_current() + rest
                path, summary, tel_stats = _finalize(last, telemetry, master, result, rt_warnings, aborted)
                summary["service"] = service.status()["service"]
            return RunOutcome(result, path, summary, tel_stats, rt_warnings, load_text)
    finally:
        bus.shutdown()


# ----------------------------------------------------------------------------- service
# The record and telemetry schema of a service: no law between jobs; each job's law is named
# by its job_start event and its own record (hil.control.service).
SERVICE_LAW: dict[str, Any] = {"name": "service", "gains": [], "diagnostics": []}


def _start_finalizer(log: Callable[[str], None]) -> Any:
    """A service's records are finalized by a child process (hil.data.finalizer: pyarrow never
    in the control process, no Parquet writing in its cycle); started here, before the
    realtime set-up, installed for `_finalize`. None (records finalized in-process, logged)
    if one is installed already or it cannot start."""
    from hil.data import finalizer

    if finalizer.installed() is not None:
        return None
    try:
        fin = finalizer.Finalizer.start()
    except finalizer.FinalizeError as exc:
        log(f"service: no finalizer process ({exc}); records are finalized in this process")
        return None
    finalizer.install(fin)
    return fin


def check_fits_service(cfg: RigConfig, law: Law) -> None:
    """RigError (exit 2) when a law declares more diagnostics or gains than a service's record
    holds ([service] max_diagnostics, max_gains)."""
    n_diag, n_gains = len(law.diagnostics), len(law.live_gains())
    so = cfg.service
    if n_diag > so.max_diagnostics or n_gains > so.max_gains:
        raise RigError(
            f"controller {law.name}: {n_diag} diagnostics and {n_gains} gains; a service's record holds "
            f"{so.max_diagnostics} and {so.max_gains} (raise service.max_diagnostics / max_gains)",
            2,
        )


def _service_widths(cfg: RigConfig) -> tuple[int, int]:
    return cfg.service.max_diagnostics, cfg.service.max_gains


def _tail_cycles(cfg: RigConfig) -> int:
    """Cycles a record must keep after its last planned one: a stop's hold and ramp, the
    disable, the record's margin."""
    lo, lim = cfg.loop, cfg.safety
    seconds = max(lim.hold_s, lim.blend_s) + lim.ramp_s + 10 * lo.disable_timeout_s + cfg.record.margin_s
    return math.ceil(seconds / lo.period_s) + 16


def _create_idle_record(cfg: RigConfig, out: Path, rid: str, load_text: str) -> Any:
    """A record of the hold law between a service's jobs (rotated every service.idle_record_s;
    room for the enable at the start and a shutdown's ramp at the end)."""
    from hil.data import runlog

    n = math.ceil((cfg.service.idle_record_s + cfg.loop.enable_timeout_s) / cfg.loop.period_s)
    return runlog.RunLog.create(
        out,
        rid,
        n + _tail_cycles(cfg),
        metadata={"config_toml": cfg.text or None, "config": _jsonable_config(cfg), "rig": cfg.rig.name,
                  "controller": "service", "busload": load_text, "service_record": "idle"},
        law=SERVICE_LAW,
        widths=_service_widths(cfg),
    )  # fmt: skip


_WARM: set[type] = set()  # law classes whose compiled form this process has loaded


def _warm_in_process(law: Law) -> bool:
    """Whether `law` can be warmed up here without compiling: no compiled form, or its class
    (a wrapper's inner class) loaded already."""
    inner = getattr(law, "inner", law)
    return inner.kernels is None or type(inner) in _WARM


def compile_law_elsewhere(kind: str, timeout_s: float = 600.0) -> None:
    """Compile the law `kind`'s kernels in a child process (numba's on-disk cache keeps them):
    RigError with the child's error if they do not compile."""
    code = "import sys; from hil.control.laws import find_law; cls, _ = find_law(sys.argv[1]); cls().warmup()"
    try:
        done = subprocess.run(
            [sys.executable, "-c", code, kind], capture_output=True, text=True, timeout=timeout_s,
            **child_popen_kwargs(),
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise RigError(f"controller {kind}: its compiled form could not be built: {exc}", 2) from exc
    if done.returncode != 0:
        tail = (done.stderr or "").strip().splitlines()[-1:] or ["no message"]
        raise RigError(f"controller {kind}: its compiled form fails: {tail[0]}", 2)


def job_config(cfg: RigConfig, spec: dict[str, Any]) -> RigConfig:
    """The config of a service job: `spec` ("controller", "gains", "trajectory", "cycles", as
    a `run` command gives them) over the service's config. ConfigError naming the key."""
    import hil.rig.rigconfig as rigconfig
    from hil.config import ConfigError

    jcfg = cfg
    traj = spec.get("trajectory")
    if traj:
        import tomllib

        table = tomllib.loads(cfg.text) if cfg.text else {}
        table["trajectory"] = dict(traj)
        base = Path(cfg.source).parent if cfg.source and not cfg.source.startswith("<") else None
        fresh = rigconfig.build(table, source=f"{cfg.source} + run trajectory", text=cfg.text, base_dir=base)
        jcfg = cfg.replace(trajectory=fresh.trajectory)
    if spec.get("controller") or spec.get("gains") is not None:
        jcfg = rigconfig.with_controller(
            jcfg, spec.get("controller") or cfg.controller.kind, spec.get("gains")
        )
    cycles = spec.get("cycles")
    if cycles is not None:
        if jcfg.trajectory.options is not None:
            raise ConfigError(f"cycles: only for the pick_and_place, not kind {jcfg.trajectory.kind!r}")
        jcfg = jcfg.replace(trajectory=dataclasses.replace(jcfg.trajectory, cycles=int(cycles)))
    return jcfg


def _make_service(
    cfg: RigConfig,
    serving: bool,
    telemetry: Any,
    out: Path,
    rid: str,
    load_text: str,
    log: Callable[[str], None],
) -> Any:
    """The loop's command processor: a service's jobs (`serving`), or the one run of `hil
    run`, which takes the control plane's gains, stop and shutdown and the [[schedule]]."""
    from hil.config import ConfigError
    from hil.control.service import PreparedJob, Service
    from hil.data import runlog

    idle_n = itertools.count(2)

    def new_idle() -> Any:
        return _create_idle_record(cfg, out, f"{rid}-idle-{next(idle_n):04d}", load_text)

    def preload(spec: dict[str, Any]) -> Any:
        """The heavy part of a job: its config, reference (checked), law (compiled: a law
        class not loaded yet is compiled by a child process first, into numba's cache, so that
        this process only loads it; a compilation here would hold the GIL for seconds)."""
        try:
            jcfg = job_config(cfg, spec)
            ref = reference_for(jcfg)
            law = make_controller(jcfg)
            if not _warm_in_process(law):
                compile_law_elsewhere(jcfg.controller.kind)
            _warm_up_law(law)
            _WARM.add(type(getattr(law, "inner", law)))
            check_fits_service(jcfg, law)
        except (ConfigError, RigError) as exc:
            return str(exc)
        return jcfg, ref, law

    def prepare(job: int, spec: dict[str, Any], q_now: np.ndarray, preloaded: Any = None) -> PreparedJob:
        loaded = preloaded if preloaded is not None else preload(spec)
        if isinstance(loaded, str):
            raise RuntimeError(loaded)
        jcfg, ref, law = loaded
        builder = _plan_builder_of(jcfg, ref)
        record = runlog.RunLog.create(
            out,
            f"{rid}-job{job:04d}-{law.name.replace('+', '-')}",
            _n_max(jcfg, ref),
            metadata={"config_toml": jcfg.text or None, "config": _jsonable_config(jcfg), "rig": cfg.rig.name,
                      "controller": law.name, "busload": load_text, "service_record": "job", "job": job,
                      "job_spec": spec},
            law=_law_declaration(law),
            widths=_service_widths(cfg),
        )  # fmt: skip
        return PreparedJob(job, law, record, builder, spec, plan=builder(q_now), q_prepared=q_now)

    def finalize(record: Any, end_reason: str) -> None:
        """A record the loop left (the worker thread): by the finalizer process if there is
        one (the worker waits for it in a select, without the GIL), else here."""
        from hil.data import finalizer

        fin = finalizer.installed()
        if fin is not None and fin.alive:
            ticket = fin.submit(record, end_reason, {"end_reason": end_reason})
            fin.wait(ticket, FINALIZE_TIMEOUT_S)
            return
        summary = runlog.summarize(np.asarray(record.rows[: record.count]))
        record.finalize(end_reason, summary)

    def summarize(record: Any, law: Any) -> dict[str, Any]:
        """A job's score (the worker thread, before its record is finalized): the indices a
        tune scores, of its tracking rows (hil.data.metrics.tracking_indices)."""
        from hil.data.metrics import tracking_indices
        from hil.data.record import RUN_STATE_TRACK

        rows = np.asarray(record.rows[: record.count])
        track = rows[rows["run_state"] == RUN_STATE_TRACK]
        res = tracking_indices(
            track, cfg.robot.torque_limit_nm, cfg.loop.period_s, getattr(law, "diagnostics", ())
        )
        res["track_cycles"] = int(track.shape[0])
        return res

    if serving:  # the built-in laws loaded now (a few ms each from numba's cache)
        from hil.control.laws.registry import BUILTIN_LAWS

        for name in BUILTIN_LAWS:
            with contextlib.suppress(Exception):
                law = find_law(name)[0]()
                _warm_up_law(law)
                _WARM.add(type(law))
    return Service(
        options=cfg.service,
        period_s=cfg.loop.period_s,
        serving=serving,
        schedule=cfg.schedule,
        telemetry=telemetry if hasattr(telemetry, "take_command") else None,
        prepare=prepare if serving else None,
        preload=preload if serving else None,
        new_idle_record=new_idle if serving else None,
        finalize=finalize,
        summarize=summarize if serving else None,
        lockstep=cfg.loop.mode == "lockstep",
        log=log,
    )


# ----------------------------------------------------------------------------- run steps
VIRTUAL_CENSUS_S = 0.12  # the census window on python-can's in-process virtual bus [s]


def with_bus_port(cfg: RigConfig) -> RigConfig:
    """cfg with `can.port = 0` (udp_multicast, a free port) replaced by a port free now; the
    rig's own emulator (sim-target or embedded) gets the same one."""
    if cfg.can.interface != "udp_multicast" or cfg.can.port != 0:
        return cfg
    return cfg.replace(can=dataclasses.replace(cfg.can, port=free_udp_port()))


def check_bus_quiet(
    bus: can.BusABC, cfg: RigConfig, *, emulator_started: bool = False
) -> census.Census | None:
    """Listen for `drives.census_s` before this master sends anything (and before the rig
    starts its own emulator); RigError naming what was heard if another master, emulator or
    device talks there (drivers.census). Returns what was heard (None: no census).

    `emulator_started`: the check again once the rig's own emulator runs, on a bus shared
    between processes: two rigs that started at the same moment both heard a quiet bus, and
    now two emulators answer for every node id."""
    d = cfg.drives
    window_s = d.census_s
    if cfg.can.interface == "virtual":
        # in-process only: no other process can be on it, only another bus of this process on
        # the same channel name; one heartbeat period of the emulator is enough to hear it
        window_s = min(window_s, VIRTUAL_CENSUS_S)
    if window_s <= 0:
        return None
    own_target = cfg.rig.target != "drives"
    try:
        if emulator_started:
            while bus.recv(0) is not None:  # queued while it started: not in the window
                pass
        heard = census.listen(bus, window_s)
    except (can.CanError, OSError) as exc:
        raise RigError(f"cannot listen on the CAN bus ({cfg.can.describe()}): {exc}") from exc
    problems = census.foreign_traffic(
        heard,
        node_ids=d.node_ids,
        master_node_id=d.master_node_id,
        drives_present=emulator_started or not own_target,
        rpdo_cob_ids=d.to_layout().command_cob_ids(),
        heartbeat_ms=cfg.emulator.drive.heartbeat_ms if emulator_started else d.heartbeat_ms,
        other_node_ids=d.other_node_ids,
    )
    if not problems:
        return heard
    if emulator_started:
        when = "after this rig started its emulator"
        who = "another rig that started at the same moment (or another sim-target)"
    elif own_target:
        when, who = "before this rig started its emulator", "another sim-target or master"
    else:
        when, who = "before this master sent anything", "another master or a second device"
    raise RigError(
        f"{'; '.join(problems)} {when}: {who} shares this bus ({cfg.can.describe()}). Stop it, or give "
        "this rig a bus of its own ([can] port, or another channel); drives.census_s = 0 skips this check"
    )


def _open_bus(
    cfg: RigConfig, can_log: str | Path | None, wrap_bus: Callable[[can.BusABC], can.BusABC] | None
) -> can.BusABC:
    """The master's bus: opened from [can], logged to `can_log` if given, then wrapped."""
    try:
        bus = open_bus(cfg.can)
    except DriverError as exc:
        raise RigError(f"cannot open the CAN bus: {exc}") from exc
    try:
        if can_log is not None:
            from drivers.canlog import LoggedBus, open_logger

            try:
                bus = LoggedBus(bus, open_logger(can_log))
            except DriverError as exc:
                raise RigError(str(exc), 2) from exc
        if wrap_bus is not None:
            bus = wrap_bus(bus)
    except BaseException:
        bus.shutdown()
        raise
    return bus


def _bring_up(bus: can.BusABC, cfg: RigConfig, log: Callable[[str], None]) -> list:
    """SDO configuration of every drive (identity, PDO mapping, timing): their DriveInfos."""
    try:
        infos = bring_up_from_config(bus, cfg.drives, cfg.can.bitrate)
    except (DriverError, CyclicConfigError) as exc:
        # Another master that started at the same moment passes every census and then
        # answers our SDO channel: say so rather than "is node 1 powered?".
        try:
            heard = check_bus_quiet(bus, cfg, emulator_started=True)
        except RigError as foreign:
            raise RigError(f"{foreign} (drive bring-up failed meanwhile: {exc})") from exc
        hint = ""
        if heard is not None and heard.quiet and cfg.rig.target == "drives":
            hint = (
                f"; nothing at all is on the bus ({cfg.can.describe()}): with rig.target = "
                f'"drives", are the drives (or `sim-target --config {cfg.source}`) running on it?'
            )
        raise RigError(f"drive bring-up failed: {exc}{hint}") from exc
    log(drives_text(infos, cfg.drives.node_ids))
    return infos


def drives_text(infos: list, node_ids: tuple[int, ...]) -> str:
    """One line for the drives brought up: an identity shared by all of them is named once."""
    texts = [str(i.identity) if hasattr(i, "identity") else str(i) for i in infos]
    ids = ", ".join(str(n) for n in node_ids)
    if texts and len(set(texts)) == 1:
        return f"drives: nodes {ids}, {len(texts)} x {texts[0]}"
    return "drives: " + "; ".join(f"node {n}: {t}" for n, t in zip(node_ids, texts, strict=False))


def _open_telemetry(
    cfg: RigConfig, log: Callable[[str], None], wait_for_subscriber_s: float, dtype: Any, law: dict[str, Any]
) -> Any:
    """The run's telemetry publisher (off, with the reason logged, when it cannot be); waits up
    to `wait_for_subscriber_s` for a subscriber (a dashboard started with the run). Its schema
    is the record's dtype with the law's declaration."""
    from hil.data.record import schema_json
    from hil.telemetry.publisher import TelemetryPublisher

    telemetry = TelemetryPublisher.open(
        cfg.telemetry, cfg.rig.name, schema=schema_json(dtype, law), control=cfg.control
    )
    if not telemetry.enabled:
        log(f"telemetry off: {telemetry.off_reason}")
        return telemetry
    log(f"telemetry: on, keys hil/{cfg.rig.name}/ ({cfg.telemetry.mode})")
    deadline = time.monotonic() + wait_for_subscriber_s
    while wait_for_subscriber_s > 0 and not telemetry.has_subscribers():
        if time.monotonic() > deadline:
            log(f"telemetry: no subscriber after {wait_for_subscriber_s} s, running anyway")
            break
        time.sleep(0.05)
    return telemetry


def _check_control_plane(
    cfg: RigConfig, telemetry: Any, record: Any, serving: bool, log: Callable[[str], None]
) -> None:
    """[control] enabled: the relay must serve the control plane. A service that nobody can
    reach is refused (RigError, nothing moved); a run goes on, logged."""
    if not cfg.control.enabled:
        return
    if telemetry.control_enabled:
        log(f"control plane: on, hil/{cfg.rig.name}/control/* (auth {cfg.control.auth})")
        return
    why = telemetry.off_reason if not telemetry.enabled else "the relay does not serve it"
    if serving:
        record.finalize(f"not started: control plane unavailable: {why}")
        telemetry.close()
        raise RigError(f"[control] enabled = true but the control plane is unavailable: {why}")
    log(f"control plane: off ({why}); the run goes on without it")


def _law_declaration(law: Law) -> dict[str, Any]:
    """The law's declaration for the record and telemetry (JSON-able gains)."""
    from hil.config import as_jsonable

    return as_jsonable(law.declaration())


def _warm_up_law(law: Law) -> None:
    """Compile (or load) the law's kernels now, not in the first cycle (RigError, exit 2, if
    the user's kernels do not compile)."""
    try:
        law.warmup()
    except Exception as exc:
        what = f"{type(exc).__name__}: {exc}"
        raise RigError(f"controller {law.name}: its compiled form fails: {what}", 2) from exc


def _create_record(
    cfg: RigConfig, out: Path, rid: str, ref: trajectory.Reference, load_text: str, law: dict[str, Any]
) -> Any:
    """The run record, sized for the longest run the plan allows, with the config and the
    law's declaration (name, gains, diagnostics) in it."""
    from hil.data import runlog

    return runlog.RunLog.create(
        out,
        rid,
        _n_max(cfg, ref),
        metadata={
            "config_toml": cfg.text or None,
            "config": _jsonable_config(cfg),
            "rig": cfg.rig.name,
            "controller": law["name"],
            "busload": load_text,
        },
        law=law,
    )


def _build_master(bus: can.BusABC, cfg: RigConfig, infos: list, record: Any, telemetry: Any) -> Any:
    """The cyclic master over the brought-up drives. If it cannot be built, the record is
    finalized as not started and telemetry closed before the RigError."""
    d = cfg.drives
    try:
        return CyclicMaster.from_bring_up(
            bus,
            d.to_layout(),
            infos,
            heartbeat_timeout_ms=d.heartbeat_timeout_ms,
            state_timeout_cycles=d.state_timeout_cycles,
            controlword_refresh_cycles=d.controlword_refresh_cycles,
            master_heartbeat=d.master_heartbeat(),
            spin_ns=round(cfg.loop.read_spin_s * 1e9),
        )
    except (DriverError, CyclicConfigError) as exc:
        record.finalize(f"not started: {exc}")
        telemetry.close()
        raise RigError(f"drive set-up failed: {exc}") from exc


def _clock(cfg: RigConfig) -> LockstepClock | RealtimeClock:
    period = cfg.loop.period_s
    return LockstepClock(period) if cfg.loop.mode == "lockstep" else RealtimeClock(period)


def _plan_builder(
    cfg: RigConfig, ref: trajectory.Reference, io: CanRobotIO
) -> Callable[[np.ndarray], plan.Plan]:
    """The loop's plan builder. The plan is built now, from the pose the drives report before
    the loop (a 1 kHz cycle has no time for it); the loop rebuilds it only if the robot moved
    in between."""
    build = _plan_builder_of(cfg, ref)
    q_pre = io.read_pose()
    prebuilt = build(q_pre) if q_pre is not None else None

    def plan_builder(q_start: np.ndarray) -> plan.Plan:
        if prebuilt is not None and np.abs(q_start - q_pre).max() <= 1e-3:
            return prebuilt
        return build(q_start)

    return plan_builder


def _plan_builder_of(cfg: RigConfig, ref: trajectory.Reference) -> Callable[[np.ndarray], plan.Plan]:
    """q_start -> the plan of `ref` on this rig (approach from q_start, settle, track, hold)."""

    def build(q_start: np.ndarray) -> plan.Plan:
        return plan.build_plan(
            cfg.robot,
            ref,
            q_start,
            cfg.loop.period_s,
            settle_s=cfg.loop.settle_s,
            hold_s=cfg.loop.hold_s,
            approach_speed_rad_s=cfg.loop.approach_speed_rad_s,
        )

    return build


def _pumped(cfg: RigConfig) -> bool:
    """Whether the loop runs the emulator itself (see run_rig): always for the emulator in
    this process. Lockstep: one thread, a run deterministic to the bit. Realtime too: as a
    thread of this process the emulator answered each SYNC only when the loop let go of the
    GIL, and the loop holds it while it polls the bus for the samples (read_spin_s), so
    answers came after the read budget and runs stopped on feedback loss within 8-243
    cycles (2 of 2 runs, and 2 of 2 with the emulator thread at SCHED_FIFO 70; without the
    poll 1614-2344 cycles). Pumped right after the SYNC, its TPDOs are queued before the
    loop reads: 4 of 4 runs completed, every sample fresh (benchmarks/bench_embedded.py)."""
    return cfg.rig.target == "embedded"


@contextlib.contextmanager
def _signals_stop(loop: ControlLoop, install: bool, service: Any = None) -> Iterator[None]:
    """SIGINT and SIGTERM request a controlled stop of the loop while the block runs; of a
    service, its shutdown (ramp down, disable, exit 0)."""
    old_handlers = {}

    def on_signal(s: int, _f: Any) -> None:
        name = f"{signal.Signals(s).name} received"
        if service is not None:
            service.request_shutdown(name)
        else:
            loop.request_stop(name)

    if install:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(sig, on_signal)
    try:
        yield
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)


@contextlib.contextmanager
def _realtime(cfg: RigConfig, log: Callable[[str], None], warnings: list[str]) -> Iterator[None]:
    """Realtime mode: the process's scheduling, memory locking and timer slack of [realtime]
    for the block, undone after; what was refused is logged and appended to `warnings`."""
    if cfg.loop.mode != "realtime":
        yield
        return
    r = cfg.realtime
    priority = r.priority or None  # 0: leave the scheduling alone
    report = configure_realtime(
        priority, r.cpu, r.lock_memory, r.timer_slack_ns, r.switch_interval_s, lock_on_fault=r.lock_on_fault
    )
    warnings.extend(report.warnings)
    for w in report.warnings:
        log(f"realtime: {w}")
    try:
        yield
    finally:
        report.restore()


def _finalize(
    record: Any,
    telemetry: Any,
    master: Any,
    result: RunResult | None,
    rt_warnings: list[str],
    aborted: str | None,
) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """Whatever ended the run: the record finalized with its summary and end reason,
    telemetry closed, the drives left without torque. Returns (record path, summary,
    telemetry stats).

    With a finalizer installed (hil.data.finalizer.install: a process that runs one run after
    another) the record is finalized by its child process, pyarrow never imported here; a
    finalizer that died is replaced by finalizing here, so no record is lost."""
    from hil.data import finalizer, runlog

    telemetry.flush()
    extra: dict[str, Any] = {}
    if result is not None:
        extra["counters"] = result.counters
        extra["exit_code"] = result.exit_code
        end_reason = result.end_reason
    else:
        end_reason = aborted or "aborted by an error"
    extra["end_reason"] = end_reason  # a law's fault: its exception and file:line are here
    extra["telemetry"] = telemetry.stats()
    extra["rt_warnings"] = rt_warnings
    fin = finalizer.installed()
    live: Path | None = None
    if fin is not None:
        try:
            ticket = fin.submit(record, end_reason, extra)
            live = record.path_live
            done = fin.wait(ticket, FINALIZE_TIMEOUT_S)
            path, summary = done.path, done.summary
        except finalizer.FinalizeTimeoutError:
            raise  # still being written by the child: the live files stay for `hil recover`
        except finalizer.FinalizeError:
            fin = None  # the child is gone: finalized here below, from the live files if handed off
    if fin is None and live is not None:
        path, summary = runlog.finalize_live(live, end_reason, extra)
    elif fin is None:
        summary = runlog.summarize(np.asarray(record.rows[: record.count])) | extra
        path = record.finalize(end_reason, summary)
    tel_stats = telemetry.stats()
    telemetry.close()
    # Leave the drives without torque whatever happened (idempotent on a clean end).
    with contextlib.suppress(Exception):
        master.send_torques(np.zeros(master.n))
    return path, summary, tel_stats


FINALIZE_TIMEOUT_S = 600.0  # the finalizer child's time for one record: FinalizeTimeoutError after it


def _jsonable_config(cfg: RigConfig) -> dict:
    from hil.config import as_jsonable

    return {
        f.name: as_jsonable(getattr(cfg, f.name))
        for f in dataclasses.fields(cfg)
        if f.name not in ("source", "text")
    }
