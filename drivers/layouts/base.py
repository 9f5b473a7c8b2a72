"""The `Layout` base: what every PDO layout of a CiA 402 cyclic synchronous torque drive set
has in common, and the contract a layout subclass fulfils.

A layout is the single owner of what the PDOs carry:
- the PDOs of each drive (`pdos(node)`: communication and mapping parameters, CiA 301
  7.5.2.35/36), which bring-up writes and reads back, and the ones it disables (`unused_pdos`);
- the COB-IDs, and the check that none is used twice (`check_ids`);
- the frames of a cycle for the bus-load arithmetic (`frames`);
- the codec the cyclic master runs at 1 kHz: `feedback_struct` / `status_struct` decode what
  the drives send, `command_writer` packs and sends the torques and controlwords.

Feedback side, common to the layouts here and overridable by a subclass: TPDO1 (0x180 + node)
= position actual INTEGER32 + velocity actual INTEGER32, synchronous (8 bytes); TPDO2
(0x280 + node) = statusword UNSIGNED16, on change + event timer. All CANopen data is
little-endian (CiA 301 7.1.2).
"""

from __future__ import annotations

import struct
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, ClassVar, Final, Literal

from drivers import objects as obj
from drivers.errors import LayoutError
from drivers.pdo import SYNC_COUNTER_MAX, SYNC_COUNTER_MIN

if TYPE_CHECKING:
    import can

# How an event-driven PDO is repeated when nothing changes (`Pdo.repeat`).
EVENT_TIMER: Final = "event timer"  # a TPDO the drive resends every event timer (0x18xx:05)
REFRESH: Final = "refresh"  # an RPDO the master resends every `controlword_refresh_cycles`
Repeat = Literal["event timer", "refresh"]

# PDO numbers a CiA 402 drive has by default (4 RPDOs and 4 TPDOs): bring-up disables those
# the layout does not use, so that a drive's factory mapping puts nothing else on the bus.
DRIVE_PDO_NUMBERS: Final = (1, 2, 3, 4)

Send = Callable[["can.Message"], bool]  # sends one frame; False when the send failed


def pdo_map_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping entry (CiA 301 7.5.2.36): index << 16 | subindex << 8 | length in bits."""
    return (index << 16) | (subindex << 8) | bits


@dataclass(frozen=True)
class Pdo:
    """One PDO of one drive, as bring-up writes it and the bus carries it."""

    tx: bool  # True: a TPDO (drive -> master); False: an RPDO (master -> drive)
    number: int  # 1-based: TPDO1 is 0x1800 / 0x1A00, RPDO1 is 0x1400 / 0x1600
    cob_id: int
    trans_type: int  # CiA 301 7.5.2.35: 1..240 synchronous, 254/255 event driven
    entries: tuple[int, ...]  # mapping entries, `pdo_map_entry`
    what: str  # what it carries, for names: "pos+vel", "statusword", ...
    repeat: Repeat | None = None  # how an event-driven PDO is repeated
    shared: bool = False  # one frame that all drives receive, each mapping its own part

    @property
    def name(self) -> str:
        return f"{'TPDO' if self.tx else 'RPDO'}{self.number}"

    @property
    def comm_index(self) -> int:
        return (obj.TPDO_COMM_BASE if self.tx else obj.RPDO_COMM_BASE) + self.number - 1

    @property
    def map_index(self) -> int:
        return (obj.TPDO_MAP_BASE if self.tx else obj.RPDO_MAP_BASE) + self.number - 1

    @property
    def dlc(self) -> int:
        return sum(e & 0xFF for e in self.entries) // 8

    @property
    def synchronous(self) -> bool:
        return self.trans_type <= 240


@dataclass(frozen=True)
class Frame:
    """One frame of a cycle's layout, for bus-load arithmetic and documentation."""

    name: str
    cob_id: int
    dlc: int
    direction: Literal["master->drives", "drive->master"]
    per_cycle: bool = True  # False: event-driven, not counted in the cyclic load
    repeat: Repeat | None = None  # event-driven: how it is repeated (background load)
    group: str = ""  # the same PDO of every drive, e.g. "statusword TPDO2"


class CommandWriter(ABC):
    """Packs one cycle's torques and controlwords into a layout's preallocated RPDO frames
    and sends them with `send`. Built once per master; `write` runs every cycle, so it
    allocates nothing and calls only precompiled `struct.Struct.pack_into` and `send`."""

    frames: tuple[can.Message, ...]  # every frame it sends, preallocated

    @abstractmethod
    def write(self, torques_permille: Sequence[int], controlwords: Sequence[int]) -> None:
        """Send drive i's torque (INTEGER16 per mille, already clipped) and controlword."""


