"""The paper's experiments (section 5) on the simulated robot, through the direct closed loop.

Scenario 1 (nominal: no payload, 2.5 G), scenario 2 (225 g payload, 7.5 G) and the sweep of
section 5.7 (2.5, 5, 7.5, 10 G, with and without the payload), both controllers with the
Table 2 gains. Two further sets of runs look into the result:

- an ablation: the Table 2 TVF-RISE differs from the Table 2 RISE in its nonlinear gains
  *and* in alpha1 (450 vs 360) and beta (2 vs 1.5). RISE with the TVF-RISE's alpha1 and beta
  (which is the TVF-RISE with eps1 = eps2 = 1), and the TVF-RISE with only one of its two
  gains nonlinear, separate the contributions;
- a sensitivity check: the two scenarios again with friction and measurement noise
  ("realistic" plant effects) and with 2/3 of the forearm mass at the elbow (Codourey).

Every run: the robot starts at rest on the first point of the path, the controller holds it
there for `hold_s` (the integral terms take up gravity), then the pick-and-place starts. The
indices (eq. 43-45) cover the pick-and-place part only (run_state TRACK), which is "the whole
trajectory" of section 5.2. The measurement noise of a run is seeded from the experiment
seed and its operating point only, so both controllers meet the same noise (common random
numbers) and the results do not depend on how runs are spread over processes.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

__all__ = [
    "PLANT_EFFECTS",
    "SCENARIOS",
    "ExperimentError",
    "ExperimentOptions",
    "RunSpec",
    "plan_runs",
    "plant_options_for",
    "run_one",
    "run_paper",
    "write_outputs",
]

# name -> (accel_g, payload_kg); payload None means "the experiment's payload".
SCENARIOS: dict[str, tuple[float, float | None]] = {
    "nominal": (2.5, 0.0),
    "payload_high_speed": (7.5, None),
}

# Plant effects presets (PlantOptions fields). The paper reports none of these for its robot:
# the values are ASSUMED, illustrative orders of magnitude for a direct-drive Delta.
PLANT_EFFECTS: dict[str, dict[str, float]] = {
    "ideal": {},
    "friction": {"viscous_nms": 0.02, "coulomb_nm": 0.1},
    "noise": {"position_noise_counts": 2.0, "velocity_noise_counts_s": 1000.0},
    "realistic": {
        "viscous_nms": 0.02,
        "coulomb_nm": 0.1,
        "position_noise_counts": 2.0,
        "velocity_noise_counts_s": 1000.0,
    },
}

# Ablation variants: (label, controller kind, gain overrides).
ABLATION: list[tuple[str, str, dict[str, float]]] = [
    ("RISE, Table 2", "rise", {}),
    (
        "RISE with alpha1 = 450, beta = 2 (= TVF-RISE, eps1 = eps2 = 1)",
        "tvf_rise",
        {"eps1": 1.0, "eps2": 1.0},
    ),
    ("TVF-RISE, only K_s(.) nonlinear (eps2 = 1)", "tvf_rise", {"eps2": 1.0}),
    ("TVF-RISE, only alpha_2(.) nonlinear (eps1 = 1)", "tvf_rise", {"eps1": 1.0}),
    ("TVF-RISE, Table 2", "tvf_rise", {}),
]

CONTROLLERS = ("rise", "tvf_rise")


class ExperimentError(ValueError):
    """Bad experiment options."""


def _opt(default: Any, lo: float, hi: float, help_: str) -> Any:
    return field(default=default, metadata={"range": (lo, hi), "help": help_})


@dataclass(frozen=True)
class ExperimentOptions:
    accels_g: tuple[float, ...] = field(
        default=(2.5, 5.0, 7.5, 10.0), metadata={"range": (0.1, 20.0), "help": "sweep accelerations [G]"}
    )
    payload_kg: float = _opt(0.225, 0.0, 5.0, "payload of scenario 2 and of the sweep [kg]")
    cycles: int = _opt(2, 1, 100, "pick-and-place cycles per run")
    dwell_s: float = _opt(0.10, 0.0, 10.0, "dwell at each end of the path [s]")
    length_m: float = _opt(0.20, 0.01, 1.0, "length of the semi-ellipse [m]")
    height_m: float = _opt(0.05, 0.0, 0.5, "height of the semi-ellipse [m]")
    z_m: float = _opt(-0.40, -1.0, -0.05, "height of the path ends [m]")
    hold_s: float = _opt(0.5, 0.0, 10.0, "hold at the start point before tracking [s]")
    dt_s: float = _opt(1e-3, 1e-4, 1e-2, "control period [s]")
    plant_effects: str = field(
        default="ideal", metadata={"choices": tuple(PLANT_EFFECTS), "help": "plant effects preset"}
    )
    viscous_nms: float | None = _opt(None, 0.0, 100.0, "viscous friction [N m s/rad] (overrides preset)")
    coulomb_nm: float | None = _opt(None, 0.0, 100.0, "Coulomb friction [N m] (overrides preset)")
    position_noise_counts: float | None = _opt(None, 0.0, 1e6, "position noise std [counts]")
    velocity_noise_counts_s: float | None = _opt(None, 0.0, 1e9, "velocity noise std [counts/s]")
    forearm_elbow_share: float = _opt(0.5, 0.0, 1.0, "forearm mass share lumped at the elbow")
    torque_quantum_nm: float = _opt(0.0, 0.0, 10.0, "wire torque quantum [N m]; 0: none")
    seed: int = _opt(0, 0, 2**32 - 1, "experiment seed (measurement noise)")
    workers: int = _opt(2, 1, 64, "processes")
    ablation: bool = field(default=True, metadata={"help": "run the ablation of the TVF-RISE gains"})
    sensitivity: bool = field(default=True, metadata={"help": "run the sensitivity checks"})

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "plant_effects":
                if v not in PLANT_EFFECTS:
                    raise ExperimentError(f"plant_effects = {v!r}; choose one of {sorted(PLANT_EFFECTS)}")
                continue
            if f.name in ("ablation", "sensitivity"):
                if not isinstance(v, bool):
                    raise ExperimentError(f"{f.name} must be true or false, got {v!r}")
                continue
            if v is None and f.default is None:
                continue
            lo, hi = f.metadata["range"]
            vals = v if f.name == "accels_g" else (v,)
            if f.name == "accels_g" and (not isinstance(v, tuple) or not v):
                raise ExperimentError(f"accels_g must be a non-empty tuple of numbers, got {v!r}")
            for x in vals:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise ExperimentError(f"{f.name} must be a finite number, got {x!r}")
                if f.type in ("int", int) and not isinstance(x, int):
                    raise ExperimentError(f"{f.name} must be an integer, got {x!r}")
                if not lo <= x <= hi:
                    raise ExperimentError(f"{f.name} = {x!r} is outside [{lo}, {hi}]")
        if len(set(self.accels_g)) != len(self.accels_g):
            raise ExperimentError(f"accels_g has duplicates: {self.accels_g}")


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run."""

    group: str  # "main", "ablation", "sensitivity:<name>"
    controller: str
    accel_g: float
    payload_kg: float
    gains: tuple[tuple[str, float], ...] = ()
    label: str = ""
    keep_record: bool = False
    plant_effects: str | None = None  # None: the experiment's
    forearm_elbow_share: float | None = None  # None: the experiment's
    hold_s: float | None = None  # None: the experiment's


