"""Turn the live record of a killed run (RUN.live.npy, written cycle by cycle while a run goes)
into RUN.parquet: every complete row (the committed-row counter at the file's end says how
many), the run's metadata from RUN.live.json, end reason "recovered". The live files are
removed once the Parquet file is written. `hil report RUN.parquet` then reads it as any run.
Refused while the process that writes the file is still alive (--force overrides)."""

from __future__ import annotations

import argparse

NAME = "recover"
HELP = "turn a killed run's live record (RUN.live.npy) into RUN.parquet"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("live", nargs="+", metavar="RUN.live.npy", help="live record(s) of killed runs")
    parser.add_argument("--force", action="store_true", help="recover even if the writing process still runs")


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError
    from hil.data.runlog import RunLogError, read_live, recover

    failed = []
    for path in args.live:
        try:
            rows = read_live(path)[0].shape[0]
            out = recover(path, force=args.force)
        except RunLogError as exc:
            failed.append(str(exc))
            continue
        print(f"{path}: {rows} complete rows -> {out}")
    if failed:
        raise CliError("; ".join(failed))
    return 0
