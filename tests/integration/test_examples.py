"""The two example laws that are not in the paper (examples/), written only against the public
law API as a user would: each runs from its config, in lockstep over CAN and in the direct
loop with the same result sample for sample (the wire's torque quantum aside); the
super-twisting plugin is pip-installed and found through its entry point."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.control import plan as planmod
from hil.control.laws import Law, find_law
from hil.data import runlog
from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_TRACK
from hil.rig import rigconfig
from hil.rig import runner as rig
from hil.robot.trajectory import Reference
from hil.science import sim

ROOT = Path(__file__).resolve().parents[2]
PLUGIN = ROOT / "examples" / "plugin_super_twisting"
TORQUE_QUANTUM_NM = 10_000 * 1e-6  # rated torque 0x6076 = 10 000 mN m, 1 per mille


@pytest.fixture(scope="module", autouse=True)
def _plugin_source_on_path():
    """The plugin's package importable by name in this process (as `pip install -e` would)."""
    sys.path.insert(0, str(PLUGIN / "src"))
    yield
    sys.path.remove(str(PLUGIN / "src"))


def _config(vchannel: str, table: dict) -> rigconfig.RigConfig:
    table = {k: dict(v) if isinstance(v, dict) else v for k, v in table.items()}
    table.update(
        loop={"mode": "lockstep", "settle_s": 0.3, "hold_s": 0.1},
        trajectory={"cycles": 1, "accel_g": 5.0},
        can={"interface": "virtual", "channel": vchannel},
        drives={"rated_torque_mnm": 10_000, "layout": "per_drive"},
        telemetry={"enabled": False},
    )
    table.pop("rig", None)
    return rigconfig.build(table, base_dir=ROOT / "configs")


def _can_and_direct(cfg: rigconfig.RigConfig, tmp_path: Path) -> tuple[np.ndarray, np.ndarray, Law]:
    out = rig.run_rig(cfg, out_dir=tmp_path, run_id="can", log=lambda s: None, install_signals=False)
    assert out.result.exit_code == 0, out.result.end_reason
    rec, meta = runlog.read_run(out.record_path)
    can = rec[np.isin(rec["run_state"], (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD))]
    ref = rig.reference_for(cfg)
    plan = planmod.build_plan(cfg.robot, ref, ref.q_d[0], 1e-3, settle_s=0.3, hold_s=0.1)
    z = np.zeros_like(plan.x_d)
    direct_ref = Reference(t=np.arange(plan.n) * 1e-3, x_d=plan.x_d, xd_d=z, xdd_d=z, q_d=plan.q_d,
                           qd_d=plan.qd_d, qdd_d=plan.qdd_d, dt_s=1e-3)  # fmt: skip
    law = rig.make_controller(cfg)
    direct = sim.simulate(
        cfg.robot, direct_ref, law, cfg.emulator.plant,
        sim_options=sim.SimOptions(torque_quantum_nm=TORQUE_QUANTUM_NM), run_state=plan.run_state,
    )  # fmt: skip
    assert meta["law"]["name"] == law.name
    assert [d["name"] for d in runlog.diagnostics_of(meta)] == list(law.diagnostic_names())
    return can, direct, law


def _assert_same(can: np.ndarray, direct: np.ndarray) -> None:
    assert len(can) == len(direct) > 1000
    for name in ("q", "qd", "e1", "diag", "tau_cmd_nm", "e_x"):
        np.testing.assert_array_equal(can[name], direct[name], err_msg=name)
    dtau = np.abs(can["tau_applied_nm"] - direct["tau_applied_nm"])
    assert 0 < dtau.max() <= TORQUE_QUANTUM_NM / 2 + 1e-12  # the wire quantises, nothing else differs


def test_computed_torque_from_its_config_over_can_equals_the_direct_loop(vchannel, tmp_path):
    table = tomllib.loads((ROOT / "configs" / "computed-torque.toml").read_text())
    cfg = _config(vchannel, table)
    assert cfg.controller.law_origin == "file" and cfg.controller.gains.kp == 1600.0
    can, direct, law = _can_and_direct(cfg, tmp_path)
    assert law.kernels is None  # plain numpy: both loops ran its Python step
    _assert_same(can, direct)
    track = can["run_state"] == RUN_STATE_TRACK
    rmse_mm = 1e3 * np.sqrt(np.mean(np.sum(can["e_x"][track] ** 2, axis=1)))
    assert rmse_mm < 1.0  # 5 G, one cycle: TVF-RISE with Table 2 gains gives about 1.5 mm here