def values_per_drive(value: Any, node_ids: Sequence[int], what: str) -> list:
    """One value per drive: an iterable (list, tuple, array) gives one value for each drive
    and must have as many; anything else (a number, None, a `Scaling`) is every drive's."""
    if not isinstance(value, Iterable) or isinstance(value, str | bytes):
        return [value] * len(node_ids)
    values = list(value)
    if len(values) != len(node_ids):
        raise LayoutError(f"{what}: {len(values)} values for {len(node_ids)} drives {tuple(node_ids)}")
    return values


@dataclass(frozen=True)
class Layout(ABC):
    """A PDO layout for the drives `node_ids` (see the module docstring).

    A subclass sets `name` (the `[drives] layout` string) and `title`, and defines
    `command_pdos` and `command_writer`; everything else derives from its PDOs. Constructed
    with bad parameters it raises `LayoutError`.
    """

    name: ClassVar[str]
    title: ClassVar[str]  # for texts: "one RPDO per drive", "the shared torque RPDO"
    max_drives: ClassVar[int] = obj.NODE_ID_MAX

    # TPDO1 and TPDO2 as the cyclic master decodes them: unpack_from(data) gives
    # (position 0x6064 increments, velocity 0x606C increments/s) and (statusword 0x6041,).
    feedback_struct: ClassVar[struct.Struct] = struct.Struct("<ii")
    status_struct: ClassVar[struct.Struct] = struct.Struct("<H")

    node_ids: tuple[int, ...] = field(default=(1, 2, 3), metadata={"help": "drive node ids"})
    sync_counter: bool = field(default=True, metadata={"help": "SYNC carries the CiA 301 counter"})
    sync_overflow: int = field(default=240, metadata={"range": (SYNC_COUNTER_MIN, SYNC_COUNTER_MAX)})

    def __post_init__(self) -> None:
        object.__setattr__(self, "node_ids", tuple(self.node_ids))
        if not self.node_ids:
            raise LayoutError("at least one node id is needed")
        if len(set(self.node_ids)) != len(self.node_ids):
            raise LayoutError(f"node ids must be distinct, got {self.node_ids}")
        for n in self.node_ids:
            if not obj.NODE_ID_MIN <= n <= obj.NODE_ID_MAX:
                raise LayoutError(f"node id {n} outside {obj.NODE_ID_MIN}..{obj.NODE_ID_MAX}")
        if len(self.node_ids) > self.max_drives:
            raise LayoutError(f"the {self.name} layout takes at most {self.max_drives} drives")
        if not SYNC_COUNTER_MIN <= self.sync_overflow <= SYNC_COUNTER_MAX:
            raise LayoutError(f"sync_overflow must be {SYNC_COUNTER_MIN}..{SYNC_COUNTER_MAX}")
        node = self.node_ids[0]
        for pdo, st in (
            (self.feedback_pdo(node), self.feedback_struct),
            (self.status_pdo(node), self.status_struct),
        ):
            if pdo.dlc != st.size:
                raise LayoutError(
                    f"{self.name}: {pdo.name} maps {pdo.dlc} bytes but its decoder takes {st.size}"
                )

    @classmethod
    def from_options(cls, **options: Any) -> Layout:
        """The layout from a configuration's options, taking the ones it has (`shared_cob_id`
        means nothing to a layout without a shared PDO)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in options.items() if k in names})

    # ------------------------------------------------------------------ PDOs of a drive
    def feedback_pdo(self, node: int) -> Pdo:
        return Pdo(
            True,
            1,
            obj.TPDO1_BASE + node,
            obj.TRANS_SYNC_EVERY,
            (
                pdo_map_entry(obj.POSITION_ACTUAL_VALUE, 0, 32),
                pdo_map_entry(obj.VELOCITY_ACTUAL_VALUE, 0, 32),
            ),
            "pos+vel",
        )

    def status_pdo(self, node: int) -> Pdo:
        # Event driven: a state change is reported at once, the event timer repairs a loss.
        return Pdo(
            True,
            2,
            obj.TPDO2_BASE + node,
            obj.TRANS_EVENT_PROFILE,
            (pdo_map_entry(obj.STATUSWORD, 0, 16),),
            "statusword",
            repeat=EVENT_TIMER,
        )

    @abstractmethod
    def command_pdos(self, node: int) -> tuple[Pdo, ...]:
        """The RPDOs that carry the target torque 0x6071 and the controlword 0x6040 to `node`."""

    def pdos(self, node: int) -> tuple[Pdo, ...]:
        """Every PDO of `node` that the layout uses, in the order bring-up configures them."""
        return (self.feedback_pdo(node), self.status_pdo(node), *self.command_pdos(node))

    def unused_pdos(self, node: int) -> tuple[tuple[bool, int], ...]:
        """(tx, number) of the drive's default PDOs the layout does not use: disabled."""
        used = {(p.tx, p.number) for p in self.pdos(node)}
        return tuple((tx, k) for k in DRIVE_PDO_NUMBERS for tx in (False, True) if (tx, k) not in used)

    # ------------------------------------------------------------------ COB-IDs
    def slot(self, node: int) -> int:
        """Index of `node` in `node_ids` (its place in per-drive arrays and shared PDOs)."""
        return self.node_ids.index(node)

    def per_drive(self, value: Any, what: str) -> list:
        """`value` as one value per drive of the layout (see `values_per_drive`)."""
        return values_per_drive(value, self.node_ids, what)

    def command_cob_ids(self) -> tuple[int, ...]:
        """The COB-IDs the master sends RPDOs on (another sender there is a foreign master)."""
        out: dict[int, None] = {}
        for node in self.node_ids:
            for pdo in self.command_pdos(node):
                out[pdo.cob_id] = None
        return tuple(out)

    def _pdo_label(self, pdo: Pdo, node: int) -> str:
        return f"{pdo.name} {pdo.what}" + ("" if pdo.shared else f" node {node}")

    def cob_id_uses(self, master_node_id: int | None = None) -> dict[int, list[str]]:
        """Every COB-ID of the bus with what uses it: the pre-defined connection set of each
        node (and of the master when it produces a heartbeat), then the layout's PDOs."""
        uses: dict[int, list[str]] = {}

        def add(cob: int, what: str) -> None:
            uses.setdefault(cob, []).append(what)

        add(obj.NMT_COB_ID, "NMT")
        add(obj.SYNC_COB_ID, "SYNC")
        nodes = [(node, "") for node in self.node_ids]
        if master_node_id is not None:
            nodes.append((master_node_id, " (master)"))
        for node, who in nodes:
            add(obj.EMCY_BASE + node, f"EMCY node {node}{who}")
            add(obj.SDO_TX_BASE + node, f"SDO tx node {node}{who}")
            add(obj.SDO_RX_BASE + node, f"SDO rx node {node}{who}")
            add(obj.HEARTBEAT_BASE + node, f"heartbeat node {node}{who}")
        shared = {}  # a shared PDO is one frame, whichever drive's mapping names it
        for node in self.node_ids:
            for pdo in self.pdos(node):
                if pdo.shared:
                    shared.setdefault((pdo.cob_id, self._pdo_label(pdo, node)), None)
                else:
                    add(pdo.cob_id, self._pdo_label(pdo, node))
        for cob, what in shared:
            add(cob, what)
        return uses

    def check_ids(self, master_node_id: int | None = None) -> None:
        """Refuse COB-IDs used twice (e.g. a shared torque COB-ID equal to a drive's TPDO):
        `LayoutError` naming every clash and both uses."""
        uses = self.cob_id_uses(master_node_id)
        clashes = [f"0x{cob:03X}: {' and '.join(w)}" for cob, w in sorted(uses.items()) if len(w) > 1]
        if clashes:
            raise LayoutError("COB-IDs used twice: " + "; ".join(clashes))

    # ------------------------------------------------------------------ bus load
    def frames(self) -> list[Frame]:
        """SYNC and every PDO frame, in the order of a cycle: SYNC, the drives' feedback, the
        commands, the statuswords (a shared PDO once)."""
        out = [Frame("SYNC", obj.SYNC_COB_ID, 1 if self.sync_counter else 0, "master->drives")]
        first = self.node_ids[0]
        wire = [
            (node, (self.feedback_pdo(node), *self.command_pdos(node), self.status_pdo(node)))
            for node in self.node_ids
        ]
        for k in range(len(wire[0][1])):
            for node, pdos in wire:
                pdo = pdos[k]
                if pdo.shared and node != first:
                    continue
                out.append(
                    Frame(
                        self._pdo_label(pdo, node),
                        pdo.cob_id,
                        pdo.dlc,
                        "drive->master" if pdo.tx else "master->drives",
                        per_cycle=pdo.synchronous,
                        repeat=pdo.repeat,
                        group=f"{pdo.what} {pdo.name}",
                    )
                )
        return out

    # ------------------------------------------------------------------ hot path
    @abstractmethod
    def command_writer(self, send: Send, *, controlword_refresh_cycles: int = 100) -> CommandWriter:
        """A writer with this layout's RPDO frames preallocated, sending with `send`.
        `controlword_refresh_cycles`: an event-driven controlword RPDO is also resent after
        that many cycles without a change (0: never), so a drive that lost one gets it."""

    def _checked_struct(self, fmt: str, pdo: Pdo) -> struct.Struct:
        """A precompiled codec for `pdo`; `LayoutError` if its size is not the mapped size."""
        st = struct.Struct(fmt)
        if st.size != pdo.dlc:
            raise LayoutError(f"{self.name}: {pdo.name} maps {pdo.dlc} bytes, its codec packs {st.size}")
        return st
