"""Commission the drives of a rig, one tool at a time, before the first run: scan the bus,
read and write objects, reset faults, dump a drive's object dictionary (these four enable
nothing and send no NMT, SYNC or PDO; a fault reset leaves the drive in Switch on disabled),
then find the zero and jog (these two enable the drives, at a low torque limit written to
their 0x6072; the jog only while its dead-man is held).

The bus and the drives are the rig config's ([can], [drives]; `--eds` names the drives' EDS
for object names and types). With rig.target = "embedded" the emulator runs in this process
for the command, with "sim-target" it is started as a process, with "drives" (real drives, or
a sim-target started in another terminal from the same file) nothing is started.

    hil drives scan --config configs/two-terminal.toml [--json]
    hil drives sdo 1 read 0x6041 --config ...
    hil drives sdo 1 write 0x6072 1000 --config ...
    hil drives reset-faults --config ... [NODE ...]
    hil drives dump 1 --out node1.txt [--dcf node1.dcf] --config ...
    hil drives zero --config F --out F.zeroed.toml [--pose q1,q2,q3]
    hil drives jog --config F.zeroed.toml --joint 2 --by 0.1 | --to q1,q2,q3 | --pose x,y,z

Exit status: 0 done (scan: no problem found), 1 the scan found problems, a fault stayed or a
jog was stopped short, 2 bad arguments or config, 3 the bus or a drive could not be reached or
refused, or a move was refused or stopped.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

NAME = "drives"
HELP = "commission the drives: scan the bus, read/write objects (SDO), reset faults, dump"


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", help="rig config (TOML: [can], [drives], [rig] target); default: built-in defaults"
    )
    p.add_argument("--eds", help="EDS/DCF of the drives (names, types, identity check); default: drives.eds")
    p.add_argument("--interface", help="override can.interface (socketcan, udp_multicast, virtual, ...)")
    p.add_argument("--channel", help="override can.channel (can0, vcan0, ...)")
    p.add_argument("--port", type=int, help="override can.port (udp_multicast)")
    p.add_argument("--bitrate", type=int, help="override can.bitrate")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="drives_command", metavar="TOOL", required=True)
    s = sub.add_parser("scan", help="find the nodes, their identity, state, errors and 402 objects")
    _common(s)
    s.add_argument(
        "--ids", default="1-127", help="node ids to probe: '1-127', '1,2,3', '1-8,20' (default all)"
    )
    s.add_argument(
        "--window", type=float, default=0.3, help="how long to listen for answers [s] (default 0.3)"
    )
    s.add_argument("--json", action="store_true", help="JSON instead of the table")

    s = sub.add_parser("sdo", help="read or write one object of one node by SDO")
    _common(s)
    s.add_argument("node", type=int, help="node id")
    s.add_argument("action", choices=("read", "write"))
    s.add_argument("object", help="INDEX[:SUB], index in hex: 0x6041, 0x1018:1, 0x608F:0x02")
    s.add_argument("value", nargs="?", help="value to write (0x.. hex, decimal, text for strings)")
    s.add_argument("--type", choices=("bool", "i8", "i16", "i32", "u8", "u16", "u32", "str"),
                   help="data type of an object the EDS does not have")  # fmt: skip

    s = sub.add_parser("reset-faults", help="reset the faults of the drives (they stay disabled)")
    _common(s)
    s.add_argument("nodes", nargs="*", type=int, help="node ids (default: drives.node_ids)")

    s = sub.add_parser("zero", help="find position_offset_counts and direction at a known pose")
    _common(s)
    s.add_argument("--pose", default="0,0,0", help="the known pose q1,q2,q3 [rad] (a jig at q = 0: 0,0,0)")
    s.add_argument(
        "--out", required=True, help="the copy of the config to write (the config itself is untouched)"
    )
    _motion(s, deadman="none")
    s.add_argument("--yes", action="store_true", help="do not ask to confirm that the arms are at the pose")

    s = sub.add_parser(
        "jog", help="a slow move of one joint or to a pose, at a low torque limit, with a dead-man"
    )
    _common(s)
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--joint", type=int, choices=(1, 2, 3), help="the joint to move (with --by)")
    g.add_argument("--to", help="joint target q1,q2,q3 [rad]")
    g.add_argument("--pose", help="plate target x,y,z [m] (inverse kinematics)")
    s.add_argument("--by", type=float, help="with --joint: move it by this much [rad]")
    _motion(s, deadman="stdin")

    s = sub.add_parser("dump", help="every object of a node's dictionary as the drive reports it")
    _common(s)
    s.add_argument("node", type=int, help="node id")
    s.add_argument("--out", required=True, help="text file")
    s.add_argument("--dcf", help="also a DCF (the EDS with the drive's values) to this file")


def _motion(s: argparse.ArgumentParser, deadman: str) -> None:
    s.add_argument(
        "--torque-limit", type=float, default=5.0, help="written to the drives' 0x6072 [N m] (default 5)"
    )
    s.add_argument("--speed", type=float, default=0.1, help="joint speed [rad/s] (default 0.1)")
    s.add_argument(
        "--deadman",
        default=deadman,
        help="stdin: moves while bytes arrive (a held key, a client writing) and stops when stdin closes "
        "or 0.3 s pass without one; udp:PORT: while datagrams arrive on 127.0.0.1:PORT; none"
        f" (default {deadman})",
    )


def parse_floats(text: str, n: int, what: str) -> list[float]:
    from hil.cli import CliError

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != n:
        raise CliError(f"{what} {text!r}: expected {n} numbers separated by commas")
    return v


def make_deadman(spec: str):
    from hil.cli import CliError
    from hil.rig import motion

    if spec == "none":
        return motion.Always()
    if spec == "stdin":
        return motion.stdin_deadman()
    if spec.startswith("udp:"):
        try:
            return motion.udp_deadman(int(spec[4:]))
        except (ValueError, OSError) as exc:
            raise CliError(f"--deadman {spec}: {exc}") from None
    raise CliError(f"--deadman {spec!r}: stdin, udp:PORT or none")


def parse_ids(text: str) -> list[int]:
    from hil.cli import CliError

    out: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            a, b = int(lo), int(hi or lo)
            out.extend(range(a, b + 1))
    except ValueError:
        raise CliError(f"--ids {text!r}: expected ranges like '1-127' or '1,2,3'") from None
    bad = [n for n in out if not 1 <= n <= 127]
    if bad or not out:
        raise CliError(f"--ids {text!r}: node ids are 1..127")
    return sorted(set(out))


def load_config(args: argparse.Namespace):
    """The rig config with the command-line overrides (CliError on a bad one)."""
    import dataclasses

    from hil.cli import CliError
    from hil.config import ConfigError
    from hil.rig import rigconfig

    try:
        cfg = rigconfig.load(args.config) if args.config else rigconfig.default(rig={"target": "drives"})
        changes: dict[str, Any] = {}
        for name in ("interface", "channel", "port", "bitrate"):
            v = getattr(args, name, None)
            if v is not None:
                changes[name] = v
        if changes:
            cfg = cfg.replace(can=dataclasses.replace(cfg.can, **changes))
        if getattr(args, "eds", None):
            cfg = cfg.replace(drives=dataclasses.replace(cfg.drives, eds=str(args.eds)))
    except (ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if cfg.drives.eds and not Path(cfg.drives.eds).is_file():
        raise CliError(f"EDS {cfg.drives.eds}: no such file")
    return cfg


class ToolFailedError(Exception):
    """The bus or a drive could not be reached (exit 3)."""


@contextlib.contextmanager
def on_the_bus(cfg, log=print) -> Iterator[Any]:
    """The master's bus, with the rig's emulator running for the block when the rig has one."""
    from drivers.bus import open_bus
    from drivers.errors import DriverError
    from hil.rig import runner

    cfg = runner.with_bus_port(runner.scaled_waits(cfg))
    try:
        bus = open_bus(cfg.can)
    except DriverError as exc:
        raise ToolFailedError(f"cannot open the CAN bus: {exc}") from exc
    try:
        try:
            with runner.target_running(cfg, lambda m: log(m, file=sys.stderr)):
                yield bus
        except runner.RigError as exc:
            raise ToolFailedError(str(exc)) from exc
    finally:
        bus.shutdown()


def run(args: argparse.Namespace) -> int:
    from drivers.errors import DriverError
    from hil.cli import CliError

    cfg = load_config(args)
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        # canopen logs every abort it answers as an ERROR: the tools report them themselves
        logging.getLogger("canopen").setLevel(logging.CRITICAL)
    tool = {"scan": _scan, "sdo": _sdo, "reset-faults": _reset_faults, "dump": _dump, "zero": _zero,
            "jog": _jog}[args.drives_command]  # fmt: skip
    try:
        return tool(args, cfg)
    except ToolFailedError as exc:
        print(f"hil drives {args.drives_command}: {exc}", file=sys.stderr)
        return 3
    except DriverError as exc:
        if isinstance(exc, ValueError):  # sdo_tool.SdoInputError: a bad object, value or type
            raise CliError(str(exc)) from None
        print(f"hil drives {args.drives_command}: {exc}", file=sys.stderr)
        return 3


def _od_for(cfg):
    from drivers.eds import od_for

    eds = cfg.drives.eds or None
    return lambda node_id: od_for(node_id, eds)


def expectation(cfg):
    from drivers.eds import eds_identity, od_for
    from drivers.scan import ScanExpectation

    d = cfg.drives
    return ScanExpectation(
        node_ids=tuple(d.node_ids),
        vendor_id=d.vendor_id,
        product_code=d.product_code,
        revision=d.revision,
        counts_per_rev=d.counts_per_rev,
        rated_torque_mnm=d.rated_torque_mnm,
        eds=eds_identity(od_for(None, d.eds)) if d.eds else None,
        eds_name=Path(d.eds).name if d.eds else "",
        eds_objects=frozenset(od_for(None, d.eds).keys()) if d.eds else frozenset(),
    )


def _scan(args: argparse.Namespace, cfg) -> int:
    from drivers import scan
    from hil.cli import CliError

    ids = parse_ids(args.ids)
    if not 0.05 <= args.window <= 10:
        raise CliError(f"--window {args.window}: 0.05..10 s")
    skip = () if cfg.drives.master_node_id is None else (cfg.drives.master_node_id,)
    with on_the_bus(cfg) as bus:
        result = scan.scan(
            bus, ids, window_s=args.window, sdo_timeout_s=cfg.drives.sdo_timeout_s, expect=expectation(cfg),
            skip_ids=skip,
        )  # fmt: skip
    if args.json:
        print(json.dumps(result.to_json(), indent=1))
    else:
        print(scan.table(result))
    return 0 if result.ok else 1


def _type_of(args: argparse.Namespace) -> int | None:
    from drivers import objects as obj

    return obj.DATA_TYPE_SHORT[args.type] if getattr(args, "type", None) else None


def _sdo(args: argparse.Namespace, cfg) -> int:
    from drivers import sdo_tool
    from hil.cli import CliError

    ref = sdo_tool.parse_object(args.object)
    if args.action == "write" and args.value is None:
        raise CliError("sdo write: give the VALUE")
    if args.action == "read" and args.value is not None:
        raise CliError(f"sdo read takes no value (got {args.value!r})")
    with on_the_bus(cfg) as bus, sdo_tool.Session(bus, _od_for(cfg), cfg.drives.sdo_timeout_s) as s:
        if args.action == "read":
            print(f"node {args.node}: {s.read(args.node, ref, _type_of(args)).line()}")
        else:
            back = s.write(args.node, ref, args.value, _type_of(args))
            print(
                f"node {args.node}: wrote {args.value} to {ref}"
                + (f"; reads back {back.line()}" if back else "")
            )
    return 0


def _reset_faults(args: argparse.Namespace, cfg) -> int:
    from drivers import sdo_tool

    nodes = args.nodes or list(cfg.drives.node_ids)
    code = 0
    with on_the_bus(cfg) as bus, sdo_tool.Session(bus, _od_for(cfg), cfg.drives.sdo_timeout_s) as s:
        for n in nodes:
            try:
                out = sdo_tool.reset_fault(s, n)
            except sdo_tool.SdoToolError as exc:
                print(f"node {n}: {exc}")
                code = 3
                continue
            print(out.line())
            if out.after in ("Fault", "Fault reaction active"):
                code = max(code, 1)
    return code


def _dump(args: argparse.Namespace, cfg) -> int:
    from drivers import sdo_tool
    from hil.cli import CliError

    out = Path(args.out)
    for p in (out, Path(args.dcf) if args.dcf else None):
        if p is not None and not p.parent.is_dir():
            raise CliError(f"{p}: folder {p.parent} does not exist")
    with on_the_bus(cfg) as bus, sdo_tool.Session(bus, _od_for(cfg), cfg.drives.sdo_timeout_s) as s:
        lines, od = sdo_tool.dump(s, args.node)
    src = cfg.drives.eds or "the standard CiA 301/402 objects (no EDS given)"
    out.write_text(
        f"# node {args.node}, objects of {src}, as the drive reports them\n" + "\n".join(lines) + "\n"
    )
    msg = f"node {args.node}: {len(lines)} objects to {out}"
    if args.dcf:
        sdo_tool.write_dcf(od, Path(args.dcf), args.node)
        msg += f", DCF {args.dcf}"
    print(msg)
    return 0


def _motion_options(args: argparse.Namespace, cfg):
    from hil.cli import CliError
    from hil.rig import motion

    if not 0.01 <= args.torque_limit <= 50:
        raise CliError(f"--torque-limit {args.torque_limit}: 0.01..50 N m")
    if not 0.001 <= args.speed <= 1.0:
        raise CliError(f"--speed {args.speed}: 0.001..1 rad/s (a commissioning move is slow)")
    if args.torque_limit > cfg.drives.max_torque_nm:
        raise CliError(
            f"--torque-limit {args.torque_limit} is above drives.max_torque_nm {cfg.drives.max_torque_nm}"
        )
    return motion.MotionOptions(torque_limit_nm=args.torque_limit, speed_rad_s=args.speed)


def _zero(args: argparse.Namespace, cfg) -> int:
    import numpy as np

    from hil.cli import CliError
    from hil.config import ConfigError
    from hil.rig import motion, rigconfig

    q_known = np.array(parse_floats(args.pose, 3, "--pose"))
    out = Path(args.out)
    if args.config and out.resolve() == Path(args.config).resolve():
        raise CliError("--out is the config itself: the zero is written to a copy, give another file")
    if not out.parent.is_dir():
        raise CliError(f"--out {out}: folder {out.parent} does not exist")
    opts = _motion_options(args, cfg)
    print(f"zero: 1. put the arms at the known pose q = {q_known.tolist()} rad (mechanical stops or a jig)")
    if not args.yes:
        input("        then press Enter (Ctrl-C to stop) ")
    with on_the_bus(cfg) as bus:
        dm = make_deadman(args.deadman)
        try:
            with motion.MotionSession(bus, cfg, opts, dm, axis="drive") as s:
                print("zero: 2. positions read; direction check: a soft hold, the arms sag a little")
                r = motion.find_zero(s, q_known)
        except motion.MotionError as exc:
            raise ToolFailedError(str(exc)) from exc
    for i, n in enumerate(cfg.drives.node_ids):
        print(
            f"  node {n}: {r.counts_at_pose[i]} increments at the pose, sagged {r.sag_counts[i]:+d}: "
            f"direction {r.direction[i]:+d}, offset {r.offset_counts[i]}"
        )
    motion.write_zero(Path(args.config) if args.config else None, out, r.offset_counts, r.direction)
    try:
        check = rigconfig.load(out)
    except ConfigError as exc:
        raise ToolFailedError(f"the copy {out} does not load: {exc}") from exc
    sc = check.drives.expected_scalings()
    assert [x.position_offset_counts for x in sc] == r.offset_counts and [
        x.direction for x in sc
    ] == r.direction
    print(
        f"zero: 3. verified: back at the pose with the new zero, the plate is {r.x_error_m * 1000:.3f} mm "
        f"from FK(q_known); written to {out} (the config given is unchanged)"
    )
    return 0


def _jog(args: argparse.Namespace, cfg) -> int:
    import numpy as np

    from hil.cli import CliError
    from hil.rig import motion
    from hil.robot import model

    opts = _motion_options(args, cfg)
    if args.joint is not None and args.by is None:
        raise CliError("--joint needs --by RAD")
    if args.joint is None and args.by is not None:
        raise CliError("--by goes with --joint")
    if args.joint is not None and abs(args.by) > 0.5:
        raise CliError(f"--by {args.by}: at most 0.5 rad in one jog")
    if not (cfg.drives.position_offset_counts and cfg.drives.direction) and cfg.rig.target == "drives":
        raise CliError(
            "drives.position_offset_counts and drives.direction are not set: run `hil drives zero` first "
            "(a jog moves in the model's axes)"
        )
    with on_the_bus(cfg) as bus:
        dm = make_deadman(args.deadman)
        try:
            with motion.MotionSession(bus, cfg, opts, dm) as s:
                q_now = s.sample().q_rad.copy()
                if args.joint is not None:
                    target = q_now.copy()
                    target[args.joint - 1] += args.by
                elif args.to is not None:
                    target = np.array(parse_floats(args.to, 3, "--to"))
                else:
                    try:
                        target = model.ik(cfg.robot, parse_floats(args.pose, 3, "--pose"))
                    except model.ModelError as exc:
                        raise CliError(f"--pose {args.pose}: {exc}") from None
                print(
                    f"jog: from q = {np.round(q_now, 4).tolist()} to {np.round(target, 4).tolist()} rad at "
                    f"{opts.speed_rad_s} rad/s, torque limit {opts.torque_limit_nm} N m, "
                    f"dead-man {args.deadman}"
                )
                r = motion.jog(s, target)
        except motion.MotionError as exc:
            raise ToolFailedError(str(exc)) from exc
    x = model.fk(cfg.robot, r.q_end)
    where = f"q = {np.round(r.q_end, 4).tolist()} rad, plate at {np.round(x * 1000, 1).tolist()} mm"
    if r.stopped_by:
        print(f"jog: stopped ({r.stopped_by}) at {where}; drives disabled")
        return 1
    print(f"jog: {'reached' if r.reached else 'ended near'} {where}; drives disabled")
    return 0 if r.reached else 1
