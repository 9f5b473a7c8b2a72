"""Drive bring-up over SDO/NMT with the canopen library, on an already open python-can bus.

`bring_up(bus, layout, scaling_expected, period_s, heartbeat_ms, ...)` attaches a
`canopen.Network` to the bus (its Notifier thread runs only during bring-up and is stopped at
the end, so that the cyclic path polls `bus.recv` alone), then for every drive of the layout:

1. NMT enter pre-operational;
2. device type 0x1000 (refused unless profile 402) and identity 0x1018 (compared with the
   expected identity, if given); supported drive modes 0x6502 (must include mode 10);
3. scaling: 0x608F encoder increments / motor revolutions and 0x6076 rated torque, compared
   with the expected `Scaling`;
4. PDOs (CiA 301 order: invalidate the COB-ID, transmission type, mapping count 0, entries,
   count, valid COB-ID; all read back):
   TPDO1 pos+vel synchronous (type 1), TPDO2 statusword event-driven (255) + event timer;
   per_drive: RPDO1 torque+controlword synchronous, RPDO2 disabled;
   shared_torque: RPDO1 on the shared COB-ID mapping the drive's own INTEGER16 slot and the
   dummy object 0x0003 for the others, RPDO2 controlword event-driven (255);
   PDOs 3 and 4 disabled where the drive has them;
5. SYNC consumer 0x1005, communication cycle period 0x1006, counter overflow 0x1019 (written
   while 0x1006 is 0, as CiA 301 requires);
6. heartbeat producer 0x1017, consumer 0x1016 of the master's heartbeat (if produced);
7. mode 10 (cyclic synchronous torque) to 0x6060, confirmed on 0x6061;
8. max torque 0x6072 written (if given) and read back; statusword 0x6041 read;
then NMT start for all, confirmed by an OPERATIONAL heartbeat when heartbeats are on.

Each failing step raises `BringUpError` naming the node, the step, the object and the SDO
abort text. The layout's bus load is checked first (`drivers.busload.check_fits`): a layout
that cannot fit is refused, above 80 % a `BusLoadWarning` is issued.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import can

from drivers import busload
from drivers import objects as obj
from drivers.cyclic import check_layout_ids
from drivers.errors import BringUpError, CyclicConfigError, sdo_abort_text
from drivers.pdo import SYNC_COUNTER_MAX, SYNC_COUNTER_MIN, Layout, describe_emcy
from drivers.units import Scaling

log = logging.getLogger(__name__)

ABORT_OBJECT_DOES_NOT_EXIST = 0x06020000
ABORT_SUBINDEX_DOES_NOT_EXIST = 0x06090011
_ABSENT = (ABORT_OBJECT_DOES_NOT_EXIST, ABORT_SUBINDEX_DOES_NOT_EXIST)
MAX_HEARTBEAT_MS = 0xFFFF  # 0x1017 and the 0x1016 time field are UNSIGNED16 ms


class BusLoadWarning(UserWarning):
    """The layout fits the cycle but with little margin (above drivers.busload.WARN_LOAD)."""


@dataclass(frozen=True)
class Identity:
    vendor_id: int
    product_code: int
    revision: int
    serial: int

    def __str__(self) -> str:
        return (
            f"vendor 0x{self.vendor_id:08X}, product 0x{self.product_code:08X}, "
            f"revision 0x{self.revision:08X}, serial {self.serial}"
        )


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


@dataclass(frozen=True)
class DriveInfo:
    node_id: int
    device_type: int
    identity: Identity
    scaling: Scaling
    rated_torque_mnm: int
    max_torque_permille: int
    supported_modes: int | None  # 0x6502, None when the drive lacks it
    mode_display: int
    statusword: int
    nmt_state: str  # as last reported by a heartbeat ("unconfirmed" without heartbeats)
    emcy: tuple[str, ...] = ()  # EMCY seen during bring-up, decoded

    @property
    def max_torque_nm(self) -> float:
        return self.max_torque_permille * self.scaling.nm_per_permille


@dataclass
class DrivesConfig:
    """The `[drives]` table: the drives, the PDO layout and the communication parameters."""

    node_ids: tuple[int, ...] = field(default=(1, 2, 3), metadata={"range": (1, 127), "help": "node ids"})
    layout: Literal["per_drive", "shared_torque"] = field(
        default="per_drive", metadata={"help": "per_drive RPDO1s, or one shared torque RPDO"}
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
        default=None,
        metadata={"range": (1, 127), "help": "the master produces a heartbeat as this node; unset: none"},
    )
    master_heartbeat_ms: int = field(default=100, metadata={"range": (1, MAX_HEARTBEAT_MS)})
    sdo_timeout_s: float = field(default=0.3, metadata={"range": (0.01, 10.0)})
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
        for name in ("position_offset_counts", "direction"):
            v = getattr(self, name)
            if v and len(v) != len(self.node_ids):
                raise CyclicConfigError(f"drives.{name}: {len(v)} values for {len(self.node_ids)} drives")

    def to_layout(self) -> Layout:
        return Layout(
            node_ids=self.node_ids,
            kind=self.layout,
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
        return None if self.master_node_id is None else (self.master_node_id, float(self.master_heartbeat_ms))


def pdo_map_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping entry (CiA 301 7.5.2.36): index << 16 | subindex << 8 | length in bits."""
    return (index << 16) | (subindex << 8) | bits


