"""One emulated CiA 402 servo drive: object dictionary, NMT, SDO server, PDOs, 402 state machine.

The drive knows nothing of buses or of the plant. It is fed frames through its handlers
(`rx_table()`: COB-ID -> `handler(data, now)`), sends through the `transmit(node_id, can_id,
data, now)` callable it is given, and keeps its timers (heartbeat, event timers, watchdogs) in a
shared `Scheduler`. Time is passed in (`now`, seconds on a monotonic clock), never read here.
The emulator (`sim_target.emulator`) owns the bus, the plant and the place where frames can be
tapped (fault injection).

What the standards say and how it is done here:
- Object dictionary from an EDS (the shipped one, or a vendor's: its objects, PDO count,
  dummies, 0x6502 and default mappings; objects it lacks are not answered, and the drive's
  logic takes `ABSENT_VALUES` for them; `od_values` are its stored parameters), served by a canopen
  `LocalNode` (SDO server). Process values (statusword, position, torque, ...) are live
  attributes answered by a read callback; writes with side effects (controlword, mode, PDO
  parameters, heartbeat, limits) go through a write callback that checks them and aborts the
  SDO transfer with the CiA 301 abort code on bad values.
- NMT (CiA 301): boot-up frame, then pre-operational; start / stop / enter pre-operational /
  reset node / reset communication, to one node or all (node id 0). SDO works in
  pre-operational and operational; PDOs only in operational; nothing but NMT and heartbeat in
  stopped. Leaving operational while the drive holds torque is a communication fault.
- PDOs: the communication and mapping parameters the master writes (0x1400/0x1600 RPDO,
  0x1800/0x1A00 TPDO) are checked when written (CiA 301 re-mapping: mapping only while the
  PDO is invalid, entries only while sub 0 = 0, a valid PDO's CAN-ID fixed, each refused with
  0x06090030; objects mappable and of the right length, dummies 0x0002-0x0007 in RPDOs only) and compiled
  into a `struct.Struct` when the node goes operational. Synchronous RPDOs (types 0-240) are
  latched and actuated at the next SYNC; event RPDOs (254/255) at once. TPDO types 1-240 are
  sent every n-th SYNC, 0 at a SYNC when changed, 254/255 on change (inhibit time honoured)
  and on the event timer. Frames of the wrong length are counted and dropped.
- CiA 402 state machine from the tables of `drivers.cia402` (`DRIVE_REACTIONS`,
  `AUTOMATIC_TRANSITIONS`, `is_fault_reset_edge`), evaluated on every controlword and again at
  every SYNC (controlword bits are levels, so Ready to switch on + enable operation walks
  3 then 4 on the next evaluation). Quick stop follows 0x605A: 0 disables at once; 1-4 brake
  and end in Switch on disabled (standstill or timeout); 5-8 brake and stay in Quick stop
  active. A fault takes Fault reaction active (torque off) then Fault, sends an EMCY, sets
  0x603F, 0x1001 and the 0x1003 history; a rising edge of controlword bit 7 resets it.
- Torque is applied only in Operation enabled with 0x6061 = 10 (0x6061 mirrors 0x6060),
  saturated at +-0x6072 per mille of 0x6076; in Quick stop active a braking torque.
- Monitoring, armed on entering Operation enabled in mode 10: SYNC loss (no SYNC for
  `sync_timeout_cycles` x 0x1006 of wall time in realtime, `lockstep_sync_timeout_s` in
  lockstep, or that many consecutive SYNCs missing from the SYNC counter), RPDO timeout (that
  many SYNCs in a row with no RPDO carrying 0x6071), software position limit 0x607D (outside
  and moving further out). Each is a fault with its EMCY code from `drivers.objects`.
- Heartbeat consumer 0x1016 (CiA 301 7.2.8.3.2.2, 7.5.2.33): each sub-entry is (node id
  << 16) | time ms, 0 = off; monitoring of an entry starts at the first heartbeat received
  from that node after the entry is written (or after a reset). When a monitored heartbeat
  is missing for longer than its time, the drive sends EMCY 0x8130 (error register bit 4,
  communication; the producer's node id in the first info byte) and reacts as 0x6007 (abort
  connection option code, CiA 402) says, through the state machine tables: 1 fault (Fault,
  torque off), 2 disable voltage, 3 quick stop (ending as 0x605A says), 0 nothing more.
  Monitoring resumes at that node's next heartbeat. In lockstep the timeout is at least
  `lockstep_heartbeat_timeout_s` of wall time (a lockstep master is not real time). A
  heartbeat error that is not a fault ends (error reset EMCY) when the producer beats again.
- SDO: expedited and segmented transfers (canopen's server); block upload and download are
  not supported and are aborted with 0x05040001 (canopen's server would answer a block
  upload with a segmented one).

Not emulated: RTR-triggered TPDOs (types 252/253 are refused), the halt bit, SYNC producer,
LSS, node guarding.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import logging
import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from drivers import cia402
from drivers import objects as obj
from drivers import pdo as wire
from drivers.cia402 import State
from drivers.eds import load_od
from drivers.units import INT16_MAX, INT32_MAX, INT32_MIN, Scaling
from sim_target.options import DriveOptions

__all__ = [
    "DriveError",
    "DriveStats",
    "EmulatedDrive",
    "NmtState",
    "Scheduler",
    "Transmit",
    "error_register_bits",
]

log = logging.getLogger(__name__)

S = State
Transmit = Callable[[int, int, bytes, float], None]  # (node_id, can_id, data, now)
Handler = Callable[[bytes, float], None]  # (data, now)


class DriveError(ValueError):
    """A drive that cannot be built as asked (bad node id, unreadable EDS)."""


# --------------------------------------------------------------------------------------
# Timers
class Scheduler:
    """A heap of timers on the caller's clock. `call_at` returns a handle for `cancel`.

    Single-threaded: the emulator's loop calls `run_due(now)` and sleeps at most until
    `next_due()`. Cancelled entries stay in the heap until they reach the top.
    """

    __slots__ = ("_heap", "_seq")

    def __init__(self) -> None:
        self._heap: list[list[Any]] = []
        self._seq = itertools.count()

    def call_at(self, due: float, fn: Callable[..., None], *args: Any) -> list[Any]:
        entry = [due, next(self._seq), fn, args]
        heapq.heappush(self._heap, entry)
        return entry

    @staticmethod
    def cancel(entry: list[Any] | None) -> None:
        if entry is not None:
            entry[2] = None

    def next_due(self) -> float:
        heap = self._heap
        while heap and heap[0][2] is None:
            heapq.heappop(heap)
        return heap[0][0] if heap else math.inf

    def run_due(self, now: float) -> int:
        """Run every timer due at `now` (callbacks get `now` first); the number run."""
        heap = self._heap
        n = 0
        while heap and heap[0][0] <= now:
            _, _, fn, args = heapq.heappop(heap)
            if fn is not None:
                fn(now, *args)
                n += 1
        return n

    def __len__(self) -> int:
        return sum(1 for e in self._heap if e[2] is not None)


# --------------------------------------------------------------------------------------
class NmtState:
    """NMT states by their heartbeat code (CiA 301 7.2.8.3.2.1)."""

    INITIALISING: Final = obj.HB_BOOTUP
    PRE_OPERATIONAL: Final = obj.HB_PRE_OPERATIONAL
    OPERATIONAL: Final = obj.HB_OPERATIONAL
    STOPPED: Final = obj.HB_STOPPED


NMT = NmtState

# SDO abort codes (CiA 301 table 22) used here.
ABORT_VALUE_RANGE: Final = 0x0609_0030
ABORT_VALUE_TOO_HIGH: Final = 0x0609_0031
ABORT_VALUE_TOO_LOW: Final = 0x0609_0032
ABORT_CANNOT_MAP: Final = 0x0604_0041
ABORT_MAP_TOO_LONG: Final = 0x0604_0042
ABORT_PARAM_INCOMPATIBLE: Final = 0x0604_0043
ABORT_STATE: Final = 0x0800_0022  # data cannot be transferred in the present device state
ABORT_COMMAND_SPECIFIER: Final = 0x0504_0001  # client/server command specifier not valid or unknown
# SDO client command specifiers (CiA 301 7.2.4.3, bits 5-7 of byte 0) of block transfers.
SDO_CCS_BLOCK_UPLOAD: Final = 5
SDO_CCS_BLOCK_DOWNLOAD: Final = 6
SDO_ABORT_COMMAND: Final = 0x80

# Live process values that PDOs map and SDO reads answer: slot numbers into `_live`.
L_STATUSWORD, L_POSITION, L_VELOCITY, L_TORQUE_ACTUAL, L_MODE_DISPLAY = 0, 1, 2, 3, 4
L_ERROR_CODE, L_ERROR_REGISTER, L_CONTROLWORD, L_TARGET_TORQUE, L_MODE = 5, 6, 7, 8, 9
LIVE_SLOTS: Final = {
    obj.STATUSWORD: L_STATUSWORD,
    obj.POSITION_ACTUAL_VALUE: L_POSITION,
    obj.VELOCITY_ACTUAL_VALUE: L_VELOCITY,
    obj.TORQUE_ACTUAL_VALUE: L_TORQUE_ACTUAL,
    obj.MODES_OF_OPERATION_DISPLAY: L_MODE_DISPLAY,
    obj.ERROR_CODE: L_ERROR_CODE,
    obj.ERROR_REGISTER: L_ERROR_REGISTER,
    obj.CONTROLWORD: L_CONTROLWORD,
    obj.TARGET_TORQUE: L_TARGET_TORQUE,
    obj.MODES_OF_OPERATION: L_MODE,
}
# What an RPDO may write (the drive's inputs).
RX_SLOTS: Final = frozenset((L_CONTROLWORD, L_TARGET_TORQUE, L_MODE))
STRUCT_CODES: Final = {2: "b", 3: "h", 4: "i", 5: "B", 6: "H", 7: "I"}  # CiA 301 data types
DUMMY_BITS: Final = {0x0002: 8, 0x0003: 16, 0x0004: 32, 0x0005: 8, 0x0006: 16, 0x0007: 32}
MAX_PDOS, MAX_MAP_ENTRIES = 4, 4  # PDOs per direction (as many of 1-4 as the EDS has)
SUPPORTED_MODES: Final = (0, obj.MODE_CYCLIC_SYNC_TORQUE)
# The values the drive's logic works with when its EDS lacks an object (or gives it no
# default): what a drive without the object does. An absent object is not answered by SDO
# (abort 0x06020000, as a real drive answers); these are only the drive's inner values.
ABSENT_VALUES: Final = {
    (obj.COB_ID_SYNC, 0): obj.SYNC_COB_ID,
    (obj.SYNC_COUNTER_OVERFLOW, 0): 0,
    (obj.MAX_TORQUE, 0): 1000,
    (obj.RATED_TORQUE, 0): 10_000,
    (obj.POSITION_ENCODER_RESOLUTION, 1): 2**20,
    (obj.POSITION_ENCODER_RESOLUTION, 2): 1,
    (obj.QUICK_STOP_OPTION_CODE, 0): 2,
    (obj.ABORT_CONNECTION_OPTION_CODE, 0): obj.ABORT_CONNECTION_FAULT,
}
TORQUE_STATES: Final = frozenset((S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE))
RPDO_TRANS_OK: Final = frozenset((*range(0, 241), 254, 255))
TPDO_TRANS_OK: Final = frozenset((*range(0, 241), 254, 255))
COB_ID_FRAME_29BIT: Final = 1 << 29
COB_ID_SYNC_GENERATE: Final = 1 << 30
# (from, to) -> transition number of the standard, for `DriveStats.transitions`: the
# commanded transitions and those the drive takes by itself (1, 14). Transition 13 (fault
# detected) starts from any state, so it is the number of every way into Fault reaction active.
TRANSITION_NUMBERS: Final = {pair: num for pair, (_, num) in cia402.TRANSITIONS.items()} | {
    (state, nxt): num for state, (nxt, num) in cia402.AUTOMATIC_TRANSITIONS.items()
}
TRANSITION_FAULT_DETECTED: Final = 13
# 0x6007 (CiA 402 abort connection option code) -> the command the drive gives itself when
# it loses its master (None: the fault signal, i.e. Fault reaction active then Fault);
# the transition it leads to is the state machine's (`cia402.DRIVE_REACTIONS`).
ABORT_CONNECTION_REACTIONS: Final[dict[int, cia402.Command | None]] = {
    obj.ABORT_CONNECTION_FAULT: None,
    obj.ABORT_CONNECTION_DISABLE_VOLTAGE: cia402.Command.DISABLE_VOLTAGE,
    obj.ABORT_CONNECTION_QUICK_STOP: cia402.Command.QUICK_STOP,
}
ABORT_CONNECTION_CODES: Final = frozenset((obj.ABORT_CONNECTION_NO_ACTION, *ABORT_CONNECTION_REACTIONS))
# 0x6007 when the EDS given has no such object: the fault signal (what the shipped EDS says).
ABORT_CONNECTION_DEFAULT: Final = obj.ABORT_CONNECTION_FAULT
# The power states where the drive reports "voltage enabled" (statusword bit 4).
VOLTAGE_STATES: Final = frozenset(
    (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE)
)


def error_register_bits(error_code: int) -> int:
    """0x1001 bits for an EMCY error code (CiA 301 7.5.2.2): generic plus the class bit."""
    bits = 0x01
    top = error_code & 0xF000
    if top == 0x2000:
        bits |= 1 << 1  # current
    elif top == 0x3000:
        bits |= 1 << 2  # voltage
    elif top == 0x4000:
        bits |= 1 << 3  # temperature
    elif top == 0x8000:
        # 0x81xx communication, 0x82xx protocol (PDO length, RPDO timeout), 0x87xx sync
        bits |= (1 << 4) if error_code & 0xFF00 in (0x8100, 0x8200, 0x8700) else (1 << 5)
    elif top == 0xF000:
        bits |= 1 << 7  # manufacturer specific (0xFF01 position limit)
    return bits


def sdo_abort_frame(index: int, subindex: int, code: int) -> bytes:
    """An SDO abort transfer frame (CiA 301 7.2.4.3.17): cs 0x80, multiplexer, abort code."""
    return struct.pack("<BHBI", SDO_ABORT_COMMAND, index, subindex, code)


def _clamp(v: int, lo: int, hi: int) -> int:
    return lo if v < lo else hi if v > hi else v


def _sdo_abort(code: int):
    from canopen.sdo import SdoAbortedError

    return SdoAbortedError(code)


@dataclass
class DriveStats:
    """Counters of one drive; plain ints so that the hot path only adds."""

    syncs: int = 0
    syncs_ignored: int = 0  # SYNC in a state that does not consume it (stopped, initialising)
    syncs_missed: int = 0  # from the SYNC counter
    sync_counter_errors: int = 0  # counter outside 1..overflow
    rpdos: int = 0
    rpdos_ignored: int = 0  # RPDO while not operational
    rpdo_length_errors: int = 0
    tpdos: int = 0
    emcys: int = 0
    heartbeats: int = 0
    heartbeats_consumed: int = 0  # heartbeats received from a monitored producer
    heartbeat_losses: int = 0  # a monitored producer's heartbeat missing past its time
    sdo_requests: int = 0
    sdo_malformed: int = 0
    sdo_errors: int = 0  # exceptions inside the SDO server (answered with an abort)
    sdo_block_refused: int = 0  # block upload/download requests (answered with an abort)
    nmt_commands: int = 0
    nmt_malformed: int = 0
    nmt_unknown: int = 0
    faults: int = 0
    pdo_compile_errors: int = 0
    transitions: dict[int, int] = field(default_factory=dict)  # CiA 402 transition number -> count


class _Rpdo:
    __slots__ = (
        "cob_id", "i_cw", "i_mode", "i_target", "maps_torque", "n", "size", "slots", "st", "synchronous",
    )  # fmt: skip

    def __init__(self, n: int, cob_id: int, synchronous: bool, st: struct.Struct, slots: tuple[int, ...]):
        self.n = n
        self.cob_id = cob_id
        self.synchronous = synchronous
        self.st = st
        self.size = st.size
        self.slots = slots
        self.maps_torque = L_TARGET_TORQUE in slots
        # Where the latched values are in the unpacked tuple (-1: not mapped); an object
        # mapped twice takes its last value, as a walk over the slots would.
        self.i_target = _last_index(slots, L_TARGET_TORQUE)
        self.i_cw = _last_index(slots, L_CONTROLWORD)
        self.i_mode = max(
            (i for i, slot in enumerate(slots) if slot not in (L_TARGET_TORQUE, L_CONTROLWORD)), default=-1
        )


def _last_index(slots: tuple[int, ...], slot: int) -> int:
    return max((i for i, s in enumerate(slots) if s == slot), default=-1)


class _Tpdo:
    __slots__ = (
        "cob_id",
        "event_driven",
        "event_s",
        "get",
        "inhibit_s",
        "last_data",
        "last_sent",
        "n",
        "pending",
        "st",
        "sync_count",
        "synchronous",
        "timer",
        "trans_type",
    )

    def __init__(
        self,
        n: int,
        cob_id: int,
        trans_type: int,
        inhibit_s: float,
        event_s: float,
        st: struct.Struct,
        slots: tuple[int, ...],
    ):
        self.n = n
        self.cob_id = cob_id
        self.trans_type = trans_type
        self.synchronous = trans_type <= 240
        self.event_driven = trans_type >= 254
        self.inhibit_s = inhibit_s
        self.event_s = event_s
        self.st = st
        # `get(live)` -> the mapped values as a tuple, for `st.pack(*...)`; itemgetter of one
        # item would give the item itself.
        if len(slots) == 1:
            s0 = slots[0]
            self.get = lambda live: (live[s0],)
        elif slots:
            self.get = operator.itemgetter(*slots)
        else:
            self.get = lambda live: ()
        self.last_data: bytes | None = None
        self.last_sent = -math.inf
        self.sync_count = 0
        self.timer: list[Any] | None = None
        self.pending: list[Any] | None = None  # a send deferred by the inhibit time


class _Consumer:
    """One monitored producer of 0x1016: its time, its last heartbeat, the watchdog timer."""

    __slots__ = ("last", "lost", "node", "timeout_s", "timer")

    def __init__(self, node: int, timeout_s: float) -> None:
        self.node = node
        self.timeout_s = timeout_s
        self.lost = False  # timed out, no heartbeat since
        self.last: float | None = None  # None: no heartbeat since written, not monitored yet
        self.timer: list[Any] | None = None


class _IgnoredHeartbeatTask:
    """What the library's NMT slave gets when it starts its heartbeat (on a 0x1017 write):
    a task that sends nothing. The drive sends its heartbeat from its own `Scheduler`, on
    the emulator's clock, with the NMT state it keeps itself."""

    __slots__ = ()

    def stop(self) -> None:
        pass

    def update(self, data: bytes) -> None:
        pass


