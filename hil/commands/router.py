"""A Zenoh router for rigs and dashboards on several hosts (there is no zenohd package here).

Opens a Python Zenoh session in router mode on the given endpoints, with multicast scouting
and gossip off, and runs until SIGINT or SIGTERM. Rigs connect to it as clients (or peers);
dashboards must connect as clients: with gossip off a router does not broker between two
peers.

Where rigs and their users meet at a router, the router enforces who may command
(docs/security.md): `--users-file` (Zenoh user/password authentication of every session that
connects) or `--tls-ca/--tls-cert/--tls-key` (TLS with client certificates, on tls/
endpoints), `--allow-rig RIG=NAME` (the user or certificate CN that rig's relay logs in with:
only it may serve hil/RIG/**) and `--operator RIG=NAME` (who may query hil/RIG/control/*).
Every authenticated session may read telemetry; everything else is denied.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

NAME = "router"
HELP = "run a Zenoh router (Python session in router mode) until Ctrl-C"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hil.telemetry.zenoh_config import DEFAULT_ROUTER_PORT

    parser.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        help=f"endpoint to listen on, repeatable (default tcp/127.0.0.1:{DEFAULT_ROUTER_PORT})",
    )
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="another router to join, repeatable",
    )
    parser.add_argument(
        "--allow-non-loopback",
        action="store_true",
        help="accept non-loopback endpoints (the router is then reachable from the network)",
    )
    parser.add_argument("--duration", metavar="S", type=float, help="stop after S seconds")
    sec = parser.add_argument_group("security (docs/security.md)")
    sec.add_argument(
        "--users-file",
        metavar="F",
        help="Zenoh user/password authentication: `user:password` lines (mode 600)",
    )
    sec.add_argument("--tls-ca", metavar="PEM", help="TLS with client certificates: the CA that signed them")
    sec.add_argument("--tls-cert", metavar="PEM", help="the router's certificate (tls/ endpoints)")
    sec.add_argument("--tls-key", metavar="PEM", help="the router's private key (mode 600)")
    sec.add_argument(
        "--allow-rig",
        metavar="RIG=NAME",
        action="append",
        default=[],
        help="the user (or certificate CN) the relay of rig RIG logs in with; repeatable",
    )
    sec.add_argument(
        "--operator",
        metavar="RIG=NAME",
        action="append",
        default=[],
        help="a user (or certificate CN) allowed to command rig RIG; repeatable",
    )


def without_shared_memory(config_json: str) -> str:
    """The Zenoh config (JSON text, as hil.telemetry.zenoh_config builds it) with Zenoh's
    shared-memory transport off. Zenoh 1.10 has it on, with a 16 MiB pool per session for
    messages over 3 kB (a telemetry batch is 8.4 kB): every telemetry session that came and
    went left about 16-19 MB mapped in the router and in the dashboard (measured: +19 MB per
    session of 500 rows, 0 without data). Over loopback TCP the copy costs little."""
    doc = json.loads(config_json)
    doc.setdefault("transport", {})["shared_memory"] = {"enabled": False}
    return json.dumps(doc)


def check_endpoint_flags(flag: str, endpoints: tuple[str, ...] | list[str], allow_non_loopback: bool) -> None:
    """CliError for an endpoint given on the command line that is not loopback, naming the
    command's --allow-non-loopback flag (the config layer's own message names the config key
    allow_non_loopback=true, which a command-line user has no way to set)."""
    from hil.cli import CliError
    from hil.telemetry.zenoh_config import ZenohConfigError, parse_endpoint

    for text in endpoints:
        try:
            ep = parse_endpoint(text, flag)
        except ZenohConfigError as exc:
            raise CliError(str(exc)) from None
        if ep.is_unspecified:
            raise CliError(
                f"{flag} {text}: {ep.host} means every interface, reachable from the whole network; "
                "give an explicit address (tcp/127.0.0.1:PORT on one host, or this host's LAN "
                "address with --allow-non-loopback)"
            )
        if not ep.is_loopback and not allow_non_loopback:
            raise CliError(
                f"{flag} {text}: {ep.host} is not a loopback address: the telemetry would go on the "
                "network. Add --allow-non-loopback to do that on purpose (several hosts)"
            )


def _pairs(flag: str, values: list[str]) -> dict[str, list[str]]:
    from hil.cli import CliError

    out: dict[str, list[str]] = {}
    for text in values:
        rig, sep, names = text.partition("=")
        if not sep or not rig or not names:
            raise CliError(f"{flag} {text!r}: expected RIG=NAME (e.g. {flag} lab1=alice)")
        out.setdefault(rig, []).extend(n for n in names.split(",") if n)
    return out


def security_config(args: argparse.Namespace, config_json: str) -> str:
    """The router's config with the security flags applied (CliError naming the flag)."""
    from hil.cli import CliError
    from hil.telemetry.control import ControlOptions, RigAccess, router_security
    from hil.telemetry.zenoh_config import ZenohConfigError

    tls = (args.tls_ca, args.tls_cert, args.tls_key)
    if any(tls) and not all(tls):
        raise CliError(
            "--tls-ca, --tls-cert, --tls-key: give all three (the router's TLS and client certificates)"
        )
    if args.users_file and any(tls):
        raise CliError("--users-file or --tls-*: one way of authenticating the sessions, not both")
    rigs, operators = _pairs("--allow-rig", args.allow_rig), _pairs("--operator", args.operator)
    for rig in sorted(set(operators) - set(rigs)):
        raise CliError(f"--operator {rig}=...: give the rig's own identity too (--allow-rig {rig}=NAME)")
    auth = "usrpwd" if args.users_file else ("mtls" if all(tls) else "none")
    if auth == "none" and rigs:
        raise CliError(
            "--allow-rig/--operator: access control needs authentication (--users-file, or "
            "--tls-ca/--tls-cert/--tls-key)"
        )
    try:
        control = ControlOptions(
            auth=auth, users_file=args.users_file or "", tls_ca=args.tls_ca or "",
            tls_cert=args.tls_cert or "", tls_key=args.tls_key or "",
            allow_non_loopback=args.allow_non_loopback and auth != "none",
        )  # fmt: skip
        access = [RigAccess(r, tuple(rigs[r]), tuple(operators.get(r, ()))) for r in sorted(rigs)]
        return router_security(config_json, control, access)
    except ZenohConfigError as exc:
        # the options' key names the flag: users_file -> --users-file
        key, sep, rest = str(exc).partition(": ")
        flag = "--" + key.replace("_", "-")
        raise CliError(f"{flag}: {rest}" if sep and flag in _FILE_FLAGS else str(exc)) from None


