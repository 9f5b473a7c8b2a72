"""Drive bring-up over SDO/NMT with the canopen library, on an already open python-can bus.

`bring_up(bus, layout, scaling_expected, period_s, heartbeat_ms, ...)` attaches a
`canopen.Network` to the bus (its Notifier thread runs only during bring-up and is stopped at
the end, so that the cyclic path polls `bus.recv` alone), then runs `DRIVE_STEPS` for every
drive of the layout, in the order CiA 301 and CiA 402 want them:

1. NMT enter pre-operational (PDOs and communication objects may only change there);
2. device type 0x1000 (refused unless profile 402) and identity 0x1018 (compared with the
   expected identity, if given); supported drive modes 0x6502 (must include mode 10);
3. scaling: 0x608F encoder increments / motor revolutions and 0x6076 rated torque, compared
   with the expected `Scaling`;
4. PDO mapping: the layout's PDOs (`Layout.pdos`), each in the CiA 301 order (invalidate the
   COB-ID, transmission type, mapping count 0, entries, count, valid COB-ID; all read back),
   then the drive's other default PDOs disabled (`Layout.unused_pdos`);
5. SYNC consumer 0x1005, communication cycle period 0x1006, counter overflow 0x1019 (written
   while 0x1006 is 0, as CiA 301 requires);
6. heartbeat producer 0x1017, consumer 0x1016:01 of the master's heartbeat (if produced:
   node id in bits 16-23, consumer time in ms in bits 0-15, CiA 301 7.5.2.31);
7. abort connection option code 0x6007 (CiA 402 6.2.1): what the drive does when it loses
   the master (its 0x1016 consumer times out): fault, disable voltage, quick stop or nothing;
8. mode 10 (cyclic synchronous torque) to 0x6060, confirmed on 0x6061;
9. max torque 0x6072 written (if given) and read back; statusword 0x6041 read;
then NMT start for all, confirmed by an OPERATIONAL heartbeat when heartbeats are on.

Each failing step raises `BringUpError` naming the node, the step, the object and the SDO
abort text. The master needs no EDS: it types the standard objects itself (`drivers.eds.
standard_od`; `[drives] eds` only adds names). Optional objects a drive lacks are adapted
to and noted (`DriveInfo.notes`, a log warning naming the object): no 0x1005 (the default SYNC
COB-ID), no 0x1006, no 0x1016 (the drive does not supervise the master), no 0x6007, no
0x608F / 0x6076 (the configuration's units); refused where that is not safe: no 0x1019 with a
SYNC counter, no dummy mapping for a layout that needs it, 0x6076 = 0. A drive found in Fault
is refused unless its 0x603F is what a master's end causes (`MASTER_LOSS_FAULTS`: the cyclic
master resets those) or `reset_faults_at_start` is set.

The layout's COB-IDs and bus load are checked first (`Layout.check_ids`,
`drivers.busload.check_fits`): a layout that cannot fit is refused, above 80 % a
`BusLoadWarning` is issued.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can

from drivers import busload, cia402
from drivers import objects as obj
from drivers.driveinfo import DriveInfo, Identity
from drivers.errors import BringUpError, CyclicConfigError, sdo_abort_text
from drivers.layouts import EVENT_TIMER, LAYOUT_NAMES, LAYOUTS, Frame, Layout, Pdo, make_layout
from drivers.pdo import SYNC_COUNTER_MAX, SYNC_COUNTER_MIN, describe_emcy
from drivers.units import Scaling

__all__ = [
    "ABORT_CONNECTION_OPTIONS",
    "CONSUMER_PERIODS",
    "DEFAULT_MASTER_NODE_ID",
    "DRIVE_STEPS",
    "BusLoadWarning",
    "DriveInfo",
    "DrivesConfig",
    "ExpectedIdentity",
    "Identity",
    "bring_up",
    "bring_up_from_config",
    "check_bus_load",
]

log = logging.getLogger(__name__)

ABORT_OBJECT_DOES_NOT_EXIST = 0x06020000
ABORT_SUBINDEX_DOES_NOT_EXIST = 0x06090011
_ABSENT = (ABORT_OBJECT_DOES_NOT_EXIST, ABORT_SUBINDEX_DOES_NOT_EXIST)
MAX_HEARTBEAT_MS = 0xFFFF  # 0x1017 and the 0x1016 time field are UNSIGNED16 ms
# Not 127 (0x7F): configuration tools and canopen's own examples like to take the highest
# id; drives are numbered from 1 up. 0x70 leaves 0x71..0x7E to tools and 1..0x6F to devices.
DEFAULT_MASTER_NODE_ID = 0x70
# The drives' consumer time for the master's heartbeat, in master heartbeat periods: one
# lost frame (or a late one) is tolerated, two in a row are not.
CONSUMER_PERIODS = 3
# `abort_connection` in the config -> 0x6007 value (CiA 402 6.2.1).
ABORT_CONNECTION_OPTIONS = {
    "none": obj.ABORT_CONNECTION_NO_ACTION,
    "fault": obj.ABORT_CONNECTION_FAULT,
    "disable_voltage": obj.ABORT_CONNECTION_DISABLE_VOLTAGE,
    "quick_stop": obj.ABORT_CONNECTION_QUICK_STOP,
}


# EMCY codes (0x603F) of the faults a drive takes when its master goes away (0x6007 "fault"
# on a heartbeat loss, a SYNC loss, an RPDO timeout, an NMT change while enabled): the next
# master resets them; a drive in any other fault at bring-up is refused.
MASTER_LOSS_FAULTS = frozenset(
    (obj.EMCY_HEARTBEAT_ERROR, obj.EMCY_SYNC_ERROR, obj.EMCY_RPDO_TIMEOUT, obj.EMCY_COMMUNICATION)
)


class BusLoadWarning(UserWarning):
    """The layout fits the cycle but with little margin (above drivers.busload.WARN_LOAD)."""


@dataclass(frozen=True)
class ExpectedIdentity:
    """The identity (0x1018) a drive must have; None fields are not checked."""

    vendor_id: int | None = None
    product_code: int | None = None
    revision: int | None = None
    serial: int | None = None

    def mismatches(self, ident: Identity) -> list[str]:
        out = []
        for name, sub in (("vendor_id", 1), ("product_code", 2), ("revision", 3), ("serial", 4)):
            want = getattr(self, name)
            have = getattr(ident, name)
            if want is not None and want != have:
                out.append(f"{name} (0x1018:{sub:02X}) is 0x{have:08X}, expected 0x{want:08X}")
        return out


@dataclass
class DrivesConfig:
    """The `[drives]` table: the drives, the PDO layout and the communication parameters."""

    node_ids: tuple[int, ...] = field(default=(1, 2, 3), metadata={"range": (1, 127), "help": "node ids"})
    layout: str = field(
        default="per_drive",
        metadata={
            "choices": LAYOUT_NAMES,
            "help": "PDO layout: " + ", or ".join(f"{n} ({c.title})" for n, c in LAYOUTS.items()),
        },
    )
    period_s: float = field(
        default=0.001, metadata={"range": (1e-4, 1.0), "help": "communication cycle period (SYNC) [s]"}
    )
    sync_counter: bool = field(default=True, metadata={"help": "SYNC carries the CiA 301 counter"})
    sync_overflow: int = field(default=240, metadata={"range": (SYNC_COUNTER_MIN, SYNC_COUNTER_MAX)})
    shared_cob_id: int = field(default=obj.SHARED_TORQUE_COB_ID, metadata={"range": (0x181, 0x57F)})
    heartbeat_ms: int = field(
        default=100, metadata={"range": (0, MAX_HEARTBEAT_MS), "help": "drive heartbeat period (0x1017) [ms]"}
    )
    heartbeat_timeout_ms: float = field(
        default=300.0,
        metadata={"range": (0.0, 60_000.0), "help": "master's consumer time per drive [ms]; 0: off"},
    )
    tpdo2_event_timer_ms: int = field(
        default=50, metadata={"range": (0, 0xFFFF), "help": "statusword TPDO2 sent at least this often"}
    )
    max_torque_nm: float = field(
        default=23.0, metadata={"range": (0.001, 10_000.0), "help": "written to 0x6072 [N m]"}
    )
    counts_per_rev: int = field(
        default=2**20, metadata={"range": (1, 2**31 - 1), "help": "expected 0x608F increments/rev"}
    )
    rated_torque_mnm: int = field(
        default=10_000, metadata={"range": (1, 10_000_000), "help": "expected 0x6076 [mN m]"}
    )
    position_offset_counts: tuple[int, ...] = field(
        default=(), metadata={"help": "per drive increments at q = 0; empty: all 0"}
    )
    direction: tuple[int, ...] = field(default=(), metadata={"help": "per drive +1 / -1; empty: all +1"})
    vendor_id: int | None = field(default=None, metadata={"help": "expected 0x1018:01; unset: any"})
    product_code: int | None = field(default=None, metadata={"help": "expected 0x1018:02; unset: any"})
    revision: int | None = field(default=None, metadata={"help": "expected 0x1018:03; unset: any"})
    master_node_id: int | None = field(
        default=DEFAULT_MASTER_NODE_ID,
        metadata={"range": (1, 127), "help": "the master's own node id, heartbeat on 0x700 + id"},
    )
    master_heartbeat_ms: int = field(
        default=100,
        metadata={"range": (1, MAX_HEARTBEAT_MS), "help": "master heartbeat period [ms]"},
    )
    master_consumer_ms: int | None = field(
        default=None,
        metadata={
            "range": (1, MAX_HEARTBEAT_MS),
            "help": f"drives' 0x1016 consumer time for the master [ms]; unset: {CONSUMER_PERIODS} x "
            "master_heartbeat_ms",
        },
    )
    abort_connection: str = field(
        default="fault",
        metadata={
            "choices": tuple(ABORT_CONNECTION_OPTIONS),
            "help": "0x6007: the drives' reaction when the master's heartbeat stops",
        },
    )
    sdo_timeout_s: float = field(default=0.3, metadata={"range": (0.01, 10.0)})
    first_run_check: bool = field(
        default=True,
        metadata={
            "help": 'rig.target = "drives": check the zero, the limits and a slow first run before '
            "tracking (hil.rig.first_run); false only where the drives are known (a sim-target)"
        },
    )
    reset_faults_at_start: bool = field(
        default=False,
        metadata={
            "help": "a drive found in Fault at bring-up is reset by the master and enabled; false: "
            "bring-up refuses it, naming its 0x603F (`hil drives reset-faults` after the cause is fixed)"
        },
    )
    eds: str = field(
        default="",
        metadata={
            "help": "EDS (or DCF) of the drives, for object names and types in `hil drives` and a "
            "check of the drives against it; empty: the standard CiA 301/402 objects only (the "
            "master needs no EDS)"
        },
    )
    census_s: float = field(
        default=0.35,
        metadata={
            "range": (0.0, 10.0),
            "help": "listen this long before bring-up (and before the rig starts its emulator) "
            "and refuse to start on another master's or device's traffic (drivers.census) [s]; "
            "at most 0.12 s on the in-process virtual bus; 0: off",
        },
    )
    other_node_ids: tuple[int, ...] = field(
        default=(),
        metadata={
            "range": (1, 127),
            "help": "node ids of other devices of this rig on the bus: their heartbeats are not "
            "taken for another master's",
        },
    )
    state_timeout_cycles: int = field(
        default=500, metadata={"range": (2, 1_000_000), "help": "CiA 402 walk: cycles per state"}
    )
    controlword_refresh_cycles: int = field(
        default=100, metadata={"range": (0, 1_000_000), "help": "shared layout: RPDO2 resend period"}
    )

    def __post_init__(self) -> None:
        self.node_ids = tuple(self.node_ids)
        self.position_offset_counts = tuple(self.position_offset_counts)
        self.direction = tuple(self.direction)
        self.other_node_ids = tuple(self.other_node_ids)
        for name in ("position_offset_counts", "direction"):
            v = getattr(self, name)
            if v and len(v) != len(self.node_ids):
                raise CyclicConfigError(f"drives.{name}: {len(v)} values for {len(self.node_ids)} drives")
        if self.master_node_id is not None and self.master_node_id in self.node_ids:
            raise CyclicConfigError(
                f"drives.master_node_id {self.master_node_id} (0x{self.master_node_id:02X}) is also a "
                f"drive's node id {list(self.node_ids)}: the master's heartbeat would clash with the "
                "drive's; pick a free id"
            )
        if self.abort_connection not in ABORT_CONNECTION_OPTIONS:
            raise CyclicConfigError(
                f"drives.abort_connection {self.abort_connection!r}: one of {list(ABORT_CONNECTION_OPTIONS)}"
            )
        hb = self.master_heartbeat()
        if hb is not None and self.master_consumer_ms is not None and self.master_consumer_ms <= hb[1]:
            raise CyclicConfigError(
                f"drives.master_consumer_ms {self.master_consumer_ms} must be longer than the master "
                f"heartbeat period {self.master_heartbeat_ms} ms, or every heartbeat would time out"
            )

    def to_layout(self, name: str | None = None) -> Layout:
        """The configured layout, or the layout `name` with the same options (`LayoutError`,
        a ValueError, if it is refused)."""
        return make_layout(
            self.layout if name is None else name,
            node_ids=self.node_ids,
            sync_counter=self.sync_counter,
            sync_overflow=self.sync_overflow,
            shared_cob_id=self.shared_cob_id,
        )

    def expected_scalings(self) -> list[Scaling]:
        n = len(self.node_ids)
        offsets = self.position_offset_counts or (0,) * n
        dirs = self.direction or (1,) * n
        return [
            Scaling(
                counts_per_rev=self.counts_per_rev,
                rated_torque_mnm=self.rated_torque_mnm,
                position_offset_counts=o,
                direction=d,
            )
            for o, d in zip(offsets, dirs, strict=True)
        ]

    def expected_identity(self) -> ExpectedIdentity | None:
        if self.vendor_id is None and self.product_code is None and self.revision is None:
            return None
        return ExpectedIdentity(self.vendor_id, self.product_code, self.revision)

    def master_heartbeat(self) -> tuple[int, float] | None:
        """(master node id, heartbeat period ms), or None when the master produces none
        (master_node_id None: only from code, a TOML file cannot unset it)."""
        if self.master_node_id is None:
            return None
        return self.master_node_id, float(self.master_heartbeat_ms)

    def abort_connection_code(self) -> int:
        """The 0x6007 value of `abort_connection`."""
        return ABORT_CONNECTION_OPTIONS[self.abort_connection]


class _Node:
    """SDO access to one drive with every failure turned into a BringUpError."""

    def __init__(self, node, od, timeout_s: float):
        self.node = node
        self.id = node.id
        self.od = od
        self.timeout_s = timeout_s

    def _fail(self, step: str, index: int, sub: int, exc: BaseException, what: str) -> BringUpError:
        import canopen

        if isinstance(exc, canopen.SdoAbortedError):
            return BringUpError(
                step,
                f"the drive refused to {what}: {sdo_abort_text(exc.code)}",
                node_id=self.id,
                index=index,
                subindex=sub,
                abort_code=exc.code,
            )
        if isinstance(exc, canopen.SdoCommunicationError):
            return BringUpError(
                step,
                f"no SDO answer to '{what}' within {self.timeout_s:g} s ({exc}): is node {self.id} "
                "powered, connected, at this node id and bit rate?",
                node_id=self.id,
                index=index,
                subindex=sub,
            )
        return BringUpError(
            step, f"{what} failed: {type(exc).__name__}: {exc}", node_id=self.id, index=index, subindex=sub
        )

    def _var(self, index: int, sub: int):
        return self.od.get_variable(index, sub)

    def read(self, step: str, index: int, sub: int = 0, *, signed: bool = False) -> int:
        try:
            data = self.node.sdo.upload(index, sub)
        except Exception as exc:
            raise self._fail(step, index, sub, exc, f"read 0x{index:04X}:{sub:02X}") from exc
        var = self._var(index, sub)
        try:
            if var is not None:
                return int(var.decode_raw(data))
            return int.from_bytes(data, "little", signed=signed)
        except Exception as exc:
            raise BringUpError(
                step,
                f"cannot decode {bytes(data).hex(' ')} as 0x{index:04X}:{sub:02X}: {exc}",
                node_id=self.id,
                index=index,
                subindex=sub,
            ) from exc

    def exists(self, step: str, index: int, sub: int = 0) -> bool:
        """Whether the drive has the object (an SDO read; the drive's answer, not an EDS's)."""
        try:
            self.node.sdo.upload(index, sub)
        except Exception as exc:
            import canopen

            if isinstance(exc, canopen.SdoAbortedError) and exc.code in _ABSENT:
                return False
            if isinstance(exc, canopen.SdoAbortedError):
                return True  # there, but not readable now (write-only, ...)
            raise self._fail(step, index, sub, exc, f"read 0x{index:04X}:{sub:02X}") from exc
        return True

    def read_optional(self, step: str, index: int, sub: int = 0) -> int | None:
        """None when the drive says the object does not exist."""
        try:
            return self.read(step, index, sub)
        except BringUpError as exc:
            if exc.abort_code in _ABSENT:
                return None
            raise

    def write(self, step: str, index: int, sub: int, value: int, nbytes: int | None = None) -> None:
        var = self._var(index, sub)
        if var is not None:
            data = var.encode_raw(value)
        elif nbytes is not None:
            data = int(value).to_bytes(nbytes, "little", signed=value < 0)
        else:
            raise BringUpError(
                step, "object not in the EDS: type unknown", node_id=self.id, index=index, subindex=sub
            )
        try:
            self.node.sdo.download(index, sub, data)
        except Exception as exc:
            raise self._fail(step, index, sub, exc, f"write 0x{value:X} to 0x{index:04X}:{sub:02X}") from exc

    def write_checked(self, step: str, index: int, sub: int, value: int) -> None:
        self.write(step, index, sub, value)
        back = self.read(step, index, sub)
        if back != value:
            raise BringUpError(
                step,
                f"wrote 0x{value:X} but the drive reads back 0x{back:X}",
                node_id=self.id,
                index=index,
                subindex=sub,
            )


def _configure_pdo(n: _Node, pdo: Pdo, event_timer_ms: int) -> None:
    step = f"{pdo.name} mapping"
    comm, mapping, entries = pdo.comm_index, pdo.map_index, list(pdo.entries)
    # CiA 301: bits 0-29 of a valid PDO's COB-ID must not change; mapping only while invalid.
    current = n.read(step, comm, obj.PDO_COMM_COB_ID)
    if not current & obj.PDO_COB_ID_INVALID:
        n.write(step, comm, obj.PDO_COMM_COB_ID, current | obj.PDO_COB_ID_INVALID)
    n.write(step, comm, obj.PDO_COMM_COB_ID, pdo.cob_id | obj.PDO_COB_ID_INVALID)
    n.write_checked(step, comm, obj.PDO_COMM_TRANSMISSION_TYPE, pdo.trans_type)
    if pdo.tx and pdo.repeat == EVENT_TIMER:
        # Event-driven TPDO: no inhibit time (a statusword change must not be held back), and
        # the event timer so that a lost frame is repaired within event_timer_ms.
        n.write_checked(step, comm, obj.PDO_COMM_INHIBIT_TIME, 0)
        n.write_checked(step, comm, obj.PDO_COMM_EVENT_TIMER, event_timer_ms)
    n.write(step, mapping, 0, 0)
    for k, entry in enumerate(entries, start=1):
        try:
            n.write(step, mapping, k, entry)
        except BringUpError as exc:
            if 0x0001 <= entry >> 16 <= 0x0007 and exc.abort_code is not None:
                # CiA 301 dummy mapping is optional ([DummyUsage] of the drive's EDS)
                raise BringUpError(
                    step,
                    f"{exc.reason}: 0x{entry:08X} is the dummy object 0x{entry >> 16:04X}, which this "
                    f"drive does not map (no dummy mapping); use a layout without it (drives.layout = "
                    '"per_drive")',
                    node_id=n.id,
                    index=mapping,
                    subindex=k,
                    abort_code=exc.abort_code,
                ) from exc
            raise
    n.write(step, mapping, 0, len(entries))
    got = [n.read(step, mapping, k) for k in range(1, len(entries) + 1)]
    if n.read(step, mapping, 0) != len(entries) or got != entries:
        raise BringUpError(
            step,
            f"mapping reads back {[hex(g) for g in got]}, expected {[hex(e) for e in entries]}",
            node_id=n.id,
            index=mapping,
        )
    n.write_checked(step, comm, obj.PDO_COMM_COB_ID, pdo.cob_id)


def _disable_pdo(n: _Node, step: str, comm: int) -> None:
    current = n.read_optional(step, comm, obj.PDO_COMM_COB_ID)
    if current is None or current & obj.PDO_COB_ID_INVALID:
        return
    n.write(step, comm, obj.PDO_COMM_COB_ID, current | obj.PDO_COB_ID_INVALID, nbytes=4)


def check_bus_load(
    layout: Layout, bitrate: int, period_s: float, master_heartbeat: tuple[int, float] | None = None
) -> busload.BusLoad:
    """The layout's cycle load; `drivers.busload.BusLoadError` (a ValueError) if it cannot
    fit the cycle, a `BusLoadWarning` above 80 % (`bring_up` turns the error into a
    BringUpError at its step "bus load"). `master_heartbeat` = (node id, period ms): the
    master's heartbeat (1 byte every period) is added as its average bits per cycle, rounded
    up (at 1 ms and 100 ms: 1 bit of 1000)."""
    load = busload.cycle_load(layout, bitrate, period_s)
    if master_heartbeat is not None:
        node, period_ms = master_heartbeat
        share = period_s * 1000.0 / period_ms  # heartbeats per cycle
        hb = Frame(f"master heartbeat every {period_ms:g} ms", obj.HEARTBEAT_BASE + node, 1, "master->drives")
        load = dataclasses.replace(
            load,
            frames=(*load.frames, hb),
            bits_worst=load.bits_worst + math.ceil(busload.frame_bits(1) * share),
            bits_nostuff=load.bits_nostuff + math.ceil(busload.frame_bits(1, worst_case=False) * share),
        )
    warning = busload.check_fits(load)
    if warning:
        warnings.warn(warning, BusLoadWarning, stacklevel=3)
        log.warning("%s", warning)
    return load


def bring_up(
    bus: can.BusABC,
    layout: Layout,
    scaling_expected: Scaling | Sequence[Scaling],
    period_s: float,
    heartbeat_ms: int,
    *,
    bitrate: int = 1_000_000,
    max_torque_nm: float | Sequence[float] | None = None,
    expected_identity: ExpectedIdentity | None = None,
    tpdo2_event_timer_ms: int = 50,
    master_heartbeat: tuple[int, float] | None = None,
    master_consumer_ms: int | None = None,
    abort_connection: int | None = obj.ABORT_CONNECTION_FAULT,
    sdo_timeout_s: float = 0.3,
    sdo_attempts: int = 2,
    mode_timeout_s: float = 0.5,
    confirm_timeout_s: float | None = None,
    eds_path: str | Path | None = None,
    reset_faults_at_start: bool = False,
) -> list[DriveInfo]:
    """Bring the drives of `layout` up to NMT operational in mode 10 (see the module docstring).

    `scaling_expected`: one Scaling for all drives or one per drive (its counts per revolution
    and rated torque must match the drive; offset and direction are the configuration's and
    go into the returned `DriveInfo.scaling`). `master_heartbeat` = (master node id, period
    ms): the drives consume it (0x1016:01) with `master_consumer_ms` as consumer time (None:
    `CONSUMER_PERIODS` x the period). `abort_connection`: the 0x6007 value written to every
    drive and read back (`ABORT_CONNECTION_OPTIONS`); None: 0x6007 left as the drive has it.
    The CiA 402 state machine is not walked here: the cyclic master does that without blocking.
    """
    import canopen

    from drivers.eds import EdsError, od_for

    if not 0 <= heartbeat_ms <= MAX_HEARTBEAT_MS:
        raise BringUpError("configuration", f"heartbeat_ms must be 0..{MAX_HEARTBEAT_MS}, got {heartbeat_ms}")
    if not period_s > 0:
        raise BringUpError("configuration", f"period_s must be > 0, got {period_s}")
    consumer = _consumer_entry(master_heartbeat, master_consumer_ms, layout)
    if abort_connection is not None and not -0x8000 <= abort_connection <= 0x7FFF:
        raise BringUpError("configuration", f"abort connection option {abort_connection} is not an INTEGER16")
    try:
        layout.check_ids(master_heartbeat[0] if master_heartbeat else None)
    except CyclicConfigError as exc:
        raise BringUpError("layout", str(exc)) from exc
    try:
        check_bus_load(layout, bitrate, period_s, master_heartbeat)
    except busload.BusLoadError as exc:
        raise BringUpError("bus load", str(exc)) from exc
    try:
        scalings = layout.per_drive(scaling_expected, "expected scalings")
        max_torques = layout.per_drive(max_torque_nm, "max torques")
    except CyclicConfigError as exc:
        raise BringUpError("configuration", str(exc)) from exc
    plan = _Plan(
        layout,
        period_us=round(period_s * 1e6),
        heartbeat_ms=heartbeat_ms,
        tpdo2_event_timer_ms=tpdo2_event_timer_ms,
        master_consumer=consumer,
        abort_connection=abort_connection,
        expected_identity=expected_identity,
        mode_timeout_s=mode_timeout_s,
        reset_faults=reset_faults_at_start,
    )

    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.05  # the Notifier's recv timeout: how long stopping it takes
    try:
        network.connect()
    except Exception as exc:
        raise BringUpError(
            "attach", f"cannot attach canopen to the bus: {type(exc).__name__}: {exc}"
        ) from exc
    try:
        drives = []
        for node_id, scaling, max_nm in zip(layout.node_ids, scalings, max_torques, strict=True):
            try:
                od = od_for(node_id, eds_path)
            except EdsError as exc:
                raise BringUpError("EDS", str(exc), node_id=node_id) from exc
            remote = canopen.RemoteNode(node_id, od)
            remote.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            remote.sdo.MAX_RETRIES = max(1, sdo_attempts)
            network.add_node(remote)
            drives.append(_Drive(_Node(remote, od, sdo_timeout_s), scaling, max_nm))

        for d in drives:
            _configure_drive(d, plan)

        # NMT start, confirmed by the heartbeat when the drives produce one.
        for d in drives:
            _nmt(d.n, obj.NMT_START, "NMT start", network)
        if confirm_timeout_s is None:
            confirm_timeout_s = max(0.2, 3.0 * heartbeat_ms / 1000.0)
        states = [_confirm_operational(d.n, heartbeat_ms, confirm_timeout_s) for d in drives]
        return [d.info(state) for d, state in zip(drives, states, strict=True)]
    finally:
        _detach(network)


def _consumer_entry(
    master_heartbeat: tuple[int, float] | None, consumer_ms: int | None, layout: Layout
) -> int:
    """The drives' 0x1016:01 value: the master's node id in bits 16-23 and the consumer time
    in ms in bits 0-15 (CiA 301 7.5.2.31); 0 (not used) when the master sends no heartbeat."""
    if master_heartbeat is None:
        return 0
    node, period_ms = master_heartbeat
    if not obj.NODE_ID_MIN <= node <= obj.NODE_ID_MAX:
        raise BringUpError("configuration", f"master node id {node} is not 1..127")
    if node in layout.node_ids:
        raise BringUpError("configuration", f"master node id {node} is also a drive's: {layout.node_ids}")
    if not 0 < period_ms <= MAX_HEARTBEAT_MS:
        raise BringUpError(
            "configuration", f"master heartbeat period {period_ms} ms is not 1..{MAX_HEARTBEAT_MS}"
        )
    if consumer_ms is None:
        consumer_ms = min(MAX_HEARTBEAT_MS, math.ceil(CONSUMER_PERIODS * period_ms))
    if not period_ms < consumer_ms <= MAX_HEARTBEAT_MS:
        raise BringUpError(
            "configuration",
            f"master consumer time {consumer_ms} ms must be above the heartbeat period {period_ms:g} ms "
            f"and at most {MAX_HEARTBEAT_MS}",
        )
    return (node << 16) | int(consumer_ms)


def _detach(network) -> None:
    """Stop canopen's Notifier (the bus stays open): from now on only the cyclic path reads."""
    notifier = network.notifier
    if notifier is not None:
        notifier.stop(timeout=2.0)
        network.notifier = None
    for node in list(network.nodes.values()):
        node.remove_network()


