"""Tools for one drive over SDO: read and write an object by index with its name and type
from the EDS (or the standard objects), reset faults, dump the object dictionary as the drive
reports it (text, and a DCF).

Nothing here enables a drive: a fault reset takes a drive from Fault to Switch on disabled
(CiA 402 transition 15), the lowest state with voltage off.

`Session(bus, od_by_node)` attaches the canopen library to an open bus for the time of a
`with` block (its Notifier stopped at the end, the bus left open).
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from drivers import cia402
from drivers import objects as obj
from drivers.errors import DriverError, sdo_abort_text
from drivers.pdo import describe_emcy

__all__ = ["ObjectRef", "SdoInputError", "SdoToolError", "Session", "parse_object", "parse_value"]


class SdoToolError(DriverError):
    """A request that cannot be done: a refused or unanswered access."""


class SdoInputError(SdoToolError, ValueError):
    """A bad request: an object or value that cannot be parsed, a type unknown."""


@dataclass(frozen=True)
class ObjectRef:
    index: int
    sub: int

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"


_OBJECT_RE = re.compile(r"^(?:0x)?([0-9a-fA-F]{1,4})(?:(?::|sub)(0x[0-9a-fA-F]{1,2}|[0-9]{1,3}))?$")


def parse_object(text: str) -> ObjectRef:
    """'0x6041', '6041', '0x1018:1', '1018:0x02', '1018sub2' -> ObjectRef. The index is hex
    (as CANopen documents write it); the sub is decimal, or hex with 0x."""
    m = _OBJECT_RE.match(text.strip())
    if not m:
        raise SdoInputError(f"object {text!r}: expected INDEX[:SUB], e.g. 0x6041 or 0x1018:1 (index in hex)")
    index = int(m.group(1), 16)
    sub = int(m.group(2), 0) if m.group(2) else 0
    if sub > 0xFF:
        raise SdoInputError(f"object {text!r}: sub-index {sub} is above 255")
    return ObjectRef(index, sub)


INT_RANGES = {
    obj.BOOLEAN: (0, 1),
    obj.INTEGER8: (-(2**7), 2**7 - 1),
    obj.INTEGER16: (-(2**15), 2**15 - 1),
    obj.INTEGER32: (-(2**31), 2**31 - 1),
    obj.UNSIGNED8: (0, 2**8 - 1),
    obj.UNSIGNED16: (0, 2**16 - 1),
    obj.UNSIGNED32: (0, 2**32 - 1),
}


def parse_value(text: str, data_type: int) -> Any:
    """A command-line value for `data_type` (ints in any base: 10, 0x0A, -3; strings as is)."""
    if data_type == obj.VISIBLE_STRING:
        return text
    try:
        v = int(text, 0)
    except ValueError:
        raise SdoInputError(f"value {text!r}: not an integer (decimal, 0x.. hex, 0b.. binary)") from None
    lo, hi = INT_RANGES.get(data_type, (None, None))
    if lo is not None and not lo <= v <= hi:
        raise SdoInputError(
            f"value {v} is outside {obj.DATA_TYPE_NAMES.get(data_type, data_type)} ({lo}..{hi})"
        )
    return v


def describe_value(ref: ObjectRef, value: Any) -> str:
    """What a value means, for the objects whose bits have names."""
    if not isinstance(value, int):
        return ""
    if ref.index == obj.STATUSWORD:
        return cia402.decode_state(value).value
    if ref.index in (obj.ERROR_CODE,) or (ref.index == obj.PREDEFINED_ERROR_FIELD and ref.sub):
        return describe_emcy(value & 0xFFFF, 0).split(";")[0] if value else "no error"
    if ref.index == obj.DEVICE_TYPE:
        return f"profile {value & 0xFFFF}" + (
            " (CiA 402 drive)" if value & 0xFFFF == obj.DEVICE_PROFILE_402 else ""
        )
    if ref.index == obj.SUPPORTED_DRIVE_MODES:
        from drivers.scan import modes_text

        return modes_text(value)
    if ref.index in (obj.MODES_OF_OPERATION, obj.MODES_OF_OPERATION_DISPLAY):
        from drivers.scan import MODE_NAMES

        return MODE_NAMES.get(value, "")
    return ""


@dataclass
class Reading:
    ref: ObjectRef
    name: str
    data_type: int | None
    raw: bytes
    value: Any

    def line(self) -> str:
        t = obj.DATA_TYPE_NAMES.get(self.data_type, "?") if self.data_type is not None else "type unknown"
        v = self.value
        shown = (
            f"{v!r}" if isinstance(v, str) else (f"{v} (0x{v & 0xFFFFFFFF:X})" if isinstance(v, int) else v)
        )
        extra = describe_value(self.ref, v)
        return f"{self.ref} {self.name} [{t}] = {shown}" + (f"  {extra}" if extra else "")


class Session:
    """canopen attached to an open bus; one RemoteNode per node id asked for."""

    def __init__(self, bus: can.BusABC, od_for_node, sdo_timeout_s: float = 0.3) -> None:
        self.bus = bus
        self.od_for_node = od_for_node
        self.sdo_timeout_s = sdo_timeout_s
        self.network = None
        self._nodes: dict[int, Any] = {}

    def __enter__(self) -> Session:
        import canopen

        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = 0.02
        self.network.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        net = self.network
        if net is not None and net.notifier is not None:
            net.notifier.stop(timeout=2.0)
            net.notifier = None
        for node in list(net.nodes.values()) if net is not None else ():
            node.remove_network()

    def node(self, node_id: int):
        import canopen

        if not obj.NODE_ID_MIN <= node_id <= obj.NODE_ID_MAX:
            raise SdoInputError(f"node id {node_id} is not 1..127")
        if node_id not in self._nodes:
            remote = canopen.RemoteNode(node_id, self.od_for_node(node_id))
            remote.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
            remote.sdo.MAX_RETRIES = 1
            self.network.add_node(remote)
            self._nodes[node_id] = remote
        return self._nodes[node_id]

    def var(self, node_id: int, ref: ObjectRef):
        od = self.node(node_id).object_dictionary
        try:
            return od.get_variable(ref.index, ref.sub)
        except Exception:
            return None

    def _fail(self, node_id: int, ref: ObjectRef, what: str, exc: BaseException) -> SdoToolError:
        import canopen

        if isinstance(exc, canopen.SdoAbortedError):
            return SdoToolError(f"node {node_id} refused to {what} {ref}: {sdo_abort_text(exc.code)}")
        if isinstance(exc, canopen.SdoCommunicationError):
            return SdoToolError(
                f"node {node_id}: no SDO answer to '{what} {ref}' within {self.sdo_timeout_s:g} s ({exc}): "
                "is it powered, at this node id and bit rate, and not NMT stopped?"
            )
        return SdoToolError(f"node {node_id}: {what} {ref} failed: {type(exc).__name__}: {exc}")

    def read(self, node_id: int, ref: ObjectRef, data_type: int | None = None) -> Reading:
        var = self.var(node_id, ref)
        dtype = data_type if data_type is not None else (var.data_type if var is not None else None)
        try:
            raw = bytes(self.node(node_id).sdo.upload(ref.index, ref.sub))
        except Exception as exc:
            raise self._fail(node_id, ref, "read", exc) from exc
        name = var.name if var is not None else "(not in the EDS)"
        return Reading(ref, name, dtype, raw, decode(raw, dtype))

    def write(self, node_id: int, ref: ObjectRef, text: str, data_type: int | None = None) -> Reading | None:
        """Write `text` (parsed for the object's type) and read it back when readable."""
        var = self.var(node_id, ref)
        dtype = data_type if data_type is not None else (var.data_type if var is not None else None)
        if dtype is None:
            raise SdoInputError(
                f"{ref} is not in the EDS: its type is unknown; give it with --type "
                f"({', '.join(obj.DATA_TYPE_SHORT)}) or the drive's EDS with --eds"
            )
        value = parse_value(text, dtype)
        data = encode(value, dtype)
        try:
            self.node(node_id).sdo.download(ref.index, ref.sub, data)
        except Exception as exc:
            raise self._fail(node_id, ref, f"write {text} to", exc) from exc
        if var is not None and not var.readable:
            return None
        try:
            return self.read(node_id, ref, dtype)
        except SdoToolError:
            return None

    def try_read(self, node_id: int, ref: ObjectRef) -> Reading | str:
        """A reading, or the reason there is none (the abort text)."""
        try:
            return self.read(node_id, ref)
        except SdoToolError as exc:
            return str(exc)


def decode(raw: bytes, dtype: int | None) -> Any:
    if dtype == obj.VISIBLE_STRING:
        return raw.decode("latin-1").rstrip("\x00")
    if dtype in INT_RANGES:
        signed = dtype in (obj.INTEGER8, obj.INTEGER16, obj.INTEGER32)
        return int.from_bytes(raw, "little", signed=signed)
    if dtype is None and 0 < len(raw) <= 4:
        return int.from_bytes(raw, "little")
    return raw.hex(" ")


def encode(value: Any, dtype: int) -> bytes:
    if dtype == obj.VISIBLE_STRING:
        return str(value).encode("latin-1")
    size = {obj.BOOLEAN: 1, obj.INTEGER8: 1, obj.UNSIGNED8: 1, obj.INTEGER16: 2, obj.UNSIGNED16: 2,
            obj.INTEGER32: 4, obj.UNSIGNED32: 4}.get(dtype)  # fmt: skip
    if size is None:
        raise SdoInputError(f"data type 0x{dtype:04X} is not supported by this tool")
    return int(value).to_bytes(size, "little", signed=value < 0)


# ---------------------------------------------------------------------- fault reset
@dataclass
class ResetOutcome:
    node_id: int
    before: str
    after: str
    error_code: int | None
    reset: bool  # a fault was there and is gone

    def line(self) -> str:
        if self.before not in (cia402.State.FAULT.value, cia402.State.FAULT_REACTION_ACTIVE.value):
            return f"node {self.node_id}: {self.before}: no fault to reset"
        what = (
            f" (0x603F was 0x{self.error_code:04X}: {describe_emcy(self.error_code, 0).split(';')[0]})"
            if self.error_code
            else ""
        )
        if self.reset:
            return f"node {self.node_id}: fault reset{what}: now {self.after}"
        return (
            f"node {self.node_id}: still {self.after} after the fault reset{what}: the cause is still there"
        )


def reset_fault(s: Session, node_id: int, timeout_s: float = 0.5) -> ResetOutcome:
    """A rising edge of controlword bit 7 (CiA 402 transition 15) by SDO, then controlword 0
    (Disable voltage: the drive stays in Switch on disabled), confirmed on the statusword."""
    sw_ref, cw_ref = ObjectRef(obj.STATUSWORD, 0), ObjectRef(obj.CONTROLWORD, 0)
    before = cia402.decode_state(s.read(node_id, sw_ref, obj.UNSIGNED16).value)
    code_r = s.try_read(node_id, ObjectRef(obj.ERROR_CODE, 0))
    code = code_r.value if isinstance(code_r, Reading) else None
    if before not in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE):
        return ResetOutcome(node_id, before.value, before.value, code, False)
    for word in (0x0000, cia402.CW_FAULT_RESET_BIT, 0x0000):
        s.write(node_id, cw_ref, str(word), obj.UNSIGNED16)
    end = time.monotonic() + timeout_s
    while True:
        after = cia402.decode_state(s.read(node_id, sw_ref, obj.UNSIGNED16).value)
        if after not in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE) or time.monotonic() > end:
            break
        time.sleep(0.01)
    return ResetOutcome(node_id, before.value, after.value, code, after is not cia402.State.FAULT)


