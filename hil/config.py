"""Build the option dataclasses of every module from TOML, generically, with errors that name
the key.

Each module declares its options as a dataclass; fields carry their validation:

    @dataclass
    class ControllerOptions:
        kind: Literal["rise", "tvf_rise", "pd"] = "tvf_rise"
        alpha1: float = field(default=1.0, metadata={"range": (0.0, 100.0), "help": "..."})

`load_section(ControllerOptions, table, "controller")` builds it from a TOML table;
`load_config(path, {"controller": ControllerOptions, "plant": PlantOptions})` builds a whole
file. Supported field types: bool, int, float, str, pathlib.Path, Enum, Literal[...],
Optional/unions, tuple[X, ...], fixed tuples, list[X], dict[str, X], nested dataclasses.
Metadata: "range": (lo, hi) inclusive, either bound None for open (applied to each element of
a sequence), "choices": [...], "help": text shown in errors.

Every problem found is reported at once in one `ConfigError`, each line with the full key path
(`controller.alpha1`), what was wrong and what is accepted. Unknown keys are errors with a
"did you mean" suggestion; missing required keys are errors. Nothing else escapes: bad input
gives ConfigError only.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
import os
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

__all__ = [
    "ConfigError",
    "as_jsonable",
    "describe",
    "load_config",
    "load_section",
    "load_toml",
    "loads_toml",
]


class ConfigError(ValueError):
    """Invalid configuration. `problems` lists one message per problem, each naming its key."""

    def __init__(self, problems: list[str] | str, source: str | None = None):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        self.source = source
        super().__init__(self._text())

    def _text(self) -> str:
        where = f"{self.source}: " if self.source else ""
        if len(self.problems) == 1:
            return where + self.problems[0]
        head = f"{where}{len(self.problems)} problems in the configuration:"
        return "\n".join([head, *(f"  - {p}" for p in self.problems)])


# --------------------------------------------------------------------------------------
# TOML files
_TOML_POS = re.compile(r"\(at line (\d+), column (\d+)\)")


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Read and parse a TOML file; ConfigError for an unreadable file or a syntax error
    (with the line, column and the offending line)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: no such config file") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"{p}: is a directory, not a config file") from exc
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the config file: {exc.strerror or exc}") from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}): is it a TOML file?") from exc
    return loads_toml(text, str(p))


def loads_toml(text: str, source: str = "<string>") -> dict[str, Any]:
    """Parse TOML text; ConfigError naming line and column on a syntax error."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = _TOML_POS.search(msg)
        if m:
            line, col = int(m.group(1)), int(m.group(2))
            what = msg[: m.start()].strip() or "syntax error"
            lines = text.splitlines()
            src = lines[line - 1] if 0 < line <= len(lines) else ""
            caret = " " * (max(col, 1) - 1) + "^"
            raise ConfigError(
                f"TOML syntax error at line {line}, column {col}: {what}\n    {src}\n    {caret}",
                source,
            ) from exc
        raise ConfigError(f"TOML syntax error: {msg}", source) from exc
    except RecursionError as exc:
        raise ConfigError("TOML nesting too deep", source) from exc


# --------------------------------------------------------------------------------------
# type descriptions for messages
_INVALID = object()


def _fmt_num(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:g}"
    return repr(x)


def _range_text(rng: tuple) -> str:
    lo, hi = rng
    if lo is not None and hi is not None:
        return f"in [{_fmt_num(lo)}, {_fmt_num(hi)}]"
    if lo is not None:
        return f">= {_fmt_num(lo)}"
    if hi is not None:
        return f"<= {_fmt_num(hi)}"
    return "any value"


def _strip_annotated(tp: Any) -> Any:
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    return tp


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


def _type_name(tp: Any) -> str:
    tp = _strip_annotated(tp)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is bool:
        return "a boolean (true/false)"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if tp is Path or (isinstance(tp, type) and issubclass(tp, os.PathLike)):
        return "a path (string)"
    if tp is Any:
        return "any value"
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.name.lower()) for m in tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if _is_union(tp):
        parts = [_type_name(a) for a in args if a is not type(None)]
        return " or ".join(parts)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        return f"a list of {len(args)} " + ("values" if len(set(args)) > 1 else _plural(args[0]))
    if origin is list:
        return f"a list of {_plural(args[0]) if args else 'values'}"
    if origin is dict:
        return "a table"
    if dataclasses.is_dataclass(tp):
        return f"a table [{tp.__name__}]"
    return getattr(tp, "__name__", str(tp))


def _plural(tp: Any) -> str:
    tp = _strip_annotated(tp)
    return {bool: "booleans", int: "integers", float: "numbers", str: "strings"}.get(tp, _type_name(tp))


