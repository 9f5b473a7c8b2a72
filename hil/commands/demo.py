"""The one-command demo: the virtual Delta robot as its own process on a loopback CAN bus
(udp_multicast, interface-local group), the realtime 1 kHz loop with TVF-RISE on the nominal
scenario of the paper, Zenoh telemetry, the Rerun dashboard recorded next to the run record.

Where udp_multicast cannot work (no IPv6 multicast on loopback), the emulator runs in this
process on a python-can virtual bus instead, and the demo says so.

Each demo has a bus of its own (a free udp_multicast port handed to its sim-target) and its
telemetry port (7448, or a free one when that is taken, e.g. by another demo), so demos of
several users, or two of one user, run side by side on one host. Its children (sim-target,
the telemetry relay, the dashboard) die with it, even after a kill -9 (hil.procs).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

NAME = "demo"
HELP = "run the demo: emulator + realtime loop + telemetry + dashboard recording"

DEFAULT_ZENOH_PORT = 7448  # configs/demo.toml's telemetry.listen

SCENARIOS = {
    # name: (accel_g, payload_kg) -- section 5.5 and 5.6 of the paper
    "nominal": (2.5, 0.0),
    "payload": (7.5, 0.225),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller", metavar="SPEC", default="tvf_rise", help="the law (`hil controllers` lists them)"
    )
    p.add_argument("--scenario", choices=tuple(SCENARIOS), default="nominal")
    p.add_argument("--cycles", type=int, default=3, help="pick-and-place cycles (default 3)")
    p.add_argument("--out", default="out/demo", help="folder of the run record and recording")
    p.add_argument("--embedded", action="store_true", help="emulator in this process (virtual bus)")
    p.add_argument("--lockstep", action="store_true", help="lockstep instead of realtime")
    p.add_argument("--no-dashboard", action="store_true", help="no telemetry, no recording")
    p.add_argument(
        "--zenoh-port",
        type=int,
        default=DEFAULT_ZENOH_PORT,
        help=f"loopback port of the telemetry peer (default {DEFAULT_ZENOH_PORT}, or a free one if "
        "that is taken, e.g. by another demo; 0: a free one)",
    )


def demo_table(args: argparse.Namespace, transport: str) -> dict:
    accel_g, payload = SCENARIOS[args.scenario]
    mode = "lockstep" if args.lockstep else "realtime"
    if transport == "udp_multicast":
        # The interface-local ff11 group, on a free port picked at start and handed to the
        # sim-target this demo starts: a bus of its own (issue 12: one bus per rig).
        can = {"interface": "udp_multicast", "channel": "", "port": 0}
        target = "sim-target"
    else:
        can = {"interface": "virtual", "channel": f"delta-hil-demo-{os.getpid()}"}
        target = "embedded"
    return {
        "rig": {"name": "demo", "target": target},
        "loop": {"mode": mode},
        "can": can,
        # One torque frame for the three drives: 58 % instead of 75 % of each 1 ms at 1 Mbit/s,
        # and over udp_multicast two datagrams fewer per cycle on each side.
        "drives": {"layout": "shared_torque"},
        "controller": {"kind": args.controller},
        "trajectory": {"accel_g": accel_g, "cycles": args.cycles},
        # The drives' SYNC watchdog at 50 periods: shared VMs stall a process for up to ~12 ms
        # now and then (measured here, cyclictest sees the same), which 10 periods would
        # turn into a drive fault. Real drives: keep the watchdog tight in your config.
        "emulator": {"payload_kg": payload, "drive": {"sync_timeout_cycles": 50}},
        # For the same reason the virtual robot itself (a Python process on a shared vCPU)
        # sometimes answers a SYNC 4-9 ms late (measured: docs/performance.md); the demo holds
        # the last sample for up to 10 cycles before it stops. Real drives answer within the
        # cycle: keep the default of 3 in a rig config.
        "safety": {"feedback_loss_cycles": 10},
        "telemetry": {
            "enabled": not args.no_dashboard,
            "listen": [f"tcp/127.0.0.1:{args.zenoh_port}"],
        },
        "record": {"out_dir": args.out},
    }


def udp_multicast_works() -> str | None:
    """None if two udp_multicast buses on the interface-local group see each other's frames."""
    try:
        import can

        from drivers.bus import BusConfig, open_bus
        from hil.ports import free_udp_port

        port = free_udp_port()  # not python-can's shared 43113: nobody else's bus hears the probe
        a = open_bus(BusConfig(interface="udp_multicast", port=port))
        b = open_bus(BusConfig(interface="udp_multicast", port=port))
        try:
            a.send(can.Message(arbitration_id=0x7E5, data=b"demo", is_extended_id=False))
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                m = b.recv(0.1)
                if m is not None and m.arbitration_id == 0x7E5:
                    return None
            return "no frame came through on the interface-local multicast group"
        finally:
            a.shutdown()
            b.shutdown()
    except Exception as exc:  # any reason at all: fall back, and say why
        return f"{type(exc).__name__}: {exc}"


