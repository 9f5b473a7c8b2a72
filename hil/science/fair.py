"""A fair comparison of two laws (RISE and TVF-RISE by default: `--controllers A B`): both
tuned by `hil tune` (each law's own procedure: section 5.3 for the paper's laws, the generic
search for any other) with the same trial budget on the same training scenarios, then
evaluated on held-out scenarios they were not tuned on.

Held-out axes: other accelerations, payloads from 0 to 300 g, other path heights, and the
forearm model of the plant (the lumped two-halves model the paper's dynamics assume, and
uniform rods: PlantOptions.forearm = "rod"). Each held-out case is run over several seeds;
a seed sets the measurement noise (2 counts of position, 1000 counts/s of velocity, the
"noise" preset of the experiments) and the initial pose (each joint offset by a uniform
draw in +-OFFSET_RAD from the path's first point). Both laws meet the same seeds (common
random numbers).

A tune is itself a random search: each law is tuned `tunes` times, independently (Optuna
sampler seeds 0, 1, ...), and every tune's gains are run on every held-out case. Converged:
`convergence[law]["spread_pct"]` = 100 (max - min) / min over the tunes of the held-out
RMSE_x (mean over every case and seed); the tunes agree when it is <= CONVERGED_PCT.

improvement_pct of a case = 100 (RMSE_x(A) - RMSE_x(B)) / RMSE_x(A) (positive: B better),
RMSE_x averaged over the case's seeds and over the tunes. The overall mean has a percentile
bootstrap 95 % interval (BOOTSTRAP resamples, fixed seed) that resamples the tunes of each
law, the held-out cases and the seeds (the same seeds for both laws), so it holds the spread
of the tuning, of the cases and of the noise; each axis value (G, payload, z, plant) gets its
own interval the same way, over its cases.

Reproducible: the tunes are `hil.science.tune`'s deterministic driver (fixed batches of asks,
stopping on trial counts), and every evaluation is a pure function of its inputs whose results
are collected in order: the same options give the same numbers with any `workers`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.rig.serve_trials import ServeTarget
from hil.science.tune import (
    SCENARIO_SETS,
    EvalPool,
    Scenario,
    TuneError,
    TuneOptions,
    evaluate,
    table2_gains,
    tune,
)

__all__ = [
    "FairError",
    "FairOptions",
    "RigTunedOptions",
    "held_out_cases",
    "run_fair",
    "run_rig_tuned",
    "write_report",
]

OFFSET_RAD = 0.01
NOISE = {"position_noise_counts": 2.0, "velocity_noise_counts_s": 1000.0}
BOOTSTRAP = 10000
CONVERGED_PCT = 5.0
# The default pair: the paper's question. Any two laws compare (`--controllers A B`).
CONTROLLERS = ("rise", "tvf_rise")
# The ablation of law B, when B has these gains: the exponents of eq. 19a-19b at 1 make
# TVF-RISE the RISE law (k_s = k_s0, alpha2 = alpha20): what the nonlinear gains add beyond
# a better-tuned linear law.
ABLATION = {"eps1": 1.0, "eps2": 1.0}
# Scenario 2 of the paper (225 g at 7.5 G, two cycles after a 0.5 s hold, as `hil experiment
# paper` and the sensitivity map run it) over the path heights the paper does not give.
SCENARIO2 = Scenario(7.5, 0.225, cycles=2, hold_s=0.5)
SCENARIO2_Z = (-0.36, -0.38, -0.40, -0.42, -0.44, -0.46)


TRAIN_SEED = 1000


class FairError(ValueError):
    """Bad options of the fair comparison."""


@dataclass(frozen=True)
class FairOptions:
    # The defaults are the smallest budget measured to converge for both laws here
    # (scripts/fair_convergence.py, docs/fair-comparison.md): each tune the best of 5 restarts
    # of the law's procedure, 300 trials each, the last 20 % of each a CMA-ES polish over every
    # searched gain, then 200 trials of a final CMA-ES polish from the best restart (small first
    # steps, tune.TuneOptions.final_sigma0): 1700 trials per tune.
    budget_trials: int = 300
    accels_g: tuple[float, ...] = (3.5, 6.0, 9.0)
    payloads_kg: tuple[float, ...] = (0.0, 0.15, 0.30)
    z_m: tuple[float, ...] = (-0.38, -0.44)
    plants: tuple[str, ...] = ("lumped", "rod")
    seeds: int = 3
    tunes: int = 4  # independent tunes per controller (sampler seeds 0 .. tunes-1)
    cycles: int = 2
    workers: int = 2
    train: tuple[Scenario, ...] = field(default_factory=lambda: SCENARIO_SETS["train"])
    controllers: tuple[str, str] = CONTROLLERS
    batch: int = 4  # asks per batch of every tune (the results depend on it, not on workers)
    # The training runs meet the held-out cases' seeded conditions (the measurement noise NOISE
    # and an initial pose offset in +-OFFSET_RAD, seeds TRAIN_SEED + i, none of the held-out
    # seeds): the same robot's sensors and start; G, payload, z and the forearm model stay held
    # out. Without them the training optimum is flat where the held-out RMSE_x is not (alpha2,
    # which clears the initial offset): four RISE tunes within 2.3 % on training (noise-free,
    # no offset) were 31 % apart held out.
    train_seeded: bool = True
    restarts: int = 5  # multi-start tunes: each tune the best of this many runs of the procedure
    polish: float = 0.2  # share of each run's budget for a last CMA-ES over every searched gain
    final_polish: int = 200  # trials of each tune's last CMA-ES from its best restart (tune.TuneOptions)
    scenario2: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.budget_trials, int) or not 5 <= self.budget_trials <= 100000:
            raise FairError(f"budget_trials = {self.budget_trials!r}: an integer in [5, 100000]")
        if not isinstance(self.seeds, int) or not 1 <= self.seeds <= 100:
            raise FairError(f"seeds = {self.seeds!r}: an integer in [1, 100]")
        if isinstance(self.tunes, bool) or not isinstance(self.tunes, int) or not 1 <= self.tunes <= 20:
            raise FairError(f"tunes = {self.tunes!r}: an integer in [1, 20]")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or not 1 <= self.workers <= 64:
            raise FairError(f"workers = {self.workers!r}: an integer in [1, 64]")
        for p in self.plants:
            if p not in ("lumped", "rod"):
                raise FairError(f"plant {p!r}: lumped or rod")
        for name in ("accels_g", "payloads_kg", "z_m"):
            if not getattr(self, name):
                raise FairError(f"{name} is empty")
        if len(self.controllers) != 2:
            raise FairError(f"controllers = {self.controllers!r}: two laws, A and B")
        names = law_names(self.controllers)
        if names[0] == names[1]:
            raise FairError(f"controllers {self.controllers!r}: two laws of the same name {names[0]!r}")

    def train_scenarios(self) -> tuple[Scenario, ...]:
        """The training scenarios the tunes run (seeded like a held-out case if train_seeded)."""
        if not self.train_seeded:
            return tuple(self.train)
        out = []
        for i, sc in enumerate(self.train):
            seed = TRAIN_SEED + i
            off = _case_scenario({"accel_g": 1.0, "payload_kg": 0.0, "z_m": -0.4, "plant": "lumped"}, seed, 1)
            out.append(
                dataclasses.replace(
                    sc, plant={**NOISE, **sc.plant}, seed=seed, q0_offset_rad=off.q0_offset_rad
                )
            )
        return tuple(out)


def law_names(specs: tuple[str, ...]) -> list[str]:
    """The laws' own names (the keys of every result) of the specs; FairError if one is not found."""
    from hil.control.laws import LawError, find_law

    out = []
    for spec in specs:
        try:
            out.append(find_law(spec)[0].name)
        except (LookupError, LawError) as exc:  # PluginError is a LookupError
            raise FairError(f"controller {spec!r}: {exc}") from exc
    return out