def rpdo1_entries(layout: Layout, node: int) -> list[int]:
    if layout.kind == "per_drive":
        return [pdo_map_entry(obj.TARGET_TORQUE, 0, 16), pdo_map_entry(obj.CONTROLWORD, 0, 16)]
    own = layout.slot(node)
    return [
        pdo_map_entry(obj.TARGET_TORQUE if s == own else obj.DUMMY_INTEGER16, 0, 16)
        for s in range(len(layout.node_ids))
    ]


TPDO1_ENTRIES = (
    pdo_map_entry(obj.POSITION_ACTUAL_VALUE, 0, 32),
    pdo_map_entry(obj.VELOCITY_ACTUAL_VALUE, 0, 32),
)
TPDO2_ENTRIES = (pdo_map_entry(obj.STATUSWORD, 0, 16),)
RPDO2_ENTRIES = (pdo_map_entry(obj.CONTROLWORD, 0, 16),)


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


def _configure_pdo(
    n: _Node,
    step: str,
    comm: int,
    mapping: int,
    cob_id: int,
    trans_type: int,
    entries: Sequence[int],
    *,
    event_timer_ms: int | None = None,
    is_tpdo: bool,
) -> None:
    # CiA 301: bits 0-29 of a valid PDO's COB-ID must not change; mapping only while invalid.
    current = n.read(step, comm, obj.PDO_COMM_COB_ID)
    if not current & obj.PDO_COB_ID_INVALID:
        n.write(step, comm, obj.PDO_COMM_COB_ID, current | obj.PDO_COB_ID_INVALID)
    n.write(step, comm, obj.PDO_COMM_COB_ID, cob_id | obj.PDO_COB_ID_INVALID)
    n.write_checked(step, comm, obj.PDO_COMM_TRANSMISSION_TYPE, trans_type)
    if is_tpdo and event_timer_ms is not None:
        # Event-driven TPDO: no inhibit time (a statusword change must not be held back), and
        # the event timer so that a lost frame is repaired within event_timer_ms.
        n.write_checked(step, comm, obj.PDO_COMM_INHIBIT_TIME, 0)
        n.write_checked(step, comm, obj.PDO_COMM_EVENT_TIMER, event_timer_ms)
    n.write(step, mapping, 0, 0)
    for k, entry in enumerate(entries, start=1):
        n.write(step, mapping, k, entry)
    n.write(step, mapping, 0, len(entries))
    got = [n.read(step, mapping, k) for k in range(1, len(entries) + 1)]
    if n.read(step, mapping, 0) != len(entries) or got != list(entries):
        raise BringUpError(
            step,
            f"mapping reads back {[hex(g) for g in got]}, expected {[hex(e) for e in entries]}",
            node_id=n.id,
            index=mapping,
        )
    n.write_checked(step, comm, obj.PDO_COMM_COB_ID, cob_id)


def _disable_pdo(n: _Node, step: str, comm: int) -> None:
    current = n.read_optional(step, comm, obj.PDO_COMM_COB_ID)
    if current is None or current & obj.PDO_COB_ID_INVALID:
        return
    n.write(step, comm, obj.PDO_COMM_COB_ID, current | obj.PDO_COB_ID_INVALID, nbytes=4)


def _scalings_per_drive(scaling_expected: Scaling | Sequence[Scaling], count: int) -> list[Scaling]:
    if isinstance(scaling_expected, Scaling):
        return [scaling_expected] * count
    out = list(scaling_expected)
    if len(out) != count:
        raise BringUpError("configuration", f"{len(out)} expected scalings for {count} drives")
    return out


