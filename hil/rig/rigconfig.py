"""The rig configuration: which sections a `hil run` TOML file has, and their option types.

Each section is the option dataclass of the module that uses it; `hil.config` validates
them generically (types, ranges, choices, unknown keys with suggestions, key paths). This
module only composes them and checks what spans sections.

The [can] and [drives] sections are defined next to the code that uses them, in drivers.bus
and drivers.bringup, so loading a config imports those modules and with them python-can
(which is why the schema lives in hil.rig, the folder that may import drivers). Reading a
config opens no bus and no Zenoh session; `ZenohOptions` is plain data that imports no Zenoh.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from drivers.bringup import DrivesConfig
from drivers.bus import LOCAL_MULTICAST_GROUP, BusConfig, udp_port_for
from hil import config as cfgmod
from hil.control.laws import LawError, find_law
from hil.control.laws.feedforward import FEEDFORWARDS
from hil.control.loop import LoopOptions
from hil.control.rt import RtOptions
from hil.control.safety import SafetyLimits
from hil.control.service import CommandError, ScheduleEntry, ServiceOptions, parse_schedule
from hil.robot import paths
from hil.robot.model import DeltaParams
from hil.robot.paths import DEFAULT_KIND
from hil.robot.paths.pick_and_place import PickAndPlaceOptions
from hil.telemetry.control import ControlOptions, check_with_telemetry
from hil.telemetry.zenoh_config import ZenohOptions
from sim_target.options import EmulatorOptions

__all__ = [
    "LOCAL_MULTICAST_GROUP",
    "SCHEMA",
    "ControllerOptions",
    "RecordOptions",
    "RigConfig",
    "RigOptions",
    "TrajectoryOptions",
    "build",
    "default",
    "load",
    "with_controller",
]
# LOCAL_MULTICAST_GROUP (drivers.bus): can.channel of a udp_multicast bus that never leaves this
# host, for rigs run across processes on one machine; here for hil.science, which imports no
# driver.

Target = Literal["embedded", "sim-target", "drives"]


@dataclass(frozen=True)
class RigOptions:
    name: str = field(default="delta", metadata={"help": "rig name: telemetry keys hil/<name>/, run ids"})
    target: Target = field(
        default="embedded",
        metadata={
            "choices": ("embedded", "sim-target", "drives"),
            "help": "embedded: emulator in this process; sim-target: the emulator as a child process "
            "on the configured bus; drives: real (or externally started) drives, nothing is spawned",
        },
    )

    timing_scale: float = field(
        default=1.0,
        metadata={
            "range": (1.0, 100.0),
            "help": "how many times slower than a normal host this machine is (e.g. a software "
            "emulated VM): multiplies the rig's wall-clock waits (sim-target start-up, SDO "
            "timeout, lockstep waits); never the control period or its deadlines",
        },
    )

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", self.name):
            raise ValueError(f"rig.name {self.name!r}: letters, digits, '_', '.', '-' (at most 64)")


@dataclass(frozen=True)
class TrajectoryOptions(PickAndPlaceOptions):
    """[trajectory]: the kind of path (hil.robot.paths) and its options.

    The default kind, the pick-and-place of section 5.1, takes its options directly in
    [trajectory] (accel_g, cycles, ...: the fields inherited here). Any other kind takes them
    from the sub-table named after it, `[trajectory.<name>]` (e.g. [trajectory.waypoints]), or
    `[trajectory.options]`, validated against that kind's own Options dataclass by `build`.
    `options` holds the result (None for the pick-and-place); `kind_options()` gives the
    options of either form."""

    kind: str = field(
        default=DEFAULT_KIND,
        metadata={
            "help": "trajectory kind: pick_and_place, waypoints, multisine, hold, "
            "'package.module:Class' or an entry point of the group hil.trajectories"
        },
    )
    options: Any = field(
        default=None, metadata={"help": "the kind's options, from [trajectory.<kind>] (pick_and_place: none)"}
    )

    def kind_options(self) -> Any:
        """The Options instance the trajectory class is built with: `options`, the fields above
        for the pick-and-place, or (None, set in code) the kind's defaults."""
        if self.options is not None:
            return self.options
        cls, _ = paths.resolve(self.kind)
        if cls is not paths.resolve(DEFAULT_KIND)[0]:
            return None  # the kind's own defaults (paths.Trajectory builds them)
        return PickAndPlaceOptions(
            **{f.name: getattr(self, f.name) for f in dataclasses.fields(PickAndPlaceOptions)}
        )