def _nmt(n: _Node, command: int, step: str, network) -> None:
    try:
        network.send_message(obj.NMT_COB_ID, bytes([command, n.id]))
    except Exception as exc:
        raise BringUpError(
            step, f"sending NMT 0x{command:02X} failed: {type(exc).__name__}: {exc}", node_id=n.id
        ) from exc


def _confirm_operational(n: _Node, heartbeat_ms: int, timeout_s: float) -> str:
    if heartbeat_ms <= 0:
        return "unconfirmed"
    nmt = n.node.nmt
    end = time.monotonic() + timeout_s
    last = None
    while True:
        left = end - time.monotonic()
        if left <= 0:
            raise BringUpError(
                "NMT start",
                f"no OPERATIONAL heartbeat within {timeout_s:g} s after NMT start "
                f"(last heartbeat state: {last or 'none received'}; producer time {heartbeat_ms} ms)",
                node_id=n.id,
                index=obj.PRODUCER_HEARTBEAT_TIME,
            )
        try:
            last = nmt.wait_for_heartbeat(timeout=left)
        except Exception:  # canopen.nmt.NmtError: none in `left`; loop ends on the deadline
            continue
        if last == "OPERATIONAL":
            return last


# ---------------------------------------------------------------------- one drive, step by step
@dataclass(frozen=True)
class _Plan:
    """What bring-up asks of every drive."""

    layout: Layout
    period_us: int
    heartbeat_ms: int
    tpdo2_event_timer_ms: int
    master_consumer: int  # 0x1016:01 value; 0: not used
    abort_connection: int | None  # 0x6007 value; None: not written
    expected_identity: ExpectedIdentity | None
    mode_timeout_s: float
    reset_faults: bool = False  # a drive in Fault at bring-up: reset by the cyclic master, or refused


