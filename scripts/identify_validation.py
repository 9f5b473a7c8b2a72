"""Validation of the plant identification (issue 18), with the figures of the note.

Ground truth: an emulated robot whose plant differs from Table 1: rod forearms, actuator inertia
+30 %, a 150 g payload, viscous 0.05 N m s/rad and Coulomb 0.1 N m per joint, a current-loop lag
of 0.5 ms, encoder noise (2 counts of position, 200 counts/s of velocity). Excitation: the
joint-space multisine of hil.robot.paths (0.2-3 Hz, 6 lines per joint, 0.2 rad, random phases),
tracked by TVF-RISE with the Table 2 gains. The identification is given Table 1 and the
default plant options (what a user's config says), never the truth.

A. Direct loop (hil.science.sim): 1, 2 and 4 runs of 22 s: estimate, 95 % interval, error
   against the truth and the tolerance, per parameter; the intervals as data is added.
B. Over CAN in lockstep (hil.rig.runner.run_rig, embedded emulator on a python-can virtual
   bus; the true robot given to the emulator as [emulator.robot]): 2 runs, the same table.
D. Over CAN in realtime (the 1 kHz loop on the wall clock, the emulator pumped in the loop's
   thread as configs/embedded.toml has it): 1 run, the same table (late cycles and stale
   samples are cut out of the equations by the identification).
C. Prediction: a held-out pick-and-place (the default trajectory, 2.5 G, 2 cycles) with
   TVF-RISE over CAN on the true plant is recorded; the direct loop then runs the same plan on
   the identified plant (B) and on Table 1's default plant: RMSE_x predicted against recorded,
   and the RMS of the torque difference over the tracking cycles.

    PYTHONPATH=. python scripts/identify_validation.py [--quick]

The last line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hil.data import runlog
from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_TRACK
from hil.robot.model import DeltaParams
from hil.robot.paths.multisine import Multisine, MultisineOptions
from hil.robot.plant import PlantOptions
from hil.science import identify as idf
from hil.science import sim

TABLE1 = DeltaParams()
TRUE_PARAMS = DeltaParams(actuator_inertia_kgm2=1.3 * 1.82e-3, payload_kg=0.15)
SENSOR = dict(position_noise_counts=2.0, velocity_noise_counts_s=200.0)
TRUE_PLANT = dict(forearm="rod", viscous_nms=0.05, coulomb_nm=0.1, current_loop_lag_s=5e-4, **SENSOR)
TRUTH = {
    "actuator_inertia_kgm2": 1.3 * 1.82e-3,
    "rear_arm_mass_kg": 0.22,
    "forearm_mass_kg": 0.084,
    "payload_kg": 0.15,
    "current_loop_lag_s": 5e-4,
    **{f"viscous_nms_{j}": 0.05 for j in range(3)},
    **{f"coulomb_nm_{j}": 0.1 for j in range(3)},
    **{f"offset_nm_{j}": 0.0 for j in range(3)},
}
TOLERANCE = {  # the same as tests/hil/test_identify.py
    "actuator_inertia_kgm2": 0.05 * 2.366e-3,
    "rear_arm_mass_kg": 0.03 * 0.22,
    "forearm_mass_kg": 0.03 * 0.084,
    "payload_kg": 0.003,
    "current_loop_lag_s": 25e-6,
    **{f"viscous_nms_{j}": 0.0025 for j in range(3)},
    **{f"coulomb_nm_{j}": 0.002 for j in range(3)},
    **{f"offset_nm_{j}": 0.005 for j in range(3)},
}
MULTISINE = dict(
    f_min_hz=0.2, f_max_hz=3.0, amplitude_rad=0.2, lines_per_joint=6, period_s=10.0, phases="random"
)
QUANTUM_NM = 0.01  # the wire: per mille of the drives' rated torque 0x6076 = 10 N m


def make_controller(kind: str = "tvf_rise"):
    """The one place this script builds a control law (the law API is being reworked)."""
    from hil.control.laws import make_law

    return make_law(kind)


def direct_excitation(seed: int, periods: int) -> np.ndarray:
    ref = Multisine(TABLE1, MultisineOptions(**MULTISINE, periods=periods, seed=seed)).tabulate(1e-3)
    ref, states = sim.hold_then(ref, 0.5)
    return sim.simulate(
        TRUE_PARAMS, ref, make_controller(), PlantOptions(**TRUE_PLANT, seed=seed), run_state=states
    )


def can_config(channel: str, trajectory: dict, seed: int, mode: str = "lockstep"):
    from hil.config import as_jsonable
    from hil.rig import rigconfig

    table = {
        "loop": {"mode": mode},
        "can": {"interface": "virtual", "channel": channel},
        "telemetry": {"enabled": False},
        "controller": {"kind": "tvf_rise"},
        "trajectory": trajectory,
        "emulator": {
            "payload_kg": 0.15,
            "seed": seed,
            "plant": TRUE_PLANT,
            "robot": as_jsonable(TRUE_PARAMS),
        },
    }
    if mode == "realtime":  # as configs/embedded.toml: a shared torque frame, a tolerant SYNC watchdog
        table["drives"] = {"layout": "shared_torque"}
        table["emulator"]["drive"] = {"sync_timeout_cycles": 50}
    return rigconfig.build(table)


def run_can(cfg, out: Path, run_id: str) -> tuple[np.ndarray, Path]:
    """One run on the embedded emulator, the true robot ([emulator.robot] of the config)."""
    from hil.rig import runner

    outcome = runner.run_rig(cfg, out_dir=out, run_id=run_id, log=lambda _s: None, install_signals=False)
    if outcome.result.exit_code != 0:
        raise SystemExit(f"{run_id}: {outcome.result.end_reason}")
    rec, _meta = runlog.read_run(outcome.record_path)
    return rec, outcome.record_path


def table(res: idf.Identification, title: str) -> tuple[list[str], dict]:
    lines = [f"## {title}", "", f"forearm: {res.forearm}; condition number {res.condition_number:.4g}; "
             f"residual RMS [N m] {', '.join(f'{x:.4g}' for x in res.residual_rms_nm)}", "",
             "| parameter | truth | estimate | 95 % interval | error | tolerance | truth inside |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    figs = {}
    for name, truth in TRUTH.items():
        e = res.parameters.get(name)
        if e is None or e["value"] is None:
            lines.append(f"| {name} | {truth:.5g} | not identified | | | {TOLERANCE[name]:.3g} | |")
            figs[name] = None
            continue
        lo, hi = e["ci95"]
        err = e["value"] - truth
        ok = lo <= truth <= hi
        lines.append(
            f"| {name} | {truth:.5g} | {e['value']:.5g} | [{lo:.5g}, {hi:.5g}] | {err:+.3g} | "
            f"{TOLERANCE[name]:.3g} | {'yes' if ok else 'NO'} |"
        )
        figs[name] = {"value": e["value"], "ci95": [lo, hi], "error": err, "inside": ok,
                      "within_tolerance": abs(err) <= TOLERANCE[name]}  # fmt: skip
    return lines, figs


def rmse_x_mm(rec: np.ndarray) -> float:
    track = rec[rec["run_state"] == RUN_STATE_TRACK]
    return float(1e3 * np.sqrt(np.mean(np.sum((track["x_d"] - track["x"]) ** 2, axis=1))))


def predict(cfg, can_rec: np.ndarray, params: DeltaParams, plant: PlantOptions) -> np.ndarray:
    """The direct loop on the plan of the recorded pick-and-place (as test_can_equals_direct)."""
    from hil.control import plan as planmod
    from hil.rig import runner
    from hil.robot.trajectory import Reference

    ref = runner.reference_for(cfg)
    lp = cfg.loop
    plan = planmod.build_plan(cfg.robot, ref, ref.q_d[0], lp.period_s, settle_s=lp.settle_s, hold_s=lp.hold_s)
    z = np.zeros_like(plan.x_d)
    direct_ref = Reference(t=np.arange(plan.n) * lp.period_s, x_d=plan.x_d, xd_d=z, xdd_d=z, q_d=plan.q_d,
                           qd_d=plan.qd_d, qdd_d=plan.qdd_d, dt_s=lp.period_s)  # fmt: skip
    return sim.simulate(
        params, direct_ref, make_controller(), plant,
        sim_options=sim.SimOptions(torque_quantum_nm=QUANTUM_NM), run_state=plan.run_state,
    )  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer, shorter runs")
    args = ap.parse_args()
    out_lines: list[str] = ["# Identification: validation figures", ""]
    figures: dict = {}
    periods = 1 if args.quick else 2
    # A. direct loop
    t0 = time.perf_counter()
    seeds = (21, 22) if args.quick else (21, 22, 23, 24)
    runs = [idf.Run(direct_excitation(s, periods), 1e-3, f"direct-{s}") for s in seeds]
    widths = {}
    for n in sorted({1, 2, len(runs)}):
        t = time.perf_counter()
        res = idf.identify(runs[:n], TABLE1, PlantOptions())
        dt = time.perf_counter() - t
        lines, figs = table(
            res, f"A. direct loop, {n} run(s) of {periods * 10 + 2} s (identified in {dt:.2f} s)"
        )
        out_lines += [*lines, ""]
        figures[f"direct_{n}"] = figs
        widths[n] = {k: (v["ci95"][1] - v["ci95"][0]) if v else None for k, v in figs.items()}
    ns = sorted(widths)
    out_lines += ["Interval width as data is added (relative to 1 run):", ""]
    for k in TRUTH:
        if widths[1][k]:
            out_lines.append(
                f"- {k}: " + ", ".join(f"{n} runs {widths[n][k] / widths[1][k]:.2f}" for n in ns)
            )
    out_lines.append("")
    print(f"A done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    # B. over CAN in lockstep
    tmp = Path(tempfile.mkdtemp(prefix="identify-validation-"))
    can_runs = []
    for i, s in enumerate((31, 32)[: 1 if args.quick else 2]):
        traj = {"kind": "multisine", "multisine": {**MULTISINE, "periods": periods, "seed": s}}
        rec, path = run_can(can_config(f"idval-{s}", traj, s), tmp, f"excite-{i}")
        can_runs.append(idf.Run(rec, 1e-3, path.name))
    t = time.perf_counter()
    res_can = idf.identify(can_runs, TABLE1, PlantOptions())
    dt = time.perf_counter() - t
    lines, figs = table(
        res_can, f"B. over CAN in lockstep, {len(can_runs)} run(s) (identified in {dt:.2f} s)"
    )
    out_lines += [*lines, ""]
    figures["can"] = figs
    print("B done", file=sys.stderr)
    # C. prediction of a held-out pick-and-place
    cfg_pp = can_config("idval-pp", {}, 41)
    rec_pp, _ = run_can(cfg_pp, tmp, "pick-and-place")
    recorded = rmse_x_mm(rec_pp)
    ident_plant = replace(res_can.plant_options, **SENSOR, seed=42)
    cases = {
        "identified": (res_can.params, ident_plant),
        "table1_default": (TABLE1, PlantOptions()),
    }
    track = rec_pp["run_state"] == RUN_STATE_TRACK
    ctl = np.isin(rec_pp["run_state"], (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD))
    can_ctl = rec_pp[ctl]
    out_lines += ["## C. prediction of a held-out pick-and-place (TVF-RISE, 2.5 G, 2 cycles)", "",
                  f"recorded over CAN on the true plant: RMSE_x {recorded:.4f} mm", "",
                  "| plant | predicted RMSE_x [mm] | error | torque RMS difference [N m] (track) |",
                  "|---|---|---|---|"]  # fmt: skip
    pred_figs = {"recorded_rmse_x_mm": recorded}
    for name, (p, po) in cases.items():
        d = predict(cfg_pp, rec_pp, p, po)
        pr = rmse_x_mm(d)
        n = min(len(d), len(can_ctl))
        dtau = d["tau_applied_nm"][:n][track[ctl][:n]] - can_ctl["tau_applied_nm"][:n][track[ctl][:n]]
        trms = float(np.sqrt(np.mean(dtau**2)))
        err = 100.0 * (pr - recorded) / recorded
        out_lines.append(f"| {name} | {pr:.4f} | {err:+.2f} % | {trms:.4f} |")
        pred_figs[name] = {"rmse_x_mm": pr, "error_pct": err, "torque_rms_nm": trms}
    figures["prediction"] = pred_figs
    # D. over CAN in realtime
    traj = {"kind": "multisine", "multisine": {**MULTISINE, "periods": periods, "seed": 51}}
    rec_rt, path_rt = run_can(can_config("idval-rt", traj, 51, mode="realtime"), tmp, "excite-rt")
    missed = int(np.count_nonzero(rec_rt["missed"]))
    res_rt = idf.identify([idf.Run(rec_rt, 1e-3, path_rt.name)], TABLE1, PlantOptions())
    lines, figs = table(
        res_rt, f"D. over CAN in realtime, 1 run ({len(rec_rt)} cycles, {missed} missed deadlines)"
    )
    out_lines += ["", *lines, ""]
    figures["realtime"] = {**figs, "missed": missed, "cycles": len(rec_rt)}
    print("\n".join(out_lines))
    print(json.dumps(figures, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
