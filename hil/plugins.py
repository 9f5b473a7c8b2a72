"""Plugins found by name: a built-in name, an import path `package.module:Attr`, a file
`path/to/file.py:Attr` (relative to a base folder, e.g. the config's), or an entry
point of an installed distribution (`[project.entry-points."hil.controllers"] name =
"pkg.mod:Class"`). One resolver for every extension seam (control laws, trajectories), so that
the built-ins are found exactly as a user's plugin is: python-can's interface registry and
ros2_control's pluginlib do the same.

Nothing here imports a plugin until it is asked for by name (or listed), and every failure is
a `PluginError` that says what was looked for, where, and what exists.
"""

from __future__ import annotations

import difflib
import hashlib
import importlib
import importlib.metadata
import importlib.util
import inspect
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["PluginError", "PluginInfo", "available", "resolve", "source_location"]

_IMPORT_PATH = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")
_FILE_PATH = re.compile(r"^(?P<file>.+\.py):(?P<attr>[A-Za-z_][\w.]*)$")


class PluginError(LookupError):
    """A plugin that cannot be found or loaded (the message names it and what exists)."""


@dataclass(frozen=True)
class PluginInfo:
    name: str  # the name it is found by
    target: str  # "package.module:Attr"
    origin: str  # "built-in", "entry point of <dist> <version>", "import path"


def _entry_points(group: str) -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=group)}


def _ep_origin(ep: importlib.metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "entry point"
    return f"entry point of {dist.metadata['Name']} {dist.version}"


def available(group: str, builtins: Mapping[str, str]) -> list[PluginInfo]:
    """Every plugin of `group`: the built-ins first, then the entry points of every installed
    distribution (an entry point with a built-in's name is listed, but the built-in wins)."""
    out = [PluginInfo(name, target, "built-in") for name, target in builtins.items()]
    for name, ep in sorted(_entry_points(group).items()):
        origin = _ep_origin(ep)
        if name in builtins:
            origin += " (shadowed by the built-in)"
        out.append(PluginInfo(name, ep.value, origin))
    return out


def _load_target(target: str, what: str) -> Any:
    module_name, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise PluginError(f"{what} {target!r}: cannot import module {module_name!r}: {exc}") from exc
    except Exception as exc:  # a plugin module that fails while it is imported
        raise PluginError(
            f"{what} {target!r}: importing {module_name!r} raised {type(exc).__name__}: {exc}"
        ) from exc
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(f"{what} {target!r}: {module_name!r} has no attribute {attr!r}") from None
    return obj


def file_module_name(path: Path) -> str:
    """The name a plugin file is imported under: stable for one file (a compiled loop of the
    law it holds is cached under it), distinct for two files of the same name."""
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:12]
    stem = re.sub(r"\W", "_", path.stem)
    return f"hil_user_{stem}_{digest}"


def _load_file(spec: str, base_dir: Path | None, what: str) -> tuple[Any, PluginInfo]:
    m = _FILE_PATH.match(spec)
    assert m is not None
    path = Path(m["file"]).expanduser()
    if not path.is_absolute():
        path = (base_dir or Path.cwd()) / path
    path = path.resolve()
    if not path.is_file():
        raise PluginError(f"{what} {spec!r}: no such file {path}")
    name = file_module_name(path)
    module = sys.modules.get(name)
    if module is None:
        mspec = importlib.util.spec_from_file_location(name, path)
        if mspec is None or mspec.loader is None:
            raise PluginError(f"{what} {spec!r}: {path} cannot be imported")
        module = importlib.util.module_from_spec(mspec)
        sys.modules[name] = module  # before it runs: dataclasses and numba look it up there
        try:
            mspec.loader.exec_module(module)
        except Exception as exc:
            del sys.modules[name]
            raise PluginError(
                f"{what} {spec!r}: importing {path} raised {type(exc).__name__}: {exc}"
            ) from exc
    obj: Any = module
    for part in m["attr"].split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(f"{what} {spec!r}: {path} has no attribute {m['attr']!r}") from None
    target = f"{path}:{m['attr']}"
    return obj, PluginInfo(spec, target, "file")


def resolve(
    spec: str, group: str, builtins: Mapping[str, str], what: str, base_dir: Path | None = None
) -> tuple[Any, PluginInfo]:
    """The object named by `spec` and where it came from.

    `spec` is a built-in name (case and '-' / '_' insensitive), `package.module:Attr`, a file
    `path/file.py:Attr` (relative to `base_dir`, else the working folder), or the name of an
    entry point in `group`."""
    if not isinstance(spec, str) or not spec.strip():
        raise PluginError(f"{what}: a name or 'package.module:Attr' is needed, got {spec!r}")
    spec = spec.strip()
    if _FILE_PATH.match(spec):
        return _load_file(spec, base_dir, what)
    if ":" in spec:
        if not _IMPORT_PATH.match(spec):
            raise PluginError(f"{what} {spec!r}: an import path reads 'package.module:Attr'")
        return _load_target(spec, what), PluginInfo(spec, spec, "import path")
    key = spec.lower().replace("-", "_")
    if key in builtins:
        return _load_target(builtins[key], what), PluginInfo(key, builtins[key], "built-in")
    eps = _entry_points(group)
    if spec in eps:
        ep = eps[spec]
        try:
            obj = ep.load()
        except Exception as exc:
            raise PluginError(
                f"{what} {spec!r} ({_ep_origin(ep)}, {ep.value}) failed to load: {type(exc).__name__}: {exc}"
            ) from exc
        return obj, PluginInfo(spec, ep.value, _ep_origin(ep))
    names = sorted(set(builtins) | set(eps))
    close = difflib.get_close_matches(key, names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise PluginError(
        f"unknown {what} {spec!r}{hint}. Known: {', '.join(names)}; or give 'package.module:Class' "
        f"or 'path/to/file.py:Class', or install a distribution with an entry point in the group {group!r}"
    )


def source_location(obj: Any) -> str:
    """'file:line' of a class or function (for messages about a plugin's code)."""
    try:
        return f"{inspect.getsourcefile(obj)}:{inspect.getsourcelines(obj)[1]}"
    except (TypeError, OSError):
        return getattr(obj, "__module__", "?")
