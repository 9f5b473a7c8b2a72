"""Tuning trials as jobs of a live rig (`hil serve`): the robot is brought up once and held
between trials, and every trial is one `run` job over the control plane, scored by the service
itself (issue 19, point 4: "the paper tuned on the robot").

    target = ServeTarget(rig="lab1", connect="tcp/127.0.0.1:7449")      # a running hil serve
    target = ServeTarget(config="rig.toml")    # a lockstep rig of this host, started here
    ev = ServeEvaluator(target, out_dir)      # ev(kind, gains, scenario) -> the indices
    ...
    ev.close()

A trial is `{"controller", "gains", "trajectory", "cycles", "guard", "at_rest_rad_s"}`; the
service prepares it, starts it bumpless from the hold law once the robot is at rest, scores
its tracking rows when its record is finalized (the same `hil.data.metrics.tracking_indices`
as the direct loop and `run_rig`), and holds the robot where the job left it until the next
one. The job's guard (the path's box plus a margin, a tracking error) ends a diverging trial
to the hold law before the supervisor's limits are reached: the rig goes on to the next trial.

If the supervisor stops the service anyway, a rig commanded by address (`rig=`) ends the tune
(re-arming a real robot after a safety stop is the operator's decision), while a rig this
process started (`config=`) is started again and the trial counts as failed.

What such a tune still depends on: the hold between trials (its length varies with the time the
tuner takes to ask the next one, in lockstep too), so a trial starts from the pose where the
hold law holds the robot, as a trial on a real robot does; the tune is deterministic to the
extent that pose is (docs/fair-comparison.md measures it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.procs import child_popen_kwargs, stop_child

__all__ = ["ServeEvaluator", "ServeTarget", "ServeTrialError"]

# The job's own envelope of a tuning trial: the margin of the path's box (the envelope the
# rig tuner of `run_rig` trials narrowed the workspace to), and a tracking error of a third of
# the supervisor's default 0.15 rad: the hold law takes a diverging trial early enough that its
# braking (kp 120 N m/rad) rarely carries the arm into the joint range. 0.05 rad at a rear arm
# is ~15 mm at the plate: no gain set near an optimum comes close.
DEFAULT_GUARD = {"workspace_margin_m": 0.03, "tracking_error_rad": 0.05}
AT_REST_RAD_S = 0.01  # a trial starts when every joint is this slow (the hold law brings it there)
POLL_S = 0.005  # the job's status is asked this often (each ask is a command of the loop)
START_TIMEOUT_S = 120.0  # a started rig answers its control plane within this


_NOT_STARTED = object()  # a trial the rig stopped before it began: asked again


class ServeTrialError(RuntimeError):
    """The rig cannot run trials any more (its service stopped, or does not answer)."""


@dataclass(frozen=True)
class ServeTarget:
    """Where the trials run: a running service (`rig`, `connect` and credentials), or a rig
    config this process starts as `hil serve` (`config`: its [rig] name and [telemetry] listen
    endpoint are the ones commanded). `trajectory` (a [trajectory] table) and `cycles` (path
    cycles) make every trial's path: None keeps the service's own; `guard` is the trial's
    JobGuard table (None: none); `at_rest_rad_s`: the trial starts once every joint is at most
    this fast (None: at once); `trial_timeout_s` bounds one trial's wall time."""

    rig: str | None = None
    connect: str | None = None
    config: str | None = None
    user: str | None = None
    password_file: str | None = None
    cert: str | None = None
    key: str | None = None
    ca: str | None = None
    trajectory: dict[str, Any] | None = None
    cycles: int | None = 1
    guard: dict[str, float] | None = dataclasses.field(default_factory=lambda: dict(DEFAULT_GUARD))
    at_rest_rad_s: float | None = AT_REST_RAD_S
    trial_timeout_s: float = 120.0

    def __post_init__(self) -> None:
        if (self.rig is None) == (self.config is None):
            raise ValueError(
                "a serve target is a running rig (rig=...) or a rig config to start (config=...)"
            )
        if self.cycles is not None and (
            isinstance(self.cycles, bool) or not isinstance(self.cycles, int) or self.cycles < 1
        ):
            raise ValueError(f"cycles = {self.cycles!r}: a positive integer")
        if not (isinstance(self.trial_timeout_s, int | float) and self.trial_timeout_s > 0):
            raise ValueError(f"trial_timeout_s = {self.trial_timeout_s!r}: a positive number of seconds")
        if self.guard is not None:
            from hil.control.service import CommandError, JobGuard

            try:
                JobGuard.parse(self.guard)
            except CommandError as exc:
                raise ValueError(str(exc)) from None

    def label(self) -> str:
        return f"serve:{self.rig}" if self.rig else f"serve-config:{self.config}"


