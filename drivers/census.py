"""What is already on the bus before a master starts: a short listen, then a verdict.

A master that brings up drives on a bus where something else talks (an orphaned sim-target,
another user's master on the same udp_multicast port, a second tool on the rig's CAN) fails
later with a misleading error ("is node 1 powered?") or, worse, works against the wrong
drives. So the master listens first, for a short window and before it sends anything (and,
when it starts its own emulator, before starting it), and refuses to start if it hears a sign
of someone else.

    census = listen(bus, 0.35)
    problems = foreign_traffic(census, node_ids=(1, 2, 3), master_node_id=0x70, drives_present=False)

`classify` is pure (frames in, a `Census` out), `foreign_traffic` is pure (a census and what
this master expects, a list of sentences out); only `listen` touches the bus.

What counts as foreign:
- always: a SYNC producer (0x080), NMT commands (0x000), SDO traffic to or from the drives
  (0x600 + id, 0x580 + id), RPDOs of the drives (a master's commands), the heartbeat of this
  master's own node id, and heartbeats of ids that are neither the drives nor listed as other
  devices of the rig (another master);
- when nothing of the rig is supposed to be on the bus yet (it starts its own emulator):
  anything from the drives' ids too (heartbeats, boot-ups, TPDOs, EMCY);
- with real drives (or an external sim-target) their own heartbeats are expected; then two
  producers for one id are foreign: two boot-ups, heartbeats more than one producer at the
  configured period can send (by 1.5 frames), or states that alternate (A, B, A).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import can

from drivers import objects as obj

__all__ = ["Census", "NodeHeard", "classify", "foreign_traffic", "listen"]

NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}


@dataclass
class NodeHeard:
    """Heartbeats and boot-ups of one node id (0x700 + id) in the window."""

    node: int
    heartbeats: int = 0  # frames with a state other than boot-up
    bootups: int = 0
    states: list[int] = field(default_factory=list)  # every state byte, in order (boot-up = 0)
    first_s: float = 0.0
    last_s: float = 0.0

    @property
    def frames(self) -> int:
        return self.heartbeats + self.bootups

    @property
    def state_name(self) -> str:
        s = self.states[-1] if self.states else 0
        return NMT_STATES.get(s, f"0x{s:02X}")

    def alternates(self) -> bool:
        """States that go A, B, A: two producers answering for one id."""
        seen: list[int] = []
        for s in self.states:
            if s == 0:  # a boot-up is a change of state of one producer
                continue
            if not seen or seen[-1] != s:
                if s in seen:
                    return True
                seen.append(s)
        return False


@dataclass
class Census:
    """Every frame heard in `window_s`, by COB-ID, with the heartbeats by node."""

    window_s: float
    frames: int = 0
    by_cob: Counter = field(default_factory=Counter)
    nodes: dict[int, NodeHeard] = field(default_factory=dict)

    @property
    def quiet(self) -> bool:
        return self.frames == 0

    def count(self, cob_ids: Iterable[int]) -> int:
        return sum(self.by_cob.get(c, 0) for c in cob_ids)

    def node_text(self, node: int) -> str:
        """E.g. "heartbeat 0x701, state operational, 3 frames in 0.35 s" (or boot-up)."""
        h = self.nodes[node]
        what = "heartbeat" if h.heartbeats else "boot-up"
        extra = f", {h.bootups} boot-up{'s' if h.bootups != 1 else ''}" if h.heartbeats and h.bootups else ""
        return (
            f"{what} 0x{obj.HEARTBEAT_BASE + node:03X}, state {h.state_name}{extra}, "
            f"{h.frames} frame{'s' if h.frames != 1 else ''} in {self.window_s:.2f} s"
        )


def classify(frames: Iterable[tuple[float, int, bytes]], window_s: float) -> Census:
    """A census of (time [s], COB-ID, data) frames heard in a window of `window_s`."""
    c = Census(window_s=window_s)
    for t, cob, data in frames:
        c.frames += 1
        c.by_cob[cob] += 1
        if obj.HEARTBEAT_BASE < cob <= obj.HEARTBEAT_BASE + obj.NODE_ID_MAX and len(data) >= 1:
            node = cob - obj.HEARTBEAT_BASE
            h = c.nodes.get(node)
            if h is None:
                h = c.nodes[node] = NodeHeard(node, first_s=t)
            state = data[0] & 0x7F  # bit 7: the toggle bit of node guarding
            if state == 0:
                h.bootups += 1
            else:
                h.heartbeats += 1
            h.states.append(state)
            h.last_s = t
    return c


def listen(bus: can.BusABC, window_s: float) -> Census:
    """Receive everything for `window_s` seconds (sending nothing) and classify it. Frames
    this bus sent itself are not heard (is_rx False frames are skipped)."""
    frames: list[tuple[float, int, bytes]] = []
    end = time.monotonic() + window_s
    while True:
        left = end - time.monotonic()
        if left <= 0:
            break
        msg = bus.recv(min(left, 0.05))
        if msg is None or not msg.is_rx or msg.is_error_frame or msg.is_extended_id:
            continue
        frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))
    return classify(frames, window_s)


def _frames(n: int) -> str:
    return f"{n} frame{'s' if n != 1 else ''}"


def _ids(cobs: list[tuple[int, int]]) -> str:
    return ", ".join(f"0x{cob:03X} x {n}" for cob, n in cobs)


def foreign_traffic(
    census: Census,
    *,
    node_ids: Iterable[int],
    master_node_id: int | None,
    drives_present: bool,
    rpdo_cob_ids: Iterable[int] = (),
    heartbeat_ms: int = 0,
    other_node_ids: Iterable[int] = (),
) -> list[str]:
    """Sentences naming each sign of another master or device on the bus ([] if none).

    `drives_present`: the drives are supposed to be on the bus already (real drives, an
    external sim-target); False when the rig is about to start its own emulator.
    `rpdo_cob_ids`: the COB-IDs of this master's commands. `heartbeat_ms`: the drives'
    configured heartbeat period (0: unknown, no rate check)."""
    ids = tuple(node_ids)
    others = set(other_node_ids)
    w = census.window_s
    out: list[str] = []
    n = census.by_cob.get(obj.SYNC_COB_ID, 0)
    if n:
        out.append(f"a SYNC producer is on the bus (0x080, {_frames(n)} in {w:.2f} s): another master")
    n = census.by_cob.get(obj.NMT_COB_ID, 0)
    if n:
        out.append(f"NMT commands are on the bus (0x000, {_frames(n)} in {w:.2f} s): another master")
    if master_node_id is not None and master_node_id in census.nodes:
        out.append(
            f"another master is on the bus: {census.node_text(master_node_id)} on this master's own "
            f"node id 0x{master_node_id:02X} (drives.master_node_id)"
        )
    for node in sorted(census.nodes):
        if node == master_node_id:
            continue
        if node in ids:
            h = census.nodes[node]
            if not drives_present:
                out.append(f"node {node} is already on the bus ({census.node_text(node)})")
                continue
            signs = []
            if h.bootups >= 2:
                signs.append(f"{h.bootups} boot-ups")
            if heartbeat_ms > 0:
                # One producer sends at most floor(W / P) + 1 in a window W (one more with
                # jitter); two send at least 2 floor(W / P).
                one = w * 1000.0 / heartbeat_ms + 1.0
                if h.heartbeats >= one + 1.5:
                    signs.append(
                        f"{h.heartbeats} heartbeats where one producer at drives.heartbeat_ms = "
                        f"{heartbeat_ms} sends at most {int(one)}"
                    )
            if h.alternates():
                states = "/".join(NMT_STATES.get(s, f"0x{s:02X}") for s in dict.fromkeys(h.states) if s)
                signs.append(f"alternating states {states}")
            if signs:
                out.append(
                    f"two devices answer for node {node} ({census.node_text(node)}: {'; '.join(signs)})"
                )
        elif node not in others:
            out.append(
                f"node {node}, not one of this rig's drives {list(ids)}, is on the bus "
                f"({census.node_text(node)}): another master or emulator (a device of this rig? "
                "list it in drives.other_node_ids)"
            )
    sdo = [
        (c, census.by_cob[c])
        for base in (obj.SDO_RX_BASE, obj.SDO_TX_BASE)
        for c in (base + i for i in ids)
        if census.by_cob.get(c)
    ]
    if sdo:
        out.append(f"SDO traffic with the drives is on the bus ({_ids(sdo)}): another master")
    rpdo = [(c, census.by_cob[c]) for c in sorted(set(rpdo_cob_ids)) if census.by_cob.get(c)]
    if rpdo:
        out.append(f"commands (RPDOs) to the drives are on the bus ({_ids(rpdo)}): another master")
    if not drives_present:
        own = [
            (c, census.by_cob[c])
            for base in (obj.TPDO1_BASE, obj.TPDO2_BASE, obj.EMCY_BASE)
            for c in (base + i for i in ids)
            if census.by_cob.get(c)
        ]
        own = [x for x in own if x[0] not in dict(rpdo)]
        if own:
            out.append(f"the drives' TPDO/EMCY COB-IDs are already in use ({_ids(own)})")
    return out
