"""Every rig config shipped under configs/ is valid, and the demo's built-in table matches
configs/demo.toml in everything but where the record goes."""

import argparse
import dataclasses
from pathlib import Path

import pytest

from hil.commands import demo
from hil.config import ConfigError
from hil.rig import rigconfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
RIG_CONFIGS = sorted(p for p in CONFIGS.glob("*.toml") if p.name != "sim-target.toml")


@pytest.mark.parametrize("path", RIG_CONFIGS, ids=lambda p: p.name)
def test_shipped_rig_config_is_valid(path):
    cfg = rigconfig.load(path)
    assert cfg.loop.period_s == cfg.drives.period_s
    assert cfg.text  # kept for the run record


def test_all_expected_configs_are_shipped():
    names = {p.name for p in RIG_CONFIGS}
    assert {
        "demo.toml",
        "embedded.toml",
        "lockstep-virtual.toml",
        "vcan.toml",
        "real-drives.example.toml",
    } <= names


def test_unknown_key_in_a_config_names_the_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[controller]\nkind = "tvf_rise"\nalpah1 = 3\n')
    with pytest.raises(ConfigError, match=r"controller\.alpah1"):
        rigconfig.load(p)


def test_demo_runs_what_configs_demo_toml_says():
    """`hil demo` (defaults, udp_multicast) and `hil run --config configs/demo.toml` are the
    same run; only the record folder differs (the demo's --out)."""
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    built = rigconfig.build(demo.demo_table(parser.parse_args([]), "udp_multicast"), source="hil demo")
    shipped = rigconfig.load(CONFIGS / "demo.toml")
    for f in dataclasses.fields(rigconfig.RigConfig):
        if f.name not in ("source", "text", "record"):
            assert getattr(built, f.name) == getattr(shipped, f.name), f.name
    assert dataclasses.replace(built.record, out_dir=shipped.record.out_dir) == shipped.record
