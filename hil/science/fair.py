"""A fair comparison of RISE and TVF-RISE: both tuned by the same procedure (hil.science.tune,
section 5.3) with the same trial budget on the same training scenarios, then evaluated on
held-out scenarios they were not tuned on.

Held-out axes: other accelerations, payloads from 0 to 300 g, other path heights, and the
forearm model of the plant (the lumped two-halves model the paper's dynamics assume, and
uniform rods: PlantOptions.forearm = "rod"). Each held-out case is run over several seeds;
a seed sets the measurement noise (2 counts of position, 1000 counts/s of velocity, the
"noise" preset of the experiments) and the initial pose (each joint offset by a uniform
draw in +-OFFSET_RAD from the path's first point). Both controllers meet the same seeds
(common random numbers).

A tune is itself a random search: two tunes of one controller with other sampler seeds end
at other gains, and one tune per controller once gave +68.5 % where another gave +0.5 %. So
each controller is tuned `tunes` times, independently (Optuna sampler seeds 0, 1, ...), and
every tune's gains are run on every held-out case.

improvement_pct of a case = 100 (RMSE_x(RISE) - RMSE_x(TVF-RISE)) / RMSE_x(RISE), RMSE_x
averaged over the case's seeds and over the tunes. The overall mean has a percentile bootstrap
95 % interval (BOOTSTRAP resamples, fixed seed) that resamples both the tunes of each
controller and the held-out cases, so it holds the spread of the tuning as well as that of
the cases; each tune pair's own mean improvement is reported beside it.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.science.tune import SCENARIO_SETS, Scenario, TuneOptions, evaluate, table2_gains, tune

__all__ = ["FairError", "FairOptions", "held_out_cases", "run_fair", "write_report"]

OFFSET_RAD = 0.01
NOISE = {"position_noise_counts": 2.0, "velocity_noise_counts_s": 1000.0}
BOOTSTRAP = 10000
CONTROLLERS = ("rise", "tvf_rise")


class FairError(ValueError):
    """Bad options of the fair comparison."""


@dataclass(frozen=True)
class FairOptions:
    budget_trials: int = 200
    accels_g: tuple[float, ...] = (3.5, 6.0, 9.0)
    payloads_kg: tuple[float, ...] = (0.0, 0.15, 0.30)
    z_m: tuple[float, ...] = (-0.38, -0.44)
    plants: tuple[str, ...] = ("lumped", "rod")
    seeds: int = 3
    tunes: int = 3  # independent tunes per controller (sampler seeds 0 .. tunes-1)
    cycles: int = 2
    workers: int = 2
    train: tuple[Scenario, ...] = field(default_factory=lambda: SCENARIO_SETS["train"])

    def __post_init__(self) -> None:
        if not isinstance(self.budget_trials, int) or not 5 <= self.budget_trials <= 100000:
            raise FairError(f"budget_trials = {self.budget_trials!r}: an integer in [5, 100000]")
        if not isinstance(self.seeds, int) or not 1 <= self.seeds <= 100:
            raise FairError(f"seeds = {self.seeds!r}: an integer in [1, 100]")
        if isinstance(self.tunes, bool) or not isinstance(self.tunes, int) or not 1 <= self.tunes <= 20:
            raise FairError(f"tunes = {self.tunes!r}: an integer in [1, 20]")
        for p in self.plants:
            if p not in ("lumped", "rod"):
                raise FairError(f"plant {p!r}: lumped or rod")
        for name in ("accels_g", "payloads_kg", "z_m"):
            if not getattr(self, name):
                raise FairError(f"{name} is empty")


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


def _eval_case(item: tuple[dict[str, Any], dict[str, dict[str, float]], int, int]) -> dict[str, Any]:
    case, gains, seeds, cycles = item
    out: dict[str, Any] = dict(case)
    for c in CONTROLLERS:
        runs = [evaluate(c, gains[c], _case_scenario(case, s, cycles)) for s in range(seeds)]
        ok = [r for r in runs if not r.get("failed")]
        rm = [r["rmse_x_mm"] for r in ok]
        out[c] = {
            "rmse_x_mm": float(np.mean(rm)) if rm else None,
            "rmse_x_mm_std": float(np.std(rm, ddof=1)) if len(rm) > 1 else 0.0,
            "energy_nm": float(np.mean([r["energy_nm"] for r in ok])) if ok else None,
            "saturated_fraction": float(np.mean([r["saturated_fraction"] for r in ok])) if ok else None,
            "failed_seeds": len(runs) - len(ok),
        }
    r, t = out["rise"]["rmse_x_mm"], out["tvf_rise"]["rmse_x_mm"]
    out["improvement_pct"] = None if r is None or t is None else 100.0 * (r - t) / r
    return out


def _evaluate_all(opts: FairOptions, gains: dict[str, dict[str, float]]) -> list[dict[str, Any]]:
    items = [(c, gains, opts.seeds, opts.cycles) for c in held_out_cases(opts)]
    if opts.workers <= 1:
        return [_eval_case(i) for i in items]
    import multiprocessing as mp

    ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
    with ctx.Pool(min(opts.workers, os.cpu_count() or 1)) as pool:
        return pool.map(_eval_case, items, chunksize=1)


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
        "tvf_rise_wins": int((imp > 0).sum()),
    }


def pooled_rows(per_tune: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One row per held-out case from the rows of every tune: RMSE_x and the other indices
    averaged over the tunes (None where any tune failed the case), each tune's RMSE_x kept."""
    rows = []
    for i, case_rows in enumerate(zip(*per_tune, strict=True)):
        first = case_rows[0]
        row: dict[str, Any] = {k: first[k] for k in ("accel_g", "payload_kg", "z_m", "plant")}
        for c in CONTROLLERS:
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
        r, t = row["rise"]["rmse_x_mm"], row["tvf_rise"]["rmse_x_mm"]
        row["improvement_pct"] = None if r is None or t is None else 100.0 * (r - t) / r
        row["case"] = i
        rows.append(row)
    return rows


