"""Identification over CAN in lockstep: `hil excite` runs the multisine on a rig (embedded
emulator, python-can virtual bus), `hil identify` identifies the plant from its record; and a
true plant unlike Table 1 (rod forearms, actuator inertia +30 %, 150 g, friction, a 0.5 ms
current-loop lag, encoder noise) is recovered from lockstep records within the stated
tolerances, the truth inside the 95 % intervals.

The true plant reaches the emulator as a user would give it: [emulator.robot] (the robot it
stands in for, here the +30 % inertia and the rod's masses), [emulator] payload_kg and
[emulator.plant]; the master's [robot] stays Table 1."""

from __future__ import annotations

import json

import numpy as np

from hil.data import runlog
from hil.robot.model import DeltaParams
from hil.robot.plant import PlantOptions
from hil.science import identify as idf
from tests.hil.test_identify import TABLE1, TOLERANCE, TRUE_PARAMS, TRUE_PLANT, TRUTH, make_controller

MULTISINE = dict(
    f_min_hz=0.2, f_max_hz=3.0, amplitude_rad=0.2, lines_per_joint=6, period_s=10.0, phases="random"
)


def _toml(d: dict, prefix: str = "") -> str:
    lines, subs = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            subs.append((f"{prefix}{k}", v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    out = (f"[{prefix[:-1]}]\n" if prefix else "") + "\n".join(lines) + "\n"
    for name, sub in subs:
        out += "\n" + _toml(sub, name + ".")
    return out


def test_hil_excite_then_identify(vchannel, tmp_path, capsys):
    from hil.cli import main

    cfg = {
        "loop": {"mode": "lockstep"},
        "can": {"interface": "virtual", "channel": vchannel},
        "telemetry": {"enabled": False},
        "emulator": {"payload_kg": 0.15, "seed": 7, "plant": TRUE_PLANT},
    }
    rig = tmp_path / "rig.toml"
    rig.write_text(_toml(cfg))
    runs = tmp_path / "runs"
    assert (
        main(["excite", "--config", str(rig), "--out", str(runs), "--amplitude-rad", "0.2", "--seed", "3"])
        == 0
    )
    (record,) = runs.glob("*.parquet")
    _rows, meta = runlog.read_run(record)
    assert meta["config"]["trajectory"]["kind"] == "multisine"
    out = tmp_path / "id"
    assert main(["identify", str(record), "--out", str(out)]) == 0
    doc = json.loads((out / "identify.json").read_text())["parameters"]
    # this truth is what a config can say: Table 1 masses, the payload, rod forearms, friction, lag
    truth = {**TRUTH, "actuator_inertia_kgm2": 1.82e-3}
    for name, t in truth.items():
        v, (lo, hi) = doc[name]["value"], doc[name]["ci95"]
        assert abs(v - t) <= TOLERANCE[name], (name, v, t)
        assert lo <= t <= hi, (name, lo, t, hi)


def test_true_plant_recovered_over_can(vchannel, tmp_path):
    from hil.config import as_jsonable
    from hil.rig import rigconfig, runner

    true_robot = as_jsonable(TRUE_PARAMS)

    runs = []
    for i, seed in enumerate((5, 6)):
        cfg = rigconfig.build(
            {
                "loop": {"mode": "lockstep"},
                "can": {"interface": "virtual", "channel": f"{vchannel}-{i}"},
                "telemetry": {"enabled": False},
                "trajectory": {"kind": "multisine", "multisine": {**MULTISINE, "periods": 2, "seed": seed}},
                "emulator": {"payload_kg": 0.15, "seed": seed, "plant": TRUE_PLANT, "robot": true_robot},
            }
        )
        out = runner.run_rig(
            cfg, out_dir=tmp_path, run_id=f"x{i}", log=lambda _s: None, install_signals=False
        )
        assert out.result.exit_code == 0, out.result.end_reason
        runs.append(idf.Run(runlog.read_run(out.record_path)[0], 1e-3, f"x{i}"))
    res = idf.identify(runs, TABLE1, PlantOptions())
    assert res.forearm == "rod" and res.not_identifiable == []
    for name, t in TRUTH.items():
        e = res.parameters[name]
        lo, hi = e["ci95"]
        assert abs(e["value"] - t) <= TOLERANCE[name], (name, e["value"], t)
        assert lo <= t <= hi, (name, lo, t, hi)
        assert (hi - lo) / 2 <= TOLERANCE[name], (name, lo, hi)
    assert isinstance(res.params, DeltaParams)

    # prediction of a held-out pick-and-place (the default trajectory, TVF-RISE) recorded on
    # the true plant: the identified plant's closed loop against Table 1's default plant
    from dataclasses import replace

    from hil.control import plan as planmod
    from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_TRACK
    from hil.robot.trajectory import Reference
    from hil.science import sim

    cfg = rigconfig.build(
        {
            "loop": {"mode": "lockstep"},
            "can": {"interface": "virtual", "channel": f"{vchannel}-pp"},
            "telemetry": {"enabled": False},
            "emulator": {"payload_kg": 0.15, "seed": 9, "plant": TRUE_PLANT, "robot": true_robot},
        }
    )
    out = runner.run_rig(cfg, out_dir=tmp_path, run_id="pp", log=lambda _s: None, install_signals=False)
    assert out.result.exit_code == 0
    rec = runlog.read_run(out.record_path)[0]
    ref = runner.reference_for(cfg)
    plan = planmod.build_plan(
        cfg.robot, ref, ref.q_d[0], 1e-3, settle_s=cfg.loop.settle_s, hold_s=cfg.loop.hold_s
    )
    z = np.zeros_like(plan.x_d)
    direct = Reference(np.arange(plan.n) * 1e-3, plan.x_d, z, z, plan.q_d, plan.qd_d, plan.qdd_d, 1e-3)

    def rmse_x(r):
        t = r[r["run_state"] == RUN_STATE_TRACK]
        return 1e3 * float(np.sqrt(np.mean(np.sum((t["x_d"] - t["x"]) ** 2, axis=1))))

    def closed_loop(params, plant):
        return sim.simulate(
            params, direct, make_controller("tvf_rise"), plant,
            sim_options=sim.SimOptions(torque_quantum_nm=0.01), run_state=plan.run_state,
        )  # fmt: skip

    recorded = rmse_x(rec)
    sensor = {k: TRUE_PLANT[k] for k in ("position_noise_counts", "velocity_noise_counts_s")}
    ident = closed_loop(res.params, replace(res.plant_options, **sensor, seed=1))
    nominal = closed_loop(TABLE1, PlantOptions())
    can = rec[np.isin(rec["run_state"], (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD))]
    track = can["run_state"] == RUN_STATE_TRACK

    def torque_rms(d):
        n = min(len(d), len(can))
        dt = d["tau_applied_nm"][:n][track[:n]] - can["tau_applied_nm"][:n][track[:n]]
        return float(np.sqrt(np.mean(dt**2)))

    assert abs(rmse_x(ident) - recorded) <= 0.05 * recorded  # the 5 %
    assert torque_rms(ident) < 0.05  # N m: what the identified twin gets wrong of the torque
    # Table 1 misses both by far (the check is not vacuous)
    assert abs(rmse_x(nominal) - recorded) > 0.10 * recorded
    assert torque_rms(nominal) > 0.2