@dataclass
class _Drive:
    """One drive during bring-up: its SDO access, what it must be, and what the steps found."""

    n: _Node
    scaling_expected: Scaling
    max_torque_nm: float | None
    device_type: int = 0
    identity: Identity | None = None
    supported_modes: int | None = None
    scaling: Scaling | None = None
    rated_torque_mnm: int = 0
    mode_display: int = 0
    max_torque_permille: int = 0
    statusword: int = 0
    notes: list[str] = field(default_factory=list)

    def note(self, text: str) -> None:
        """An optional object the drive lacks and what bring-up did instead (logged, kept)."""
        self.notes.append(text)
        log.warning("node %d: %s", self.n.id, text)

    def info(self, nmt_state: str) -> DriveInfo:
        return DriveInfo(
            node_id=self.n.id,
            device_type=self.device_type,
            identity=self.identity,
            scaling=self.scaling,
            rated_torque_mnm=self.rated_torque_mnm,
            max_torque_permille=self.max_torque_permille,
            supported_modes=self.supported_modes,
            mode_display=self.mode_display,
            statusword=self.statusword,
            nmt_state=nmt_state,
            emcy=tuple(describe_emcy(e.code, e.register) for e in list(self.n.node.emcy.log)),
            notes=tuple(self.notes),
        )


