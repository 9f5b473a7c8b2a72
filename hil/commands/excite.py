"""Run an identification excitation on a rig and record it: the rig config's robot, bus, drives,
law and safety limits, with the trajectory replaced by a joint-space multisine
(hil.robot.paths.multisine: distinct lines per joint, faded in and out, so it starts and ends
at rest). The reference is checked before anything moves (workspace, singularity margins,
joint range, speed, model torque, as for any trajectory kind), the configured law tracks it
and the supervisor guards it as any run. Then `hil identify RUN.parquet --out DIR`.
"""

from __future__ import annotations

import argparse
import sys

NAME = "excite"
HELP = "run a multisine excitation for identification on a rig and record it"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="rig config (TOML)")
    p.add_argument("--out", required=True, help="folder of the run record")
    p.add_argument("--run-id", help="file stem of the run record")
    p.add_argument("--lockstep", action="store_true", help="lockstep timing (emulated drives only)")
    p.add_argument("--amplitude-rad", type=float, default=0.15, help="peak deviation of each joint (0.15)")
    p.add_argument("--f-min-hz", type=float, default=0.2, help="lowest line (0.2 Hz)")
    p.add_argument("--f-max-hz", type=float, default=3.0, help="highest line (3 Hz)")
    p.add_argument("--lines", type=int, default=6, help="sines per joint (6)")
    p.add_argument("--period-s", type=float, default=10.0, help="period of the multisine (10 s)")
    p.add_argument("--periods", type=int, default=2, help="whole periods at full amplitude (2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random phases (0)")
    p.add_argument(
        "--center",
        type=float,
        nargs=3,
        default=(0.0, 0.0, -0.40),
        metavar=("X", "Y", "Z"),
        help="plate position the joints move about [m] (0 0 -0.40)",
    )


def excitation_config(path: str, args):
    """The rig config of `path` with [trajectory] replaced by the multisine of the arguments
    (ConfigError if it does not validate)."""
    from hil import config as cfgmod
    from hil.rig import rigconfig

    table = dict(cfgmod.load_toml(path))
    table["trajectory"] = {
        "kind": "multisine",
        "multisine": {
            "f_min_hz": args.f_min_hz,
            "f_max_hz": args.f_max_hz,
            "amplitude_rad": args.amplitude_rad,
            "lines_per_joint": args.lines,
            "period_s": args.period_s,
            "periods": args.periods,
            "phases": "random",
            "seed": args.seed,
            "center_xyz_m": list(args.center),
        },
    }
    if args.lockstep:
        table["loop"] = {**table.get("loop", {}), "mode": "lockstep"}
    return rigconfig.build(table, source=f"{path} + multisine excitation")


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError, check_out_dir
    from hil.commands.run import print_summary
    from hil.config import ConfigError
    from hil.rig import runner as rig

    try:
        cfg = excitation_config(args.config, args)
    except (ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    out = check_out_dir(args.out)
    try:
        outcome = rig.run_rig(cfg, out_dir=out, run_id=args.run_id)
    except rig.RigError as exc:
        print(f"hil excite: {exc}", file=sys.stderr)
        return exc.exit_code
    print_summary(outcome, stream=sys.stdout)  # the current stdout, not the one at import
    if outcome.result.exit_code == 0:
        print(f"next: hil identify {outcome.record_path} --out DIR")
    return outcome.result.exit_code
