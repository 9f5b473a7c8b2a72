"""Run records finalized in a child process, so that a long-lived control process never
imports pyarrow.

Why: a control process that writes a Parquet file imports pyarrow (~50 MB of libraries), and
pyarrow's allocator reserves ~1.1 GB of address space at the first file. Under mlockall
without MCL_ONFAULT a later run locks and faults in all of it: `benchmarks/soak.py` saw a
control process flat at ~1.75 GB resident after its first run, against 540 MB for a single
run (docs/performance.md, "Footprint"). Finalizing a record also costs CPU (the summary's
masks and percentiles, the flattening, zstd): tens of milliseconds holding the GIL, which a
service's 1 kHz loop cannot give while it holds the robot between jobs.

    fin = Finalizer.start()                   # before the realtime set-up (see `start`)
    ...a job runs into its RunLog...
    ticket = fin.submit(record, end_reason, summary_extra)   # hands the live file off: no I/O
    ...the loop goes on...
    result = fin.poll(ticket)                 # None until it is done; never blocks
    result = fin.wait(ticket, timeout_s=60)   # or block (after the loop, in `hil run`)
    result.path, result.summary               # RUN.parquet, summarize(rows) | summary_extra
    fin.close()

The child (`python -m hil.data.finalizer`) reads one request per line on its stdin (JSON:
the live file's path, the end reason, the summary's extra keys), runs
`hil.data.runlog.finalize_live` and answers one JSON line on its stdout. It runs at
SCHED_OTHER and a lower priority (nice), never locked. It dies with its parent
(`hil.procs`): once the parent is gone its stdin ends, it finishes the requests it was
given (at most `ORPHAN_GRACE_S`) and exits; a record it never got stays a live file for
`hil recover`.

The parent side allocates nothing per cycle and nothing that grows with the number of jobs:
a request is one line written to a pipe (non-blocking; `submit` never waits for the child),
and results not collected by `poll`/`wait` are kept for the last `MAX_UNCOLLECTED` tickets
only. It starts no thread: replies are read when `poll` or `wait` is called.

Errors: a bad path, a file the child cannot read or write (a full disk), a child that died
or hangs: `FinalizeError` (a `RunLogError`) with the reason, or `FinalizeTimeoutError` from `wait`
after its timeout; never a hang. A record whose finalization failed keeps its live files.

`finalize_live` (hil.data.runlog) is the synchronous fallback: the same work in the calling
process, for `hil run`, whose process ends after its one run.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.data import runlog
from hil.procs import child_popen_kwargs, stop_child, watch_parent

__all__ = [
    "FinalizeError",
    "FinalizeResult",
    "FinalizeTimeoutError",
    "Finalizer",
    "install",
    "installed",
]

# Results that were never collected (poll/wait) are kept for this many tickets, the oldest
# dropped first: a caller that ignores its results cannot make the control process grow.
MAX_UNCOLLECTED = 64
# A request line is at most this long: the summary's extras are small (counters, telemetry
# stats); a larger one is refused at submit (a bug of the caller, not a job to send).
MAX_REQUEST_BYTES = 1 << 20
# After its parent died, the child finishes the requests it has and exits; a finalization
# that hangs (a dead network disk) cannot keep it alive longer than this [s].
ORPHAN_GRACE_S = 60.0
START_TIMEOUT_S = 60.0
DEFAULT_NICE = 10
_READ_CHUNK = 1 << 16


class FinalizeError(runlog.RunLogError):
    """A record the finalizer could not finalize, or a finalizer that cannot work (message
    says why; the record's live files are kept)."""


class FinalizeTimeoutError(FinalizeError, TimeoutError):
    """`Finalizer.wait` ran out of time (the request stays pending: wait or poll again)."""


@dataclass(frozen=True)
class FinalizeResult:
    """A finalized record: RUN.parquet and its summary (`summarize(rows) | summary_extra`)."""

    ticket: int
    live_path: Path
    path: Path
    summary: dict


def _encode(doc: dict) -> bytes:
    try:
        text = json.dumps(doc, default=runlog._json_default, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise FinalizeError(f"the finalize request is not JSON serialisable: {exc}") from exc
    return text.encode() + b"\n"


class Finalizer:
    """The parent's handle on one finalizer child. Make it with `Finalizer.start()`."""

    def __init__(self, *_a: Any, **_k: Any):
        raise TypeError("use Finalizer.start()")

    @classmethod
    def start(cls, *, nice: int = DEFAULT_NICE, start_timeout_s: float = START_TIMEOUT_S) -> Finalizer:
        """Start the child and wait until it has imported pyarrow and is ready.

        Start it once, from the thread that outlives it (the main thread: `hil.procs`), and
        before `hil.control.rt.configure_realtime`: a process started later inherits the
        caller's CPU pin, and the fork of a large locked process costs its caller
        milliseconds. (The child drops SCHED_FIFO itself if it inherited it.) `nice`: how
        much lower than its parent the child runs (0..19)."""
        if isinstance(nice, bool) or not isinstance(nice, int) or not 0 <= nice <= 19:
            raise FinalizeError(f"nice must be an integer in [0, 19], got {nice!r}")
        env = dict(os.environ)
        # the child imports this package from where the parent found it
        src = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
        env.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's pool: the child needs none
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "hil.data.finalizer", "--nice", str(nice)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                bufsize=0,
                close_fds=True,
                **child_popen_kwargs(env),
            )
        except OSError as exc:
            raise FinalizeError(f"cannot start the finalizer process: {exc}") from exc
        self = object.__new__(cls)
        self._proc = proc
        self._in_fd = proc.stdin.fileno()
        self._out_fd = proc.stdout.fileno()
        os.set_blocking(self._in_fd, False)
        os.set_blocking(self._out_fd, False)
        self._inbuf = bytearray()
        self._outbuf = bytearray()
        self._next_ticket = 1
        self._pending: dict[int, Path] = {}  # ticket -> live path, submitted and unanswered
        self._done: OrderedDict[int, dict] = OrderedDict()  # ticket -> reply, not collected
        self._eof = False
        self._closed = False
        self.child_info: dict = {}
        deadline = time.monotonic() + start_timeout_s
        while not self.child_info:
            for msg in self._read_messages():
                if msg.get("ready"):
                    self.child_info = msg
            if self.child_info:
                break
            if self._eof or time.monotonic() >= deadline:
                code = proc.poll()
                stop_child(proc, timeout_s=2.0)
                why = (
                    f"it ended with exit code {code}"
                    if code is not None
                    else f"not ready within {start_timeout_s:g} s"
                )
                raise FinalizeError(f"the finalizer process did not start: {why} (its stderr says more)")
            select.select([self._out_fd], [], [], max(0.0, min(0.5, deadline - time.monotonic())))
        return self

    # -- state ----------------------------------------------------------------------------
    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        """Whether the child runs and takes requests."""
        return not self._closed and not self._eof and self._proc.poll() is None

    @property
    def pending(self) -> int:
        """Requests submitted and not answered yet."""
        self._pump()
        return len(self._pending)

    # -- requests -------------------------------------------------------------------------
    def submit(
        self,
        record: runlog.RunLog | str | os.PathLike,
        end_reason: str,
        summary_extra: dict | None = None,
    ) -> int:
        """Hand a record to the child and return its ticket at once (the child works on its
        own; `poll` or `wait` for the result). `record`: a `RunLog` (handed off here:
        `RunLog.hand_off`) or the path of a live record (RUN.live.npy) already handed off.
        `summary_extra`: keys put over the summary of the rows (counters, exit code...).

        FinalizeError, before anything is handed off, for a finalizer that no longer runs, a
        path that is not a live record, an empty end reason or extras that are not JSON-able."""
        if self._closed:
            raise FinalizeError("the finalizer is closed")
        self._pump()
        if not self.alive:
            raise FinalizeError(self._death_note() + ": the record was not handed off")
        if not isinstance(end_reason, str) or not end_reason:
            raise FinalizeError("end_reason must be a non-empty string")
        if summary_extra is not None and not isinstance(summary_extra, dict):
            raise FinalizeError(f"summary_extra must be a dict, got {type(summary_extra).__name__}")
        if isinstance(record, runlog.RunLog):
            live = record.path_live
        elif isinstance(record, (str, os.PathLike)):
            live = Path(record)
        else:
            raise FinalizeError(f"record must be a RunLog or a live file path, got {type(record).__name__}")
        if not live.name.endswith(runlog.LIVE_SUFFIX):
            raise FinalizeError(f"{live}: not a live run file (expected a name ending {runlog.LIVE_SUFFIX})")
        ticket = self._next_ticket
        line = _encode(
            {
                "ticket": ticket,
                "live": str(Path(os.path.abspath(live))),
                "end_reason": end_reason,
                "summary_extra": summary_extra or {},
            }
        )
        if len(line) > MAX_REQUEST_BYTES:
            raise FinalizeError(f"the finalize request is {len(line)} bytes, more than {MAX_REQUEST_BYTES}")
        if isinstance(record, runlog.RunLog):
            record.hand_off()
        self._next_ticket += 1
        self._pending[ticket] = live
        self._outbuf += line
        self._flush()
        return ticket

    def poll(self, ticket: int) -> FinalizeResult | None:
        """The result of `ticket` if it is done (and forgotten here), else None; never
        blocks. FinalizeError if it failed (or the child died before answering it)."""
        self._pump()
        return self._collect(ticket)

    def wait(self, ticket: int, timeout_s: float = 60.0) -> FinalizeResult:
        """Block until `ticket` is done, at most `timeout_s`: its result, FinalizeError if it
        failed, FinalizeTimeoutError if it is still being worked on."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._pump()
            res = self._collect(ticket)
            if res is not None:
                return res
            left = deadline - time.monotonic()
            if left <= 0:
                raise FinalizeTimeoutError(
                    f"finalizing {self._pending[ticket]} took more than {timeout_s:g} s "
                    f"(finalizer pid {self.pid}; still pending)"
                )
            wlist = [self._in_fd] if self._outbuf else []
            with contextlib.suppress(InterruptedError):
                select.select([self._out_fd], wlist, [], min(left, 0.5))

    def close(self, timeout_s: float = 30.0) -> None:
        """End the child: its stdin closed, it finishes what it was given and exits; SIGTERM
        and then SIGKILL if it has not within `timeout_s`. Results not collected are lost
        (their records are finalized all the same)."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + timeout_s
        while self._outbuf and time.monotonic() < deadline and self._proc.poll() is None:
            self._flush()
            if self._outbuf:
                select.select([], [self._in_fd], [], 0.1)
        with contextlib.suppress(OSError):
            self._proc.stdin.close()
        try:
            self._proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            stop_child(self._proc, timeout_s=5.0)
        with contextlib.suppress(OSError):
            self._proc.stdout.close()

    def __enter__(self) -> Finalizer:
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()

    # -- internals ------------------------------------------------------------------------
    def _death_note(self) -> str:
        code = self._proc.poll()
        return (
            f"the finalizer process {self.pid} ended"
            + (f" with exit code {code}" if code is not None else "")
            + (" (closed)" if self._closed else "")
        )

    def _flush(self) -> None:
        while self._outbuf:
            try:
                n = os.write(self._in_fd, self._outbuf)
            except BlockingIOError:
                return
            except (BrokenPipeError, OSError):
                self._outbuf.clear()
                self._eof = True
                self._fail_pending()
                return
            del self._outbuf[:n]

    def _read_messages(self) -> list[dict]:
        while not self._eof:
            try:
                chunk = os.read(self._out_fd, _READ_CHUNK)
            except BlockingIOError:
                break
            except OSError:
                chunk = b""
            if not chunk:
                self._eof = True
                break
            self._inbuf += chunk
        msgs = []
        while (nl := self._inbuf.find(b"\n")) >= 0:
            line = bytes(self._inbuf[:nl])
            del self._inbuf[: nl + 1]
            try:
                msg = json.loads(line)
            except ValueError:
                continue  # not ours (a library printing on stdout): ignored
            if isinstance(msg, dict):
                msgs.append(msg)
        return msgs

    def _pump(self) -> None:
        if self._closed and self._proc.stdout.closed:
            return
        self._flush()
        for msg in self._read_messages():
            ticket = msg.get("ticket")
            if isinstance(ticket, int) and ticket in self._pending:
                self._remember(ticket, msg)
        if self._eof:
            self._fail_pending()

    def _remember(self, ticket: int, reply: dict) -> None:
        live = self._pending.pop(ticket)
        self._done[ticket] = dict(reply, live=str(live))
        while len(self._done) > MAX_UNCOLLECTED:
            self._done.popitem(last=False)

    def _fail_pending(self) -> None:
        if not self._pending:
            return
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(timeout=2.0)  # its stdout closed: it is exiting; its exit code says how
        note = self._death_note()
        for ticket in list(self._pending):
            live = self._pending[ticket]
            error = f"{note} before finalizing it: its live files stay ({live})"
            self._remember(ticket, {"ok": False, "error": error})

    def _collect(self, ticket: int) -> FinalizeResult | None:
        reply = self._done.pop(ticket, None)
        if reply is None:
            if ticket not in self._pending:
                raise FinalizeError(f"ticket {ticket!r}: not pending (never submitted, or already collected)")
            return None
        if not reply.get("ok"):
            raise FinalizeError(str(reply.get("error") or "the finalizer gave no reason"))
        return FinalizeResult(ticket, Path(reply["live"]), Path(reply["path"]), reply.get("summary") or {})


# ------------------------------------------------------------------- the process default
_installed: Finalizer | None = None


def install(finalizer: Finalizer | None) -> Finalizer | None:
    """Make `finalizer` the one this process's runs hand their records to
    (`hil.rig.runner` finalizes through it when one is installed); None: back to
    finalizing in-process. Returns the previous one."""
    global _installed
    previous, _installed = _installed, finalizer
    return previous


def installed() -> Finalizer | None:
    """The finalizer installed in this process, if it still runs."""
    return _installed if _installed is not None and _installed.alive else None


# -------------------------------------------------------------------------- the child
def _lower_priority(nice: int) -> None:
    """SCHED_OTHER (a parent at SCHED_FIFO passes its policy on) and `nice` lower."""
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(nice)


def _serve(stdin: Any, stdout: Any) -> int:
    import pyarrow as pa
    import pyarrow.parquet  # now: the first record does not wait for its import

    # one thread of pyarrow's: the child shares the host with the loop and the emulator
    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)

    parent_gone = False

    def say(doc: dict) -> None:
        # A parent that died no longer reads the answers: the records are finalized anyway.
        nonlocal parent_gone
        if parent_gone:
            return
        try:
            stdout.write(json.dumps(doc, default=runlog._json_default, allow_nan=True).encode() + b"\n")
            stdout.flush()
        except BrokenPipeError:
            parent_gone = True
            with contextlib.suppress(OSError):  # nor at exit, when Python flushes stdout
                os.dup2(os.open(os.devnull, os.O_WRONLY), stdout.fileno())

    say({"ready": True, "pid": os.getpid(), "pyarrow": pa.__version__})
    for raw in stdin:
        try:
            req = json.loads(raw)
            ticket = req["ticket"]
            live, end_reason = req["live"], req["end_reason"]
            extra = req.get("summary_extra") or {}
        except (ValueError, KeyError, TypeError) as exc:
            say({"ticket": None, "ok": False, "error": f"malformed request: {exc}"})
            continue
        try:
            path, summary = runlog.finalize_live(live, end_reason, extra)
        except Exception as exc:  # every failure is an answer, never the child's end
            msg = str(exc) if isinstance(exc, runlog.RunLogError) else f"{type(exc).__name__}: {exc}"
            kept = f" (its live files stay: {live})" if Path(live).exists() else ""
            say({"ticket": ticket, "ok": False, "error": msg + kept})
        else:
            say({"ticket": ticket, "ok": True, "path": str(path), "summary": summary})
    return 0


def main(argv: list[str] | None = None) -> int:
    """The finalizer child: requests on stdin, answers on stdout (see the module)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m hil.data.finalizer", description=__doc__.split("\n\n")[0])
    p.add_argument("--nice", type=int, default=DEFAULT_NICE, help="lower the priority by this much")
    args = p.parse_args(argv)

    def orphaned() -> None:
        # The parent is gone: our stdin ends once its write end is closed, and the loop
        # below finishes what it was given. A finalization that hangs gets this long.
        def give_up() -> None:
            time.sleep(ORPHAN_GRACE_S)
            os._exit(3)

        threading.Thread(target=give_up, name="finalizer-orphan-grace", daemon=True).start()

    watch_parent(on_orphaned=orphaned)
    _lower_priority(max(0, min(19, args.nice)))
    return _serve(sys.stdin.buffer, sys.stdout.buffer)


if __name__ == "__main__":
    sys.exit(main())
