"""A scan of a CANopen bus for drives, the way commissioning tools do it, without enabling or
commanding anything (no NMT, no SYNC, no PDO: only SDO uploads, and listening).

Two phases, so that the time does not grow with the number of ids probed:
1. probe: listen for heartbeats, boot-ups and EMCY while one SDO upload request of 0x1000 is
   sent to every candidate id at once (127 frames take 17 ms at 1 Mbit/s); whatever answers
   within `window_s` is there. Two answers to one request are two devices with one node id.
2. inspect: only the ids that answered once are read (identity, device type, errors, the
   CiA 402 objects), one thread per node through the canopen library's SDO client, each
   read optional (a drive without 0x6502 is reported so, not refused).

`scan(bus, ...)` returns a `ScanResult`; `ScanExpectation` holds what the configuration and
the EDS expect, and every difference becomes a sentence in the node's `problems`.
"""

from __future__ import annotations

import dataclasses
import struct
import threading
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import can

from drivers import cia402
from drivers import objects as obj
from drivers.eds import EdsIdentity
from drivers.pdo import describe_emcy

__all__ = ["NodeScan", "ScanExpectation", "ScanResult", "scan"]

SDO_UPLOAD_REQUEST = 0x40  # CiA 301 7.2.4.3.4: initiate upload, client command specifier 2
SDO_ABORT = 0x80
PROBE_INDEX = obj.DEVICE_TYPE
SEND_RETRY_S = 0.002  # a full transmit queue (socketcan ENOBUFS) is retried after this
MODE_NAMES = {1: "pp", 3: "pv", 4: "tq", 6: "hm", 7: "ip", 8: "csp", 9: "csv", 10: "cst"}


@dataclass(frozen=True)
class ScanExpectation:
    """What the rig expects (None / empty: not checked)."""

    node_ids: tuple[int, ...] = ()
    vendor_id: int | None = None
    product_code: int | None = None
    revision: int | None = None
    counts_per_rev: int | None = None
    rated_torque_mnm: int | None = None
    eds: EdsIdentity | None = None
    eds_name: str = ""
    eds_objects: frozenset[int] = frozenset()  # the indices the EDS lists (empty: not checked)


@dataclass
class NodeScan:
    node_id: int
    sdo_answers: int = 0  # answers to the 0x1000 probe: 2 or more = two devices on this id
    heartbeats: int = 0
    bootups: int = 0
    nmt_state: str | None = None
    heartbeat_period_ms: float | None = None  # measured between heartbeats heard
    producer_heartbeat_ms: int | None = None  # 0x1017 as the drive reports it
    device_type: int | None = None
    is_402: bool | None = None
    vendor_id: int | None = None
    product_code: int | None = None
    revision: int | None = None
    serial: int | None = None
    device_name: str | None = None
    error_register: int | None = None
    error_history: list[int] = field(default_factory=list)
    error_code: int | None = None  # 0x603F
    statusword: int | None = None
    state: str | None = None
    mode_display: int | None = None
    supported_modes: int | None = None
    cst_supported: bool | None = None
    counts_per_rev: int | None = None
    rated_torque_mnm: int | None = None
    emcy: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # optional objects the drive does not have
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class ScanResult:
    nodes: list[NodeScan]
    probed: int
    duration_s: float
    problems: list[str]  # bus-wide: nodes missing, ...

    @property
    def ok(self) -> bool:
        return not self.problems and all(n.ok for n in self.nodes)

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "probed": self.probed,
            "duration_s": round(self.duration_s, 3),
            "problems": self.problems,
            "nodes": [dataclasses.asdict(n) | {"ok": n.ok} for n in self.nodes],
        }


def _send(bus: can.BusABC, can_id: int, data: bytes, deadline: float) -> None:
    msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
    while True:
        try:
            bus.send(msg)
            return
        except can.CanError:
            if time.monotonic() > deadline:
                raise
            time.sleep(SEND_RETRY_S)


