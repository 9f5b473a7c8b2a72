"""Exceptions of the driver layer: each names what failed (interface, node, step, object) and why.

Nothing in `drivers` lets a python-can or canopen exception escape from opening a bus or
bringing drives up: they are wrapped here, with the original as `__cause__`. The cyclic path
raises nothing at all for bus trouble: it reports events (see `drivers.supervision`).
"""

from __future__ import annotations


class DriverError(Exception):
    """Base of the driver layer's own errors."""


class BusConfigError(DriverError, ValueError):
    """A `BusConfig` that is refused before any socket or driver is touched."""


class BusOpenError(DriverError):
    """A python-can bus that cannot be opened: missing driver, kernel without CAN, no device."""

    def __init__(self, interface: str, channel: object, cause: str):
        self.interface = interface
        self.channel = channel
        self.cause = cause
        super().__init__(f"cannot open CAN bus interface={interface!r} channel={channel!r}: {cause}")


def sdo_abort_text(code: int) -> str:
    """The CiA 301 text of an SDO abort code (canopen's table), e.g. 0x06020000."""
    from canopen.sdo.exceptions import SdoAbortedError

    text = SdoAbortedError.CODES.get(code, "abort code not defined by CiA 301")
    return f"SDO abort 0x{code:08X} ({text})"


class BringUpError(DriverError):
    """A bring-up step that failed, naming the node, the step and the object.

    Attributes: `node_id` (None for bus-wide steps), `step` (e.g. "device type"), `index` and
    `subindex` of the object concerned (None when none), `abort_code` (the SDO abort code when
    the drive refused an access), and `reason` (the explanation without the prefix).
    """

    def __init__(
        self,
        step: str,
        reason: str,
        *,
        node_id: int | None = None,
        index: int | None = None,
        subindex: int | None = None,
        abort_code: int | None = None,
    ):
        self.node_id = node_id
        self.step = step
        self.index = index
        self.subindex = subindex
        self.abort_code = abort_code
        self.reason = reason
        where = "bus" if node_id is None else f"node {node_id}"
        obj = ""
        if index is not None:
            obj = f", object 0x{index:04X}" + (f":{subindex:02X}" if subindex is not None else "")
        super().__init__(f"bring-up of {where} failed at step '{step}'{obj}: {reason}")


class CyclicConfigError(DriverError, ValueError):
    """Arguments of the cyclic master that do not agree (scalings vs layout, limits...)."""


class LayoutError(CyclicConfigError):
    """A PDO layout that is refused: node ids, COB-IDs used twice, an unknown layout name.

    A CyclicConfigError, because the cyclic master and bring-up refuse the same layouts."""
