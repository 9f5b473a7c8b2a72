"""Options of the emulated drives and of the emulator, as dataclasses with validation metadata.

`hil.config.load_section(EmulatorOptions, table, "emulator")` builds them from TOML; the
`range` / `choices` / `help` metadata of each field is what it checks and reports.
`__post_init__` checks the same ranges, so an options object built in code is checked too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal

from drivers import objects as obj
from hil.robot.model import DeltaParams
from hil.robot.plant import PlantOptions
from sim_target import faults as _faults

__all__ = ["DriveOptions", "EmulatorOptions", "FaultOptions", "OptionsError", "check_ranges"]


class OptionsError(ValueError):
    """An emulator or drive option out of its range, or an inconsistent combination."""


def check_ranges(instance: object) -> None:
    """Check every field of a dataclass against its `range` / `choices` metadata."""
    cls = type(instance).__name__
    for f in fields(instance):  # type: ignore[arg-type]
        value = getattr(instance, f.name)
        rng = f.metadata.get("range")
        choices = f.metadata.get("choices")
        if choices is not None and value not in choices:
            raise OptionsError(f"{cls}.{f.name} = {value!r}: must be one of {', '.join(map(repr, choices))}")
        if rng is None or value is None:
            continue
        values = value if isinstance(value, tuple) else (value,)
        lo, hi = rng
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise OptionsError(f"{cls}.{f.name} = {value!r}: must be a number")
            if isinstance(v, float) and not math.isfinite(v):
                raise OptionsError(f"{cls}.{f.name} = {value!r}: must be finite")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise OptionsError(f"{cls}.{f.name} = {value!r}: outside [{lo}, {hi}]")


@dataclass(frozen=True)
class DriveOptions:
    """Power-on values and monitoring thresholds of one emulated drive (all three share them)."""

    heartbeat_ms: int = field(
        default=100,
        metadata={"range": (0, 65535), "help": "power-on producer heartbeat time 0x1017 [ms], 0 = off"},
    )
    sync_timeout_cycles: int = field(
        default=10,
        metadata={
            "range": (1, 1000),
            "help": "SYNC loss: fault after this many communication cycle periods (0x1006) "
            "without SYNC, or this many consecutive SYNCs missing from the counter",
        },
    )
    rpdo_timeout_cycles: int = field(
        default=10,
        metadata={
            "range": (1, 1000),
            "help": "RPDO timeout: fault after this many SYNCs in a row without a torque RPDO "
            "while in Operation enabled",
        },
    )
    lockstep_sync_timeout_s: float = field(
        default=1.0,
        metadata={
            "range": (0.01, 3600.0),
            "help": "lockstep: wall-clock SYNC-loss timeout (the master may run slower than "
            "real time, so N periods of wall time would be a false alarm)",
        },
    )
    lockstep_heartbeat_timeout_s: float = field(
        default=1.0,
        metadata={
            "range": (0.01, 3600.0),
            "help": "lockstep: shortest wall-clock heartbeat consumer timeout (0x1016 times "
            "shorter than this are taken as this): a lockstep master is not real time, and a "
            "drive that faults because the machine was busy would make runs depend on the load",
        },
    )
    quick_stop_damping_nm_s: float = field(
        default=2.0,
        metadata={"range": (0.0, 1000.0), "help": "quick stop: braking torque per rad/s [N m s]"},
    )
    quick_stop_standstill_rad_s: float = field(
        default=0.05,
        metadata={
            "range": (0.0, 100.0),
            "help": "quick stop (codes 1-4) ends in Switch on disabled below this speed [rad/s]",
        },
    )
    quick_stop_timeout_s: float = field(
        default=0.5,
        metadata={
            "range": (0.0, 60.0),
            "help": "quick stop (codes 1-4) ends in Switch on disabled after this time at the latest [s]",
        },
    )

    def __post_init__(self) -> None:
        check_ranges(self)


@dataclass(frozen=True)
class FaultOptions:
    """`[emulator.faults]`: the faults to inject (`sim_target.faults`), one spec string each,
    the same syntax as `sim-target --fault`: "kind:key=value,...". Checked when built."""

    inject: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "fault specs 'kind:key=value,...' (kinds: " + ", ".join(_faults.KINDS) + "); "
            "see sim-target --help or docs/faults.md"
        },
    )
    seed: int | None = field(
        default=None,
        metadata={"range": (0, 2**63 - 1), "help": "seed of the faults' random draws; unset: the emulator's"},
    )

    def __post_init__(self) -> None:
        check_ranges(self)
        if isinstance(self.inject, str):
            raise OptionsError("inject must be a list of fault specs, got one string: put it in [ ]")
        try:
            _faults.parse_all(self.inject)
        except _faults.FaultSpecError as exc:
            raise OptionsError(str(exc)) from None

    def specs(self) -> tuple[_faults.FaultSpec, ...]:
        """The parsed specs (parsed again: the options stay plain data)."""
        return _faults.parse_all(self.inject)


def parse_od_value(spec: str) -> tuple[int, int, int, int]:
    """'[NODE/]INDEX[:SUB]=VALUE' (numbers in any Python base) -> (node or 0, index, sub, value)."""
    try:
        where, value = spec.split("=", 1)
        node = 0
        if "/" in where:
            n, where = where.split("/", 1)
            node = int(n, 0)
        index_s, _, sub_s = where.partition(":")
        index, sub, v = int(index_s, 0), int(sub_s or "0", 0), int(value, 0)
    except (ValueError, AttributeError):
        raise OptionsError(
            f"od_values {spec!r}: expected '[NODE/]INDEX[:SUB]=VALUE', e.g. '0x6076=10000'"
        ) from None
    if not 0 <= index <= 0xFFFF or not 0 <= sub <= 0xFF or not 0 <= node <= obj.NODE_ID_MAX:
        raise OptionsError(f"od_values {spec!r}: index 0..0xFFFF, sub 0..0xFF, node 1..127")
    return node, index, sub, v


Timing = Literal["lockstep", "realtime"]
TIMING_CHOICES = ("lockstep", "realtime")

# The start of the default pick-and-place (hil.robot.trajectory.PickAndPlace: centre (0, 0),
# length 0.20 m, z = -0.40 m, left end), as numbers: PickAndPlace gives its start only once
# built (robot parameters, a search for its peak acceleration), which a default should not do at
# import. tests/sim_target/test_emulator.py checks that the two agree. The master's approach
# move starts from wherever this is.
DEFAULT_INITIAL_X_M = (-0.10, 0.0, -0.40)


@dataclass(frozen=True)
class EmulatorOptions:
    """The virtual Delta robot: three drives (joint i = node_ids[i]) over one DeltaPlant."""

    node_ids: tuple[int, int, int] = field(
        default=(1, 2, 3),
        metadata={"range": (obj.NODE_ID_MIN, obj.NODE_ID_MAX), "help": "node id of the drive of arm 1, 2, 3"},
    )
    timing: Timing = field(
        default="lockstep",
        metadata={
            "choices": TIMING_CHOICES,
            "help": "lockstep: each SYNC advances the plant by 0x1006 (deterministic); "
            "realtime: by the wall time measured since the previous SYNC",
        },
    )
    period_s: float = field(
        default=1e-3,
        metadata={
            "range": (1e-4, 0.1),
            "help": "power-on communication cycle period 0x1006 [s]; lockstep uses 0x1006 as "
            "the master sets it, this value if it is 0",
        },
    )
    payload_kg: float = field(
        default=0.0, metadata={"range": (0.0, 100.0), "help": "payload on the plate (paper: 0.225 kg)"}
    )
    robot: DeltaParams | None = field(
        default=None,
        metadata={
            "help": "the emulated robot's own parameters, [emulator.robot] (e.g. from `hil identify`); "
            "unset: Table 1. payload_kg is what its plate carries"
        },
    )
    initial_x_m: tuple[float, float, float] = field(
        default=DEFAULT_INITIAL_X_M,
        metadata={
            "range": (-5.0, 5.0),
            "help": "initial plate position [m] (default: start of the default pick-and-place)",
        },
    )
    initial_q_rad: tuple[float, float, float] | None = field(
        default=None,
        metadata={"range": (-math.pi, math.pi), "help": "initial joint angles [rad]; overrides initial_x_m"},
    )
    seed: int | None = field(
        default=None,
        metadata={
            "range": (0, 2**63 - 1),
            "help": "seed of every random stream of the emulator (plant noise, fault injection); "
            "unset: plant.seed",
        },
    )
    eds_path: str = field(
        default="",
        metadata={
            "help": "EDS (or DCF) the drives' object dictionary comes from (a vendor's file: its "
            "objects, default mappings, PDO count, dummies, 0x6502); empty: the shipped one"
        },
    )
    od_values: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "the drives' stored parameters over the EDS defaults, as a vendor's tool leaves "
            "them: '[NODE/]0xINDEX[:SUB]=VALUE', e.g. '0x6076=10000', '0x608F:1=1048576', "
            "'2/0x1018:1=0x1234' (node 2 only: a drive of another vendor)"
        },
    )
    encoder_offset_counts: tuple[int, int, int] = field(
        default=(0, 0, 0),
        metadata={
            "range": (-(2**30), 2**30),
            "help": "what each drive's encoder reads at q = 0 [increments]: where the motor's "
            "encoder was mounted (what `hil drives zero` finds)",
        },
    )
    encoder_direction: tuple[int, int, int] = field(
        default=(1, 1, 1),
        metadata={"range": (-1, 1), "help": "+1: the drive's positive direction is the model's +q; -1: not"},
    )
    fault_at_power_on: tuple[int, ...] = field(
        default=(),
        metadata={
            "range": (obj.NODE_ID_MIN, obj.NODE_ID_MAX),
            "help": "node ids of drives that are in Fault when they power on (EMCY 0x5000, device "
            "hardware): a bad bus for the commissioning tools and bring-up",
        },
    )
    holding_brakes: bool = field(
        default=True,
        metadata={
            "help": "the joints are held still while any drive is out of Operation enabled / quick "
            "stop (brakes engage when torque is off); false: the arms fall under gravity"
        },
    )
    drive: DriveOptions = field(default_factory=DriveOptions, metadata={"help": "drive settings"})
    plant: PlantOptions = field(default_factory=PlantOptions, metadata={"help": "plant settings"})
    faults: FaultOptions = field(
        default_factory=FaultOptions, metadata={"help": "fault injection (sim_target.faults)"}
    )

    def __post_init__(self) -> None:
        check_ranges(self)
        ids = self.node_ids
        if len(ids) != 3:
            raise OptionsError(f"EmulatorOptions.node_ids needs 3 node ids (one per arm), got {ids!r}")
        if len(set(ids)) != 3:
            raise OptionsError(f"EmulatorOptions.node_ids must be distinct, got {ids!r}")
        for name in ("initial_x_m", "initial_q_rad"):
            v = getattr(self, name)
            if v is not None and len(v) != 3:
                raise OptionsError(f"EmulatorOptions.{name} needs 3 values, got {v!r}")
        for name, cls in (("drive", DriveOptions), ("plant", PlantOptions), ("faults", FaultOptions)):
            v = getattr(self, name)
            if not isinstance(v, cls):
                raise OptionsError(f"EmulatorOptions.{name} must be a {cls.__name__}, got {type(v).__name__}")
        if len(self.encoder_offset_counts) != 3 or len(self.encoder_direction) != 3:
            raise OptionsError("EmulatorOptions.encoder_offset_counts and encoder_direction need 3 values")
        if any(d not in (1, -1) for d in self.encoder_direction):
            raise OptionsError(f"EmulatorOptions.encoder_direction {self.encoder_direction}: each +1 or -1")
        if isinstance(self.od_values, str):
            raise OptionsError(
                "od_values must be a list of 'INDEX[:SUB]=VALUE', got one string: put it in [ ]"
            )
        for spec in self.od_values:
            node = parse_od_value(spec)[0]
            if node and node not in ids:
                raise OptionsError(f"od_values {spec!r}: node {node} is not one of node_ids {tuple(ids)}")
        for node in self.fault_at_power_on:
            if node not in ids:
                raise OptionsError(f"fault_at_power_on: node {node} is not one of node_ids {tuple(ids)}")
        for i, spec in enumerate(self.faults.specs()):
            if spec.node and spec.node not in ids:
                raise OptionsError(
                    f"faults.inject[{i}] {spec}: node {spec.node} is not one of node_ids {tuple(ids)}"
                )

    def od_values_for(self, node_id: int) -> dict[tuple[int, int], int]:
        """(index, sub) -> value of `od_values` for one drive (a node's own entries last)."""
        out: dict[tuple[int, int], int] = {}
        for node_first in (True, False):
            for spec in self.od_values:
                node, index, sub, value = parse_od_value(spec)
                if (node == 0) == node_first or node not in (0, node_id):
                    continue
                out[(index, sub)] = value
        return out

    @property
    def period_us(self) -> int:
        return round(self.period_s * 1e6)

    @property
    def lockstep(self) -> bool:
        return self.timing == "lockstep"
