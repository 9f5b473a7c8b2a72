"""Slow, supervised motion for commissioning: `hil drives zero` and `hil drives jog`.

Both run the drives through the same cyclic master as a run (SYNC, RPDO torque, TPDO
position), but at a low torque limit written to the drives themselves (0x6072, so a wrong sign
or a runaway is bounded by the drive, not by this process) and with a soft PD hold (plus the
model's gravity torque once the zero is known). A `DeadMan` is asked every cycle: when it lets
go (stdin closed, the key released, the client's heartbeat gone) the reference freezes where
the robot is and the drives are disabled after `stop_s`; nothing moves again until asked.

Zero (`find_zero`), with the arms at a known pose q_known (against the mechanical stops, or a
jig at q = 0):
1. read every drive's position by SDO (drives disabled): c0;
2. direction: enable with a PD hold at c0 in the drive's own axis (which needs no direction:
   in the model's axis it is a PD with the same gains whatever the sign), so soft that the
   arm sags under gravity by about `sag_rad`; the model says which way gravity pulls at
   q_known (G(q_known)), the drive says which way its counts went: direction = their sign;
3. offset = c0 - direction x q_known / (rad per count);
4. verify: with that zero, a PD with gravity feed-forward in the model's axis brings the arm
   back to q_known (a wrong direction would push it away); the plate position FK(q) measured
   there must be within `verify_tol_m` of FK(q_known).
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.bringup import bring_up_from_config
from drivers.cyclic import CyclicMaster
from drivers.errors import CyclicConfigError, DriverError
from hil.rig.rigconfig import RigConfig
from hil.robot import model


class MotionError(RuntimeError):
    """Commissioning motion refused or stopped: the message says why; the drives are disabled."""


# ---------------------------------------------------------------------- dead-man
class DeadMan:
    """Alive while it is fed within `timeout_s`; `feed()` from any thread, `alive()` each cycle."""

    def __init__(self, timeout_s: float = 0.3, why_dead: str = "released") -> None:
        self.timeout_s = timeout_s
        self._last = time.monotonic()
        self._closed = False
        self.why = ""
        self._why_dead = why_dead

    def feed(self) -> None:
        self._last = time.monotonic()

    def close(self, why: str) -> None:
        self.why = why
        self._closed = True

    def alive(self) -> bool:
        if self._closed:
            return False
        if time.monotonic() - self._last > self.timeout_s:
            self.why = self.why or f"dead-man {self._why_dead} (nothing for {self.timeout_s:g} s)"
            return False
        return True


class Always(DeadMan):
    """No dead-man (tests, a move the caller supervises itself)."""

    def alive(self) -> bool:
        return not self._closed


def stdin_deadman(timeout_s: float = 0.3, stream=None) -> DeadMan:
    """Fed by every byte on stdin: a held key auto-repeats (about 30 per second on a
    terminal, which this puts in cbreak mode), a pipe sends what it wants; end of file or
    `timeout_s` without a byte stops the motion."""
    stream = stream if stream is not None else sys.stdin.buffer
    dm = DeadMan(timeout_s, "key released")
    fd = stream.fileno()
    restore = None
    try:
        import termios
        import tty

        if sys.stdin.isatty() and fd == sys.stdin.fileno():
            old = termios.tcgetattr(fd)
            tty.setcbreak(fd)
            restore = (termios, fd, old)
    except (ImportError, OSError, ValueError):
        pass

    def reader() -> None:
        import os

        try:
            while True:
                b = os.read(fd, 64)
                if not b:
                    dm.close("dead-man: stdin closed")
                    return
                dm.feed()
        except OSError as exc:
            dm.close(f"dead-man: stdin error {exc}")

    threading.Thread(target=reader, name="deadman-stdin", daemon=True).start()
    dm.restore = restore  # type: ignore[attr-defined]
    return dm


def udp_deadman(port: int, timeout_s: float = 0.3) -> DeadMan:
    """Fed by every datagram on 127.0.0.1:`port` (a client's heartbeat): loopback only."""
    import socket

    dm = DeadMan(timeout_s, "client heartbeat stopped")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.1)

    def reader() -> None:
        while not dm._closed:
            try:
                sock.recv(64)
                dm.feed()
            except TimeoutError:
                continue
            except OSError:
                return
        sock.close()

    threading.Thread(target=reader, name="deadman-udp", daemon=True).start()
    return dm