def _describe_value(v: Any) -> str:
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, int):
        return f"integer {v}"
    if isinstance(v, float):
        return f"number {_fmt_num(v)}"
    if isinstance(v, str):
        s = v if len(v) <= 40 else v[:37] + "..."
        return f"string {s!r}"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if isinstance(v, dict):
        return "a table"
    return f"{type(v).__name__} {str(v)[:40]}"


def _accepts(tp: Any, meta: dict) -> str:
    txt = _type_name(tp)
    rng = meta.get("range")
    if rng is not None:
        txt += " " + _range_text(rng)
    choices = meta.get("choices")
    if choices is not None:
        txt += " (one of " + ", ".join(repr(c) for c in choices) + ")"
    return txt


def _with_help(msg: str, meta: dict) -> str:
    h = meta.get("help")
    return f"{msg} [{h}]" if h else msg


def _suggest(key: str, options: list[str]) -> str:
    close = difflib.get_close_matches(key, options, n=1, cutoff=0.6)
    if close:
        return f"; did you mean {close[0]!r}?"
    if options:
        shown = ", ".join(options[:12]) + (", ..." if len(options) > 12 else "")
        return f"; known keys: {shown}"
    return "; this table takes no keys"


# --------------------------------------------------------------------------------------
# conversion
_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        try:
            h = typing.get_type_hints(cls, include_extras=True)
        except Exception as exc:  # a schema bug, not bad input: say which class
            raise TypeError(f"cannot resolve the type hints of {cls.__qualname__}: {exc}") from exc
        _HINTS[cls] = h
    return h


def _check_range(v: Any, path: str, tp: Any, meta: dict, errors: list[str]) -> bool:
    rng = meta.get("range")
    if rng is None:
        return True
    lo, hi = rng
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        errors.append(
            _with_help(f"{path}: {_fmt_num(v)} is out of range, accepted {_accepts(tp, meta)}", meta)
        )
        return False
    return True


def _convert(value: Any, tp: Any, path: str, meta: dict, errors: list[str]) -> Any:
    """Convert a TOML value to `tp`; on failure append messages to errors, return _INVALID."""
    tp = _strip_annotated(tp)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def wrong() -> Any:
        errors.append(
            _with_help(f"{path}: expected {_accepts(tp, meta)}, got {_describe_value(value)}", meta)
        )
        return _INVALID

    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            return wrong()
        return _build(tp, value, path, errors)
    if _is_union(tp):
        options = [a for a in args if a is not type(None)]
        for a in options:
            trial: list[str] = []
            out = _convert(value, a, path, meta, trial)
            if out is not _INVALID:
                return out
        if len(options) == 1:  # Optional[X]: X's own message is the clearest
            return _convert(value, options[0], path, meta, errors)
        return wrong()
    if origin is Literal:
        for a in args:
            if type(a) is type(value) and a == value:
                return a
        msg = f"{path}: {value!r} is not one of " + ", ".join(repr(a) for a in args)
        if isinstance(value, str):
            close = difflib.get_close_matches(value, [a for a in args if isinstance(a, str)], 1)
            if close:
                msg += f"; did you mean {close[0]!r}?"
        errors.append(_with_help(msg, meta))
        return _INVALID
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, str):
            for m in tp:
                if m.name.lower() == value.lower() or m.value == value:
                    return m
        else:
            for m in tp:
                if type(m.value) is type(value) and m.value == value:
                    return m
        return wrong()
    if tp is bool:
        return value if isinstance(value, bool) else wrong()
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            return wrong()
        return value if _check_range(value, path, tp, meta, errors) else _INVALID
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return wrong()
        v = float(value)
        if math.isnan(v):
            errors.append(_with_help(f"{path}: nan is not accepted, expected {_accepts(tp, meta)}", meta))
            return _INVALID
        return v if _check_range(v, path, tp, meta, errors) else _INVALID
    if tp is str or tp is Path:
        if not isinstance(value, str):
            return wrong()
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            msg = f"{path}: {value!r} is not one of " + ", ".join(repr(c) for c in choices)
            close = difflib.get_close_matches(value, [str(c) for c in choices], 1)
            if close:
                msg += f"; did you mean {close[0]!r}?"
            errors.append(_with_help(msg, meta))
            return _INVALID
        return Path(value) if tp is Path else value
    if origin in (tuple, list):
        if not isinstance(value, list):
            return wrong()
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis) and args:
            if len(value) != len(args):
                errors.append(
                    _with_help(f"{path}: expected {_accepts(tp, meta)}, got a list of {len(value)}", meta)
                )
                return _INVALID
            elem_types = list(args)
        else:
            elem_types = [args[0] if args else Any] * len(value)
        elem_meta = {k: v for k, v in meta.items() if k in ("range", "choices")}
        out, ok = [], True
        for i, (item, et) in enumerate(zip(value, elem_types, strict=True)):
            c = _convert(item, et, f"{path}[{i}]", elem_meta, errors)
            ok = ok and c is not _INVALID
            out.append(c)
        if not ok:
            return _INVALID
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            return wrong()
        vt = args[1] if len(args) == 2 else Any
        res, ok = {}, True
        for k, item in value.items():
            c = _convert(item, vt, f"{path}.{k}", meta, errors)
            ok = ok and c is not _INVALID
            res[k] = c
        return res if ok else _INVALID
    if tp is type(None):
        return wrong()
    raise TypeError(f"{path}: hil.config does not support the field type {tp!r}")