_IGNORED_HEARTBEAT_TASK: Final = _IgnoredHeartbeatTask()


def _network_for(drive: EmulatedDrive):
    """A canopen `Network` whose `send_message` goes through the drive's transmit path
    (the library's way to run on another backend: override the sending, call the
    receivers). It is never connected: the emulator's own loop feeds the SDO server.

    `send_periodic` (python-can periodic tasks) has no place here: the heartbeat the
    library's NMT slave asks for is answered with a task that sends nothing (the drive keeps
    its own heartbeat timer), any other periodic frame is refused."""
    import canopen

    heartbeat_cob = obj.HEARTBEAT_BASE + drive.node_id

    class _DriveNetwork(canopen.Network):
        def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
            drive._transmit(drive.node_id, can_id, bytes(data), drive._now)

        def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False):
            if can_id == heartbeat_cob and not remote:
                return _IGNORED_HEARTBEAT_TASK
            raise RuntimeError(
                f"periodic frame 0x{can_id:03X} refused: the emulated drive keeps its own timers"
            )

    return _DriveNetwork(None)


class EmulatedDrive:
    """One CiA 402 drive. See the module docstring for the behaviour.

    `transmit(node_id, can_id, data, now)` sends a frame; `scheduler` holds the timers;
    `lockstep` selects the wall-clock SYNC-loss timeout (see `DriveOptions`);
    `period_us` is the power-on 0x1006. `on_torque_change(now)` is called just before the
    applied torque changes outside a SYNC (the emulator integrates the plant up to `now`
    first in realtime).
    """

    def __init__(
        self,
        node_id: int,
        *,
        transmit: Transmit,
        scheduler: Scheduler,
        options: DriveOptions | None = None,
        lockstep: bool = True,
        period_us: int = 1000,
        eds_path: str | Path | None = None,
        on_torque_change: Callable[[float], None] | None = None,
        od_values: dict[tuple[int, int], int] | None = None,
    ) -> None:
        if isinstance(node_id, bool) or not isinstance(node_id, int):
            raise DriveError(f"node id must be an integer, got {node_id!r}")
        if not obj.NODE_ID_MIN <= node_id <= obj.NODE_ID_MAX:
            raise DriveError(f"node id {node_id} outside {obj.NODE_ID_MIN}..{obj.NODE_ID_MAX}")
        if not 0 <= period_us <= 0xFFFF_FFFF:
            raise DriveError(f"period_us {period_us} does not fit 0x1006 (UNSIGNED32)")
        import canopen

        self.node_id = node_id
        self.options = options or DriveOptions()
        self.lockstep = lockstep
        self._power_on_period_us = int(period_us)
        self._transmit = transmit
        self._sched = scheduler
        self.on_torque_change = on_torque_change
        self.on_table_change: Callable[[EmulatedDrive], None] | None = None
        self._now = 0.0
        try:
            od = load_od(node_id, eds_path)
        except Exception as exc:  # canopen raises a variety of errors for a bad file
            raise DriveError(f"cannot read the EDS {eds_path}: {exc}") from exc
        self._node = canopen.LocalNode(node_id, od)
        self._od = od
        # What the EDS gives this drive: its PDOs (1-4 of each that it has), its dummy objects
        # (DummyUsage), its supported modes (0x6502's default; the emulator's own, cyclic
        # synchronous torque, where the EDS leaves it open).
        self._n_rpdo = sum(
            1 for n in range(MAX_PDOS) if obj.RPDO_COMM_BASE + n in od and obj.RPDO_MAP_BASE + n in od
        )
        self._n_tpdo = sum(
            1 for n in range(MAX_PDOS) if obj.TPDO_COMM_BASE + n in od and obj.TPDO_MAP_BASE + n in od
        )
        self._od_values = dict(od_values or {})
        for (index, sub), value in self._od_values.items():
            try:
                var = od.get_variable(index, sub)
                if var is None:
                    raise KeyError(index)
                var.encode_raw(value)
            except Exception as exc:
                raise DriveError(
                    f"node {node_id}: od value 0x{index:04X}:{sub:02X} = {value}: "
                    + ("not an object of the EDS" if isinstance(exc, KeyError) else f"{exc}")
                ) from None
        # Objects a vendor's EDS leaves without a value that a real drive answers from its
        # firmware: the identity from [DeviceInfo], the name; answered only if the EDS has them.
        info = od.device_information
        self._firmware_values: dict[tuple[int, int], Any] = {}
        for key, value in (
            ((obj.DEVICE_TYPE, 0), obj.DEVICE_PROFILE_402),
            ((obj.IDENTITY, obj.IDENTITY_VENDOR_ID), info.vendor_number or 0),
            ((obj.IDENTITY, obj.IDENTITY_PRODUCT_CODE), info.product_number or 0),
            ((obj.IDENTITY, obj.IDENTITY_REVISION), info.revision_number or 0),
            ((obj.IDENTITY, obj.IDENTITY_SERIAL), node_id),
            ((obj.MANUFACTURER_DEVICE_NAME, 0), info.product_name or "emulated drive"),
        ):
            var = od.get_variable(*key)
            if var is not None and var.value is None and var.default is None:
                self._firmware_values[key] = value
        mask = self._od_values.get((obj.SUPPORTED_DRIVE_MODES, 0))
        if mask is None and obj.SUPPORTED_DRIVE_MODES in od:
            mask = od[obj.SUPPORTED_DRIVE_MODES].value or od[obj.SUPPORTED_DRIVE_MODES].default or None
        self.supported_modes_mask = obj.SUPPORTED_MODE_CST_BIT if mask is None else int(mask)
        self.supported_modes = (
            (0, obj.MODE_CYCLIC_SYNC_TORQUE)
            if self.supported_modes_mask & obj.SUPPORTED_MODE_CST_BIT
            else (0,)
        )
        # The library's NMT slave, a write callback of its own, starts a heartbeat task on a
        # 0x1017 write: `_network_for`'s `send_periodic` answers it with one that sends nothing.
        self._node.add_read_callback(self._on_sdo_read)
        self._sdo_writers = self._make_sdo_writers()
        self._node.add_write_callback(self._on_sdo_write)
        self._network = _network_for(self)
        self._network.add_node(self._node)
        self.stats = DriveStats()
        self._sdo_rx = obj.SDO_RX_BASE + node_id
        self._hb_cob = obj.HEARTBEAT_BASE + node_id
        self.nmt_state = NMT.INITIALISING
        self._in_sync = False
        self._event_tpdos: list[_Tpdo] = []
        # Set by an emulator that models a current loop: it then reports 0x6077 itself.
        self.motor_torque_lagged = False
        self._reset_communication_values()
        self._reset_application()

    # ---------------------------------------------------------------- public view
    @property
    def statusword(self) -> int:
        return self._live[L_STATUSWORD]

    @property
    def controlword(self) -> int:
        return self._live[L_CONTROLWORD]

    @property
    def mode_display(self) -> int:
        return self._live[L_MODE_DISPLAY]

    @property
    def error_code(self) -> int:
        return self._live[L_ERROR_CODE]

    @property
    def error_register(self) -> int:
        return self._live[L_ERROR_REGISTER]

    @property
    def error_history(self) -> list[int]:
        """0x1003 entries, newest first."""
        return list(self._history)

    @property
    def target_torque_permille(self) -> int:
        return self._live[L_TARGET_TORQUE]

    @property
    def torque_actual_permille(self) -> int:
        return self._live[L_TORQUE_ACTUAL]

    def report_torque_actual(self, tau_nm: float) -> None:
        """0x6077 from the motor's torque [N m] (the plant's current-loop state), for an
        emulator that models a current loop of finite bandwidth: real drives report what
        the motor produces, which lags the command."""
        pm = round(tau_nm / self._nm_per_pm) if self._nm_per_pm else 0
        self._live[L_TORQUE_ACTUAL] = max(-INT16_MAX - 1, min(INT16_MAX, pm))

    @property
    def position_counts(self) -> int:
        return self._live[L_POSITION]

    @property
    def velocity_counts_s(self) -> int:
        return self._live[L_VELOCITY]

    @property
    def scaling(self) -> Scaling:
        """Counts and per mille <-> SI from 0x608F and 0x6076 as they are now."""
        return self._scaling

    def _rescale(self) -> None:
        """The hot path's factors, from `drivers.units.Scaling` (the one place of the
        formulas) built on 0x608F and 0x6076."""
        # A drive whose EDS says 0x6076 = 0 (a vendor's file before commissioning) has no torque
        # unit: it applies none (and a master refuses it at bring-up).
        sc = Scaling(counts_per_rev=max(1, self._counts_per_rev), rated_torque_mnm=max(1, self._rated_mnm))
        self._scaling = sc
        self._rad_per_count = sc.rad_per_count
        self.counts_per_rad = 1.0 / sc.rad_per_count
        self._nm_per_pm = sc.nm_per_permille if self._rated_mnm > 0 else 0.0
        self.tau_applied_nm = self._applied_pm * self._nm_per_pm

    @property
    def period_us(self) -> int:
        """0x1006 communication cycle period [us] (0 = not used)."""
        return self._period_us

    @property
    def sync_overflow(self) -> int:
        return self._sync_overflow

    @property
    def sync_cob_id(self) -> int:
        return self._sync_cob

    @property
    def local_node(self):
        """The canopen `LocalNode` (object dictionary and SDO server)."""
        return self._node

    def rx_table(self) -> dict[int, Handler]:
        """COB-ID -> handler for the frames this drive consumes now (SYNC is the emulator's:
        it integrates the plant first, then calls `on_sync`)."""
        table: dict[int, Handler] = {obj.NMT_COB_ID: self.on_nmt, self._sdo_rx: self.on_sdo}
        if self.nmt_state != NMT.INITIALISING:
            for node in self._consumers:
                table[obj.HEARTBEAT_BASE + node] = functools.partial(self.on_heartbeat, node)
        if self.nmt_state == NMT.OPERATIONAL:
            by_cob: dict[int, list[_Rpdo]] = {}
            for r in self._rpdos:
                by_cob.setdefault(r.cob_id, []).append(r)
            for cob, rpdos in by_cob.items():
                if cob in table:
                    log.warning("node %d: RPDO COB-ID 0x%03X is NMT/SDO: ignored", self.node_id, cob)
                    continue
                table[cob] = self._rpdo_handler(rpdos)
        return table

    def tx_cob_ids(self) -> set[int]:
        """COB-IDs this drive sends (to recognise our own frames echoed by a transport)."""
        ids = {obj.SDO_TX_BASE + self.node_id, self._hb_cob, self._emcy_cob & 0x7FF}
        ids.update(t.cob_id for t in self._tpdos)
        return ids

    def set_sample(self, pos_counts: int, vel_counts_s: int) -> None:
        """Position and velocity the drive measures (the emulator writes them before a SYNC)."""
        live = self._live
        live[L_POSITION] = _clamp(pos_counts, INT32_MIN, INT32_MAX)
        live[L_VELOCITY] = _clamp(vel_counts_s, INT32_MIN, INT32_MAX)

    @property
    def rad_per_count(self) -> float:
        return self._rad_per_count

    @property
    def nm_per_permille(self) -> float:
        return self._nm_per_pm

    # ---------------------------------------------------------------- lifecycle
    def power_on(self, now: float) -> None:
        """Boot: Not ready to switch on -> Switch on disabled (transition 1), boot-up frame,
        pre-operational, heartbeat."""
        self._now = now
        self._boot(now)

    def shutdown(self) -> None:
        """Cancel every timer (the emulator is stopping)."""
        self._cancel_timers()
        self.nmt_state = NMT.INITIALISING

    def inject_fault(self, error_code: int, now: float, info: bytes = b"") -> None:
        """Raise a drive fault with this EMCY code (fault injection, tests)."""
        if not 0 < error_code <= 0xFFFF:
            raise DriveError(f"EMCY error code must be 0x0001..0xFFFF, got {error_code!r}")
        self._now = now
        self._fault(error_code, now, info)

    # ---------------------------------------------------------------- handlers
    def on_nmt(self, data: bytes, now: float) -> None:
        if len(data) != 2:
            self.stats.nmt_malformed += 1
            return
        cs, node = data[0], data[1]
        if node != 0 and node != self.node_id:
            return
        self._now = now
        self.stats.nmt_commands += 1
        st = self.nmt_state
        if cs == obj.NMT_START:
            if st in (NMT.PRE_OPERATIONAL, NMT.STOPPED):
                self._enter_nmt(NMT.OPERATIONAL, now)
        elif cs == obj.NMT_STOP:
            if st != NMT.INITIALISING:
                self._enter_nmt(NMT.STOPPED, now)
        elif cs == obj.NMT_ENTER_PRE_OPERATIONAL:
            if st in (NMT.OPERATIONAL, NMT.STOPPED):
                self._enter_nmt(NMT.PRE_OPERATIONAL, now)
        elif cs == obj.NMT_RESET_NODE:
            self._reset_node(now)
        elif cs == obj.NMT_RESET_COMMUNICATION:
            self._reset_comm(now)
        else:
            self.stats.nmt_unknown += 1

    def on_sdo(self, data: bytes, now: float) -> None:
        if self.nmt_state not in (NMT.PRE_OPERATIONAL, NMT.OPERATIONAL):
            return
        if len(data) != 8:  # CiA 301: SDO frames always carry 8 bytes
            self.stats.sdo_malformed += 1
            return
        self._now = now
        self.stats.sdo_requests += 1
        if data[0] >> 5 in (SDO_CCS_BLOCK_UPLOAD, SDO_CCS_BLOCK_DOWNLOAD):
            # Block transfer is not supported (the EDS says so): abort as CiA 301 7.2.4.3.17
            # wants for an unknown command specifier. canopen's LocalNode would answer a block
            # upload with a normal segmented upload, which no block client expects. Only the
            # initiate request carries the multiplexer (its cs: bits 0-1 = 0 in an upload,
            # bit 0 = 0 in a download, where bit 1 is the size flag).
            ccs = data[0] >> 5
            initiate = data[0] & (0x03 if ccs == SDO_CCS_BLOCK_UPLOAD else 0x01) == 0
            index, sub = struct.unpack_from("<HB", data, 1) if initiate else (0, 0)
            self.stats.sdo_block_refused += 1
            self._transmit(
                self.node_id,
                obj.SDO_TX_BASE + self.node_id,
                sdo_abort_frame(index, sub, ABORT_COMMAND_SPECIFIER),
                now,
            )
            return
        try:
            self._node.sdo.on_request(self._sdo_rx, bytearray(data), now)
        except Exception:  # the library's own error path can fail on odd requests
            self.stats.sdo_errors += 1
            log.debug("node %d: SDO server error", self.node_id, exc_info=True)
        if self._pdo_dirty and self.nmt_state == NMT.OPERATIONAL:
            self._compile_pdos()

    def on_heartbeat(self, producer: int, data: bytes, now: float) -> None:
        """A heartbeat (or boot-up) frame of a producer that 0x1016 monitors."""
        c = self._consumers.get(producer)
        if c is None or len(data) != 1:
            return
        self.stats.heartbeats_consumed += 1
        c.last = now
        if c.lost:
            c.lost = False
            self._heartbeat_back(now)
        if c.timer is None:
            c.timer = self._sched.call_at(now + c.timeout_s, self._consumer_watchdog, c)

    def _consumer_watchdog(self, now: float, c: _Consumer) -> None:
        c.timer = None
        if self._consumers.get(c.node) is not c or c.last is None:
            return  # the entry was rewritten, or not monitored any more
        due = c.last + c.timeout_s
        if now < due * (1.0 - 1e-12):
            c.timer = self._sched.call_at(due, self._consumer_watchdog, c)
            return
        c.last = None  # lost: monitoring resumes at the producer's next heartbeat
        c.lost = True
        self._now = now
        self._heartbeat_lost(c.node, now)

    def _heartbeat_lost(self, producer: int, now: float) -> None:
        """EMCY 0x8130, then the 0x6007 reaction, taken through the state machine tables."""
        self.stats.heartbeat_losses += 1
        info = bytes((producer,))
        code = self._abort_connection_code
        if code in ABORT_CONNECTION_REACTIONS and ABORT_CONNECTION_REACTIONS[code] is None:
            self._fault(obj.EMCY_HEARTBEAT_ERROR, now, info)  # sends the EMCY itself
            return
        self._record_error(obj.EMCY_HEARTBEAT_ERROR)
        self._send_emcy(obj.EMCY_HEARTBEAT_ERROR, self._live[L_ERROR_REGISTER], info, now)
        log.info("node %d: heartbeat of node %d lost (0x6007 = %d)", self.node_id, producer, code)
        command = ABORT_CONNECTION_REACTIONS.get(code)
        if command is None:
            return
        nxt = cia402.DRIVE_REACTIONS.get((self.state, command))
        if nxt is not None:
            self._transition(nxt, now)
        # The drive commanded itself: the master's controlword, still the same level, is not
        # taken again (it would re-enable from Quick stop active); a new one is.
        self._cw_evaluated = self._live[L_CONTROLWORD]
        self._state_evaluated = self.state

    def _heartbeat_back(self, now: float) -> None:
        """The producer beats again: a heartbeat error that is not a fault (0x6007 = 0, 2, 3)
        is over once no monitored producer is lost; 0x603F, 0x1001 cleared and the error
        reset EMCY sent (CiA 301 7.2.7.1). A Fault stays until the master resets it."""
        if self.state in (S.FAULT, S.FAULT_REACTION_ACTIVE) or any(c.lost for c in self._consumers.values()):
            return
        live = self._live
        if live[L_ERROR_CODE] != obj.EMCY_HEARTBEAT_ERROR:
            return
        self._now = now
        live[L_ERROR_CODE] = 0
        live[L_ERROR_REGISTER] = 0
        self._send_emcy(obj.EMCY_NO_ERROR, 0, b"", now)

    def _rpdo_handler(self, rpdos: list[_Rpdo]) -> Handler:
        if len(rpdos) == 1:
            return functools.partial(self._on_rpdo, rpdos[0])

        def handler(data: bytes, now: float) -> None:
            for r in rpdos:
                self._on_rpdo(r, data, now)

        return handler

    def _on_rpdo(self, r: _Rpdo, data: bytes, now: float) -> None:
        if self.nmt_state != NMT.OPERATIONAL:
            self.stats.rpdos_ignored += 1
            return
        if len(data) != r.size:
            self.stats.rpdo_length_errors += 1
            return
        self.stats.rpdos += 1
        values = r.st.unpack(data)
        if r.maps_torque:
            self._torque_rx = True
        if r.synchronous:
            if r.i_target >= 0:
                self._pending_target = values[r.i_target]
            if r.i_cw >= 0:
                self._pending_cw = values[r.i_cw]
            if r.i_mode >= 0:
                self._pending_mode = values[r.i_mode]
            return
        self._now = now
        # Event RPDO: actuated at once, mode, then torque, then controlword.
        for slot, v in sorted(zip(r.slots, values, strict=True), key=lambda sv: -sv[0]):
            self._apply_input(slot, v, now)

    def on_sync(self, data: bytes, now: float) -> None:
        """SYNC: the sample set by `set_sample` is t_k. Check the watchdogs for the period
        just ended, actuate the latched synchronous RPDO data, set the torque for
        [t_k, t_k+1), send the synchronous TPDOs."""
        nmt = self.nmt_state
        if nmt != NMT.OPERATIONAL and nmt != NMT.PRE_OPERATIONAL:
            self.stats.syncs_ignored += 1
            return
        n = len(data)
        if n > 1:
            self.stats.syncs_ignored += 1
            return
        self._now = now
        self._in_sync = True
        try:
            self._sync_step(data, n, now)
        finally:
            self._in_sync = False

    def _sync_step(self, data: bytes, n: int, now: float) -> None:
        nmt = self.nmt_state
        stats = self.stats
        stats.syncs += 1
        gap = 0
        if n == 1 and self._sync_overflow >= 2:
            counter = data[0]
            if 1 <= counter <= self._sync_overflow:
                last = self._last_counter
                if last is not None:
                    gap = (counter - last - 1) % self._sync_overflow
                self._last_counter = counter
            else:
                stats.sync_counter_errors += 1
        stats.syncs_missed += gap
        self._last_sync_t = now
        live = self._live

        # 1. monitoring of the period just ended
        if self._monitoring:
            if gap >= self.options.sync_timeout_cycles:
                self._fault(obj.EMCY_SYNC_ERROR, now, bytes((min(gap, 255),)))
            elif nmt == NMT.OPERATIONAL and self._rpdo_watch:
                if self._torque_rx:
                    self._rpdo_missed = 0
                else:
                    self._rpdo_missed += 1
                    if self._rpdo_missed >= self.options.rpdo_timeout_cycles:
                        self._fault(obj.EMCY_RPDO_TIMEOUT, now, bytes((min(self._rpdo_missed, 255),)))
        self._torque_rx = False
        state = self.state
        if state in TORQUE_STATES and self._limits_active:
            pos = live[L_POSITION]
            vel = live[L_VELOCITY]
            if (pos > self._pos_max and vel > 0) or (pos < self._pos_min and vel < 0):
                self._fault(obj.EMCY_SOFTWARE_POSITION_LIMIT, now, struct.pack("<i", pos)[:4])

        # 2. actuate the latched synchronous RPDO data (mode, torque, then controlword)
        if self._pending_mode is not None:
            mode, self._pending_mode = self._pending_mode, None
            self._apply_input(L_MODE, mode, now)
        if self._pending_target is not None:
            live[L_TARGET_TORQUE] = self._pending_target
            self._pending_target = None
        cw = self._pending_cw
        if cw is not None:
            self._pending_cw = None
            live[L_CONTROLWORD] = cw
        self._evaluate_controlword(now)

        # 3. torque for the coming period
        if self.state is S.QUICK_STOP_ACTIVE:
            self._quick_stop_step(now)
        self._set_torque(now)

        # 4. synchronous TPDOs
        if nmt == NMT.OPERATIONAL:
            for t in self._sync_tpdos:
                tt = t.trans_type
                if tt == 0:
                    data_out = t.st.pack(*t.get(live))
                    if data_out != t.last_data:
                        self._send_tpdo(t, data_out, now)
                else:
                    t.sync_count += 1 + gap
                    if t.sync_count >= tt:
                        t.sync_count = 0
                        self._send_tpdo(t, t.st.pack(*t.get(live)), now)

    # ---------------------------------------------------------------- state machine
    def _evaluate_controlword(self, now: float) -> None:
        cw = self._live[L_CONTROLWORD]
        state = self.state
        if cw == self._cw_evaluated and state is self._state_evaluated:
            return  # same level in the same state: the tables give the same (no) reaction
        prev = self._cw_evaluated
        self._cw_evaluated = cw
        if state is S.FAULT:
            if cia402.is_fault_reset_edge(prev, cw):
                self._fault_reset(now)
        elif state is not S.FAULT_REACTION_ACTIVE and state is not S.NOT_READY_TO_SWITCH_ON:
            # (the states left by themselves, `cia402.AUTOMATIC_TRANSITIONS`, obey no command)
            command = cia402.decode_command(cw)
            if command is not None:
                nxt = cia402.DRIVE_REACTIONS.get((state, command))
                if nxt is not None:
                    self._transition(nxt, now)
        # One transition per evaluation: after one, (cw, new state) is still to be evaluated.
        self._state_evaluated = state if self.state is state else None

    def _transition(self, nxt: State, now: float) -> None:
        prev = self.state
        if nxt is prev:
            return
        num = TRANSITION_NUMBERS.get(
            (prev, nxt), TRANSITION_FAULT_DETECTED if nxt is S.FAULT_REACTION_ACTIVE else 0
        )
        self.stats.transitions[num] = self.stats.transitions.get(num, 0) + 1
        self.state = nxt
        if nxt is S.OPERATION_ENABLED:
            self._on_enter_oe(now)
        elif prev is S.OPERATION_ENABLED:
            self._monitoring = False
        if nxt is S.QUICK_STOP_ACTIVE:
            self._on_enter_quick_stop(now)
        elif prev is S.QUICK_STOP_ACTIVE:
            Scheduler.cancel(self._qs_timer)
            self._qs_timer = None
        self._set_torque(now)
        self._update_statusword(now)
        if nxt is S.QUICK_STOP_ACTIVE and self._qs_code == 0:
            # 0x605A = 0 "disable drive function": straight on to Switch on disabled (12)
            self._transition(S.SWITCH_ON_DISABLED, now)

    def _on_enter_oe(self, now: float) -> None:
        self._oe_since = now
        self._rpdo_missed = 0
        self._torque_rx = False
        self._update_monitoring(now)

    def _update_monitoring(self, now: float) -> None:
        was = self._monitoring
        self._monitoring = (
            self.state is S.OPERATION_ENABLED and self._live[L_MODE_DISPLAY] == obj.MODE_CYCLIC_SYNC_TORQUE
        )
        if self._monitoring and not was:
            self._oe_since = now
            self._rpdo_missed = 0
            self._arm_sync_watchdog(now)

    def _sync_wall_timeout(self) -> float | None:
        if self.lockstep:
            return self.options.lockstep_sync_timeout_s
        if self._period_us == 0:
            return None  # 0x1006 = 0: the period is not known, only the counter can tell
        return self.options.sync_timeout_cycles * self._period_us * 1e-6

    def _arm_sync_watchdog(self, now: float) -> None:
        Scheduler.cancel(self._sync_wd)
        self._sync_wd = None
        timeout = self._sync_wall_timeout()
        if timeout is not None:
            ref = max(self._last_sync_t, self._oe_since)
            self._sync_wd = self._sched.call_at(ref + timeout, self._sync_watchdog)

    def _sync_watchdog(self, now: float) -> None:
        self._sync_wd = None
        if not self._monitoring:
            return
        timeout = self._sync_wall_timeout()
        if timeout is None:
            return
        ref = max(self._last_sync_t, self._oe_since)
        if now - ref >= timeout * (1.0 - 1e-9):
            self._now = now
            missed = int((now - ref) / (self._period_us * 1e-6)) if self._period_us else 0
            self._fault(obj.EMCY_SYNC_ERROR, now, bytes((min(missed, 255),)))
        else:
            self._sync_wd = self._sched.call_at(ref + timeout, self._sync_watchdog)

    def _on_enter_quick_stop(self, now: float) -> None:
        code = self._qs_code
        self._qs_since = now
        self._brake_pm = self._brake_torque_pm()
        if 1 <= code <= 4:
            self._qs_timer = self._sched.call_at(
                now + self.options.quick_stop_timeout_s, self._quick_stop_done, self._qs_since
            )

    def _quick_stop_done(self, now: float, since: float) -> None:
        if self.state is S.QUICK_STOP_ACTIVE and since == self._qs_since:
            self._now = now
            self._qs_timer = None
            self._transition(S.SWITCH_ON_DISABLED, now)

    def _quick_stop_step(self, now: float) -> None:
        """At a SYNC in Quick stop active: codes 1-4 end at standstill (transition 12),
        otherwise the braking torque follows the sampled speed."""
        qd = self._live[L_VELOCITY] * self._rad_per_count
        if 1 <= self._qs_code <= 4 and abs(qd) < self.options.quick_stop_standstill_rad_s:
            self._transition(S.SWITCH_ON_DISABLED, now)
            return
        self._brake_pm = self._brake_torque_pm()

    def _brake_torque_pm(self) -> int:
        """Velocity damping limited to 0x6072 (half of it on the slow-down ramp, codes 1, 5):
        the torque-mode reading of "stop on the quick stop ramp"."""
        qd = self._live[L_VELOCITY] * self._rad_per_count
        limit_pm = self._max_pm // 2 if self._qs_code in (1, 5) else self._max_pm
        tau_pm = -self.options.quick_stop_damping_nm_s * qd / self._nm_per_pm if self._nm_per_pm else 0.0
        return int(max(-limit_pm, min(limit_pm, tau_pm)))

    def _fault(self, error_code: int, now: float, info: bytes = b"") -> None:
        """Transition 13 (fault reaction: torque off), EMCY, then 14 (Fault)."""
        self.stats.faults += 1
        live = self._live
        self._record_error(error_code)
        self._send_emcy(error_code, live[L_ERROR_REGISTER], info, now)
        if self.state not in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            self._transition(S.FAULT_REACTION_ACTIVE, now)
            nxt, _ = cia402.AUTOMATIC_TRANSITIONS[S.FAULT_REACTION_ACTIVE]
            self._transition(nxt, now)
        self._state_evaluated = None  # a fault reset edge is looked for from now on
        log.info("node %d: fault %s", self.node_id, wire.describe_emcy(error_code, live[L_ERROR_REGISTER]))

    def _record_error(self, error_code: int) -> None:
        """0x603F, the 0x1001 bits and the 0x1003 history (newest first, 8 entries)."""
        live = self._live
        live[L_ERROR_CODE] = error_code
        live[L_ERROR_REGISTER] |= error_register_bits(error_code)
        self._history.insert(0, error_code & 0xFFFF)
        del self._history[8:]

    def _fault_reset(self, now: float) -> None:
        live = self._live
        live[L_ERROR_CODE] = 0
        live[L_ERROR_REGISTER] = 0
        self._transition(S.SWITCH_ON_DISABLED, now)
        self._send_emcy(obj.EMCY_NO_ERROR, 0, b"", now)

    # ---------------------------------------------------------------- inputs and torque
    def _apply_input(self, slot: int, value: int, now: float) -> None:
        live = self._live
        if slot == L_MODE:
            live[L_MODE] = value
            # 0x6061 mirrors 0x6060 for a supported mode; an unsupported one (possible only
            # through a PDO, SDO writes are refused) leaves the drive in "no mode".
            live[L_MODE_DISPLAY] = value if value in self.supported_modes else 0
            self._update_monitoring(now)
            self._set_torque(now)
            self._update_statusword(now)
        elif slot == L_TARGET_TORQUE:
            live[L_TARGET_TORQUE] = value
            self._set_torque(now)
        elif slot == L_CONTROLWORD:
            live[L_CONTROLWORD] = value
            self._evaluate_controlword(now)

    def _set_torque(self, now: float) -> None:
        """The torque applied from now on: target saturated at 0x6072 in Operation enabled
        and mode 10, the braking torque in Quick stop active, else none."""
        state = self.state
        limited = False
        if state is S.OPERATION_ENABLED and self._live[L_MODE_DISPLAY] == obj.MODE_CYCLIC_SYNC_TORQUE:
            t = self._live[L_TARGET_TORQUE]
            m = self._max_pm
            if t > m:
                t, limited = m, True
            elif t < -m:
                t, limited = -m, True
        elif state is S.QUICK_STOP_ACTIVE:
            t = self._brake_pm
        else:
            t = 0
        if t != self._applied_pm:
            if not self._in_sync and self.on_torque_change is not None:
                self.on_torque_change(now)
            self._applied_pm = t
            # 0x6077 is the motor's torque: the command at once, unless the emulator models a
            # current loop of finite bandwidth and reports its lagged torque after each
            # integration (report_torque_actual); a disabled power stage has none at once.
            if not self.motor_torque_lagged or state not in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                self._live[L_TORQUE_ACTUAL] = t
            self.tau_applied_nm = t * self._nm_per_pm
        if limited != self._limited:
            self._limited = limited
            self._update_statusword(now)

    # ---------------------------------------------------------------- statusword, TPDO, EMCY
    def _update_statusword(self, now: float) -> None:
        state = self.state
        sw = cia402.STATUSWORD_OF_STATE[state] | cia402.SW_REMOTE
        if state in VOLTAGE_STATES:
            sw |= cia402.SW_VOLTAGE_ENABLED
        if state is S.OPERATION_ENABLED and self._live[L_MODE_DISPLAY] == obj.MODE_CYCLIC_SYNC_TORQUE:
            sw |= cia402.SW_DRIVE_FOLLOWS_TARGET
        if self._limited:
            sw |= cia402.SW_INTERNAL_LIMIT_ACTIVE
        if sw != self._live[L_STATUSWORD]:
            self._live[L_STATUSWORD] = sw
            self._values_changed(now)

    def _values_changed(self, now: float) -> None:
        """A mapped value changed: event-driven TPDOs go out (inhibit time permitting)."""
        if self.nmt_state != NMT.OPERATIONAL:
            return
        for t in self._event_tpdos:
            data = t.st.pack(*t.get(self._live))
            if data != t.last_data:
                self._send_event_tpdo(t, data, now)

    def _send_event_tpdo(self, t: _Tpdo, data: bytes, now: float) -> None:
        earliest = t.last_sent + t.inhibit_s
        if now < earliest:
            if t.pending is None:
                t.pending = self._sched.call_at(earliest, self._inhibit_elapsed, t)
            return
        self._send_tpdo(t, data, now)

    def _inhibit_elapsed(self, now: float, t: _Tpdo) -> None:
        t.pending = None
        if self.nmt_state == NMT.OPERATIONAL and t in self._event_tpdos:
            self._now = now
            self._send_tpdo(t, t.st.pack(*t.get(self._live)), now)

    def _send_tpdo(self, t: _Tpdo, data: bytes, now: float) -> None:
        t.last_data = data
        t.last_sent = now
        self.stats.tpdos += 1
        self._transmit(self.node_id, t.cob_id, data, now)
        if t.event_driven and t.event_s > 0.0:
            Scheduler.cancel(t.timer)
            t.timer = self._sched.call_at(now + t.event_s, self._event_timer, t)

    def _event_timer(self, now: float, t: _Tpdo) -> None:
        t.timer = None
        if self.nmt_state == NMT.OPERATIONAL and t in self._event_tpdos:
            self._now = now
            self._send_tpdo(t, t.st.pack(*t.get(self._live)), now)

    def _send_emcy(self, code: int, register: int, info: bytes, now: float) -> None:
        if self.nmt_state not in (NMT.PRE_OPERATIONAL, NMT.OPERATIONAL):
            return  # EMCY is not sent in stopped (CiA 301 7.3.2)
        if self._emcy_cob & obj.PDO_COB_ID_INVALID:
            return
        self.stats.emcys += 1
        self._transmit(self.node_id, self._emcy_cob & 0x7FF, wire.build_emcy(code, register, info[:5]), now)

    def _heartbeat(self, now: float) -> None:
        self._hb_timer = None
        if self._hb_ms <= 0:
            return
        if self.nmt_state != NMT.INITIALISING:
            self.stats.heartbeats += 1
            self._transmit(self.node_id, self._hb_cob, bytes((self.nmt_state,)), now)
        self._hb_timer = self._sched.call_at(now + self._hb_ms * 1e-3, self._heartbeat)

    def _restart_heartbeat(self, now: float) -> None:
        Scheduler.cancel(self._hb_timer)
        self._hb_timer = None
        if self._hb_ms > 0 and self.nmt_state != NMT.INITIALISING:
            self._hb_timer = self._sched.call_at(now + self._hb_ms * 1e-3, self._heartbeat)

    # ---------------------------------------------------------------- NMT
    def _enter_nmt(self, new: int, now: float) -> None:
        old = self.nmt_state
        if new == old:
            return
        if old == NMT.OPERATIONAL and self.state in TORQUE_STATES:
            # The drive holds torque and loses its PDOs: communication fault (the reaction
            # of the CiA 402 abort connection option "fault"), EMCY sent before leaving.
            self._fault(obj.EMCY_COMMUNICATION, now)
        self.nmt_state = new
        if new == NMT.OPERATIONAL:
            self._compile_pdos()
            for t in self._event_tpdos:  # event TPDOs go out on entering operational
                self._send_tpdo(t, t.st.pack(*t.get(self._live)), now)
        else:
            self._stop_tpdo_timers()
            self._pending_cw = self._pending_target = self._pending_mode = None
            if old == NMT.OPERATIONAL:
                self._notify_table()

    def _boot(self, now: float) -> None:
        self.nmt_state = NMT.INITIALISING
        self._transmit(self.node_id, self._hb_cob, bytes((obj.HB_BOOTUP,)), now)
        self.nmt_state = NMT.PRE_OPERATIONAL
        self._restart_heartbeat(now)
        self._notify_table()

    def _reset_node(self, now: float) -> None:
        if self.state in TORQUE_STATES and self.on_torque_change is not None:
            self.on_torque_change(now)
        self.nmt_state = NMT.INITIALISING
        self._cancel_timers()
        self._node.data_store.clear()
        self._reset_application()
        self._reset_communication_values()
        self._boot(now)

    def _reset_comm(self, now: float) -> None:
        if self.nmt_state == NMT.OPERATIONAL and self.state in TORQUE_STATES:
            self._fault(obj.EMCY_COMMUNICATION, now)
        self.nmt_state = NMT.INITIALISING
        self._cancel_timers()
        for index in [i for i in self._node.data_store if 0x1000 <= i <= 0x1FFF]:
            del self._node.data_store[index]
        self._reset_communication_values()
        if self._monitoring:
            self._arm_sync_watchdog(now)
        self._boot(now)

    def _cancel_timers(self) -> None:
        for name in ("_hb_timer", "_sync_wd", "_qs_timer"):
            Scheduler.cancel(getattr(self, name, None))
            setattr(self, name, None)
        for c in getattr(self, "_consumers", {}).values():
            Scheduler.cancel(c.timer)
            c.timer = None
            c.last = None
        self._stop_tpdo_timers()

    def _stop_tpdo_timers(self) -> None:
        for t in getattr(self, "_tpdos", ()):
            Scheduler.cancel(t.timer)
            Scheduler.cancel(t.pending)
            t.timer = t.pending = None

    def _notify_table(self) -> None:
        if self.on_table_change is not None:
            self.on_table_change(self)

    def _reset_application(self) -> None:
        """Power-on values of the application: state machine, process values, errors."""
        self._live = [0] * 10
        self._history: list[int] = []
        self.state = S.NOT_READY_TO_SWITCH_ON
        self._state_evaluated: State | None = None
        self._cw_evaluated = 0
        self._pending_cw: int | None = None
        self._pending_target: int | None = None
        self._pending_mode: int | None = None
        self._limited = False
        self._brake_pm = 0
        self._applied_pm = 0  # the torque command applied now [per mille], 0x6071 limited
        self.tau_applied_nm = 0.0
        self._monitoring = False
        self._oe_since = -math.inf
        self._qs_since = -math.inf
        self._qs_timer: list[Any] | None = None
        self._sync_wd: list[Any] | None = None
        self._rpdo_missed = 0
        self._torque_rx = False
        self._store_od_values(communication=False)
        self._read_application_params()
        self._update_statusword(self._now)
        nxt, _ = cia402.AUTOMATIC_TRANSITIONS[S.NOT_READY_TO_SWITCH_ON]  # self-test done
        self._transition(nxt, self._now)

    def _reset_communication_values(self) -> None:
        """Power-on values of the communication area (0x1000-0x1FFF), then its caches."""
        store = self._node.data_store
        store.setdefault(obj.COMMUNICATION_CYCLE_PERIOD, {})[0] = struct.pack("<I", self._power_on_period_us)
        store.setdefault(obj.PRODUCER_HEARTBEAT_TIME, {})[0] = struct.pack("<H", self.options.heartbeat_ms)
        self._store_od_values(communication=True)
        self._hb_timer: list[Any] | None = None
        self._tpdos: list[_Tpdo] = []
        self._sync_tpdos: list[_Tpdo] = []
        self._event_tpdos: list[_Tpdo] = []
        self._rpdos: list[_Rpdo] = []
        self._rpdo_watch = False
        self._pdo_dirty = True
        self._last_counter: int | None = None
        self._last_sync_t = -math.inf
        self._read_comm_params()
        for c in getattr(self, "_consumers", {}).values():
            Scheduler.cancel(c.timer)
        self._consumers: dict[int, _Consumer] = {}
        self._rebuild_consumers()

    # ---------------------------------------------------------------- OD access
    def _value(self, index: int, sub: int = 0) -> int:
        """The value of an object now; `_absent_value` when the EDS lacks it or gives none."""
        from canopen.sdo import SdoAbortedError

        o = self._od.get(index)
        if o is not None and not hasattr(o, "decode_raw"):
            o = o.get(sub) if sub in o else None
        if o is None:
            return self._absent_value(index, sub)
        try:
            return o.decode_raw(self._node.get_data(index, sub))
        except SdoAbortedError:  # in the EDS without a default value
            return self._absent_value(index, sub)

    def _absent_value(self, index: int, sub: int) -> int:
        if index == obj.COMMUNICATION_CYCLE_PERIOD:
            return self._power_on_period_us
        if index == obj.PRODUCER_HEARTBEAT_TIME:
            return self.options.heartbeat_ms
        if index == obj.COB_ID_EMCY:
            return obj.EMCY_BASE + self.node_id
        if index & 0xFE00 in (obj.RPDO_COMM_BASE, obj.TPDO_COMM_BASE) and sub == obj.PDO_COMM_COB_ID:
            return obj.PDO_COB_ID_INVALID
        if (
            index & 0xFE00 in (obj.RPDO_COMM_BASE, obj.TPDO_COMM_BASE)
            and sub == obj.PDO_COMM_TRANSMISSION_TYPE
        ):
            return obj.TRANS_EVENT_PROFILE
        return ABSENT_VALUES.get((index, sub), 0)

    def _store_od_values(self, communication: bool) -> None:
        """The drive's stored parameters (`od_values`) over the EDS defaults, for the
        communication area (0x1000-0x1FFF) or the rest, as a reset restores them."""
        store = self._node.data_store
        for (index, sub), value in self._od_values.items():
            if (0x1000 <= index <= 0x1FFF) == communication:
                store.setdefault(index, {})[sub] = self._od.get_variable(index, sub).encode_raw(value)

    def _read_comm_params(self) -> None:
        self._period_us = self._value(obj.COMMUNICATION_CYCLE_PERIOD)
        self._hb_ms = self._value(obj.PRODUCER_HEARTBEAT_TIME)
        self._sync_overflow = self._value(obj.SYNC_COUNTER_OVERFLOW)
        self._sync_cob = self._value(obj.COB_ID_SYNC) & 0x7FF
        self._emcy_cob = self._value(obj.COB_ID_EMCY)

    def _read_application_params(self) -> None:
        self._max_pm = self._value(obj.MAX_TORQUE)
        self._rated_mnm = self._value(obj.RATED_TORQUE)
        inc = self._value(obj.POSITION_ENCODER_RESOLUTION, 1)
        rev = self._value(obj.POSITION_ENCODER_RESOLUTION, 2)
        self._counts_per_rev = inc // rev
        self._rescale()
        self._pos_min = self._value(obj.SOFTWARE_POSITION_LIMIT, 1)
        self._pos_max = self._value(obj.SOFTWARE_POSITION_LIMIT, 2)
        self._limits_active = self._pos_min < self._pos_max  # min >= max: limits off
        self._qs_code = self._value(obj.QUICK_STOP_OPTION_CODE)
        self._abort_connection_code = self._value(obj.ABORT_CONNECTION_OPTION_CODE)

    def _on_sdo_read(self, index: int, subindex: int, od: Any) -> int | None:
        slot = LIVE_SLOTS.get(index)
        if slot is not None:
            return self._live[slot]
        if index == obj.SUPPORTED_DRIVE_MODES:
            return self.supported_modes_mask
        if (index, subindex) in self._firmware_values and subindex not in self._node.data_store.get(
            index, {}
        ):
            return self._firmware_values[(index, subindex)]
        if index == obj.PREDEFINED_ERROR_FIELD:
            if subindex == 0:
                return len(self._history)
            return self._history[subindex - 1] if subindex <= len(self._history) else 0
        return None

    def _on_sdo_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """Check and apply a write before the library stores it; raise an SDO abort to refuse.
        Objects without a rule in `_sdo_writers` are stored as written."""
        writer = self._sdo_writers.get(index)
        if writer is not None:
            writer(index, subindex, od.decode_raw(data) if od.data_type in STRUCT_CODES else data)

    def _make_sdo_writers(self) -> dict[int, Callable[[int, int, Any], None]]:
        """Object index -> the rule of a write to it, `(index, subindex, value)`."""
        writers: dict[int, Callable[[int, int, Any], None]] = {
            obj.CONTROLWORD: self._write_controlword,
            obj.TARGET_TORQUE: self._write_target_torque,
            obj.MODES_OF_OPERATION: self._write_mode,
            obj.QUICK_STOP_OPTION_CODE: self._write_quick_stop_code,
            obj.MAX_TORQUE: self._write_max_torque,
            obj.RATED_TORQUE: self._write_rated_torque,
            obj.POSITION_ENCODER_RESOLUTION: self._write_encoder_resolution,
            obj.SOFTWARE_POSITION_LIMIT: self._write_position_limit,
            obj.PRODUCER_HEARTBEAT_TIME: self._write_heartbeat_time,
            obj.CONSUMER_HEARTBEAT_TIME: self._write_consumer_heartbeat,
            obj.ABORT_CONNECTION_OPTION_CODE: self._write_abort_connection_code,
            obj.COMMUNICATION_CYCLE_PERIOD: self._write_cycle_period,
            obj.SYNC_COUNTER_OVERFLOW: self._write_sync_overflow,
            obj.COB_ID_SYNC: self._write_sync_cob_id,
            obj.COB_ID_EMCY: self._write_emcy_cob_id,
            obj.PREDEFINED_ERROR_FIELD: self._write_error_history,
        }
        for n in range(MAX_PDOS):
            writers[obj.RPDO_COMM_BASE + n] = functools.partial(self._check_comm_write, rx=True)
            writers[obj.RPDO_MAP_BASE + n] = functools.partial(self._check_map_write, rx=True)
        for n in range(MAX_PDOS):
            writers[obj.TPDO_COMM_BASE + n] = functools.partial(self._check_comm_write, rx=False)
            writers[obj.TPDO_MAP_BASE + n] = functools.partial(self._check_map_write, rx=False)
        return writers

    def _write_controlword(self, index: int, subindex: int, value: int) -> None:
        self._apply_input(L_CONTROLWORD, value, self._now)

    def _write_target_torque(self, index: int, subindex: int, value: int) -> None:
        self._apply_input(L_TARGET_TORQUE, value, self._now)

    def _write_mode(self, index: int, subindex: int, value: int) -> None:
        if value not in self.supported_modes:
            raise _sdo_abort(ABORT_VALUE_RANGE)
        self._apply_input(L_MODE, value, self._now)

    def _write_quick_stop_code(self, index: int, subindex: int, value: int) -> None:
        if not 0 <= value <= 8:
            raise _sdo_abort(ABORT_VALUE_RANGE)
        self._qs_code = value

    def _write_max_torque(self, index: int, subindex: int, value: int) -> None:
        if value > INT16_MAX:
            raise _sdo_abort(ABORT_VALUE_TOO_HIGH)
        self._max_pm = value
        self._set_torque(self._now)

    def _write_rated_torque(self, index: int, subindex: int, value: int) -> None:
        if value == 0:
            raise _sdo_abort(ABORT_VALUE_TOO_LOW)
        if self.on_torque_change is not None and self._applied_pm:
            self.on_torque_change(self._now)  # the torque in N m changes: the plant catches up first
        self._rated_mnm = value
        self._rescale()

    def _write_encoder_resolution(self, index: int, subindex: int, value: int) -> None:
        inc = value if subindex == 1 else self._value(index, 1)
        rev = value if subindex == 2 else self._value(index, 2)
        if inc == 0 or rev == 0:
            raise _sdo_abort(ABORT_VALUE_TOO_LOW)
        if inc % rev:
            raise _sdo_abort(ABORT_PARAM_INCOMPATIBLE)  # Scaling needs whole counts/rev
        self._counts_per_rev = inc // rev
        self._rescale()

    def _write_position_limit(self, index: int, subindex: int, value: int) -> None:
        if subindex == 1:
            self._pos_min = value
        elif subindex == 2:
            self._pos_max = value
        self._limits_active = self._pos_min < self._pos_max

    def _write_heartbeat_time(self, index: int, subindex: int, value: int) -> None:
        self._hb_ms = value
        self._restart_heartbeat(self._now)

    def _write_consumer_heartbeat(self, index: int, subindex: int, value: int) -> None:
        node, ms = (value >> 16) & 0xFF, value & 0xFFFF
        if value >> 24 or (ms and not obj.NODE_ID_MIN <= node <= obj.NODE_ID_MAX):
            raise _sdo_abort(ABORT_VALUE_RANGE)  # bits 24-31 reserved; a real node id
        if ms:
            for k in range(1, self._value(index, 0) + 1):
                other = self._value(index, k)
                if k != subindex and other & 0xFFFF and (other >> 16) & 0xFF == node:
                    # CiA 301 7.5.2.33: one time per producer node
                    raise _sdo_abort(ABORT_PARAM_INCOMPATIBLE)
        self._rebuild_consumers(replace={subindex: value})

    def _write_abort_connection_code(self, index: int, subindex: int, value: int) -> None:
        if value not in ABORT_CONNECTION_CODES:
            raise _sdo_abort(ABORT_VALUE_RANGE)  # manufacturer-specific codes: none here
        self._abort_connection_code = value

    def _rebuild_consumers(self, replace: dict[int, int] | None = None) -> None:
        """The monitored producers from 0x1016 (with `replace`: sub -> value being written,
        not yet stored). A rewritten entry starts afresh: not monitored until a heartbeat."""
        old = getattr(self, "_consumers", {})
        consumers: dict[int, _Consumer] = {}
        entries = {}
        if obj.CONSUMER_HEARTBEAT_TIME not in self._od:  # an EDS without 0x1016
            self._consumers = consumers
            return
        for k in range(1, self._value(obj.CONSUMER_HEARTBEAT_TIME, 0) + 1):
            entries[k] = self._value(obj.CONSUMER_HEARTBEAT_TIME, k)
        changed = set()
        for k, v in (replace or {}).items():
            if entries.get(k) != v:
                changed.add((entries.get(k, 0) >> 16) & 0xFF)
                changed.add((v >> 16) & 0xFF)
            entries[k] = v
        for v in entries.values():
            node, ms = (v >> 16) & 0xFF, v & 0xFFFF
            if not ms:
                continue
            timeout_s = ms * 1e-3
            if self.lockstep:  # wall time says nothing of a lockstep master (see DriveOptions)
                timeout_s = max(timeout_s, self.options.lockstep_heartbeat_timeout_s)
            c = old.get(node)
            if c is None or node in changed or c.timeout_s != timeout_s:
                c = _Consumer(node, timeout_s)
            consumers[node] = c
        for node, c in old.items():
            if consumers.get(node) is not c:
                Scheduler.cancel(c.timer)
                c.timer = None
        self._consumers = consumers
        if replace is not None and set(old) != set(consumers):
            self._notify_table()

    def _write_cycle_period(self, index: int, subindex: int, value: int) -> None:
        self._period_us = value
        if self._monitoring:
            self._arm_sync_watchdog(self._now)

    def _write_sync_overflow(self, index: int, subindex: int, value: int) -> None:
        if value == 1 or value > wire.SYNC_COUNTER_MAX:
            raise _sdo_abort(ABORT_VALUE_RANGE)
        self._sync_overflow = value
        self._last_counter = None

    def _write_sync_cob_id(self, index: int, subindex: int, value: int) -> None:
        if value & (COB_ID_SYNC_GENERATE | COB_ID_FRAME_29BIT) or value & 0x7FF == 0:
            raise _sdo_abort(ABORT_VALUE_RANGE)  # a consumer, 11-bit ids only
        self._sync_cob = value & 0x7FF
        self._notify_table()

    def _write_emcy_cob_id(self, index: int, subindex: int, value: int) -> None:
        if value & COB_ID_FRAME_29BIT:
            raise _sdo_abort(ABORT_VALUE_RANGE)
        self._emcy_cob = value

    def _write_error_history(self, index: int, subindex: int, value: int) -> None:
        if subindex != 0 or value != 0:
            raise _sdo_abort(ABORT_VALUE_RANGE)  # only 0 (clear the history) is allowed
        self._history.clear()

    def _check_comm_write(self, index: int, subindex: int, value: int, *, rx: bool) -> None:
        if subindex == obj.PDO_COMM_COB_ID:
            if value & COB_ID_FRAME_29BIT or (not value & obj.PDO_COB_ID_INVALID and value & 0x7FF == 0):
                raise _sdo_abort(ABORT_VALUE_RANGE)
            current = self._value(index, subindex)
            valid = not value & obj.PDO_COB_ID_INVALID
            if valid and not current & obj.PDO_COB_ID_INVALID and value & 0x7FF != current & 0x7FF:
                # CiA 301 7.5.2.35: the CAN-ID of an existing (valid) PDO must not change;
                # make it invalid first (same code as the mapping rules below).
                raise _sdo_abort(ABORT_VALUE_RANGE)
        elif subindex == obj.PDO_COMM_TRANSMISSION_TYPE and value not in (
            RPDO_TRANS_OK if rx else TPDO_TRANS_OK
        ):
            raise _sdo_abort(ABORT_VALUE_RANGE)
        self._pdo_dirty = True

    def _check_map_write(self, index: int, subindex: int, value: int, *, rx: bool) -> None:
        # CiA 301 7.5.2.36 / 7.5.2.38 (PDO mapping parameter), the re-mapping procedure:
        # 1. make the PDO invalid (COB-ID bit 31 = 1), 2. sub 0 = 0, 3. write the entries,
        # 4. sub 0 = n, 5. make the PDO valid. A write out of that order is a value the
        # object does not accept now: 0x0609_0030 (CiA 301 table 22, "invalid value for
        # parameter (download only)"), the code CANopenNode, a CiA-tested stack, answers
        # too. Not 0x0800_0022: that is about the device state (NMT / application), and the
        # rule is about this PDO's own parameters, which a master can put right by SDO.
        comm = (obj.RPDO_COMM_BASE if rx else obj.TPDO_COMM_BASE) + (index & 0x1FF)
        if not self._value(comm, obj.PDO_COMM_COB_ID) & obj.PDO_COB_ID_INVALID:
            raise _sdo_abort(ABORT_VALUE_RANGE)  # step 1 not done: the PDO is valid
        if subindex == 0:
            if value > MAX_MAP_ENTRIES:
                raise _sdo_abort(ABORT_VALUE_RANGE)
            bits = 0
            for k in range(1, value + 1):
                entry = self._value(index, k)
                self._check_map_entry(entry, rx=rx, allow_empty=False)
                bits += entry & 0xFF
            if bits > 64:
                raise _sdo_abort(ABORT_MAP_TOO_LONG)
        else:
            if self._value(index, 0) != 0:
                raise _sdo_abort(ABORT_VALUE_RANGE)  # step 2 not done: sub 0 is not 0
            self._check_map_entry(value, rx=rx, allow_empty=True)
        self._pdo_dirty = True

    def _check_map_entry(self, entry: int, *, rx: bool, allow_empty: bool) -> None:
        if entry == 0:
            if allow_empty:
                return
            raise _sdo_abort(ABORT_CANNOT_MAP)
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if index in DUMMY_BITS:
            # only the dummies the EDS declares ([DummyUsage]: canopen adds those to the OD)
            if not rx or sub != 0 or bits != DUMMY_BITS[index] or index not in self._od:
                raise _sdo_abort(ABORT_CANNOT_MAP)
            return
        if index not in LIVE_SLOTS or sub != 0 or index not in self._od:
            raise _sdo_abort(ABORT_CANNOT_MAP)
        o = self._od[index]
        if len(o) != bits or not o.pdo_mappable:
            raise _sdo_abort(ABORT_CANNOT_MAP)
        if rx and LIVE_SLOTS[index] not in RX_SLOTS:
            raise _sdo_abort(ABORT_CANNOT_MAP)

    # ---------------------------------------------------------------- PDO compilation
    def _map_struct(self, map_index: int, *, rx: bool) -> tuple[struct.Struct, tuple[int, ...]]:
        fmt = ["<"]
        slots: list[int] = []
        for k in range(1, self._value(map_index, 0) + 1):
            entry = self._value(map_index, k)
            index, bits = entry >> 16, entry & 0xFF
            if index in DUMMY_BITS:
                fmt.append(f"{bits // 8}x")
                continue
            slots.append(LIVE_SLOTS[index])
            fmt.append(STRUCT_CODES[self._od[index].data_type])
        st = struct.Struct("".join(fmt))
        if st.size > 8:
            raise ValueError(f"PDO map 0x{map_index:04X} is {st.size} bytes (8 at most)")
        return st, tuple(slots)

    def _compile_pdos(self) -> None:
        """Turn the PDO parameters into structs (on entering operational, or when the master
        changes them while operational)."""
        self._pdo_dirty = False
        self._stop_tpdo_timers()
        rpdos: list[_Rpdo] = []
        tpdos: list[_Tpdo] = []
        for n in range(self._n_rpdo):
            try:
                cob = self._value(obj.RPDO_COMM_BASE + n, obj.PDO_COMM_COB_ID)
                if cob & obj.PDO_COB_ID_INVALID:
                    continue
                tt = self._value(obj.RPDO_COMM_BASE + n, obj.PDO_COMM_TRANSMISSION_TYPE)
                st, slots = self._map_struct(obj.RPDO_MAP_BASE + n, rx=True)
                if st.size == 0:
                    continue
                rpdos.append(_Rpdo(n, cob & 0x7FF, tt <= 240, st, slots))
            except Exception:
                self.stats.pdo_compile_errors += 1
                log.warning("node %d: RPDO%d not usable", self.node_id, n + 1, exc_info=True)
        for n in range(self._n_tpdo):
            try:
                base = obj.TPDO_COMM_BASE + n
                cob = self._value(base, obj.PDO_COMM_COB_ID)
                if cob & obj.PDO_COB_ID_INVALID:
                    continue
                tt = self._value(base, obj.PDO_COMM_TRANSMISSION_TYPE)
                inhibit = self._value(base, obj.PDO_COMM_INHIBIT_TIME) * 100e-6
                event = self._value(base, obj.PDO_COMM_EVENT_TIMER) * 1e-3
                st, slots = self._map_struct(obj.TPDO_MAP_BASE + n, rx=False)
                if st.size == 0:
                    continue
                tpdos.append(_Tpdo(n, cob & 0x7FF, tt, inhibit, event, st, slots))
            except Exception:
                self.stats.pdo_compile_errors += 1
                log.warning("node %d: TPDO%d not usable", self.node_id, n + 1, exc_info=True)
        self._rpdos = rpdos
        self._tpdos = tpdos
        self._sync_tpdos = [t for t in tpdos if t.synchronous]
        self._event_tpdos = [t for t in tpdos if t.event_driven]
        self._rpdo_watch = any(r.maps_torque for r in rpdos)
        self._notify_table()
