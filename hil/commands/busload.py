"""Bus load of the configured PDO layout: bits per cycle in the worst case of bit stuffing and
without stuffing, the load at the configured bit rate and period, what the other layout
(shared torque RPDO or one RPDO per drive) would take, and the background traffic of the
event timers and heartbeats. Reads the [can] and [drives] tables of a rig config file.

Exit status 2 (with the reason) if the layout cannot fit the cycle, as bring-up would refuse
it; a warning above 80 %.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

NAME = "busload"
HELP = "bits per cycle and bus load of the configured CANopen PDO layout"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=Path, help="rig config (TOML with [can], [drives])")


def _background_bits_per_s(drives, layout) -> tuple[float, list[str]]:
    from drivers.busload import frame_bits

    n = len(layout.node_ids)
    parts = []
    total = 0.0
    if drives.tpdo2_event_timer_ms:
        b = n * frame_bits(2) * 1000.0 / drives.tpdo2_event_timer_ms
        parts.append(f"statusword TPDO2 every {drives.tpdo2_event_timer_ms} ms x{n}")
        total += b
    if drives.heartbeat_ms:
        b = n * frame_bits(1) * 1000.0 / drives.heartbeat_ms
        parts.append(f"drive heartbeats every {drives.heartbeat_ms} ms x{n}")
        total += b
    if drives.master_node_id is not None:
        total += frame_bits(1) * 1000.0 / drives.master_heartbeat_ms
        parts.append(f"master heartbeat every {drives.master_heartbeat_ms} ms")
    if layout.kind == "shared_torque" and drives.controlword_refresh_cycles:
        total += n * frame_bits(2) / (drives.controlword_refresh_cycles * drives.period_s)
        parts.append(f"controlword RPDO2 refresh every {drives.controlword_refresh_cycles} cycles x{n}")
    return total, parts


def run(args: argparse.Namespace) -> int:
    from drivers import busload
    from drivers.bringup import DrivesConfig
    from drivers.bus import BusConfig
    from hil import config as cfgmod
    from hil.cli import CliError

    try:
        table = cfgmod.load_toml(args.config)
        can_cfg = cfgmod.load_section(BusConfig, table.get("can", {}), "can", str(args.config))
        drives = cfgmod.load_section(DrivesConfig, table.get("drives", {}), "drives", str(args.config))
        layout = drives.to_layout()
    except (cfgmod.ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from exc

    load = busload.cycle_load(layout, can_cfg.bitrate, drives.period_s)
    nodes = ", ".join(str(n) for n in layout.node_ids)
    print(
        f"layout {layout.kind}, drives {nodes}, SYNC {'with' if layout.sync_counter else 'without'} "
        f"counter, period {drives.period_s * 1e3:g} ms, {can_cfg.bitrate / 1e6:g} Mbit/s "
        f"({can_cfg.interface}{' ' + str(can_cfg.channel) if can_cfg.channel != '' else ''})"
    )
    print(load.summary())

    other_kind = "per_drive" if layout.kind == "shared_torque" else "shared_torque"
    try:
        other = busload.cycle_load(
            dataclasses.replace(layout, kind=other_kind), can_cfg.bitrate, drives.period_s
        )
    except ValueError as exc:
        print(f"{other_kind}: not possible for this layout ({exc})")
    else:
        shared, per_drive = (other, load) if other_kind == "shared_torque" else (load, other)
        saved = per_drive.bits_worst - shared.bits_worst
        print(
            f"shared_torque: {shared.bits_worst} bits ({shared.load_worst:.1%}) vs per_drive "
            f"{per_drive.bits_worst} bits ({per_drive.load_worst:.1%}) worst case: the shared torque "
            f"RPDO saves {saved} bits per cycle ({per_drive.load_worst - shared.load_worst:.1%} of the bus)"
        )

    bg, parts = _background_bits_per_s(drives, layout)
    if parts:
        print(
            f"background, worst case: {bg / 1000:.1f} kbit/s ({bg / can_cfg.bitrate:.1%}): "
            + "; ".join(parts)
        )
    if can_cfg.fd:
        print("note: CAN FD is configured; these figures are for classic frames, which the drives use")

    try:
        warning = busload.check_fits(load)
    except busload.BusLoadError as exc:
        raise CliError(f"the layout does not fit: {exc}") from exc
    if warning:
        print(f"warning: {warning}")
    return 0