def plant_options_for(opts: ExperimentOptions, effects: str | None, seed: int):
    """PlantOptions from the preset, the explicit overrides and the run's noise seed."""
    from hil.robot.plant import PlantOptions

    name = opts.plant_effects if effects is None else effects
    kw: dict[str, Any] = dict(PLANT_EFFECTS[name])
    if effects is None:  # explicit overrides apply to the main runs' preset only
        for key in ("viscous_nms", "coulomb_nm", "position_noise_counts", "velocity_noise_counts_s"):
            v = getattr(opts, key)
            if v is not None:
                kw[key] = float(v)
    return PlantOptions(period_s=opts.dt_s, seed=seed, **kw)


def _noise_seed(base: int, accel_g: float, payload_kg: float) -> int:
    """Seed of the measurement noise of an operating point (same for both controllers)."""
    ss = np.random.SeedSequence(entropy=base, spawn_key=(round(accel_g * 1000), round(payload_kg * 1e6)))
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def plan_runs(opts: ExperimentOptions) -> list[RunSpec]:
    """Every run of the experiment, in a fixed order."""
    runs: list[RunSpec] = []
    points: list[tuple[float, float]] = []
    scen_points = {name: (a, opts.payload_kg if p is None else p) for name, (a, p) in SCENARIOS.items()}
    for a in opts.accels_g:
        for p in (0.0, opts.payload_kg):
            if (a, p) not in points:
                points.append((a, p))
    for pt in scen_points.values():
        if pt not in points:
            points.append(pt)
    keep = set(scen_points.values())
    for a, p in points:
        for c in CONTROLLERS:
            runs.append(RunSpec("main", c, a, p, keep_record=(a, p) in keep))
    if opts.ablation:
        for name, (a, p) in scen_points.items():
            for label, kind, gains in ABLATION[1:-1]:  # the two ends are main runs
                runs.append(
                    RunSpec("ablation", kind, a, p, tuple(sorted(gains.items())), label=f"{name}|{label}")
                )
    if opts.sensitivity:
        for name, (a, p) in scen_points.items():
            for c in CONTROLLERS:
                if opts.plant_effects != "realistic":
                    runs.append(
                        RunSpec("sensitivity:realistic", c, a, p, label=name, plant_effects="realistic")
                    )
                share = 2.0 / 3.0 if opts.forearm_elbow_share != 2.0 / 3.0 else 0.5
                runs.append(
                    RunSpec(
                        f"sensitivity:elbow_share={share:.3g}", c, a, p, label=name, forearm_elbow_share=share
                    )
                )
                if opts.hold_s > 0:
                    runs.append(RunSpec("sensitivity:hold_s=0", c, a, p, label=name, hold_s=0.0))
    return runs