def _build(cls: type, table: dict, path: str, errors: list[str]) -> Any:
    hints = _hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]
    names = [f.name for f in fields]
    n_before = len(errors)
    for key in table:
        if key not in names:
            sub = f"{path}.{key}" if path else str(key)
            errors.append(f"{sub}: unknown key{_suggest(str(key), names)}")
    kwargs: dict[str, Any] = {}
    for f in fields:
        sub = f"{path}.{f.name}" if path else f.name
        meta = dict(f.metadata)
        tp = hints.get(f.name, Any)
        if f.name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                errors.append(_with_help(f"{sub}: missing required key, expected {_accepts(tp, meta)}", meta))
            continue
        v = _convert(table[f.name], tp, sub, meta, errors)
        if v is not _INVALID:
            kwargs[f.name] = v
    if len(errors) > n_before:
        return _INVALID
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:  # __post_init__ cross-field checks
        errors.append(f"{path or cls.__name__}: {exc}")
        return _INVALID


def load_section(cls: type, table: Any, path: str = "section", source: str | None = None) -> Any:
    """Build dataclass `cls` from a TOML table; `path` prefixes the keys in error messages."""
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise TypeError(f"load_section needs a dataclass type, got {cls!r}")
    errors: list[str] = []
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: expected a table [{path}], got {_describe_value(table)}", source)
    out = _build(cls, table, path, errors)
    if errors or out is _INVALID:
        raise ConfigError(errors or [f"{path}: invalid"], source)
    return out


def load_config(source: str | os.PathLike | dict, schema: dict[str, Any]) -> dict[str, Any]:
    """Build every section of `schema` ({"section": OptionsDataclass or a plain type}) from a
    TOML file path or an already parsed table. Unknown sections are errors; a missing section
    takes its defaults (an error if it has required keys). Returns {section: instance}."""
    if isinstance(source, dict):
        table, src = source, None
    else:
        table, src = load_toml(source), str(source)
    errors: list[str] = []
    out: dict[str, Any] = {}
    for key in table:
        if key not in schema:
            errors.append(f"{key}: unknown section{_suggest(str(key), list(schema))}")
    for name, tp in schema.items():
        if name not in table:
            if dataclasses.is_dataclass(tp) and isinstance(tp, type):
                required = [
                    f.name
                    for f in dataclasses.fields(tp)
                    if f.init
                    and f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING
                ]
                if required:
                    errors.append(
                        f"{name}: missing section [{name}], it needs the keys " + ", ".join(required)
                    )
                    continue
                v = _build(tp, {}, name, errors)
            else:
                errors.append(f"{name}: missing required key, expected {_type_name(tp)}")
                continue
        else:
            v = _convert(table[name], tp, name, {}, errors)
        if v is not _INVALID:
            out[name] = v
    if errors:
        raise ConfigError(errors, src)
    return out


# --------------------------------------------------------------------------------------
def as_jsonable(obj: Any) -> Any:
    """Options (dataclasses, tuples, paths, enums) as plain JSON types, for the run record."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: as_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): as_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [as_jsonable(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return obj.name.lower()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def describe(cls: type, path: str = "") -> list[str]:
    """One line per key of `cls` (recursively): path, accepted type and range, default, help."""
    lines = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        sub = f"{path}.{f.name}" if path else f.name
        tp = _strip_annotated(hints.get(f.name, Any))
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            lines.extend(describe(tp, sub))
            continue
        meta = dict(f.metadata)
        if f.default is not dataclasses.MISSING:
            default = f"default {as_jsonable(f.default)!r}"
        elif f.default_factory is not dataclasses.MISSING:
            default = f"default {as_jsonable(f.default_factory())!r}"
        else:
            default = "required"
        line = f"{sub}: {_accepts(tp, meta)}; {default}"
        if meta.get("help"):
            line += f" - {meta['help']}"
        lines.append(line)
    return lines