def _enter_pre_operational(d: _Drive, plan: _Plan, step: str) -> None:
    _nmt(d.n, obj.NMT_ENTER_PRE_OPERATIONAL, step, d.n.node.network)


def _check_device_type(d: _Drive, plan: _Plan, step: str) -> None:
    device_type = d.n.read(step, obj.DEVICE_TYPE)
    if device_type & 0xFFFF != obj.DEVICE_PROFILE_402:
        raise BringUpError(
            step,
            f"device type 0x{device_type:08X} is device profile {device_type & 0xFFFF} "
            f"(0x{device_type & 0xFFFF:04X}), not a CiA 402 drive (profile 402 = 0x0192)",
            node_id=d.n.id,
            index=obj.DEVICE_TYPE,
            subindex=0,
        )
    d.device_type = device_type


def _check_identity(d: _Drive, plan: _Plan, step: str) -> None:
    n = d.n
    vendor = n.read(step, obj.IDENTITY, obj.IDENTITY_VENDOR_ID)
    rest = [
        n.read_optional(step, obj.IDENTITY, sub) or 0
        for sub in (obj.IDENTITY_PRODUCT_CODE, obj.IDENTITY_REVISION, obj.IDENTITY_SERIAL)
    ]
    ident = Identity(vendor, *rest)
    bad = plan.expected_identity.mismatches(ident) if plan.expected_identity is not None else []
    if bad:
        raise BringUpError(
            step,
            "identity does not match the configuration: " + "; ".join(bad) + f" (drive: {ident})",
            node_id=n.id,
            index=obj.IDENTITY,
        )
    d.identity = ident


