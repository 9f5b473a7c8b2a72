"""Many `python -m MODULE ARGS...` commands, each in a process of its own, without paying the
interpreter's start-up and imports for each: one warm interpreter imports the modules given
once, then forks a child per command; the child runs the module as `python -m` does
(`runpy.run_module(..., run_name="__main__", alter_sys=True)`), with its own stdin (/dev/null),
stdout and stderr, working directory, environment, argv and exit code, and leaves as the
interpreter does (SystemExit's code, an uncaught exception's traceback through sys.excepthook
and exit code 1, non-daemon threads joined, atexit handlers, flushed streams) but for the
teardown of every module, skipped (`os._exit`): it would write to every page the child shares
with the warm interpreter, which costs more than the command itself. Checked against fresh
`python -m` processes on every case of test_bad_input.py: the same exit codes, stdout and
stderr, to the byte.

The warm interpreter is a fresh subprocess with no Python thread of its own (never this test
process, which may have threads: forking those is unsafe), and runs up to `jobs` children at
once. Used where a test runs tens of short commands (tests/integration/test_bad_input.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

SERVER = r"""
import atexit, gc, json, os, runpy, signal, sys, threading, time
for name in sys.argv[3:]:
    __import__(name)
assert threading.active_count() == 1, "a thread started by an import: forking is unsafe"
jobs, timeout = int(sys.argv[1]), float(sys.argv[2])
gc.freeze()  # the imported objects: a child's collections leave their pages shared


def serve():
    todo = [json.loads(line) for line in sys.stdin]  # every command, up to EOF
    running = {}
    while todo or running:
        while todo and len(running) < jobs:
            req = todo.pop(0)
            pid = os.fork()
            if pid == 0:
                return req  # the child: leaves the server, runs the command below
            running[pid] = (req["id"], time.monotonic())
        pid, status = os.waitpid(-1, os.WNOHANG)
        if pid == 0:
            for p, (_, t0) in running.items():
                if time.monotonic() - t0 > timeout:
                    os.kill(p, signal.SIGKILL)
            time.sleep(0.002)
            continue
        ident, t0 = running.pop(pid)
        code = os.waitstatus_to_exitcode(status)
        print(json.dumps({"id": ident, "code": code, "s": time.monotonic() - t0}), flush=True)
    return None


req = serve()
if req is None:
    sys.exit(0)
null = os.open(os.devnull, os.O_RDONLY)
os.dup2(null, 0)
for fd, path in ((1, req["stdout"]), (2, req["stderr"])):
    os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644), fd)
os.chdir(req["cwd"])
os.environ.clear()
os.environ.update(req["env"])
sys.argv = [req["module"], *req["argv"]]
code = 0
try:
    runpy.run_module(req["module"], run_name="__main__", alter_sys=True)
except SystemExit as exc:  # as the interpreter reads it
    code = exc.code
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
except BaseException:
    sys.excepthook(*sys.exc_info())
    code = 1
# The interpreter's exit but its teardown of every module (which would write to, and so copy,
# every page shared with the server): non-daemon threads joined, atexit handlers, streams.
threading._shutdown()
atexit._run_exitfuncs()
for stream in (sys.stdout, sys.stderr):
    stream.flush()
os._exit(code)
"""


@dataclass(frozen=True)
class Command:
    id: str
    module: str
    argv: Sequence[str]
    out_dir: Path  # its stdout and stderr files go here


def run_forked(
    commands: Iterable[Command],
    preload: Sequence[str],
    *,
    cwd: Path,
    env: Mapping[str, str] | None = None,
    jobs: int = 2,
    timeout_s: float = 120.0,
) -> dict[str, subprocess.CompletedProcess]:
    """Run every command (see the module docstring); {id: CompletedProcess with its text output}.
    A command still running after `timeout_s` is killed (exit code -9)."""
    env = dict(os.environ if env is None else env)
    commands = list(commands)
    reqs = []
    for c in commands:
        c.out_dir.mkdir(parents=True, exist_ok=True)
        reqs.append(
            {
                "id": c.id,
                "module": c.module,
                "argv": list(c.argv),
                "cwd": str(cwd),
                "env": env,
                "stdout": str(c.out_dir / "stdout"),
                "stderr": str(c.out_dir / "stderr"),
            }
        )
    server = subprocess.run(
        [sys.executable, "-c", SERVER, str(jobs), str(timeout_s), *preload],
        input="".join(json.dumps(r) + "\n" for r in reqs),
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=timeout_s * len(reqs) / max(1, jobs) + 120,
    )
    assert server.returncode == 0, f"fork server failed ({server.returncode}): {server.stderr[-3000:]}"
    codes = {d["id"]: d["code"] for d in map(json.loads, server.stdout.splitlines())}
    assert set(codes) == {c.id for c in commands}, (sorted(codes), server.stderr[-3000:])
    return {
        c.id: subprocess.CompletedProcess(
            [sys.executable, "-m", c.module, *c.argv],
            codes[c.id],
            (c.out_dir / "stdout").read_text(),
            (c.out_dir / "stderr").read_text(),
        )
        for c in commands
    }