def held_out_cases(opts: FairOptions) -> list[dict[str, Any]]:
    return [
        {"accel_g": a, "payload_kg": p, "z_m": z, "plant": pl}
        for a, p, z, pl in itertools.product(opts.accels_g, opts.payloads_kg, opts.z_m, opts.plants)
    ]


def _case_scenario(case: dict[str, Any], seed: int, cycles: int) -> Scenario:
    rng = np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(7,)))
    off = float(rng.uniform(-OFFSET_RAD, OFFSET_RAD))
    return Scenario(
        case["accel_g"],
        case["payload_kg"],
        z_m=case["z_m"],
        plant={**NOISE, "forearm": case["plant"]},
        cycles=cycles,
        seed=seed,
        q0_offset_rad=off,
    )


def _eval_case(item: tuple) -> dict[str, Any]:
    """One held-out case for each law (two: with the improvement of the second): item =
    (case, {name: (spec, gains)}, seeds, cycles)."""
    case, laws, seeds, cycles = item
    out: dict[str, Any] = dict(case)
    for name, (spec, gains) in laws.items():
        runs = [evaluate(spec, gains, _case_scenario(case, s, cycles)) for s in range(seeds)]
        ok = [r for r in runs if not r.get("failed")]
        rm = [r["rmse_x_mm"] for r in ok]
        out[name] = {
            "rmse_x_mm": float(np.mean(rm)) if rm else None,
            "rmse_x_mm_std": float(np.std(rm, ddof=1)) if len(rm) > 1 else 0.0,
            "rmse_x_mm_by_seed": [None if r.get("failed") else r["rmse_x_mm"] for r in runs],
            "energy_nm": float(np.mean([r["energy_nm"] for r in ok])) if ok else None,
            "saturated_fraction": float(np.mean([r["saturated_fraction"] for r in ok])) if ok else None,
            "failed_seeds": len(runs) - len(ok),
        }
    if len(laws) == 2:
        a, b = (out[n]["rmse_x_mm"] for n in laws)
        out["improvement_pct"] = None if a is None or b is None else 100.0 * (a - b) / a
    return out


def _evaluate_all(
    opts: FairOptions, laws: dict[str, tuple[str, dict[str, float]]], pool: EvalPool | None = None
) -> list[dict[str, Any]]:
    items = [(c, laws, opts.seeds, opts.cycles) for c in held_out_cases(opts)]
    if pool is None:
        return [_eval_case(i) for i in items]
    return pool.map(_eval_case, items)


def _pair(row: dict[str, Any]) -> list[str]:
    """The two laws of a result row, A first (the keys whose values are a law's results)."""
    return [k for k, v in row.items() if isinstance(v, dict) and "rmse_x_mm" in v]


def bootstrap_ci(x: np.ndarray, n: int = BOOTSTRAP, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95 % interval of the mean of x."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 2:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n, x.size))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    imp = np.array([r["improvement_pct"] for r in rows if r["improvement_pct"] is not None])
    lo, hi = bootstrap_ci(imp)
    return {
        "mean": float(imp.mean()) if imp.size else None,
        "std": float(imp.std(ddof=1)) if imp.size > 1 else None,
        "ci95": [lo, hi],
        "ci_method": f"percentile bootstrap over the held-out cases ({BOOTSTRAP} resamples)",
        "cases": int(imp.size),
        "wins": int((imp > 0).sum()),
    }


def pooled_rows(per_tune: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One row per held-out case from the rows of every tune: RMSE_x and the other indices
    averaged over the tunes (None where any tune failed the case), each tune's RMSE_x kept."""
    rows = []
    for i, case_rows in enumerate(zip(*per_tune, strict=True)):
        first = case_rows[0]
        row: dict[str, Any] = {k: first[k] for k in ("accel_g", "payload_kg", "z_m", "plant")}
        for c in _pair(first):
            vals = [r[c] for r in case_rows]
            rm = [v["rmse_x_mm"] for v in vals]
            ok = None not in rm

            def mean(key: str, vals=vals, ok=ok) -> float | None:
                return float(np.mean([v[key] for v in vals])) if ok else None

            row[c] = {
                "rmse_x_mm": mean("rmse_x_mm"),
                "rmse_x_mm_by_tune": rm,
                "rmse_x_mm_std": float(np.mean([v["rmse_x_mm_std"] for v in vals])),  # over seeds
                "rmse_x_mm_std_tunes": float(np.std(rm, ddof=1)) if ok and len(rm) > 1 else 0.0,
                "energy_nm": mean("energy_nm"),
                "saturated_fraction": mean("saturated_fraction"),
                "failed_seeds": int(sum(v["failed_seeds"] for v in vals)),
            }
        a, b = (row[c]["rmse_x_mm"] for c in _pair(first))
        row["improvement_pct"] = None if a is None or b is None else 100.0 * (a - b) / a
        row["case"] = i
        rows.append(row)
    return rows


def _seed_cube(per_tune: list[list[dict[str, Any]]], law: str, keep: list[int]) -> np.ndarray:
    """(tunes, cases, seeds) RMSE_x of one law; a case without per-seed values (older rows)
    has its mean as its one seed."""
    out = []
    for rs in per_tune:
        out.append([rs[i][law].get("rmse_x_mm_by_seed") or [rs[i][law]["rmse_x_mm"]] for i in keep])
    return np.array(out, dtype=np.float64)


def hierarchical_ci(
    per_tune: list[list[dict[str, Any]]], keep: list[int], n: int = BOOTSTRAP, seed: int = 0
) -> tuple[list[float], np.ndarray]:
    """The percentile bootstrap 95 % interval of the mean improvement over the cases `keep`,
    resampling the tunes of each law (independently), the cases and the seeds (the same seeds
    for both laws: common random numbers). Returns the interval and the resampled means."""
    la, lb = _pair(per_tune[0][0])
    a, b = _seed_cube(per_tune, la, keep), _seed_cube(per_tune, lb, keep)
    if not (np.isfinite(a).all() and np.isfinite(b).all()) or len(keep) < 2:
        return [math.nan, math.nan], np.array([])
    t, m, ns = a.shape
    rng = np.random.default_rng(seed)
    means = np.empty(n)
    for lo in range(0, n, 1000):  # in chunks: (chunk, tunes, cases, seeds) arrays stay small
        k = min(1000, n - lo)
        ta, tb = rng.integers(0, t, size=(k, t)), rng.integers(0, t, size=(k, t))
        ss = rng.integers(0, ns, size=(k, ns))
        cs = rng.integers(0, m, size=(k, m))
        sa = np.take_along_axis(a[ta], ss[:, None, None, :], 3).mean(axis=(1, 3))  # (k, cases)
        sb = np.take_along_axis(b[tb], ss[:, None, None, :], 3).mean(axis=(1, 3))
        sa, sb = np.take_along_axis(sa, cs, 1), np.take_along_axis(sb, cs, 1)
        means[lo : lo + k] = (100.0 * (sa - sb) / sa).mean(axis=1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))], means


