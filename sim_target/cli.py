"""`sim-target --config FILE [--can-log FILE] [--fault SPEC ...]`: the virtual Delta robot as
its own process.

The config file (`-`: read from stdin) uses three sections, all optional: `[can]`
(`drivers.bus.BusConfig`: any python-can interface; udp_multicast only on interface-local
groups unless allowed), `[emulator]` (`sim_target.options.EmulatorOptions`, with
`[emulator.drive]`, `[emulator.plant]` and `[emulator.faults]`) and `[realtime]`
(`hil.control.rt.RtOptions`). A whole rig config (`hil run --config`) serves as well: of its
other sections sim-target reads `rig.name` (the udp_multicast port derived from it and the user
id when `can.port` is unset, as `hil run` derives it) and `loop.mode` (the emulator's timing
follows the master's, as in a run), and ignores the rest ([controller], [drives], ...); unknown
keys in the sections it uses, and unknown sections, are still errors.

In realtime timing the process asks for SCHED_FIFO itself, at `realtime.priority` - 10 (70 by
default: below the master's loop, above everything else), memory locked, the timer slack and
GIL switch interval of [realtime]; what the system refuses is printed as a warning and the
emulator runs anyway. `realtime.priority = 0` leaves the scheduling alone.

`--fault KIND:key=value,...` (repeatable) adds faults to those of the config
(`sim_target.faults`; `--fault-seed` seeds them); a `kill` fault SIGKILLs this process. The
process prints one line with "ready" once its drives have booted, runs until SIGINT or
SIGTERM (when a rig started it: SIGTERM or the rig's death, hil.procs; Ctrl-C is the
rig's, which stops first and then ends it), then stops, closes the bus
and the CAN log, prints its counters (and what each fault did) and exits with 0. Bad
configuration or fault spec, an unopenable bus or log: a message naming the problem and exit
code 2; the bus failing while running: exit code 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE = 0, 1, 2
# Sections of a rig config (hil.rig.rigconfig.SCHEMA) that sim-target does not use; rig and
# loop it reads one key of each (see the module docstring).
RIG_SECTIONS_IGNORED = frozenset(
    {"robot", "trajectory", "controller", "drives", "safety", "telemetry", "record", "service", "control"}
)
RT_PRIORITY_BELOW_LOOP = 10
LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".mf4", ".txt")


class CliError(Exception):
    """A user error: printed without a traceback, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    from sim_target.faults import catalogue

    p = argparse.ArgumentParser(
        prog="sim-target",
        description="Virtual Delta robot: three emulated CiA 402 drives over the rigid-body plant.",
        epilog=catalogue(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        required=True,
        type=Path,
        help="TOML file with [can], [emulator], [realtime] (a whole rig config is accepted); - reads stdin",
    )
    p.add_argument("--version", action="version", version=f"sim-target {_version()}")
    p.add_argument(
        "--can-log",
        type=Path,
        action="append",
        default=[],
        help="log every frame with python-can's writer for the suffix: .log (candump), .asc, .blf, "
        ".trc, .csv, .mf4 (needs asammdf); .gz compresses; repeat it for several formats",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:key=value,...",
        help="inject a fault (repeatable), added to [emulator.faults]; e.g. "
        "loss:node=2,frames=tpdo1,at_cycle=900,for_cycles=3 (kinds and keys below)",
    )
    p.add_argument(
        "--fault-seed", type=int, default=None, metavar="N", help="seed of the faults (overrides the config)"
    )
    p.add_argument(
        "--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level"
    )
    return p


def _version() -> str:
    from hil import __version__

    return __version__


def _read_table(path: Path) -> tuple[dict, str]:
    from hil.config import ConfigError, load_toml, loads_toml

    try:
        if str(path) == "-":
            return loads_toml(sys.stdin.read(), "<stdin>"), "<stdin>"
        return load_toml(path), str(path)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def _load(path: Path):
    """(bus config, emulator options, realtime options) from a sim-target or a rig config."""
    import dataclasses as dc

    from drivers.bus import BusConfig, udp_port_for
    from hil.config import ConfigError, load_config
    from hil.control.rt import RtOptions
    from sim_target.options import TIMING_CHOICES, EmulatorOptions

    table, source = _read_table(path)
    problems = []
    rig = table.get("rig", {})
    loop = table.get("loop", {})
    for name, sec in (("rig", rig), ("loop", loop)):
        if not isinstance(sec, dict):
            problems.append(f"{name}: expected a table [{name}]")
    name = rig.get("name", "delta") if isinstance(rig, dict) else "delta"
    mode = loop.get("mode") if isinstance(loop, dict) else None
    if not isinstance(name, str) or not name:
        problems.append(f"rig.name: expected a non-empty string, got {name!r}")
    if mode is not None and mode not in TIMING_CHOICES:
        problems.append(f"loop.mode: {mode!r} is not one of {', '.join(TIMING_CHOICES)}")
    # [[schedule]] too: the master's commands (an array of tables, not a section of options)
    used = {k: v for k, v in table.items() if k not in RIG_SECTIONS_IGNORED | {"rig", "loop", "schedule"}}
    try:
        cfg = load_config(used, {"can": BusConfig, "emulator": EmulatorOptions, "realtime": RtOptions})
    except ConfigError as exc:
        problems += exc.problems
    if problems:
        raise CliError(str(ConfigError(problems, source)))
    bus, emu, rt = cfg["can"], cfg["emulator"], cfg["realtime"]
    if mode is not None and emu.timing != mode:  # as hil.rig.rigconfig.build does
        emu = dc.replace(emu, timing=mode)
    if bus.interface == "udp_multicast" and bus.udp_port is None:
        bus = dc.replace(bus, port=udp_port_for(name))
    return bus, emu, rt


def _realtime(rt, log=print) -> None:
    """SCHED_FIFO (below the loop), locked memory, timer slack, switch interval, as hil run
    asks for them; refusals are printed, never fatal."""
    from hil.control.rt import configure_realtime

    priority = max(1, rt.priority - RT_PRIORITY_BELOW_LOOP) if rt.priority else None
    rt_log = logging.getLogger("hil.control.rt")
    level = rt_log.level
    rt_log.setLevel(logging.ERROR)  # its warnings are printed below, once
    try:
        report = configure_realtime(priority, None, rt.lock_memory, rt.timer_slack_ns, rt.switch_interval_s)
    finally:
        rt_log.setLevel(level)
    for w in report.warnings:
        log(f"sim-target: realtime: {w}")


def _with_faults(options, specs: Sequence[str], seed: int | None):
    """The options with the --fault specs added (each checked, naming the argument)."""
    from sim_target.faults import FaultSpec, FaultSpecError
    from sim_target.options import FaultOptions, OptionsError

    for text in specs:
        try:
            FaultSpec.parse(text)
        except FaultSpecError as exc:
            raise CliError(f"--fault {text!r}: {exc}") from None
    if seed is not None and not 0 <= seed < 2**63:
        raise CliError(f"--fault-seed {seed}: outside 0..2**63-1")
    if not specs and seed is None:
        return options
    fo = options.faults
    try:
        faults = FaultOptions(inject=(*fo.inject, *specs), seed=fo.seed if seed is None else seed)
        return dataclasses.replace(options, faults=faults)
    except OptionsError as exc:
        raise CliError(f"--fault: {exc}") from None


def _kill_self() -> None:
    """The `kill` fault in this process: die as abruptly as `kill -9` makes it."""
    import os

    os.kill(os.getpid(), signal.SIGKILL)


def _open_log(path: Path):
    import can

    name = path.name.lower().removesuffix(".gz")
    if not name.endswith(LOG_SUFFIXES):
        raise CliError(f"--can-log {path}: unknown log format; use one of {', '.join(LOG_SUFFIXES)}")
    if not path.parent.is_dir():
        raise CliError(f"--can-log {path}: directory {path.parent} does not exist")
    try:
        return can.Logger(path)
    except (OSError, ValueError, ImportError, NotImplementedError) as exc:  # .mf4 needs asammdf
        raise CliError(f"--can-log {path}: cannot write the log: {exc}") from None


def _open_logs(paths: list[Path]):
    from drivers.canlog import MultiLogger

    opened = []
    try:
        for path in paths:
            opened.append(_open_log(path))
    except BaseException:
        for listener in opened:
            listener.stop()
        raise
    return opened[0] if len(opened) == 1 else MultiLogger(opened)


def run(args: argparse.Namespace) -> int:
    from drivers.bus import open_bus
    from drivers.errors import DriverError
    from sim_target import faults
    from sim_target.emulator import DeltaEmulator

    if args.config == "-":
        # Started early by a rig (hil.rig.runner.spawn_sim_target): the numba kernels load
        # while the master sets itself up and listens to the bus; the config comes after.
        from hil.robot import plant

        plant.warmup()
    bus_cfg, options, rt = _load(args.config)
    options = _with_faults(options, args.fault, args.fault_seed)
    can_log = _open_logs(args.can_log) if args.can_log else None
    try:
        bus = open_bus(bus_cfg)
    except DriverError as exc:
        if can_log is not None:
            can_log.stop()
        raise CliError(str(exc)) from None
    if can_log is not None:
        # Logged where the frames pass (stamped before send, one writer thread in stamp
        # order, one channel for the bus), not by the emulator: bus.shutdown() closes it.
        from drivers.canlog import LoggedBus

        bus = LoggedBus(bus, can_log)
        can_log = None
        # The writer thread must hand the GIL back to the emulator's loop at once, not after
        # the default 5 ms: as hil.control.rt does for the master's loop.
        sys.setswitchinterval(min(sys.getswitchinterval(), 100e-6))
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if getattr(args, "rig_parent", None):
        # Started by a rig: Ctrl-C (sent to the whole process group) is the master's, which
        # stops in a controlled way and then ends us with SIGTERM; an emulator that died
        # first would turn that stop into a feedback loss.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    emulator = None
    injector = None
    try:
        emulator = DeltaEmulator(bus, options)
        injector = faults.install(emulator, on_kill=_kill_self)

        def ready() -> None:
            ids = ", ".join(str(n) for n in options.node_ids)
            where = f"port {bus_cfg.udp_port}, " if bus_cfg.interface == "udp_multicast" else ""
            print(
                f"sim-target: ready: nodes {ids} on {bus_cfg.interface} {bus.channel_info}, {where}"
                f"{options.timing}, period {options.period_s * 1e3:g} ms",
                flush=True,
            )

        if not options.lockstep:
            _realtime(rt, lambda text: print(text, flush=True))
        if injector is not None:
            print(f"sim-target: faults: {'; '.join(str(f) for f in injector.specs)}", flush=True)
        try:
            emulator.serve(stop, on_ready=ready)
        except Exception as exc:
            print(f"sim-target: error: the bus failed: {exc}", file=sys.stderr)
            return EXIT_RUNTIME
        return EXIT_OK
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if emulator is not None:
            emulator.stop()
            counters = {k: v for k, v in dataclasses.asdict(emulator.stats).items() if v}
            print(f"sim-target: stopped: {counters}", flush=True)
            if injector is not None:
                print(f"sim-target: faults: {json.dumps(injector.report())}", flush=True)
        if can_log is not None:
            can_log.stop()
        bus.shutdown()


def main(argv: Sequence[str] | None = None) -> int:
    from hil.procs import watch_parent

    parent = watch_parent()  # started by a rig: end with it (SIGTERM: the normal stop below)
    args = build_parser().parse_args(argv)
    args.rig_parent = parent
    logging.basicConfig(level=args.log_level, format="sim-target %(levelname)s %(name)s: %(message)s")
    if args.log_level != "DEBUG":
        # The library's SDO server logs every malformed request at ERROR: a babbling node
        # would flood stderr and slow the loop. The drives count them (stats.sdo_*).
        logging.getLogger("canopen.sdo.server").setLevel(logging.CRITICAL)
    try:
        return run(args)
    except CliError as exc:
        print(f"sim-target: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:  # options the loader accepts but the model refuses (IK, plant)
        print(f"sim-target: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