def _endpoint_of(cfg: Any) -> str:
    listen = list(cfg.telemetry.listen or [])
    if not listen:
        raise ValueError(f"{cfg.source}: [telemetry] listen gives no endpoint to command the rig at")
    return str(listen[0])


class ServeEvaluator:
    """`ev(kind, gains, scenario)`: one trial as a job of the target's service (the scenario is
    ignored: the path is the target's). Counts trials, restarts and the wall time they took."""

    def __init__(self, target: ServeTarget, out_dir: str | Path) -> None:
        self.target = target
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.proc: subprocess.Popen | None = None
        self.client: Any = None
        self.trials = 0
        self.restarts = 0
        self._starts = 0
        self.trial_wall_s = 0.0
        if target.config is not None:
            from hil.rig import rigconfig

            cfg = rigconfig.load(target.config)
            if not cfg.control.enabled:
                raise ValueError(f"{target.config}: [control] enabled = false: its jobs cannot be commanded")
            self._rig, self._connect = cfg.rig.name, _endpoint_of(cfg)
            self._start()
        else:
            self._rig, self._connect = str(target.rig), target.connect
            self._client()
            self._status()  # reachable now, or a clear error before any trial

    # ------------------------------------------------------------------ the rig
    def _client(self) -> Any:
        from hil.telemetry.control_client import ControlClient

        if self.client is None:
            t = self.target
            kw = {"connect": self._connect} if self._connect else {}
            self.client = ControlClient(
                self._rig, user=t.user, password_file=t.password_file, cert=t.cert, key=t.key, ca=t.ca, **kw
            )
        return self.client

    def _start(self) -> None:
        """`hil serve` of the target's config, its output in out_dir/serve-<n>.log; returns
        once its control plane answers."""
        n = self._starts
        self._starts += 1
        log = open(self.out / f"serve-{n}.log", "w")  # noqa: SIM115 - the child's, closed with it
        cmd = [sys.executable, "-m", "hil", "serve", "--config", str(self.target.config), "--out",
               str(self.out / f"serve-{n}")]  # fmt: skip
        # a child of this process: it ends with the tuner, never left holding the robot alone
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, **child_popen_kwargs())
        log.close()
        deadline = time.monotonic() + START_TIMEOUT_S
        from hil.telemetry.control_client import ControlError

        while True:
            if self.proc.poll() is not None:
                raise ServeTrialError(
                    f"hil serve --config {self.target.config} ended with exit code {self.proc.returncode} "
                    f"before answering (its output: {self.out / f'serve-{n}.log'})"
                )
            try:
                st = self._client().status()
                if st.get("ok") and st.get("state") == "idle":  # brought up, the hold law holds it
                    return
            except ControlError:
                pass
            if time.monotonic() > deadline:
                stop_child(self.proc, timeout_s=30.0)
                raise ServeTrialError(
                    f"hil serve --config {self.target.config}: no answer in {START_TIMEOUT_S:g} s"
                )
            time.sleep(0.1)

    def _status(self) -> dict[str, Any]:
        from hil.telemetry.control_client import ControlError

        try:
            return self._client().status()
        except ControlError as exc:
            raise ServeTrialError(f"the rig {self._rig!r} does not answer: {exc}") from None

    def _stopped(self, why: str) -> dict[str, Any]:
        """The service stopped during a trial: a rig this process owns is started again (the
        trial failed), one commanded by address ends the tune."""
        if self.target.config is None:
            raise ServeTrialError(f"the rig {self._rig!r} stopped during a trial ({why}): tuning ends here")
        if self.proc is not None:
            try:
                self.proc.wait(timeout=60)  # it ramps down and disables on its own
            except subprocess.TimeoutExpired:
                stop_child(self.proc, timeout_s=30.0)
        self.restarts += 1
        self._start()
        return {"failed": True, "reason": f"supervisor: {why}"}

    def _stop_text(self) -> str:
        from hil.telemetry.control_client import ControlError

        try:
            st = self._client().status()["status"]
            return f"safety stop: {st.get('stop_flags')}"
        except (ControlError, KeyError, TypeError):
            return "safety stop"

    # ------------------------------------------------------------------ one trial
    def __call__(self, kind: str, gains: dict[str, float], _scenario: Any = None) -> dict[str, Any]:

        t = self.target
        args: dict[str, Any] = {"controller": kind, "gains": dict(gains)}
        if t.trajectory is not None:
            args["trajectory"] = dict(t.trajectory)
        if t.cycles is not None:
            args["cycles"] = t.cycles
        if t.guard is not None:
            args["guard"] = dict(t.guard)
        if t.at_rest_rad_s is not None:
            args["at_rest_rad_s"] = t.at_rest_rad_s
        t0 = time.perf_counter()
        self.trials += 1
        try:
            # A stop before the job started (in the hold after an earlier trial, or while this
            # one waited for the robot to rest) is not this trial's: the rig is started again
            # and the trial asked once more.
            for _attempt in range(2):
                res = self._one_trial(args)
                if res is not _NOT_STARTED:
                    return res
            return {"failed": True, "reason": "the rig stopped twice before the trial could start"}
        finally:
            self.trial_wall_s += time.perf_counter() - t0

    def _one_trial(self, args: dict[str, Any]) -> Any:
        from hil.telemetry.control_client import ControlError

        t = self.target
        try:
            reply = self._client().command("run", **args)
        except ControlError as exc:
            self._stopped(f"no answer to run: {exc}")
            return _NOT_STARTED
        if not reply.get("ok"):
            err = str(reply.get("error", ""))
            if "safety stop" in err or "loop is in" in err:
                self._stopped(err)
                return _NOT_STARTED
            return {"failed": True, "reason": f"refused: {err}"}
        job = int(reply["job"])
        deadline = time.monotonic() + t.trial_timeout_s
        while True:
            try:
                got = self._client().command("status", job=job)
            except ControlError as exc:  # the rig is gone: counted as this trial's stop
                return self._stopped(f"no answer during job {job}: {exc}")
            entry = got.get("job") or {}
            end = entry.get("end_reason")
            if end is not None and "result" not in entry:
                if end == "refused: the service was stopping":
                    self._stopped(self._stop_text())
                    return _NOT_STARTED
                if end.startswith(("refused", "aborted")):
                    return {"failed": True, "reason": end}
            if "result" in entry:
                res = dict(entry["result"])
                if end != "completed" and not res.get("failed"):
                    res = {"failed": True, "reason": str(end)}
                return res
            if got.get("state") in ("stopping", "disable"):  # the supervisor stopped the service
                failed = self._stopped(self._stop_text())
                # while the job still waited for rest: not this trial's stop
                return _NOT_STARTED if entry.get("start_cycle") is None else failed
            if time.monotonic() > deadline:
                with contextlib.suppress(ControlError):
                    self._client().command("hold")
                return {"failed": True, "reason": f"trial time guard: {t.trial_timeout_s:g} s"}
            time.sleep(POLL_S)

    def close(self) -> None:
        """Shut a rig this process started down (exit 0 expected); a commanded one keeps running."""
        from hil.telemetry.control_client import ControlError

        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ControlError):
                self._client().shutdown()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                stop_child(self.proc, timeout_s=30.0)
        if self.client is not None:
            self.client.close()
            self.client = None