def run_one(spec: RunSpec, opts: ExperimentOptions) -> dict[str, Any]:
    """One run: its indices and diagnostics, and its record if `spec.keep_record`."""
    from hil.control.laws import make_law
    from hil.data import metrics
    from hil.data.record import RUN_STATE_TRACK, diag_field, named
    from hil.robot.model import DeltaParams
    from hil.robot.trajectory import PickAndPlace
    from hil.science import sim

    share = opts.forearm_elbow_share if spec.forearm_elbow_share is None else spec.forearm_elbow_share
    params = DeltaParams(payload_kg=spec.payload_kg, forearm_elbow_share=share)
    traj = PickAndPlace(
        params,
        spec.accel_g,
        length_m=opts.length_m,
        height_m=opts.height_m,
        z_m=opts.z_m,
        dwell_s=opts.dwell_s,
        cycles=opts.cycles,
    )
    hold_s = opts.hold_s if spec.hold_s is None else spec.hold_s
    ref, states = sim.hold_then(traj.tabulate(opts.dt_s), hold_s)
    ctl = make_law(spec.controller, dict(spec.gains))
    po = plant_options_for(opts, spec.plant_effects, _noise_seed(opts.seed, spec.accel_g, spec.payload_kg))
    so = sim.SimOptions(torque_quantum_nm=opts.torque_quantum_nm)
    out: dict[str, Any] = {"spec": spec, "peak_speed_mps": traj.peak_speed_mps, "error": None}
    try:
        rec = sim.simulate(params, ref, ctl, po, sim_options=so, run_state=states)
    except sim.SimError as exc:
        rec = exc.record
        out["error"] = str(exc)
    track = rec[rec["run_state"] == RUN_STATE_TRACK]
    n = int(track.shape[0])
    out["n_samples"] = n
    out["track_duration_s"] = n * opts.dt_s
    out["torque_limit_nm"] = params.torque_limit_nm
    if out["error"] is None and n > 0:
        out["rmse_x_mm"] = metrics.rmse_x_mm(track["e_x"])
        out["rmse_j_deg"] = metrics.rmse_j_deg(track["e1"])
        out["energy_nm"] = metrics.energy_nm(track["tau_applied_nm"])
        out["peak_error_mm"] = metrics.peak_error_mm(track["e_x"])
        out["saturated_fraction"] = metrics.saturated_fraction(track["tau_cmd_nm"], params.torque_limit_nm)
        out["energy_per_s_nm"] = metrics.energy_per_s_nm(track["tau_applied_nm"], opts.dt_s)
        # The RISE laws' diagnostics, by the names they declare (the paper's Figs 9-10, 13-14).
        names = set(ctl.diagnostic_names())
        d = {n: diag_field(track, ctl.diagnostics, n) for n in ("gain_ks", "gain_alpha", "e2", "int_e2")
             if n in names}  # fmt: skip
        if "gain_ks" in d and "gain_alpha" in d:
            out["mean_gain_ks"] = float(d["gain_ks"].mean())
            out["mean_gain_alpha"] = float(d["gain_alpha"].mean())
        g = ctl.gains
        if "e2" in d and "int_e2" in d and hasattr(g, "delta1") and hasattr(g, "delta2"):
            out["deadzone_e2_fraction"] = float(np.mean(np.abs(d["e2"]) <= g.delta1))
            out["deadzone_int_e2_fraction"] = float(np.mean(np.abs(d["int_e2"]) <= g.delta2))
            out["int_e2_range"] = [float(d["int_e2"].min()), float(d["int_e2"].max())]
        if "e2" in d:
            out["median_abs_e2"] = float(np.median(np.abs(d["e2"])))
    else:
        for k in ("rmse_x_mm", "rmse_j_deg", "energy_nm", "peak_error_mm", "saturated_fraction"):
            out[k] = None
    if spec.keep_record:
        out["record"] = named(rec, ctl.diagnostics)  # diagnostics by name: diag_gain_ks, ...
    return out


# ---- parallel execution -------------------------------------------------------------------

_WORK_OPTS: ExperimentOptions | None = None


def _worker_init(opts: ExperimentOptions) -> None:
    global _WORK_OPTS
    _WORK_OPTS = opts
    from hil.science import sim

    sim.warmup()  # loads the cached kernels; a no-op cost when forked from a warm parent


def _worker_run(item: tuple[int, RunSpec]) -> tuple[int, dict[str, Any]]:
    i, spec = item
    assert _WORK_OPTS is not None
    return i, run_one(spec, _WORK_OPTS)


