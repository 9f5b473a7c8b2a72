"""List every control law found: the built-ins and the plugins of every installed
distribution (entry points of the group hil.controllers), with where each came from, its
gains (range, scale, default) and its diagnostics; or one law in detail."""

from __future__ import annotations

import argparse

NAME = "controllers"
HELP = "list the control laws found (built-ins, entry points), their gains and diagnostics"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("law", nargs="?", help="one law in detail: a name or package.module:Class")
    parser.add_argument("--json", action="store_true", help="print as JSON")


def _gain_line(g: dict) -> str:
    rng = f"[{g.get('lo')}, {g.get('hi')}]" if g.get("lo") is not None else ""
    unit = f" {g['unit']}" if g.get("unit") else ""
    scale = f", {g['scale']}" if g.get("scale", "linear") != "linear" else ""
    search = f", searched in {g['search']}" if g.get("search") else ""
    return f"    {g['name']} = {g.get('default')!r}{unit}  {rng}{scale}{search}  {g.get('help', '')}"


def describe_law(cls) -> list[str]:
    doc = cls.describe()
    lines = [f"  gains ({cls.Gains.__name__}):"]
    lines += [_gain_line(g) for g in doc["gains"]] or ["    (none)"]
    lines.append("  diagnostics (per joint):")
    for d in doc["diagnostics"]:
        against = f", against {d['against']}" if d.get("against") else ""
        lines.append(f"    {d['name']} [{d['unit']}] ({d['role']}{against})  {d['help']}")
    if not doc["diagnostics"]:
        lines.append("    (none)")
    lines.append(f"  compiled form: {'yes (numba)' if doc['compiled'] else 'no (runs in Python)'}")
    return lines


def run(args: argparse.Namespace) -> int:
    import json

    from hil.cli import CliError
    from hil.control.laws import LawError, find_law, list_laws
    from hil.plugins import PluginError, source_location

    if args.law:
        try:
            cls, info = find_law(args.law)
        except (PluginError, LawError) as exc:
            raise CliError(str(exc)) from None
        if args.json:
            print(json.dumps({"name": info.name, "target": info.target, "origin": info.origin,
                              **cls.describe()}, indent=2, default=str))  # fmt: skip
            return 0
        print(f"{cls.name}: {info.target} ({info.origin}, {source_location(cls)})")
        print("\n".join(describe_law(cls)))
        return 0
    found = list_laws()
    if args.json:
        rows = [
            {"name": i.name, "target": i.target, "origin": i.origin, "error": err or None,
             **(cls.describe() if cls is not None else {})}
            for i, cls, err in found
        ]  # fmt: skip
        print(json.dumps(rows, indent=2, default=str))
        return 0
    width = max(len(i.name) for i, _, _ in found)
    for info, cls, err in found:
        if cls is None:
            print(f"{info.name:<{width}}  {info.target}  ({info.origin})  NOT LOADABLE: {err}")
            continue
        kind = "wrapper" if cls.wraps else ", ".join(cls.describe()["diagnostics"][i]["name"]
                                                     for i in range(len(cls.diagnostics))) or "-"  # fmt: skip
        print(f"{info.name:<{width}}  {info.target}  ({info.origin})  diagnostics: {kind}")
    print("\n`hil controllers NAME` shows a law's gains and diagnostics; [controller] kind = NAME uses it.")
    return 0
