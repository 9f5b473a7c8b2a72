"""`hil experiment fair`'s question tuned on the robot (issue 19, point 4): on a few cases, both
laws tuned by `hil tune` with every trial on a lockstep virtual-CAN rig (the embedded emulator
behind CANopen PDOs on a python-can virtual bus): by default a job of the case's `hil serve`
(brought up once, held between trials; `--trials-as run`: a whole `run_rig` per trial), beside
the same tunes (budget, seed, batches) on the direct loop and more direct tunes of other seeds;
every tuned gain set then run on both loops. The question: do both give the same ranking of
the two laws (the sign of the improvement of B over A), per case and on the mean?

    PYTHONPATH=. python scripts/fair_rig_tuned.py --out /tmp/rig_tuned     # the fair's budget
    PYTHONPATH=. python scripts/fair_rig_tuned.py --out /tmp/rig_tuned --trials 80 --restarts 1 \
        [--seeds 0 1] [--controllers rise tvf_rise] [--trials-as run]
    PYTHONPATH=. python scripts/fair_rig_tuned.py --out /tmp/summary --summarize /tmp/rt0 /tmp/rt1 ...

`--summarize` reads the rig_tuned.json of earlier runs (one per seed, OUT/s<seed>/) and writes
OUT/rig_tuned_summary.json and .md: per case and loop the best of the k tunes by training
objective (a multi-start over seeds), the rankings, the tunes' spread.

Writes OUT/s<seed>/rig_tuned.json and OUT/rig_tuned.md (the table). One process: a rig is one
robot, its trials run one at a time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.science import fair


def _f(x: float | None, fmt: str) -> str:
    return "failed" if x is None else format(x, fmt)


def table(docs: list[dict]) -> str:
    la, lb = docs[0]["a"], docs[0]["b"]
    lines = [
        f"| seed | G | payload kg | z m | direct-tuned {la} | {lb} | improvement % |"
        f" rig-tuned {la} | {lb} | improvement % | same ranking | rig vs direct, max % |"
        " each pair ranked alike on both loops |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for d in docs:
        for r in d["rows"]:
            da, db = r[f"direct_tuned_{la}"]["rmse_x_mm_direct"], r[f"direct_tuned_{lb}"]["rmse_x_mm_direct"]
            ra, rb = r[f"rig_tuned_{la}"]["rmse_x_mm_rig"], r[f"rig_tuned_{lb}"]["rmse_x_mm_rig"]
            lines.append(
                f"| {d['sampler_seed']} | {r['accel_g']} | {r['payload_kg']} | {r['z_m']} | {_f(da, '.4f')} |"
                f" {_f(db, '.4f')} | {_f(r['direct_tuned_on_direct_improvement_pct'], '+.1f')} |"
                f" {_f(ra, '.4f')} | {_f(rb, '.4f')} | {_f(r['rig_tuned_on_rig_improvement_pct'], '+.1f')} |"
                f" {'yes' if r['same_ranking'] else 'NO'} | {_f(r.get('rig_vs_direct_max_abs_pct'), '.2f')} |"
                f" {'yes' if r.get('loops_rank_each_pair_alike') else 'NO'} |"
            )
        lines.append(
            f"| {d['sampler_seed']} | mean | | | | | {_f(d['mean_direct_tuned_on_direct_pct'], '+.1f')} |"
            f" | | {_f(d['mean_rig_tuned_on_rig_pct'], '+.1f')} |"
            f" {'yes' if d['same_ranking_on_mean'] else 'NO'} | | |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--trials", type=int, default=fair.RigTunedOptions.trials, help="per tune")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="sampler seeds (one comparison each)")
    ap.add_argument("--controllers", nargs=2, default=list(fair.CONTROLLERS))
    ap.add_argument("--restarts", type=int, default=fair.RigTunedOptions.restarts)
    ap.add_argument("--final-polish", type=int, default=fair.RigTunedOptions.final_polish)
    ap.add_argument("--trials-as", choices=("job", "run"), default=fair.RigTunedOptions.trials_as)
    ap.add_argument("--direct-seeds", type=int, nargs="*", default=list(fair.RigTunedOptions.direct_seeds))
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--summarize", nargs="+", metavar="DIR", help="summarize the runs in these folders")
    args = ap.parse_args()
    out = Path(args.out)
    if args.summarize:
        docs = [
            json.loads(p.read_text())
            for d in args.summarize
            for p in sorted(Path(d).glob("s*/rig_tuned.json"))
        ]
        summary = fair.rig_tuned_summary(sorted(docs, key=lambda d: d["sampler_seed"]))
        out.mkdir(parents=True, exist_ok=True)
        (out / "rig_tuned_summary.json").write_text(json.dumps(summary, indent=1))
        md = fair.rig_tuned_summary_markdown(summary)
        (out / "rig_tuned_summary.md").write_text(md)
        print(md)
        return
    docs = []
    for s in args.seeds:
        opts = fair.RigTunedOptions(
            trials=args.trials,
            controllers=tuple(args.controllers),
            sampler_seed=s,
            restarts=args.restarts,
            final_polish=args.final_polish,
            trials_as=args.trials_as,
            direct_seeds=tuple(x for x in args.direct_seeds if x != s),
        )
        d = fair.run_rig_tuned(opts, out / f"s{s}", progress=not args.no_progress)
        docs.append(d)
        print(
            f"seed {s}: direct-tuned {d['mean_direct_tuned_on_direct_pct']:+.1f} %, rig-tuned"
            f" {d['mean_rig_tuned_on_rig_pct']:+.1f} %; same ranking in {d['same_ranking_cases']} of"
            f" {len(d['rows'])} cases ({d['wall_time_s']:.0f} s)",
            flush=True,
        )
    (out / "rig_tuned.md").write_text(table(docs))
    print(table(docs))
    print(json.dumps({"wall_time_s": [d["wall_time_s"] for d in docs]}))


if __name__ == "__main__":
    main()
