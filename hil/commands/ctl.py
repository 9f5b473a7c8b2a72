"""Command a running rig service over its Zenoh control plane (`[control] enabled = true` in
its config; docs/security.md): status, a job, gain changes, hold/resume, stops, shutdown.

    hil ctl --rig demo status
    hil ctl --rig demo run --controller rise --cycles 2 --gains alpha1=400 ks0=0.5
    hil ctl --rig demo gains set alpha1=400 ks0=0.5
    hil ctl --rig lab1 --connect tls/10.0.0.5:7447 --ca ca.pem --cert me.pem --key me.key estop

Exit codes: 0 the command was accepted (the reply on stdout, JSON), 1 it was refused (the
reason on stderr), 2 a bad command line, 3 the rig could not be reached or did not answer.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

NAME = "ctl"
HELP = "command a running rig service (hil serve) over its Zenoh control plane"

EXIT_REFUSED = 1
EXIT_UNREACHABLE = 3


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.telemetry.zenoh_config import DEFAULT_PEER_PORT

    p.add_argument(
        "--rig", required=True, help="the rig's name (rig.name of its config): keys hil/<rig>/control/*"
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        default=f"tcp/127.0.0.1:{DEFAULT_PEER_PORT}",
        help=f"the rig's listener or a hil router (default tcp/127.0.0.1:{DEFAULT_PEER_PORT})",
    )
    add_credential_arguments(p)
    p.add_argument(
        "--allow-non-loopback", action="store_true", help="connect off this host (needs credentials)"
    )
    p.add_argument("--timeout", metavar="S", type=float, default=None, help="seconds to wait for the answer")
    p.add_argument("--id", dest="command_id", metavar="ID", help="an id echoed in the reply and the event")
    sub = p.add_subparsers(dest="op", metavar="OP", required=True)
    status = sub.add_parser("status", help="state, job, cycle, the gains in force")
    status.add_argument("--job", type=int, help="only this job's entry: its end and its score")
    run = sub.add_parser("run", help="start a job")
    run.add_argument(
        "--controller",
        metavar="SPEC",
        help="a law: built-in name, pkg.mod:Class, file.py:Class (default: the rig config's)",
    )
    run.add_argument(
        "--trajectory",
        metavar="KIND|FILE.toml",
        help="a trajectory kind, or a TOML file with a [trajectory] table",
    )
    run.add_argument("--cycles", type=int, help="cycles to run (default: the whole trajectory)")
    run.add_argument("--gains", nargs="+", metavar="K=V", default=[], help="the law's gains")
    run.add_argument(
        "--guard-tracking-rad",
        type=float,
        metavar="RAD",
        help="abort the job to hold past this tracking error",
    )
    run.add_argument(
        "--guard-margin-m",
        type=float,
        metavar="M",
        help="abort the job to hold if it leaves its path's box + M",
    )
    run.add_argument(
        "--at-rest-rad-s", type=float, metavar="RAD_S", help="start once every joint is at most this fast"
    )
    gains = sub.add_parser("gains", help="change gains of the running law")
    gsub = gains.add_subparsers(dest="gains_op", metavar="set", required=True)
    gset = gsub.add_parser("set", help="set gains: K=V ...")
    gset.add_argument("assignments", nargs="+", metavar="K=V")
    sub.add_parser("hold", help="leave the job: hold the current pose")
    sub.add_parser("resume", help="resume after hold")
    stop = sub.add_parser("stop", help="a safety stop (drives disabled)")
    stop.add_argument("--category", type=int, choices=(0, 1), default=1, help="stop category (default 1)")
    sub.add_parser("estop", help="a category 0 stop now")
    sub.add_parser("shutdown", help="end the service: ramp down, disable, exit")


def parse_gains(flag: str, items: list[str]) -> dict[str, float]:
    """{name: value} of `K=V` words; CliError naming `flag` and the word otherwise."""
    from hil.cli import CliError

    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise CliError(f"{flag} {item!r}: expected NAME=VALUE, e.g. alpha1=400")
        try:
            v = float(value)
        except ValueError:
            raise CliError(f"{flag} {item!r}: {value!r} is not a number") from None
        if not math.isfinite(v):
            raise CliError(f"{flag} {item!r}: not a finite number")
        if name.strip() in out:
            raise CliError(f"{flag}: {name.strip()} given twice")
        out[name.strip()] = v
    return out


def trajectory_arg(text: str) -> dict[str, Any]:
    """--trajectory: a kind name, or a TOML file whose [trajectory] table (or whole text) is sent."""
    from pathlib import Path

    from hil.cli import CliError

    if text.endswith(".toml"):
        from hil.config import ConfigError, load_toml

        if not Path(text).is_file():
            raise CliError(f"--trajectory {text}: no such file")
        try:
            table = load_toml(text)
        except ConfigError as exc:
            raise CliError(f"--trajectory {text}: {exc}") from None
        table = table.get("trajectory", table)
        if not isinstance(table, dict):
            raise CliError(f"--trajectory {text}: [trajectory] is not a table")
        return dict(table)
    if not text.strip():
        raise CliError("--trajectory: give a kind (e.g. pick_and_place) or a TOML file")
    return {"kind": text}


def add_credential_arguments(p: argparse.ArgumentParser) -> None:
    """The control plane's credentials (`hil ctl`, `hil tune --serve`)."""
    p.add_argument("--user", help="Zenoh user name (user/password authentication)")
    p.add_argument("--password-file", metavar="F", help="the file holding that user's password (mode 600)")
    p.add_argument("--cert", metavar="PEM", help="TLS client certificate (mutual TLS)")
    p.add_argument("--key", metavar="PEM", help="its private key (mode 600)")
    p.add_argument("--ca", metavar="PEM", help="the CA certificate of the rig's (or router's) certificate")


