"""Run the paper's experiments on the simulated robot and write results.json, report.md and
the figures. `hil experiment paper --out DIR` runs scenario 1 (no payload, 2.5 G), scenario 2
(225 g, 7.5 G) and the sweep 2.5/5/7.5/10 G with and without the payload, for RISE and
TVF-RISE with the paper's Table 2 gains, plus an ablation of the TVF-RISE gains and a
sensitivity check. `--quick` is a small version for CI.

Plant effects (--plant-effects): ideal (default: rigid body, saturation, encoder
quantisation; no friction, no noise), friction (viscous 0.02 N m s/rad, Coulomb 0.1 N m),
noise (2 counts position, 1000 counts/s velocity), realistic (both). The values are assumed
orders of magnitude; the paper gives none. --viscous-nms etc. override single values.
"""

from __future__ import annotations

import argparse
import shlex
import sys

NAME = "experiment"
HELP = "run the paper's experiments (scenarios 1-2, the acceleration sweep) and write a report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "which",
        choices=["paper", "fair", "sensitivity"],
        help="the experiment set (paper: section 5 of the paper; fair: both controllers tuned alike, "
        "then held-out scenarios; sensitivity: scenario 2 against the paper's unstated assumptions)",
    )
    parser.add_argument(
        "--budget-trials", type=int, help="fair: trials per restart of each tune (default 300)"
    )
    parser.add_argument("--seeds", type=int, help="fair: seeds per held-out case (default 3)")
    parser.add_argument(
        "--tunes", type=int, help="fair: independent tunes per controller, sampler seeds 0.. (default 4)"
    )
    parser.add_argument(
        "--controllers",
        nargs=2,
        metavar=("A", "B"),
        help="fair, sensitivity: the two laws compared, B against A (any law specs; default rise tvf_rise)",
    )
    parser.add_argument("--batch", type=int, help="fair: asks per batch of every tune (default 4)")
    parser.add_argument(
        "--restarts",
        type=int,
        help="fair: multi-start, each tune the best of N runs of the procedure (default 5)",
    )
    parser.add_argument(
        "--polish",
        type=float,
        help="fair: share of the budget for a last CMA-ES over every searched gain (default 0.2)",
    )
    parser.add_argument(
        "--final-polish",
        type=int,
        help="fair: trials of each tune's last CMA-ES, started at its best restart (default 200)",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument(
        "--accels", type=float, nargs="+", metavar="G", help="sweep accelerations in G (default 2.5 5 7.5 10)"
    )
    parser.add_argument(
        "--payload-kg", type=float, help="payload of scenario 2 and the sweep (default 0.225)"
    )
    parser.add_argument("--cycles", type=int, help="pick-and-place cycles per run (default 2)")
    parser.add_argument("--hold-s", type=float, help="hold at the start before tracking (default 0.5 s)")
    parser.add_argument(
        "--plant-effects",
        choices=["ideal", "friction", "noise", "realistic"],
        help="plant effects preset (default ideal)",
    )
    parser.add_argument("--viscous-nms", type=float, help="viscous friction [N m s/rad]")
    parser.add_argument("--coulomb-nm", type=float, help="Coulomb friction [N m]")
    parser.add_argument("--position-noise-counts", type=float, help="position noise std [counts]")
    parser.add_argument("--velocity-noise-counts-s", type=float, help="velocity noise std [counts/s]")
    parser.add_argument("--elbow-share", type=float, help="forearm mass share at the elbow (default 0.5)")
    parser.add_argument("--torque-quantum-nm", type=float, help="wire torque quantum [N m] (default 0: none)")
    parser.add_argument("--seed", type=int, help="noise seed (default 0)")
    parser.add_argument("--workers", type=int, help="processes (default 2)")
    parser.add_argument("--no-ablation", action="store_true", help="skip the ablation of the TVF-RISE gains")
    parser.add_argument("--no-sensitivity", action="store_true", help="skip the sensitivity check")
    parser.add_argument("--no-figures", action="store_true", help="write results.json and report.md only")
    parser.add_argument("--no-runs", action="store_true", help="do not save the scenario run logs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="small version for CI: sweep 2.5 and 7.5 G, 1 cycle, 0.2 s hold, no ablation/sensitivity",
    )


def _run_fair(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.cli import CliError
    from hil.science import fair

    kw: dict = {}
    if args.quick:
        kw.update(budget_trials=10, accels_g=(6.0,), payloads_kg=(0.0, 0.3), z_m=(-0.42,))
        kw.update(seeds=2, tunes=2, cycles=1, restarts=1)
    for arg in (
        "budget_trials",
        "seeds",
        "tunes",
        "workers",
        "cycles",
        "batch",
        "restarts",
        "polish",
        "final_polish",
    ):
        v = getattr(args, arg)
        if v is not None:
            kw[arg] = v
    if args.controllers:
        kw["controllers"] = tuple(args.controllers)
    try:
        if args.which == "sensitivity":
            sens = fair.write_sensitivity(
                Path(args.out), kw.get("workers", 2), kw.get("controllers", fair.CONTROLLERS)
            )
            print(f"wrote {args.out}/sensitivity.json and sensitivity.png")
            for name, a in sens["axes"].items():
                cells = ", ".join(
                    f"{v}: {'failed' if i is None else f'{i:+.1f} %'}"
                    for v, i in zip(a["values"], a["improvement_pct"], strict=True)
                )
                print(f"  {name}: {cells}")
            return 0
        opts = fair.FairOptions(**kw)
        doc = fair.run_fair(
            opts, args.out, progress=not args.no_progress, sensitivity=not args.no_sensitivity
        )
    except (fair.FairError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    imp, a, b = doc["improvement_pct"], doc["a"], doc["b"]
    print(f"wrote {args.out}/results.json and report.md ({doc['wall_time_s']:.1f} s)")
    print(
        f"  tuned: {b} vs {a} {imp['mean']:+.1f} % "
        f"(95 % CI [{imp['ci95'][0]:+.1f}, {imp['ci95'][1]:+.1f}]),"
        f" better in {imp['wins']} of {imp['cases']} held-out cases; each tune pair: "
        + ", ".join("failed" if m is None else f"{m:+.1f} %" for m in imp["by_tune"])
    )
    print(f"  {fair.verdict(imp, a, b)}")
    for law in (a, b):
        c = doc["convergence"][law]
        sp = "n/a" if c["spread_pct"] is None else f"{c['spread_pct']:.1f} %"
        print(
            f"  {law}: spread of the tunes' held-out RMSE_x {sp}"
            f" ({'' if c['converged'] else 'not '}converged)"
        )
    t2 = doc["table2"]["improvement_pct"]
    print(f"  defaults (Table 2): {t2['mean']:+.1f} % (95 % CI [{t2['ci95'][0]:+.1f}, {t2['ci95'][1]:+.1f}])")
    return 0


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError, check_out_dir

    # Before the first run, not after an hour of them: the folder must take a file (exit 2).
    check_out_dir(args.out)
    if args.which in ("fair", "sensitivity"):
        return _run_fair(args)
    from hil.science.experiments import ExperimentError, ExperimentOptions, run_paper, write_outputs

    kw: dict = {}
    if args.quick:
        kw.update(accels_g=(2.5, 7.5), cycles=1, hold_s=0.2, ablation=False, sensitivity=False)
    mapping = {
        "accels": "accels_g",
        "payload_kg": "payload_kg",
        "cycles": "cycles",
        "hold_s": "hold_s",
        "plant_effects": "plant_effects",
        "viscous_nms": "viscous_nms",
        "coulomb_nm": "coulomb_nm",
        "position_noise_counts": "position_noise_counts",
        "velocity_noise_counts_s": "velocity_noise_counts_s",
        "elbow_share": "forearm_elbow_share",
        "torque_quantum_nm": "torque_quantum_nm",
        "seed": "seed",
        "workers": "workers",
    }
    for arg, key in mapping.items():
        v = getattr(args, arg)
        if v is not None:
            kw[key] = tuple(v) if key == "accels_g" else v
    if args.no_ablation:
        kw["ablation"] = False
    if args.no_sensitivity:
        kw["sensitivity"] = False
    command = (
        "hil " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["experiment"] else None
    )
    try:
        opts = ExperimentOptions(**kw)
        doc, records = run_paper(opts, progress=not args.no_progress, command=command)
        paths = write_outputs(args.out, doc, records, figures=not args.no_figures, save_runs=not args.no_runs)
    except ExperimentError as exc:
        raise CliError(str(exc)) from exc
    sc = doc["scenarios"]
    print(f"wrote {paths['results']} and {paths['report']} ({len(paths['figures'])} figures)")
    for name in ("nominal", "payload_high_speed"):
        s = sc[name]
        cells = []
        for c in ("rise", "tvf_rise"):
            r = s[c]
            if r["rmse_x_mm"] is None:
                cells.append(f"{c}: failed")
            else:
                cells.append(
                    f"{c}: RMSE_x {r['rmse_x_mm']:.4f} mm, RMSE_J {r['rmse_j_deg']:.4f} deg, "
                    f"E {r['energy_nm']:.4g} N m"
                )
        imp = s["improvement_pct"]["rmse_x_mm"]
        print(f"  {name}: " + "; ".join(cells) + ("" if imp is None else f"; improvement {imp:+.1f} %"))
    for e in doc["meta"]["errors"]:
        print(f"  run failed: {e}")
    print(f"  {doc['meta']['runs']} runs in {doc['meta']['wall_time_s']:.1f} s")
    return 0