# The sections in which configs before the law API held the gains of the three built-in laws
# ([controller.rise] ...): still read, as the gains of the law they name.
_LEGACY_GAIN_SECTIONS = ("rise", "tvf_rise", "pd")


@dataclass(frozen=True)
class ControllerOptions:
    """[controller]: the law and its gains. `kind` names the law (a built-in, an import path
    'package.module:Class', an entry point of the group hil.controllers); [controller.gains]
    holds its gains, validated against the law's own Gains dataclass (`resolve_controller`
    replaces the table by that dataclass; `law_origin` says where the law was found)."""

    kind: str = field(
        default="tvf_rise",
        metadata={
            "help": "control law: a built-in name (`hil controllers` lists them), "
            "'package.module:Class', or an entry point of the group hil.controllers"
        },
    )
    gains: Any = field(default=None, metadata={"help": "the law's gains, [controller.gains]"})
    feedforward: Literal["none", "gravity", "inverse_dynamics"] = field(
        default="none",
        metadata={
            "choices": FEEDFORWARDS,
            "help": "model torque at the reference added to the law ([robot]): G(q_d), or M qdd_d + "
            "C qd_d + G; for periods far from 1 ms (hil.control.laws.feedforward)",
        },
    )
    # Configs written before the law API: [controller.rise], [controller.tvf_rise], [controller.pd].
    rise: dict[str, Any] | None = field(default=None, metadata={"help": "old form of [controller.gains]"})
    tvf_rise: dict[str, Any] | None = field(default=None, metadata={"help": "old form of [controller.gains]"})
    pd: dict[str, Any] | None = field(default=None, metadata={"help": "old form of [controller.gains]"})
    law_origin: str = field(default="", metadata={"help": "where the law was found (set when loaded)"})


def _resolvable(cls: type, info: Any) -> str:
    """The kind to keep: one that finds the same law from any folder (a file's absolute path;
    a built-in's own name)."""
    return info.target if info.origin == "file" else (cls.name if info.origin == "built-in" else info.name)


