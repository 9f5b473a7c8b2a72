"""The one-command demo: the virtual Delta robot as its own process on a loopback CAN bus
(udp_multicast, interface-local group), the realtime 1 kHz loop with TVF-RISE on the nominal
scenario of the paper, Zenoh telemetry, the Rerun dashboard recorded next to the run record.

Where udp_multicast cannot work (no IPv6 multicast on loopback), the emulator runs in this
process on a python-can virtual bus instead, and the demo says so.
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

SCENARIOS = {
    # name: (accel_g, payload_kg) -- section 5.5 and 5.6 of the paper
    "nominal": (2.5, 0.0),
    "payload": (7.5, 0.225),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", choices=("tvf_rise", "rise", "pd"), default="tvf_rise")
    p.add_argument("--scenario", choices=tuple(SCENARIOS), default="nominal")
    p.add_argument("--cycles", type=int, default=3, help="pick-and-place cycles (default 3)")
    p.add_argument("--out", default="out/demo", help="folder of the run record and recording")
    p.add_argument("--embedded", action="store_true", help="emulator in this process (virtual bus)")
    p.add_argument("--lockstep", action="store_true", help="lockstep instead of realtime")
    p.add_argument("--no-dashboard", action="store_true", help="no telemetry, no recording")
    p.add_argument("--zenoh-port", type=int, default=7448, help="loopback port of the telemetry peer")


def demo_table(args: argparse.Namespace, transport: str) -> dict:
    accel_g, payload = SCENARIOS[args.scenario]
    mode = "lockstep" if args.lockstep else "realtime"
    if transport == "udp_multicast":
        can = {"interface": "udp_multicast", "channel": ""}  # the interface-local ff11 group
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

        a = open_bus(BusConfig(interface="udp_multicast"))
        b = open_bus(BusConfig(interface="udp_multicast"))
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


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError
    from hil.commands.run import print_summary
    from hil.config import ConfigError
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    if not 1 <= args.cycles <= 1000:
        raise CliError(f"--cycles {args.cycles}: give 1..1000")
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
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_id = rig.default_run_id(cfg)
    rrd = out / f"{run_id}.rrd"
    dash = None
    if not args.no_dashboard:
        cmd = [
            sys.executable, "-m", "hil", "dashboard", "--rig", cfg.rig.name,
            "--connect-zenoh", f"tcp/127.0.0.1:{args.zenoh_port}", "--save", str(rrd), "--quiet",
        ]  # fmt: skip
        dash = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        print(f"dashboard: recording to {rrd} (pid {dash.pid})")
    print(
        f"demo: {args.controller} on the {args.scenario} scenario, {cfg.loop.mode} 1 kHz, "
        f"emulator {'as its own process on udp_multicast' if transport == 'udp_multicast' else 'in-process'}"
    )
    try:
        outcome = rig.run_rig(cfg, run_id=run_id, wait_for_subscriber_s=0.0 if dash is None else 15.0)
    except rig.RigError as exc:
        print(f"hil demo: {exc}", file=sys.stderr)
        return exc.exit_code
    finally:
        if dash is not None:
            time.sleep(0.5)  # the last batches reach the dashboard
            dash.send_signal(signal.SIGINT)
            try:
                dash.wait(timeout=20)
            except subprocess.TimeoutExpired:
                dash.kill()
                dash.wait()
    print_summary(outcome)
    if dash is not None:
        if rrd.exists():
            print(f"dashboard recording: {rrd}  (view: rerun {rrd})")
        else:
            print(f"dashboard recording missing: the dashboard exited with code {dash.returncode}")
        if has_display() and shutil.which("rerun") and rrd.exists():
            subprocess.Popen(["rerun", str(rrd)], stdin=subprocess.DEVNULL, start_new_session=True)
    print(f"report: hil report {outcome.record_path}")
    return outcome.result.exit_code