def _probe(bus: can.BusABC, ids: Sequence[int], window_s: float) -> dict[int, NodeScan]:
    """Phase 1: one SDO upload of 0x1000 to every id, and listen."""
    nodes: dict[int, NodeScan] = {}
    hb_times: dict[int, list[float]] = {}
    states: dict[int, list[int]] = {}

    def node(n: int) -> NodeScan:
        return nodes.setdefault(n, NodeScan(n))

    while bus.recv(0) is not None:  # what was queued before is not an answer
        pass
    request = bytes((SDO_UPLOAD_REQUEST,)) + struct.pack("<HB", PROBE_INDEX, 0) + bytes(4)
    t0 = time.monotonic()
    for n in ids:
        _send(bus, obj.SDO_RX_BASE + n, request, t0 + window_s)
    end = time.monotonic() + window_s
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None:
            break
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            continue
        cid, data = msg.arbitration_id, bytes(msg.data)
        fn, n = cid & obj.FUNCTION_CODE_MASK, cid & obj.NODE_ID_MASK
        if n == 0:
            continue
        if cid == obj.SDO_TX_BASE + n and len(data) == 8 and data[1:4] == request[1:4]:
            if data[0] >> 5 == 2 or data[0] == SDO_ABORT:  # upload response or abort: it is there
                node(n).sdo_answers += 1
        elif fn == obj.HEARTBEAT_BASE and len(data) == 1:
            s = node(n)
            if data[0] == obj.HB_BOOTUP:
                s.bootups += 1
            else:
                s.heartbeats += 1
                s.nmt_state = obj.HEARTBEAT_STATE_NAMES.get(data[0] & 0x7F, f"0x{data[0]:02X}")
                hb_times.setdefault(n, []).append(time.monotonic())
                states.setdefault(n, []).append(data[0] & 0x7F)
        elif fn == obj.EMCY_BASE and len(data) == 8:
            code, register = struct.unpack_from("<HB", data)
            node(n).emcy.append(describe_emcy(code, register))
    for n, times in hb_times.items():
        if len(times) >= 2:
            nodes[n].heartbeat_period_ms = round((times[-1] - times[0]) / (len(times) - 1) * 1000.0, 1)
    for n, seq in states.items():
        changes = [s for k, s in enumerate(seq) if k == 0 or seq[k - 1] != s]
        if len(changes) != len(set(changes)):
            names = [obj.HEARTBEAT_STATE_NAMES.get(s, s) for s in changes]
            nodes[n].problems.append(
                f"its heartbeat alternates between states {names}: two devices with one id?"
            )
    return nodes


class _Reader:
    """Optional SDO reads of one node: absent objects are noted, a silent node ends the reads."""

    def __init__(self, remote, scan_: NodeScan) -> None:
        self.remote = remote
        self.scan = scan_
        self.silent = False

    def read(self, index: int, sub: int = 0, *, kind: str = "u") -> Any:
        import canopen

        if self.silent:
            return None
        try:
            data = self.remote.sdo.upload(index, sub)
        except canopen.SdoAbortedError as exc:
            if exc.code in obj.ABORTS_ABSENT:
                self.scan.missing.append(f"0x{index:04X}" + (f":{sub:02X}" if sub else ""))
            else:
                self.scan.problems.append(f"0x{index:04X}:{sub:02X} not readable: {exc}")
            return None
        except canopen.SdoCommunicationError as exc:
            self.silent = True
            self.scan.problems.append(f"stopped answering SDO at 0x{index:04X}:{sub:02X} ({exc})")
            return None
        if kind == "s":
            return bytes(data).decode("latin-1").rstrip("\x00")
        return int.from_bytes(data[:4], "little", signed=kind == "i")


def _inspect(r: _Reader) -> None:
    s = r.scan
    s.device_type = r.read(obj.DEVICE_TYPE)
    if s.device_type is not None:
        s.is_402 = s.device_type & 0xFFFF == obj.DEVICE_PROFILE_402
    s.vendor_id = r.read(obj.IDENTITY, obj.IDENTITY_VENDOR_ID)
    s.product_code = r.read(obj.IDENTITY, obj.IDENTITY_PRODUCT_CODE)
    s.revision = r.read(obj.IDENTITY, obj.IDENTITY_REVISION)
    s.serial = r.read(obj.IDENTITY, obj.IDENTITY_SERIAL)
    s.device_name = r.read(obj.MANUFACTURER_DEVICE_NAME, kind="s")
    s.producer_heartbeat_ms = r.read(obj.PRODUCER_HEARTBEAT_TIME)
    s.error_register = r.read(obj.ERROR_REGISTER)
    count = r.read(obj.PREDEFINED_ERROR_FIELD, 0)
    for k in range(1, min(count or 0, 16) + 1):
        v = r.read(obj.PREDEFINED_ERROR_FIELD, k)
        if v is not None:
            s.error_history.append(v)
    if s.is_402 is False:
        return  # not a drive: the 402 objects are not its
    s.error_code = r.read(obj.ERROR_CODE)
    s.statusword = r.read(obj.STATUSWORD)
    if s.statusword is not None:
        s.state = cia402.decode_state(s.statusword).value
    s.mode_display = r.read(obj.MODES_OF_OPERATION_DISPLAY, kind="i")
    s.supported_modes = r.read(obj.SUPPORTED_DRIVE_MODES)
    if s.supported_modes is not None:
        s.cst_supported = bool(s.supported_modes & obj.SUPPORTED_MODE_CST_BIT)
    inc = r.read(obj.POSITION_ENCODER_RESOLUTION, 1)
    rev = r.read(obj.POSITION_ENCODER_RESOLUTION, 2)
    if inc is not None and rev:
        s.counts_per_rev = inc // rev if inc % rev == 0 else None
        if inc % rev:
            s.problems.append(f"0x608F: {inc} increments per {rev} revolutions is not whole increments/rev")
    s.rated_torque_mnm = r.read(obj.RATED_TORQUE)