def _check_supported_modes(d: _Drive, plan: _Plan, step: str) -> None:
    modes = d.n.read_optional(step, obj.SUPPORTED_DRIVE_MODES)
    if modes is not None and not modes & obj.SUPPORTED_MODE_CST_BIT:
        raise BringUpError(
            step,
            f"0x6502 = 0x{modes:08X}: the drive does not support cyclic synchronous torque (bit 9)",
            node_id=d.n.id,
            index=obj.SUPPORTED_DRIVE_MODES,
            subindex=0,
        )
    d.supported_modes = modes


def _check_scaling(d: _Drive, plan: _Plan, step: str) -> None:
    n, want = d.n, d.scaling_expected
    # 0x608F and 0x6076 are optional in CiA 402: without them the drive cannot tell its units,
    # and the configuration's (drives.counts_per_rev, rated_torque_mnm) are taken as they are.
    increments = n.read_optional(step, obj.POSITION_ENCODER_RESOLUTION, 1)
    revolutions = (
        n.read_optional(step, obj.POSITION_ENCODER_RESOLUTION, 2) if increments is not None else None
    )
    if increments is None or revolutions is None:
        d.note(f"no 0x608F (position encoder resolution): {want.counts_per_rev} increments/rev taken from "
               "drives.counts_per_rev")  # fmt: skip
        increments, revolutions = want.counts_per_rev, 1
    rated = n.read_optional(step, obj.RATED_TORQUE)
    if rated is None:
        d.note(
            f"no 0x6076 (motor rated torque): {want.rated_torque_mnm} mN m taken from drives.rated_torque_mnm"
        )
        rated = want.rated_torque_mnm
    if revolutions <= 0 or increments <= 0 or increments % revolutions:
        raise BringUpError(
            step,
            f"encoder resolution {increments} increments per {revolutions} revolutions is not a whole "
            "number of increments per revolution",
            node_id=n.id,
            index=obj.POSITION_ENCODER_RESOLUTION,
        )
    counts_per_rev = increments // revolutions
    if rated <= 0:
        raise BringUpError(
            step,
            "rated torque 0x6076 is 0: the drive's motor data are not set (the vendor's tool, or "
            "`hil drives sdo NODE write 0x6076 MNM` and the drive's store command)",
            node_id=n.id,
            index=obj.RATED_TORQUE,
        )
    if counts_per_rev != want.counts_per_rev or rated != want.rated_torque_mnm:
        raise BringUpError(
            step,
            f"the drive reports {counts_per_rev} increments/rev (0x608F) and {rated} mN m rated "
            f"torque (0x6076); the configuration expects {want.counts_per_rev} and "
            f"{want.rated_torque_mnm}: fix the configuration or the drive",
            node_id=n.id,
            index=obj.POSITION_ENCODER_RESOLUTION
            if counts_per_rev != want.counts_per_rev
            else obj.RATED_TORQUE,
        )
    d.rated_torque_mnm = rated
    d.scaling = Scaling(
        counts_per_rev=counts_per_rev,
        rated_torque_mnm=rated,
        position_offset_counts=want.position_offset_counts,
        direction=want.direction,
    )


