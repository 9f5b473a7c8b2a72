"""Opening a python-can bus from configuration, for every python-can interface.

`open_bus(BusConfig(...))` calls `can.Bus(**kwargs)`, so socketcan (can0, vcan0), virtual,
udp_multicast, pcan, kvaser and the rest all work with the same code; `extra` passes
interface-specific options through untouched (udp_multicast `port`, pcan `data_bitrate`
timings, virtual `rx_queue_size`, ...). Every failure to open becomes a `BusOpenError` that
names the interface, the channel and the cause, with a hint where the cause is common.

udp_multicast, two rules of this project:
- Only interface-local IPv6 groups (scope nibble 1, e.g. `LOCAL_MULTICAST_GROUP`) are allowed
  by default: python-can's default groups (ff15::/IPv4 239.x) reach the LAN. Set
  `allow_non_local_multicast` to use them deliberately.
- A udp_multicast socket receives its own datagrams (multicast loopback), and python-can
  refuses `receive_own_messages`. The bus returned here is wrapped in `OwnFrameFilterBus`,
  which sends from a UDP socket of its own (an ephemeral source port, not python-can's
  receiving socket, which every bus on the group shares with the group's port) and drops
  received datagrams whose source port is that socket's. No python-can message field is
  touched: the datagram is python-can's own `pack_message(msg)`, so every other python-can
  receiver and every log writer sees the frame as python-can wrote it.
  `receive_own_messages=True` delivers own frames instead, with `is_rx=False`, as socketcan
  and virtual do.
- Both sockets are bound to the group's address (`bind_to_group`), never to the wildcard
  address python-can binds to: a unicast datagram from anywhere to the bus's port would
  reach the bus there (a forged TPDO to the master, a forged RPDO to the emulator).
"""

from __future__ import annotations

import contextlib
import copy
import errno
import hashlib
import ipaddress
import os
import socket
import struct
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import can
from can.interfaces.udp_multicast.bus import SO_TIMESTAMPNS as _SO_TIMESTAMPNS
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from drivers.errors import BusConfigError, BusOpenError

LOCAL_MULTICAST_GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"  # interface-local scope
PYTHON_CAN_UDP_PORT = 43113  # python-can's udp_multicast default: every bus of every user meets there
# The range of the derived udp_multicast ports (`udp_port_for`): below Linux's ephemeral range
# (32768-60999, where any socket bound to port 0 may sit, python-can's 43113 included) and
# above the ports of common services; a port in use elsewhere makes the bus fail to open
# with the port in the message, and [can] port pins another.
DERIVED_PORT_MIN, DERIVED_PORT_MAX = 20000, 32767


def udp_port_for(name: str, uid: int | None = None) -> int:
    """A udp_multicast port for `name` (a rig's name) and a user id (default: this process's
    real uid): a stable hash into DERIVED_PORT_MIN..DERIVED_PORT_MAX, the same in every
    process, so a master and the sim-target of one rig meet on one port without configuring
    it, and other rigs and other users land elsewhere (two keys share a port with probability
    1/12768: the master's bus census reports it then)."""
    if uid is None:
        uid = os.getuid()
    digest = hashlib.sha256(f"delta-hil:{uid}:{name}".encode()).digest()
    span = DERIVED_PORT_MAX - DERIVED_PORT_MIN + 1
    return DERIVED_PORT_MIN + int.from_bytes(digest[:8], "little") % span


# Keys that BusConfig sets itself; `extra` must not override them silently.
_OWN_KEYS = frozenset({"interface", "channel", "bitrate", "fd", "data_bitrate", "receive_own_messages"})