# ---------------------------------------------------------------------- the session
@dataclass(frozen=True)
class MotionOptions:
    torque_limit_nm: float = field(default=5.0, metadata={"range": (0.01, 50.0)})
    speed_rad_s: float = field(default=0.1, metadata={"range": (0.001, 1.0)})
    kp_nm_rad: float = 40.0
    kd_nm_s_rad: float = 1.5
    stop_s: float = 0.3  # hold where it is after the dead-man let go, then disable
    # The SYNC period of a commissioning move (written to 0x1006 for it): a slow move needs no
    # 1 kHz, and 4 ms leave this Python loop (and an emulator in its process) room on a busy
    # host; the soft gains are stable there (kp dt^2 / J = 0.08, kd dt / J = 0.7 for the arm).
    period_s: float = 0.004
    max_missing_cycles: int = 10  # samples missing in a row that stop the move (40 ms)
    enable_timeout_s: float = 2.0


class MotionSession:
    """Bring-up at a low torque limit and a cyclic master, paced at the drives' period.
    `axis`: "model" (the config's zero and direction) or "drive" (raw counts, direction +1)."""

    def __init__(self, bus, cfg: RigConfig, opts: MotionOptions, deadman: DeadMan, *, axis: str = "model",
                 log: Callable[[str], None] = print) -> None:  # fmt: skip
        self.bus, self.cfg, self.opts, self.deadman, self.log = bus, cfg, opts, deadman, log
        self.axis = axis
        self.params = cfg.robot
        self._p = cfg.robot.as_array()
        self.period = opts.period_s
        self.master: CyclicMaster | None = None
        self._M = np.zeros((3, 3))
        self._c = np.zeros(3)
        self._G = np.zeros(3)

    def __enter__(self) -> MotionSession:
        d = self.cfg.drives
        if self.axis == "drive":
            d = dataclasses.replace(d, position_offset_counts=(), direction=())
        d = dataclasses.replace(d, max_torque_nm=self.opts.torque_limit_nm, period_s=self.opts.period_s)
        try:
            infos = bring_up_from_config(self.bus, d, self.cfg.can.bitrate)
            self.master = CyclicMaster.from_bring_up(
                self.bus,
                d.to_layout(),
                infos,
                heartbeat_timeout_ms=d.heartbeat_timeout_ms,
                state_timeout_cycles=d.state_timeout_cycles,
                master_heartbeat=d.master_heartbeat(),
                spin_ns=0,
            )
        except (DriverError, CyclicConfigError) as exc:
            raise MotionError(f"drive bring-up failed: {exc}") from exc
        self._next = time.monotonic()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.master is not None:
            try:
                self.disable()
            finally:
                self.master.close()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q) of the model [N m] (what holds the arms still against gravity)."""
        model.dynamics_terms_kernel(self._p, q, np.zeros(3), self._M, self._c, self._G)
        return self._G.copy()

    def cycle(self, tau: np.ndarray | None):
        """One period: SYNC, the samples, then the torques (None: zero); paced on the clock."""
        m = self.master
        self._next += self.period
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self._next = time.monotonic()
        m.send_sync()
        fb = m.collect(time.monotonic_ns() + int(self.period * 0.8e9))
        m.send_torques(np.zeros(3) if tau is None else tau)
        for ev in m.supervisor.drain():
            text = str(ev)
            if "drive state:" not in text and "walk done:" not in text:  # the walk itself is expected
                self.log(f"event: {text}")
        return fb

    def sample(self):
        return self.cycle(None)

    def enable(self, hold: Callable[[object], np.ndarray]) -> object:
        """Walk every drive to Operation enabled, holding with `hold(fb)` as each comes up."""
        m = self.master
        m.enable()
        end = time.monotonic() + self.opts.enable_timeout_s
        fb = self.sample()
        while not m.all_enabled:
            if time.monotonic() > end:
                states = ", ".join(f"node {n}: {s.value}" for n, s in zip(m.node_ids, fb.state, strict=True))
                raise MotionError(
                    f"the drives did not reach Operation enabled in {self.opts.enable_timeout_s} s ({states})"
                )
            fb = self.cycle(hold(fb))
        return fb

    def disable(self) -> None:
        m = self.master
        m.disable()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            fb = self.cycle(None)
            if not fb.enabled_mask:
                break

    def stopped(self) -> str | None:
        return None if self.deadman.alive() else (self.deadman.why or "dead-man released")

    def check_feedback(self, fb) -> None:
        # an odd late sample is held (as in a run); several in a row stop the move
        max_missing = self.opts.max_missing_cycles
        self._missing = 0 if fb.all_fresh else getattr(self, "_missing", 0) + 1
        if self._missing >= max_missing:
            raise MotionError(
                f"feedback lost during the move (no fresh TPDO1 for {max_missing} cycles): stopped"
            )
        if self.master.fb.enabled_mask != (1 << self.master.n) - 1:
            states = ", ".join(
                f"node {n}: {s.value}" for n, s in zip(self.master.node_ids, fb.state, strict=True)
            )
            raise MotionError(f"a drive left Operation enabled during the move ({states}): stopped")


def pd(
    q_ref: np.ndarray, fb, kp: np.ndarray | float, kd: float, limit: float, ff: np.ndarray | None = None
) -> np.ndarray:
    tau = kp * (q_ref - fb.q_rad) - kd * fb.qd_rad_s
    if ff is not None:
        tau = tau + ff
    return np.clip(tau, -limit, limit)


# ---------------------------------------------------------------------- jog
@dataclass
class JogResult:
    q_start: np.ndarray
    q_end: np.ndarray
    q_target: np.ndarray
    reached: bool
    stopped_by: str | None
    cycles: int


def jog(
    s: MotionSession, target: np.ndarray, *, tolerance_rad: float = 0.005, settle_s: float = 0.3
) -> JogResult:
    """Move to the joint target `target` along a straight line at `speed_rad_s`, with a soft PD
    and the model's gravity torque; stops (hold, then disable) when the dead-man lets go."""
    o = s.opts
    lim = s.cfg.safety
    target = np.asarray(target, dtype=float)
    if np.any(target < lim.joint_min_rad) or np.any(target > lim.joint_max_rad):
        raise MotionError(
            f"target q = {np.round(target, 4).tolist()} rad is outside safety.joint_min_rad/joint_max_rad "
            f"[{lim.joint_min_rad}, {lim.joint_max_rad}]"
        )
    try:
        model.fk(s.params, target)
    except model.ModelError as exc:
        raise MotionError(f"target q = {np.round(target, 4).tolist()} rad: {exc}") from exc
    fb = s.sample()
    q0 = fb.q_rad.copy()
    s.enable(lambda f: pd(q0, f, o.kp_nm_rad, o.kd_nm_s_rad, o.torque_limit_nm, s.gravity(f.q_rad)))
    dist = float(np.abs(target - q0).max())
    steps = max(1, math.ceil(dist / (o.speed_rad_s * s.period)))
    k = 0
    settle = 0
    q_ref = q0.copy()
    stopped = None
    n = 0
    while True:
        stopped = s.stopped()
        if stopped:
            q_hold = fb.q_rad.copy()
            end = time.monotonic() + o.stop_s
            while time.monotonic() < end:
                fb = s.cycle(
                    pd(q_hold, fb, o.kp_nm_rad, o.kd_nm_s_rad, o.torque_limit_nm, s.gravity(fb.q_rad))
                )
            break
        k = min(k + 1, steps)
        q_ref = q0 + (target - q0) * (k / steps)
        fb = s.cycle(pd(q_ref, fb, o.kp_nm_rad, o.kd_nm_s_rad, o.torque_limit_nm, s.gravity(fb.q_rad)))
        n += 1
        s.check_feedback(fb)
        if k == steps:
            settle += 1
            if settle * s.period >= settle_s:
                break
    q_end = fb.q_rad.copy()
    reached = stopped is None and float(np.abs(q_end - target).max()) <= tolerance_rad
    return JogResult(q0, q_end, target, reached, stopped, n)


