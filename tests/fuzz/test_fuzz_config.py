"""Fuzzing the configuration path: TOML text, random tables, and tables built from the real
schema (every section and key of `hil.rig.rigconfig.SCHEMA`, with values of any TOML type) through
`rigconfig.build`; the emulator's options; fault specs. Only `ConfigError` (and for fault
specs `FaultSpecError`) may come out, and its message names a key path."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import typing
import warnings

from hypothesis import given
from hypothesis import strategies as st

from hil import config as cfgmod
from hil.rig import rigconfig
from sim_target import faults
from sim_target.options import EmulatorOptions

from ._profile import fuzz

toml_scalar = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.integers(-5, 5),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-2.0, 2.0),
    st.text(max_size=12),
    st.sampled_from(
        ["", "virtual", "udp_multicast", "lockstep", "realtime", "tvf_rise", "per_drive", "peer"]
    ),
)
toml_value = st.recursive(
    toml_scalar,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def _keys(cls: type, prefix: str = "") -> list[tuple[str, ...]]:
    """Every key path of a dataclass schema, nested tables included."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints.get(f.name)
        if dataclasses.is_dataclass(tp):
            out.append((f.name,))
            out.extend((f.name, *k) for k in _keys(tp))
        else:
            out.append((f.name,))
    return out


PATHS = [(sec, *k) for sec, cls in rigconfig.SCHEMA.items() for k in _keys(cls)]


def _set(table: dict, path: tuple[str, ...], value) -> None:
    d = table
    for p in path[:-1]:
        nxt = d.get(p)
        if not isinstance(nxt, dict):
            nxt = d[p] = {}
        d = nxt
    d[path[-1]] = value


def _build_quiet(table: dict):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gains outside the paper's ranges warn; not our concern
        return rigconfig.build(table)


@fuzz(300)
@given(table=st.dictionaries(st.text(max_size=10), toml_value, max_size=6))
def test_random_tables_give_a_config_or_a_config_error(table: dict) -> None:
    try:
        _build_quiet(table)
    except cfgmod.ConfigError as exc:
        assert exc.problems and all(isinstance(p, str) and p for p in exc.problems)


@fuzz(600)
@given(
    entries=st.lists(st.tuples(st.sampled_from(PATHS), toml_value), min_size=1, max_size=8),
    unknown=st.lists(
        st.tuples(st.sampled_from(list(rigconfig.SCHEMA)), st.text(min_size=1, max_size=8)), max_size=2
    ),
)
def test_tables_from_the_real_schema_give_a_config_or_a_config_error(entries, unknown) -> None:
    table: dict = {}
    for path, value in entries:
        _set(table, path, value)
    for sec, key in unknown:
        if isinstance(table.get(sec, {}), dict):
            table.setdefault(sec, {})[key] = 1
    try:
        cfg = _build_quiet(table)
    except cfgmod.ConfigError as exc:
        sections = tuple(rigconfig.SCHEMA)
        for p in exc.problems:
            assert p.split(".")[0].split(":")[0] in sections or "unknown section" in p, p
        return
    # accepted: every float is finite where a range was given, and the config round-trips
    assert isinstance(cfg, rigconfig.RigConfig)
    assert math.isfinite(cfg.loop.period_s) and math.isfinite(cfg.safety.torque_limit_nm)
    # TOML has no null: unset optional keys are left out, as the sim-target config writer does
    again = rigconfig.build(_no_none({k: cfgmod.as_jsonable(getattr(cfg, k)) for k in rigconfig.SCHEMA}))
    assert again.loop == cfg.loop and again.safety == cfg.safety and again.emulator == cfg.emulator


def _no_none(v):
    if isinstance(v, dict):
        return {k: _no_none(x) for k, x in v.items() if x is not None}
    if isinstance(v, list):
        return [_no_none(x) for x in v]
    return v


@fuzz(300)
@given(text=st.text(max_size=200))
def test_toml_text_gives_a_table_or_a_config_error(text: str) -> None:
    try:
        t = cfgmod.loads_toml(text)
    except cfgmod.ConfigError as exc:
        assert "TOML" in str(exc)
        return
    with contextlib.suppress(cfgmod.ConfigError):
        _build_quiet(t)


@fuzz(300)
@given(
    table=st.dictionaries(
        st.sampled_from([f.name for f in dataclasses.fields(EmulatorOptions)] + ["x"]), toml_value, max_size=5
    )
)
def test_emulator_options_give_options_or_a_config_error(table: dict) -> None:
    try:
        cfgmod.load_section(EmulatorOptions, table, "emulator")
    except cfgmod.ConfigError as exc:
        assert all(p.startswith("emulator") for p in exc.problems), exc.problems


spec_text = st.one_of(
    st.text(max_size=60),
    st.builds(
        lambda kind, items: kind + ":" + ",".join(f"{k}={v}" for k, v in items),
        st.sampled_from([*faults.KINDS, "lost", ""]),
        st.lists(
            st.tuples(
                st.sampled_from([*faults._KEYS, "x", "Rate"]),
                st.one_of(
                    st.integers(-5, 2**40).map(str),
                    st.floats(allow_nan=True).map(str),
                    st.sampled_from(["rx", "tx", "both", "tpdo1+sync", "true", "0x1F", "ff", "", "=", ":"]),
                    st.text(max_size=6),
                ),
            ),
            max_size=6,
        ),
    ),
)


@fuzz(600)
@given(text=spec_text)
def test_fault_specs_parse_or_raise_fault_spec_error(text: str) -> None:
    try:
        spec = faults.FaultSpec.parse(text)
    except faults.FaultSpecError as exc:
        assert str(exc)
        return
    assert faults.FaultSpec.parse(str(spec)) == spec  # the canonical form means the same
    faults.FaultInjector([spec], seed=1)  # and a valid spec builds an injector