def _execute(
    runs: Sequence[RunSpec], opts: ExperimentOptions, progress: Callable[[int], None] | None
) -> list[dict[str, Any]]:
    """Run every spec, on `opts.workers` processes; results in the order of `runs`."""
    from hil.science import sim

    sim.warmup()  # compile once in the parent: forked workers inherit it
    results: list[dict[str, Any] | None] = [None] * len(runs)
    workers = max(1, min(opts.workers, len(runs), os.cpu_count() or 1))
    items = list(enumerate(runs))
    if workers == 1:
        for i, spec in items:
            results[i] = run_one(spec, opts)
            if progress:
                progress(1)
    else:
        import multiprocessing as mp

        # forkserver, not fork: a process with threads (Zenoh, python-can notifiers, a test
        # runner's leftovers) can fork a worker while one of its locks is held, and that
        # worker then blocks forever (seen: the interpreter hung at exit joining it). The
        # server is a fresh interpreter that loads the numba kernels once (preload).
        if "forkserver" in mp.get_all_start_methods():
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["hil.science.sim", "hil.science.experiments"])
        else:
            ctx = mp.get_context("spawn")
        # Longest runs first (low accelerations last longer) so the two cores finish together.
        order = sorted(items, key=lambda it: it[1].accel_g)
        with ctx.Pool(workers, initializer=_worker_init, initargs=(opts,)) as pool:
            for i, res in pool.imap_unordered(_worker_run, order, chunksize=1):
                results[i] = res
                if progress:
                    progress(1)
    return [r for r in results if r is not None]


# ---- results document ---------------------------------------------------------------------

_INDICES = ("rmse_x_mm", "rmse_j_deg", "energy_nm", "peak_error_mm", "saturated_fraction")


