"""Validate a rig config without moving anything (no bus opened, no process started) and print
the resolved config: every section with every key, the defaults filled in and the values
derived at load time (e.g. the udp_multicast port of the rig), as TOML that `hil run --config`
reads back to the same config. Keys that are not set (no value, the option's "none") are
printed as comments. Exit code 0 for a valid config, 2 with the config error otherwise."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

NAME = "check"
HELP = "validate a rig config and print the resolved one (TOML), moving nothing"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="rig config (TOML), e.g. configs/demo.toml")
    parser.add_argument("--json", action="store_true", help="print the resolved config as JSON instead")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def _value(v: Any) -> str:
    """One TOML value (inline): strings, numbers, booleans, arrays, inline tables."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def to_toml(doc: dict[str, dict[str, Any]]) -> str:
    """TOML text of {section: {key: value}}; a dict value that is itself a table of options
    (e.g. controller.rise) becomes the sub-table [section.key]. None is written as a comment."""
    out: list[str] = []

    def table(path: str, tab: dict[str, Any]) -> None:
        out.append(f"[{path}]")
        subs = []
        for k, v in tab.items():
            if v is None:
                out.append(f"# {_key(k)}: not set")
            elif isinstance(v, dict) and v:
                subs.append((k, v))
            else:
                out.append(f"{_key(k)} = {_value(v)}")
        out.append("")
        for k, v in subs:
            table(f"{path}.{_key(k)}", v)

    for name, tab in doc.items():
        table(_key(name), tab)
    return "\n".join(out)


def resolved(cfg: Any) -> dict[str, dict[str, Any]]:
    """The RigConfig as {section: {key: value}} of plain JSON types."""
    import dataclasses

    from hil.config import as_jsonable

    return {
        f.name: as_jsonable(getattr(cfg, f.name))
        for f in dataclasses.fields(cfg)
        if f.name not in ("source", "text", "schedule")
    }


def schedule_toml(cfg: Any) -> str:
    """The [[schedule]] entries as TOML (each command at its cycle or time)."""
    out = []
    for e in cfg.schedule:
        out.append("[[schedule]]")
        out.append(f"at_cycle = {e.at_cycle}" if e.at_cycle is not None else f"at_s = {_value(e.at_s)}")
        out += [f"{_key(k)} = {_value(v)}" for k, v in e.command.items()]
        out.append("")
    return "\n".join(out)


def check_schedule(cfg: Any) -> list[str]:
    """Each scheduled job (run) resolved as the service will: its law found, its gains and
    trajectory checked (CliError naming the entry otherwise); one line per entry."""
    from hil.cli import CliError
    from hil.config import ConfigError
    from hil.control.laws import find_law
    from hil.rig import runner

    lines = []
    for i, e in enumerate(cfg.schedule):
        at = f"cycle {e.at_cycle}" if e.at_cycle is not None else f"{e.at_s} s"
        cmd = e.command
        if cmd["op"] == "run":
            spec = {k: v for k, v in cmd.items() if k not in ("op", "id")}
            try:
                jcfg = runner.job_config(cfg, spec)
                runner.reference_for(jcfg)
                cls, _ = find_law(jcfg.controller.kind)
            except (ConfigError, runner.RigError, LookupError) as exc:
                raise CliError(f"schedule[{i}] (run at {at}): {exc}") from None
            lines.append(
                f"schedule[{i}]: at {at}: run {cls.name}, trajectory {jcfg.trajectory.kind}: checked"
            )
        else:
            args = {k: v for k, v in cmd.items() if k != "op"}
            lines.append(f"schedule[{i}]: at {at}: {cmd['op']} {json.dumps(args) if args else ''}".rstrip())
    return lines


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError
    from hil.config import ConfigError
    from hil.rig import rigconfig

    try:
        cfg = rigconfig.load(args.config)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    doc = resolved(cfg)
    doc["trajectory"], traj_note = _trajectory(cfg)
    sched_lines = check_schedule(cfg)
    if args.json:
        doc["schedule"] = [{"at_cycle": e.at_cycle, "at_s": e.at_s, **e.command} for e in cfg.schedule]
        print(json.dumps(doc, indent=2, allow_nan=True))
    else:
        print(f"# {args.config}: valid. The resolved config (defaults filled in), as `hil run` uses it:")
        for line in law_lines(cfg):
            print(f"# {line}")
        print(f"# {traj_note}")
        for line in sched_lines:
            print(f"# {line}")
        print(to_toml(doc))
        if cfg.schedule:
            print(schedule_toml(cfg))
    return 0


def law_lines(cfg: Any) -> list[str]:
    """The resolved law: where it was found, its gains in force, its diagnostics."""
    import dataclasses

    from hil.control.laws import find_law
    from hil.plugins import source_location

    c = cfg.controller
    cls, info = find_law(c.kind)
    gains = ", ".join(f"{k} = {v!r}" for k, v in dataclasses.asdict(c.gains).items())
    ff = f", plus the model feedforward ({c.feedforward})" if c.feedforward != "none" else ""
    diag = ", ".join(f"{s.name} [{s.unit}]" for s in cls.diagnostics) or "none"
    return [
        f"law: {cls.name}{ff}: {info.target} ({info.origin}, {source_location(cls)})",
        f"gains: {gains}",
        f"diagnostics: {diag}",
    ]


def _trajectory(cfg: Any) -> tuple[dict[str, Any], str]:
    """[trajectory] as it is written: the kind, then the pick-and-place's keys or the kind's
    own sub-table; and a line on the kind resolved and its reference checked (CliError, exit 2,
    if it is refused: `hil run` would refuse it before anything moves)."""
    from hil.cli import CliError
    from hil.config import as_jsonable
    from hil.rig import runner
    from hil.robot import paths

    t = cfg.trajectory
    cls, info = paths.resolve(t.kind)
    opts = t.kind_options()
    if t.options is None and opts is not None:  # the pick-and-place: its keys in [trajectory]
        table = {"kind": t.kind, **as_jsonable(opts)}
    else:
        table = {"kind": t.kind, cls.name: as_jsonable(opts) if opts is not None else {}}
    try:
        ref = runner.reference_for(cfg)
    except runner.RigError as exc:
        raise CliError(str(exc)) from None
    note = (
        f"trajectory: kind {info.name!r} ({info.origin}, {info.target}), {ref.duration_s:.3f} s, "
        f"{len(ref)} samples at {ref.dt_s} s: within the workspace, joint range, speed and torque limits"
    )
    return table, note