def _judge(s: NodeScan, want: ScanExpectation) -> None:
    """The node against the configuration and the EDS: one sentence per difference."""
    p = s.problems
    if s.device_type is not None and not s.is_402:
        p.append(
            f"device type 0x{s.device_type:08X} is profile {s.device_type & 0xFFFF}, not a CiA 402 drive"
        )
    for name, have, exp, where in (
        ("vendor-ID", s.vendor_id, want.vendor_id, "0x1018:01"),
        ("product code", s.product_code, want.product_code, "0x1018:02"),
        ("revision", s.revision, want.revision, "0x1018:03"),
    ):
        if exp is not None and have is not None and have != exp:
            p.append(f"{name} ({where}) is 0x{have:08X}, the configuration expects 0x{exp:08X}")
    if want.eds is not None:
        for m in want.eds.mismatches(s.device_type, s.vendor_id, s.product_code, s.revision):
            p.append(f"does not match the EDS {want.eds_name}: {m}")
    for m in s.missing:
        index = int(m.split(":")[0], 16)
        if index in want.eds_objects:
            p.append(f"does not match the EDS {want.eds_name}: it lists {m}, the drive does not have it")
    if s.state in (cia402.State.FAULT.value, cia402.State.FAULT_REACTION_ACTIVE.value):
        code = (
            f" 0x603F = 0x{s.error_code:04X} ({describe_emcy(s.error_code, s.error_register or 0)})"
            if s.error_code
            else ""
        )
        p.append(f"in Fault{code}: `hil drives reset-faults` after the cause is fixed")
    if s.is_402 and s.cst_supported is False:
        p.append(
            f"0x6502 = 0x{s.supported_modes:08X} ({modes_text(s.supported_modes)}): "
            "no cyclic synchronous torque (mode 10)"
        )
    if (
        want.counts_per_rev is not None
        and s.counts_per_rev is not None
        and s.counts_per_rev != want.counts_per_rev
    ):
        p.append(f"0x608F gives {s.counts_per_rev} increments/rev, the configuration {want.counts_per_rev}")
    if (
        want.rated_torque_mnm is not None
        and s.rated_torque_mnm is not None
        and s.rated_torque_mnm != want.rated_torque_mnm
    ):
        p.append(f"0x6076 is {s.rated_torque_mnm} mN m, the configuration expects {want.rated_torque_mnm}")


def modes_text(mask: int | None) -> str:
    if mask is None:
        return "?"
    names = [MODE_NAMES.get(b + 1, f"bit{b}") for b in range(16) if mask & (1 << b)]
    return " ".join(names) or "none"


