"""hil.config: building option dataclasses from TOML, and the error messages."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.config import (
    ConfigError,
    as_jsonable,
    describe,
    load_config,
    load_section,
    load_toml,
    loads_toml,
)


class Mode(enum.Enum):
    SIMULATED = "simulated"
    REAL = "real"


@dataclass
class Limits:
    tau_max_nm: tuple[float, float, float] = field(
        default=(23.0, 23.0, 23.0), metadata={"range": (0.0, 50.0), "help": "per joint"}
    )
    q_range_rad: tuple[float, float] = (-0.5, 1.5)


@dataclass
class Ctrl:
    alpha1: float = field(metadata={"range": (0.0, 10.0), "help": "eq. 19a shape"})
    kind: Literal["rise", "tvf_rise", "pd"] = "tvf_rise"
    cycles: int = field(default=3, metadata={"range": (1, 1000)})
    dwell_s: float | None = field(default=None, metadata={"range": (0.0, None)})
    name: str = field(default="a", metadata={"choices": ["a", "b"]})
    enabled: bool = True
    mode: Mode = Mode.SIMULATED
    nodes: list[int] = field(default_factory=lambda: [1, 2, 3], metadata={"range": (1, 127)})
    out: Path = Path("runs")
    limits: Limits = field(default_factory=Limits)
    tags: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        if self.kind == "pd" and self.alpha1 != 0.0:
            raise ValueError("alpha1 must be 0 for the PD controller")


@dataclass
class Bus:
    channel: str = "ff11::1"
    bitrate: int = field(default=1_000_000, metadata={"range": (10_000, 1_000_000)})


SCHEMA = {"controller": Ctrl, "bus": Bus}


def _msg(fn, *a, **k) -> str:
    with pytest.raises(ConfigError) as ei:
        fn(*a, **k)
    return str(ei.value)


# -- named cases -----------------------------------------------------------------------
def test_valid_section_with_every_kind_of_field():
    c = load_section(
        Ctrl,
        {
            "alpha1": 2,  # an integer is a valid float
            "kind": "rise",
            "cycles": 10,
            "dwell_s": 0.5,
            "name": "b",
            "enabled": False,
            "mode": "real",
            "nodes": [4, 5],
            "out": "/tmp/x",
            "limits": {"tau_max_nm": [1, 2.5, 3], "q_range_rad": [-1, 1]},
            "tags": {"a": 1.5},
        },
        "controller",
    )
    assert c == Ctrl(2.0, "rise", 10, 0.5, "b", False, Mode.REAL, [4, 5], Path("/tmp/x"),
                     Limits((1.0, 2.5, 3.0), (-1.0, 1.0)), {"a": 1.5})  # fmt: skip
    assert isinstance(c.alpha1, float) and isinstance(c.limits.tau_max_nm, tuple)
    assert load_section(Ctrl, {"alpha1": 1.0}, "controller").limits == Limits()


@pytest.mark.parametrize(
    ("table", "expected"),
    [
        ({"alpha1": 12.0}, "controller.alpha1: 12 is out of range, accepted a number in [0, 10]"),
        ({"alpha1": "fast"}, "controller.alpha1: expected a number in [0, 10], got string 'fast'"),
        ({"alpha1": True}, "controller.alpha1: expected a number in [0, 10], got boolean true"),
        ({"alpha1": math.nan}, "controller.alpha1: nan is not accepted"),
        ({"alpha1": math.inf}, "controller.alpha1: inf is out of range"),
        ({"alpha1": 1, "cycles": 2.0}, "controller.cycles: expected an integer in [1, 1000]"),
        ({"alpha1": 1, "cycles": 0}, "controller.cycles: 0 is out of range"),
        ({"alpha1": 1, "kind": "tvf_rsie"}, "did you mean 'tvf_rise'?"),
        ({"alpha1": 1, "kind": "lqr"}, "controller.kind: 'lqr' is not one of 'rise', 'tvf_rise', 'pd'"),
        ({"alpha1": 1, "dwell_s": -1.0}, "controller.dwell_s: -1 is out of range, accepted a number >= 0"),
        ({"alpha1": 1, "name": "c"}, "controller.name: 'c' is not one of 'a', 'b'"),
        ({"alpha1": 1, "enabled": 1}, "controller.enabled: expected a boolean (true/false), got integer 1"),
        ({"alpha1": 1, "mode": "fake"}, "controller.mode: expected one of 'simulated', 'real'"),
        ({"alpha1": 1, "nodes": [1, 200]}, "controller.nodes[1]: 200 is out of range"),
        ({"alpha1": 1, "nodes": 5}, "controller.nodes: expected a list of integers"),
        ({"alpha1": 1, "limits": {"tau_max_nm": [1, 2]}},
         "controller.limits.tau_max_nm: expected a list of 3 numbers in [0, 50], got a list of 2"),
        ({"alpha1": 1, "limits": {"tau_max_nm": [1, 2, 99]}},
         "controller.limits.tau_max_nm[2]: 99 is out of range"),
        ({"alpha1": 1, "limits": 3}, "controller.limits: expected a table [Limits], got integer 3"),
        ({"alpha1": 1, "limits": {"tau_max": [1, 2, 3]}},
         "controller.limits.tau_max: unknown key; did you mean 'tau_max_nm'?"),
        ({"alpha1": 1, "tags": {"x": "y"}}, "controller.tags.x: expected a number"),
        ({"alpha1": 1, "alph1": 2}, "controller.alph1: unknown key; did you mean 'alpha1'?"),
        ({"alpha1": 1, "zzz": 2}, "controller.zzz: unknown key; known keys: alpha1, kind"),
        ({}, "controller.alpha1: missing required key, expected a number in [0, 10] [eq. 19a shape]"),
        ({"alpha1": 1.0, "kind": "pd"}, "controller: alpha1 must be 0 for the PD controller"),
    ],
)  # fmt: skip
def test_named_errors(table, expected):
    assert expected in _msg(load_section, Ctrl, table, "controller")


def test_all_problems_reported_at_once():
    msg = _msg(load_section, Ctrl, {"alpha1": 20, "kind": "x", "bogus": 1}, "controller")
    assert msg.startswith("3 problems in the configuration:")
    for key in ("controller.alpha1", "controller.kind", "controller.bogus"):
        assert key in msg
    with pytest.raises(ConfigError) as ei:
        load_section(Ctrl, {"alpha1": 20, "kind": "x", "bogus": 1}, "controller")
    assert len(ei.value.problems) == 3


def test_section_not_a_table():
    assert "controller: expected a table [controller], got integer 3" in _msg(
        load_section, Ctrl, 3, "controller"
    )


def test_load_config_composes_sections(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("[controller]\nalpha1 = 1.5\n\n[bus]\nbitrate = 500000\n")
    cfg = load_config(p, SCHEMA)
    assert cfg["controller"].alpha1 == 1.5 and cfg["bus"] == Bus(bitrate=500_000)
    # a missing section with defaults only is fine
    assert load_config({"controller": {"alpha1": 0.0}}, SCHEMA)["bus"] == Bus()


def test_load_config_errors_name_file_and_sections(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("[controler]\nalpha1 = 1\n[bus]\nbitrate = 5\n")
    msg = _msg(load_config, p, SCHEMA)
    assert msg.startswith(f"{p}: 3 problems")
    assert "controler: unknown section; did you mean 'controller'?" in msg
    assert "controller: missing section [controller], it needs the keys alpha1" in msg
    assert "bus.bitrate: 5 is out of range, accepted an integer in [10000, 1000000]" in msg


def test_toml_syntax_errors_give_line_and_column(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[bus]\nbitrate = 1_000_000\nchannel = ff11\n")
    msg = _msg(load_toml, p)
    assert f"{p}: TOML syntax error at line 3, column 11" in msg
    assert "channel = ff11" in msg and "^" in msg
    assert "line 1, column 7" in _msg(loads_toml, "a = 1 2")


def test_unreadable_files(tmp_path):
    assert "no such config file" in _msg(load_toml, tmp_path / "nope.toml")
    assert "is a directory" in _msg(load_toml, tmp_path)
    b = tmp_path / "bin.toml"
    b.write_bytes(b"\xff\xfe\x00garbage")
    assert "not UTF-8 text" in _msg(load_toml, b)


def test_describe_and_jsonable():
    lines = describe(Ctrl, "controller")
    assert "controller.alpha1: a number in [0, 10]; required - eq. 19a shape" in lines
    assert any(line.startswith("controller.limits.tau_max_nm: a list of 3 numbers") for line in lines)
    c = load_section(Ctrl, {"alpha1": 1}, "controller")
    j = as_jsonable(c)
    assert j["mode"] == "simulated" and j["out"] == "runs" and j["limits"]["tau_max_nm"] == [23.0] * 3


def test_schema_bug_is_not_a_config_error():
    with pytest.raises(TypeError):
        load_section(dict, {}, "x")


# -- property-based: arbitrary TOML-ish input never raises anything but ConfigError ------
_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["rise", "tvf_rise", "pd", "real", "a", "b", "alpha1", "limits"]),
    st.datetimes(),
)
_values = st.recursive(
    _scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=4),
        st.dictionaries(st.text(max_size=8), children, max_size=4),
    ),
    max_leaves=12,
)
_keys = st.one_of(
    st.sampled_from([f.name for f in fields(Ctrl)] + ["tau_max_nm", "q_range_rad"]),
    st.text(max_size=10),
)
_tables = st.dictionaries(_keys, _values, max_size=8)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_tables)
def test_fuzz_section_only_config_errors(table):
    try:
        out = load_section(Ctrl, table, "controller")
    except ConfigError as exc:
        assert exc.problems and all(p.startswith("controller") for p in exc.problems)
    else:
        assert isinstance(out, Ctrl) and 0.0 <= out.alpha1 <= 10.0


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["controller", "bus", "controler", "x"]), _values, max_size=3))
def test_fuzz_whole_config_only_config_errors(table):
    try:
        cfg = load_config(table, SCHEMA)
    except ConfigError as exc:
        assert exc.problems
    else:
        assert set(cfg) == {"controller", "bus"}


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_fuzz_toml_text_only_config_errors(text):
    try:
        out = loads_toml(text)
    except ConfigError as exc:
        assert str(exc).startswith("<string>: TOML")
    else:
        assert isinstance(out, dict)


@settings(max_examples=200, deadline=None)
@given(
    alpha1=st.floats(0.0, 10.0),
    cycles=st.integers(1, 1000),
    tau=st.tuples(*[st.floats(0.0, 50.0)] * 3),
    kind=st.sampled_from(["rise", "tvf_rise"]),
)
def test_valid_values_round_trip_through_toml(alpha1, cycles, tau, kind):
    text = (
        f'[controller]\nalpha1 = {alpha1!r}\ncycles = {cycles}\nkind = "{kind}"\n'
        f"[controller.limits]\ntau_max_nm = [{', '.join(repr(t) for t in tau)}]\n"
    )
    cfg = load_config(loads_toml(text), SCHEMA)
    c = cfg["controller"]
    assert (c.alpha1, c.cycles, c.kind, c.limits.tau_max_nm) == (alpha1, cycles, kind, tau)