# ---------------------------------------------------------------------- dump
def _variables(od) -> Iterator[Any]:
    for entry in od.values():
        if hasattr(entry, "decode_raw"):
            yield entry
        else:
            yield from entry.values()


def dump(s: Session, node_id: int) -> tuple[list[str], Any]:
    """Every variable of the node's object dictionary (EDS or standard) as the drive reports
    it: text lines, and the dictionary with each read value as its `value` (a DCF)."""
    od = s.node(node_id).object_dictionary
    lines = []
    for var in _variables(od):
        ref = ObjectRef(var.index, var.subindex)
        if not var.readable:
            lines.append(f"{ref} {var.name} [write-only]")
            continue
        r = s.try_read(node_id, ref)
        if isinstance(r, Reading):
            lines.append(r.line())
            if isinstance(r.value, int | str):
                var.value = r.value
        else:
            reason = r.split(": ", 1)[-1]
            lines.append(f"{ref} {var.name}: {reason}")
            if "no SDO answer" in r:
                raise SdoToolError(r)
    return lines, od


def write_dcf(od, path: Path, node_id: int) -> None:
    """The dictionary as a DCF (CiA 306: the EDS with ParameterValue = the drive's values)."""
    import canopen

    od.node_id = node_id
    with open(path, "w") as f:
        canopen.export_od(od, f, doc_type="dcf")
