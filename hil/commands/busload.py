"""Bus load of the configured PDO layout: bits per cycle in the worst case of bit stuffing and
without stuffing, the load at the configured bit rate and period, what the other layouts
(`drivers.layouts.LAYOUTS`: one RPDO per drive, the shared torque RPDO) would take, and the
background traffic of the event timers, refreshes and heartbeats. Reads the [can] and
[drives] tables of a rig config file.

Exit status 2 (with the reason) if the layout cannot fit the cycle, as bring-up would refuse
it; a warning above 80 %.
"""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "busload"
HELP = "bits per cycle and bus load of the configured CANopen PDO layout"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=Path, help="rig config (TOML with [can], [drives])")


def _background_bits_per_s(drives, layout) -> tuple[float, list[str]]:
    """Worst-case bits per second of what is not sent every cycle: the event-driven PDOs
    repeated by their event timer or the master's refresh, the heartbeats."""
    from drivers.busload import frame_bits
    from drivers.layouts import EVENT_TIMER, REFRESH

    groups: dict[tuple[str, str], list[int]] = {}  # (repeat, group) -> dlc of each frame
    for f in layout.frames():
        if f.repeat is not None:
            groups.setdefault((f.repeat, f.group), []).append(f.dlc)
    n = len(layout.node_ids)
    parts = []
    total = 0.0
    if drives.tpdo2_event_timer_ms:
        for (repeat, group), dlcs in groups.items():
            if repeat == EVENT_TIMER:
                total += sum(frame_bits(d) for d in dlcs) * 1000.0 / drives.tpdo2_event_timer_ms
                parts.append(f"{group} every {drives.tpdo2_event_timer_ms} ms x{len(dlcs)}")
    if drives.heartbeat_ms:
        total += n * frame_bits(1) * 1000.0 / drives.heartbeat_ms
        parts.append(f"drive heartbeats every {drives.heartbeat_ms} ms x{n}")
    if drives.master_node_id is not None:
        total += frame_bits(1) * 1000.0 / drives.master_heartbeat_ms
        parts.append(f"master heartbeat every {drives.master_heartbeat_ms} ms")
    if drives.controlword_refresh_cycles:
        for (repeat, group), dlcs in groups.items():
            if repeat == REFRESH:
                total += sum(frame_bits(d) for d in dlcs) / (
                    drives.controlword_refresh_cycles * drives.period_s
                )
                parts.append(f"{group} refresh every {drives.controlword_refresh_cycles} cycles x{len(dlcs)}")
    return total, parts


def _compare_layouts(layout, can_cfg, drives, load) -> None:
    """The same drives in every other registered layout: what each takes, what it saves."""
    from drivers import busload
    from drivers.layouts import LAYOUTS

    for name, cls in LAYOUTS.items():
        if cls is type(layout):
            continue
        try:
            other = busload.cycle_load(drives.to_layout(name), can_cfg.bitrate, drives.period_s)
        except ValueError as exc:
            print(f"{name}: not possible for this layout ({exc})")
            continue
        (cheap, cheap_load), (dear, dear_load) = sorted(
            ((cls, other), (type(layout), load)), key=lambda pair: pair[1].bits_worst
        )
        saved = dear_load.bits_worst - cheap_load.bits_worst
        print(
            f"{cheap.name}: {cheap_load.bits_worst} bits ({cheap_load.load_worst:.1%}) vs {dear.name} "
            f"{dear_load.bits_worst} bits ({dear_load.load_worst:.1%}) worst case: {cheap.title} "
            f"saves {saved} bits per cycle ({dear_load.load_worst - cheap_load.load_worst:.1%} of the bus)"
        )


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
        f"layout {layout.name}, drives {nodes}, SYNC {'with' if layout.sync_counter else 'without'} "
        f"counter, period {drives.period_s * 1e3:g} ms, {can_cfg.bitrate / 1e6:g} Mbit/s "
        f"({can_cfg.interface}{' ' + str(can_cfg.channel) if can_cfg.channel != '' else ''})"
    )
    print(load.summary())

    _compare_layouts(layout, can_cfg, drives, load)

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