def build_command(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """(op, its arguments) from the command line."""
    from hil.cli import CliError

    op = args.op
    cmd: dict[str, Any] = {}
    if op == "run":
        if args.controller:
            cmd["controller"] = args.controller
        if args.trajectory:
            cmd["trajectory"] = trajectory_arg(args.trajectory)
        if args.cycles is not None:
            if args.cycles < 1:
                raise CliError(f"--cycles {args.cycles}: give a positive number")
            cmd["cycles"] = args.cycles
        if args.gains:
            cmd["gains"] = parse_gains("--gains", args.gains)
        guard = {}
        if args.guard_tracking_rad is not None:
            guard["tracking_error_rad"] = args.guard_tracking_rad
        if args.guard_margin_m is not None:
            guard["workspace_margin_m"] = args.guard_margin_m
        if guard:
            cmd["guard"] = guard
        if args.at_rest_rad_s is not None:
            cmd["at_rest_rad_s"] = args.at_rest_rad_s
    elif op == "gains":
        cmd["set"] = parse_gains("gains set", args.assignments)
    elif op == "stop":
        cmd["category"] = args.category
    elif op == "status" and args.job is not None:
        cmd["job"] = args.job
    if args.command_id is not None:
        cmd["id"] = args.command_id
    return op, cmd


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError
    from hil.telemetry.control_client import ControlClient, ControlError
    from hil.telemetry.zenoh_config import ZenohConfigError

    op, cmd = build_command(args)
    kwargs: dict[str, Any] = {}
    if args.timeout is not None:
        kwargs["timeout_s"] = args.timeout
    try:
        client = ControlClient(
            args.rig, args.connect, user=args.user, password_file=args.password_file,
            cert=args.cert, key=args.key, ca=args.ca, allow_non_loopback=args.allow_non_loopback,
            **kwargs,
        )  # fmt: skip
    except ZenohConfigError as exc:
        raise CliError(str(exc)) from None
    try:
        reply = client.command(op, **cmd)
    except ValueError as exc:  # a command too long
        raise CliError(str(exc)) from None
    except ControlError as exc:
        print(f"hil ctl {op}: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    finally:
        client.close()
    print(json.dumps(reply, indent=2))
    if not reply.get("ok"):
        at = f" (cycle {reply['cycle']})" if reply.get("cycle") is not None else ""
        print(f"hil ctl {op}: refused{at}: {reply.get('error', 'no reason given')}", file=sys.stderr)
        return EXIT_REFUSED
    return 0
