"""Commission the drives of a rig, one tool at a time, before the first run: scan the bus,
read and write objects, reset faults, dump a drive's object dictionary. None of these enables a
drive or sends NMT, SYNC or PDOs (a fault reset leaves the drive in Switch on disabled).

The bus and the drives are the rig config's ([can], [drives]; `--eds` names the drives' EDS
for object names and types). With rig.target = "embedded" the emulator runs in this process
for the command, with "sim-target" it is started as a process, with "drives" (real drives, or
a sim-target started in another terminal from the same file) nothing is started.

    hil drives scan --config configs/two-terminal.toml [--json]
    hil drives sdo 1 read 0x6041 --config ...
    hil drives sdo 1 write 0x6072 1000 --config ...
    hil drives reset-faults --config ... [NODE ...]
    hil drives dump 1 --out node1.txt [--dcf node1.dcf] --config ...

Exit status: 0 done (scan: no problem found), 1 the scan found problems or a fault stayed,
2 bad arguments or config, 3 the bus or a drive could not be reached or refused.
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

    s = sub.add_parser("dump", help="every object of a node's dictionary as the drive reports it")
    _common(s)
    s.add_argument("node", type=int, help="node id")
    s.add_argument("--out", required=True, help="text file")
    s.add_argument("--dcf", help="also a DCF (the EDS with the drive's values) to this file")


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
    tool = {"scan": _scan, "sdo": _sdo, "reset-faults": _reset_faults, "dump": _dump}[args.drives_command]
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
