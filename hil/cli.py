"""hil: run the Delta robot's RISE and TVF-RISE controllers at 1 kHz over CANopen, against real drives
or the virtual robot (sim-target); record, replay and report runs; the paper's experiments."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from hil import __version__, commands

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


class CliError(Exception):
    """A user-facing error: printed without a traceback, exit code 2."""


def check_out_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Create the output folder `path` (and its parents) and prove that a file can be written
    in it, before anything moves: CliError naming `flag` if not. Returns the folder."""
    import tempfile

    out = Path(path)
    if out.exists() and not out.is_dir():
        raise CliError(f"{flag} {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        # Root ignores the mode bits, a read-only mount or a full disk does not: try for real.
        fd, probe = tempfile.mkstemp(prefix=".hil-write-check-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise CliError(f"{flag} {out}: cannot write there: {exc.strerror or exc}") from None
    return out


def _command_modules() -> list:
    mods = []
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{commands.__name__}.{info.name}")
        if hasattr(mod, "NAME") and hasattr(mod, "run"):
            mods.append(mod)
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description=__doc__)
    parser.add_argument("--version", action="version", version=f"delta-hil {__version__}")
    parser.add_argument(
        "--log-level",
        default="WARNING",
        type=str.upper,
        choices=LOG_LEVELS,
        help="level of the library log on stderr (default WARNING; DEBUG shows the CANopen exchanges)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=getattr(mod, "__doc__", None))
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


class _ReportedByTheRun(logging.Filter):
    """Drops the publisher's "telemetry off: ..." record: every command that runs a rig prints
    the same line on stdout itself (hil.rig.runner's log), so below DEBUG it was said twice."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (isinstance(record.msg, str) and record.msg.startswith("telemetry off"))


def _configure_logging(level: str, command: str) -> Callable[[], None]:
    """The command's logging; returns what undoes it (main() may run several times in one
    process: tests, embedding; a filter left behind would hide the records from the next)."""
    root = logging.getLogger()
    prev_level = root.level
    logging.basicConfig(level=level, format=f"hil {command} %(levelname)s %(name)s: %(message)s")
    root.setLevel(level)  # also when a handler was there already (embedded use)
    tel = logging.getLogger("hil.telemetry")
    for f in [f for f in tel.filters if isinstance(f, _ReportedByTheRun)]:
        tel.removeFilter(f)
    added = None
    if level != "DEBUG":
        added = _ReportedByTheRun()
        tel.addFilter(added)

    def undo() -> None:
        if added is not None:
            tel.removeFilter(added)
        root.setLevel(prev_level)

    return undo


@contextmanager
def _our_warnings_one_line(command: str) -> Iterator[None]:
    """Warnings of our own classes (hil.control.controllers.GainWarning, ...) as one clean line
    naming what and why, instead of Python's `file:line: GainWarning: ...` plus a source line
    (of dataclasses.py, for a gain set built by dataclasses.replace)."""
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if getattr(category, "__module__", "").split(".")[0] in ("hil", "drivers", "sim_target"):
            print(f"hil {command}: warning: {message}", file=file or sys.stderr)
        else:
            previous(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


def _quiet_broken_pipe() -> int:
    """stdout's reader went away (`hil report ... | head`): stop quietly, as Unix tools do.
    stdout now points at /dev/null so that the interpreter's last flush cannot fail again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    finally:
        os.close(devnull)
    return 141  # 128 + SIGPIPE: what a shell reports for a tool ended by a broken pipe


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    undo_logging = _configure_logging(args.log_level, args.command)
    try:
        with _our_warnings_one_line(args.command):
            code = int(args._run(args) or 0)
        sys.stdout.flush()  # a broken pipe shows here, inside the handler, not at exit
        return code
    except CliError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        undo_logging()


if __name__ == "__main__":
    # Run through the imported module, so that `hil.cli.CliError` raised by the commands is
    # the class caught here (under -m this file is also `__main__`, a second module object).
    from hil.cli import main as _main

    sys.exit(_main())
