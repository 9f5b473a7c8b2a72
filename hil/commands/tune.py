"""Tune any law whose gains declare ranges, with Optuna: RISE and TVF-RISE the paper's way
(section 5.3, step by step, as the laws declare it), any other law by a search over its
declared gain ranges (TPE, then CMA-ES near the best).

`hil tune --controller rise --trials 200 --out DIR` runs the staged procedure on the direct
loop (scenario 2 by default) and writes DIR/tune.json, DIR/gains.toml and the plots. The
study lives in DIR/study.db (SQLite): running the same command again continues it.
--workers K evaluates each batch of --batch asks on K processes: the same seed gives the same
tune with any K; --storage takes any Optuna storage URL
(postgresql://..., sqlite:///..., or journal:///path/file.log for a journal file).
--config RIG runs every trial as one run of that rig (lockstep CAN or real drives): bring-up,
approach, settle, track, ramp-down per trial.
--serve RIG --connect ENDPOINT runs every trial as a job of that running `hil serve` (the robot
brought up once and held between trials; each trial starts at rest, its guard aborts it to the
hold law if it diverges; a safety stop ends the tune). --serve-config FILE starts such a rig
itself (a lockstep rig of this host), and starts it again after a safety stop.
A shared --storage also takes `hil.science.tune.run_worker` processes on other machines: every
trial is stored once and the stage budgets hold, but which trials run then depends on timing
(not reproducible); one `hil tune` driver with --workers is.
"""

from __future__ import annotations

import argparse

NAME = "tune"
HELP = "tune a law's gains with Optuna (the paper's laws: their section 5.3 steps)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hil.commands.ctl import add_credential_arguments

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--controller",
        required=True,
        metavar="SPEC",
        help="the law: a built-in name, 'pkg.mod:Class', 'file.py:Class' or an entry point "
        "(`hil controllers`); the paper's laws run their section 5.3 steps, any other law a "
        "search over its declared gain ranges",
    )
    parser.add_argument(
        "--scenario",
        default="payload_high_speed",
        help="nominal (2.5 G, no payload) or payload_high_speed (7.5 G, 225 g; default)",
    )
    parser.add_argument("--config", metavar="RIG", help="run the trials on this rig config instead")
    parser.add_argument("--serve", metavar="RIG", help="run the trials as jobs of this running hil serve")
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="with --serve: the rig's Zenoh endpoint (default tcp/127.0.0.1:7448)",
    )
    add_credential_arguments(parser)  # with --serve
    parser.add_argument(
        "--serve-config",
        metavar="FILE",
        help="run the trials as jobs of a hil serve of this rig config, started here (again after a stop)",
    )
    parser.add_argument(
        "--serve-cycles", type=int, default=1, help="with --serve/--serve-config: path cycles of a trial"
    )
    parser.add_argument(
        "--guard-tracking-rad",
        type=float,
        default=0.05,
        help="with --serve/--serve-config: a trial past this joint tracking error is aborted to the hold law",
    )
    parser.add_argument(
        "--guard-margin-m",
        type=float,
        default=0.03,
        help="with --serve/--serve-config: ... and one that leaves its path's box grown by this margin",
    )
    parser.add_argument("--trials", type=int, required=True, help="trial budget over all stages")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (holds the study)")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes evaluating each batch (the result does not depend on it)",
    )
    parser.add_argument("--storage", metavar="URL", help="Optuna storage (default sqlite:///DIR/study.db)")
    parser.add_argument(
        "--patience", type=int, help="stop a stage after this many trials without improvement"
    )
    parser.add_argument("--seed", type=int, default=0, help="sampler seed")
    parser.add_argument(
        "--batch", type=int, default=4, help="asks per batch (the result depends on it, not on --workers)"
    )
    parser.add_argument(
        "--restarts", type=int, default=1, help="multi-start: the best of N runs of the procedure"
    )
    parser.add_argument(
        "--polish",
        type=float,
        default=0.0,
        help="share of the budget for a last CMA-ES over every searched gain",
    )
    parser.add_argument(
        "--final-polish",
        type=int,
        default=0,
        help="with --restarts: this many more trials of one CMA-ES from the best restart's gains",
    )
    parser.add_argument("--time-guard-s", type=float, default=60.0, help="per-trial wall time guard on a rig")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError, check_out_dir
    from hil.science.tune import TuneError, TuneOptions, tune

    check_out_dir(args.out)  # before the first trial, not at the end of a long study
    serve = None
    if args.serve or args.serve_config:
        from hil.rig.serve_trials import ServeTarget

        if args.serve and args.serve_config:
            raise CliError("--serve (a running rig) or --serve-config (a rig started here): not both")
        try:
            serve = ServeTarget(
                rig=args.serve, connect=args.connect, config=args.serve_config, user=args.user,
                password_file=args.password_file, ca=args.ca, cert=args.cert, key=args.key,
                cycles=args.serve_cycles,
                guard={"tracking_error_rad": args.guard_tracking_rad,
                       "workspace_margin_m": args.guard_margin_m},
                trial_timeout_s=max(args.time_guard_s, 1.0),
            )  # fmt: skip
        except ValueError as exc:
            raise CliError(str(exc)) from exc
    try:
        opts = TuneOptions(
            controller=args.controller,
            scenario=args.scenario,
            trials=args.trials,
            storage=args.storage,
            sampler_seed=args.seed,
            patience=args.patience,
            config=args.config,
            serve=serve,
            time_guard_s=args.time_guard_s,
            batch=args.batch,
            restarts=args.restarts,
            polish=args.polish,
            final_polish=args.final_polish,
        )
        doc = tune(opts, args.out, workers=args.workers, progress=not args.no_progress)
    except TuneError as exc:
        raise CliError(str(exc)) from exc
    except Exception as exc:  # a config or storage problem named, no traceback
        from hil.config import ConfigError

        if isinstance(exc, (ConfigError, OSError)):
            raise CliError(str(exc)) from exc
        raise
    b0, b = doc["baseline"], doc["best"]
    print(
        f"wrote {args.out}/tune.json ({doc['trials']} trials, {doc['wall_time_s']:.1f} s, "
        f"storage {doc['storage']})"
    )
    print(
        f"  defaults (Table 2's for the paper's laws): RMSE_x {b0['rmse_x_mm']:.4f} mm, "
        f"E {b0['energy_nm']:.4g} N m, J {b0['objective']:.4f}"
    )
    if b is None:
        print("  no successful trial")
        return 1
    print(
        f"  tuned:   RMSE_x {b['rmse_x_mm']:.4f} mm, E {b['energy_nm']:.4g} N m, J {b['objective']:.4f}, "
        f"saturated {100 * b['saturated_fraction']:.2f} %"
    )
    print("  gains: " + ", ".join(f"{k} = {v:.4g}" for k, v in b["gains"].items()))
    return 0
