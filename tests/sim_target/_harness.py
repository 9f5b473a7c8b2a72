"""A bus-less harness around one `EmulatedDrive`: frames in through its handlers, frames out
recorded, time advanced by hand, timers run explicitly. SDO requests are built here byte by
byte from CiA 301 (not with the library the drive uses), so a codec bug cannot cancel out."""

from __future__ import annotations

import struct
from dataclasses import dataclass

from drivers import cia402
from drivers import objects as obj
from sim_target.drive import EmulatedDrive, Scheduler
from sim_target.options import DriveOptions

S = cia402.State


class SdoAbortError(Exception):
    def __init__(self, code: int):
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


@dataclass
class Sent:
    can_id: int
    data: bytes
    t: float


class Harness:
    def __init__(
        self,
        node_id: int = 1,
        *,
        lockstep: bool = True,
        period_us: int = 1000,
        power_on: bool = True,
        **drive_options: object,
    ) -> None:
        self.sent: list[Sent] = []
        self.sched = Scheduler()
        self.t = 0.0
        self.torque_hook_calls: list[float] = []
        self.drive = EmulatedDrive(
            node_id,
            transmit=self._tx,
            scheduler=self.sched,
            options=DriveOptions(**drive_options),
            lockstep=lockstep,
            period_us=period_us,
            on_torque_change=self.torque_hook_calls.append,
        )
        self.node_id = node_id
        if power_on:
            self.drive.power_on(self.t)

    # -- frames ------------------------------------------------------------------------
    def _tx(self, node_id: int, can_id: int, data: bytes, now: float) -> None:
        assert node_id == self.node_id
        self.sent.append(Sent(can_id, bytes(data), now))

    def frames(self, can_id: int) -> list[bytes]:
        return [s.data for s in self.sent if s.can_id == can_id]

    def times(self, can_id: int) -> list[float]:
        return [s.t for s in self.sent if s.can_id == can_id]

    def clear(self) -> None:
        self.sent.clear()

    def advance(self, dt: float) -> None:
        """Move the clock, running every timer due on the way, in order."""
        end = self.t + dt
        while True:
            due = self.sched.next_due()
            if due > end:
                break
            self.t = max(self.t, due)
            self.sched.run_due(self.t)
        self.t = end

    def rx(self, can_id: int, data: bytes) -> None:
        handler = self.drive.rx_table().get(can_id)
        if handler is not None:
            handler(bytes(data), self.t)

    def nmt(self, command: int, node: int | None = None) -> None:
        self.drive.on_nmt(bytes((command, self.node_id if node is None else node)), self.t)

    def start(self) -> None:
        self.nmt(obj.NMT_START)

    def rpdo1(self, torque_permille: int, controlword: int) -> None:
        self.rx(obj.RPDO1_BASE + self.node_id, struct.pack("<hH", torque_permille, controlword))

    def sync(
        self, counter: int | None = None, pos: int | None = None, vel: int | None = None, dt: float = 1e-3
    ) -> None:
        self.advance(dt)
        d = self.drive
        if pos is not None or vel is not None:
            d.set_sample(
                d.position_counts if pos is None else pos, d.velocity_counts_s if vel is None else vel
            )
        d.on_sync(b"" if counter is None else bytes((counter,)), self.t)

    # -- SDO, hand-built expedited transfers (CiA 301 7.2.4.3) --------------------------
    def _sdo(self, request: bytes) -> bytes:
        n = len(self.sent)
        self.drive.on_sdo(request, self.t)
        replies = [s.data for s in self.sent[n:] if s.can_id == obj.SDO_TX_BASE + self.node_id]
        assert len(replies) == 1, f"expected one SDO reply, got {replies}"
        return replies[0]

    def write(self, index: int, sub: int, value: int, size: int, signed: bool = False) -> None:
        payload = value.to_bytes(size, "little", signed=signed).ljust(4, b"\x00")
        cmd = 0x23 | ((4 - size) << 2)
        reply = self._sdo(bytes((cmd,)) + struct.pack("<HB", index, sub) + payload)
        if reply[0] == 0x80:
            raise SdoAbortError(struct.unpack_from("<I", reply, 4)[0])
        assert reply[0] == 0x60 and reply[1:4] == struct.pack("<HB", index, sub), reply.hex()

    def read(self, index: int, sub: int = 0, signed: bool = False) -> int:
        reply = self._sdo(bytes((0x40,)) + struct.pack("<HB", index, sub) + b"\x00" * 4)
        if reply[0] == 0x80:
            raise SdoAbortError(struct.unpack_from("<I", reply, 4)[0])
        assert reply[0] & 0xE3 == 0x43, reply.hex()  # expedited upload, size indicated
        size = 4 - ((reply[0] >> 2) & 3)
        return int.from_bytes(reply[4 : 4 + size], "little", signed=signed)

    def open_map(self, map_index: int) -> None:
        """CiA 301 re-mapping steps 1-2: the PDO made invalid (COB-ID bit 31), then sub 0 = 0."""
        comm = map_index - 0x200  # 0x16xx -> 0x14xx, 0x1Axx -> 0x18xx
        cob = self.read(comm, obj.PDO_COMM_COB_ID)
        self.write(comm, obj.PDO_COMM_COB_ID, cob | obj.PDO_COB_ID_INVALID, 4)
        self.write(map_index, 0, 0, 1)

    def cw(self, controlword: int) -> None:
        self.write(obj.CONTROLWORD, 0, controlword, 2)

    def mode(self, mode: int) -> None:
        self.write(obj.MODES_OF_OPERATION, 0, mode, 1, signed=True)

    # -- walking the state machine (by SDO: actuated at once) ---------------------------
    def walk(self, target: S) -> None:
        """Bring the drive to `target` with the controlwords of the master's tables."""
        d = self.drive
        if target is S.FAULT:
            d.inject_fault(obj.EMCY_GENERIC, self.t)
            assert d.state is S.FAULT
            return
        if target is S.QUICK_STOP_ACTIVE:
            self.walk(S.OPERATION_ENABLED)
            self.cw(cia402.controlword_for(cia402.Command.QUICK_STOP))
            assert d.state is S.QUICK_STOP_ACTIVE, d.state
            return
        if d.state is S.FAULT:
            self.cw(0)
            self.cw(cia402.controlword_for(cia402.Command.FAULT_RESET))
        path = {
            S.SWITCH_ON_DISABLED: [],
            S.READY_TO_SWITCH_ON: [cia402.Command.SHUTDOWN],
            S.SWITCHED_ON: [cia402.Command.SHUTDOWN, cia402.Command.SWITCH_ON],
            S.OPERATION_ENABLED: [
                cia402.Command.SHUTDOWN,
                cia402.Command.SWITCH_ON,
                cia402.Command.ENABLE_OPERATION,
            ],
        }[target]
        if d.state is not S.SWITCH_ON_DISABLED and target is not S.OPERATION_ENABLED:
            self.cw(cia402.controlword_for(cia402.Command.DISABLE_VOLTAGE))
        for command in path:
            if d.state is target:
                break
            self.cw(cia402.controlword_for(command))
        assert d.state is target, d.state
