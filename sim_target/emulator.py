"""The virtual Delta robot on a CAN bus: three emulated CiA 402 drives over one `DeltaPlant`.

One control cycle, as a real synchronous drive does it (the CiA 402 pattern of DESIGN.md):
at SYNC k the emulator integrates the plant over the period just ended, [t_k-1, t_k), with
the torques the drives applied at SYNC k-1, samples position and velocity at t_k, and each
drive then actuates the data of the synchronous RPDO received since SYNC k-1 (that torque
is applied over [t_k, t_k+1)) and sends its TPDO1. So a torque computed from the sample of
t_k acts from t_k+1: one period of transport delay, as on the real robot.

Timing: in lockstep the period just ended is 0x1006 of the first drive (as the master set
it; `period_s` if 0x1006 = 0), times the number of SYNCs the counter says elapsed (a SYNC lost
on the wire does not stop the robot's clock). In realtime it is the wall time since the
previous SYNC (a late master sees the robot move on), at most `plant.max_dt_s`; a torque that
changes between SYNCs (fault, quick stop, state change by SDO or event RPDO) first has the
plant integrated up to that moment. Before the first SYNC and in gaps longer than
`plant.max_dt_s` the plant does not move (as if held by a brake; the excess is counted).

Frames: one loop (the emulator's thread, or the caller's after `hand_over()`) receives from
the python-can bus the caller opened (any interface) and dispatches by COB-ID to the drives'
handlers; SDO and NMT go through the drives' canopen `LocalNode`; the SYNC/RPDO/TPDO path is
hand-packed structs. Every frame to a drive passes
`_deliver(node_id, ...)` and every frame from one passes `_transmit(node_id, ...)`: the one
place where a `FrameTap` (fault injection: loss, delay, corruption per direction and node)
sits. Malformed frames, unknown ids and our own frames echoed by the transport are counted and
dropped; an exception in a handler is counted and the loop goes on.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import can
import numpy as np

from drivers import objects as obj
from drivers.bus import TxMessage
from drivers.cia402 import State
from hil.robot import model
from hil.robot.model import DeltaParams
from hil.robot.plant import DeltaPlant, PlantError, warmup
from sim_target.drive import TORQUE_STATES, EmulatedDrive, Handler, Scheduler
from sim_target.options import EmulatorOptions, OptionsError

__all__ = ["DeltaEmulator", "EmulatorError", "EmulatorStats", "FrameTap", "SampleHook"]

log = logging.getLogger(__name__)

MAX_WAIT_S = 0.01  # longest blocking recv: bounds the reaction to stop() and call_soon()
PLANT_NODE = 0  # node id under which the plant's SYNC clock would appear (never tapped)
FAULT_STATES = frozenset((State.FAULT, State.FAULT_REACTION_ACTIVE))


class EmulatorError(RuntimeError):
    """The emulator cannot be built or started as asked."""


class FrameTap(Protocol):
    """Where fault injection plugs in (a later task). Both calls decide a frame's fate: call
    `deliver(data, now)` / `send(can_id, data)` now, later (through `emulator.scheduler`), with
    other bytes (corruption, wrong length), several times, or never (loss)."""

    def attach(self, emulator: DeltaEmulator) -> None:
        """Called once when installed: the tap may keep `emulator.scheduler` (delays),
        `.rng` (seeded), `.clock`, `.stats.syncs` (the cycle), `.drives` / `.inject_fault`,
        `.sample_hook` (encoder glitches) and `.send_frame` (foreign frames, babbling)."""

    def rx(self, node_id: int, can_id: int, data: bytes, now: float, deliver: Handler) -> None:
        """A frame from the bus to drive `node_id`."""

    def tx(
        self, node_id: int, can_id: int, data: bytes, now: float, send: Callable[[int, bytes], None]
    ) -> None:
        """A frame from drive `node_id` to the bus."""


# (joint index, pos_counts, vel_counts_s, now) -> (pos_counts, vel_counts_s): encoder glitches
SampleHook = Callable[[int, int, int, float], tuple[int, int]]


@dataclass
class EmulatorStats:
    frames_rx: int = 0
    frames_tx: int = 0
    syncs: int = 0
    sync_malformed: int = 0  # SYNC with more than 1 data byte
    unknown_id: int = 0  # a COB-ID no drive consumes (not an error: other traffic)
    echoes: int = 0  # our own frames returned by the transport (udp_multicast)
    remote_frames: int = 0
    error_frames: int = 0
    extended_id: int = 0
    too_long: int = 0  # more than 8 data bytes (CAN FD frame): no drive here speaks FD
    handler_errors: int = 0  # an exception in a handler (a bug: logged, loop goes on)
    tx_errors: int = 0  # bus.send raised
    plant_errors: int = 0
    clipped_advances: int = 0  # realtime gaps longer than plant.max_dt_s
    clipped_time_s: float = 0.0
    plant_time_s: float = 0.0  # simulated time integrated so far
    sync_cost_s_last: float = 0.0  # CPU time of the last SYNC (plant + TPDOs)


class DeltaEmulator:
    """Three emulated drives (joint i = `options.node_ids[i]`) and the plant on `bus`.

    How it runs, one public way for each owner of the loop:
    - `start()` / `stop()`: the emulator runs on its own (a thread of this process), which is
      what a master's bring-up needs: its SDO exchanges wait for the drives' answers;
    - `hand_over()` after `start()`: the caller runs it from then on, calling the returned
      pump once per cycle right after its SYNC (a master in the same process);
    - `serve(stop)`: it runs in the calling thread (the `sim-target` process);
    - `run_once()` / `pump()`: the caller runs it from the start (tests, a raw master).
    `plant` may be given (tests); by default a `DeltaPlant` built from the options.
    `can_log` is a python-can `Listener` (e.g. `can.Logger("x.blf")`) that gets every frame
    received and sent. `clock` is the monotonic clock of the timers and of realtime periods.
    """

    def __init__(
        self,
        bus: can.BusABC,
        options: EmulatorOptions | None = None,
        *,
        plant: Any = None,
        can_log: can.Listener | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        options = options or EmulatorOptions()
        if not isinstance(options, EmulatorOptions):
            raise EmulatorError(f"options must be EmulatorOptions, got {type(options).__name__}")
        self.options = options
        self._bus = bus
        self._clock = clock
        self.clock = clock  # the loop's clock, for taps and timers
        self._log = can_log
        self.stats = EmulatorStats()
        seed = options.plant.seed if options.seed is None else options.seed
        self.rng = np.random.default_rng(seed + 1)  # fault injection's stream, not the plant's
        # The robot the emulator stands in for: Table 1, or the one of [emulator.robot] (an
        # identified twin), carrying the payload of [emulator] (the master's [robot] is only
        # what the master believes).
        self.params = (options.robot or DeltaParams()).with_payload(options.payload_kg)
        if plant is None:
            warmup()  # numba kernels loaded now, not on the first SYNC (~6 ms otherwise)
            plant = DeltaPlant(self.params, dataclasses.replace(options.plant, seed=seed))
        self.plant = plant
        self._max_dt = plant.options.max_dt_s if hasattr(plant, "options") else 0.1
        self._brakes = options.holding_brakes and hasattr(plant, "hold")
        # A current loop of finite bandwidth: the drives report the motor's lagged torque.
        self._lagged = getattr(getattr(plant, "options", None), "current_loop_lag_s", 0.0) > 0.0
        self.q0 = self._initial_q()
        self.scheduler = Scheduler()
        self.lockstep = options.lockstep
        eds = options.eds_path or None
        self.drives: tuple[EmulatedDrive, ...] = tuple(
            EmulatedDrive(
                n,
                transmit=self._transmit,
                scheduler=self.scheduler,
                options=options.drive,
                lockstep=self.lockstep,
                period_us=options.period_us,
                eds_path=eds,
                on_torque_change=self._torque_changing,
                od_values=options.od_values_for(n),
            )
            for n in options.node_ids
        )
        self.by_node = {d.node_id: d for d in self.drives}
        for d in self.drives:
            d.on_table_change = self._table_changed
            d.motor_torque_lagged = self._lagged
        self.tap: FrameTap | None = None
        self.sample_hook: SampleHook | None = None
        self._tau = np.zeros(3)
        # How each drive's motor and encoder are mounted on its joint (drive axis = dir x model axis).
        self._enc_dir = tuple(int(d) for d in options.encoder_direction)
        self._enc_off = tuple(int(o) for o in options.encoder_offset_counts)
        self._tau_actual = np.zeros(3)  # the motor's torques, read after each integration
        self._pos = [0, 0, 0]  # the sample of t_k in each drive's counts
        self._vel = [0, 0, 0]
        self._q_meas = np.zeros(3)
        self._qd_meas = np.zeros(3)
        self._t_plant: float | None = None  # realtime: when the plant was last integrated to
        self._last_counter: int | None = None
        self.plant_failure: str | None = None
        self._plant_frozen = False  # `freeze_plant`: the model is gone (a killed emulator)
        self._dispatch: dict[int, list[tuple[int, Handler]]] = {}
        self._own_tx: set[int] = set()
        self._tx_msgs: dict[int, can.Message] = {}
        self._calls: collections.deque = collections.deque()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._booted = threading.Event()
        self._powered = False
        self.loop_error: BaseException | None = None
        self.plant.reset(self.q0, np.zeros(3))
        self._sample_to_drives()
        self._rebuild_dispatch()
        # The faults of the options ([emulator.faults]) apply wherever the emulator runs:
        # in-process as in the sim-target process.
        from sim_target import faults

        faults.install(self)

    def _initial_q(self) -> np.ndarray:
        o = self.options
        if o.initial_q_rad is not None:
            return np.array(o.initial_q_rad, dtype=np.float64)
        try:
            return model.ik(self.params, np.array(o.initial_x_m, dtype=np.float64))
        except model.ModelError as exc:
            raise OptionsError(f"EmulatorOptions.initial_x_m = {o.initial_x_m}: {exc}") from exc

    # ---------------------------------------------------------------- public
    def set_tap(self, tap: FrameTap | None) -> None:
        """Install (or remove) the frame tap; call before start() or through call_soon()."""
        if tap is not None:
            tap.attach(self)
        self.tap = tap

    def start(self, timeout: float = 5.0) -> None:
        """Power the drives on (boot-up frames) and run the loop in a thread."""
        if self._thread is not None:
            raise EmulatorError("the emulator is already running")
        self._stop = threading.Event()
        self._booted.clear()
        self.loop_error = None
        self._thread = threading.Thread(target=self._run, name="sim-target", daemon=True)
        self._thread.start()
        if not self._booted.wait(timeout):
            raise EmulatorError("the emulator thread did not start")
        if self.loop_error is not None:
            raise EmulatorError(f"the emulator loop failed at start: {self.loop_error}")

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop and the drives' timers. The bus stays open (the caller owns it)."""
        thread = self._thread
        if thread is not None:
            self._stop.set()
            thread.join(timeout)
            if thread.is_alive():
                raise EmulatorError("the emulator thread did not stop")
            self._thread = None
        for d in self.drives:
            d.shutdown()
        self._powered = False
        if self._log is not None:
            try:
                self._log.stop()
            except Exception:
                log.warning("closing the CAN log failed", exc_info=True)
            self._log = None

    def hand_over(self, timeout: float = 5.0) -> Callable[[], int]:
        """The caller runs the emulator from now on: returns the pump to call once per cycle,
        right after the SYNC is sent (it handles the RPDOs of the last cycle, then the SYNC,
        and its TPDOs are queued when it returns). For a master in the same process:
        one thread, no hand-over between threads each cycle (lockstep: a run deterministic to
        the bit; realtime: no GIL hand-over within the cycle).

        The emulator's own loop (`start()`) ends first; the drives stay powered and keep their
        state. `stop()` ends the emulator as before. Without a loop running (never started,
        or driven by `run_once()`), it only returns the pump."""
        self.detach(timeout)
        return self.pump

    def detach(self, timeout: float = 5.0) -> None:
        """Stop the loop thread but keep the drives powered (the first half of `hand_over`):
        until someone calls `pump()` or `run_once()`, nothing is received or sent."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout)
        if thread.is_alive():
            raise EmulatorError("the emulator thread did not stop")
        self._thread = None

    def pump(self) -> int:
        """Process every frame already received and the timers due, without waiting; returns
        the number of frames processed."""
        if not self._powered:
            self.power_on()
        # Timers once before and once after the batch, not around every frame: the frames
        # of a batch are handled within microseconds, and this is the lockstep hot path.
        self._run_timers(self._clock())
        recv = self._bus.recv
        on_message = self._on_message
        n = 0
        while (msg := recv(0.0)) is not None:
            on_message(msg)
            n += 1
        if n or self._calls:
            self._run_timers(self._clock())
        return n

    def __enter__(self) -> DeltaEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def call_soon(self, fn: Callable[[float], None]) -> None:
        """Run `fn(now)` in the emulator's loop (thread-safe; within MAX_WAIT_S, or at the next
        `pump()` once handed over)."""
        self._calls.append(fn)

    def inject_fault(self, node_id: int, error_code: int) -> None:
        """Thread-safe: drive `node_id` faults with this EMCY code."""
        drive = self.by_node[node_id]
        self.call_soon(lambda now: drive.inject_fault(error_code, now))

    def power_on(self) -> None:
        """Boot the drives (boot-up frames, pre-operational); `start()` does it in its thread."""
        now = self._clock()
        for d in self.drives:
            d.power_on(now)
            if d.node_id in self.options.fault_at_power_on:
                d.inject_fault(obj.EMCY_DEVICE_HARDWARE, now, b"POWER")
        self._powered = True

    def run_once(self, timeout: float = 0.0) -> int:
        """Process timers, pending calls and at most one received frame (for a caller that
        runs the loop itself). Returns 1 if a frame was processed."""
        if not self._powered:
            self.power_on()
        now = self._clock()
        self._run_timers(now)
        due = self.scheduler.next_due()
        wait = max(0.0, min(timeout, due - now))
        msg = self._bus.recv(wait)
        if msg is None:
            self._run_timers(self._clock())
            return 0
        self._on_message(msg)
        return 1

    def reset_plant(self, q0: object | None = None) -> None:
        """Put the robot back at `q0` (default: the initial pose) at rest; clears a plant
        failure. Call with the drives disabled, through call_soon() while running."""
        self.q0 = self._initial_q() if q0 is None else np.array(q0, dtype=np.float64)
        self.plant.reset(self.q0, np.zeros(3))
        self.plant_failure = None
        self._plant_frozen = False
        self._t_plant = None
        self._sample_to_drives()

    def freeze_plant(self, why: str) -> None:
        """The robot's model stops for good where it is, its last sample kept (a killed
        emulator: the model goes with the process); only `reset_plant()` undoes it."""
        self.plant_failure = why
        self._plant_frozen = True

    def _sample_to_drives(self) -> None:
        self._sample()
        for i, d in enumerate(self.drives):
            d.set_sample(self._pos[i], self._vel[i])

    @property
    def q_true(self) -> np.ndarray:
        return self.plant.state[0]

    def serve(self, stop: threading.Event, on_ready: Callable[[], None] | None = None) -> None:
        """Run the loop in the calling thread until `stop` is set (the `sim-target` process:
        one thread, no GIL contention). `on_ready()` is called once the drives have booted.
        Raises what stopped the loop (a bus that died)."""
        if self._thread is not None:
            raise EmulatorError("the emulator is already running in its thread")
        self._stop = stop
        self._booted.clear()
        self.loop_error = None
        # A full garbage collection takes milliseconds with numba and canopen loaded: in
        # realtime it would make the robot miss SYNCs (seen: 3 ms without TPDOs). Freeze what
        # start-up allocated and collect only on the way out; the SYNC path makes no cycles.
        paused = not self.lockstep and gc.isenabled()
        if paused:
            gc.collect()
            gc.freeze()
            gc.disable()
        try:
            self._run(on_ready)
        finally:
            if paused:
                gc.enable()
                gc.unfreeze()
        if self.loop_error is not None:
            raise self.loop_error

    # ---------------------------------------------------------------- loop
    def _run(self, on_ready: Callable[[], None] | None = None) -> None:
        try:
            self.power_on()
            if on_ready is not None:
                on_ready()
        except BaseException as exc:
            self.loop_error = exc
            self._booted.set()
            return
        self._booted.set()
        recv = self._bus.recv
        clock = self._clock
        sched = self.scheduler
        stop = self._stop
        try:
            while not stop.is_set():
                now = clock()
                due = sched.next_due()
                if due <= now:
                    self._run_timers(now)
                    continue
                if self._calls:
                    self._run_calls(now)
                    continue
                msg = recv(min(due - now, MAX_WAIT_S))
                if msg is not None:
                    self._on_message(msg)
        except BaseException as exc:  # a bus that died: keep the reason for the owner
            self.loop_error = exc
            log.exception("emulator loop stopped")

    def _run_timers(self, now: float) -> None:
        try:
            self.scheduler.run_due(now)
        except Exception:
            self.stats.handler_errors += 1
            log.exception("timer callback failed")
        if self._calls:
            self._run_calls(now)

    def _run_calls(self, now: float) -> None:
        while self._calls:
            fn = self._calls.popleft()
            try:
                fn(now)
            except Exception:
                self.stats.handler_errors += 1
                log.exception("call_soon callback failed")

    def _on_message(self, msg: can.Message) -> None:
        now = self._clock()
        stats = self.stats
        stats.frames_rx += 1
        if self._log is not None:
            self._log(msg)
        if msg.is_error_frame:
            stats.error_frames += 1
            return
        if msg.is_remote_frame:
            stats.remote_frames += 1
            return
        if msg.is_extended_id:
            stats.extended_id += 1
            return
        cid = msg.arbitration_id
        handlers = self._dispatch.get(cid)
        if handlers is None:
            if cid in self._own_tx:
                stats.echoes += 1
            else:
                stats.unknown_id += 1
            return
        data = bytes(msg.data)
        if len(data) > 8:
            stats.too_long += 1
            return
        tap = self.tap
        try:
            for node, fn in handlers:
                if tap is None or node == PLANT_NODE:
                    fn(data, now)
                else:
                    tap.rx(node, cid, data, now, fn)
        except Exception:
            stats.handler_errors += 1
            log.exception("handler for COB-ID 0x%03X failed", cid)

    # ---------------------------------------------------------------- frames out
    def _transmit(self, node_id: int, can_id: int, data: bytes, now: float) -> None:
        tap = self.tap
        if tap is None:
            self._send(can_id, data)
        else:
            tap.tx(node_id, can_id, data, now, self._send)

    def send_frame(self, can_id: int, data: bytes, *, extended: bool = False, fd: bool = False) -> None:
        """Put any frame on the bus from the emulator (fault injection: unknown ids, a
        babbling node). Loop thread only (from a tap, a timer or call_soon)."""
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=extended, is_fd=fd, is_rx=False)
        self._send_msg(msg)

    def _send(self, can_id: int, data: bytes) -> None:
        # One message object per COB-ID, refilled: every python-can interface copies or packs
        # a frame inside send(), so the object is free again when it returns. A CAN log gets
        # frames of its own (a listener may keep them).
        msg = self._tx_msgs.get(can_id)
        if msg is None or msg.dlc != len(data) or self._log is not None:
            msg = TxMessage(arbitration_id=can_id, data=bytearray(data), is_extended_id=False, is_rx=False)
            if self._log is None:
                self._tx_msgs[can_id] = msg
        else:
            msg.data[:] = data
        self._send_msg(msg)

    def _send_msg(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg)
        except can.CanError:
            self.stats.tx_errors += 1
            return
        self.stats.frames_tx += 1
        if self._log is not None:
            msg.timestamp = time.time()
            self._log(msg)

    # ---------------------------------------------------------------- dispatch
    def _table_changed(self, drive: EmulatedDrive) -> None:
        self._rebuild_dispatch()

    def _rebuild_dispatch(self) -> None:
        dispatch: dict[int, list[tuple[int, Handler]]] = {}
        sync_groups: dict[int, list[EmulatedDrive]] = {}
        for d in self.drives:
            for cob, fn in d.rx_table().items():
                dispatch.setdefault(cob, []).append((d.node_id, fn))
            sync_groups.setdefault(d.sync_cob_id, []).append(d)
        clock_cob = self.drives[0].sync_cob_id
        for cob, group in sync_groups.items():
            handler = self._sync_handler(group, steps_plant=cob == clock_cob)
            dispatch.setdefault(cob, []).insert(0, (PLANT_NODE, handler))
        self._dispatch = dispatch
        own: set[int] = set()
        for d in self.drives:
            own |= d.tx_cob_ids()
        self._own_tx = own - set(dispatch)

    def _sync_handler(self, group: list[EmulatedDrive], *, steps_plant: bool) -> Handler:
        members = [(self.drives.index(d), d) for d in group]

        def on_sync(data: bytes, now: float) -> None:
            if len(data) > 1:
                self.stats.sync_malformed += 1
                return
            t0 = time.perf_counter()
            if steps_plant:
                self.stats.syncs += 1
                self._step_plant(data, now)
                self._sample()
            tap = self.tap
            hook = self.sample_hook
            pos_all = self._pos
            vel_all = self._vel
            for i, d in members:
                pos = pos_all[i]
                vel = vel_all[i]
                if hook is not None:
                    pos, vel = hook(i, pos, vel, now)
                d.set_sample(pos, vel)
                if tap is None:
                    d.on_sync(data, now)
                else:
                    tap.rx(d.node_id, d.sync_cob_id, data, now, d.on_sync)
            self.stats.sync_cost_s_last = time.perf_counter() - t0

        return on_sync

    # ---------------------------------------------------------------- plant
    def _step_plant(self, data: bytes, now: float) -> None:
        """Integrate over the period that ended with this SYNC."""
        if self.lockstep:
            lead = self.drives[0]
            period = lead.period_us * 1e-6 or self.options.period_s
            steps = 1
            overflow = lead.sync_overflow
            if len(data) == 1 and overflow >= 2 and 1 <= data[0] <= overflow:
                if self._last_counter is not None:
                    steps += (data[0] - self._last_counter - 1) % overflow
                self._last_counter = data[0]
            if self._t_plant is None:
                self._t_plant = now  # the first SYNC is t_0: nothing has elapsed yet
                return
            self._t_plant = now
            self._advance(period * steps)
        else:
            self._advance_to(now)

    def _advance_to(self, now: float) -> None:
        """Realtime: integrate from the last integration time to `now`."""
        t = self._t_plant
        self._t_plant = now
        if t is None:
            return
        dt = now - t
        if dt > 1e-7:
            self._advance(dt)

    def _advance(self, dt: float) -> None:
        """Integrate dt with the torques the drives apply now (zero-order hold)."""
        if self.plant_failure is not None:
            if self._plant_frozen:
                return
            drives = self.drives
            if any(d.state in FAULT_STATES for d in drives) or not any(
                d.state in TORQUE_STATES for d in drives
            ):
                if hasattr(self.plant, "hold"):
                    self.plant.hold(dt)  # at rest against its stop (see `_plant_failed`)
                self.stats.plant_time_s += dt
                return
            log.info("plant failure cleared (drives reset and enabled): the plant is live again")
            self.plant_failure = None
        tau = self._tau
        braked = False
        enc_dir = self._enc_dir
        for i, d in enumerate(self.drives):
            tau[i] = d.tau_applied_nm * enc_dir[i]
            if d.state not in TORQUE_STATES:
                braked = True
        max_dt = self._max_dt
        if dt > max_dt:
            self.stats.clipped_advances += 1
            self.stats.clipped_time_s += dt - max_dt
            dt = max_dt
        if braked and self._brakes:
            # A Delta's arms drop when torque is off; with holding brakes (the default) they
            # are held, as they are while the drives are walked to Operation enabled.
            self.plant.hold(dt)
            self.stats.plant_time_s += dt
            return
        try:
            self.plant.advance(self._tau, dt)
        except PlantError as exc:
            self._plant_failed(str(exc))
            return
        self.stats.plant_time_s += dt
        if self._lagged:
            actual = self._tau_actual
            self.plant.read_tau_actual(actual)
            for i, d in enumerate(self.drives):
                d.report_torque_actual(actual[i] * self._enc_dir[i])

    def _plant_failed(self, why: str) -> None:
        """The robot left what the model can represent (a rear arm past its stop, a pose
        near a singularity, a runaway). What happens then, by this emulator's definition:
        - every drive holding torque faults (EMCY 0x5000, info "PLANT");
        - the robot comes to rest at once at the pose of its last sample (t_k of the last
          SYNC: the last state the model accepted, within one period of where it failed, as
          an arm stopped by its end stop), velocity zero; the initial pose if that pose
          cannot be assembled. The drives report that pose and zero speed from then on;
        - it stays at rest there (against its stop) while any drive is in Fault or none
          applies torque; once every faulted drive has been reset and one is enabled again,
          `plant_failure` is cleared and the plant is live from that pose: the drives
          report the real state and their torques move the robot (no sim-target restart).
        The plant's own clock and noise stream restart (`DeltaPlant.reset`)."""
        self.stats.plant_errors += 1
        self.plant_failure = why
        log.error("plant failure: %s", why)
        try:
            self.plant.reset(self._q_meas, np.zeros(3))
        except PlantError:
            log.warning("plant failure: the last sampled pose cannot be assembled; at rest at q0")
            self.plant.reset(self.q0, np.zeros(3))
        now = self._clock()
        for d in self.drives:
            if d.state in TORQUE_STATES:
                d.inject_fault(obj.EMCY_DEVICE_HARDWARE, now, b"PLANT")

    def _torque_changing(self, now: float) -> None:
        """A drive's torque is about to change between SYNCs: in realtime the plant first
        integrates up to now with the torques as they were."""
        if not self.lockstep and self._t_plant is not None:
            self._advance_to(now)

    def _sample(self) -> None:
        """Measure the plant (t_k) into each drive's units (its 0x608F)."""
        if not self._plant_frozen:
            self.plant.measure(self._q_meas, self._qd_meas)
        q = self._q_meas
        qd = self._qd_meas
        pos = self._pos
        vel = self._vel
        enc_dir, enc_off = self._enc_dir, self._enc_off
        for i, d in enumerate(self.drives):
            cpr = d.counts_per_rad * enc_dir[i]
            pos[i] = math.floor(q[i] * cpr + 0.5) + enc_off[i]
            vel[i] = math.floor(qd[i] * cpr + 0.5)