def resolve_controller(opts: ControllerOptions, base_dir: Path | None = None) -> ControllerOptions:
    """`opts` with its law found and its gains validated against the law's Gains (a ConfigError
    naming `controller.kind` or `controller.gains.<key>` otherwise). The legacy sections are
    read as the gains of the law they name; a gain given in both forms is an error."""
    try:
        cls, info = find_law(opts.kind, base_dir)
    except (LookupError, LawError) as exc:
        raise cfgmod.ConfigError(f"controller.kind: {exc}") from None
    if cls.wraps:
        raise cfgmod.ConfigError(
            f"controller.kind = {opts.kind!r} wraps another law: name the law, and set "
            "controller.feedforward for the model feedforward"
        )
    if dataclasses.is_dataclass(opts.gains) and isinstance(opts.gains, cls.Gains):
        return dataclasses.replace(
            opts, kind=_resolvable(cls, info), law_origin=opts.law_origin or info.origin
        )
    if opts.gains is not None and not isinstance(opts.gains, dict):
        raise cfgmod.ConfigError(
            f"controller.gains: expected a table [controller.gains] of {cls.name}'s gains, got {opts.gains!r}"
        )
    problems: list[str] = []
    table = dict(opts.gains or {})
    path = "controller.gains"
    for legacy in _LEGACY_GAIN_SECTIONS:
        old = getattr(opts, legacy)
        if old is None:
            continue
        if legacy != cls.name:
            # another built-in's gains, kept by an old config: still checked, not used
            try:
                other, _ = find_law(legacy)
                cfgmod.load_section(other.Gains, old, f"controller.{legacy}")
            except cfgmod.ConfigError as exc:
                problems.extend(exc.problems)
            continue
        both = sorted(set(old) & set(table))
        if both:
            problems.append(
                f"controller.{legacy} and controller.gains both set {both}: keep [controller.gains] "
                f"(the new form; [controller.{legacy}] is the old one)"
            )
        table = {**old, **table}
        path = f"controller.{legacy}" if not opts.gains else path
    if problems:
        raise cfgmod.ConfigError(problems)
    try:
        gains = cfgmod.load_section(cls.Gains, table, path)
    except (TypeError, NameError) as exc:  # a user's Gains that hil.config cannot read
        raise cfgmod.ConfigError(
            f"controller.kind: {opts.kind!r}: its Gains ({cls.Gains.__qualname__}): {exc}"
        ) from None
    return dataclasses.replace(opts, kind=_resolvable(cls, info), gains=gains, law_origin=info.origin)


@dataclass(frozen=True)
class RecordOptions:
    out_dir: str = field(default="runs", metadata={"help": "folder of the run records"})
    run_id: str = field(default="", metadata={"help": "file stem of the run; empty: <rig>-<UTC time>"})
    margin_s: float = field(
        default=5.0, metadata={"range": (0.0, 3600.0), "help": "record space beyond the plan [s]"}
    )


SCHEMA: dict[str, type] = {
    "rig": RigOptions,
    "robot": DeltaParams,
    "trajectory": TrajectoryOptions,
    "controller": ControllerOptions,
    "loop": LoopOptions,
    "realtime": RtOptions,
    "can": BusConfig,
    "drives": DrivesConfig,
    "emulator": EmulatorOptions,
    "safety": SafetyLimits,
    "telemetry": ZenohOptions,
    "record": RecordOptions,
    "service": ServiceOptions,
    "control": ControlOptions,
}


@dataclass(frozen=True)
class RigConfig:
    rig: RigOptions
    robot: DeltaParams
    trajectory: TrajectoryOptions
    controller: ControllerOptions
    loop: LoopOptions
    realtime: RtOptions
    can: BusConfig
    drives: DrivesConfig
    emulator: EmulatorOptions
    safety: SafetyLimits
    telemetry: ZenohOptions
    record: RecordOptions
    service: ServiceOptions = field(default_factory=ServiceOptions)
    schedule: tuple[ScheduleEntry, ...] = ()  # [[schedule]]: commands replayed at given cycles
    control: ControlOptions = field(default_factory=ControlOptions)  # [control]: off by default
    source: str = "<defaults>"
    text: str = ""  # the TOML text as read, kept in the run record

    def replace(self, **changes: Any) -> RigConfig:
        return dataclasses.replace(self, **changes)


def _cross_checks(c: dict[str, Any]) -> list[str]:
    problems = []
    loop, drives, emu, tel, rig = c["loop"], c["drives"], c["emulator"], c["telemetry"], c["rig"]
    if abs(loop.period_s - drives.period_s) > 1e-12:
        problems.append(
            f"drives.period_s ({drives.period_s}) must equal loop.period_s ({loop.period_s}): the SYNC "
            "period is the control period"
        )
    if rig.target != "drives" and tuple(emu.node_ids) != tuple(drives.node_ids):
        problems.append(
            f"emulator.node_ids {tuple(emu.node_ids)} must equal drives.node_ids {tuple(drives.node_ids)}"
        )
    can = c["can"]
    if can.interface == "udp_multicast" and can.port == 0 and rig.target == "drives":
        problems.append(
            "can.port = 0 (a free port picked at start) needs a rig that starts its own emulator "
            "(rig.target = sim-target or embedded): an external sim-target or drives cannot know "
            "the port; give the port they use, or leave can.port unset for the one derived from "
            "rig.name"
        )
    problems += check_with_telemetry(c["control"], tel)  # what [control] needs of [telemetry]
    if tel.rig not in ("delta", rig.name):
        problems.append(
            f"telemetry.rig ({tel.rig!r}) differs from rig.name ({rig.name!r}): set rig.name only"
        )
    return problems