@dataclass
class BusConfig:
    interface: str = field(
        default="virtual",
        metadata={"help": "python-can interface: socketcan, virtual, udp_multicast, pcan, kvaser, ..."},
    )
    channel: str | int = field(
        default="",
        metadata={
            "help": "python-can channel: can0 / vcan0 (socketcan), a name (virtual; empty: "
            "'delta-hil'), a multicast group (udp_multicast; empty: the interface-local group), "
            "PCAN_USBBUS1, 0 (kvaser); empty elsewhere: python-can's own configuration"
        },
    )
    bitrate: int = field(
        default=1_000_000, metadata={"range": (10_000, 1_000_000), "help": "nominal bit rate [bit/s]"}
    )
    fd: bool = field(default=False, metadata={"help": "CAN FD (the drives must support it)"})
    data_bitrate: int = field(
        default=0,
        metadata={"range": (0, 12_000_000), "help": "CAN FD data phase bit rate [bit/s]; 0: not set"},
    )
    receive_own_messages: bool = field(
        default=False, metadata={"help": "deliver frames this bus sent back to it (is_rx=False)"}
    )
    port: int | None = field(
        default=None,
        metadata={
            "range": (0, 65535),
            "help": "udp_multicast UDP port (other interfaces ignore it). Unset: in a rig config, "
            f"derived from the user id and rig.name ({DERIVED_PORT_MIN}-{DERIVED_PORT_MAX}, "
            "the same for the master and its sim-target), elsewhere python-can's "
            f"{PYTHON_CAN_UDP_PORT}; 0: a free port picked when the rig starts its own emulator",
        },
    )
    allow_non_local_multicast: bool = field(
        default=False,
        metadata={"help": "udp_multicast: allow groups that leave the host (ff15::, IPv4 239.x ...)"},
    )
    extra: dict[str, str | int | float | bool] = field(
        default_factory=dict, metadata={"help": "further keyword arguments passed to can.Bus"}
    )

    def __post_init__(self) -> None:
        if not isinstance(self.interface, str) or not self.interface:
            raise BusConfigError(f"interface must be a non-empty string, got {self.interface!r}")
        if not 10_000 <= self.bitrate <= 1_000_000:
            raise BusConfigError(f"bitrate must be 10000..1000000 bit/s, got {self.bitrate}")
        if self.data_bitrate and not self.fd:
            raise BusConfigError("data_bitrate is set but fd is false: set fd = true for CAN FD")
        clash = _OWN_KEYS & set(self.extra)
        if clash:
            raise BusConfigError(
                f"extra sets {sorted(clash)}, which are BusConfig fields: set them there instead"
            )
        if self.port is not None and "port" in self.extra:
            raise BusConfigError(
                f"port is set twice (port = {self.port}, extra.port = {self.extra['port']}): set port only"
            )
        if self.port is not None and not 0 <= self.port <= 65535:
            raise BusConfigError(f"port must be 0..65535, got {self.port}")

    @property
    def udp_port(self) -> int | None:
        """The udp_multicast port this config names (port, else extra.port), None if neither."""
        if self.port is not None:
            return self.port
        p = self.extra.get("port")
        return int(p) if isinstance(p, int) and not isinstance(p, bool) else None

    def describe(self) -> str:
        """The bus in a few words, for messages: "udp_multicast port 43113", "virtual delta-hil"."""
        if self.interface == "udp_multicast":
            port = self.udp_port
            return f"udp_multicast port {PYTHON_CAN_UDP_PORT if port is None else port}"
        return f"{self.interface} {_channel_of(self) or ''}".rstrip()


def _channel_of(cfg: BusConfig) -> str | int | None:
    if cfg.channel != "":
        return cfg.channel
    if cfg.interface == "udp_multicast":
        return LOCAL_MULTICAST_GROUP
    if cfg.interface == "virtual":
        return "delta-hil"
    return None  # python-can takes it from its config file / environment


def check_multicast_group(group: str, allow_non_local: bool = False) -> None:
    """Refuse a udp_multicast group whose datagrams would leave this host."""
    try:
        addr = ipaddress.ip_address(str(group).split("%")[0])
    except ValueError as exc:
        raise BusConfigError(
            f"udp_multicast channel {group!r} is not an IP address: use the interface-local "
            f"group {LOCAL_MULTICAST_GROUP}"
        ) from exc
    if not addr.is_multicast:
        raise BusConfigError(f"udp_multicast channel {group} is not a multicast address")
    if allow_non_local:
        return
    # IPv6 multicast: ffXS::, S = scope; 1 = interface-local (never sent on any link).
    if addr.version == 6 and (int(addr) >> 112) & 0xF == 1:
        return
    raise BusConfigError(
        f"udp_multicast group {group} is not interface-local: its datagrams leave this host "
        f"(IPv4 and ff12/ff15 groups go out on the network interface, hop limit or not). Use "
        f"{LOCAL_MULTICAST_GROUP}, or set allow_non_local_multicast = true to use it on purpose"
    )


