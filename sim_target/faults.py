"""Fault injection for the emulator: seeded, scheduled faults at the one place where frames
reach and leave each drive (the emulator's `FrameTap`), plus encoder glitches (its
`sample_hook`) and drive faults, floods and a kill triggered at a SYNC.

A fault is written as one line, the same in the config and on the command line:

    KIND[:key=value,key=value,...]

    loss:node=2,dir=tx,frames=tpdo1,at_cycle=900,for_cycles=3     three TPDO1s of node 2 lost
    loss:node=2,frames=tpdo1,rate=0.01                              1 % of them, from the start
    delay:node=3,frames=tpdo1,delay_s=0.002,jitter_s=0.001         late frames
    corrupt:node=1,frames=tpdo1,xor=00000080,at_cycle=900,for_cycles=1
    dlc:dir=rx,frames=rpdo,dlc=3,rate=0.05                          RPDOs of the wrong length
    unknown:per_cycle=5                                             frames nobody consumes
    babble:id=0x001,per_cycle=20,at_cycle=900,for_cycles=30         a babbling node
    emcy:node=2,code=0x2310,at_cycle=800                            drive fault with its EMCY
    sync_loss:node=1,at_cycle=900,for_cycles=20                     drive 1 does not see SYNC
    glitch:node=1,rad=0.05,at_cycle=900                             one bad position sample
    stuck:node=2,at_cycle=900,for_cycles=100                        drive 2 stops answering
    kill:at_cycle=900                                               the emulator dies

`[emulator.faults]` holds `inject = ["...", ...]` and an optional `seed`; `sim-target` takes
`--fault SPEC` (repeatable) and `--fault-seed N` (see `sim_target.options.FaultOptions`).
`FaultSpec.parse` checks kinds, keys and ranges and raises `FaultSpecError` (a ValueError)
naming the problem; `KINDS` is the catalogue (what `--help` prints).

Timing. A fault starts at `at_cycle` (the index of the SYNC the emulator receives, the first
being 0; `hil run` sends one SYNC before its loop, see `FaultInjector.origin`) or at `at_s`
(seconds after the first SYNC: robot time, `at_cycle x period`, in lockstep; the emulator's
clock in realtime), and lasts `for_cycles` SYNCs or `for_s` seconds. Without a start it is
active from power-on (bring-up included); without a duration, until the end. Window faults
(loss, delay, corrupt, dlc, sync_loss, stuck, babble starvation) are checked on every frame;
triggers (emcy, kill) fire once, at the first SYNC of their window; floods (unknown, babble)
send at every SYNC of it; glitches change the samples of the SYNCs of their window (default:
one).

Randomness. Each fault draws from its own `random.Random`, seeded from the faults' seed (or
the emulator's) and the fault's position in the list, so a run is reproducible and adding a
fault does not change the draws of another.

Physical models, kept simple and stated:
- `delay` holds a frame for `delay_s` + U(0, `jitter_s`): in realtime on the emulator's clock;
  in lockstep, where the robot's time moves only at SYNC, until the first SYNC at least that
  much later (ceil(delay / period) cycles, at least one). Frames of one node may then overtake
  each other, which a single CAN controller would not do.
- `babble` floods `per_cycle` frames (or `rate_hz` x the period, at most `max_per_cycle`)
  on its id at every SYNC. On a real bus a babbler with a high-priority id wins every
  arbitration, so the frames of lower priority (a higher id) get the capacity left over:
  `bitrate x period - babble bits` per cycle (bits per frame with worst-case stuffing, as in
  `drivers.busload`). Frames to and from the drives that do not fit are lost (`starve=true`,
  the default). virtual and udp_multicast carry any number of frames, so this is what makes
  the flood starve the cycle there, as it would on a wire; the flood itself is bounded by
  the frames per cycle.
- `corrupt` flips `bits` random bits or XORs the payload with `xor` (hex, byte 0 first): no
  CRC catches it, as if a gateway or a firmware bug produced it.
- `kill`: in the `sim-target` process the process SIGKILLs itself; in-process (`on_kill`
  unset) the emulator goes silent for good: every frame in and out is dropped, as seen from
  the bus the same thing.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from drivers import objects as obj
from drivers.busload import frame_bits

__all__ = [
    "DIRECTIONS",
    "FRAME_KINDS",
    "KINDS",
    "FaultInjector",
    "FaultSpec",
    "FaultSpecError",
    "catalogue",
    "install",
]


class FaultSpecError(ValueError):
    """A fault spec that cannot be used: unknown kind or key, bad value, out of range."""


DIRECTIONS = ("rx", "tx", "both")  # rx: bus -> drive, tx: drive -> bus
FRAME_KINDS = ("tpdo1", "tpdo2", "tpdo", "rpdo", "sync", "heartbeat", "emcy", "sdo", "nmt", "all")
_TPDO_BASES = {obj.TPDO1_BASE: "tpdo1", obj.TPDO2_BASE: "tpdo2", 0x380: "tpdo", 0x480: "tpdo"}
_TX_BASES = {
    **_TPDO_BASES,
    obj.EMCY_BASE: "emcy",
    obj.HEARTBEAT_BASE: "heartbeat",
    obj.SDO_TX_BASE: "sdo",
}
# Ids the CiA 301 pre-defined connection set leaves unused (0x100 is TIME: not used here).
_UNKNOWN_POOL = (*range(0x001, 0x080), *range(0x101, 0x180))
INT32 = (-(2**31), 2**31 - 1)


# --------------------------------------------------------------------------------------
# The catalogue: key -> (parser, range or choices, help); kinds -> keys and what they do.
def _int(text: str) -> int:
    t = text.strip().lower().replace("_", "")
    neg = t.startswith("-")
    body = t[1:] if neg else t
    if body.startswith("0x"):
        v = int(body[2:], 16)
    elif body.isdigit():
        v = int(body)
    else:
        raise ValueError
    return -v if neg else v


def _float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError
    return v


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("true", "1", "yes", "on"):
        return True
    if t in ("false", "0", "no", "off"):
        return False
    raise ValueError


def _hex(text: str) -> bytes:
    t = text.strip().lower().removeprefix("0x")
    if not t or len(t) % 2 or len(t) > 16:
        raise ValueError
    return bytes.fromhex(t)


def _frames(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip().lower() for k in text.split("+"))
    for k in kinds:
        if k not in FRAME_KINDS:
            close = difflib.get_close_matches(k, FRAME_KINDS, 1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise FaultSpecError(
                f"frames: {k!r} is not a frame kind{hint} (kinds: {', '.join(FRAME_KINDS)}; join with '+')"
            )
    return kinds


def _direction(text: str) -> str:
    t = text.strip().lower()
    if t not in DIRECTIONS:
        raise FaultSpecError(f"dir: {text!r} is not one of {', '.join(DIRECTIONS)}")
    return t


# key: (attribute, parser, accepted text, (lo, hi) or None, help)
_KEYS: dict[str, tuple[str, Callable[[str], Any], str, tuple | None, str]] = {
    "node": ("node", _int, "an integer", (0, obj.NODE_ID_MAX), "drive node id; 0 = every drive"),
    "at_cycle": ("at_cycle", _int, "an integer", (0, 2**31 - 1), "start at this SYNC (0 = the first)"),
    "at_s": ("at_s", _float, "a number", (0.0, 1e6), "start this many seconds after the first SYNC"),
    "for_cycles": ("for_cycles", _int, "an integer", (1, 2**31 - 1), "last this many SYNCs"),
    "for_s": ("for_s", _float, "a number", (1e-6, 1e6), "last this many seconds"),
    "dir": ("direction", _direction, "rx, tx or both", None, "rx: to the drive, tx: from it"),
    "frames": ("frames", _frames, "frame kinds joined by '+'", None, "which frames (default all)"),
    "rate": ("rate", _float, "a number", (0.0, 1.0), "probability per matching frame (default 1)"),
    "burst": ("burst", _int, "an integer", (1, 1_000_000), "frames lost per loss event (default 1)"),
    "delay_s": ("delay_s", _float, "a number", (0.0, 10.0), "added delay [s]"),
    "jitter_s": ("jitter_s", _float, "a number", (0.0, 10.0), "plus U(0, jitter) [s]"),
    "bits": ("bits", _int, "an integer", (1, 64), "random bits flipped per frame"),
    "xor": ("xor", _hex, "hex bytes, byte 0 first (e.g. 00000080)", None, "XOR mask of the payload"),
    "dlc": ("dlc", _int, "an integer", (0, 8), "data length (dlc: the wrong one; default random)"),
    "per_cycle": ("per_cycle", _int, "an integer", (0, 100_000), "frames sent at every SYNC"),
    "rate_hz": ("rate_hz", _float, "a number", (0.0, 1e7), "frames per second (sent at each SYNC)"),
    "max_per_cycle": ("max_per_cycle", _int, "an integer", (1, 100_000), "cap of rate_hz per SYNC"),
    "id": ("can_id", _int, "an integer (0x... for hex)", (0, 0x1FFF_FFFF), "CAN id (default random)"),
    "extended": ("extended", _bool, "true or false", None, "29-bit ids"),
    "starve": ("starve", _bool, "true or false", None, "lower-priority frames lose arbitration"),
    "bitrate": ("bitrate", _int, "an integer", (10_000, 1_000_000), "bus bit rate for starvation"),
    "code": ("code", _int, "an integer (0x... for hex)", (1, 0xFFFF), "EMCY error code"),
    "counts": ("counts", _int, "an integer", INT32, "position spike [counts]"),
    "rad": ("rad", _float, "a number", (-100.0, 100.0), "position spike [rad]"),
    "vel_counts": ("vel_counts", _int, "an integer", INT32, "velocity spike [counts/s]"),
    "seed": ("seed", _int, "an integer", (0, 2**63 - 1), "this fault's own seed"),
}
_TIMING = ("at_cycle", "at_s", "for_cycles", "for_s", "seed")
_COMMON = ("node", *_TIMING)
_WINDOW = ("dir", "frames", "rate")

KINDS: dict[str, tuple[tuple[str, ...], str]] = {
    "loss": (_COMMON + _WINDOW + ("burst",), "frames lost (rate, burst) per direction, node, frame kind"),
    "delay": (_COMMON + _WINDOW + ("delay_s", "jitter_s"), "frames held back: delay + jitter"),
    "corrupt": (_COMMON + _WINDOW + ("bits", "xor"), "payload bits flipped or XORed"),
    "dlc": (_COMMON + _WINDOW + ("dlc",), "frames of the wrong data length"),
    "unknown": (
        (*_TIMING, "per_cycle", "rate_hz", "max_per_cycle", "id", "dlc", "extended"),
        "frames on ids nobody consumes, at every SYNC",
    ),
    "babble": (
        (*_TIMING, "per_cycle", "rate_hz", "max_per_cycle", "id", "dlc", "extended", "starve", "bitrate"),
        "a babbling node flooding the bus (starves lower-priority frames)",
    ),
    "emcy": (("node", "at_cycle", "at_s", "seed", "code"), "the drive(s) fault (fault reaction, EMCY), once"),
    "sync_loss": ((*_COMMON, "rate"), "the drive(s) do not see SYNC"),
    "glitch": (
        (*_COMMON, "counts", "rad", "vel_counts"),
        "a spike in the sampled position (velocity) of one SYNC (for_cycles: more)",
    ),
    "stuck": (_COMMON, "the drive(s) stop answering: nothing in, nothing out"),
    "kill": (("at_cycle", "at_s", "seed"), "the emulator dies (sim-target: SIGKILL of itself)"),
}
_TRIGGERS = frozenset(("emcy", "kill"))
_FLOODS = frozenset(("unknown", "babble"))
_NOT_ON_FRAMES = _TRIGGERS | _FLOODS | {"glitch"}


def catalogue() -> str:
    """The kinds and their keys, for --help and the docs."""
    lines = ["fault kinds (KIND:key=value,...):"]
    for kind, (keys, text) in KINDS.items():
        lines.append(f"  {kind:10s} {text}; keys: {', '.join(keys)}")
    lines.append("keys:")
    for key, (_, _, accepted, rng, help_) in _KEYS.items():
        rtext = f" in [{rng[0]}, {rng[1]}]" if rng else ""
        lines.append(f"  {key:14s} {accepted}{rtext}: {help_}")
    return "\n".join(lines)


@dataclass(frozen=True)
class FaultSpec:
    """One fault. Build it with `FaultSpec.parse("kind:key=value,...")`; `str()` gives the
    canonical spec back (what the config and the run record keep)."""

    kind: str
    node: int = 0
    at_cycle: int | None = None
    at_s: float | None = None
    for_cycles: int | None = None
    for_s: float | None = None
    direction: str = "both"
    frames: tuple[str, ...] = ("all",)
    rate: float = 1.0
    burst: int = 1
    delay_s: float = 0.0
    jitter_s: float = 0.0
    bits: int = 0
    xor: bytes = b""
    dlc: int | None = None
    per_cycle: int | None = None
    rate_hz: float = 0.0
    max_per_cycle: int = 1000
    can_id: int | None = None
    extended: bool = False
    starve: bool = True
    bitrate: int = 1_000_000
    code: int = obj.EMCY_GENERIC
    counts: int = 0
    rad: float = 0.0
    vel_counts: int = 0
    seed: int | None = None
    given: tuple[str, ...] = ()  # the keys written, in order (for str())

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        if not isinstance(text, str):
            raise FaultSpecError(f"a fault is a string 'kind:key=value,...', got {type(text).__name__}")
        s = text.strip()
        kind, _, rest = s.partition(":")
        kind = kind.strip().lower()
        if kind not in KINDS:
            close = difflib.get_close_matches(kind, list(KINDS), 1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise FaultSpecError(f"unknown fault kind {kind!r}{hint} (kinds: {', '.join(KINDS)})")
        allowed = KINDS[kind][0]
        values: dict[str, Any] = {}
        given: list[str] = []
        for item in (p for p in rest.split(",") if p.strip()) if rest.strip() else ():
            key, eq, raw = item.partition("=")
            key = key.strip().lower()
            if not eq:
                raise FaultSpecError(f"{kind}: {item.strip()!r} is not key=value")
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, 1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise FaultSpecError(
                    f"{kind}: unknown key {key!r}; {hint}(keys of {kind}: {', '.join(allowed)})"
                )
            if key in given:
                raise FaultSpecError(f"{kind}: key {key!r} given twice")
            attr, parser, accepted, rng, _ = _KEYS[key]
            try:
                v = parser(raw)
            except FaultSpecError as exc:
                raise FaultSpecError(f"{kind}: {exc}") from None
            except (ValueError, OverflowError):
                raise FaultSpecError(f"{kind}: {key}={raw.strip()!r}: expected {accepted}") from None
            if rng is not None and not rng[0] <= v <= rng[1]:
                raise FaultSpecError(
                    f"{kind}: {key}={raw.strip()} is out of range, accepted [{rng[0]}, {rng[1]}]"
                )
            values[attr] = v
            given.append(key)
        spec = cls(kind=kind, given=tuple(given), **values)
        spec.check()
        return spec

    def check(self) -> None:
        """Combinations of keys (each value was range-checked by `parse`)."""
        k = self.kind
        if self.at_cycle is not None and self.at_s is not None:
            raise FaultSpecError(f"{k}: give at_cycle or at_s, not both")
        if self.for_cycles is not None and self.for_s is not None:
            raise FaultSpecError(f"{k}: give for_cycles or for_s, not both")
        if k == "corrupt" and self.bits and self.xor:
            raise FaultSpecError("corrupt: give bits or xor, not both")
        if k == "glitch" and not (self.counts or self.rad or self.vel_counts):
            raise FaultSpecError("glitch: give the spike: counts=, rad= or vel_counts=")
        if k == "glitch" and self.counts and self.rad:
            raise FaultSpecError("glitch: give counts or rad, not both")
        if k in _FLOODS:
            if self.per_cycle is not None and self.rate_hz:
                raise FaultSpecError(f"{k}: give per_cycle or rate_hz, not both")
            if self.can_id is not None and not self.extended and self.can_id > 0x7FF:
                raise FaultSpecError(
                    f"{k}: id=0x{self.can_id:X} needs extended=true (11-bit ids end at 0x7FF)"
                )
            if k == "babble" and self.can_id == obj.NMT_COB_ID and not self.extended:
                raise FaultSpecError(
                    "babble: id=0 is NMT: the drives would obey the garbage; pick another id"
                )

    # -- derived values ------------------------------------------------------------------
    @property
    def frames_per_cycle(self) -> int | None:
        """Floods: the fixed count per SYNC, None when rate_hz sets it."""
        if self.kind not in _FLOODS:
            return None
        if self.rate_hz:
            return None
        if self.per_cycle is not None:
            return self.per_cycle
        return 1 if self.kind == "unknown" else 20

    @property
    def babble_id(self) -> int:
        return 0x001 if self.can_id is None else self.can_id

    def __str__(self) -> str:
        parts = []
        for key in self.given:
            attr = _KEYS[key][0]
            v = getattr(self, attr)
            if key == "frames":
                parts.append(f"frames={'+'.join(v)}")
            elif key == "xor":
                parts.append(f"xor={v.hex()}")
            elif key in ("id", "code"):
                parts.append(f"{key}=0x{v:X}")
            elif isinstance(v, bool):
                parts.append(f"{key}={'true' if v else 'false'}")
            else:
                parts.append(f"{key}={v}")
        return self.kind + (":" + ",".join(parts) if parts else "")


def parse_all(texts: Sequence[str], where: str = "inject") -> tuple[FaultSpec, ...]:
    """Parse a list of specs; FaultSpecError names the entry (`inject[1] 'spec': problem`)."""
    out = []
    for i, t in enumerate(texts):
        try:
            out.append(FaultSpec.parse(t))
        except FaultSpecError as exc:
            raise FaultSpecError(f"{where}[{i}] {t!r}: {exc}") from None
    return tuple(out)


# --------------------------------------------------------------------------------------
# Runtime
@dataclass
class FaultStats:
    """What one fault did (`FaultInjector.report()`)."""

    spec: str
    started_cycle: int | None = None  # the SYNC index at which its window opened (or it fired)
    ended_cycle: int | None = None
    first_effect_cycle: int | None = None  # the first frame or sample it changed
    matched: int = 0  # frames (or samples) inside the window that it could act on
    dropped: int = 0
    delayed: int = 0
    corrupted: int = 0
    resized: int = 0
    starved: int = 0
    sent: int = 0  # flood frames put on the bus
    glitched: int = 0
    fired: int = 0


class _Fault:
    __slots__ = (
        "burst_left",
        "credit",
        "dir_rx",
        "dir_tx",
        "for_cycles",
        "frames",
        "rng",
        "spec",
        "start_cycle",
        "start_t",
        "state",
        "stats",
    )

    def __init__(self, spec: FaultSpec, rng: random.Random) -> None:
        self.spec = spec
        self.rng = rng
        self.stats = FaultStats(str(spec))
        k = spec.kind
        direction = spec.direction
        frames = set(spec.frames)
        if k == "sync_loss":
            direction, frames = "rx", {"sync"}
        elif k == "stuck":
            direction, frames = "both", {"all"}
        self.dir_rx = direction in ("rx", "both")
        self.dir_tx = direction in ("tx", "both")
        self.frames = None if "all" in frames else frozenset(frames)
        self.burst_left = 0
        self.credit = 0.0  # floods at rate_hz: frames due but not yet sent
        self.start_cycle: int | None = None
        self.start_t: float | None = None
        self.state = 0  # 0 not started, 1 active, 2 ended
        # a glitch is one sample unless a duration is given
        self.for_cycles = spec.for_cycles
        if k == "glitch" and spec.for_cycles is None and spec.for_s is None:
            self.for_cycles = 1


class FaultInjector:
    """The emulator's frame tap and sample hook, running a list of `FaultSpec`s.

    `install(emulator, specs, seed)` (or `emulator.set_tap(FaultInjector(...))`) before the
    emulator starts, or through `emulator.call_soon`. `on_kill` is what `kill` does (default:
    the emulator goes silent). `report()` lists what each fault did.
    """

    def __init__(
        self,
        specs: Sequence[FaultSpec | str],
        seed: int = 0,
        *,
        on_kill: Callable[[], None] | None = None,
    ) -> None:
        parsed = tuple(s if isinstance(s, FaultSpec) else FaultSpec.parse(s) for s in specs)
        self.specs = parsed
        self.seed = int(seed)
        self.on_kill = on_kill
        self.faults = [
            _Fault(
                s, random.Random(s.seed if s.seed is not None else (self.seed * 1_000_003 + i) & (2**63 - 1))
            )
            for i, s in enumerate(parsed)
        ]
        self.dead = False
        self.emu: Any = None
        self._origin = 0
        # Faults that act on frames (the others fire, flood or change samples at a SYNC).
        on_frames = [f for f in self.faults if f.spec.kind not in _NOT_ON_FRAMES]
        self._rx_faults = [f for f in on_frames if f.dir_rx]
        self._tx_faults = [f for f in on_frames if f.dir_tx]
        self._starvers = [f for f in self.faults if f.spec.kind == "babble" and f.spec.starve]
        self._glitches = [f for f in self.faults if f.spec.kind == "glitch"]
        self._last_syncs = -1
        self._t0: float | None = None  # clock of the first SYNC
        self._last_tick: float | None = None
        self._period_s = 1e-3
        self._budget = math.inf  # bits lower-priority frames may still use in this cycle
        self._starve_id = 0x800
        self._charged: tuple[int, float] | None = None
        self._charged_lost = False
        self._held: list[tuple[int, Callable[[float], None]]] = []  # lockstep delays
        self._active_starver: _Fault | None = None
        self._prev_hook = None

    @property
    def origin(self) -> int:
        """SYNCs received before cycle 0 (default 0: the first SYNC is cycle 0). `hil run`
        sends one SYNC before its loop (to read the pose): a caller that counts cycles as the
        loop does sets `origin = emulator.stats.syncs` just before the loop's first SYNC.
        Faults with a start (at_cycle / at_s) are re-armed, as if nothing had happened yet."""
        return self._origin

    @origin.setter
    def origin(self, syncs: int) -> None:
        delta = int(syncs) - self._origin
        self._origin = int(syncs)
        self._held = [(c - delta, r) for c, r in self._held]  # due cycles in the new numbering
        for f in self.faults:
            s = f.spec
            if s.at_cycle is None and s.at_s is None:
                continue  # from power-on: already running
            f.state = 0
            f.start_cycle = f.start_t = None
            f.burst_left = 0
            f.credit = 0.0
            f.stats = FaultStats(f.stats.spec)
        self._t0 = None  # at_s counts from the next SYNC too

    # -- FrameTap ------------------------------------------------------------------------
    def attach(self, emulator: Any) -> None:
        self.emu = emulator
        self._period_s = emulator.options.period_s
        nodes = tuple(emulator.options.node_ids)
        for f in self.faults:
            n = f.spec.node
            if n and n not in nodes:
                raise FaultSpecError(f"{f.stats.spec}: node {n} is not one of the emulator's nodes {nodes}")
        if emulator.sample_hook is not self._sample_hook:
            self._prev_hook = emulator.sample_hook
            emulator.sample_hook = self._sample_hook

    def rx(self, node_id: int, can_id: int, data: bytes, now: float, deliver: Callable) -> None:
        """A frame from the bus to drive `node_id`: `deliver(data, t)` now, later or never."""
        if self.dead:
            return
        faults = self._rx_faults
        if faults or self._starvers:
            self._through(True, faults, node_id, can_id, data, now, deliver)
        else:
            deliver(data, now)

    def tx(
        self, node_id: int, can_id: int, data: bytes, now: float, send: Callable[[int, bytes], None]
    ) -> None:
        """A frame from drive `node_id` to the bus: `send(can_id, data)` now, later or never."""
        if self.dead:
            return
        faults = self._tx_faults
        if faults or self._starvers:
            self._through(False, faults, node_id, can_id, data, now, send)
        else:
            send(can_id, data)

    def _through(
        self,
        rx: bool,
        faults: list[_Fault],
        node_id: int,
        can_id: int,
        data: bytes,
        now: float,
        out: Callable,
    ) -> None:
        """One frame through the window faults of its direction (`rx`: to the drive), in
        their order: babble starvation first, then each matching fault may drop, change or
        delay it (delays add up). `out` is the direction's way on: `deliver(data, t)` to the
        drive, `send(can_id, data)` to the bus."""
        # The frame's kind (inline: this runs for every frame while faults are installed).
        if not rx:
            kind = _TX_BASES.get(can_id - node_id, "other")
        elif can_id == obj.NMT_COB_ID:
            kind = "nmt"
        elif (drive := self.emu.by_node.get(node_id)) is not None and can_id == drive.sync_cob_id:
            kind = "sync"
        elif can_id == obj.SDO_RX_BASE + node_id:
            kind = "sdo"
        else:
            kind = "rpdo"  # everything else a drive consumes is one of its RPDOs
        if self._starvers and self._starved(can_id, data, now, rx):
            return
        delay = 0.0
        for f in faults:
            if not self._matches(f, node_id, kind, now):
                continue
            data, d, drop = self._apply(f, data)
            if drop:
                return
            delay += d
        if delay > 0.0:
            self._hold(now, delay, (lambda t: out(data, t)) if rx else (lambda t: out(can_id, data)))
        elif rx:
            out(data, now)
        else:
            out(can_id, data)

    def _hold(self, now: float, delay: float, release: Callable[[float], None]) -> None:
        """Realtime: release after `delay` on the emulator's clock (its timers). Lockstep: the
        robot's time only moves at SYNC, so the frame goes at the first SYNC at least `delay`
        later (ceil(delay / period) cycles, at least one): deterministic, whatever the wall
        clock does."""
        if self.emu.lockstep:
            cycles = max(1, math.ceil(delay / self._period_s - 1e-9))
            self._held.append((self._cycle() + cycles, release))
        else:
            self.emu.scheduler.call_at(now + delay, lambda t: None if self.dead else release(t))

    def _release_held(self, now: float) -> None:
        cycle = self._cycle()
        due = [r for c, r in self._held if c <= cycle]
        if due:
            self._held = [(c, r) for c, r in self._held if c > cycle]
            for release in due:
                release(now)

    # -- window --------------------------------------------------------------------------
    def _cycle(self) -> int:
        # index of the last SYNC received (relative to `origin`); -1 before the first
        return self.emu.stats.syncs - 1 - self.origin

    def _time(self, now: float, cycle: int) -> float | None:
        if cycle < 0:
            return None
        if self.emu.lockstep:
            return cycle * self._period_s
        return now - self._t0 if self._t0 is not None else None

    def _update(self, f: _Fault, now: float) -> bool:
        """Advance f's window state; True while it is active."""
        if f.state == 2:
            return False
        s = f.spec
        cycle = self._cycle()
        if f.state == 0:
            if s.at_cycle is not None:
                started = cycle >= s.at_cycle
            elif s.at_s is not None:
                t = self._time(now, cycle)
                started = t is not None and t >= s.at_s - 1e-12
            else:
                started = True  # from power-on
            if not started:
                return False
            f.state = 1
            f.start_cycle = max(cycle, 0) if s.at_cycle is None and s.at_s is None else cycle
            f.start_t = now
            f.stats.started_cycle = f.start_cycle
        if f.for_cycles is not None:
            if cycle >= f.start_cycle + f.for_cycles:
                return self._end(f, cycle)
        elif s.for_s is not None:
            if self.emu.lockstep:
                t = self._time(now, cycle)
                t_start = f.start_cycle * self._period_s
                if t is not None and t >= t_start + s.for_s - 1e-12:
                    return self._end(f, cycle)
            elif now - f.start_t >= s.for_s:
                return self._end(f, cycle)
        return True

    @staticmethod
    def _end(f: _Fault, cycle: int) -> bool:
        f.state = 2
        f.stats.ended_cycle = cycle
        return False

    def _matches(self, f: _Fault, node: int, kind: str, now: float) -> bool:
        n = f.spec.node
        if n and n != node:
            return False
        if (
            f.frames is not None
            and kind not in f.frames
            and not (kind in ("tpdo1", "tpdo2") and "tpdo" in f.frames)
        ):
            return False
        return self._update(f, now)

    def _apply(self, f: _Fault, data: bytes) -> tuple[bytes, float, bool]:
        """(data, added delay, dropped) for one matching frame."""
        s = f.spec
        st = f.stats
        st.matched += 1
        k = s.kind
        if k == "loss":
            if f.burst_left > 0:
                f.burst_left -= 1
            elif s.rate < 1.0 and f.rng.random() >= s.rate:
                return data, 0.0, False
            else:
                f.burst_left = s.burst - 1
            self._effect(f)
            st.dropped += 1
            return data, 0.0, True
        if s.rate < 1.0 and f.rng.random() >= s.rate:
            return data, 0.0, False
        if k in ("sync_loss", "stuck"):
            self._effect(f)
            st.dropped += 1
            return data, 0.0, True
        if k == "delay":
            d = s.delay_s + (f.rng.uniform(0.0, s.jitter_s) if s.jitter_s else 0.0)
            self._effect(f)
            st.delayed += 1
            return data, d, False
        if k == "corrupt":
            if not data:
                return data, 0.0, False
            b = bytearray(data)
            if s.xor:
                for i, m in enumerate(s.xor[: len(b)]):
                    b[i] ^= m
            else:  # distinct bits: flipping one twice would undo it
                for bit in f.rng.sample(range(8 * len(b)), min(s.bits or 1, 8 * len(b))):
                    b[bit >> 3] ^= 1 << (bit & 7)
            self._effect(f)
            st.corrupted += 1
            return bytes(b), 0.0, False
        if k == "dlc":
            n = len(data)
            new = s.dlc if s.dlc is not None else f.rng.choice([x for x in range(9) if x != n])
            if new == n:
                return data, 0.0, False
            self._effect(f)
            st.resized += 1
            return (
                (data[:new] if new < n else data + bytes(f.rng.randrange(256) for _ in range(new - n))),
                0.0,
                False,
            )
        return data, 0.0, False

    def _effect(self, f: _Fault) -> None:
        if f.stats.first_effect_cycle is None:
            f.stats.first_effect_cycle = self._cycle()

    # -- babble starvation ---------------------------------------------------------------
    def _starved(self, can_id: int, data: bytes, now: float, rx: bool) -> bool:
        """A frame of lower priority than an active babbler that does not fit in what the
        babbler leaves of this cycle is lost (counted on the babble fault)."""
        if self._budget == math.inf or can_id <= self._starve_id:
            return False
        if rx:
            # one bus frame reaches several drives (SYNC, NMT, shared RPDO): charge it once
            key = (can_id, now)
            if self._charged == key:
                return self._charged_lost
            self._charged = key
        cost = frame_bits(len(data))
        lost = cost > self._budget
        if lost:
            f = self._active_starver
            f.stats.starved += 1
            self._effect(f)
        else:
            self._budget -= cost
        if rx:
            self._charged_lost = lost
        return lost

    # -- per SYNC ------------------------------------------------------------------------
    def _sample_hook(self, i: int, pos: int, vel: int, now: float) -> tuple[int, int]:
        syncs = self.emu.stats.syncs
        if syncs != self._last_syncs:
            self._last_syncs = syncs
            self._tick(now)
        if self._prev_hook is not None:
            pos, vel = self._prev_hook(i, pos, vel, now)
        if self.dead:
            return pos, vel
        node = self.emu.options.node_ids[i]
        for f in self._glitches:
            s = f.spec
            if (s.node and s.node != node) or not self._update(f, now):
                continue
            f.stats.matched += 1
            counts = round(s.rad * self.emu.drives[i].counts_per_rad) if s.rad else s.counts
            pos = max(INT32[0], min(INT32[1], pos + counts))
            vel = max(INT32[0], min(INT32[1], vel + s.vel_counts))
            f.stats.glitched += 1
            self._effect(f)
        return pos, vel

    def _tick(self, now: float) -> None:
        """Once per SYNC, before the drives see it: triggers, floods, the starvation budget."""
        if self._t0 is None:
            self._t0 = now
        dt = self._period_s if self.emu.lockstep or self._last_tick is None else now - self._last_tick
        self._last_tick = now
        if self.dead:
            return
        self._budget = math.inf
        self._starve_id = 0x800
        if self._held:
            self._release_held(now)  # late frames of earlier cycles go out first
        for f in self.faults:
            k = f.spec.kind
            if k in _TRIGGERS:
                if f.state == 0 and self._update(f, now):
                    self._fire(f, now)
                    if self.dead:
                        return
            elif k in _FLOODS and self._update(f, now):
                self._flood(f, dt)

    def _fire(self, f: _Fault, now: float) -> None:
        s = f.spec
        f.state = 2
        f.stats.fired += 1
        f.stats.ended_cycle = f.start_cycle
        self._effect(f)
        if s.kind == "emcy":
            for d in self.emu.drives:
                if not s.node or d.node_id == s.node:
                    d.inject_fault(s.code, now, b"FAULT")
        elif s.kind == "kill":
            if self.on_kill is not None:
                self.on_kill()
            self.dead = True
            # The robot's model goes with the process: frozen where it is (without this it
            # would integrate the last torques on to a joint stop, a plant failure of its own).
            self.emu.freeze_plant("the emulator was killed (fault injection)")

    def _flood(self, f: _Fault, dt: float) -> None:
        s = f.spec
        n = s.frames_per_cycle
        if n is None:
            f.credit += s.rate_hz * dt
            n = min(int(f.credit), s.max_per_cycle)
            f.credit -= int(f.credit)  # what exceeds the cap is not carried over: bounded
        if n <= 0:
            return
        rng = f.rng
        bits = 0
        send = self.emu.send_frame
        babble = s.kind == "babble"
        for _ in range(n):
            if s.can_id is not None:
                cid = s.can_id
            elif babble:
                cid = s.babble_id
            elif s.extended:
                cid = rng.randrange(0x800, 0x2000_0000)
            else:
                cid = rng.choice(_UNKNOWN_POOL)
            dlc = s.dlc if s.dlc is not None else (8 if babble else rng.randrange(9))
            data = bytes(rng.randrange(256) for _ in range(dlc))
            send(cid, data, extended=s.extended)
            bits += frame_bits(dlc, extended=s.extended)
        f.stats.sent += n
        self._effect(f)
        if babble and s.starve:
            capacity = s.bitrate * self._period_s
            left = max(0.0, capacity - bits)
            if left < self._budget:
                self._budget = left
                self._starve_id = s.babble_id if not s.extended else 0x7FF  # an extended id loses to 11-bit
                self._active_starver = f

    # -- report --------------------------------------------------------------------------
    def report(self) -> list[dict[str, Any]]:
        return [dataclasses.asdict(f.stats) for f in self.faults]


def install(
    emulator: Any,
    specs: Sequence[FaultSpec | str] | None = None,
    seed: int | None = None,
    *,
    on_kill: Callable[[], None] | None = None,
) -> FaultInjector | None:
    """Install the faults of `emulator.options.faults` (or `specs`) as its frame tap; None if
    there are none. Before `start()`, or in the loop thread (call_soon)."""
    tap = getattr(emulator, "tap", None)
    if isinstance(tap, FaultInjector):  # already installed (by the emulator itself): keep it
        if on_kill is not None:
            tap.on_kill = on_kill
        return tap
    fo = emulator.options.faults
    if specs is None:
        specs = fo.specs()
    if not specs:
        return None
    if seed is None:
        seed = fo.seed if fo.seed is not None else emulator.options.seed
        if seed is None:
            seed = emulator.options.plant.seed
    inj = FaultInjector(specs, seed, on_kill=on_kill)
    emulator.set_tap(inj)
    return inj