def _per_drive_float(value: float | Sequence[float] | None, count: int) -> list[float | None]:
    if value is None or isinstance(value, int | float):
        return [value] * count
    out = list(value)
    if len(out) != count:
        raise BringUpError("configuration", f"{len(out)} max torques for {count} drives")
    return out


def check_bus_load(layout: Layout, bitrate: int, period_s: float) -> busload.BusLoad:
    """The layout's cycle load; `drivers.busload.BusLoadError` (a ValueError) if it cannot
    fit the cycle, a `BusLoadWarning` above 80 % (`bring_up` turns the error into a
    BringUpError at its step "bus load")."""
    load = busload.cycle_load(layout, bitrate, period_s)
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
    sdo_timeout_s: float = 0.3,
    sdo_attempts: int = 2,
    mode_timeout_s: float = 0.5,
    confirm_timeout_s: float | None = None,
    eds_path: str | Path | None = None,
) -> list[DriveInfo]:
    """Bring the drives of `layout` up to NMT operational in mode 10 (see the module docstring).

    `scaling_expected`: one Scaling for all drives or one per drive (its counts per revolution
    and rated torque must match the drive; offset and direction are the configuration's and
    go into the returned `DriveInfo.scaling`). `master_heartbeat` = (master node id, period
    ms): the drives consume it with 3x the period as consumer time. The CiA 402 state machine
    is not walked here: the cyclic master does that without blocking.
    """
    import canopen

    from drivers.eds import load_od

    if not 0 <= heartbeat_ms <= MAX_HEARTBEAT_MS:
        raise BringUpError("configuration", f"heartbeat_ms must be 0..{MAX_HEARTBEAT_MS}, got {heartbeat_ms}")
    if not period_s > 0:
        raise BringUpError("configuration", f"period_s must be > 0, got {period_s}")
    try:
        check_layout_ids(layout, master_heartbeat[0] if master_heartbeat else None)
    except CyclicConfigError as exc:
        raise BringUpError("layout", str(exc)) from exc
    try:
        check_bus_load(layout, bitrate, period_s)
    except busload.BusLoadError as exc:
        raise BringUpError("bus load", str(exc)) from exc
    nodes = layout.node_ids
    scalings = _scalings_per_drive(scaling_expected, len(nodes))
    max_torques = _per_drive_float(max_torque_nm, len(nodes))
    period_us = round(period_s * 1e6)

    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.05  # the Notifier's recv timeout: how long stopping it takes
    try:
        network.connect()
    except Exception as exc:
        raise BringUpError(
            "attach", f"cannot attach canopen to the bus: {type(exc).__name__}: {exc}"
        ) from exc
    try:
        handles = []
        for node_id in nodes:
            od = load_od(node_id, eds_path)
            remote = canopen.RemoteNode(node_id, od)
            remote.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            remote.sdo.MAX_RETRIES = max(1, sdo_attempts)
            network.add_node(remote)
            handles.append(_Node(remote, od, sdo_timeout_s))

        infos_pre = []
        for n, scaling, max_nm in zip(handles, scalings, max_torques, strict=True):
            infos_pre.append(
                _configure_drive(
                    n,
                    layout,
                    scaling,
                    max_nm,
                    period_us=period_us,
                    heartbeat_ms=heartbeat_ms,
                    tpdo2_event_timer_ms=tpdo2_event_timer_ms,
                    master_heartbeat=master_heartbeat,
                    expected_identity=expected_identity,
                    mode_timeout_s=mode_timeout_s,
                )
            )

        # NMT start, confirmed by the heartbeat when the drives produce one.
        for n in handles:
            _nmt(n, obj.NMT_START, "NMT start", network)
        if confirm_timeout_s is None:
            confirm_timeout_s = max(0.2, 3.0 * heartbeat_ms / 1000.0)
        states = {}
        for n in handles:
            states[n.id] = _confirm_operational(n, heartbeat_ms, confirm_timeout_s)

        infos = []
        for n, pre in zip(handles, infos_pre, strict=True):
            emcys = tuple(describe_emcy(e.code, e.register) for e in list(n.node.emcy.log))
            infos.append(DriveInfo(**pre, nmt_state=states[n.id], emcy=emcys))
        return infos
    finally:
        _detach(network)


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