def bus_kwargs(cfg: BusConfig) -> dict[str, Any]:
    """The keyword arguments `open_bus` passes to `can.Bus` (udp_multicast: before wrapping)."""
    kwargs: dict[str, Any] = {
        "interface": cfg.interface,
        "channel": _channel_of(cfg),
        "bitrate": cfg.bitrate,
        "fd": cfg.fd,
        # udp_multicast refuses True; OwnFrameFilterBus provides the semantics there.
        "receive_own_messages": cfg.receive_own_messages and cfg.interface != "udp_multicast",
    }
    if cfg.fd and cfg.data_bitrate:
        kwargs["data_bitrate"] = cfg.data_bitrate
    kwargs.update(cfg.extra)
    if cfg.interface == "udp_multicast" and cfg.port is not None:
        kwargs["port"] = cfg.port
    return kwargs


def _hint(cfg: BusConfig, channel: object, exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    if isinstance(exc, can.CanInterfaceNotImplementedError) and "msgpack" in str(exc):
        return f"{text}; the udp_multicast interface needs the msgpack package (pip install msgpack)"
    if isinstance(exc, can.CanInterfaceNotImplementedError) and "Unknown interface" in str(exc):
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        return f"{text}; python-can knows: {known}"
    if isinstance(exc, OSError) and cfg.interface == "socketcan":
        if exc.errno == errno.EAFNOSUPPORT:
            return (
                f"{text}; this kernel has no SocketCAN (CONFIG_CAN off or the can/can_raw modules "
                "not loaded): use a Linux host with SocketCAN, or run scripts/setup-vcan.sh there "
                "for a virtual vcan0"
            )
        if exc.errno == errno.ENODEV:
            return (
                f"{text}; there is no network interface {channel!r}: for a virtual one run "
                "scripts/setup-vcan.sh, for an adapter check `ip -details link`"
            )
        if exc.errno == errno.ENETDOWN:
            return f"{text}; the interface is down: ip link set up {channel}"
    if isinstance(exc, OSError) and "library not found" in str(exc):
        return f"{text}; the vendor driver library of {cfg.interface} is not installed"
    return text


def open_bus(cfg: BusConfig) -> can.BusABC:
    """Open the configured bus with `can.Bus(**kwargs)`; `BusOpenError` if it cannot be opened.

    udp_multicast buses come back wrapped in `OwnFrameFilterBus` (see the module docstring)."""
    channel = _channel_of(cfg)
    if cfg.interface == "udp_multicast":
        check_multicast_group(str(channel), cfg.allow_non_local_multicast)
        if cfg.port == 0:
            raise BusConfigError(
                "udp_multicast port 0 (a free port) must be chosen before the bus opens: the rig "
                "picks one when it starts its own emulator; give a port to connect to an external one"
            )
    kwargs = bus_kwargs(cfg)
    try:
        if cfg.interface == "udp_multicast":
            with _python_can_binds_to_the_group():
                bus = can.Bus(**kwargs)
        else:
            bus = can.Bus(**kwargs)
    except Exception as exc:  # python-can raises CanError, OSError, even NameError (kvaser)
        raise BusOpenError(cfg.interface, channel, _hint(cfg, channel, exc)) from exc
    if cfg.interface == "udp_multicast":
        try:
            bind_to_group(bus)
        except OSError as exc:
            bus.shutdown()
            raise BusOpenError(cfg.interface, channel, f"cannot bind to the group: {exc}") from exc
        _enlarge_receive_buffer(bus)
        return OwnFrameFilterBus(bus, receive_own_messages=cfg.receive_own_messages, channel=channel)
    return bus


def interface_name(bus: object) -> str | None:
    """The python-can interface `bus` belongs to (a key of `can.interfaces.BACKENDS`:
    "socketcan", "virtual", "udp_multicast", ...), looking through this package's wrappers
    (`OwnFrameFilterBus`, `drivers.canlog.LoggedBus`: their `inner` bus). None for an object
    of no registered interface (a test double, a bus class python-can does not list).

    Matched by class: the bus is an instance of the class python-can registers for the
    interface (only modules already imported are looked at: a bus's module is)."""
    for _ in range(8):  # wrappers of wrappers, bounded
        inner = getattr(bus, "inner", None)
        if not isinstance(inner, can.BusABC):
            break
        bus = inner
    for name, (module, class_name) in can.interfaces.BACKENDS.items():
        cls = getattr(sys.modules.get(module), class_name, None)
        if isinstance(cls, type) and isinstance(bus, cls):
            return name
    return None


class TxMessage(can.Message):
    """A frame this stack sends (the cyclic SYNC/RPDO frames, the emulator's TPDOs).

    python-can's `virtual` interface delivers a `copy.deepcopy` of every frame to each other
    bus on the channel, and `can.Message.__deepcopy__` copies `data` through deepcopy's
    generic reduce path: ~3 of the ~4.5 us that a delivery costs, seven times a cycle. This
    makes the same copy (a plain `can.Message`, every field, its own bytearray) directly.
    Every other interface just reads the fields, as from any `can.Message`."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        channel = self.channel
        if not (channel is None or type(channel) is str or type(channel) is int):
            channel = copy.deepcopy(channel, memo)
        # Slot by slot, past Message.__init__ (its argument handling is half the cost).
        m = _new_message(can.Message)
        m.timestamp = self.timestamp
        m.arbitration_id = self.arbitration_id
        m.is_extended_id = self.is_extended_id
        m.is_remote_frame = self.is_remote_frame
        m.is_error_frame = self.is_error_frame
        m.channel = channel
        m.dlc = self.dlc
        m.data = bytearray(self.data)
        m.is_fd = self.is_fd
        m.is_rx = self.is_rx
        m.bitrate_switch = self.bitrate_switch
        m.error_state_indicator = self.error_state_indicator
        return m


_new_message = can.Message.__new__


UDP_RECEIVE_BUFFER_BYTES = 1 << 20


def group_interface(group: str) -> int:
    """The index of the interface a socket joins `group` on when it asks for none (python-can
    joins with index 0): the kernel's route for the group, as in /proc/net/ipv6_route (the
    longest prefix, then the lowest metric); 0 where that table is not there (not Linux)."""
    target = int(ipaddress.IPv6Address(group))
    best: tuple[int, int, str] | None = None
    try:
        with open("/proc/net/ipv6_route") as f:
            lines = f.read().splitlines()
    except OSError:
        return 0
    for line in lines:
        cells = line.split()
        if len(cells) < 10:
            continue
        dest, plen, metric, dev = int(cells[0], 16), int(cells[1], 16), int(cells[5], 16), cells[9]
        if plen and (dest ^ target) >> (128 - plen) == 0 and (best is None or (-plen, metric) < best[:2]):
            best = (-plen, metric, dev)
    if best is None:
        return 0
    try:
        return socket.if_nametoindex(best[2])
    except OSError:
        return 0


def group_address(multicast: Any, family: socket.AddressFamily | None = None) -> tuple:
    """The group's socket address: (group, port) for IPv4, (group, port, 0, interface) for
    IPv6, whose scoped groups (interface-local, link-local) need the interface to bind to.
    `family`: of the socket to bind (default: the bus's own socket's)."""
    if (family or multicast._socket.family) == socket.AF_INET6:
        return (multicast.group, multicast.port, 0, group_interface(multicast.group))
    return (multicast.group, multicast.port)


def group_socket(multicast: Any, family: socket.AddressFamily) -> socket.socket:
    """A socket configured as python-can configures its own
    (`GeneralPurposeUdpMulticastBus._create_socket`: hop limit, SO_REUSEADDR/PORT,
    SO_TIMESTAMPNS, the group joined) but bound to the group's address, on the interface the
    kernel joins the group on by default, instead of the wildcard (`("", port)`): a unicast
    datagram from the network to the port does not reach it. It is what python-can's
    `_create_socket` could do itself (`sock.bind(group address)` instead of
    `sock.bind(("", port))`, on the systems that allow binding to a multicast address, Linux
    and the BSDs)."""
    address = group_address(multicast, family)
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        hops = struct.pack("@I", multicast.hop_limit)
        if family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hops)
        else:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hops)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            multicast.timestamp_nanosecond = True  # python-can reads the stamps its recv asked for
        except OSError:
            multicast.timestamp_nanosecond = False
        sock.bind(address)
        group = socket.inet_pton(family, multicast.group)
        if family == socket.AF_INET6:
            request = group + struct.pack("@I", address[3])
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, request)
        else:
            request = group + struct.pack("@I", socket.INADDR_ANY)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, request)
    except OSError:
        sock.close()
        raise
    return sock


_GROUP_BIND_LOCK = threading.Lock()


@contextlib.contextmanager
def _python_can_binds_to_the_group() -> Iterator[None]:
    """While a udp_multicast bus opens: python-can's `_create_socket` is `group_socket`, so its
    socket is never bound to the wildcard address, not even for the moment before
    `bind_to_group` could replace it (a window in which a forged datagram would reach it)."""
    from can.interfaces.udp_multicast.bus import GeneralPurposeUdpMulticastBus as General

    with _GROUP_BIND_LOCK:
        original = General.__dict__.get("_create_socket")
        General._create_socket = lambda self, family: group_socket(self, family)  # type: ignore[method-assign]
        try:
            yield
        finally:
            General._create_socket = original  # type: ignore[method-assign]


def bind_to_group(bus: can.BusABC) -> None:
    """Make a python-can udp_multicast bus receive only its group (`group_socket`): its socket
    replaced by one bound to the group's address, unless it is bound there already (a bus
    opened by `open_bus`)."""
    multicast = getattr(bus, "_multicast", None)
    old = getattr(multicast, "_socket", None)
    if not isinstance(old, socket.socket):
        raise OSError(errno.ENOTSUP, f"{type(bus).__name__} has no python-can multicast socket")
    if old.getsockname()[0] == multicast.group:
        return
    sock = group_socket(multicast, old.family)
    multicast._socket = sock
    multicast._last_send_timeout = None  # python-can's send sets the new socket's timeout
    old.close()


def _udp_socket(bus: can.BusABC) -> socket.socket | None:
    # python-can has no option for the receive buffer, so this reaches its socket; if that
    # attribute moves, the default buffer stays (and test_bus fails, naming it).
    bus = getattr(bus, "inner", bus)
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    return sock if isinstance(sock, socket.socket) else None


def udp_receive_buffer_bytes(bus: can.BusABC) -> int | None:
    """SO_RCVBUF of a udp_multicast bus's socket (Linux reports twice the size set), None
    when the bus has no such socket."""
    sock = _udp_socket(bus)
    return None if sock is None else sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def _enlarge_receive_buffer(bus: can.BusABC, size: int = UDP_RECEIVE_BUFFER_BYTES) -> None:
    """Give a udp_multicast socket room for bursts: it also queues its own looped-back
    datagrams, and the default (~200 kB, a loopback datagram takes ~1-2 kB of it) overflows
    after ~100 unread frames, e.g. while the process is preempted."""
    sock = _udp_socket(bus)
    if sock is None:
        return
    with contextlib.suppress(OSError):  # capped at net.core.rmem_max without privileges
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


class OwnFrameFilterBus(can.BusABC):
    """Wraps a python-can udp_multicast bus, whose socket hears its own frames, and filters
    them out by their UDP source address.

    python-can binds its socket to the group's port, so every bus on the group would send
    from the same port; this bus sends from a socket of its own instead (unbound to the
    group, so it never receives), and a received datagram whose source port is that
    socket's port is ours. Exact (no content matching: an identical frame from another
    sender is kept), and nothing rides in a message field: the datagram is python-can's
    `pack_message(msg)` unchanged. Received messages get `channel` = this bus's channel.

    The receive path is python-can's own (`GeneralPurposeUdpMulticastBus.recv`, which also
    returns the sender's address, then `unpack_message` with the kernel's timestamp), so a
    frame costs what it costs through `UdpMulticastBus.recv` plus one comparison.
    """

    def __init__(
        self, inner: can.BusABC, *, receive_own_messages: bool = False, channel: object = None
    ) -> None:
        multicast = getattr(inner, "_multicast", None)
        if multicast is None or not isinstance(getattr(multicast, "_socket", None), socket.socket):
            raise BusOpenError(
                "udp_multicast",
                channel,
                f"{type(inner).__name__} has no python-can multicast socket (_multicast._socket): "
                "this python-can version is not supported by OwnFrameFilterBus",
            )
        self._inner = inner
        self._multicast = multicast
        self._receive_own = receive_own_messages
        self.own_frames_dropped = 0
        self._inner_channel = channel if channel is not None else inner.channel_info
        self._fd = getattr(inner, "_can_protocol", can.CanProtocol.CAN_20) is can.CanProtocol.CAN_FD
        self._tx = _send_socket(multicast)
        self._tx_port = self._tx.getsockname()[1]
        self._destination = group_address(multicast)
        self._last_send_timeout: float | None = None
        self.channel_info = f"{type(inner).__name__} {self._inner_channel} (own frames filtered)"
        self._can_protocol = getattr(inner, "_can_protocol", can.CanProtocol.CAN_20)
        super().__init__(channel=self._inner_channel)

    @property
    def inner(self) -> can.BusABC:
        return self._inner

    @property
    def source_port(self) -> int:
        """The UDP port this bus sends from (its frames' source port on the wire)."""
        return self._tx_port

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = None if timeout is None else time.monotonic() + timeout
        remaining = timeout
        while True:
            got = self._multicast.recv(remaining)
            if got is None:
                return None, False
            data, sender, timestamp = got
            own = sender[1] == self._tx_port
            if own and not self._receive_own:
                self.own_frames_dropped += 1
                if end is not None:
                    # Past the end, one more non-blocking read: frames queued behind ours
                    # are still returned by a recv(0) (it returns None only when empty).
                    remaining = max(0.0, end - time.monotonic())
                continue
            try:
                msg = unpack_message(data, replace={"timestamp": timestamp}, check=True)
            except Exception as exc:
                raise can.CanOperationError("could not unpack received message") from exc
            if msg.is_fd and not self._fd:
                continue  # what python-can's UdpMulticastBus does with FD frames on a CAN bus
            msg.channel = self._inner_channel
            if own:
                msg.is_rx = False
            return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        data = pack_message(msg)
        if timeout != self._last_send_timeout:
            self._last_send_timeout = timeout
            self._tx.settimeout(timeout)
        try:
            if self._tx.sendto(data, self._destination) < len(data):
                raise TimeoutError
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as exc:
            raise can.CanOperationError("failed to send via socket") from exc

    def fileno(self) -> int:
        return self._inner.fileno()

    @property
    def state(self) -> can.BusState:
        return self._inner.state

    def shutdown(self) -> None:
        super().shutdown()
        self._tx.close()
        self._inner.shutdown()


def _send_socket(multicast: Any) -> socket.socket:
    """A UDP socket for sending to python-can's group: the same family and hop limit as
    python-can's own socket, on an ephemeral port (its frames' source port)."""
    family = multicast._socket.family
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        hops = struct.pack("@I", multicast.hop_limit)
        if family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hops)
        else:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hops)
        # Bound to the group's address (an ephemeral port, on the group's interface), as the
        # receiving socket: never to the wildcard address, where a unicast datagram from
        # anywhere would reach it (a send from ::1 to an interface-local group is not
        # delivered). It has not joined the group and nothing ever reads it, so its receive
        # buffer is made as small as the kernel allows.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1)
        group, _port, *scope = group_address(multicast)
        sock.bind((group, 0, *scope))
    except OSError:
        sock.close()
        raise
    return sock