def _improvement(rise: dict[str, Any], tvf: dict[str, Any]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k in ("rmse_x_mm", "rmse_j_deg", "energy_nm", "peak_error_mm"):
        a, b = rise.get(k), tvf.get(k)
        out[k] = None if a is None or b is None or a == 0 else 100.0 * (a - b) / a
    return out


def _assumptions(opts: ExperimentOptions, peak_speeds: dict[float, float]) -> list[str]:
    from hil.robot.model import DeltaParams
    from hil.robot.plant import PlantOptions

    p = DeltaParams(forearm_elbow_share=opts.forearm_elbow_share)
    po = plant_options_for(opts, None, 0)
    d = PlantOptions()
    speeds = ", ".join(f"{a:g} G: {v:.2f} m/s" for a, v in sorted(peak_speeds.items()))
    eff = ", ".join(
        f"{k} = {getattr(po, k)}"
        for k in ("viscous_nms", "coulomb_nm", "position_noise_counts", "velocity_noise_counts_s")
    )
    return [
        "Geometry: Table 1 of the paper (rear arm 0.240 m / 0.22 kg, forearm 0.480 m / 0.084 kg, "
        "actuator inertia 1.82e-3 kg m2, plate 0.305 kg, 23 N m per motor). NOT in the paper, "
        f"assumed: base radius R = {p.base_radius_m} m, plate radius r = {p.plate_radius_m} m, "
        f"{opts.forearm_elbow_share:.3g} of each forearm's mass lumped at the elbow (the rest at the plate), "
        "rear arms as uniform rods, payload a point mass at the plate centre.",
        "Dynamics: lumped-mass rigid-body model (virtual work, eq. 41); no joint elasticity, no "
        "backlash, no motor electrical dynamics, no cable or bearing effects.",
        f"Trajectory: semi-ellipse in the x-z plane, {opts.length_m} m long and {opts.height_m} m "
        f"high, ends at z = {opts.z_m} m; go, dwell {opts.dwell_s} s, return, dwell; "
        f"{opts.cycles} cycle(s) per run; "
        "9th-degree time law (C4, Assumption 3) scaled so that the peak Cartesian acceleration is "
        f"the requested value (1 G = 9.80665 m/s2). Resulting peak speeds: {speeds} "
        "(the paper quotes 1.5 m/s at 2.5 G and 2.0 m/s at 7.5 G: its path and time law are not "
        "given, and with a time-scaled path the speed grows as the square root of the "
        "acceleration, so no single path matches both of its figures).",
        f"Start: at rest on the first point of the path, held for {opts.hold_s} s by the controller "
        "(u(0) = 0, the integrals take up gravity); the indices cover the pick-and-place part only.",
        f"Plant effects: preset '{opts.plant_effects}' ({eff}); torque saturation at 23 N m; encoder "
        f"{po.encoder_counts_per_rev} counts/rev, velocity reported in whole counts/s; RK4 with "
        f"{po.substeps} steps per {po.period_s * 1e3:g} ms period. Friction and noise values are "
        "assumed orders of magnitude (the paper gives none). PlantOptions defaults: viscous "
        f"{d.viscous_nms}, Coulomb {d.coulomb_nm}, noise {d.position_noise_counts} counts / "
        f"{d.velocity_noise_counts_s} counts/s.",
        f"Timing: control period {opts.dt_s * 1e3:g} ms; the CiA 402 synchronous pattern: the torque "
        "computed from the sample of t_k is applied by the drives from SYNC k+1 over one period "
        "(one period of transport delay plus the zero-order hold); "
        + (
            "no wire quantisation of the torque."
            if opts.torque_quantum_nm == 0
            else f"torque rounded to {opts.torque_quantum_nm} N m on the wire."
        ),
        "Controllers: eq. 9 and eq. 18-19 in joint space on e1 = q_d - q (eq. 42), e1dot from the "
        "measured velocity, integrals by the trapezoidal rule at the control period, Table 2 gains; "
        "no model compensation.",
        f"Measurement noise seeded per operating point from seed {opts.seed}: both controllers meet "
        "the same noise.",
    ]


def _scenario_finding(title: str, s: dict[str, Any], pe: dict[str, float]) -> str:
    imp = s["improvement_pct"]
    ahead = imp["rmse_x_mm"] > 0 and imp["rmse_j_deg"] > 0
    r, t = s["rise"]["rmse_x_mm"], s["tvf_rise"]["rmse_x_mm"]
    txt = (
        f"{title}: TVF-RISE is {'ahead of' if ahead else 'NOT ahead of'} RISE: "
        f"RMSE_x {r:.4g} -> {t:.4g} mm ({imp['rmse_x_mm']:+.1f} %, paper {pe['rmse_x_mm']:+.1f} %), "
        f"RMSE_J {imp['rmse_j_deg']:+.1f} % (paper {pe['rmse_j_deg']:+.1f} %), "
        f"E_Γ {imp['energy_nm']:+.1f} %"
    )
    if "energy_nm" in pe:
        txt += f" (paper {pe['energy_nm']:+.1f} %; positive = TVF-RISE uses less)"
    return txt + "."


def _ablation_finding(name: str, rows: list[dict[str, Any]]) -> str | None:
    by = {r["label"]: r for r in rows}
    base, eq1, full = by.get(ABLATION[0][0]), by.get(ABLATION[1][0]), by.get(ABLATION[-1][0])
    if not (base and eq1 and full) or None in (base["rmse_x_mm"], eq1["rmse_x_mm"], full["rmse_x_mm"]):
        return None
    b, m, f = base["rmse_x_mm"], eq1["rmse_x_mm"], full["rmse_x_mm"]
    # Improvements as in the report's tables: positive = a lower RMSE_x (the sign the ablation
    # table's "vs RISE" column uses; the finding once gave the raw change, -20.9 % where the
    # table said +20.9 %).
    imp_lin = 100 * (b - m) / b  # RISE -> RISE with alpha1 = 450, beta = 2
    imp_nl = 100 * (m - f) / m  # from there -> the Table 2 TVF-RISE
    imp_full = 100 * (b - f) / b  # RISE -> TVF-RISE: the table's last row
    verdict = (
        "Here the nonlinear gains of eq. 19 carry most of the advantage."
        if imp_nl > 0 and abs(imp_nl) > abs(imp_lin)
        else "In this simulation the TVF-RISE advantage comes from its larger alpha1 (and beta), "
        "not from the nonlinear gains of eq. 19."
    )
    return (
        f"Ablation, {name} (improvement in RMSE_x, positive = lower error, as in the table): RISE "
        f"with alpha1 = 450 and beta = 2 improves on RISE by {imp_lin:+.1f} % ({b:.4g} -> {m:.4g} mm); "
        f"making the gains nonlinear on top (eps1 = 0.65, eps2 = 1.45) improves on that by "
        f"{imp_nl:+.1f} % (-> {f:.4g} mm; {imp_full:+.1f} % vs RISE). {verdict}"
    )


def _sweep_finding(doc: dict[str, Any]) -> str | None:
    sweep = doc.get("sweep", [])
    limit = doc["meta"]["torque_limit_nm"]
    sat = {
        (e["accel_g"], e["payload_kg"], e["controller"]): e["saturated_fraction"]
        for e in doc["meta"]["sweep_extra"]
    }
    keyed = {(r["accel_g"], r["payload_kg"], r["controller"]): r for r in sweep}
    imp: dict[tuple[float, float], float] = {}
    for a, p in sorted({(r["accel_g"], r["payload_kg"]) for r in sweep}):
        r, t = keyed.get((a, p, "rise")), keyed.get((a, p, "tvf_rise"))
        if r and t and r["rmse_x_mm"] is not None and t["rmse_x_mm"] is not None:
            imp[(a, p)] = 100 * (r["rmse_x_mm"] - t["rmse_x_mm"]) / r["rmse_x_mm"]
    if not imp:
        return None
    behind = [pt for pt, v in imp.items() if v <= 0]
    txt = f"Sweep: TVF-RISE has the lower RMSE_x at {len(imp) - len(behind)} of {len(imp)} operating points"
    if behind:
        descr = []
        for a, p in behind:
            d = (
                f"{a:g} G / {p * 1e3:g} g (RMSE_x {keyed[(a, p, 'rise')]['rmse_x_mm']:.3g} mm RISE, "
                f"{keyed[(a, p, 'tvf_rise')]['rmse_x_mm']:.3g} mm TVF-RISE"
            )
            sr, st = sat.get((a, p, "rise")), sat.get((a, p, "tvf_rise"))
            if sr is not None and st is not None:
                d += (
                    f"; the torque command exceeds the {limit:g} N m limit in {100 * sr:.0f} % (RISE) "
                    f"and {100 * st:.0f} % (TVF-RISE) of the cycles"
                )
            descr.append(d + ")")
        txt += "; it is behind at " + ", ".join(descr)
        if any((sat.get((a, p, "tvf_rise")) or 0) > 0.01 for a, p in behind):
            txt += (
                ". There the robot cannot follow the path within its torque limit; both laws keep "
                "integrating while saturated (the paper gives neither anti-windup), and the stiffer "
                "TVF-RISE winds up further"
            )
    per_payload = []
    for pk in sorted({p for _, p in imp}):
        cells = [f"{a:g} G {v:+.1f} %" for (a, p), v in imp.items() if p == pk]
        per_payload.append(f"{'no payload' if pk == 0 else f'{pk * 1e3:g} g'}: " + ", ".join(cells))
    txt += (
        ". RMSE_x improvement by acceleration, " + "; ".join(per_payload) + " (the paper, Figs 15-16: "
        "it shrinks as the acceleration grows without payload, and is large at every acceleration "
        "with the payload)"
    )
    return txt + "."


def _findings(doc: dict[str, Any]) -> list[str]:
    """Plain statements computed from the results (the report's 'Findings')."""
    from hil.science.report import PAPER

    out: list[str] = []
    for name, title in (
        ("nominal", "Scenario 1 (nominal)"),
        ("payload_high_speed", "Scenario 2 (payload, 7.5 G)"),
    ):
        s = doc["scenarios"][name]
        if s["improvement_pct"]["rmse_x_mm"] is None:
            out.append(f"{title}: a run failed, no comparison ({doc['meta']['errors']}).")
        else:
            out.append(_scenario_finding(title, s, PAPER[name]["improvement_pct"]))
    for name, rows in doc.get("ablation", {}).items():
        f = _ablation_finding(name, rows)
        if f:
            out.append(f)
    f = _sweep_finding(doc)
    if f:
        out.append(f)
    diag = doc["meta"].get("tvf_diagnostics", {})
    if diag:
        parts = []
        for name, d in diag.items():
            lo, hi = d["int_e2_range"]
            parts.append(
                f"{name}: mean K_s+1 = {d['mean_gain_ks']:.3f} (RISE {d['rise_gain_ks']:.3f}), "
                f"|e2| <= delta1 in {100 * d['deadzone_e2_fraction']:.0f} % of the samples, "
                f"median |e2| = {d['median_abs_e2']:.3g} rad/s, mean (k_s0+1) alpha2 = "
                f"{d['mean_gain_alpha']:.3f} (RISE {d['rise_gain_alpha']:.3f}), "
                f"∫e2 in [{lo:.3g}, {hi:.3g}] rad"
            )
        small_int = all(
            max(abs(d["int_e2_range"][0]), abs(d["int_e2_range"][1])) < 1.0 for d in diag.values()
        )
        alpha_txt = (
            "with eps2 > 1 and |∫e2| below 1 rad throughout, alpha_2(.) stays below alpha_20, a weaker "
            "integral action than the RISE's. "
            if small_int
            else "with eps2 > 1, alpha_2(.) exceeds alpha_20 only where |∫e2| > 1 rad. "
        )
        out.append(
            "The gains of eq. 19 during the runs: with eps1 < 1, K_s(.) falls as |e2| grows, so at "
            "high speed the TVF-RISE loses the extra proportional gain it has near zero error; "
            + alpha_txt
            + "; ".join(parts)
            + "."
        )
    return out


def _sweep_rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for r in results:
        s: RunSpec = r["spec"]
        if s.group != "main" or not r.get("in_sweep", True):
            continue
        row = {
            "accel_g": s.accel_g,
            "payload_kg": s.payload_kg,
            "controller": s.controller,
            "rmse_x_mm": r["rmse_x_mm"],
            "rmse_j_deg": r["rmse_j_deg"],
            "energy_nm": r["energy_nm"],
        }
        if r["error"]:
            row["error"] = r["error"]
        rows.append(row)
    return rows


def run_paper(
    opts: ExperimentOptions | None = None,
    progress: bool = True,
    command: str | None = None,
) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    """Run everything; returns (the results document, {scenario: {controller: record}})."""
    opts = ExperimentOptions() if opts is None else opts
    runs = plan_runs(opts)
    t0 = time.perf_counter()
    results = _execute_with_progress(runs, opts, progress)
    wall = time.perf_counter() - t0

    main = {
        (r["spec"].accel_g, r["spec"].payload_kg, r["spec"].controller): r
        for r in results
        if r["spec"].group == "main"
    }
    sweep_pts = {(a, p) for a in opts.accels_g for p in (0.0, opts.payload_kg)}
    for r in results:
        r["in_sweep"] = (r["spec"].accel_g, r["spec"].payload_kg) in sweep_pts
    scenarios, records, extra, tvf_diag = _scenario_entries(main, opts)
    ablation = _ablation_rows(main, results, opts) if opts.ablation else {}
    sensitivity = _sensitivity_entries(results)
    meta = _meta(opts, results, command, len(runs), wall, extra, tvf_diag)
    doc: dict[str, Any] = {"scenarios": scenarios, "sweep": _sweep_rows(results), "meta": meta}
    if ablation:
        doc["ablation"] = ablation
    if sensitivity:
        doc["sensitivity"] = sensitivity
    meta["findings"] = _findings(doc)
    return doc, records


def _execute_with_progress(
    runs: Sequence[RunSpec], opts: ExperimentOptions, progress: bool
) -> list[dict[str, Any]]:
    """_execute, with a progress bar of the runs if `progress`."""
    if not progress:
        return _execute(runs, opts, None)
    import tqdm

    tqdm.tqdm.monitor_interval = 0  # no monitor thread: we fork workers
    bar = tqdm.tqdm(total=len(runs), desc="hil experiment paper", unit="run")
    try:
        return _execute(runs, opts, bar.update)
    finally:
        bar.close()


def _scenario_entries(
    main: dict[tuple[float, float, str], dict[str, Any]], opts: ExperimentOptions
) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]], dict[str, Any], dict[str, Any]]:
    """Per scenario: the indices of both controllers and the improvement (the document's
    "scenarios"), their records, the runs' extra figures and the TVF-RISE's gain diagnostics."""
    scenarios: dict[str, Any] = {}
    records: dict[str, dict[str, np.ndarray]] = {}
    extra: dict[str, Any] = {}
    tvf_diag: dict[str, Any] = {}
    for name, (a, p) in SCENARIOS.items():
        p = opts.payload_kg if p is None else p
        entry: dict[str, Any] = {}
        records[name] = {}
        extra[name] = {"accel_g": a, "payload_kg": p}
        for c in CONTROLLERS:
            r = main[(a, p, c)]
            entry[c] = {k: r[k] for k in _INDICES}
            extra[name][c] = {
                "energy_per_s_nm": r.get("energy_per_s_nm"),
                "n_samples": r["n_samples"],
                "track_duration_s": r["track_duration_s"],
                "error": r["error"],
            }
            if "record" in r:
                records[name][c] = r["record"]
        entry["improvement_pct"] = _improvement(entry["rise"], entry["tvf_rise"])
        scenarios[name] = entry
        rt, rr = main[(a, p, "tvf_rise")], main[(a, p, "rise")]
        if rt["error"] is None and rr["error"] is None:
            tvf_diag[name] = {
                "mean_gain_ks": rt["mean_gain_ks"],
                "rise_gain_ks": rr["mean_gain_ks"],
                "mean_gain_alpha": rt["mean_gain_alpha"],
                "rise_gain_alpha": rr["mean_gain_alpha"],
                "deadzone_e2_fraction": rt["deadzone_e2_fraction"],
                "deadzone_int_e2_fraction": rt["deadzone_int_e2_fraction"],
                "median_abs_e2": rt["median_abs_e2"],
                "int_e2_range": rt["int_e2_range"],
            }
    return scenarios, records, extra, tvf_diag


