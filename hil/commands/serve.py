"""Serve a live rig: bring the drives up once, hold the robot, and run the jobs that the
control plane (`hil ctl`, with `[control] enabled = true`) and the config's [[schedule]] ask
for, one at a time, with the 1 kHz loop never stopping between them; until `hil ctl shutdown`,
SIGTERM or SIGINT (then: ramp down, disable, exit 0). Each job writes its own record, and the
hold law between jobs its own (rotated every service.idle_record_s)."""

from __future__ import annotations

import argparse
import json
import sys

NAME = "serve"
HELP = "a live rig: hold the robot, run jobs, switch controllers and change gains on command"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="rig config (TOML), e.g. configs/demo.toml")
    p.add_argument(
        "--lockstep", action="store_true", help="lockstep timing (deterministic, faster than real time)"
    )
    p.add_argument("--out", help="folder of the records (default: record.out_dir of the config)")
    p.add_argument("--run-id", help="file stem of the records (each gets -idle-N or -jobN-LAW)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on the last line")


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError, check_out_dir
    from hil.config import ConfigError
    from hil.rig import rigconfig
    from hil.rig import runner as rig

    try:
        cfg = rigconfig.load(args.config)
        if args.lockstep:
            import dataclasses

            cfg = cfg.replace(
                loop=dataclasses.replace(cfg.loop, mode="lockstep"),
                emulator=dataclasses.replace(cfg.emulator, timing="lockstep"),
            )
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    out = check_out_dir(args.out or cfg.record.out_dir, "--out" if args.out else "record.out_dir")
    control = getattr(cfg, "control", None)
    if control is None or not getattr(control, "enabled", False):
        print(
            "hil serve: the control plane is off ([control] enabled = false): only the [[schedule]] "
            "entries, SIGTERM and SIGINT reach this service",
            file=sys.stderr,
        )
    try:
        outcome = rig.run_rig(cfg, out_dir=out, run_id=args.run_id, serving=True)
    except rig.RigError as exc:
        print(f"hil serve: {exc}", file=sys.stderr)
        return exc.exit_code
    svc = outcome.summary.get("service", {})
    print(f"end: {outcome.result.end_reason} (exit code {outcome.result.exit_code})")
    for j in svc.get("jobs", []):
        rmse = j.get("rmse_x_mm")
        print(
            f"  job {j.get('job')}: {j.get('controller', '?')} from cycle {j.get('start_cycle')} to "
            f"{j.get('end_cycle')}: {j.get('end_reason')}"
            + (f", RMSE_x {rmse:.4f} mm" if isinstance(rmse, float) else "")
        )
    print(f"  commands: {svc.get('counts', {})}; cycles {outcome.result.cycles}")
    print(f"last record: {outcome.record_path}")
    if args.json:
        print(json.dumps({"record": str(outcome.record_path), "exit_code": outcome.result.exit_code, **svc}))
    return outcome.result.exit_code