def _map_pdos(d: _Drive, plan: _Plan, step: str) -> None:
    # Each PDO is its own step ("TPDO1 mapping", ...) in the errors: the object names which.
    layout, node = plan.layout, d.n.id
    log.info("node %d: PDO mapping (%s)", node, layout.name)
    for pdo in layout.pdos(node):
        _configure_pdo(d.n, pdo, plan.tpdo2_event_timer_ms)
    for tx, number in layout.unused_pdos(node):
        base = obj.TPDO_COMM_BASE if tx else obj.RPDO_COMM_BASE
        _disable_pdo(d.n, "unused PDOs", base + number - 1)


def _set_communication_cycle(d: _Drive, plan: _Plan, step: str) -> None:
    n, layout = d.n, plan.layout
    # Each of 0x1005, 0x1006, 0x1019 is optional in CiA 301: a drive without it is adapted to
    # where that is safe (0x1005: the SYNC COB-ID is then the default 0x080), refused where not.
    if n.exists(step, obj.COB_ID_SYNC):
        n.write_checked(step, obj.COB_ID_SYNC, 0, obj.SYNC_COB_ID)  # consumer of 0x080, not producer
    else:
        d.note(f"no 0x1005 (COB-ID SYNC): the drive consumes SYNC on the default 0x{obj.SYNC_COB_ID:03X}")
    has_period = n.exists(step, obj.COMMUNICATION_CYCLE_PERIOD)
    if has_period:
        n.write(step, obj.COMMUNICATION_CYCLE_PERIOD, 0, 0)  # 0x1019 may only change while 0x1006 = 0
    if n.exists(step, obj.SYNC_COUNTER_OVERFLOW):
        n.write_checked(
            step, obj.SYNC_COUNTER_OVERFLOW, 0, layout.sync_overflow if layout.sync_counter else 0
        )
    elif layout.sync_counter:
        raise BringUpError(
            step,
            "the drive has no 0x1019 (synchronous counter overflow value): it takes no SYNC counter, "
            "and a SYNC with one may be refused; set drives.sync_counter = false",
            node_id=n.id,
            index=obj.SYNC_COUNTER_OVERFLOW,
            subindex=0,
        )
    if has_period:
        n.write_checked(step, obj.COMMUNICATION_CYCLE_PERIOD, 0, plan.period_us)
    else:
        d.note("no 0x1006 (communication cycle period): the drive cannot time its SYNC-loss supervision")