def _ablation_rows(
    main: dict[tuple[float, float, str], dict[str, Any]],
    results: list[dict[str, Any]],
    opts: ExperimentOptions,
) -> dict[str, list[dict[str, Any]]]:
    """Per scenario, one row per ABLATION variant (its two ends are the main runs)."""
    ablation: dict[str, list[dict[str, Any]]] = {}
    for name, (a, p) in SCENARIOS.items():
        p = opts.payload_kg if p is None else p
        rows = []
        for label, kind, gains in ABLATION:
            if not gains:
                r = main[(a, p, kind)]
            else:
                r = next(
                    x
                    for x in results
                    if x["spec"].group == "ablation" and x["spec"].label == f"{name}|{label}"
                )
            rows.append(
                {"label": label, "controller": kind, "gains": dict(gains), **{k: r[k] for k in _INDICES}}
            )
        ablation[name] = rows
    return ablation


def _sensitivity_entries(results: list[dict[str, Any]]) -> dict[str, Any]:
    """{check: {scenario: {controller: indices, improvement_pct}}} of the sensitivity runs."""
    sensitivity: dict[str, Any] = {}
    for r in results:
        g = r["spec"].group
        if g.startswith("sensitivity:"):
            key = g.split(":", 1)[1]
            d = sensitivity.setdefault(key, {}).setdefault(r["spec"].label, {})
            d[r["spec"].controller] = {k: r[k] for k in _INDICES}
    for d in sensitivity.values():
        for entry in d.values():
            if "rise" in entry and "tvf_rise" in entry:
                entry["improvement_pct"] = _improvement(entry["rise"], entry["tvf_rise"])
    return sensitivity


