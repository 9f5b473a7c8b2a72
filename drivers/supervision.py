"""Supervision of the drives and the bus, as data the control loop polls (no callbacks).

- Heartbeat consumer: last time seen and NMT state per node; a node not heard within its
  timeout raises HEARTBEAT_LOST once (HEARTBEAT_RESTORED when it is heard again); a boot-up
  frame (state 0) raises BOOTUP: the drive has reset and lost its PDO configuration.
- EMCY: error code and error register decoded to a readable message
  (`drivers.pdo.describe_emcy`) with the node id; code 0x0000 is "error reset".
- Bus: error frames (decoded with SocketCAN's error classes where the interface codes them so,
  `socketcan_coded`),
  error-active / error-passive / bus-off state changes, send and receive failures.
- Fault reset requests: recorded here, taken by the cyclic master at its next cycle.

Everything goes into one `EventQueue` of fixed capacity; when it is full, new events are
dropped and counted in `overflows` (the oldest events, usually the cause, are kept).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import dataclass

from drivers import objects as obj
from drivers import pdo


class EventKind(enum.Enum):
    EMCY = "emcy"
    EMCY_RESET = "emcy reset"  # EMCY with error code 0x0000: the drive cleared its errors
    HEARTBEAT_LOST = "heartbeat lost"
    HEARTBEAT_RESTORED = "heartbeat restored"
    NMT_STATE = "nmt state"  # a heartbeat reports another NMT state than before
    BOOTUP = "boot-up"
    BUS_ERROR = "bus error"  # an error frame
    BUS_STATE = "bus state"  # error active / error passive
    BUS_OFF = "bus off"
    SEND_ERROR = "send error"
    SEND_RECOVERED = "send recovered"
    RECV_ERROR = "receive error"
    DRIVE_STATE = "drive state"  # CiA 402 state change seen in the statusword
    WALK_DONE = "walk done"
    WALK_TIMEOUT = "walk timeout"
    DRIVE_DROPPED = "drive dropped"  # left the state it was held in, by itself
    FAULT_RESET = "fault reset"
    FOREIGN_FRAME = "foreign frame"  # first frame of an id that nobody here expects
    TORQUE_INVALID = "torque invalid"  # NaN torque replaced by 0


@dataclass(frozen=True, slots=True)
class Event:
    kind: EventKind
    text: str
    node_id: int | None = None
    t_ns: int = 0  # CLOCK_MONOTONIC of the cycle that saw it
    cycle: int = 0
    code: int = 0  # EMCY error code, NMT state, error class bits...
    register: int = 0  # EMCY error register

    def __str__(self) -> str:
        who = "" if self.node_id is None else f"node {self.node_id}: "
        return f"[cycle {self.cycle}] {self.kind.value}: {who}{self.text}"


class EventQueue:
    """A bounded FIFO of events; `push` drops and counts when full (never blocks, never grows)."""

    def __init__(self, capacity: int = 256) -> None:
        if capacity < 1:
            raise ValueError(f"event queue capacity must be >= 1, got {capacity}")
        self._buf: list[Event | None] = [None] * capacity
        self._head = 0
        self._size = 0
        self.capacity = capacity
        self.overflows = 0
        self.pushed = 0

    def push(self, event: Event) -> bool:
        if self._size == self.capacity:
            self.overflows += 1
            return False
        self._buf[(self._head + self._size) % self.capacity] = event
        self._size += 1
        self.pushed += 1
        return True

    def pop(self) -> Event | None:
        if self._size == 0:
            return None
        ev = self._buf[self._head]
        self._buf[self._head] = None
        self._head = (self._head + 1) % self.capacity
        self._size -= 1
        return ev

    def drain(self) -> list[Event]:
        out = []
        while self._size:
            out.append(self.pop())
        return out

    def __len__(self) -> int:
        return self._size


# SocketCAN error frame coding (linux/can/error.h): class bits in the CAN id, details in data.
_SOCKETCAN_ERR_CLASSES = {
    0x001: "TX timeout",
    0x002: "lost arbitration",
    0x004: "controller problem",
    0x008: "protocol violation",
    0x010: "transceiver status",
    0x020: "no acknowledge on transmission",
    0x040: "bus off",
    0x080: "bus error",
    0x100: "controller restarted",
    0x200: "error counters",
}
_SOCKETCAN_CTRL = {
    0x01: "RX buffer overflow",
    0x02: "TX buffer overflow",
    0x04: "RX error warning",
    0x08: "TX error warning",
    0x10: "RX error passive",
    0x20: "TX error passive",
    0x40: "back to error active",
}
# python-can interfaces whose error frames carry linux/can/error.h's coding: the error class
# bits in the CAN id, the details in the data bytes. Others pass their controller's own codes.
SOCKETCAN_CODED_INTERFACES = frozenset({"socketcan"})


def socketcan_coded(interface: str | None) -> bool:
    """Whether error frames of the python-can `interface` (see `drivers.bus.interface_name`)
    are coded as SocketCAN's, so that `describe_error_frame` and the bus state decode them."""
    return interface in SOCKETCAN_CODED_INTERFACES


CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_PASSIVE = 0x30
CAN_ERR_CRTL_ACTIVE = 0x40


def describe_error_frame(error_class: int, data: bytes | bytearray, socketcan: bool = True) -> str:
    """A readable text for an error frame: its SocketCAN error classes and controller status."""
    if not socketcan:
        return f"error frame id 0x{error_class:X} data {bytes(data).hex(' ') or '-'}"
    classes = [name for bit, name in _SOCKETCAN_ERR_CLASSES.items() if error_class & bit]
    text = ", ".join(classes) if classes else f"error class 0x{error_class:X}"
    if error_class & CAN_ERR_CRTL and len(data) > 1:
        ctrl = [name for bit, name in _SOCKETCAN_CTRL.items() if data[1] & bit]
        if ctrl:
            text += " (" + ", ".join(ctrl) + ")"
    if error_class & 0x200 and len(data) > 7:
        text += f"; TX errors {data[6]}, RX errors {data[7]}"
    return text


_NO_REQUESTS: frozenset[int] = frozenset()


class Supervisor:
    """Heartbeat consumer, EMCY decoder and bus watcher for the nodes of a layout.

    `heartbeat_timeout_ms` is the consumer time per node (0 = not monitored). Monitoring starts
    at `arm(now_ns)`: a node must then be heard within its timeout (CiA 301 starts at the
    first heartbeat; starting at arm also catches a node that never sends one).
    """

    def __init__(
        self,
        node_ids: Iterable[int],
        heartbeat_timeout_ms: float = 0.0,
        capacity: int = 256,
    ) -> None:
        self.node_ids = tuple(node_ids)
        self._slot = {n: i for i, n in enumerate(self.node_ids)}
        n = len(self.node_ids)
        self.events = EventQueue(capacity)
        self.heartbeat_timeout_ns = int(heartbeat_timeout_ms * 1e6)
        self.last_seen_ns: list[int | None] = [None] * n
        self.nmt_state: list[int | None] = [None] * n
        self.alive: list[bool] = [True] * n
        self.emcy_count = [0] * n
        self.last_emcy: list[tuple[int, int] | None] = [None] * n
        self.bus_state = "active"
        self.error_frames = 0
        self.cycle = 0  # set by the cyclic master each cycle
        self._armed = False
        # True while a fault reset request waits: the cyclic master tests it every cycle, an
        # attribute read instead of a call in the common case of no request.
        self.fault_reset_pending = False
        self._fault_reset_requests: set[int] = set()
        self._foreign_ids: set[int] = set()

    # --- events
    def emit(
        self,
        kind: EventKind,
        text: str,
        node_id: int | None = None,
        t_ns: int = 0,
        code: int = 0,
        register: int = 0,
    ) -> None:
        self.events.push(Event(kind, text, node_id, t_ns, self.cycle, code, register))

    def poll(self) -> Event | None:
        return self.events.pop()

    def drain(self) -> list[Event]:
        return self.events.drain()

    # --- heartbeat consumer
    def arm(self, now_ns: int) -> None:
        """Start heartbeat monitoring: every node counts as seen at `now_ns`."""
        self._armed = True
        for i, seen in enumerate(self.last_seen_ns):
            if seen is None or seen < now_ns:
                self.last_seen_ns[i] = now_ns

    def on_heartbeat(self, node_id: int, data: bytes | bytearray, now_ns: int) -> None:
        i = self._slot.get(node_id)
        if i is None:
            return
        state = data[0] & 0x7F
        self.last_seen_ns[i] = now_ns
        if not self.alive[i]:
            self.alive[i] = True
            self.emit(EventKind.HEARTBEAT_RESTORED, "heard again", node_id, now_ns, state)
        if state == obj.HB_BOOTUP:
            self.emit(
                EventKind.BOOTUP,
                "boot-up: the drive reset and lost its configuration; bring it up again",
                node_id,
                now_ns,
                state,
            )
        elif state != self.nmt_state[i]:
            old = self.nmt_state[i]
            if old is not None:
                name = obj.HEARTBEAT_STATE_NAMES.get(state, f"state 0x{state:02X}")
                was = obj.HEARTBEAT_STATE_NAMES.get(old, f"state 0x{old:02X}")
                self.emit(EventKind.NMT_STATE, f"NMT {was} -> {name}", node_id, now_ns, state)
        self.nmt_state[i] = state

    def check(self, now_ns: int) -> None:
        """Heartbeat timeouts (call once a cycle)."""
        if not self._armed or self.heartbeat_timeout_ns <= 0:
            return
        limit = now_ns - self.heartbeat_timeout_ns
        for i, seen in enumerate(self.last_seen_ns):
            if self.alive[i] and seen is not None and seen < limit:
                self.alive[i] = False
                self.emit(
                    EventKind.HEARTBEAT_LOST,
                    f"no heartbeat for {(now_ns - seen) / 1e6:.0f} ms "
                    f"(consumer time {self.heartbeat_timeout_ns / 1e6:g} ms)",
                    self.node_ids[i],
                    now_ns,
                )

    # --- EMCY
    def on_emcy(self, node_id: int, data: bytes | bytearray, now_ns: int) -> None:
        code, register, manufacturer = pdo.parse_emcy(data)  # length checked by the caller
        i = self._slot.get(node_id)
        if i is not None:
            self.emcy_count[i] += 1
            self.last_emcy[i] = (code, register)
        text = pdo.describe_emcy(code, register)
        if any(manufacturer):
            text += f"; manufacturer data {manufacturer.hex(' ')}"
        kind = EventKind.EMCY_RESET if code == obj.EMCY_NO_ERROR else EventKind.EMCY
        self.emit(kind, text, node_id, now_ns, code, register)

    # --- bus
    def on_error_frame(
        self, error_class: int, data: bytes | bytearray, now_ns: int, socketcan: bool = True
    ) -> None:
        self.error_frames += 1
        text = describe_error_frame(error_class, data, socketcan)
        if socketcan and error_class & CAN_ERR_BUSOFF:
            self._set_bus_state("bus-off", now_ns, text)
            return
        if socketcan and error_class & CAN_ERR_RESTARTED:
            self._set_bus_state("active", now_ns, text)
            return
        if socketcan and error_class & CAN_ERR_CRTL and len(data) > 1:
            if data[1] & CAN_ERR_CRTL_PASSIVE:
                self._set_bus_state("passive", now_ns, text)
            elif data[1] & CAN_ERR_CRTL_ACTIVE:
                self._set_bus_state("active", now_ns, text)
        self.emit(EventKind.BUS_ERROR, text, None, now_ns, error_class)

    def on_bus_state(self, state: str, now_ns: int) -> None:
        """A state the interface reports (python-can BusState: active / passive / error)."""
        self._set_bus_state(state, now_ns, f"interface reports {state}")

    def _set_bus_state(self, state: str, now_ns: int, text: str) -> None:
        if state == self.bus_state:
            return
        old, self.bus_state = self.bus_state, state
        kind = EventKind.BUS_OFF if state in ("bus-off", "error") else EventKind.BUS_STATE
        self.emit(kind, f"bus {old} -> {state}: {text}", None, now_ns)

    def on_send_error(self, exc: BaseException, can_id: int, now_ns: int) -> None:
        self.emit(EventKind.SEND_ERROR, f"sending 0x{can_id:03X} failed: {exc!r}", None, now_ns)

    def on_send_recovered(self, failures: int, now_ns: int) -> None:
        self.emit(EventKind.SEND_RECOVERED, f"sending works again after {failures} failures", None, now_ns)

    def on_recv_error(self, exc: BaseException, now_ns: int) -> None:
        self.emit(EventKind.RECV_ERROR, f"receiving failed: {exc!r}", None, now_ns)

    def on_foreign_frame(self, can_id: int, what: str, now_ns: int) -> None:
        """Reported once per id: another producer or node on the bus that we do not expect."""
        if can_id in self._foreign_ids:
            return
        self._foreign_ids.add(can_id)
        self.emit(EventKind.FOREIGN_FRAME, f"0x{can_id:03X}: {what}", None, now_ns, can_id)

    # --- fault reset requests
    def request_fault_reset(self, node_id: int | None = None) -> None:
        """Ask for a fault reset of one node (None: all); the cyclic master takes it next cycle."""
        if node_id is None:
            self._fault_reset_requests.update(self.node_ids)
        elif node_id in self._slot:
            self._fault_reset_requests.add(node_id)
        else:
            raise ValueError(f"node {node_id} is not supervised (nodes {self.node_ids})")
        self.fault_reset_pending = True

    def take_fault_reset_requests(self) -> frozenset[int] | set[int]:
        """The nodes whose fault reset was requested since the last call (and forget them)."""
        if not self._fault_reset_requests:
            return _NO_REQUESTS  # no allocation in the common case
        out, self._fault_reset_requests = self._fault_reset_requests, set()
        self.fault_reset_pending = False
        return out