def _set_heartbeat(d: _Drive, plan: _Plan, step: str) -> None:
    n = d.n
    n.write_checked(step, obj.PRODUCER_HEARTBEAT_TIME, 0, plan.heartbeat_ms)


def _set_master_consumer(d: _Drive, plan: _Plan, step: str) -> None:
    n = d.n
    if plan.master_consumer and not n.exists(step, obj.CONSUMER_HEARTBEAT_TIME, 1):
        d.note("no 0x1016 (consumer heartbeat time): the drive does not supervise the master's heartbeat")
        return
    if plan.master_consumer:
        # CiA 301: an entry may only change to another node id while it is 0 (else abort
        # 0x06040043); the drive starts monitoring at the first heartbeat after the write.
        if n.read(step, obj.CONSUMER_HEARTBEAT_TIME, 1) not in (0, plan.master_consumer):
            n.write(step, obj.CONSUMER_HEARTBEAT_TIME, 1, 0)
        n.write_checked(step, obj.CONSUMER_HEARTBEAT_TIME, 1, plan.master_consumer)
    elif n.read_optional(step, obj.CONSUMER_HEARTBEAT_TIME, 1):
        n.write(step, obj.CONSUMER_HEARTBEAT_TIME, 1, 0)  # stale consumer of a master not there


