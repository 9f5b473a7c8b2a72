"""[controller] in a rig config: the law by name, import path or file; its gains validated
against the law's own dataclass with key paths; the old form of the gains still read."""

from __future__ import annotations

import pytest

from hil.config import ConfigError
from hil.rig import rigconfig

LAW_FILE = """
from dataclasses import dataclass
from hil.control.laws import Law, Signal, gain

@dataclass(frozen=True)
class G:
    k: float = gain(2.0, 0.0, 10.0, "a gain", unit="N m/rad")

class Spring(Law):
    name = "spring"
    Gains = G
    diagnostics = (Signal("e1", "rad"),)
    def reset(self, t, q_d, qd_d, qdd_d, q, qd): pass
    def step(self, t, q_d, qd_d, qdd_d, q, qd, dt):
        self.tau[:] = self.gains.k * (q_d - q)
        self.diag[0] = q_d - q
"""


def build(controller: dict, base_dir=None) -> rigconfig.RigConfig:
    return rigconfig.build({"controller": controller}, base_dir=base_dir)


def test_the_new_form_and_the_old_form_give_the_same_gains():
    new = build({"kind": "rise", "gains": {"beta": 2.5}})
    old = build({"kind": "rise", "rise": {"beta": 2.5}})
    assert new.controller.gains == old.controller.gains and new.controller.gains.beta == 2.5
    assert new.controller.law_origin == "built-in" and new.controller.kind == "rise"


def test_another_built_ins_old_section_is_still_checked_but_not_used():
    cfg = build({"kind": "pd", "tvf_rise": {"eps1": 0.7}})
    assert type(cfg.controller.gains).__name__ == "PDGains"
    with pytest.raises(ConfigError, match=r"controller\.tvf_rise\.eps1: 3 is out of range"):
        build({"kind": "pd", "tvf_rise": {"eps1": 3.0}})


@pytest.mark.parametrize(
    ("controller", "message"),
    [
        (
            {"kind": "rise", "gains": {"betta": 1.0}},
            r"controller\.gains\.betta: unknown key; did you mean 'beta'",
        ),
        (
            {"kind": "tvf_rise", "gains": {"eps1": 3.0}},
            r"controller\.gains\.eps1: 3 is out of range, accepted",
        ),
        ({"kind": "tvf_rise", "gains": {"delta1": 0.0}}, r"eq\. 19a needs delta1 > 0"),
        ({"kind": "tvf_rise", "gains": {"beta": "2"}}, r"controller\.gains\.beta: expected"),
        ({"kind": "lqr"}, r"controller\.kind: unknown controller 'lqr'.*hil controllers"),
        ({"kind": "feedforward"}, r"wraps another law"),
        ({"kind": "no.such.module:Law"}, r"cannot import module 'no\.such\.module'"),
        ({"kind": "hil.control.laws.api:gain"}, r"is a function, not a subclass of hil\.control\.laws\.Law"),
        ({"kind": "rise", "rise": {"beta": 1.0}, "gains": {"beta": 2.0}}, r"both set \['beta'\]"),
        ({"kind": "rise", "gains": True}, r"controller\.gains: expected a table \[controller\.gains\]"),
        ({"kind": 7}, r"controller\.kind: expected"),
    ],
)
def test_bad_controller_sections_are_refused_with_the_key(controller, message):
    with pytest.raises(ConfigError, match=message):
        build(controller)


def test_a_law_from_a_file_next_to_the_config(tmp_path):
    (tmp_path / "laws").mkdir()
    (tmp_path / "laws" / "spring.py").write_text(LAW_FILE)
    cfg_path = tmp_path / "rig.toml"
    cfg_path.write_text('[controller]\nkind = "laws/spring.py:Spring"\n[controller.gains]\nk = 4.0\n')
    cfg = rigconfig.load(cfg_path)
    c = cfg.controller
    assert c.law_origin == "file" and c.gains.k == 4.0
    assert c.kind == f"{(tmp_path / 'laws' / 'spring.py').resolve()}:Spring"  # found from any folder
    with pytest.raises(ConfigError, match=r"controller\.gains\.k: 40 is out of range"):
        cfg_path.write_text('[controller]\nkind = "laws/spring.py:Spring"\n[controller.gains]\nk = 40\n')
        rigconfig.load(cfg_path)
    with pytest.raises(ConfigError, match="no such file"):
        build({"kind": "missing.py:Spring"}, base_dir=tmp_path)


def test_with_controller_switches_the_law_and_its_gains():
    cfg = build({"kind": "rise", "gains": {"beta": 2.5}})
    same = rigconfig.with_controller(cfg, "RISE")
    assert same.controller.gains.beta == 2.5  # its own law: the config's gains kept
    other = rigconfig.with_controller(cfg, "pd")
    assert type(other.controller.gains).__name__ == "PDGains" and other.controller.kind == "pd"
