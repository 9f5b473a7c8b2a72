"""Live Rerun dashboard of a rig's Zenoh telemetry, or the replay of a saved run.

Sinks: --save FILE.rrd, --serve (a gRPC server on 127.0.0.1 that `rerun --connect` or the
web viewer reads), --connect URL (an open viewer), or the native viewer when a display
exists and no other sink is given. By default the dashboard is a Zenoh client of the rig's
loopback peer (tcp/127.0.0.1:7448); give the router's endpoint with --connect-zenoh when
the rig publishes through `hil router`.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import sys
from urllib.parse import urlparse

NAME = "dashboard"
HELP = "log a rig's telemetry (or a saved run) to Rerun: errors, torques, gains, timing, 3D"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hil.telemetry.zenoh_config import DEFAULT_PEER_PORT

    parser.add_argument(
        "--rig",
        default="demo",
        help="rig name: key prefix hil/<rig>/ (default demo, the rig of hil demo and configs/demo.toml; "
        "when it is silent the dashboard says which rigs publish)",
    )
    parser.add_argument(
        "--connect-zenoh",
        metavar="ENDPOINT",
        default=f"tcp/127.0.0.1:{DEFAULT_PEER_PORT}",
        help="the rig's Zenoh peer or a router (default tcp/127.0.0.1:%(default)s)".replace(
            "%(default)s", str(DEFAULT_PEER_PORT)
        ),
    )
    parser.add_argument(
        "--zenoh-mode",
        choices=("client", "peer"),
        default="client",
        help="client works against the rig's peer and a router alike (default client)",
    )
    parser.add_argument(
        "--allow-non-loopback",
        action="store_true",
        help="accept a non-loopback Zenoh endpoint or viewer URL (several hosts)",
    )
    parser.add_argument("--save", metavar="FILE.rrd", help="write the recording to this file")
    parser.add_argument("--serve", action="store_true", help="serve the recording over gRPC on 127.0.0.1")
    parser.add_argument("--port", type=int, default=9876, help="port of --serve (default 9876)")
    parser.add_argument(
        "--connect", metavar="URL", help="stream to an open viewer, e.g. rerun+http://127.0.0.1:9876/proxy"
    )
    parser.add_argument("--replay", metavar="RUN.parquet", help="log a saved run instead of live telemetry")
    parser.add_argument(
        "--duration",
        metavar="S",
        type=float,
        help="stop after S seconds (live; with --serve, how long to keep serving)",
    )
    parser.add_argument(
        "--flush-ms", type=float, default=100.0, help="rows gathered per Rerun send (default 100 ms)"
    )
    parser.add_argument(
        "--pose-every", type=int, default=20, help="draw the robot every N cycles (default 20: 50 Hz)"
    )
    parser.add_argument(
        "--memory-limit",
        default="1GiB",
        metavar="SIZE",
        help="memory limit of the spawned viewer and of the --serve server: beyond it the oldest "
        "data is dropped (Rerun's own option; e.g. 512MiB, 25%%; default 1GiB)",
    )
    parser.add_argument(
        "--segment-rows",
        type=int,
        default=120_000,
        metavar="N",
        help="live --save: start a new file every N rows (FILE.rrd, FILE.001.rrd, ...; one recording "
        "for the viewer): the memory of a long recording stays bounded (default 120000: 2 min at "
        "1 kHz; 0: one file)",
    )
    parser.add_argument(
        "--silent-s",
        type=float,
        default=5.0,
        metavar="S",
        help="live: after S seconds with nothing from the rig, say which rigs publish (default 5)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress messages on stderr")


def _check_url(url: str, allow: bool) -> None:
    from hil.cli import CliError

    u = urlparse(url)
    if u.scheme not in ("rerun", "rerun+http", "rerun+https") or not u.hostname:
        raise CliError(f"--connect {url!r}: expected rerun+http://HOST:PORT/proxy")
    host = u.hostname
    try:
        loop = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loop = False
    if not loop and not allow:
        raise CliError(
            f"--connect {url!r}: {host} is not a loopback address; the recording would leave the "
            "host. Add --allow-non-loopback to do that on purpose"
        )


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError
    from hil.telemetry.zenoh_config import (
        ZenohConfigError,
        ZenohOptions,
        build_config_json5,
        validate_rig_name,
    )

    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration {args.duration}: give a positive number of seconds")
    if not 1 <= args.port <= 65535:
        raise CliError(f"--port {args.port}: outside 1..65535")
    if not 1.0 <= args.flush_ms <= 5000.0:
        raise CliError(f"--flush-ms {args.flush_ms}: give 1..5000 ms")
    if not 1 <= args.pose_every <= 100_000:
        raise CliError(f"--pose-every {args.pose_every}: give 1..100000 cycles")
    if args.connect:
        _check_url(args.connect, args.allow_non_loopback)
    if args.segment_rows < 0 or (0 < args.segment_rows < 1000):
        raise CliError(f"--segment-rows {args.segment_rows}: give 0 (one file) or at least 1000 rows")
    if not 0.5 <= args.silent_s <= 3600:
        raise CliError(f"--silent-s {args.silent_s}: give 0.5..3600 s")
    if not args.memory_limit.strip():
        raise CliError("--memory-limit: give a size such as 1GiB or 25%")
    try:
        validate_rig_name(args.rig)
    except ZenohConfigError as exc:
        raise CliError(str(exc)) from exc

    from dashboards.rerun_dashboard import (
        DashboardError,
        LiveOptions,
        RerunLogger,
        SinkOptions,
        close_recording,
        open_recording,
        run_live,
        wait_for_stop,
    )

    sinks = SinkOptions(
        save=args.save,
        serve=args.serve,
        port=args.port,
        connect_url=args.connect,
        serve_memory_limit=args.memory_limit,
        viewer_memory_limit=args.memory_limit,
        segment_rows=args.segment_rows or None,
    )
    if args.replay:
        from pathlib import Path

        from dashboards.replay import ReplayError, load_run, replay

        # The run is read before the recording opens: a file that is not a run leaves no
        # --save file behind (it used to leave a 105 kB one with only the static entities).
        try:
            loaded = load_run(args.replay)
        except ReplayError as exc:
            raise CliError(str(exc)) from exc
        try:
            rec = open_recording(sinks, f"replay of {args.replay}", diagnostics=loaded.diagnostics)
        except DashboardError as exc:
            raise CliError(str(exc)) from exc
        try:
            summary = replay(args.replay, RerunLogger(rec, pose_every=args.pose_every), loaded=loaded)
        except ReplayError as exc:
            close_recording(rec)
            if args.save:
                Path(args.save).unlink(missing_ok=True)  # a half-written recording misleads
            raise CliError(str(exc)) from exc
        if not args.quiet:
            print(f"hil dashboard: replayed {args.replay} to {', '.join(sinks.described)}", file=sys.stderr)
        if args.serve:
            if not args.quiet:
                print("hil dashboard: serving until Ctrl-C", file=sys.stderr, flush=True)
            wait_for_stop(args.duration)
        close_recording(rec)
        print(json.dumps(summary))
        return 0

    from hil.commands.router import check_endpoint_flags, without_shared_memory

    check_endpoint_flags("--connect-zenoh", [args.connect_zenoh], args.allow_non_loopback)
    try:
        if args.zenoh_mode == "client":
            zopts = ZenohOptions.client_of(
                args.connect_zenoh, rig=args.rig, allow_non_loopback=args.allow_non_loopback
            )
        else:
            zopts = ZenohOptions(
                mode="peer",
                listen=(),
                connect=(args.connect_zenoh,),
                rig=args.rig,
                allow_non_loopback=args.allow_non_loopback,
            )
    except ZenohConfigError as exc:
        raise CliError(f"--connect-zenoh: {exc}") from exc
    live = LiveOptions(
        rig=args.rig,
        zenoh_json5=without_shared_memory(build_config_json5(zopts)),
        endpoint_text=args.connect_zenoh,
        duration_s=args.duration,
        flush_s=args.flush_ms / 1000.0,
        pose_every=args.pose_every,
        quiet=args.quiet,
        silent_s=args.silent_s,
    )
    try:
        summary = run_live(live, sinks)
    except DashboardError as exc:
        raise CliError(str(exc)) from exc
    print(json.dumps(summary), flush=True)
    return 0 if summary.get("rows") else 1  # an empty recording is not a success