def _meta(
    opts: ExperimentOptions,
    results: list[dict[str, Any]],
    command: str | None,
    n_runs: int,
    wall_s: float,
    extra: dict[str, Any],
    tvf_diag: dict[str, Any],
) -> dict[str, Any]:
    """The document's "meta": how it was made, what it assumes, the per-run extras."""
    from hil import __version__
    from hil.control.laws import find_law

    peak_speeds = {r["spec"].accel_g: r["peak_speed_mps"] for r in results if r["spec"].group == "main"}
    errors = [
        f"{r['spec'].controller} {r['spec'].accel_g:g} G {r['spec'].payload_kg:g} kg: {r['error']}"
        for r in results
        if r["error"]
    ]
    n_s1 = extra["nominal"]["tvf_rise"]
    n_s2 = extra["payload_high_speed"]["tvf_rise"]
    meta = {
        "command": command or "hil experiment paper",
        "version": __version__,
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(opts).items()},
        "runs": n_runs,
        "wall_time_s": wall_s,
        "dt_s": opts.dt_s,
        "torque_limit_nm": results[0]["torque_limit_nm"],
        "peak_speed_mps": {f"{a:g}": v for a, v in sorted(peak_speeds.items())},
        "gains": {k: asdict(find_law(k)[0].Gains()) for k in ("rise", "tvf_rise")},
        "scenario_extra": extra,
        "tvf_diagnostics": tvf_diag,
        "errors": errors,
        "run": {
            "n_samples_note": (
                f"{opts.cycles} pick-and-place cycle(s) per run, sampled at {1 / opts.dt_s:g} Hz: "
                f"N = {n_s1['n_samples']} samples ({n_s1['track_duration_s']:.3f} s) in scenario 1 "
                f"and N = {n_s2['n_samples']} ({n_s2['track_duration_s']:.3f} s) in scenario 2, "
                f"after a {opts.hold_s} s hold that the indices leave out."
            )
        },
        "assumptions": _assumptions(opts, peak_speeds),
    }
    meta["sweep_extra"] = [
        {
            "accel_g": r["spec"].accel_g,
            "payload_kg": r["spec"].payload_kg,
            "controller": r["spec"].controller,
            "saturated_fraction": r["saturated_fraction"],
            "peak_error_mm": r["peak_error_mm"],
            "energy_per_s_nm": r.get("energy_per_s_nm"),
            "peak_speed_mps": r["peak_speed_mps"],
        }
        for r in results
        if r["spec"].group == "main" and r["in_sweep"]
    ]
    return meta


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    return o


