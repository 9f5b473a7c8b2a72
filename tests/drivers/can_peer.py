"""A scripted CAN peer for the transport contract suite and the benchmark.

Runs in a thread (virtual bus, in-process) or as its own process (udp_multicast, socketcan):

    python -m tests.drivers.can_peer --interface udp_multicast --port 45123

It answers SYNC (0x080) with one TPDO1 (0x180 + node) per configured node, with bytes written
by hand here (little-endian INTEGER32 position = 1000 * counter + node, velocity = -node *
counter), and obeys control frames on the extended id CTRL (all other traffic is ignored):

  [0x01, nodes_mask, mode, node, delay_lo, delay_hi]  configure (reply [0x01]); modes:
        0 normal, 1 skip `node`, 2 `node` malformed (7 bytes), 3 `node` twice,
        4 `node` late (sent `delay` ms after the others), 5 junk after the TPDOs
        (EMCY of node 2, heartbeat of node 1, a 2-byte heartbeat of node 3, id 0x6E1,
        an extended id, a statusword TPDO2 0x0237 of node 1)
  [0x02, ...]          echo the payload back on ECHO_ID (ordering)
  [0x03, n]            send n frames [seq_lo, seq_hi] on BURST_ID (ordering the other way)
  [0x04]               ping: reply [0x04] on REPLY_ID
  [0x06]               stats: reply [0x06, own_lo, own_hi, sync_lo, sync_hi] (own = frames the
                       peer received that it had sent itself: must stay 0)
  [0x07, node, variant] host a canopen LocalNode with our EDS as `node` (reply [0x07]):
                       variant 0 as shipped, 1 device type 0x00000191 (a CiA 401 I/O module),
                       2 vendor id 0x0BADCAFE; its SDO server and NMT slave are fed by this
                       loop through canopen's `Network.notify` (no Notifier thread)
  [0x05]               quit
"""

from __future__ import annotations

import argparse
import struct
import sys
import threading
import time

import can

CTRL_ID = 0x1FFF_F000
REPLY_ID = 0x1FFF_F001
ECHO_ID = 0x1FFF_F002
BURST_ID = 0x1FFF_F003
PEER_IDS = {REPLY_ID, ECHO_ID, BURST_ID}

MODE_NORMAL, MODE_SKIP, MODE_MALFORMED, MODE_DUPLICATE, MODE_LATE, MODE_JUNK = range(6)


def _msg(can_id: int, data: bytes, extended: bool | None = None) -> can.Message:
    return can.Message(
        arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF if extended is None else extended
    )


def tpdo1_bytes(counter: int, node: int) -> bytes:
    # Written out by hand, not with drivers.layouts: position 1000*counter + node, velocity -node*counter.
    return struct.pack("<ii", 1000 * counter + node, -node * counter)