def _configure_drive(
    n: _Node,
    layout: Layout,
    scaling_exp: Scaling,
    max_torque_nm: float | None,
    *,
    period_us: int,
    heartbeat_ms: int,
    tpdo2_event_timer_ms: int,
    master_heartbeat: tuple[int, float] | None,
    expected_identity: ExpectedIdentity | None,
    mode_timeout_s: float,
) -> dict:
    node = n.id
    network = n.node.network
    log.info("node %d: NMT pre-operational", node)
    _nmt(n, obj.NMT_ENTER_PRE_OPERATIONAL, "NMT pre-operational", network)

    step = "device type"
    device_type = n.read(step, obj.DEVICE_TYPE)
    if device_type & 0xFFFF != obj.DEVICE_PROFILE_402:
        raise BringUpError(
            step,
            f"device type 0x{device_type:08X} is device profile {device_type & 0xFFFF} "
            f"(0x{device_type & 0xFFFF:04X}), not a CiA 402 drive (profile 402 = 0x0192)",
            node_id=node,
            index=obj.DEVICE_TYPE,
            subindex=0,
        )

    step = "identity"
    vendor = n.read(step, obj.IDENTITY, obj.IDENTITY_VENDOR_ID)
    rest = [
        n.read_optional(step, obj.IDENTITY, sub) or 0
        for sub in (obj.IDENTITY_PRODUCT_CODE, obj.IDENTITY_REVISION, obj.IDENTITY_SERIAL)
    ]
    ident = Identity(vendor, *rest)
    if expected_identity is not None:
        bad = expected_identity.mismatches(ident)
        if bad:
            raise BringUpError(
                step,
                "identity does not match the configuration: " + "; ".join(bad) + f" (drive: {ident})",
                node_id=node,
                index=obj.IDENTITY,
            )

    step = "supported modes"
    modes = n.read_optional(step, obj.SUPPORTED_DRIVE_MODES)
    if modes is not None and not modes & obj.SUPPORTED_MODE_CST_BIT:
        raise BringUpError(
            step,
            f"0x6502 = 0x{modes:08X}: the drive does not support cyclic synchronous torque (bit 9)",
            node_id=node,
            index=obj.SUPPORTED_DRIVE_MODES,
            subindex=0,
        )

    step = "scaling"
    increments = n.read(step, obj.POSITION_ENCODER_RESOLUTION, 1)
    revolutions = n.read(step, obj.POSITION_ENCODER_RESOLUTION, 2)
    rated = n.read(step, obj.RATED_TORQUE)
    if revolutions <= 0 or increments <= 0 or increments % revolutions:
        raise BringUpError(
            step,
            f"encoder resolution {increments} increments per {revolutions} revolutions is not a whole "
            "number of increments per revolution",
            node_id=node,
            index=obj.POSITION_ENCODER_RESOLUTION,
        )
    counts_per_rev = increments // revolutions
    if rated <= 0:
        raise BringUpError(step, "rated torque 0x6076 is 0", node_id=node, index=obj.RATED_TORQUE)
    if counts_per_rev != scaling_exp.counts_per_rev or rated != scaling_exp.rated_torque_mnm:
        raise BringUpError(
            step,
            f"the drive reports {counts_per_rev} increments/rev (0x608F) and {rated} mN m rated "
            f"torque (0x6076); the configuration expects {scaling_exp.counts_per_rev} and "
            f"{scaling_exp.rated_torque_mnm}: fix the configuration or the drive",
            node_id=node,
            index=obj.POSITION_ENCODER_RESOLUTION
            if counts_per_rev != scaling_exp.counts_per_rev
            else obj.RATED_TORQUE,
        )
    scaling = Scaling(
        counts_per_rev=counts_per_rev,
        rated_torque_mnm=rated,
        position_offset_counts=scaling_exp.position_offset_counts,
        direction=scaling_exp.direction,
    )

    log.info("node %d: PDO mapping (%s)", node, layout.kind)
    step = "TPDO1 mapping"
    _configure_pdo(
        n,
        step,
        obj.TPDO_COMM_BASE,
        obj.TPDO_MAP_BASE,
        layout.tpdo1_cob_id(node),
        obj.TRANS_SYNC_EVERY,
        TPDO1_ENTRIES,
        is_tpdo=True,
    )
    step = "TPDO2 mapping"
    _configure_pdo(
        n,
        step,
        obj.TPDO_COMM_BASE + 1,
        obj.TPDO_MAP_BASE + 1,
        layout.tpdo2_cob_id(node),
        obj.TRANS_EVENT_PROFILE,
        TPDO2_ENTRIES,
        is_tpdo=True,
        event_timer_ms=tpdo2_event_timer_ms,
    )
    step = "RPDO1 mapping"
    _configure_pdo(
        n,
        step,
        obj.RPDO_COMM_BASE,
        obj.RPDO_MAP_BASE,
        layout.torque_cob_id(node),
        obj.TRANS_SYNC_EVERY,
        rpdo1_entries(layout, node),
        is_tpdo=False,
    )
    step = "RPDO2 mapping"
    if layout.kind == "shared_torque":
        _configure_pdo(
            n,
            step,
            obj.RPDO_COMM_BASE + 1,
            obj.RPDO_MAP_BASE + 1,
            layout.rpdo2_cob_id(node),
            obj.TRANS_EVENT_PROFILE,
            RPDO2_ENTRIES,
            is_tpdo=False,
        )
    else:
        _disable_pdo(n, step, obj.RPDO_COMM_BASE + 1)
    step = "unused PDOs"
    for k in (2, 3):
        _disable_pdo(n, step, obj.RPDO_COMM_BASE + k)
        _disable_pdo(n, step, obj.TPDO_COMM_BASE + k)

    step = "communication cycle"
    n.write_checked(step, obj.COB_ID_SYNC, 0, obj.SYNC_COB_ID)  # consumer of 0x080, not producer
    n.write(step, obj.COMMUNICATION_CYCLE_PERIOD, 0, 0)  # 0x1019 may only change while 0x1006 = 0
    n.write_checked(step, obj.SYNC_COUNTER_OVERFLOW, 0, layout.sync_overflow if layout.sync_counter else 0)
    n.write_checked(step, obj.COMMUNICATION_CYCLE_PERIOD, 0, period_us)

    step = "heartbeat"
    n.write_checked(step, obj.PRODUCER_HEARTBEAT_TIME, 0, heartbeat_ms)
    if master_heartbeat is not None:
        master_id, master_ms = master_heartbeat
        consumer_ms = min(MAX_HEARTBEAT_MS, math.ceil(3 * master_ms))
        n.write_checked(step, obj.CONSUMER_HEARTBEAT_TIME, 1, (master_id << 16) | consumer_ms)
    elif n.read_optional(step, obj.CONSUMER_HEARTBEAT_TIME, 1):
        n.write(step, obj.CONSUMER_HEARTBEAT_TIME, 1, 0)  # stale consumer of a master not there

    step = "mode of operation"
    n.write(step, obj.MODES_OF_OPERATION, 0, obj.MODE_CYCLIC_SYNC_TORQUE)
    end = time.monotonic() + mode_timeout_s
    while True:
        display = n.read(step, obj.MODES_OF_OPERATION_DISPLAY)
        if display == obj.MODE_CYCLIC_SYNC_TORQUE:
            break
        if time.monotonic() >= end:
            raise BringUpError(
                step,
                f"wrote {obj.MODE_CYCLIC_SYNC_TORQUE} (cyclic synchronous torque) to 0x6060 but 0x6061 "
                f"still reports {display} after {mode_timeout_s:g} s",
                node_id=node,
                index=obj.MODES_OF_OPERATION_DISPLAY,
                subindex=0,
            )
        time.sleep(0.005)

    step = "max torque"
    if max_torque_nm is not None:
        permille = round(max_torque_nm / scaling.nm_per_permille)
        if not 1 <= permille <= 0xFFFF:
            raise BringUpError(
                step,
                f"max torque {max_torque_nm:g} N m is {permille} per mille of {rated} mN m: "
                "outside 0x6072's 1..65535",
                node_id=node,
                index=obj.MAX_TORQUE,
            )
        n.write_checked(step, obj.MAX_TORQUE, 0, permille)
    max_permille = n.read(step, obj.MAX_TORQUE)

    statusword = n.read("statusword", obj.STATUSWORD)
    log.info("node %d: configured (%s)", node, ident)
    return {
        "node_id": node,
        "device_type": device_type,
        "identity": ident,
        "scaling": scaling,
        "rated_torque_mnm": rated,
        "max_torque_permille": max_permille,
        "supported_modes": modes,
        "mode_display": display,
        "statusword": statusword,
    }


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
        sdo_timeout_s=cfg.sdo_timeout_s,
    )