_PP_KEYS = tuple(f.name for f in dataclasses.fields(PickAndPlaceOptions))
_PP_DEFAULTS = PickAndPlaceOptions()


def _trajectory_options(
    table: dict[str, Any], base_dir: Path | None, problems: list[str]
) -> tuple[dict[str, Any], Any]:
    """The table without the trajectory kind's sub-table, and that sub-table validated
    against the kind's Options (None for the pick-and-place, whose keys are in [trajectory]
    itself). Problems are appended with their key paths."""
    raw = table.get("trajectory")
    if not isinstance(raw, dict) or not isinstance(raw.get("kind", DEFAULT_KIND), str):
        return table, None  # load_config reports the wrong type
    raw = dict(raw)
    spec = raw.get("kind", DEFAULT_KIND)
    if "options" in raw and not isinstance(raw["options"], dict):
        problems.append("trajectory.options: expected a table [trajectory.options] (the kind's options)")
        raw.pop("options")
    try:
        cls, _info = paths.resolve(spec)
    except paths.PathError as exc:
        problems.append(f"trajectory.kind: {exc}")
        return {**table, "trajectory": {k: v for k, v in raw.items() if not isinstance(v, dict)}}, None
    name = cls.name
    subs = [k for k in (name, "options") if isinstance(raw.get(k), dict) and k not in _PP_KEYS]
    is_pp = cls is paths.resolve(DEFAULT_KIND)[0]
    for key, value in list(raw.items()):
        if isinstance(value, dict) and key not in subs and key in paths.BUILTINS:
            problems.append(
                f"trajectory.{key}: the options of kind {key!r}, but trajectory.kind = {spec!r}"
                + (f"; its options go in [trajectory.{name}]" if not is_pp else "")
            )
            raw.pop(key)
    if is_pp:
        for key in subs:
            problems.append(
                f"trajectory.{key}: kind {DEFAULT_KIND!r} takes its options directly in [trajectory] "
                f"({', '.join(_PP_KEYS)})"
            )
            raw.pop(key)
        return {**table, "trajectory": raw}, None
    for key in _PP_KEYS:
        if key in raw and raw[key] != cfgmod.as_jsonable(getattr(_PP_DEFAULTS, key)):
            problems.append(
                f"trajectory.{key}: an option of kind {DEFAULT_KIND!r}, but trajectory.kind = {spec!r}; "
                f"its options go in [trajectory.{name}]"
            )
    if len(subs) > 1:
        problems.append(
            f"trajectory: give the options of kind {spec!r} once, in [trajectory.{name}] or "
            "[trajectory.options]"
        )
    key = subs[0] if subs else name
    sub = raw.pop(key, {})
    for other in subs[1:]:
        raw.pop(other)
    try:
        options = cfgmod.load_section(cls.Options, sub, f"trajectory.{key}")
        files = paths.api.path_fields(cls.Options)
    except cfgmod.ConfigError as exc:
        problems.extend(exc.problems)
        return {**table, "trajectory": raw}, None
    except (TypeError, NameError) as exc:  # a kind's Options that hil.config cannot read
        problems.append(f"trajectory.kind: {spec!r}: its Options ({cls.Options.__qualname__}): {exc}")
        return {**table, "trajectory": raw}, None
    # Files the kind reads: relative to the config file's folder (not to where hil runs).
    changes = {}
    for f in files:
        v = getattr(options, f)
        if isinstance(v, Path) and not v.is_absolute() and base_dir is not None:
            changes[f] = (base_dir / v).resolve()
    if changes:
        options = dataclasses.replace(options, **changes)
    return {**table, "trajectory": raw}, options