def _set_abort_connection(d: _Drive, plan: _Plan, step: str) -> None:
    if plan.abort_connection is None:
        return
    if not d.n.exists(step, obj.ABORT_CONNECTION_OPTION_CODE):
        d.note("no 0x6007 (abort connection option code): its reaction to a lost master is the vendor's")
        return
    d.n.write_checked(step, obj.ABORT_CONNECTION_OPTION_CODE, 0, plan.abort_connection)


def _set_cyclic_synchronous_torque(d: _Drive, plan: _Plan, step: str) -> None:
    n = d.n
    n.write(step, obj.MODES_OF_OPERATION, 0, obj.MODE_CYCLIC_SYNC_TORQUE)
    end = time.monotonic() + plan.mode_timeout_s
    while True:
        display = n.read(step, obj.MODES_OF_OPERATION_DISPLAY)
        if display == obj.MODE_CYCLIC_SYNC_TORQUE:
            break
        if time.monotonic() >= end:
            raise BringUpError(
                step,
                f"wrote {obj.MODE_CYCLIC_SYNC_TORQUE} (cyclic synchronous torque) to 0x6060 but 0x6061 "
                f"still reports {display} after {plan.mode_timeout_s:g} s",
                node_id=n.id,
                index=obj.MODES_OF_OPERATION_DISPLAY,
                subindex=0,
            )
        time.sleep(0.005)
    d.mode_display = display


def _set_max_torque(d: _Drive, plan: _Plan, step: str) -> None:
    n = d.n
    if d.max_torque_nm is not None:
        permille = round(d.max_torque_nm / d.scaling.nm_per_permille)
        if not 1 <= permille <= 0xFFFF:
            raise BringUpError(
                step,
                f"max torque {d.max_torque_nm:g} N m is {permille} per mille of {d.rated_torque_mnm} "
                "mN m: outside 0x6072's 1..65535",
                node_id=n.id,
                index=obj.MAX_TORQUE,
            )
        n.write_checked(step, obj.MAX_TORQUE, 0, permille)
    d.max_torque_permille = n.read(step, obj.MAX_TORQUE)


def _read_statusword(d: _Drive, plan: _Plan, step: str) -> None:
    d.statusword = d.n.read(step, obj.STATUSWORD)
    state = cia402.decode_state(d.statusword)
    if state in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE) and not plan.reset_faults:
        # A drive in Fault before this master enabled anything: if the fault is what a master
        # going away causes (its heartbeat, SYNC or RPDOs stopped: the previous run ended),
        # the cyclic master resets it as it always did. Any other fault (power stage, encoder,
        # temperature, ...) has a reason of its own that a blind reset would hide: refused.
        code = d.n.read_optional(step, obj.ERROR_CODE)
        if code in MASTER_LOSS_FAULTS:
            d.note(
                f"in Fault from a previous master's end (0x603F = 0x{code:04X}): reset by the cyclic master"
            )
            return
        what = f"0x603F = 0x{code:04X}, {describe_emcy(code, 0).split(';')[0]}" if code else "no 0x603F"
        raise BringUpError(
            step,
            f"the drive is in {state.value} ({what}) before anything was enabled: find the cause, then "
            "`hil drives reset-faults` (or drives.reset_faults_at_start = true)",
            node_id=d.n.id,
            index=obj.STATUSWORD,
            subindex=0,
        )


# One drive's bring-up as CiA 301 / CiA 402 order it: configure only in pre-operational;
# identify the device before writing to it; check its units before mapping PDOs in them; the
# SYNC counter overflow before the cycle period; the master's supervision (0x1016, then the
# reaction 0x6007) before the mode, so that a drive never runs in mode 10 unsupervised; the
# mode last, before the cyclic master enables the drive (`CyclicMaster.enable`). Each step's
# name is the `BringUpError.step`.
DRIVE_STEPS: tuple[tuple[str, Callable[[_Drive, _Plan, str], None]], ...] = (
    ("NMT pre-operational", _enter_pre_operational),
    ("device type", _check_device_type),
    ("identity", _check_identity),
    ("supported modes", _check_supported_modes),
    ("scaling", _check_scaling),
    ("PDO mapping", _map_pdos),
    ("communication cycle", _set_communication_cycle),
    ("heartbeat", _set_heartbeat),
    ("master heartbeat consumer", _set_master_consumer),
    ("abort connection option", _set_abort_connection),
    ("mode of operation", _set_cyclic_synchronous_torque),
    ("max torque", _set_max_torque),
    ("statusword", _read_statusword),
)


def _configure_drive(d: _Drive, plan: _Plan) -> None:
    for step, run in DRIVE_STEPS:
        log.debug("node %d: %s", d.n.id, step)
        run(d, plan, step)
    log.info("node %d: configured (%s)", d.n.id, d.identity)


def bring_up_from_config(bus: can.BusABC, cfg: DrivesConfig, bitrate: int) -> list[DriveInfo]:
    """`bring_up` with the parameters of a `[drives]` table."""
    return bring_up(
        bus,
        cfg.to_layout(),
        cfg.expected_scalings(),
        cfg.period_s,
        cfg.heartbeat_ms,
        bitrate=bitrate,
        max_torque_nm=cfg.max_torque_nm,
        expected_identity=cfg.expected_identity(),
        tpdo2_event_timer_ms=cfg.tpdo2_event_timer_ms,
        master_heartbeat=cfg.master_heartbeat(),
        master_consumer_ms=cfg.master_consumer_ms,
        abort_connection=cfg.abort_connection_code(),
        sdo_timeout_s=cfg.sdo_timeout_s,
        eds_path=cfg.eds or None,
        reset_faults_at_start=cfg.reset_faults_at_start,
    )