def pooled_summary(per_tune: list[list[dict[str, Any]]], n: int = BOOTSTRAP, seed: int = 0) -> dict[str, Any]:
    """The mean improvement over the held-out cases (RMSE_x averaged over the tunes), its 95 %
    interval from a bootstrap over the tunes of each law, the cases and the seeds, its width,
    and each tune pair's own mean."""
    rows = pooled_rows(per_tune)
    keep = [i for i, r in enumerate(rows) if r["improvement_pct"] is not None]
    out = _summary(rows)
    by_tune = [_summary(rs)["mean"] for rs in per_tune]
    out["by_tune"] = by_tune
    finite = [m for m in by_tune if m is not None]
    out["spread_between_tunes_pct"] = float(max(finite) - min(finite)) if len(finite) > 1 else 0.0
    out["tunes"] = len(per_tune)
    if len(keep) < 2:
        return out
    ci, _ = hierarchical_ci(per_tune, keep, n, seed)
    if math.isfinite(ci[0]):
        out["ci95"] = ci
        seeds = _seed_cube(per_tune, _pair(rows[0])[0], keep).shape[2]
        out["ci_method"] = (
            f"percentile bootstrap over the {len(per_tune)} tune(s) of each law, the {len(keep)} held-out"
            f" cases and the {seeds} seed(s) ({n} resamples)"
        )
    out["ci_width"] = float(out["ci95"][1] - out["ci95"][0])
    return out


AXES = ("accel_g", "payload_kg", "z_m", "plant")


def by_axis(per_tune: list[list[dict[str, Any]]], n: int = BOOTSTRAP) -> dict[str, list[dict[str, Any]]]:
    """Per axis (G, payload, z, plant) and value: the mean improvement over its cases and its
    95 % interval (the same bootstrap, over those cases)."""
    rows = pooled_rows(per_tune)
    out: dict[str, list[dict[str, Any]]] = {}
    for axis in AXES:
        vals = sorted({r[axis] for r in rows}, key=str)
        cells = []
        for v in vals:
            keep = [i for i, r in enumerate(rows) if r[axis] == v and r["improvement_pct"] is not None]
            imp = [rows[i]["improvement_pct"] for i in keep]
            ci, _ = hierarchical_ci(per_tune, keep, n) if len(keep) >= 2 else ([math.nan] * 2, None)
            cells.append(
                {
                    "value": v,
                    "mean": float(np.mean(imp)) if imp else None,
                    "ci95": ci,
                    "cases": len(keep),
                    "wins": sum(1 for i in imp if i > 0),
                }
            )
        out[axis] = cells
    return out


def convergence(per_tune: list[list[dict[str, Any]]]) -> dict[str, Any]:
    """How far apart the independent tunes of each law end: the held-out RMSE_x of each tune
    (mean over every case and seed) and spread_pct = 100 (max - min) / min over the tunes."""
    out: dict[str, Any] = {"measure": "100 (max - min) / min over the tunes of the held-out mean RMSE_x"}
    for law in _pair(per_tune[0][0]):
        per = []
        for rs in per_tune:
            v = [r[law]["rmse_x_mm"] for r in rs]
            per.append(None if None in v else float(np.mean(v)))
        ok = [x for x in per if x is not None]
        spread = 100.0 * (max(ok) - min(ok)) / min(ok) if len(ok) > 1 and len(ok) == len(per) else None
        out[law] = {
            "held_out_rmse_x_mm_by_tune": per,
            "spread_pct": spread,
            "converged": spread is not None and spread <= CONVERGED_PCT,
        }
    return out


def _scenario2_item(item: tuple) -> dict[str, Any]:
    z, laws = item
    sc = dataclasses.replace(SCENARIO2, z_m=z)
    out: dict[str, Any] = {"z_m": z}
    for name, variants in laws.items():
        vals = []
        for spec, g in variants:
            r = evaluate(spec, g, sc)
            vals.append(None if r.get("failed") else r["rmse_x_mm"])
        out[name] = vals
    return out


def scenario2(
    specs: dict[str, str],
    tuned: dict[str, list[dict[str, float]]],
    defaults: dict[str, dict[str, float]],
    pool: EvalPool | None,
    zs: tuple[float, ...] = SCENARIO2_Z,
) -> dict[str, Any]:
    """Scenario 2 (225 g at 7.5 G) over the path height z: the improvement of B over A with the
    default (Table 2) gains and with the tuned gains (RMSE_x averaged over the tunes, and per
    tune pair)."""
    la, lb = list(specs)
    laws = {n: [(specs[n], defaults[n])] + [(specs[n], g) for g in tuned[n]] for n in specs}
    items = [(z, laws) for z in zs]
    pts = [_scenario2_item(i) for i in items] if pool is None else pool.map(_scenario2_item, items)
    rows = []
    for p in pts:
        a, b = p[la], p[lb]

        def imp(x: float | None, y: float | None) -> float | None:
            return None if x is None or y is None else 100.0 * (x - y) / x

        ta, tb = a[1:], b[1:]
        ma = None if None in ta else float(np.mean(ta))
        mb = None if None in tb else float(np.mean(tb))
        rows.append(
            {
                "z_m": p["z_m"],
                "default": {la: a[0], lb: b[0], "improvement_pct": imp(a[0], b[0])},
                "tuned": {
                    la: ma,
                    lb: mb,
                    "improvement_pct": imp(ma, mb),
                    "by_tune_pair": [imp(x, y) for x, y in zip(ta, tb, strict=True)],
                },
            }
        )
    return {"scenario": SCENARIO2.as_dict(), "rows": rows}


