"""The first-run check: before the first tracking run on real drives (rig.target = "drives").

A rig whose drives were just commissioned must not go from `hil drives jog` straight to the
paper's 2.5 G trajectory. Before a run on target = "drives" this checks, before anything
moves (`refusal`, raised by hil.rig.runner as a RigError with exit code 2, every problem
listed, right after the bus census: before this master sends anything):
- the zero is set: drives.position_offset_counts and drives.direction are given (by `hil
  drives zero`), not left to their defaults;
- the limits are plausible: the software torque limit within the drives' (0x6072), joint
  limits inside the model's range and ordered, the tracking-error limit of a first run;
- the first run is slow: until a run of this rig with this zero has completed, the
  trajectory at most `SLOW_ACCEL_G` and the approach at most `SLOW_APPROACH_RAD_S`
  (`hil run --first-run` sets both, and one cycle).
A completed slow run leaves a stamp next to the config (`<config>.first-run.json`, with the
zero and the drives' identity it ran with); later runs of the same zero skip the slow-run
rule. It is skipped only explicitly: `hil run --skip-first-run-check` or
`[drives] first_run_check = false` (e.g. a sim-target in another terminal standing in for
the drives).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from hil.rig.rigconfig import RigConfig

SLOW_ACCEL_G = 0.5
SLOW_APPROACH_RAD_S = 0.2
MAX_FIRST_TRACKING_ERROR_RAD = 0.3


def applies(cfg: RigConfig) -> bool:
    return cfg.rig.target == "drives" and cfg.drives.first_run_check


def stamp_path(cfg: RigConfig) -> Path | None:
    src = Path(cfg.source)
    return src.with_name(src.name + ".first-run.json") if src.is_file() else None


def _zero(cfg: RigConfig) -> dict[str, Any]:
    d = cfg.drives
    return {
        "node_ids": list(d.node_ids),
        "position_offset_counts": list(d.position_offset_counts),
        "direction": list(d.direction),
    }


def passed_before(cfg: RigConfig) -> bool:
    p = stamp_path(cfg)
    if p is None or not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("zero") == _zero(cfg)
    except (OSError, ValueError):
        return False


def problems(cfg: RigConfig) -> list[str]:
    """Every reason this run must not be the first one on the drives (empty: it may)."""
    d, s, lo, t = cfg.drives, cfg.safety, cfg.loop, cfg.trajectory
    out = []
    if not d.position_offset_counts or not d.direction:
        out.append(
            "the zero is not set (drives.position_offset_counts, drives.direction): put the arms at a "
            "known pose and run `hil drives zero --config F --out F.zeroed.toml`"
        )
    if s.torque_limit_nm > d.max_torque_nm:
        out.append(
            f"safety.torque_limit_nm {s.torque_limit_nm} is above the drives' limit drives.max_torque_nm "
            f"{d.max_torque_nm} (0x6072): the drive would clip before the software limit acts"
        )
    if not -math.pi / 2 <= s.joint_min_rad < s.joint_max_rad <= math.pi / 2 + 0.2:
        out.append(
            f"joint limits [{s.joint_min_rad}, {s.joint_max_rad}] rad: expected inside [-pi/2, pi/2 + 0.2] "
            "and ordered; check them against the mechanical stops"
        )
    if s.tracking_error_limit_rad > MAX_FIRST_TRACKING_ERROR_RAD:
        out.append(
            f"safety.tracking_error_limit_rad {s.tracking_error_limit_rad} is above "
            f"{MAX_FIRST_TRACKING_ERROR_RAD} rad: a first run should stop early on a wrong zero"
        )
    fast = t.accel_g > SLOW_ACCEL_G or lo.approach_speed_rad_s > SLOW_APPROACH_RAD_S
    if fast and not passed_before(cfg):
        out.append(
            f"no slow run of this rig with this zero has completed yet: the first one at most "
            f"{SLOW_ACCEL_G} G and an approach at most {SLOW_APPROACH_RAD_S} rad/s (this one: "
            f"{t.accel_g} G, {lo.approach_speed_rad_s} rad/s): `hil run --config F --first-run`"
        )
    return out


def refusal(cfg: RigConfig) -> str | None:
    """The refusal of this run (None: it may go); hil.rig.runner raises it as a RigError with
    exit code 2 before anything opens or moves."""
    if not applies(cfg):
        return None
    found = problems(cfg)
    if not found:
        return None
    return (
        'first-run check on rig.target = "drives" failed, nothing moved:\n  - '
        + "\n  - ".join(found)
        + "\n(skip it only if you know why: hil run --skip-first-run-check, "
        "or drives.first_run_check = false)"
    )


def slow(cfg: RigConfig) -> RigConfig:
    """cfg as a first run: at most SLOW_ACCEL_G, an approach at SLOW_APPROACH_RAD_S, one cycle."""
    t = dataclasses.replace(cfg.trajectory, accel_g=min(cfg.trajectory.accel_g, SLOW_ACCEL_G), cycles=1)
    lo = dataclasses.replace(
        cfg.loop, approach_speed_rad_s=min(cfg.loop.approach_speed_rad_s, SLOW_APPROACH_RAD_S)
    )
    return cfg.replace(trajectory=t, loop=lo)


def record(cfg: RigConfig, exit_code: int, identities: list[str] | None = None) -> Path | None:
    """After a completed slow run: the stamp that later runs of this zero read."""
    if not applies(cfg) or exit_code != 0 or passed_before(cfg):
        return None
    if cfg.trajectory.accel_g > SLOW_ACCEL_G or cfg.loop.approach_speed_rad_s > SLOW_APPROACH_RAD_S:
        return None
    p = stamp_path(cfg)
    if p is None:
        return None
    try:
        stamp = {"zero": _zero(cfg), "accel_g": cfg.trajectory.accel_g, "drives": identities or []}
        p.write_text(json.dumps(stamp, indent=1))
    except OSError:
        return None
    return p
