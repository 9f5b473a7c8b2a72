"""The fast cyclic exchange of the master (CiA 301 SYNC + CiA 402 cyclic synchronous torque).

One cycle, driven by the caller (the control loop owns time and deadlines):

    master.send_sync()                  # SYNC k (with counter); frames left from cycle k-1 first
    fb = master.collect(deadline_ns)    # TPDO1 pos+vel of every drive, or the deadline
    tau = controller(fb.q_rad, fb.qd_rad_s, ...)
    master.send_torques(tau)            # RPDO(s), applied by the drives at SYNC k+1

What the PDOs carry is the layout's (`drivers.layouts`): its command writer packs the RPDOs,
its `feedback_struct` / `status_struct` decode the TPDOs, with precompiled structs and
preallocated python-can Messages (python-can's send copies or serialises the frame before
returning, on every interface, so reusing them is safe); the master never asks which layout
it runs. No python-can Notifier and no callbacks: `collect` polls `bus.recv(timeout)` and
never blocks past its deadline. Everything that is not a TPDO1 of this cycle (statusword
TPDO2, EMCY, heartbeats, error frames, stray SDO, unknown ids) is dispatched to the
`Supervisor` (drivers.supervision) and counted; bad frames are counted and dropped, never
raised.

Counting rules (per drive):
- missing: no TPDO1 of the cycle before the deadline;
- late: a TPDO1 found in the queue at the start of the next cycle, for a drive that was
  missing (it arrived after the deadline). Its values update the held sample (not fresh);
- duplicate: a second TPDO1 of one drive in one cycle (the newest values are kept);
- malformed: a frame of a known id with the wrong length (the layout's TPDO1 and TPDO2 sizes,
  EMCY 8, heartbeat 1 byte), or a remote frame on a TPDO id;
- unexpected: any other id, extended ids, a SYNC or NMT from another producer.

The CiA 402 state machine is walked by one `DriveStateWalker` per drive: one transition per
cycle at most, from the tables of drivers.cia402, with a timeout in cycles and fault reset.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Sequence

import can
import numpy as np

from drivers import cia402
from drivers import objects as obj
from drivers.bus import TxMessage, interface_name
from drivers.cia402 import State
from drivers.driveinfo import DriveInfo
from drivers.errors import CyclicConfigError
from drivers.layouts import Layout
from drivers.supervision import EventKind, Supervisor, socketcan_coded
from drivers.units import INT16_MAX, Scaling

# Kinds of frame by 11-bit identifier (a table lookup per received frame).
_K_UNKNOWN, _K_TPDO1, _K_TPDO2, _K_EMCY, _K_HEARTBEAT, _K_SDO, _K_SYNC, _K_NMT, _K_OWN_RPDO, _K_OWN_HB = (
    range(10)
)
_FOREIGN = 255  # slot of a node that is not one of our drives
_SEND_ERRORS = (can.CanError, OSError, ValueError)  # python-can send failures across interfaces

# Controlword held once a target state is reached.
_HOLD_WORD = {
    State.OPERATION_ENABLED: cia402.controlword_for(cia402.Command.ENABLE_OPERATION),
    State.SWITCHED_ON: cia402.controlword_for(cia402.Command.SWITCH_ON),
    State.READY_TO_SWITCH_ON: cia402.controlword_for(cia402.Command.SHUTDOWN),
    State.SWITCH_ON_DISABLED: cia402.controlword_for(cia402.Command.DISABLE_VOLTAGE),
    State.QUICK_STOP_ACTIVE: cia402.controlword_for(cia402.Command.QUICK_STOP),
}
_FAULT_RESET_WORD = cia402.controlword_for(cia402.Command.FAULT_RESET)


class WalkMode(enum.Enum):
    IDLE = "idle"  # nothing requested: the initial controlword (disable voltage) is held
    WALKING = "walking"
    HOLDING = "holding"  # target reached, its controlword held
    FAILED = "failed"  # timed out or fault persists: last controlword held, see .error
    DROPPED = "dropped"  # left the held target by itself (fault, ...): last controlword held


class DriveStateWalker:
    """Walks one drive to a target CiA 402 state, one transition per cycle, never blocking.

    `step(statusword)` is called once a cycle with the newest statusword (None if none was
    ever received) and returns the controlword to send. In Fault it makes a fault-reset edge
    (bit 7: 0 -> 1), holds it `reset_hold_cycles`, drops it for one cycle and tries again, at
    most `max_fault_resets` times. When the state has not changed for `timeout_cycles` while
    walking, the walker fails with an error naming the state it was stuck in. Once the target
    is reached and held, leaving it by itself (a fault, a drive reset) is reported and nothing
    is done automatically: a new `request` (the loop's decision) walks again.
    """

    def __init__(
        self,
        node_id: int,
        *,
        timeout_cycles: int = 500,
        max_fault_resets: int = 3,
        reset_hold_cycles: int = 4,
    ) -> None:
        if timeout_cycles < 2:
            raise CyclicConfigError(f"timeout_cycles must be >= 2, got {timeout_cycles}")
        self.node_id = node_id
        self.timeout_cycles = timeout_cycles
        self.max_fault_resets = max_fault_resets
        self.reset_hold_cycles = reset_hold_cycles
        self.mode = WalkMode.IDLE
        self.target: State | None = None
        self.state = State.UNKNOWN
        self.controlword = _HOLD_WORD[State.SWITCH_ON_DISABLED]
        self.cycles_in_state = 0
        self.fault_resets = 0
        self.error: str | None = None
        self.event: tuple[EventKind, str] | None = None  # taken (and cleared) by the master
        self._seen_statusword = False
        self._last_statusword: int | None = None
        self._reset_phase = 0

    def request(self, target: State) -> None:
        if target not in _HOLD_WORD:
            raise CyclicConfigError(f"cannot walk to '{target.value}': targets are {list(_HOLD_WORD)}")
        self.target = target
        self.mode = WalkMode.WALKING
        self.cycles_in_state = 0
        self.fault_resets = 0
        self.error = None
        self._reset_phase = 0

    @property
    def done(self) -> bool:
        return self.mode is WalkMode.HOLDING

    def _reached(self, state: State) -> bool:
        if self.target is State.QUICK_STOP_ACTIVE:
            # Quick stop ends in Quick stop active or, after the stop (0x605A codes 1-3),
            # in Switch on disabled; from a state below Operation enabled it goes straight there.
            return state in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)
        return state is self.target

    def step(self, statusword: int | None) -> int:
        if statusword == self._last_statusword and self.mode is WalkMode.HOLDING:
            # The common case: holding, the same word as last time, so the same state, which
            # was the target then (else the mode would have left HOLDING): nothing to do.
            self.cycles_in_state += 1
            return self.controlword
        if statusword is None:
            state = State.UNKNOWN
        elif statusword == self._last_statusword:
            state = self.state  # the common case: no decoding
        else:
            self._seen_statusword = True
            self._last_statusword = statusword
            state = cia402.decode_state(statusword)
        if state is self.state:
            self.cycles_in_state += 1
        else:
            self.state = state
            self.cycles_in_state = 0

        mode = self.mode
        if mode is WalkMode.WALKING:
            target = self.target
            if self._reached(state):
                self.mode = WalkMode.HOLDING
                self.controlword = _HOLD_WORD[target]
                self.event = (EventKind.WALK_DONE, f"reached '{state.value}'")
                return self.controlword
            if target is State.QUICK_STOP_ACTIVE:
                self.controlword = _HOLD_WORD[target]  # the quick stop command, in any state
            elif state is State.FAULT:
                self._fault_reset_step()
            else:
                nxt = cia402.next_controlword(state, target)
                if nxt is not None:
                    self.controlword = nxt[0]
                else:
                    # The drive moves by itself (not ready, fault reaction) or the word is
                    # unknown: wait, without a fault-reset bit that could make an edge later.
                    self.controlword &= ~cia402.CW_FAULT_RESET_BIT
            if self.cycles_in_state >= self.timeout_cycles:
                self._fail(state)
        elif mode is WalkMode.HOLDING and not self._reached(state):
            self.mode = WalkMode.DROPPED
            self.error = f"left '{self.target.value}' by itself: now '{state.value}'"
            self.event = (EventKind.DRIVE_DROPPED, self.error)
        return self.controlword

    def _fault_reset_step(self) -> None:
        # Phase 0: send the edge; phases 1..hold: keep bit 7; then one cycle without it.
        if self._reset_phase == 0:
            if self.fault_resets >= self.max_fault_resets:
                self.controlword = 0
                if self.cycles_in_state >= self.reset_hold_cycles:
                    self.mode = WalkMode.FAILED
                    self.error = (
                        f"fault persists after {self.fault_resets} fault resets "
                        f"(statusword says '{State.FAULT.value}')"
                    )
                    self.event = (EventKind.WALK_TIMEOUT, self.error)
                return
            self.fault_resets += 1
            self.controlword = _FAULT_RESET_WORD
            self.event = (EventKind.FAULT_RESET, f"fault reset {self.fault_resets}/{self.max_fault_resets}")
            self._reset_phase = 1
        elif self._reset_phase <= self.reset_hold_cycles:
            self.controlword = _FAULT_RESET_WORD
            self._reset_phase += 1
        else:
            self.controlword = 0  # bit 7 low, so that the next reset is an edge again
            self._reset_phase = 0

    def _fail(self, state: State) -> None:
        self.mode = WalkMode.FAILED
        if not self._seen_statusword:
            self.error = (
                f"no statusword received in {self.cycles_in_state} cycles on the way to "
                f"'{self.target.value}' (is TPDO2 configured and the drive operational?)"
            )
        else:
            self.error = (
                f"stuck in '{state.value}' for {self.cycles_in_state} cycles on the way to "
                f"'{self.target.value}' (controlword 0x{self.controlword:04X} sent)"
            )
        self.event = (EventKind.WALK_TIMEOUT, self.error)


class Feedback:
    """What `collect` fills each cycle (one object, arrays allocated once; values of a drive
    whose TPDO1 did not arrive are held and its `fresh` entry is False)."""

    __slots__ = (
        "all_fresh",
        "cycle",
        "enabled_mask",
        "fresh",
        "fresh_mask",
        "pos_counts",
        "q_rad",
        "qd_rad_s",
        "state",
        "statusword",
        "sync_counter",
        "t_collect_ns",
        "t_sync_ns",
        "vel_counts",
    )

    def __init__(self, n: int) -> None:
        self.pos_counts = np.zeros(n, dtype=np.int64)
        self.vel_counts = np.zeros(n, dtype=np.int64)
        self.fresh = np.zeros(n, dtype=bool)
        self.q_rad = np.zeros(n)
        self.qd_rad_s = np.zeros(n)
        self.statusword = np.zeros(n, dtype=np.uint16)
        self.state: list[State] = [State.UNKNOWN] * n
        self.fresh_mask = 0  # bit i: drive i's TPDO1 of this cycle arrived in time
        self.enabled_mask = 0  # bit i: drive i reports Operation enabled
        self.all_fresh = False
        self.cycle = 0
        self.sync_counter = 0
        self.t_sync_ns = 0  # CLOCK_MONOTONIC just before SYNC was sent
        self.t_collect_ns = 0  # when collect returned


class Counters:
    """Frame counters (per drive lists, and totals)."""

    def __init__(self, n: int) -> None:
        self.cycles = 0
        self.missing = [0] * n
        self.late = [0] * n
        self.duplicate = [0] * n
        self.malformed = [0] * n
        self.malformed_other = 0  # wrong length on an id of a node that is not ours
        self.unexpected = 0
        self.last_unexpected_id = -1
        self.statuswords = [0] * n  # TPDO2 received
        self.emcy = 0
        self.heartbeats = 0
        self.heartbeats_sent = 0  # the master's own heartbeat frames
        self.sdo = 0  # SDO frames seen in the cyclic phase (late answers of bring-up)
        self.error_frames = 0
        self.send_errors = 0
        self.recv_errors = 0
        self.incomplete_cycles = 0  # cycles where at least one TPDO1 was missing
        self.saturated = 0  # torques clipped to the drive's limit
        self.invalid_torques = 0  # NaN torques replaced by 0

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in vars(self).items()}


def _identifier_tables(layout: Layout) -> tuple[list[int], list[int]]:
    """Kind and slot of every 11-bit identifier: the slot is the drive's index for its TPDOs,
    the node id for EMCY, heartbeat and SDO (of any node: a stranger's frames are counted)."""
    kind = [_K_UNKNOWN] * 0x800
    slot = [_FOREIGN] * 0x800
    for node in range(obj.NODE_ID_MIN, obj.NODE_ID_MAX + 1):
        for base, k in (
            (obj.EMCY_BASE, _K_EMCY),
            (obj.HEARTBEAT_BASE, _K_HEARTBEAT),
            (obj.SDO_TX_BASE, _K_SDO),
        ):
            kind[base + node] = k
            slot[base + node] = node
    kind[obj.SYNC_COB_ID] = _K_SYNC
    kind[obj.NMT_COB_ID] = _K_NMT
    for i, node in enumerate(layout.node_ids):
        for cob, k in (
            (layout.feedback_pdo(node).cob_id, _K_TPDO1),
            (layout.status_pdo(node).cob_id, _K_TPDO2),
        ):
            kind[cob] = k
            slot[cob] = i
    for cob in layout.command_cob_ids():
        kind[cob] = _K_OWN_RPDO
    return kind, slot


def _torque_limits(
    layout: Layout, scalings: Sequence[Scaling], max_torque_nm: float | Sequence[float] | None
) -> list[int]:
    """Per drive: the largest |torque| put on the wire, per mille (INTEGER16 at most)."""
    limits = []
    for s, m in zip(scalings, layout.per_drive(max_torque_nm, "max_torque_nm"), strict=True):
        if m is None:
            limits.append(INT16_MAX)
        else:
            if not m > 0:
                raise CyclicConfigError(f"max_torque_nm must be > 0, got {m}")
            limits.append(min(INT16_MAX, int(m / s.nm_per_permille)))
    return limits


def _heartbeat_frame(
    layout: Layout, master_heartbeat: tuple[int, float] | None
) -> tuple[TxMessage | None, int]:
    """The master's own heartbeat frame (NMT operational) and its period in ns, or (None, 0)."""
    if master_heartbeat is None:
        return None, 0
    node, period_ms = master_heartbeat
    if not obj.NODE_ID_MIN <= node <= obj.NODE_ID_MAX or node in layout.node_ids:
        raise CyclicConfigError(f"master heartbeat node id {node} is invalid or used by a drive")
    if not period_ms > 0:
        raise CyclicConfigError(f"master heartbeat period must be > 0 ms, got {period_ms}")
    msg = TxMessage(
        arbitration_id=obj.HEARTBEAT_BASE + node, is_extended_id=False, data=bytearray([obj.HB_OPERATIONAL])
    )
    return msg, int(period_ms * 1e6)


class CyclicMaster:
    """SYNC, TPDO collection, torque RPDOs and the CiA 402 walk for the drives of `layout`.

    `scalings[i]` belongs to `layout.node_ids[i]`. `max_torque_nm` (scalar or per drive)
    clips the commanded torque before it is put on the wire (the drives also clip at 0x6072);
    None: INTEGER16 only. `initial_statuswords` come from bring-up (the TPDO2 sent when the
    drive started was read by canopen's Notifier, not by us). `master_heartbeat` =
    (node id, period ms): the master produces its own heartbeat (COB-ID 0x700 + id, NMT
    state 0x05 operational) from `send_torques` and `poll`, at most once per period, so that
    it stops when the loop stops or the process dies (see `_produce_heartbeat`; `close` stops
    it); the drives consume it via 0x1016 as bring-up configured them to. `spin_ns`: how long before the
    deadline `collect` stops blocking and polls (see `collect`). `send_timeout_s` is passed
    to every `bus.send` (0: never wait for room in the transmit queue; a full queue is a
    counted send error and an event, not a stall of the loop). `interface`: the python-can
    interface the bus was opened with (`BusConfig.interface`), which decides how error frames
    are decoded; None: found from the bus (`drivers.bus.interface_name`).

    The bus must have no other reader (no python-can Notifier) while the master runs.
    """

    def __init__(
        self,
        bus: can.BusABC,
        layout: Layout,
        scalings: Sequence[Scaling],
        *,
        max_torque_nm: float | Sequence[float] | None = None,
        supervisor: Supervisor | None = None,
        heartbeat_timeout_ms: float = 0.0,
        initial_statuswords: Sequence[int | None] | None = None,
        state_timeout_cycles: int = 500,
        max_fault_resets: int = 3,
        controlword_refresh_cycles: int = 100,
        master_heartbeat: tuple[int, float] | None = None,
        bus_state_poll_cycles: int = 100,
        max_drain: int = 256,
        event_capacity: int = 256,
        spin_ns: int = 200_000,
        send_timeout_s: float = 0.0,
        interface: str | None = None,
    ) -> None:
        n = len(layout.node_ids)
        layout.check_ids(master_heartbeat[0] if master_heartbeat else None)
        if len(scalings) != n:
            raise CyclicConfigError(f"{len(scalings)} scalings for {n} drives {layout.node_ids}")
        if controlword_refresh_cycles < 0:
            raise CyclicConfigError("controlword_refresh_cycles must be >= 0")
        self.bus = bus
        self.layout = layout
        self.node_ids = layout.node_ids
        self.n = n
        self.scalings = tuple(scalings)
        self.interface = interface if interface is not None else interface_name(bus)
        self._socketcan = socketcan_coded(self.interface)
        self.supervisor = supervisor or Supervisor(layout.node_ids, heartbeat_timeout_ms, event_capacity)
        self.fb = Feedback(n)
        self.counters = Counters(n)
        self.walkers = [
            DriveStateWalker(node, timeout_cycles=state_timeout_cycles, max_fault_resets=max_fault_resets)
            for node in layout.node_ids
        ]
        self.controlwords = [w.controlword for w in self.walkers]
        self._max_drain = max_drain
        self._spin_ns = max(0, int(spin_ns))
        # 0: never wait for room in the transmit queue; a full queue is a counted send error.
        self._send_timeout = send_timeout_s
        self._bus_state_poll = max(1, bus_state_poll_cycles)
        self._last_bus_state = None

        # Per drive factors: a multiply each, no call (see drivers.units).
        self._q_k = [s.direction * s.rad_per_count for s in scalings]
        self._q_off = [s.position_offset_counts for s in scalings]
        self._tau_k = [s.direction / s.nm_per_permille for s in scalings]
        self.limit_permille = _torque_limits(layout, scalings, max_torque_nm)

        self._init_receive(layout.per_drive(initial_statuswords, "initial_statuswords"))
        self._init_transmit(controlword_refresh_cycles, master_heartbeat)
        self.supervisor.arm(time.monotonic_ns())

    def _init_receive(self, initial_statuswords: list[int | None]) -> None:
        """The receive state of a cycle, the identifier table and the layout's decoders."""
        n = self.n
        self._pos = [0] * n
        self._vel = [0] * n
        self._got = [False] * n
        self._pending = 0
        self._in_cycle = False
        self._kind, self._slot = _identifier_tables(self.layout)
        self._unpack_feedback = self.layout.feedback_struct.unpack_from
        self._feedback_size = self.layout.feedback_struct.size
        self._unpack_status = self.layout.status_struct.unpack_from
        self._status_size = self.layout.status_struct.size
        self._sw: list[int | None] = [None] * n
        for i, sw in enumerate(initial_statuswords):
            if sw is not None:
                self._set_statusword(i, int(sw), 0)

    def _init_transmit(
        self, controlword_refresh_cycles: int, master_heartbeat: tuple[int, float] | None
    ) -> None:
        """The preallocated frames: SYNC, the layout's command writer, the master heartbeat."""
        self._sync_counter = 0
        self._sync_msg = TxMessage(
            arbitration_id=obj.SYNC_COB_ID,
            is_extended_id=False,
            data=bytearray(1 if self.layout.sync_counter else 0),
        )
        writer = self.layout.command_writer(self._send, controlword_refresh_cycles=controlword_refresh_cycles)
        self._write_commands = writer.write
        self._tvals = [0] * self.n
        self._send_failures = 0
        self._nan_cycle = -2
        self._recv_error_cycle = -1
        self._hb_msg, self._hb_period_ns = _heartbeat_frame(self.layout, master_heartbeat)
        self._hb_last_ns = 0
        if self._hb_msg is not None:
            # Someone else beating as our node id would keep the drives' consumers content
            # after this master died: reported (the bus never gives us our own frames back).
            self._kind[self._hb_msg.arbitration_id] = _K_OWN_HB

    @property
    def socketcan_error_frames(self) -> bool:
        """Whether error frames are decoded with SocketCAN's coding (linux/can/error.h): from
        the bus's python-can interface (`interface`, see `drivers.supervision.socketcan_coded`)."""
        return self._socketcan

    @classmethod
    def from_bring_up(
        cls, bus: can.BusABC, layout: Layout, infos: Sequence[DriveInfo], **kwargs
    ) -> CyclicMaster:
        """A master for the drives `bring_up` returned: their scalings, 0x6072 limits and the
        statusword read at start-up."""
        if tuple(i.node_id for i in infos) != layout.node_ids:
            raise CyclicConfigError(
                f"drive infos for nodes {[i.node_id for i in infos]} do not match the layout "
                f"{layout.node_ids}"
            )
        kwargs.setdefault("max_torque_nm", [i.max_torque_nm for i in infos])
        kwargs.setdefault("initial_statuswords", [i.statusword for i in infos])
        return cls(bus, layout, [i.scaling for i in infos], **kwargs)

    # ------------------------------------------------------------------ cycle
    def send_sync(self) -> None:
        """Start cycle k: take what arrived since the last collect (late TPDO1s, statuswords,
        EMCY, heartbeats...), then send SYNC with the next counter value."""
        now = time.monotonic_ns()
        c = self.counters
        c.cycles += 1
        cycle = c.cycles
        self.supervisor.cycle = cycle  # what the drain finds is seen in this cycle
        self._drain(now)
        self.supervisor.check(now)
        got = self._got
        for i in range(self.n):
            got[i] = False
        self._pending = self.n
        self._in_cycle = True
        fb = self.fb
        fb.cycle = cycle
        if self.layout.sync_counter:
            sc = self._sync_counter
            sc = 1 if sc >= self.layout.sync_overflow else sc + 1  # pdo.next_sync_counter, inlined
            self._sync_counter = sc
            self._sync_msg.data[0] = sc
            fb.sync_counter = sc
        if cycle % self._bus_state_poll == 0:
            self._poll_bus_state(now)
        fb.t_sync_ns = time.monotonic_ns()
        self._send(self._sync_msg)

    def poll(self) -> None:
        """Take what is queued now (statuswords, EMCY, heartbeats, late or duplicate TPDO1s)
        without starting a cycle: for idle periods between runs; `send_sync` does it too."""
        now = time.monotonic_ns()
        self._drain(now)
        self.supervisor.check(now)
        if self._hb_msg is not None:
            self._produce_heartbeat(now)  # between runs the drives still see a live master

    def collect(self, deadline_ns: int) -> Feedback:
        """Poll the bus until every drive's TPDO1 of this cycle is in or `deadline_ns`
        (CLOCK_MONOTONIC) passes; never blocks past it. Returns the (reused) Feedback.

        A blocking recv wakes up late by the OS timer slack and scheduling (~50-100 us on a
        VM), so it waits only until `spin_ns` before the deadline and polls without blocking
        from there (CPU is spent only in cycles where a frame is missing)."""
        recv = self.bus.recv
        mono = time.monotonic_ns
        spin = self._spin_ns
        while self._pending > 0:
            now = mono()
            remaining = deadline_ns - now
            if remaining <= 0:
                break
            try:
                msg = recv((remaining - spin) * 1e-9 if remaining > spin else 0.0)
            except Exception as exc:  # a broken frame or socket: report, keep the cycle
                self._recv_failed(exc, now)
                continue
            if msg is not None:
                self._dispatch(msg, now)
        # Past the deadline, what is already queued arrived in time (the thread may have been
        # pre-empted, not the drives late): take it without waiting, never blocking.
        # Bounded: a few frames (this cycle's are near the head of the queue) and 200 us, so
        # a busy bus cannot keep the cycle reading past its deadline.
        drained = 0
        limit = 3 * self.n + 3
        give_up = mono() + 200_000
        while self._pending > 0 and drained < limit and mono() < give_up:
            try:
                msg = recv(0.0)
            except Exception as exc:
                self._recv_failed(exc, mono())
                break
            if msg is None:
                break
            drained += 1
            self._dispatch(msg, mono())
        self._in_cycle = False
        return self._finish_cycle()

    def _finish_cycle(self) -> Feedback:
        fb = self.fb
        c = self.counters
        got = self._got
        pos, vel = self._pos, self._vel
        q_k, q_off = self._q_k, self._q_off
        fresh_mask = 0
        for i in range(self.n):
            p = pos[i]
            v = vel[i]
            fb.pos_counts[i] = p
            fb.vel_counts[i] = v
            fb.q_rad[i] = (p - q_off[i]) * q_k[i]
            fb.qd_rad_s[i] = v * q_k[i]
            if got[i]:
                fresh_mask |= 1 << i
                fb.fresh[i] = True
            else:
                c.missing[i] += 1
                fb.fresh[i] = False
        fb.fresh_mask = fresh_mask
        fb.all_fresh = self._pending <= 0
        if not fb.all_fresh:
            c.incomplete_cycles += 1
        fb.t_collect_ns = time.monotonic_ns()
        return fb

    def send_torques(
        self, tau_nm: Sequence[float] | np.ndarray, controlwords: Sequence[int] | None = None
    ) -> None:
        """Send the torques (N m, per drive) the drives apply from the next SYNC on.

        Each is rounded to per mille of the rated torque, clipped to the drive's limit and to
        INTEGER16; a drive that does not report Operation enabled gets 0; NaN becomes 0 (with
        an event). `controlwords` None: the walkers step and give them (`self.controlwords`).
        The layout's command writer (`Layout.command_writer`) packs and sends them: per_drive one
        RPDO1 (torque + controlword) per drive; shared_torque one frame with all torques, and
        each controlword on RPDO2 only when it changes (and every `controlword_refresh_cycles`,
        so a lost or reset receiver gets it again; 0 = never)."""
        n = self.n
        if controlwords is None:
            self._step_walkers()
            cws = self.controlwords
        else:
            if len(controlwords) != n:
                raise CyclicConfigError(f"{len(controlwords)} controlwords for {n} drives")
            cws = controlwords
        enabled = self.fb.enabled_mask
        tvals = self._tvals
        tau_k = self._tau_k
        limits = self.limit_permille
        c = self.counters
        for i in range(n):
            if not enabled >> i & 1:
                tvals[i] = 0
                continue
            x = float(tau_nm[i]) * tau_k[i]
            lim = limits[i]
            if x != x:  # NaN
                c.invalid_torques += 1
                if self._nan_cycle < c.cycles - 1:  # an event when it starts, not every cycle
                    self.supervisor.emit(
                        EventKind.TORQUE_INVALID, "NaN torque commanded: 0 sent", self.node_ids[i]
                    )
                self._nan_cycle = c.cycles
                tvals[i] = 0
            elif x > lim:
                c.saturated += 1
                tvals[i] = lim
            elif x < -lim:
                c.saturated += 1
                tvals[i] = -lim
            else:
                tvals[i] = round(x)
        self._write_commands(tvals, cws)
        if self._hb_msg is not None:
            self._produce_heartbeat(time.monotonic_ns())

    def _produce_heartbeat(self, now: int) -> None:
        # Sent from the cycle (after the commands, off the SYNC -> TPDO path), not from a
        # timer thread or the kernel's BCM: the heartbeat then says "the control loop runs",
        # so a loop that stalls or a process that dies both stop it, and the drives' 0x1016
        # consumers take them out of Operation enabled. A BCM task would keep beating for a
        # hung loop (it lives with the socket); a thread would for a loop stuck outside the GIL.
        # On a grid of periods, so that a cycle's lateness does not add up (the mean period
        # stays the configured one); a beat more than half a period late restarts the grid
        # from now, so that two beats are never less than half a period apart (no burst of
        # missed beats after a stall).
        period = self._hb_period_ns
        since = now - self._hb_last_ns
        if since >= period:
            self._hb_last_ns = now if 2 * (since - period) > period else self._hb_last_ns + period
            if self._send(self._hb_msg):
                self.counters.heartbeats_sent += 1

    def close(self) -> None:
        """Stop producing the master heartbeat (the drives' consumers then time out and react
        per 0x6007 if they are still operational). The bus stays open; idempotent."""
        self._hb_msg = None

    @property
    def heartbeat_period_s(self) -> float:
        """The master heartbeat period; 0 when it produces none (or was closed)."""
        return self._hb_period_ns * 1e-9 if self._hb_msg is not None else 0.0

    # ------------------------------------------------------------------ state machine
    def enable(self, node_id: int | None = None) -> None:
        """Walk the drive(s) to Operation enabled (fault reset included), one step a cycle."""
        self._request(State.OPERATION_ENABLED, node_id)

    def disable(self, node_id: int | None = None, target: State = State.SWITCH_ON_DISABLED) -> None:
        """Walk the drive(s) down: to Switch on disabled (torque off) or Switched on."""
        self._request(target, node_id)

    def quick_stop(self, node_id: int | None = None) -> None:
        """Send the quick stop command until the drive(s) report Quick stop active (or Switch
        on disabled, where quick stop leads from the lower states and after the stop)."""
        self._request(State.QUICK_STOP_ACTIVE, node_id)

    def fault_reset(self, node_id: int | None = None) -> None:
        """Fault reset and walk back to Operation enabled (the loop's decision, never automatic
        once a drive has dropped out)."""
        self.supervisor.request_fault_reset(node_id)

    def _request(self, target: State, node_id: int | None) -> None:
        if node_id is None:
            for w in self.walkers:
                w.request(target)
        else:
            if node_id not in self.node_ids:
                raise CyclicConfigError(f"node {node_id} is not one of {self.node_ids}")
            self.walkers[self.node_ids.index(node_id)].request(target)

    @property
    def all_enabled(self) -> bool:
        return self.fb.enabled_mask == (1 << self.n) - 1

    def _step_walkers(self) -> None:
        sup = self.supervisor
        if sup.fault_reset_pending:
            for node in sup.take_fault_reset_requests():
                self.walkers[self.node_ids.index(node)].request(State.OPERATION_ENABLED)
        sws = self._sw
        cws = self.controlwords
        for i, w in enumerate(self.walkers):
            cws[i] = w.step(sws[i])
            if w.event is not None:
                kind, text = w.event
                w.event = None
                sup.emit(kind, text, w.node_id, self.fb.t_sync_ns)

    # ------------------------------------------------------------------ receive
    def _drain(self, now: int) -> None:
        recv = self.bus.recv
        for _ in range(self._max_drain):
            try:
                msg = recv(0.0)
            except Exception as exc:
                self._recv_failed(exc, now)
                return  # collect tries again, until its deadline
            if msg is None:
                return
            self._dispatch(msg, now)

    def _dispatch(self, msg: can.Message, now: int) -> None:
        c = self.counters
        if msg.is_error_frame:
            c.error_frames += 1
            self.supervisor.on_error_frame(msg.arbitration_id, msg.data, now, self._socketcan)
            return
        aid = msg.arbitration_id
        if msg.is_extended_id or aid >= 0x800:
            c.unexpected += 1
            c.last_unexpected_id = aid
            return
        kind = self._kind[aid]
        if kind == _K_TPDO1:
            i = self._slot[aid]
            data = msg.data
            if msg.is_remote_frame or len(data) != self._feedback_size:
                c.malformed[i] += 1
                return
            p, v = self._unpack_feedback(data)
            if not self._in_cycle:
                # Queued since the last collect: a drive missing then is late, one already in
                # has sent twice in that cycle.
                if self._got[i]:
                    c.duplicate[i] += 1
                else:
                    c.late[i] += 1
                self._pos[i] = p
                self._vel[i] = v
                return
            self._pos[i] = p
            self._vel[i] = v
            if self._got[i]:
                c.duplicate[i] += 1
            else:
                self._got[i] = True
                self._pending -= 1
            return
        if kind == _K_TPDO2:
            i = self._slot[aid]
            data = msg.data
            if msg.is_remote_frame or len(data) != self._status_size:
                c.malformed[i] += 1
                return
            c.statuswords[i] += 1
            self._set_statusword(i, self._unpack_status(data)[0], now)
            return
        self._dispatch_other(msg, kind, aid, now)

    def _dispatch_other(self, msg: can.Message, kind: int, aid: int, now: int) -> None:
        c = self.counters
        data = msg.data
        node = self._slot[aid]
        sup = self.supervisor
        if kind == _K_EMCY:
            if len(data) != 8:
                self._malformed_node(node)
                return
            c.emcy += 1
            sup.on_emcy(node, data, now)
        elif kind == _K_HEARTBEAT:
            if msg.is_remote_frame:  # node guarding request from someone else
                c.unexpected += 1
                return
            if len(data) != 1:
                self._malformed_node(node)
                return
            c.heartbeats += 1
            sup.on_heartbeat(node, data, now)
        elif kind == _K_SDO:
            c.sdo += 1
        else:
            c.unexpected += 1
            c.last_unexpected_id = aid
            if kind == _K_SYNC:
                sup.on_foreign_frame(aid, "SYNC from another producer", now)
            elif kind == _K_NMT:
                sup.on_foreign_frame(aid, "NMT command from another master", now)
            elif kind == _K_OWN_RPDO:
                sup.on_foreign_frame(aid, "another node sends on one of our RPDO COB-IDs", now)
            elif kind == _K_OWN_HB:
                sup.on_foreign_frame(
                    aid,
                    "another node sends heartbeats as the master's node id: the drives would "
                    "take them for this master's, and miss its death",
                    now,
                )

    def _recv_failed(self, exc: BaseException, now: int) -> None:
        c = self.counters
        c.recv_errors += 1
        if self._recv_error_cycle != c.cycles:  # one event per cycle at most
            self._recv_error_cycle = c.cycles
            self.supervisor.on_recv_error(exc, now)

    def _malformed_node(self, node: int) -> None:
        if node in self.node_ids:
            self.counters.malformed[self.node_ids.index(node)] += 1
        else:
            self.counters.malformed_other += 1

    def _set_statusword(self, i: int, sw: int, now: int) -> None:
        old = self._sw[i]
        self._sw[i] = sw
        fb = self.fb
        fb.statusword[i] = sw
        if old is not None and old == sw:
            return
        state = cia402.decode_state(sw)
        if state is not fb.state[i]:
            was = fb.state[i]
            fb.state[i] = state
            if state is State.OPERATION_ENABLED:
                fb.enabled_mask |= 1 << i
            else:
                fb.enabled_mask &= ~(1 << i)
            self.supervisor.emit(
                EventKind.DRIVE_STATE,
                f"'{was.value}' -> '{state.value}' (statusword 0x{sw:04X})",
                self.node_ids[i],
                now,
                sw,
            )

    # ------------------------------------------------------------------ send
    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg, self._send_timeout)
        except _SEND_ERRORS as exc:
            self.counters.send_errors += 1
            self._send_failures += 1
            if self._send_failures == 1:
                self.supervisor.on_send_error(exc, msg.arbitration_id, time.monotonic_ns())
            return False
        if self._send_failures:
            self.supervisor.on_send_recovered(self._send_failures, time.monotonic_ns())
            self._send_failures = 0
        return True

    def _poll_bus_state(self, now: int) -> None:
        try:
            state = self.bus.state
        except Exception:  # interfaces without a state report it as unsupported
            return
        if state != self._last_bus_state:
            first = self._last_bus_state is None
            self._last_bus_state = state
            if not first or state != can.BusState.ACTIVE:
                name = {can.BusState.ACTIVE: "active", can.BusState.PASSIVE: "passive"}.get(state, "error")
                self.supervisor.on_bus_state(name, now)

    # ------------------------------------------------------------------ misc
    def counters_dict(self) -> dict:
        d = self.counters.as_dict()
        d["events_overflowed"] = self.supervisor.events.overflows
        return d

    def torque_nm_sent(self, out: np.ndarray | None = None) -> np.ndarray:
        """The torques actually put on the wire in the last `send_torques` (after rounding,
        clipping and masking), in N m."""
        out = np.empty(self.n) if out is None else out
        for i, s in enumerate(self.scalings):
            out[i] = s.tau_nm(self._tvals[i])
        return out
