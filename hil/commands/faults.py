"""Run the fault matrix: every fault of docs/faults.md injected into a complete lockstep run
(virtual bus, emulator in-process; one case kills a sim-target process mid-run), the reaction
measured from the run record; writes DIR/faults.md and DIR/faults.json and prints the table.
Exit code 0 when every case reacted as expected, 1 otherwise."""

from __future__ import annotations

import argparse
import sys
import time

NAME = "faults"
HELP = "run the fault matrix (lockstep) and write DIR/faults.md + faults.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", metavar="DIR", help="folder of faults.md, faults.json, runs/ (required unless --list)"
    )
    parser.add_argument(
        "--only", action="append", metavar="CASE", help="run only this case (repeatable); see --list"
    )
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument(
        "--no-process", action="store_true", help="skip the case that kills a sim-target process"
    )
    parser.add_argument("--seed", type=int, default=1, help="seed of the faults' random draws (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument(
        "--controller",
        metavar="SPEC",
        help="the law in the loop: a built-in name, 'pkg.mod:Class', 'file.py:Class' or an entry point "
        "(default: the rig config's, tvf_rise)",
    )
    parser.add_argument(
        "--gains",
        metavar="FILE",
        help="its gains: a TOML file with [controller.gains] (hil tune's gains.toml)",
    )


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError, check_out_dir
    from hil.science import faultmatrix as fm

    if args.list:
        for c in fm.CASES:
            print(f"{c.name:34s} {c.fault}")
        return 0
    if args.out is None:
        raise CliError("--out DIR is required (the folder of faults.md, faults.json, runs/)")
    if not 0 <= args.seed < 2**63:
        raise CliError(f"--seed {args.seed}: outside 0..2**63-1")
    try:
        cases = fm.select(args.only, process=not args.no_process)
    except fm.MatrixError as exc:
        raise CliError(str(exc)) from None
    out = check_out_dir(args.out)
    gains = None
    if args.gains:
        import tomllib

        try:
            with open(args.gains, "rb") as f:
                doc = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise CliError(f"--gains {args.gains}: {exc}") from None
        gains = doc.get("controller", {}).get("gains")
        if not isinstance(gains, dict):
            raise CliError(f"--gains {args.gains}: no [controller.gains] table")
        if args.controller is None:
            args.controller = doc["controller"].get("kind")
    if args.controller is not None:
        from hil.config import ConfigError

        try:  # a bad law or gains is an error before the first case, not in every case
            fm._case_config(fm.CASES[0], args.seed, None, args.controller, gains)
        except ConfigError as exc:
            raise CliError(str(exc)) from None

    # Each case's "telemetry off" warning and the SDO client's errors of the refused bring-up
    # are expected here: the table says what happened.
    import logging

    logging.getLogger("hil.telemetry").setLevel(logging.ERROR)
    logging.getLogger("canopen").setLevel(logging.CRITICAL)
    t0 = time.monotonic()

    def progress(r: fm.CaseResult) -> None:
        if not args.quiet:
            mark = "ok" if r.ok else "NOT AS EXPECTED"
            print(f"  {r.name}: {mark} ({r.wall_s:.1f} s)", file=sys.stderr, flush=True)

    try:
        results = fm.run_matrix(
            cases, out, seed=args.seed, progress=progress, controller=args.controller, gains=gains
        )
    except fm.MatrixError as exc:
        raise CliError(str(exc)) from None
    command = "hil faults " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["faults"] else "hil faults"
    md, js = fm.write_outputs(results, out, command, controller=args.controller)
    print(fm.format_table(results))
    bad = [r for r in results if not r.ok]
    for r in bad:
        print(f"NOT AS EXPECTED: {r.name}: " + "; ".join(p.splitlines()[0] for p in r.problems))
    print(f"{len(results)} cases in {time.monotonic() - t0:.1f} s, {len(bad)} not as expected; {md}, {js}")
    return 1 if bad else 0