class Peer:
    def __init__(self, bus: can.BusABC, nodes=(1, 2, 3)) -> None:
        self.bus = bus
        self.nodes = tuple(nodes)
        self.mode = MODE_NORMAL
        self.target = 0
        self.delay_s = 0.0
        self.syncs = 0
        self.own_seen = 0
        self._sent_ids: set[int] = set()
        self._tpdo_msgs = {n: _msg(0x180 + n, bytes(8)) for n in range(1, 8)}
        self.network = None
        self.local_nodes = {}

    def host_local_node(self, node: int, variant: int) -> None:
        import canopen

        from drivers.eds import load_od

        if self.network is None:
            self.network = canopen.Network(self.bus)  # no connect(): this loop feeds notify()
        local = canopen.LocalNode(node, load_od(node))
        if variant == 1:
            local.data_store.setdefault(0x1000, {})[0] = (0x0000_0191).to_bytes(4, "little")
        elif variant == 2:
            local.data_store.setdefault(0x1018, {})[1] = (0x0BAD_CAFE).to_bytes(4, "little")

        def mirror_mode(index, subindex, od, data):
            if index == 0x6060:
                local.data_store.setdefault(0x6061, {})[0] = bytes(data)

        local.add_write_callback(mirror_mode)
        self.network.add_node(local)
        self.local_nodes[node] = local

    def send(self, msg: can.Message) -> None:
        self._sent_ids.add(msg.arbitration_id)
        self.bus.send(msg)

    def on_sync(self, data: bytes) -> None:
        self.syncs += 1
        counter = data[0] if data else self.syncs
        late = None
        for n in self.nodes:
            payload = tpdo1_bytes(counter, n)
            if n == self.target and self.mode == MODE_SKIP:
                continue
            if n == self.target and self.mode == MODE_MALFORMED:
                payload = payload[:7]
            if n == self.target and self.mode == MODE_LATE:
                late = payload
                continue
            m = self._tpdo_msgs[n]
            m.data = bytearray(payload)
            m.dlc = len(payload)
            self.send(m)
            if n == self.target and self.mode == MODE_DUPLICATE:
                self.send(m)
        if late is not None:
            time.sleep(self.delay_s)
            self.send(_msg(0x180 + self.target, late))
        if self.mode == MODE_JUNK:
            self.send(_msg(0x082, struct.pack("<HB5s", 0x8130, 0x11, b"\x02")))  # EMCY node 2
            self.send(_msg(0x701, b"\x05"))  # heartbeat node 1 operational
            self.send(_msg(0x703, b"\x05\x00"))  # heartbeat with the wrong length
            self.send(_msg(0x6E1, b"\x01\x02"))  # an id nobody uses
            self.send(_msg(0x0ABCDE, b"\x00", extended=True))
            self.send(_msg(0x281, struct.pack("<H", 0x0237)))  # statusword TPDO2 node 1

    def on_ctrl(self, data: bytes) -> bool:
        op = data[0] if data else 0
        if op == 0x01:
            mask, self.mode, self.target = data[1], data[2], data[3]
            self.delay_s = (data[4] | data[5] << 8) / 1000.0
            self.nodes = tuple(n for n in range(1, 8) if mask >> (n - 1) & 1)
            self.send(_msg(REPLY_ID, b"\x01"))
        elif op == 0x02:
            self.send(_msg(ECHO_ID, bytes(data[1:])))
        elif op == 0x03:
            for seq in range(data[1]):
                self.send(_msg(BURST_ID, struct.pack("<H", seq)))
        elif op == 0x04:
            self.send(_msg(REPLY_ID, b"\x04"))
        elif op == 0x06:
            self.send(_msg(REPLY_ID, struct.pack("<BHH", 0x06, self.own_seen & 0xFFFF, self.syncs & 0xFFFF)))
        elif op == 0x07:
            self.host_local_node(data[1], data[2])
            self.send(_msg(REPLY_ID, b"\x07"))
        elif op == 0x05:
            return False
        return True

    def run(self, stop: threading.Event | None = None, max_seconds: float = 120.0) -> None:
        end = time.monotonic() + max_seconds
        while time.monotonic() < end and not (stop and stop.is_set()):
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            if msg.arbitration_id in PEER_IDS or (
                msg.arbitration_id in self._sent_ids and msg.arbitration_id != CTRL_ID
            ):
                self.own_seen += 1  # our own frame came back: the filter failed
                continue
            if msg.is_extended_id and msg.arbitration_id == CTRL_ID:
                if not self.on_ctrl(bytes(msg.data)):
                    break
                continue
            if not msg.is_extended_id and msg.arbitration_id == 0x080:
                self.on_sync(bytes(msg.data))
            if self.network is not None and not msg.is_extended_id and not msg.is_error_frame:
                self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        for local in self.local_nodes.values():
            local.nmt.stop_heartbeat()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interface", required=True)
    ap.add_argument("--channel", default="")
    ap.add_argument("--port", type=int, default=None, help="udp_multicast port")
    ap.add_argument("--max-seconds", type=float, default=120.0)
    args = ap.parse_args(argv)
    from drivers.bus import BusConfig, open_bus

    extra = {"port": args.port} if args.port else {}
    bus = open_bus(BusConfig(interface=args.interface, channel=args.channel, extra=extra))
    try:
        Peer(bus).run(max_seconds=args.max_seconds)
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