# ---------------------------------------------------------------------- zero
@dataclass
class ZeroResult:
    counts_at_pose: list[int]
    sag_counts: list[int]
    direction: list[int]
    offset_counts: list[int]
    q_known: list[float]
    q_verified: list[float]
    x_error_m: float


def find_zero(s: MotionSession, q_known: np.ndarray, *, sag_rad: float = 0.03, settle_s: float = 0.6,
              min_sag_rad: float = 0.004, verify_tol_m: float = 0.001) -> ZeroResult:  # fmt: skip
    """The zero procedure of the module docstring on a session in the drive's axis."""
    assert s.axis == "drive"
    o = s.opts
    q_known = np.asarray(q_known, dtype=float)
    try:
        x_known = model.fk(s.params, q_known)
    except model.ModelError as exc:
        raise MotionError(f"known pose q = {q_known.tolist()}: {exc}") from exc
    scal = s.master.scalings
    k = np.array([sc.rad_per_count for sc in scal])
    fb = s.sample()
    c0 = fb.pos_counts.copy()
    G = s.gravity(q_known)
    if np.any(np.abs(G) > 0.8 * o.torque_limit_nm):
        raise MotionError(
            f"holding the arms at the known pose needs {np.round(np.abs(G), 2).tolist()} N m, above 80 % "
            f"of the torque limit {o.torque_limit_nm} N m: raise --torque-limit"
        )
    # 2. the sag under a soft hold at c0 in the drive's axis
    kp = np.maximum(np.abs(G) / sag_rad, 2.0)
    hold_ref = c0 * k
    law = lambda f: pd(hold_ref, f, kp, o.kd_nm_s_rad, o.torque_limit_nm)  # noqa: E731
    fb = s.enable(law)
    end = time.monotonic() + settle_s
    while time.monotonic() < end:
        if s.stopped():
            raise MotionError(f"zero stopped: {s.stopped()}")
        fb = s.cycle(law(fb))
        s.check_feedback(fb)
    sag = fb.pos_counts - c0
    expected = -np.sign(G)  # the model's sag direction: q - q0 = -G / kp
    direction = []
    for i in range(3):
        moved = abs(sag[i]) * k[i]
        if moved < min_sag_rad or expected[i] == 0:
            raise MotionError(
                f"joint {i + 1} (node {s.master.node_ids[i]}) sagged {moved:.4f} rad under a soft hold, too "
                "little to tell its direction: is its brake on, or the arm blocked?"
            )
        direction.append(int(np.sign(sag[i]) * expected[i]))
    offset = [int(c0[i] - round(direction[i] * q_known[i] / k[i])) for i in range(3)]
    # 4. back to q_known with the found zero and gravity feed-forward (in the model's axis)
    d = np.array(direction)

    def q_of(f) -> np.ndarray:
        return d * (f.pos_counts - np.array(offset)) * k

    def back(f) -> np.ndarray:
        q = q_of(f)
        qd = d * f.qd_rad_s
        tau_model = np.clip(
            o.kp_nm_rad * (q_known - q) - o.kd_nm_s_rad * qd + s.gravity(q),
            -o.torque_limit_nm,
            o.torque_limit_nm,
        )
        return d * tau_model  # the drive's axis

    end = time.monotonic() + max(settle_s, 0.8)
    while time.monotonic() < end:
        if s.stopped():
            raise MotionError(f"zero stopped: {s.stopped()}")
        fb = s.cycle(back(fb))
        s.check_feedback(fb)
    q_v = q_of(fb)
    try:
        x_err = float(np.linalg.norm(model.fk(s.params, q_v) - x_known))
    except model.ModelError as exc:
        raise MotionError(f"verification: the measured pose q = {q_v.tolist()} rad: {exc}") from exc
    if x_err > verify_tol_m:
        raise MotionError(
            f"verification failed: with offsets {offset} and directions {direction} the plate is "
            f"{x_err * 1000:.2f} mm from the known pose (tol. {verify_tol_m * 1000:g} mm): nothing written"
        )
    return ZeroResult([int(c) for c in c0], [int(v) for v in sag], direction, offset, q_known.tolist(),
                      q_v.tolist(), x_err)  # fmt: skip


