"""Run the controller on the robot of a rig config: bring the drives up, approach, track the
trajectory, hold, ramp the torque down, disable, and write the complete run record."""

from __future__ import annotations

import argparse
import json
import sys

NAME = "run"
HELP = "run a controller on real or emulated drives (realtime or lockstep)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="rig config (TOML), e.g. configs/demo.toml")
    p.add_argument(
        "--lockstep", action="store_true", help="lockstep timing (deterministic, faster than real time)"
    )
    p.add_argument("--out", help="folder of the run record (default: record.out_dir of the config)")
    p.add_argument("--run-id", help="file stem of the run record")
    p.add_argument(
        "--controller",
        metavar="SPEC",
        help="override controller.kind: a law by name (`hil controllers` lists them) or package.module:Class",
    )
    p.add_argument("--cycles", type=int, help="override trajectory.cycles")
    p.add_argument("--can-log", help="log every CAN frame of the master (.log candump, .asc, .blf, ...)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on the last line")
    p.add_argument(
        "--first-run",
        action="store_true",
        help="real drives: the slow first run (at most 0.5 G, approach 0.2 rad/s, one cycle)",
    )
    p.add_argument(
        "--skip-first-run-check",
        action="store_true",
        help="real drives: skip the first-run check (explicitly)",
    )


def apply_overrides(cfg, args):
    import dataclasses

    from hil.config import ConfigError

    if args.lockstep:
        cfg = cfg.replace(
            loop=dataclasses.replace(cfg.loop, mode="lockstep"),
            emulator=dataclasses.replace(cfg.emulator, timing="lockstep"),
        )
    if args.controller:
        from hil.rig.rigconfig import with_controller

        cfg = with_controller(cfg, args.controller)
    if args.cycles is not None:
        if not 1 <= args.cycles <= 10000:
            raise ConfigError(f"--cycles: {args.cycles} is outside [1, 10000]")
        if cfg.trajectory.options is not None:  # a kind other than the pick-and-place
            raise ConfigError(f"--cycles: only for the pick_and_place, not kind {cfg.trajectory.kind!r}")
        cfg = cfg.replace(trajectory=dataclasses.replace(cfg.trajectory, cycles=args.cycles))
    if getattr(args, "first_run", False):
        from hil.rig import first_run

        cfg = first_run.slow(cfg)
    if getattr(args, "skip_first_run_check", False):
        cfg = cfg.replace(drives=dataclasses.replace(cfg.drives, first_run_check=False))
    return cfg


def print_summary(outcome, stream=sys.stdout) -> None:
    s = outcome.summary
    r = outcome.result

    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    t = s.get("timing", {})
    print(f"end: {r.end_reason} (exit code {r.exit_code})", file=stream)
    print(
        f"tracking ({s.get('metrics_cycles')} cycles): RMSE_x {f(s.get('rmse_x_mm'), '.4f')} mm, "
        f"RMSE_J {f(s.get('rmse_j_deg'), '.4f')} deg, E_Gamma {f(s.get('e_gamma_nm'), '.5g')} N m",
        file=stream,
    )
    for name in ("period_s", "lateness_s", "compute_s"):
        d = t.get(name) or {}
        print(
            f"  {name[:-2]:9s} median {f(d.get('median_us'), '.1f')} us, p99 {f(d.get('p99_us'), '.1f')} us, "
            f"max {f(d.get('max_us'), '.1f')} us",
            file=stream,
        )
    c = r.counters
    print(
        f"  cycles {r.cycles}, missed deadlines {t.get('missed', c.get('overruns'))}, "
        f"missing TPDOs {sum(c.get('missing', [0]))}, saturated cycles {c.get('saturated_cycles')}",
        file=stream,
    )
    tel = outcome.telemetry
    if tel:
        print(
            f"  telemetry: {'on' if tel.get('enabled') else 'off'}, batches {tel.get('batches_sent')}, "
            f"failed puts {tel.get('failed_puts')}",
            file=stream,
        )
    print(f"run record: {outcome.record_path}", file=stream)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.cli import CliError, check_out_dir
    from hil.config import ConfigError
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    try:
        cfg = apply_overrides(rigconfig.load(args.config), args)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    # Before anything moves: the record's folder must take a file (exit 2 otherwise), and a
    # --can-log inside it (the usual place) needs that folder to exist already.
    out = check_out_dir(args.out or cfg.record.out_dir, "--out" if args.out else "record.out_dir")
    if args.can_log:
        check_out_dir(Path(args.can_log).parent, "--can-log")
    try:
        outcome = rig.run_rig(cfg, out_dir=out, run_id=args.run_id, can_log=args.can_log)
    except rig.RigError as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return exc.exit_code
    print_summary(outcome)
    if args.json:
        print(
            json.dumps(
                {
                    "record": str(outcome.record_path),
                    "exit_code": outcome.result.exit_code,
                    **{k: outcome.summary.get(k) for k in ("rmse_x_mm", "rmse_j_deg", "e_gamma_nm")},
                }
            )
        )
    return outcome.result.exit_code
