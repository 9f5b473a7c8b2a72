"""The convergence curve of `hil experiment fair`'s tuning: for each law and each trial budget,
`--tunes` independent tunes (sampler seeds 0..), each tune's gains run on the held-out grid of
`fair` (every case and seed), and the spread between the tunes' held-out RMSE_x:

    spread_pct = 100 (max - min) / min over the tunes of the held-out mean RMSE_x

(the measure of `hil.science.fair.convergence`; converged when <= 5 %). Writes
OUT/convergence.json and OUT/convergence.png; every tune stays in OUT/<law>/b<budget>/s<seed>
(resumable: a second run reuses the finished studies). With `--final-polish F1 F2 ...` (and
`--restarts` >= 2) each budget's tunes get a final CMA-ES of F1, then F2, ... trials from their
best restart: one point per F (the final study is extended: the same trials as a fresh run of
F except the last batch the smaller budget cut, e.g. 97 + 3; so a point can differ a little from a
fresh tune of that budget, which is what `hil experiment fair` runs).

    PYTHONPATH=. python scripts/fair_convergence.py --out /tmp/conv --budgets 50 100 200 400 \
        --tunes 4 --workers 1 [--controllers rise tvf_rise] [--restarts 5 --polish 0.2] \
        [--final-polish 0 200 400]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from hil.science import fair
from hil.science import tune as tn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--plot-only", action="store_true", help="redraw OUT/convergence.png from its json")
    ap.add_argument("--budgets", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--tunes", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--controllers", nargs="+", default=list(fair.CONTROLLERS))
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--seeds", type=int, default=3, help="seeds per held-out case")
    ap.add_argument("--restarts", type=int, default=1, help="multi-start: each tune the best of N runs")
    ap.add_argument("--polish", type=float, default=0.0, help="share of the budget for a last CMA-ES stage")
    ap.add_argument(
        "--final-polish",
        type=int,
        nargs="+",
        default=[0],
        help="trials of each tune's final CMA-ES from its best restart (one point per value)",
    )
    ap.add_argument(
        "--unseeded-training", action="store_true", help="train without the noise and the initial offset"
    )
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.plot_only:
        plot(json.loads((out / "convergence.json").read_text()), out / "convergence.png")
        return
    opts = fair.FairOptions(
        seeds=args.seeds,
        workers=args.workers,
        controllers=tuple(args.controllers[:2]) if len(args.controllers) > 1 else fair.CONTROLLERS,
        train_seeded=not args.unseeded_training,
    )
    names = fair.law_names(tuple(args.controllers))
    doc: dict = {
        "measure": fair.convergence.__doc__,
        "budgets": args.budgets,
        "tunes": args.tunes,
        "restarts": args.restarts,
        "polish": args.polish,
        "train_seeded": opts.train_seeded,
        "final_polish": sorted(args.final_polish),
        "trials_per_tune": [b * args.restarts + f for b in args.budgets for f in sorted(args.final_polish)],
        "laws": {},
    }
    t_all = time.perf_counter()
    with tn.EvalPool(args.workers) as pool:
        for spec, name in zip(args.controllers, names, strict=True):
            law = doc["laws"].setdefault(name, {"spec": spec, "points": []})
            for b in args.budgets:
                for fp in sorted(args.final_polish):
                    law["points"].append(_point(args, opts, spec, name, b, fp, out, pool))
                    (out / "convergence.json").write_text(json.dumps(doc, indent=1))
    doc["wall_time_s"] = time.perf_counter() - t_all
    (out / "convergence.json").write_text(json.dumps(doc, indent=1))
    plot(doc, out / "convergence.png")


def _point(args, opts, spec: str, name: str, b: int, fp: int, out: Path, pool) -> dict:
    """One point of the curve: `--tunes` tunes of `b` trials a restart plus `fp` final-polish
    trials, each evaluated on the held-out grid."""
    t0 = time.perf_counter()
    per, train, gains = [], [], []
    for s in range(args.tunes):
        topts = tn.TuneOptions(
            spec,
            scenario="train",
            trials=b,
            scenarios=opts.train_scenarios(),
            sampler_seed=s,
            batch=args.batch,
            restarts=args.restarts,
            polish=args.polish,
            final_polish=fp,
        )
        d = tn.tune(topts, out / name / f"b{b}" / f"s{s}", pool=pool, progress=False, figures=False)
        fin = d.get("final_polish") or {"trials": 0}
        if fin["trials"] > fp:  # a stored final study is only ever extended: a point of fewer trials
            raise SystemExit(
                f"{out / name / f'b{b}' / f's{s}'}: its final polish has {fin['trials']} trials already,"
                f" more than {fp}: use a fresh --out for smaller --final-polish values"
            )
        g = d["best"]["gains"]
        rows = fair._evaluate_all(opts, {name: (spec, g)}, pool)
        v = [r[name]["rmse_x_mm"] for r in rows]
        per.append(None if None in v else float(np.mean(v)))
        train.append(d["best"]["objective"])
        gains.append(g)
    ok = [x for x in per if x is not None]
    spread = 100 * (max(ok) - min(ok)) / min(ok) if len(ok) == len(per) and len(ok) > 1 else None
    tr = 100 * (max(train) - min(train)) / min(train) if len(train) > 1 else None
    pt = {
        "budget": b,
        "final_polish": fp,
        "trials_per_tune": b * args.restarts + fp,
        "held_out_rmse_x_mm_by_tune": per,
        "spread_pct": spread,
        "train_objective_by_tune": train,
        "train_spread_pct": tr,
        "gains_by_tune": gains,
        "wall_s": time.perf_counter() - t0,  # of the new trials only when a point extends the last
    }
    print(
        f"{name} budget {b} x {args.restarts} + final {fp}: held-out RMSE_x "
        + ", ".join("failed" if x is None else f"{x:.4f}" for x in per)
        + f" mm; spread {'n/a' if spread is None else f'{spread:.1f} %'}"
        + f" (training J spread {'n/a' if tr is None else f'{tr:.1f} %'}; {pt['wall_s']:.0f} s)",
        flush=True,
    )
    return pt


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(10, 4))
    r = doc.get("restarts", 1)
    for name, law in doc["laws"].items():
        pts = law["points"]
        for b in sorted({p["budget"] for p in pts}):
            fam = [p for p in pts if p["budget"] == b]
            xs = [p.get("trials_per_tune", p["budget"] * r) for p in fam]
            sp = [np.nan if p["spread_pct"] is None else p["spread_pct"] for p in fam]
            lab = f"{name}, {r} x {b}" + (" + final polish" if len(fam) > 1 else "")
            axs[0].plot(xs, sp, "o-", label=lab)
            for x, p in zip(xs, fam, strict=True):
                ys = [y for y in p["held_out_rmse_x_mm_by_tune"] if y is not None]
                axs[1].scatter([x] * len(ys), ys, s=12)
    axs[0].axhline(fair.CONVERGED_PCT, color="r", ls="--", label="5 %")
    what = f"{doc['tunes']} tunes per law" + (f", each the best of {r} restarts" if r > 1 else "")
    axs[0].set(xscale="log", xlabel="trials per tune", ylabel="spread between tunes [%]", title=what)
    axs[1].set(xscale="log", xlabel="trials per tune", ylabel="held-out RMSE_x [mm]", title="each tune")
    axs[0].legend()
    axs[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