def run_fair(
    opts: FairOptions, out_dir: str | Path, *, progress: bool = True, sensitivity: bool = True
) -> dict[str, Any]:
    """Tune both laws `opts.tunes` times each (same budget and training set, sampler seeds
    0 ..), evaluate every tune's and the default gains on the held-out cases, write
    results.json and report.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    names = law_names(opts.controllers)
    specs = dict(zip(names, opts.controllers, strict=True))
    la, lb = names
    final = opts.final_polish if opts.restarts > 1 else 0  # a final polish needs restarts
    tunes: list[dict[str, dict[str, Any]]] = []
    with EvalPool(opts.workers) as pool:
        for r in range(opts.tunes):
            tuned: dict[str, dict[str, Any]] = {}
            for c in names:
                try:
                    topts = TuneOptions(
                        specs[c],
                        scenario="train",
                        trials=opts.budget_trials,
                        scenarios=opts.train_scenarios(),
                        sampler_seed=r,
                        batch=opts.batch,
                        restarts=opts.restarts,
                        polish=opts.polish,
                        final_polish=final,
                    )
                    tuned[c] = tune(topts, out / f"tune_{c}_seed{r}", pool=pool, progress=progress)
                except TuneError as exc:
                    raise FairError(f"tune {r} of {c}: {exc}") from exc
                if tuned[c]["best"] is None:
                    raise FairError(f"tune {r} of {c} found no successful trial")
            tunes.append(tuned)
        gains = [{c: t[c]["best"]["gains"] for c in names} for t in tunes]
        t2 = {c: table2_gains(specs[c]) for c in names}

        def laws(g: dict[str, dict[str, float]]) -> dict[str, tuple[str, dict[str, float]]]:
            return {c: (specs[c], g[c]) for c in names}

        held_by_tune = [_evaluate_all(opts, laws(g), pool) for g in gains]
        held_t2 = _evaluate_all(opts, laws(t2), pool)
        # The ablation of each tuned B whose gains have ABLATION's: those gains reset (for
        # TVF-RISE: eps1 = eps2 = 1, the RISE law), against the tuned A of the same tune.
        ablate = set(ABLATION) <= set(t2[lb])
        lin = [{**g[lb], **ABLATION} for g in gains] if ablate else []
        held_lin = [
            _evaluate_all(opts, laws({la: g[la], lb: li}), pool) for g, li in zip(gains, lin, strict=False)
        ]
        s2 = scenario2(specs, {c: [g[c] for g in gains] for c in names}, t2, pool) if opts.scenario2 else None
    doc = {
        "controllers": {c: specs[c] for c in names},
        "a": la,
        "b": lb,
        "budget_trials": opts.budget_trials,
        "batch": opts.batch,
        "restarts": opts.restarts,
        "polish": opts.polish,
        "final_polish": final,
        "trials_per_tune": opts.budget_trials * opts.restarts + final,
        "tunes": opts.tunes,
        "train": [
            {
                **sc.as_dict(),
                **{
                    f"{c}_rmse_x_mm": [_nth(t[c]["best"].get("per_scenario_rmse_x_mm"), i) for t in tunes]
                    for c in names
                },
            }
            for i, sc in enumerate(opts.train_scenarios())
        ],
        "tuned": {
            c: [
                {"sampler_seed": r, **{k: t[c]["best"][k] for k in ("gains", "rmse_x_mm", "objective")}}
                for r, t in enumerate(tunes)
            ]
            for c in names
        },
        "held_out": pooled_rows(held_by_tune),
        "held_out_by_tune": held_by_tune,
        "improvement_pct": pooled_summary(held_by_tune),
        "by_axis": by_axis(held_by_tune),
        "convergence": convergence(held_by_tune),
        "table2": {"gains": t2, "held_out": held_t2, "improvement_pct": _summary(held_t2)},
        "seeds": opts.seeds,
        "seed_meaning": f"measurement noise {NOISE} and initial joint offset uniform in +-{OFFSET_RAD} rad",
        "plants": list(opts.plants),
        "objective": tunes[0][la]["objective"],
    }
    if ablate:
        doc["ablation"] = {
            "law": lb,
            "set": dict(ABLATION),
            "gains": lin,
            "tuned_already": [all(g[lb][k] == v for k, v in ABLATION.items()) for g in gains],
            "meaning": f"each tuned {lb} with {ABLATION} vs the tuned {la} of the same tune",
            "improvement_pct": pooled_summary(held_lin),
        }
    if s2 is not None:
        doc["scenario2"] = s2
    sens = None
    if sensitivity:
        sens = write_sensitivity(out, opts.workers, opts.controllers)
        doc["sensitivity"] = sens
    doc["wall_time_s"] = time.perf_counter() - t0
    _atomic_json(out / "results.json", doc)
    write_report(doc, out, sens)
    return doc


# ---------------------------------------------------------------------------- tuned on the rig

# The subset of cases of the rig-tuned comparison: scenario 2, a heavy held-out case and the
# easiest held-out case (where the tuned tvf_rise wins on the direct loop). Not the hardest
# corner (9 G, 300 g, z = -0.44 m): there Table 2's rise, every tune's baseline, leaves the
# rig's workspace guard (the path's box + 3 cm) and the supervisor stops it.
RIG_CASES: tuple[dict[str, float], ...] = (
    {"accel_g": 7.5, "payload_kg": 0.225, "z_m": -0.40},
    {"accel_g": 6.0, "payload_kg": 0.30, "z_m": -0.44},
    {"accel_g": 3.5, "payload_kg": 0.0, "z_m": -0.38},
)
RIG_TRAIN_CYCLES = 1  # a tuning trial: one pick-and-place cycle, as the direct loop's training runs
RIG_EVAL_CYCLES = 2  # the tuned gains' evaluation: two cycles on both loops


@dataclass(frozen=True)
class RigTunedOptions:
    """The comparison tuned on the robot (issue 19, point 4): per case, both laws tuned by
    `hil tune` twice with the same budget and seed, once on the direct loop and once with every
    trial a whole `run_rig` run on a lockstep virtual-CAN rig (configs/lockstep-virtual.toml's
    rig: the embedded emulator, CANopen PDOs on a python-can virtual bus), then every tuned gain
    set evaluated on both loops."""

    cases: tuple[dict[str, float], ...] = RIG_CASES
    # The fair's converged budget by default (FairOptions): the best of 5 restarts of 300
    # trials (the last 20 % a CMA-ES polish), then a final 200-trial polish: 1700 trials a tune.
    trials: int = 300  # per restart
    controllers: tuple[str, str] = CONTROLLERS
    sampler_seed: int = 0
    batch: int = 4
    restarts: int = 5
    polish: float = 0.2
    final_polish: int = 200
    # "job": every rig trial a job of a lockstep `hil serve` (the robot brought up once and
    # held between trials; ~0.16 s a trial here); "run": a whole run_rig per trial (bring-up,
    # approach, settle, track, ramp-down; ~0.9 s).
    trials_as: str = "job"
    # More direct-loop tunes of each law per case (these sampler seeds, the same budget): is the
    # direct loop's own ranking decided, tune for tune?
    direct_seeds: tuple[int, ...] = (1, 2, 3)

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or not 1 <= self.trials <= 10000:
            raise FairError(f"trials = {self.trials!r}: an integer in [1, 10000]")
        if self.trials_as not in ("job", "run"):
            raise FairError(
                f"trials_as = {self.trials_as!r}: job (a hil serve's jobs) or run (a run_rig each)"
            )
        if self.sampler_seed in self.direct_seeds:
            raise FairError(f"direct_seeds {self.direct_seeds!r} repeat the sampler seed {self.sampler_seed}")
        if not self.cases:
            raise FairError("cases is empty")
        for c in self.cases:
            if set(c) != {"accel_g", "payload_kg", "z_m"}:
                raise FairError(f"case {c!r}: the keys accel_g, payload_kg and z_m")
        if len(self.controllers) != 2:
            raise FairError(f"controllers = {self.controllers!r}: two laws, A and B")


def rig_case_config(case: dict[str, float], path: Path, cycles: int, serve_port: int | None = None) -> Path:
    """A lockstep virtual-CAN rig config of one case (the rig of configs/lockstep-virtual.toml:
    embedded emulator, lockstep, telemetry off), the payload on the emulated plate and in the
    master's model alike; a channel of its own (python-can's virtual channels are global).
    `serve_port`: a live rig's (`hil serve`), its control plane on tcp/127.0.0.1:serve_port."""
    channel = f"fair-rig-{os.getpid()}-{time.monotonic_ns()}"
    telemetry = "[telemetry]\nenabled = false\n"
    if serve_port is not None:
        listen = f'listen = ["tcp/127.0.0.1:{int(serve_port)}"]'
        telemetry = f'[telemetry]\nmode = "peer"\n{listen}\n\n[control]\nenabled = true\n'
    name = "fair-rig-tuned" if serve_port is None else f"fair-rig-{int(serve_port)}"
    text = f"""# written by hil.science.fair.rig_case_config
[rig]
name = "{name}"
target = "embedded"

[loop]
mode = "lockstep"

[can]
interface = "virtual"
channel = "{channel}"

[controller]
kind = "rise"

[trajectory]
accel_g = {float(case["accel_g"])!r}
z_m = {float(case["z_m"])!r}
cycles = {int(cycles)}

[robot]
payload_kg = {float(case["payload_kg"])!r}

[emulator]
payload_kg = {float(case["payload_kg"])!r}

{telemetry}"""
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_text(path, text)
    return path