def write_zero(src: Path | None, dst: Path, offsets: list[int], directions: list[int]) -> str:
    """A copy of the config `src` (None: an empty one) with [drives] position_offset_counts and
    direction set (existing lines replaced, the rest of the file kept as written)."""
    text = src.read_text() if src is not None else ""
    lines = {
        "position_offset_counts": f"position_offset_counts = [{', '.join(str(o) for o in offsets)}]",
        "direction": f"direction = [{', '.join(str(d) for d in directions)}]",
    }
    m = re.search(r"(?m)^\[drives\]\s*$", text)
    if m is None:
        text = text.rstrip("\n") + "\n\n[drives]\n" + "\n".join(lines.values()) + "\n"
    else:
        start = m.end()
        nxt = re.search(r"(?m)^\[", text[start:])
        end = start + nxt.start() if nxt else len(text)
        body = text[start:end]
        for key, line in list(lines.items()):
            body, n = re.subn(rf"(?m)^{key}\s*=.*$", line, body)
            if n:
                del lines[key]
        if lines:
            body = "\n" + "\n".join(lines.values()) + body
        text = text[:start] + body + text[end:]
    stamp = "# position_offset_counts and direction written by `hil drives zero`\n"
    dst.write_text(stamp + text if not text.startswith(stamp) else text)
    return text
