"""A minimal, hand-written CAN master for deterministic emulator tests on a `virtual` bus:
frames are built byte by byte from CiA 301/402 here, and the emulator is pumped with
`run_once()` in the test's own thread, so every cycle happens in a known order."""

from __future__ import annotations

import itertools
import struct

import can
import numpy as np

from drivers import objects as obj
from sim_target.emulator import DeltaEmulator
from sim_target.options import EmulatorOptions

_channels = itertools.count()


def channel_name(tag: str) -> str:
    # python-can's virtual channel registry is global: one channel per test.
    return f"sim-target-test-{tag}-{next(_channels)}"


class RecordingPlant:
    """The real DeltaPlant, with every advance() recorded (torque, dt); a hold (brakes engaged
    while the drives are not enabled) is recorded with a zero torque."""

    def __init__(self, plant) -> None:
        self._plant = plant
        self.calls: list[tuple[np.ndarray, float]] = []

    def advance(self, tau_nm: np.ndarray, dt: float) -> None:
        self.calls.append((tau_nm.copy(), dt))
        self._plant.advance(tau_nm, dt)

    def hold(self, dt: float) -> None:
        self.calls.append((np.zeros(3), dt))
        self._plant.hold(dt)

    def __getattr__(self, name: str):
        return getattr(self._plant, name)


class RawMaster:
    def __init__(
        self,
        options: EmulatorOptions | None = None,
        *,
        record: bool = False,
        tag: str = "raw",
        clock=None,
    ):
        ch = channel_name(tag)
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.emu_bus = can.Bus(interface="virtual", channel=ch)
        kw = {} if clock is None else {"clock": clock}
        self.emu = DeltaEmulator(self.emu_bus, options or EmulatorOptions(), **kw)
        if record:
            self.emu.plant = RecordingPlant(self.emu.plant)
        self.nodes = self.emu.options.node_ids
        self.rx: list[can.Message] = []
        self.pump()

    def close(self) -> None:
        self.emu.stop()
        self.bus.shutdown()
        self.emu_bus.shutdown()

    # -- frames -------------------------------------------------------------------------
    def send(self, can_id: int, data: bytes, **kw) -> None:
        kw.setdefault("is_extended_id", False)
        self.bus.send(can.Message(arbitration_id=can_id, data=data, **kw))

    def pump(self) -> list[can.Message]:
        """Let the emulator process everything sent so far; return what came back."""
        while self.emu.run_once(0.0):
            pass
        out = []
        while (m := self.bus.recv(0.0)) is not None:
            out.append(m)
        self.rx.extend(out)
        return out

    def frames(self, can_id: int, msgs: list[can.Message] | None = None) -> list[bytes]:
        return [bytes(m.data) for m in (self.rx if msgs is None else msgs) if m.arbitration_id == can_id]

    def nmt(self, command: int, node: int = 0) -> None:
        self.send(obj.NMT_COB_ID, bytes((command, node)))
        self.pump()

    def sdo_write(
        self, node: int, index: int, sub: int, value: int, size: int, signed: bool = False
    ) -> bytes:
        cmd = 0x23 | ((4 - size) << 2)
        payload = value.to_bytes(size, "little", signed=signed).ljust(4, b"\x00")
        self.send(obj.SDO_RX_BASE + node, bytes((cmd,)) + struct.pack("<HB", index, sub) + payload)
        (reply,) = self.frames(obj.SDO_TX_BASE + node, self.pump())
        return reply

    def sdo_read(self, node: int, index: int, sub: int = 0, signed: bool = False) -> int:
        self.send(obj.SDO_RX_BASE + node, bytes((0x40,)) + struct.pack("<HB", index, sub) + bytes(4))
        (reply,) = self.frames(obj.SDO_TX_BASE + node, self.pump())
        assert reply[0] & 0xE3 == 0x43, reply.hex()
        size = 4 - ((reply[0] >> 2) & 3)
        return int.from_bytes(reply[4 : 4 + size], "little", signed=signed)

    def cycle(
        self, torques: tuple[int, int, int] = (0, 0, 0), cw: int = 0x000F, counter: int | None = None
    ) -> list[can.Message]:
        """One lockstep cycle: the RPDOs for the next SYNC, then the SYNC; returns the replies."""
        for node, t in zip(self.nodes, torques, strict=True):
            self.send(obj.RPDO1_BASE + node, struct.pack("<hH", t, cw))
        self.send(obj.SYNC_COB_ID, b"" if counter is None else bytes((counter,)))
        return self.pump()

    def bring_up(self) -> None:
        """NMT start, mode 10, then the 402 walk (one transition per cycle)."""
        for node in self.nodes:
            assert self.sdo_write(node, obj.MODES_OF_OPERATION, 0, 10, 1)[0] == 0x60
        self.nmt(obj.NMT_START)
        for cw in (0x0006, 0x0007, 0x000F):
            self.cycle(cw=cw)
        for d in self.emu.drives:
            assert d.state.name == "OPERATION_ENABLED", d.state

    def pos_vel(self, msgs: list[can.Message]) -> dict[int, tuple[int, int]]:
        out = {}
        for node in self.nodes:
            (f,) = self.frames(obj.TPDO1_BASE + node, msgs)
            out[node] = struct.unpack("<ii", f)
        return out