def _rig_tuned_options(
    opts: RigTunedOptions,
    spec: str,
    scenario: str,
    where: str,
    seed: int,
    train_sc: Scenario,
    train_cfg: Path,
) -> TuneOptions:
    """One tune of the comparison: on the direct loop (the case's scenario), or on the rig (a
    run_rig per trial, or a job of the case's `hil serve` per trial), the same budget."""
    rig = where == "rig"
    as_job = rig and opts.trials_as == "job"
    return TuneOptions(
        spec,
        scenario=scenario,
        trials=opts.trials,
        scenarios=None if rig else (train_sc,),
        config=str(train_cfg) if rig and not as_job else None,
        serve=ServeTarget(config=str(train_cfg), cycles=RIG_TRAIN_CYCLES) if as_job else None,
        sampler_seed=seed,
        batch=opts.batch,
        restarts=opts.restarts,
        polish=opts.polish,
        final_polish=opts.final_polish if opts.restarts > 1 else 0,
    )


def _improvement(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else 100.0 * (a - b) / a


def run_rig_tuned(opts: RigTunedOptions, out_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """Per case and law: a direct-loop tune and a rig tune (same budget, seed and batches), each
    tuned gain set run on both loops (RMSE_x of the tracking, RIG_EVAL_CYCLES cycles); the
    ranking of the laws (the sign of the improvement of B over A) per case and on the mean over
    the cases, for the direct-tuned gains on the direct loop and the rig-tuned gains on the rig.
    Writes rig_tuned.json. One process: a rig is one robot (its trials run one at a time)."""
    from hil.ports import free_tcp_port
    from hil.science.tune import rig_evaluator

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    names = law_names(opts.controllers)
    specs = dict(zip(names, opts.controllers, strict=True))
    la, lb = names
    rows = []
    for i, case in enumerate(opts.cases):
        cdir = out / f"case{i}"
        if opts.trials_as == "job":
            train_cfg = rig_case_config(
                case, cdir / "rig_serve.toml", RIG_TRAIN_CYCLES, serve_port=free_tcp_port()
            )
        else:
            train_cfg = rig_case_config(case, cdir / "rig_train.toml", RIG_TRAIN_CYCLES)
        eval_cfg = rig_case_config(case, cdir / "rig_eval.toml", RIG_EVAL_CYCLES)
        rig_ev, _ = rig_evaluator(str(eval_cfg), cdir / "eval", time_guard_s=120.0)
        train_sc = Scenario(case["accel_g"], case["payload_kg"], z_m=case["z_m"], cycles=RIG_TRAIN_CYCLES)
        eval_sc = Scenario(case["accel_g"], case["payload_kg"], z_m=case["z_m"], cycles=RIG_EVAL_CYCLES)
        row: dict[str, Any] = {**case, "case": i}

        def topts_of(
            c: str, where: str, seed: int, i=i, train_sc=train_sc, train_cfg=train_cfg
        ) -> TuneOptions:
            return _rig_tuned_options(opts, specs[c], f"case{i}", where, seed, train_sc, train_cfg)

        # the direct loop's own ranking, tune for tune: more direct tunes (other seeds)
        extra = []
        for seed in opts.direct_seeds:
            got = {}
            for c in names:
                try:
                    d = tune(
                        topts_of(c, "direct", seed),
                        cdir / f"direct_{c}_seed{seed}",
                        progress=progress,
                        figures=False,
                    )
                except TuneError as exc:
                    raise FairError(f"case {i}, direct tune {seed} of {c}: {exc}") from exc
                ev_d = None if d["best"] is None else evaluate(specs[c], d["best"]["gains"], eval_sc)
                got[c] = None if ev_d is None or ev_d.get("failed") else ev_d["rmse_x_mm"]
            extra.append({"sampler_seed": seed, **{f"rmse_x_mm_{c}": got[c] for c in names},
                          "improvement_pct": _improvement(got[la], got[lb])})  # fmt: skip
        row["direct_other_seeds"] = extra
        for c in names:
            for where in ("direct", "rig"):
                try:
                    topts = topts_of(c, where, opts.sampler_seed)
                    doc = tune(topts, cdir / f"{where}_{c}", progress=progress, figures=False)
                except TuneError as exc:
                    raise FairError(f"case {i}, {where} tune of {c}: {exc}") from exc
                if doc["best"] is None:
                    raise FairError(f"case {i}, {where} tune of {c} found no successful trial")
                g = doc["best"]["gains"]
                on_direct = evaluate(specs[c], g, eval_sc)
                on_rig = rig_ev(specs[c], g, ())
                row[f"{where}_tuned_{c}"] = {
                    "gains": g,
                    "train_objective": doc["best"]["objective"],
                    "trials": doc["trials"],
                    "wall_time_s": doc["wall_time_s"],
                    "serve": doc.get("serve"),
                    "rmse_x_mm_direct": None if on_direct.get("failed") else on_direct["rmse_x_mm"],
                    "rmse_x_mm_rig": None if on_rig.get("failed") else on_rig["rmse_x_mm"],
                }
        for where in ("direct", "rig"):
            for loop in ("direct", "rig"):
                a = row[f"{where}_tuned_{la}"][f"rmse_x_mm_{loop}"]
                b = row[f"{where}_tuned_{lb}"][f"rmse_x_mm_{loop}"]
                row[f"{where}_tuned_on_{loop}_improvement_pct"] = _improvement(a, b)
        d, r = row["direct_tuned_on_direct_improvement_pct"], row["rig_tuned_on_rig_improvement_pct"]
        row["same_ranking"] = d is not None and r is not None and (d > 0) == (r > 0)
        # Decided on the direct loop: every direct tune (this seed's and the others') ranks the
        # laws the same way; else the case's ranking is within the tunes' own spread.
        signs = [x > 0 for x in [d, *(e["improvement_pct"] for e in extra)] if x is not None]
        row["direct_ranking_decided"] = bool(signs) and len(signs) == 1 + len(extra) and len(set(signs)) == 1
        imps = [x for x in [d, *(e["improvement_pct"] for e in extra)] if x is not None]
        row["direct_improvement_range_pct"] = [float(min(imps)), float(max(imps))] if imps else None
        # The loops themselves: each tuned gain set's RMSE_x on the rig against the direct loop,
        # and whether each pair of tuned gains ranks the laws alike on both loops.
        devs = []
        for c in names:
            for where in ("direct", "rig"):
                v = row[f"{where}_tuned_{c}"]
                if v["rmse_x_mm_direct"] is not None and v["rmse_x_mm_rig"] is not None:
                    devs.append(100.0 * (v["rmse_x_mm_rig"] - v["rmse_x_mm_direct"]) / v["rmse_x_mm_direct"])
        row["rig_vs_direct_max_abs_pct"] = float(max(abs(x) for x in devs)) if devs else None
        pairs = [
            (row[f"{w}_tuned_on_direct_improvement_pct"], row[f"{w}_tuned_on_rig_improvement_pct"])
            for w in ("direct", "rig")
        ]
        row["loops_rank_each_pair_alike"] = all(
            x is not None and y is not None and (x > 0) == (y > 0) for x, y in pairs
        )
        rows.append(row)
        # an hour-long run keeps what it has: the cases done so far
        _atomic_json(
            out / "rig_tuned.partial.json",
            {"a": la, "b": lb, "sampler_seed": opts.sampler_seed, "rows": rows},
        )

    def mean(key: str) -> float | None:
        v = [r[key] for r in rows]
        return None if None in v else float(np.mean(v))

    md, mr = mean("direct_tuned_on_direct_improvement_pct"), mean("rig_tuned_on_rig_improvement_pct")
    doc = {
        "a": la,
        "b": lb,
        "controllers": specs,
        "trials_per_tune": opts.trials * opts.restarts + (opts.final_polish if opts.restarts > 1 else 0),
        "restarts": opts.restarts,
        "trials_per_restart": opts.trials,
        "final_polish": opts.final_polish if opts.restarts > 1 else 0,
        "trials_as": opts.trials_as,
        "direct_seeds": list(opts.direct_seeds),
        "sampler_seed": opts.sampler_seed,
        "batch": opts.batch,
        "train_cycles": RIG_TRAIN_CYCLES,
        "eval_cycles": RIG_EVAL_CYCLES,
        "improvement": f"100 (RMSE_x({la}) - RMSE_x({lb})) / RMSE_x({la}): positive, {lb} better",
        "rows": rows,
        "mean_direct_tuned_on_direct_pct": md,
        "mean_rig_tuned_on_rig_pct": mr,
        "same_ranking_cases": sum(r["same_ranking"] for r in rows),
        "same_ranking_on_mean": md is not None and mr is not None and (md > 0) == (mr > 0),
        "wall_time_s": time.perf_counter() - t0,
    }
    _atomic_json(out / "rig_tuned.json", doc)
    return doc


def rig_tuned_summary(docs: list[dict[str, Any]]) -> dict[str, Any]:
    """The rig-tuned comparison over several runs of `run_rig_tuned` (one per sampler seed, the
    same cases and laws): per case, loop (direct, rig) and law, every tune (its seed, training
    objective, RMSE_x on its own loop), and the multi-start answer: the tune with the lowest
    training objective of each loop (the best of k independent tunes, as the fair's restarts
    pick theirs). Per case the ranking of the laws on each loop from those best tunes (the sign
    of the improvement of B over A), whether the loops agree, and how many of the k seed pairs
    rank alike; the same on the mean over the cases."""
    if not docs:
        raise FairError("rig_tuned_summary: no run")
    la, lb = docs[0]["a"], docs[0]["b"]
    n_cases = len(docs[0]["rows"])
    for d in docs:
        if (d["a"], d["b"]) != (la, lb) or len(d["rows"]) != n_cases:
            raise FairError("rig_tuned_summary: the runs compare other laws or cases")
    seeds = [d["sampler_seed"] for d in docs]
    if len(set(seeds)) != len(seeds):
        raise FairError(f"rig_tuned_summary: a sampler seed twice in {seeds}")
    cases = []
    for i in range(n_cases):
        row0 = docs[0]["rows"][i]
        case: dict[str, Any] = {k: row0[k] for k in ("accel_g", "payload_kg", "z_m")}
        for d in docs:
            if any(d["rows"][i][k] != case[k] for k in case):
                raise FairError(f"rig_tuned_summary: case {i} differs between the runs")
        for loop in ("direct", "rig"):
            per_law = {}
            for c in (la, lb):
                tunes = []
                for d in docs:
                    v = d["rows"][i][f"{loop}_tuned_{c}"]
                    tunes.append(
                        {"sampler_seed": d["sampler_seed"], "train_objective": v["train_objective"],
                         "rmse_x_mm": v[f"rmse_x_mm_{loop}"]}
                    )  # fmt: skip
                ok = [t for t in tunes if t["rmse_x_mm"] is not None]
                best = min(ok, key=lambda t: t["train_objective"]) if ok else None
                rm = [t["rmse_x_mm"] for t in ok]
                per_law[c] = {
                    "tunes": tunes,
                    "best": best,
                    "spread_pct": 100.0 * (max(rm) - min(rm)) / min(rm) if rm else None,
                }
            imp = _improvement(
                (per_law[la]["best"] or {}).get("rmse_x_mm"), (per_law[lb]["best"] or {}).get("rmse_x_mm")
            )
            pair_imps = [d["rows"][i][f"{loop}_tuned_on_{loop}_improvement_pct"] for d in docs]
            case[loop] = {**per_law, "improvement_pct": imp, "per_seed_improvement_pct": pair_imps}
        d_imp, r_imp = case["direct"]["improvement_pct"], case["rig"]["improvement_pct"]
        case["same_ranking"] = d_imp is not None and r_imp is not None and (d_imp > 0) == (r_imp > 0)
        pairs = zip(
            case["direct"]["per_seed_improvement_pct"], case["rig"]["per_seed_improvement_pct"], strict=True
        )
        case["seed_pairs_ranked_alike"] = sum(
            1 for x, y in pairs if x is not None and y is not None and (x > 0) == (y > 0)
        )
        cases.append(case)

    def mean(loop: str) -> float | None:
        v = [c[loop]["improvement_pct"] for c in cases]
        return None if None in v else float(np.mean(v))

    md, mr = mean("direct"), mean("rig")
    return {
        "a": la,
        "b": lb,
        "sampler_seeds": seeds,
        "improvement": f"100 (RMSE_x({la}) - RMSE_x({lb})) / RMSE_x({la}): positive, {lb} better",
        "best_of": "per loop and law, the tune with the lowest training objective of the k seeds",
        "cases": cases,
        "mean_direct_pct": md,
        "mean_rig_pct": mr,
        "same_ranking_cases": sum(c["same_ranking"] for c in cases),
        "same_ranking_on_mean": md is not None and mr is not None and (md > 0) == (mr > 0),
    }


def rig_tuned_summary_markdown(summary: dict[str, Any]) -> str:
    """The summary's table: per case, the best-of-k RMSE_x of each law on each loop, the
    improvements, the ranking, the tunes' spread."""
    la, lb, k = summary["a"], summary["b"], len(summary["sampler_seeds"])
    lines = [
        f"| G | payload kg | z m | direct: {la} | {lb} | improvement % | rig: {la} | {lb} | improvement % |"
        f" same ranking | seed pairs ranked alike (of {k}) | spread of the {k} tunes %, direct {la} / {lb},"
        f" rig {la} / {lb} |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in summary["cases"]:
        d, r = c["direct"], c["rig"]

        def b(x: dict[str, Any]) -> str:
            return _fmt((x["best"] or {}).get("rmse_x_mm"), ".4f")

        spreads = " / ".join(_fmt(x["spread_pct"], ".1f") for x in (d[la], d[lb], r[la], r[lb]))
        lines.append(
            f"| {c['accel_g']} | {c['payload_kg']} | {c['z_m']} | {b(d[la])} | {b(d[lb])} |"
            f" {_fmt(d['improvement_pct'], '+.1f')} | {b(r[la])} | {b(r[lb])} |"
            f" {_fmt(r['improvement_pct'], '+.1f')} |"
            f" {'yes' if c['same_ranking'] else 'NO'} | {c['seed_pairs_ranked_alike']} | {spreads} |"
        )
    lines.append(
        f"| mean | | | | | {_fmt(summary['mean_direct_pct'], '+.1f')} | | |"
        f" {_fmt(summary['mean_rig_pct'], '+.1f')} |"
        f" {'yes' if summary['same_ranking_on_mean'] else 'NO'} | | |"
    )
    return "\n".join(lines) + "\n"


def write_sensitivity(
    out: Path, workers: int = 2, controllers: tuple[str, str] = CONTROLLERS
) -> dict[str, Any]:
    """The sensitivity map (hil.science.sensitivity): sensitivity.json and sensitivity.png."""
    from hil.science.sensitivity import plot_sensitivity, run_sensitivity

    out.mkdir(parents=True, exist_ok=True)
    sens = run_sensitivity(workers, tuple(controllers))
    _atomic_json(out / "sensitivity.json", sens)
    plot_sensitivity(sens, out / "sensitivity.png")
    return sens


def _nth(xs: list[float] | None, i: int) -> float | None:
    if xs is None:
        return None
    return xs[i] if i < len(xs) else None


def _atomic_json(path: Path, doc: Any) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=1, default=float))
    os.replace(tmp, path)


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _fmt(x: Any, f: str = ".3f") -> str:
    return "failed" if x is None else format(x, f)


def _ci(c: list[float]) -> str:
    return "[n/a]" if c is None or not all(math.isfinite(x) for x in c) else f"[{c[0]:+.1f}, {c[1]:+.1f}]"


def verdict(imp: dict[str, Any], a: str, b: str) -> str:
    """The answer in words, from the interval."""
    lo, hi = imp["ci95"]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "undecided: too few cases for an interval"
    if lo > 0:
        return f"{b} is better than {a}: the whole 95 % interval is above 0"
    if hi < 0:
        return f"{b} is NOT better than {a}: it is worse, the whole 95 % interval is below 0"
    return f"{b} is NOT shown better than {a}: the 95 % interval contains 0 (undecided at this size)"


def _budget_text(doc: dict[str, Any]) -> str:
    """The tuning budget of a results document in words."""
    b, r = doc["budget_trials"], doc.get("restarts", 1)
    f, p = doc.get("final_polish", 0), doc.get("polish", 0.0)
    if r <= 1:
        return f"{b} trials per tune"
    txt = f"{doc.get('trials_per_tune', b * r + f)} trials per tune (the best of {r} restarts of {b} trials"
    if p:
        txt += f", the last {100 * p:g} % of each a CMA-ES polish"
    if f:
        txt += f"; then a final CMA-ES polish of {f} trials from the best restart"
    return txt + ")"


def write_report(doc: dict[str, Any], out: Path, sensitivity: dict[str, Any] | None = None) -> Path:
    la, lb = doc.get("a", "rise"), doc.get("b", "tvf_rise")
    imp, imp2 = doc["improvement_pct"], doc["table2"]["improvement_pct"]
    lines = [
        f"# Fair comparison: {la} vs {lb}, tuned alike",
        "",
        f"Both laws tuned by `hil tune` (each law's own procedure: section 5.3 for the paper's laws) with"
        f" {_budget_text(doc)} on the same training scenarios, {doc['tunes']} independent"
        " tune(s) per law (Optuna sampler seeds 0, 1, ...), then every tune's gains run on held-out"
        f" scenarios. improvement = 100 (RMSE_x({la}) - RMSE_x({lb})) / RMSE_x({la}): positive, {lb} better.",
        "",
        f"Objective: `{doc['objective']}`.",
        "",
        f"Seeds per held-out case: {doc['seeds']} ({doc['seed_meaning']}). "
        f"Plants: {', '.join(doc['plants'])}.",
        "",
        "## Result",
        "",
        f"**{verdict(imp, la, lb)}.**",
        "",
        f"- tuned gains: mean improvement of {lb} over {la} in RMSE_x {_fmt(imp['mean'], '+.1f')} %"
        f" ± {_fmt(imp['std'], '.1f')} % (std over cases),"
        f" 95 % CI {_ci(imp['ci95'])} % (width {imp.get('ci_width', math.nan):.1f} points;"
        f" {imp['ci_method']}); {lb} better in {imp['wins']} of {imp['cases']} cases",
        f"- each tune pair on its own (tune k of {la} vs tune k of {lb}): "
        + ", ".join(f"{_fmt(m, '+.1f')} %" for m in imp["by_tune"])
        + f"; spread between tunes {imp['spread_between_tunes_pct']:.1f} points",
        f"- default (Table 2) gains, same cases: {_fmt(imp2['mean'], '+.1f')} %"
        f" ± {_fmt(imp2['std'], '.1f')} %,"
        f" 95 % CI {_ci(imp2['ci95'])} %; {lb} better in {imp2['wins']} of {imp2['cases']} cases",
    ]
    conv = doc.get("convergence")
    if conv:
        lines += ["", f"## Convergence of the tuning ({conv['measure']})", ""]
        for law in (la, lb):
            c = conv[law]
            per = ", ".join(_fmt(x, ".4f") for x in c["held_out_rmse_x_mm_by_tune"])
            sp = "n/a" if c["spread_pct"] is None else f"{c['spread_pct']:.1f} %"
            ok = "converged" if c["converged"] else f"NOT converged (> {CONVERGED_PCT:g} %)"
            lines.append(f"- {law}: held-out RMSE_x per tune {per} mm; spread {sp}: {ok}")
    abl = doc.get("ablation")
    if abl is not None:
        il = abl["improvement_pct"]
        lines.append("")
        lines.append(
            f"- ablation: each tuned {abl['law']} with {abl['set']} vs the tuned {la}:"
            f" {_fmt(il['mean'], '+.1f')} %, 95 % CI {_ci(il['ci95'])} %: the part of the difference that"
            " comes from the tuning procedures, not from the law's nonlinear gains"
        )
        ones = [k for k, one in enumerate(abl["tuned_already"]) if one]
        if ones:
            lines.append(
                f"- tune(s) {', '.join(map(str, ones))} ended with {abl['set']}: that tuned {abl['law']} *is*"
                f" the linear law; its difference to the tuned {la} comes from the search (the other"
                " procedure), not from the time-varying gains"
            )
    lines += ["", "## Gains", ""]
    n_t = doc["tunes"]
    cols = [(la, None)] + [(la, r) for r in range(n_t)] + [(lb, None)] + [(lb, r) for r in range(n_t)]
    head = [f"{c} default" if r is None else f"{c} tune {r}" for c, r in cols]
    lines += ["| gain | " + " | ".join(head) + " |", "|---|" + "---|" * len(cols)]
    keys = list(dict.fromkeys(list(doc["table2"]["gains"][la]) + list(doc["table2"]["gains"][lb])))
    for k in keys:
        cells = []
        for c, r in cols:
            g = doc["table2"]["gains"][c] if r is None else doc["tuned"][c][r]["gains"]
            cells.append(f"{g[k]:.4g}" if k in g else "")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines += ["", f"## Where {lb} wins or loses (tuned gains: mean improvement per axis value, 95 % CI)", ""]
    for axis, cells in doc.get("by_axis", {}).items():
        txt = [
            f"{c['value']}: {_fmt(c['mean'], '+.1f')} % {_ci(c['ci95'])} ({c['wins']}/{c['cases']} wins)"
            for c in cells
        ]
        lines.append(f"- {axis}: " + "; ".join(txt))
    s2 = doc.get("scenario2")
    if s2 is not None:
        lines += [
            "",
            "## Scenario 2 (225 g at 7.5 G) against the path height z: default (Table 2) vs tuned gains",
            "",
            f"| z m | default: {la} | {lb} | improvement % | tuned: {la} | {lb} | improvement % |"
            " per tune pair % |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in s2["rows"]:
            d, t = r["default"], r["tuned"]
            pairs = ", ".join(_fmt(x, "+.1f") for x in t["by_tune_pair"])
            lines.append(
                f"| {r['z_m']} | {_fmt(d[la], '.4f')} | {_fmt(d[lb], '.4f')} |"
                f" {_fmt(d['improvement_pct'], '+.1f')} | {_fmt(t[la], '.4f')} | {_fmt(t[lb], '.4f')} |"
                f" {_fmt(t['improvement_pct'], '+.1f')} | {pairs} |"
            )
    lines += [
        "",
        "## Held-out cases (tuned gains; RMSE_x mean over tunes and seeds ± std over seeds [mm])",
        "",
        f"| G | payload kg | z m | plant | {la} | {lb} | improvement % | default gains improvement % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r, r2 in zip(doc["held_out"], doc["table2"]["held_out"], strict=True):
        a, b = r[la], r[lb]
        lines.append(
            f"| {r['accel_g']} | {r['payload_kg']} | {r['z_m']} | {r['plant']} | "
            f"{_fmt(a['rmse_x_mm'], '.4f')} ± {a['rmse_x_mm_std']:.4f} | {_fmt(b['rmse_x_mm'], '.4f')} ± "
            f"{b['rmse_x_mm_std']:.4f} | {_fmt(r['improvement_pct'], '+.1f')} | "
            f"{_fmt(r2['improvement_pct'], '+.1f')} |"
        )
    if sensitivity is not None:
        lines += [
            "",
            "## Sensitivity of scenario 2 to the paper's unstated assumptions (Table 2 gains)",
            "",
            "![sensitivity](sensitivity.png)",
            "",
        ]
        for name, s in sensitivity["axes"].items():
            pts = "; ".join(
                f"{v}: {_fmt(i, '+.1f')} %" for v, i in zip(s["values"], s["improvement_pct"], strict=True)
            )
            lines.append(f"- {name} ({s['unit']}): {pts}")
    p = out / "report.md"
    _atomic_text(p, "\n".join(lines) + "\n")
    return p