def write_outputs(
    out_dir: str | os.PathLike,
    doc: dict[str, Any],
    records: dict[str, dict[str, np.ndarray]],
    figures: bool = True,
    save_runs: bool = True,
) -> dict[str, Any]:
    """DIR/results.json, DIR/report.md, the PNG figures and (save_runs) the four scenario
    runs as run logs DIR/runs/<scenario>_<controller>.parquet (readable by `hil report`)."""
    import json
    from pathlib import Path

    from hil.science import report

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExperimentError(f"cannot create the output folder {out}: {exc.strerror}") from exc
    paths: dict[str, Any] = {}
    text = json.dumps(_jsonable(doc), indent=2, allow_nan=False) + "\n"
    # Atomic: an interrupted experiment leaves the previous results.json or none, never a part.
    paths["results"] = report.write_text_atomic(out / "results.json", text)
    figs = report.write_figures(doc, records, out) if figures else {}
    paths["figures"] = [out / f for f in figs.values()]
    paths["report"] = report.write_markdown(doc, figs, out, findings=doc["meta"].get("findings"))
    if save_runs:
        paths["runs"] = _save_runs(out / "runs", doc, records)
    return paths


def _save_runs(run_dir, doc: dict[str, Any], records: dict[str, dict[str, np.ndarray]]) -> list:
    from hil.config import as_jsonable
    from hil.control.laws import make_law
    from hil.data import runlog
    from hil.data.record import from_named

    saved = []
    for scen, recs in records.items():
        for c, rec in recs.items():
            run_id = f"{scen}_{c}"
            for suffix in (".parquet", ".live.npy", ".live.json"):
                (run_dir / (run_id + suffix)).unlink(missing_ok=True)  # a rerun replaces its own files
            law = make_law(c, doc["meta"]["gains"].get(c))
            rec = from_named(rec, law.diagnostics)
            log = runlog.RunLog.create(
                run_dir,
                run_id,
                n_max=max(1, rec.shape[0]),
                metadata={
                    "source": "hil experiment paper (direct closed loop, hil.science.sim)",
                    "scenario": scen,
                    "controller": c,
                    "options": doc["meta"]["options"],
                },
                law=as_jsonable(law.declaration()),
            )
            with log:
                for k in range(rec.shape[0]):
                    log.append(rec[k])
                saved.append(log.finalize("completed", runlog.summarize(rec)))
    return saved
