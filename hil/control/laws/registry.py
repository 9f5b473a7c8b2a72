"""Where laws are found: the built-ins by name, a user's by import path or entry point.

The paper's laws are entries of the same table a user's plugin is looked up in
(`hil.plugins`): nothing outside their own modules knows their names.
"""

from __future__ import annotations

from typing import Any

from hil.control.laws.api import GainError, Law, LawError, check_law_class
from hil.plugins import PluginError, PluginInfo, available, resolve

__all__ = ["BUILTIN_LAWS", "ENTRY_POINT_GROUP", "find_law", "list_laws", "make_law"]

ENTRY_POINT_GROUP = "hil.controllers"
BUILTIN_LAWS: dict[str, str] = {
    "rise": "hil.control.laws.rise:RISE",
    "tvf_rise": "hil.control.laws.tvf_rise:TVFRISE",
    "pd": "hil.control.laws.pd:PD",
    "feedforward": "hil.control.laws.feedforward:ModelFeedforward",
}
_ALIASES = {"tvfrise": "tvf_rise"}


def find_law(spec: str, base_dir: Any = None) -> tuple[type[Law], PluginInfo]:
    """The law class named by `spec` (built-in name, 'package.module:Class', 'file.py:Class'
    relative to `base_dir`, entry point) and where it came from; PluginError (a LookupError)
    or LawError with a message naming it."""
    key = spec.strip().lower().replace("-", "_") if isinstance(spec, str) else spec
    spec = _ALIASES.get(key, spec) if isinstance(key, str) else spec
    try:
        obj, info = resolve(spec, ENTRY_POINT_GROUP, BUILTIN_LAWS, "controller", base_dir)
    except PluginError as exc:
        raise PluginError(f"{exc} (`hil controllers` lists every law found)") from exc.__cause__
    if not (isinstance(obj, type) and issubclass(obj, Law)):
        raise LawError(
            f"controller {spec!r} ({info.target}, {info.origin}) is a {type(obj).__name__}, not a "
            "subclass of hil.control.laws.Law"
        )
    check_law_class(obj)
    return obj, info


def make_law(spec: str | type[Law], gains: Any = None, *, params: Any = None, **overrides: Any) -> Law:
    """A law object: `gains` a Gains instance, a dict, or None (the defaults), and any gain
    overridden by keyword (make_law('rise', beta=0))."""
    import dataclasses

    cls = find_law(spec)[0] if isinstance(spec, str) else spec
    if cls.wraps:
        raise LawError(f"{cls.name} wraps another law: build it with its inner law")
    if gains is None:
        gains = {}
    if isinstance(gains, dict):
        names = {f.name for f in dataclasses.fields(cls.Gains)}
        merged = {**gains, **overrides}
        unknown = sorted(set(merged) - names)
        if unknown:
            raise GainError(f"{cls.name}: unknown gain(s) {unknown}; valid: {sorted(names)}")
        gains = cls.Gains(**merged)
    elif overrides:
        gains = dataclasses.replace(gains, **overrides)
    return cls(gains, params=params)


def list_laws() -> list[tuple[PluginInfo, type[Law] | None, str]]:
    """Every law found: (where, the class or None, '' or why it failed to load)."""
    out: list[tuple[PluginInfo, type[Law] | None, str]] = []
    for info in available(ENTRY_POINT_GROUP, BUILTIN_LAWS):
        try:
            cls, _ = find_law(info.target)
        except (PluginError, LawError) as exc:
            out.append((info, None, str(exc)))
        else:
            out.append((info, cls, ""))
    return out