def _f(v: float | None, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def print_demo_summary(outcome, stream=None) -> None:
    """The run's outcome for someone who has just met the project: each count says what it
    counts and out of how many."""
    stream = stream or sys.stdout
    s, r, c = outcome.summary, outcome.result, outcome.result.counters
    t = s.get("timing", {})
    n = r.cycles
    drives = len(c.get("missing", [])) or 3

    def pct(x: int, of: int) -> str:
        return f"{100.0 * x / of:.2f} %" if of else "n/a"

    print(f"end: {r.end_reason} (exit code {r.exit_code})", file=stream)
    print(
        f"tracking ({s.get('metrics_cycles')} cycles): RMSE_x {_f(s.get('rmse_x_mm'), '.4f')} mm, "
        f"RMSE_J {_f(s.get('rmse_j_deg'), '.4f')} deg, E_Gamma {_f(s.get('e_gamma_nm'), '.5g')} N m",
        file=stream,
    )
    for name, what in (
        ("period_s", "time between cycle starts"),
        ("lateness_s", "wake-up after the cycle's deadline"),
        ("compute_s", "control law + safety"),
    ):
        d = t.get(name) or {}
        print(
            f"  {name[:-2]:9s} median {_f(d.get('median_us'), '.1f')} us, "
            f"p99 {_f(d.get('p99_us'), '.1f')} us, max {_f(d.get('max_us'), '.1f')} us ({what})",
            file=stream,
        )
    missed = int(t.get("missed", c.get("overruns", 0)) or 0)
    print(
        f"  missed deadlines: {missed} of {n} cycles ({pct(missed, n)}): cycles that began after "
        "their 1 ms slot had already passed (the loop then moves on to the next slot; it never "
        "bursts to catch up)",
        file=stream,
    )
    missing = int(sum(c.get("missing", [0])))
    late = int(sum(c.get("late", [0])))
    m = int(c.get("cycles", n))  # the master's SYNC cycles (one more than the loop's, the last)
    print(
        f"  missing TPDOs: {missing} of {drives * m} expected samples ({drives} drives x {m} cycles, "
        f"{pct(missing, drives * m)}): a drive's position/velocity frame had not arrived when the "
        f"cycle's read window closed, so the loop used that drive's previous sample ({late} arrived "
        "in the next cycle)",
        file=stream,
    )
    print(f"  saturated cycles: {c.get('saturated_cycles')} (torque clipped to the limit)", file=stream)
    tel = outcome.telemetry
    if tel:
        print(
            f"  telemetry: {'on' if tel.get('enabled') else 'off'}, batches {tel.get('batches_sent')}, "
            f"failed puts {tel.get('failed_puts')}",
            file=stream,
        )
    print(f"run record: {outcome.record_path}", file=stream)


def tcp_port_free(port: int) -> bool:
    """Whether 127.0.0.1:`port` can be listened on now (no other demo's telemetry on it)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError, check_out_dir

    if not 1 <= args.cycles <= 1000:
        raise CliError(f"--cycles {args.cycles}: give 1..1000")
    if not 0 <= args.zenoh_port <= 65535:
        raise CliError(f"--zenoh-port {args.zenoh_port}: give 0 (a free port) or 1..65535")
    if args.zenoh_port == 0 or (args.zenoh_port == DEFAULT_ZENOH_PORT and not tcp_port_free(args.zenoh_port)):
        from hil.ports import free_tcp_port

        taken = args.zenoh_port
        args.zenoh_port = free_tcp_port()
        if taken:
            print(f"demo: telemetry port {taken} is taken (another demo or router?): using {args.zenoh_port}")
    out = check_out_dir(args.out)  # before the bus probe, the dashboard, the drives
    seat = None
    if not args.embedded and not args.lockstep:
        from hil.rig import spin_seats

        # Kept through the run (run_rig takes the same one): no other demo of this host may
        # take it in between.
        seat = spin_seats.take_seat()
        if seat is None:
            print(
                "hil demo: another realtime rig runs on this host with its emulator as its own "
                f"process (one such rig per two CPUs: {spin_seats.seat_count()} here): the emulator "
                "runs in this process, stepped by the loop (as with --embedded), so that both rigs "
                "keep their cycles"
            )
            args.embedded = True
            if args.zenoh_port == DEFAULT_ZENOH_PORT:
                # the other demo, started at the same moment, may have found 7448 free too
                from hil.ports import free_tcp_port

                args.zenoh_port = free_tcp_port()
    try:
        return _run(args, out)
    finally:
        if seat is not None:
            seat.release()


def _run(args: argparse.Namespace, out: Path) -> int:
    from hil.cli import CliError
    from hil.config import ConfigError
    from hil.procs import child_popen_kwargs, stop_child
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    transport = "virtual"
    if not args.embedded:
        why = udp_multicast_works()
        if why is None:
            transport = "udp_multicast"
        else:
            print(f"hil demo: udp_multicast unavailable ({why}); emulator in-process on a virtual bus")
    try:
        cfg = rigconfig.build(demo_table(args, transport), source="hil demo")
    except ConfigError as exc:
        raise CliError(str(exc)) from exc
    run_id = rig.default_run_id(cfg)
    rrd = out / f"{run_id}.rrd"
    dash = None
    if not args.no_dashboard:
        cmd = [
            sys.executable, "-m", "hil", "dashboard", "--rig", cfg.rig.name,
            "--connect-zenoh", f"tcp/127.0.0.1:{args.zenoh_port}", "--save", str(rrd), "--quiet",
        ]  # fmt: skip
        # It dies with this process (hil.procs), closing its recording on the way. Its own
        # session: a Ctrl-C of the demo stops the run in a controlled way first, and the
        # demo then stops the dashboard itself, with the run's last rows recorded.
        dash = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            start_new_session=True,
            **child_popen_kwargs(),
        )
        print(f"dashboard: recording to {rrd} (pid {dash.pid})")
    print(
        f"demo: {args.controller} on the {args.scenario} scenario, {cfg.loop.mode} 1 kHz, "
        f"emulator {'as its own process on udp_multicast' if transport == 'udp_multicast' else 'in-process'}"
        + (f", telemetry on tcp/127.0.0.1:{args.zenoh_port}" if not args.no_dashboard else "")
    )
    try:
        outcome = rig.run_rig(cfg, run_id=run_id, wait_for_subscriber_s=0.0 if dash is None else 15.0)
    except rig.RigError as exc:
        print(f"hil demo: {exc}", file=sys.stderr)
        return exc.exit_code
    finally:
        if dash is not None:
            time.sleep(0.5)  # the last batches reach the dashboard
            stop_child(dash, signal.SIGINT, timeout_s=20)
    print_demo_summary(outcome)
    if dash is not None:
        if rrd.exists():
            print(f"dashboard recording: {rrd}  (view: rerun {rrd})")
        else:
            print(f"dashboard recording missing: the dashboard exited with code {dash.returncode}")
        if has_display() and shutil.which("rerun") and rrd.exists():
            subprocess.Popen(["rerun", str(rrd)], stdin=subprocess.DEVNULL, start_new_session=True)
    print(f"report: hil report {outcome.record_path}")
    return outcome.result.exit_code