def pooled_summary(per_tune: list[list[dict[str, Any]]], n: int = BOOTSTRAP, seed: int = 0) -> dict[str, Any]:
    """The mean improvement over the held-out cases (RMSE_x averaged over the tunes), its 95 %
    interval from a bootstrap over both the tunes of each controller and the cases, and each
    tune pair's own mean."""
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
    a = np.array([[rs[i]["rise"]["rmse_x_mm"] for i in keep] for rs in per_tune])  # (tunes, cases)
    b = np.array([[rs[i]["tvf_rise"]["rmse_x_mm"] for i in keep] for rs in per_tune])
    t, m = a.shape
    rng = np.random.default_rng(seed)
    ra = a[rng.integers(0, t, size=(n, t))].mean(axis=1)  # (n, cases): resampled RISE tunes
    rb = b[rng.integers(0, t, size=(n, t))].mean(axis=1)  # and TVF-RISE tunes, independently
    cases = rng.integers(0, m, size=(n, m))
    ra, rb = np.take_along_axis(ra, cases, 1), np.take_along_axis(rb, cases, 1)
    means = (100.0 * (ra - rb) / ra).mean(axis=1)
    out["ci95"] = [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
    out["ci_method"] = (
        f"percentile bootstrap over the {t} tune(s) of each controller and the {m} held-out cases"
        f" ({n} resamples)"
    )
    return out


def run_fair(
    opts: FairOptions, out_dir: str | Path, *, progress: bool = True, sensitivity: bool = True
) -> dict[str, Any]:
    """Tune both controllers `opts.tunes` times each (same budget, procedure and training set,
    sampler seeds 0 ..), evaluate every tune's and the Table 2 gains on the held-out cases,
    write results.json and report.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tunes: list[dict[str, dict[str, Any]]] = []
    for r in range(opts.tunes):
        tuned: dict[str, dict[str, Any]] = {}
        for c in CONTROLLERS:
            topts = TuneOptions(
                c, scenario="train", trials=opts.budget_trials, scenarios=opts.train, sampler_seed=r
            )
            tuned[c] = tune(topts, out / f"tune_{c}_seed{r}", workers=opts.workers, progress=progress)
            if tuned[c]["best"] is None:
                raise FairError(f"tune {r} of {c} found no successful trial")
        tunes.append(tuned)
    gains = [{c: t[c]["best"]["gains"] for c in CONTROLLERS} for t in tunes]
    t2 = {c: table2_gains(c) for c in CONTROLLERS}
    held_by_tune = [_evaluate_all(opts, g) for g in gains]
    held_t2 = _evaluate_all(opts, t2)
    # The ablation of each tuned TVF-RISE: its gains with eps1 = eps2 = 1, which is the RISE law
    # (eq. 18-19 with both exponents 1 is eq. 9 with k_s = k_s0, alpha2 = alpha20): what the
    # nonlinear gains add beyond a better-tuned linear RISE.
    lin = [{**g["tvf_rise"], "eps1": 1.0, "eps2": 1.0} for g in gains]
    held_lin = [
        _evaluate_all(opts, {"rise": g["rise"], "tvf_rise": li}) for g, li in zip(gains, lin, strict=True)
    ]
    eps_one = [bool(g["tvf_rise"]["eps1"] == 1.0 and g["tvf_rise"]["eps2"] == 1.0) for g in gains]
    doc = {
        "budget_trials": opts.budget_trials,
        "tunes": opts.tunes,
        "train": [
            {
                **sc.as_dict(),
                **{
                    f"{c}_rmse_x_mm": [_nth(t[c]["best"].get("per_scenario_rmse_x_mm"), i) for t in tunes]
                    for c in CONTROLLERS
                },
            }
            for i, sc in enumerate(opts.train)
        ],
        "tuned": {
            c: [
                {"sampler_seed": r, **{k: t[c]["best"][k] for k in ("gains", "rmse_x_mm", "objective")}}
                for r, t in enumerate(tunes)
            ]
            for c in CONTROLLERS
        },
        "held_out": pooled_rows(held_by_tune),
        "held_out_by_tune": held_by_tune,
        "improvement_pct": pooled_summary(held_by_tune),
        "table2": {"gains": t2, "held_out": held_t2, "improvement_pct": _summary(held_t2)},
        "tvf_linear": {
            "gains": lin,
            "tuned_eps_are_one": eps_one,
            "meaning": "each tuned TVF-RISE with eps1 = eps2 = 1 (= RISE with k_s = k_s0, alpha2 = alpha20)"
            " vs the tuned RISE of the same tune",
            "improvement_pct": pooled_summary(held_lin),
        },
        "seeds": opts.seeds,
        "seed_meaning": f"measurement noise {NOISE} and initial joint offset uniform in +-{OFFSET_RAD} rad",
        "plants": list(opts.plants),
        "objective": tunes[0]["rise"]["objective"],
    }
    sens = None
    if sensitivity:
        sens = write_sensitivity(out, opts.workers)
        doc["sensitivity"] = sens
    doc["wall_time_s"] = time.perf_counter() - t0
    _atomic_json(out / "results.json", doc)
    write_report(doc, out, sens)
    return doc


def write_sensitivity(out: Path, workers: int = 2) -> dict[str, Any]:
    """The sensitivity map (hil.science.sensitivity): sensitivity.json and sensitivity.png."""
    from hil.science.sensitivity import plot_sensitivity, run_sensitivity

    out.mkdir(parents=True, exist_ok=True)
    sens = run_sensitivity(workers)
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


def _by_axis(rows: list[dict[str, Any]], axis: str) -> list[tuple[Any, float, int]]:
    vals = sorted({r[axis] for r in rows}, key=str)
    out = []
    for v in vals:
        imp = [r["improvement_pct"] for r in rows if r[axis] == v and r["improvement_pct"] is not None]
        out.append((v, float(np.mean(imp)) if imp else math.nan, sum(1 for i in imp if i > 0)))
    return out


def _fmt(x: Any, f: str = ".3f") -> str:
    return "failed" if x is None else format(x, f)


def write_report(doc: dict[str, Any], out: Path, sensitivity: dict[str, Any] | None = None) -> Path:
    imp, imp2 = doc["improvement_pct"], doc["table2"]["improvement_pct"]
    lines = [
        "# Fair comparison: RISE vs TVF-RISE, tuned alike",
        "",
        f"Both controllers tuned by `hil tune`'s staged procedure (section 5.3) with {doc['budget_trials']}"
        f" trials each on the same training scenarios, {doc['tunes']} independent tune(s) per controller"
        " (Optuna sampler seeds 0, 1, ...), then every tune's gains run on held-out scenarios.",
        "",
        f"Objective: `{doc['objective']}`.",
        "",
        f"Seeds per held-out case: {doc['seeds']} ({doc['seed_meaning']}). "
        f"Plants: {', '.join(doc['plants'])}.",
        "",
        "## Result",
        "",
        f"- tuned gains: mean improvement of TVF-RISE over RISE in RMSE_x {_fmt(imp['mean'], '+.1f')} %"
        f" ± {_fmt(imp['std'], '.1f')} % (std over cases),"
        f" 95 % CI [{imp['ci95'][0]:+.1f}, {imp['ci95'][1]:+.1f}] %"
        f" ({imp['ci_method']}); TVF-RISE better in {imp['tvf_rise_wins']} of {imp['cases']} cases",
        "- each tune pair on its own (tune k of RISE vs tune k of TVF-RISE): "
        + ", ".join(f"{_fmt(m, '+.1f')} %" for m in imp["by_tune"])
        + f"; spread between tunes {imp['spread_between_tunes_pct']:.1f} points",
        f"- Table 2 gains, same cases: {_fmt(imp2['mean'], '+.1f')} % ± {_fmt(imp2['std'], '.1f')} %,"
        f" 95 % CI [{imp2['ci95'][0]:+.1f}, {imp2['ci95'][1]:+.1f}] %; TVF-RISE better in"
        f" {imp2['tvf_rise_wins']} of {imp2['cases']} cases",
    ]
    lin = doc.get("tvf_linear")
    if lin is not None:
        il = lin["improvement_pct"]
        lines.append(
            f"- ablation: the tuned TVF-RISE with eps1 = eps2 = 1 (the RISE law with k_s = k_s0, alpha2 ="
            f" alpha20) vs the tuned RISE: {_fmt(il['mean'], '+.1f')} %, 95 % CI"
            f" [{il['ci95'][0]:+.1f}, {il['ci95'][1]:+.1f}] %: the part of the improvement that is a better"
            " linear tuning, not the nonlinear gains"
        )
        ones = [k for k, one in enumerate(lin["tuned_eps_are_one"]) if one]
        if ones:
            lines.append(
                f"- tune(s) {', '.join(map(str, ones))} left eps1 = eps2 = 1: that tuned TVF-RISE *is* a RISE"
                " controller; its difference to the tuned RISE comes from the search (the TVF-RISE"
                " procedure has more stages that re-tune k_s0 and alpha20), not from the time-varying gains"
            )
    lines += [
        "",
        "## Gains",
        "",
    ]
    n_t = doc["tunes"]
    cols = [("rise", None)] + [("rise", r) for r in range(n_t)]
    cols += [("tvf_rise", None)] + [("tvf_rise", r) for r in range(n_t)]
    names = {"rise": "RISE", "tvf_rise": "TVF-RISE"}
    head = [f"{names[c]} Table 2" if r is None else f"{names[c]} tune {r}" for c, r in cols]
    lines += ["| gain | " + " | ".join(head) + " |", "|---|" + "---|" * len(cols)]
    keys = list(
        dict.fromkeys(list(doc["table2"]["gains"]["rise"]) + list(doc["table2"]["gains"]["tvf_rise"]))
    )
    for k in keys:
        cells = []
        for c, r in cols:
            g = doc["table2"]["gains"][c] if r is None else doc["tuned"][c][r]["gains"]
            cells.append(f"{g[k]:.4g}" if k in g else "")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines += ["", "## Where TVF-RISE wins or loses (tuned gains, mean improvement per axis value)", ""]
    for axis in ("accel_g", "payload_kg", "z_m", "plant"):
        cells = [f"{v}: {m:+.1f} % ({w} wins)" for v, m, w in _by_axis(doc["held_out"], axis)]
        lines.append(f"- {axis}: " + "; ".join(cells))
    lines += [
        "",
        "## Held-out cases (tuned gains; RMSE_x mean over tunes and seeds ± std over seeds [mm])",
        "",
        "| G | payload kg | z m | plant | RISE | TVF-RISE | improvement % | Table 2 improvement % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r, r2 in zip(doc["held_out"], doc["table2"]["held_out"], strict=True):
        a, b = r["rise"], r["tvf_rise"]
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