_FILE_FLAGS = ("--users-file", "--tls-ca", "--tls-cert", "--tls-key")


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError
    from hil.telemetry.zenoh_config import DEFAULT_ROUTER_PORT, ZenohConfigError, router_config_json5

    listen = tuple(args.listen or (f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}",))
    check_endpoint_flags("--listen", listen, args.allow_non_loopback)
    check_endpoint_flags("--connect", args.connect, args.allow_non_loopback)
    try:
        text = without_shared_memory(
            router_config_json5(listen, tuple(args.connect), args.allow_non_loopback)
        )
    except ZenohConfigError as exc:
        raise CliError(str(exc)) from exc
    text = security_config(args, text)
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration {args.duration}: give a positive number of seconds")

    import zenoh

    stop = {"flag": False}

    def on_signal(*_: object) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(zenoh.Config.from_json5(text))
        except Exception as exc:
            msg = str(exc).split(" at /")[0]
            raise CliError(f"cannot open a router on {', '.join(listen)}: {msg}") from exc
        try:
            print(
                f"hil router: listening on {', '.join(listen)} (zid {session.zid()}); Ctrl-C to stop",
                file=sys.stderr,
                flush=True,
            )
            if args.allow_non_loopback and not (args.users_file or args.tls_ca):
                print(
                    "hil router: warning: no authentication: anyone who reaches these endpoints reads "
                    "the telemetry, and commands any rig connected here whose [control] is enabled "
                    "(docs/security.md)",
                    file=sys.stderr,
                    flush=True,
                )
            t_end = None if args.duration is None else time.monotonic() + args.duration
            while not stop["flag"] and (t_end is None or time.monotonic() < t_end):
                time.sleep(0.1)
        finally:
            session.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print("hil router: stopped", file=sys.stderr, flush=True)
    return 0