def scan(
    bus: can.BusABC,
    node_ids: Iterable[int] = range(obj.NODE_ID_MIN, obj.NODE_ID_MAX + 1),
    *,
    window_s: float = 0.3,
    sdo_timeout_s: float = 0.2,
    expect: ScanExpectation | None = None,
    skip_ids: Iterable[int] = (),
) -> ScanResult:
    """Scan `node_ids` on an open bus (see the module docstring). `skip_ids`: ids not to
    probe (the master's own). Raises nothing for what the bus says; can.CanError if the bus
    cannot send at all."""
    import canopen

    want = expect or ScanExpectation()
    skip = set(skip_ids)
    ids = [n for n in node_ids if n not in skip]
    t0 = time.monotonic()
    found = _probe(bus, ids, window_s)
    problems: list[str] = []
    single = []
    for n, s in sorted(found.items()):
        if s.sdo_answers >= 2 or s.bootups >= 2:
            s.problems.append(
                f"{s.sdo_answers} SDO answers to one request"
                + (f" and {s.bootups} boot-ups" if s.bootups >= 2 else "")
                + f": two devices have node id {n}; give one another id"
            )
        elif s.sdo_answers == 1:
            single.append(s)
        elif s.heartbeats or s.bootups:
            s.problems.append(
                f"heartbeat ({s.nmt_state or 'boot-up'}) but no SDO answer: stopped, or its SDO server is off"
            )
    if single:
        network = canopen.Network(bus)
        network.NOTIFIER_CYCLE = 0.02
        hb: dict[int, list[float]] = {s.node_id: [] for s in single}
        lock = threading.Lock()

        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            with lock:
                hb[can_id - obj.HEARTBEAT_BASE].append(time.monotonic())

        network.connect()
        try:
            readers = []
            for s in single:
                remote = canopen.RemoteNode(s.node_id, canopen.ObjectDictionary())
                remote.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
                remote.sdo.MAX_RETRIES = 1
                network.add_node(remote)
                network.subscribe(obj.HEARTBEAT_BASE + s.node_id, on_heartbeat)
                readers.append(_Reader(remote, s))
            with ThreadPoolExecutor(max_workers=min(8, len(readers))) as pool:
                list(pool.map(_inspect, readers))
        finally:
            if network.notifier is not None:
                network.notifier.stop(timeout=2.0)
                network.notifier = None
            for node in list(network.nodes.values()):
                node.remove_network()
        for s in single:
            _judge(s, want)
    expected = set(want.node_ids)
    for n in sorted(expected - set(found)):
        problems.append(
            f"node {n} did not answer (no SDO answer, no heartbeat in {window_s:g} s): is it powered, "
            "wired, at this node id and bit rate?"
        )
    nodes = [found[n] for n in sorted(found)]
    return ScanResult(nodes, len(ids), time.monotonic() - t0, problems)


def table(result: ScanResult) -> str:
    """The scan as a table, then one line per problem."""
    rows = [("node", "NMT", "hb ms", "device", "identity (vendor/product/rev/serial)", "CiA 402 state", "err",
             "modes", "inc/rev", "rated mNm")]  # fmt: skip

    def h(v: int | None, w: int = 8) -> str:
        return "-" if v is None else f"0x{v:0{w}X}"

    for s in result.nodes:
        hb = "-"
        if s.heartbeat_period_ms is not None or s.producer_heartbeat_ms is not None:
            meas = f"{s.heartbeat_period_ms:g}" if s.heartbeat_period_ms is not None else "?"
            hb = f"{meas}/{s.producer_heartbeat_ms if s.producer_heartbeat_ms is not None else '?'}"
        dev = "-" if s.device_type is None else (f"402 {h(s.device_type)}" if s.is_402 else h(s.device_type))
        ident = "/".join(
            (h(s.vendor_id), h(s.product_code), h(s.revision), str(s.serial if s.serial is not None else "-"))
        )
        err = "-" if s.error_register is None else f"{s.error_register:#04x}"
        if s.error_code:
            err += f" {s.error_code:#06x}"
        rows.append(
            (
                str(s.node_id),
                (s.nmt_state or "-").lower(),
                hb,
                dev,
                ident,
                s.state or "-",
                err,
                modes_text(s.supported_modes) if s.supported_modes is not None else "-",
                str(s.counts_per_rev) if s.counts_per_rev is not None else "-",
                str(s.rated_torque_mnm) if s.rated_torque_mnm is not None else "-",
            )
        )
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    n_found = len(result.nodes)
    lines.append(
        f"{n_found} node(s) found, {result.probed} ids probed in {result.duration_s:.2f} s "
        "(hb ms: measured/0x1017)"
    )
    for s in result.nodes:
        if s.device_name:
            lines.append(f"node {s.node_id}: {s.device_name!r}")
        if s.error_history:
            lines.append(f"node {s.node_id}: error history 0x1003 (newest first): "
                         + ", ".join(f"0x{e & 0xFFFF:04X}" for e in s.error_history))  # fmt: skip
        if s.missing:
            lines.append(f"node {s.node_id}: no " + ", ".join(s.missing))
        for e in s.emcy:
            lines.append(f"node {s.node_id}: EMCY heard: {e}")
        for p in s.problems:
            lines.append(f"node {s.node_id}: PROBLEM: {p}")
    for p in result.problems:
        lines.append(f"PROBLEM: {p}")
    lines.append("verdict: " + ("ok" if result.ok else "problems found"))
    return "\n".join(lines)