def test_super_twisting_from_its_config_over_can_equals_the_direct_loop(vchannel, tmp_path):
    table = tomllib.loads((PLUGIN / "super-twisting.toml").read_text())
    table["controller"]["kind"] = "hil_super_twisting:SuperTwisting"  # its source, not installed here
    can, direct, law = _can_and_direct(_config(vchannel, table), tmp_path)
    assert law.kernels is not None  # the compiled form: fused in the direct loop, numba in the CAN loop
    _assert_same(can, direct)


def test_super_twistings_compiled_form_equals_its_python_form():
    cls, _ = find_law("hil_super_twisting:SuperTwisting")
    a, b = cls(), cls()
    rng = np.random.default_rng(2)
    z = np.zeros(3)
    a.reset(0.0, z, z, z, z, z)
    b.reset(0.0, z, z, z, z, z)
    fast = b.fast_step()
    for k in range(500):
        q_d, qd_d, q, qd = (rng.normal(scale=s, size=3) for s in (0.05, 0.5, 0.05, 0.5))
        a.step(k * 1e-3, q_d, qd_d, z, q, qd, 1e-3)
        fast(k * 1e-3, q_d, qd_d, z, q, qd, 1e-3)
        np.testing.assert_allclose(a.tau, b.tau, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(a.diag, b.diag, rtol=1e-12, atol=1e-12)


def test_the_plugin_installs_and_is_found_through_its_entry_point(tmp_path):
    target = tmp_path / "site"
    pip = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target",
         str(target), str(PLUGIN)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(target), str(ROOT)]))
    listed = subprocess.run([sys.executable, "-m", "hil", "controllers"], capture_output=True, text=True,
                            env=env, timeout=120, cwd=tmp_path)  # fmt: skip
    assert listed.returncode == 0, listed.stderr
    line = next(ln for ln in listed.stdout.splitlines() if ln.startswith("super_twisting"))
    assert "entry point of hil-super-twisting 0.1.0" in line and "diagnostics: s, w" in line
    # and a run of its shipped config finds it by name, from any folder
    run = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--config", str(PLUGIN / "super-twisting.toml"), "--out",
         str(tmp_path / "runs"), "--cycles", "1"],
        capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "end: completed" in run.stdout
    rec_path = next((tmp_path / "runs").glob("super-twisting-super_twisting-*.parquet"))
    _rec, meta = runlog.read_run(rec_path)
    assert meta["law"]["name"] == "super_twisting"
    assert meta["law"]["class"] == "hil_super_twisting:SuperTwisting"
    # without the plugin installed, the same name is unknown: the entry point is what found it
    env.pop("PYTHONPATH")
    env["PYTHONPATH"] = str(ROOT)
    missing = subprocess.run([sys.executable, "-m", "hil", "controllers", "super_twisting"],
                             capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)  # fmt: skip
    assert missing.returncode == 2 and "unknown controller 'super_twisting'" in missing.stderr


def _readme_block(lang: str) -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("### Write your own controller") :]
    start = section.index(f"```{lang}\n") + len(lang) + 4
    return section[start : section.index("```", start)]


def test_the_readmes_law_runs_as_written_from_its_config_line(tmp_path):
    code = _readme_block("python")
    assert len(code.strip().splitlines()) <= 30  # the README's promise: a complete law in 30 lines
    (tmp_path / "my_laws.py").write_text(code)
    controller = tomllib.loads(_readme_block("toml"))["controller"]
    assert controller["kind"] == "my_laws.py:ComputedTorque"
    (tmp_path / "rig.toml").write_text(
        f'[controller]\nkind = "{controller["kind"]}"\n[controller.gains]\nkp = {controller["gains"]["kp"]}\n'
        f'[loop]\nmode = "lockstep"\n[can]\ninterface = "virtual"\nchannel = "readme-{os.getpid()}"\n'
        "[trajectory]\ncycles = 1\n[telemetry]\nenabled = false\n"
    )
    cfg = rigconfig.load(tmp_path / "rig.toml")  # the file is found relative to the config
    out = rig.run_rig(cfg, out_dir=tmp_path / "runs", log=lambda s: None, install_signals=False)
    assert out.result.exit_code == 0, out.result.end_reason
    _rec, meta = runlog.read_run(out.record_path)
    assert meta["law"]["name"] == "computed_torque" and meta["law"]["gains_in_force"]["kp"] == 2500.0
    assert out.summary["rmse_x_mm"] < 1.0