def build(
    table: dict[str, Any], source: str = "<dict>", text: str = "", base_dir: str | Path | None = None
) -> RigConfig:
    """A validated RigConfig from a parsed TOML table (ConfigError on any problem).
    `base_dir`: the folder relative file names (a trajectory's CSV) are taken from; None: the
    working directory."""
    problems: list[str] = []
    table = dict(table)
    try:
        schedule = parse_schedule(table.pop("schedule", None))
    except CommandError as exc:
        problems.append(str(exc))
        schedule = ()
    table, traj_options = _trajectory_options(
        table, Path(base_dir) if base_dir is not None else None, problems
    )
    try:
        sections = cfgmod.load_config(table, SCHEMA)
    except cfgmod.ConfigError as exc:
        raise cfgmod.ConfigError([*problems, *exc.problems], source) from None
    if problems:
        raise cfgmod.ConfigError(problems, source)
    if traj_options is not None:
        sections["trajectory"] = dataclasses.replace(sections["trajectory"], options=traj_options)
    try:
        sections["controller"] = resolve_controller(
            sections["controller"], Path(base_dir) if base_dir is not None else None
        )
    except cfgmod.ConfigError as exc:
        raise cfgmod.ConfigError(exc.problems, source) from None
    problems = _cross_checks(sections)
    if problems:
        raise cfgmod.ConfigError(problems, source)
    # The emulator's timing follows the master's: a lockstep emulator under a realtime master
    # (or the reverse) would not model the robot's time.
    emu = sections["emulator"]
    if emu.timing != sections["loop"].mode:
        sections["emulator"] = dataclasses.replace(emu, timing=sections["loop"].mode)
    # One bus per rig and user: udp_multicast with no port of its own gets the port derived
    # from the user id and rig.name, the one a sim-target reading the same file derives too.
    can = sections["can"]
    if can.interface == "udp_multicast" and can.udp_port is None:
        sections["can"] = dataclasses.replace(can, port=udp_port_for(sections["rig"].name))
    tel = sections["telemetry"]
    if tel.rig != sections["rig"].name:
        sections["telemetry"] = dataclasses.replace(tel, rig=sections["rig"].name)
    return RigConfig(**sections, schedule=schedule, source=source, text=text)


def load(path: str | Path) -> RigConfig:
    """Read and validate a rig config file; ConfigError names the file, key and accepted range."""
    p = Path(path)
    table = cfgmod.load_toml(p)
    try:
        text = p.read_text()
    except OSError:
        text = ""
    try:
        return build(table, source=str(p), text=text, base_dir=p.parent)
    except cfgmod.ConfigError as exc:
        if exc.source is None:
            exc = cfgmod.ConfigError(exc.problems, str(p))
        raise exc from None


def with_controller(cfg: RigConfig, kind: str, gains: dict[str, Any] | None = None) -> RigConfig:
    """cfg running the law `kind` instead (its default gains, or `gains`); ConfigError naming
    the law or the gain otherwise. Keeps the config's gains when `kind` is its own law."""
    c = cfg.controller
    if gains is None:
        try:
            same = _resolvable(*find_law(kind)) == c.kind
        except (LookupError, LawError):
            same = False
        if same:
            return cfg
    opts = dataclasses.replace(c, kind=kind, gains=dict(gains or {}), rise=None, tvf_rise=None, pd=None)
    return cfg.replace(controller=resolve_controller(opts))


def default(**sections: dict[str, Any]) -> RigConfig:
    """The built-in defaults (embedded emulator, realtime), with optional section overrides."""
    return build(dict(sections), source="<defaults>")
