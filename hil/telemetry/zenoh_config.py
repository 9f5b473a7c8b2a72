"""Loopback-safe Zenoh configurations, built from a `ZenohOptions` dataclass.

Pure: this module builds JSON5 text (plain JSON, which is valid JSON5) and never imports
zenoh, so the rig config, the dashboard and the tests can use it without a session. Open a
session with `zenoh.open(zenoh.Config.from_json5(build_config_json5(options)))`.

Why every config here looks the same (see FIELD-NOTES.md):
- Zenoh's default peer does UDP multicast scouting on the network interface and listens on
  `tcp/[::]:0` (every interface). We always set `scouting/multicast/enabled=false`,
  `scouting/gossip/enabled=false` and explicit endpoints.
- A listen or connect endpoint that is not a loopback address is refused unless
  `allow_non_loopback` is set: a listener on a LAN address exposes the rig's telemetry and its
  status queryable to the network, and an outgoing connection sends it there.
- Topologies that work with gossip off (checked with real sessions, zenoh 1.10.2):
  control process = peer listening on loopback, dashboard = client (or peer) connecting to
  it; or control process = client (or peer) of a `hil router`, dashboard = *client* of that
  router. Two *peers* attached to one router do not hear each other: without gossip the
  router does no failover brokering between peers.
- The transmit queue's `wait_before_drop` (1000 us by default) bounds how long a put with
  congestion control DROP may wait for room before the message is dropped; the control
  process sets it low (`drop_wait_us`) so a stalled subscriber costs the loop little.
"""

from __future__ import annotations

import ipaddress
import json
import re
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = [
    "DEFAULT_PEER_PORT",
    "DEFAULT_ROUTER_PORT",
    "Endpoint",
    "ZenohConfigError",
    "ZenohOptions",
    "build_config_json5",
    "parse_endpoint",
    "router_config_json5",
    "validate_rig_name",
]

DEFAULT_PEER_PORT = 7448  # the control process's own loopback listener
DEFAULT_ROUTER_PORT = 7447  # Zenoh's usual router port, used by `hil router`
PROTOCOLS = ("tcp", "tls", "quic", "udp")

_RIG_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_HOSTNAME_RE = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]{0,62})(\.[A-Za-z0-9]([A-Za-z0-9-]{0,62}))*$")
_LOOPBACK_NAMES = ("localhost",)


class ZenohConfigError(ValueError):
    """A Zenoh option that cannot be used; the message names the option and says why."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed Zenoh locator `<proto>/<host>:<port>` (IPv6 hosts in brackets)."""

    proto: str
    host: str
    port: int

    @property
    def is_loopback(self) -> bool:
        if self.host.lower() in _LOOPBACK_NAMES:
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False  # a host name other than localhost: may resolve anywhere

    @property
    def is_unspecified(self) -> bool:
        try:
            return ipaddress.ip_address(self.host).is_unspecified
        except ValueError:
            return False

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.proto}/{host}:{self.port}"


def parse_endpoint(text: object, what: str = "endpoint") -> Endpoint:
    """Parse `tcp/127.0.0.1:7448` (or `tcp/[::1]:7448`); raise ZenohConfigError naming `what`."""
    if not isinstance(text, str) or not text.strip():
        raise ZenohConfigError(f"{what}: expected an endpoint such as 'tcp/127.0.0.1:7448', got {text!r}")
    s = text.strip()
    if "#" in s or "?" in s:
        raise ZenohConfigError(
            f"{what} {s!r}: endpoint metadata/config ('#', '?') is not supported here; "
            "give '<proto>/<host>:<port>'"
        )
    proto, sep, rest = s.partition("/")
    if not sep or not rest:
        raise ZenohConfigError(f"{what} {s!r}: expected '<proto>/<host>:<port>', e.g. 'tcp/127.0.0.1:7448'")
    if proto not in PROTOCOLS:
        raise ZenohConfigError(f"{what} {s!r}: protocol {proto!r} is not one of {', '.join(PROTOCOLS)}")
    if rest.startswith("["):
        close = rest.find("]")
        if close < 0 or rest[close + 1 : close + 2] != ":":
            raise ZenohConfigError(f"{what} {s!r}: an IPv6 host goes in brackets, e.g. 'tcp/[::1]:7448'")
        host, port_text = rest[1:close], rest[close + 2 :]
        try:
            ipaddress.IPv6Address(host)
        except ValueError as exc:
            raise ZenohConfigError(f"{what} {s!r}: {host!r} is not an IPv6 address") from exc
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep or not host:
            raise ZenohConfigError(f"{what} {s!r}: missing ':<port>' (e.g. 'tcp/127.0.0.1:7448')")
        if ":" in host:
            raise ZenohConfigError(f"{what} {s!r}: an IPv6 host goes in brackets, e.g. 'tcp/[::1]:7448'")
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            if not _HOSTNAME_RE.match(host) or host.replace(".", "").isdigit():
                raise ZenohConfigError(
                    f"{what} {s!r}: {host!r} is not an IPv4 address or host name"
                ) from None
    if not port_text.isdigit():
        raise ZenohConfigError(f"{what} {s!r}: port {port_text!r} is not a number")
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise ZenohConfigError(f"{what} {s!r}: port {port} is outside 0..65535")
    return Endpoint(proto, host, port)


def validate_rig_name(rig: object) -> str:
    """A rig name becomes a key-expression chunk (`hil/<rig>/...`): no '/', '*', '$', '?', '#'."""
    if not isinstance(rig, str) or not _RIG_RE.match(rig):
        raise ZenohConfigError(
            f"rig name {rig!r}: use 1-64 letters, digits, '_', '-' or '.', starting with a letter "
            "or digit (it becomes the key prefix hil/<rig>/)"
        )
    return rig


def _check_endpoints(
    name: str, values: tuple[str, ...], allow_non_loopback: bool, listening: bool
) -> list[Endpoint]:
    if isinstance(values, str) or not isinstance(values, (tuple, list)):
        raise ZenohConfigError(f"{name}: expected a list of endpoints, got {values!r}")
    out = []
    for i, text in enumerate(values):
        ep = parse_endpoint(text, f"{name}[{i}]")
        if ep.port == 0 and not listening:
            raise ZenohConfigError(f"{name}[{i}] {text!r}: cannot connect to port 0; give the peer's port")
        if ep.is_unspecified:
            raise ZenohConfigError(
                f"{name}[{i}] {text!r}: {ep.host} means every interface: the rig's telemetry and "
                "its status queryable would be reachable from the whole network. Give an explicit "
                "address (tcp/127.0.0.1:PORT on one host)"
                + ("" if allow_non_loopback else "; a LAN address also needs allow_non_loopback=true")
            )
        if not ep.is_loopback and not allow_non_loopback:
            action = "listening on" if listening else "connecting to"
            raise ZenohConfigError(
                f"{name}[{i}] {text!r}: {ep.host} is not a loopback address. {action.capitalize()} it "
                "would put the rig's telemetry on the network; the default is loopback only "
                "(tcp/127.0.0.1:PORT). Set allow_non_loopback=true to use it on purpose "
                "(several hosts through `hil router`)"
            )
        out.append(ep)
    return out


def _opt(default: Any, help_: str, **extra: Any) -> Any:
    return field(default=default, metadata={"help": help_, **extra})


@dataclass(frozen=True)
class ZenohOptions:
    """Zenoh session and telemetry options of the control process (`[telemetry]` in a rig config)."""

    mode: Literal["peer", "client"] = _opt(
        "peer", "peer: listen on loopback for the dashboard; client: connect to a `hil router`"
    )
    listen: tuple[str, ...] = _opt(
        (f"tcp/127.0.0.1:{DEFAULT_PEER_PORT}",),
        "endpoints to listen on (peer mode only), loopback unless allow_non_loopback",
    )
    connect: tuple[str, ...] = _opt(
        (), "endpoints to connect to (a router or another peer); required in client mode"
    )
    allow_non_loopback: bool = _opt(
        False, "accept non-loopback endpoints (telemetry leaves the host: several hosts only)"
    )
    rig: str = _opt("delta", "rig name: key prefix hil/<rig>/")
    batch_cycles: int = _opt(20, "cycles per telemetry batch", range=(1, 1000))
    drop_wait_us: int = _opt(
        50,
        "longest wait of a dropped put for room in the transmit queue [us] (zenoh default 1000)",
        range=(0, 100_000),
    )
    enabled: bool = _opt(True, "publish telemetry at all")
    relay: bool = _opt(
        True,
        "publish from a helper process fed through shared memory, so that Zenoh's threads and "
        "locks never stall the control loop (false: Zenoh calls in the loop's own process)",
    )

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ZenohConfigError(f"mode: {self.mode!r} is not 'peer' or 'client'")
        # tuples from TOML lists / Python lists: normalise for hashing and comparison
        object.__setattr__(
            self, "listen", tuple(self.listen) if isinstance(self.listen, list) else self.listen
        )
        object.__setattr__(
            self, "connect", tuple(self.connect) if isinstance(self.connect, list) else self.connect
        )
        if not isinstance(self.allow_non_loopback, bool):
            raise ZenohConfigError(
                f"allow_non_loopback: expected true or false, got {self.allow_non_loopback!r}"
            )
        _check_endpoints("listen", self.listen, self.allow_non_loopback, listening=True)
        _check_endpoints("connect", self.connect, self.allow_non_loopback, listening=False)
        validate_rig_name(self.rig)
        if self.mode == "client":
            if not self.connect:
                raise ZenohConfigError(
                    "connect: client mode needs the router's endpoint, e.g. connect = "
                    f"['tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}'] (start one with `hil router`)"
                )
            if self.listen:
                raise ZenohConfigError(
                    "listen: a Zenoh client does not listen; set listen = [] in client mode "
                    "(or use mode = 'peer')"
                )
        elif not self.listen and not self.connect:
            raise ZenohConfigError(
                "listen/connect: a peer with neither listen nor connect endpoints can reach no one; "
                f"the default is listen = ['tcp/127.0.0.1:{DEFAULT_PEER_PORT}']"
            )
        for name, lo, hi in (("batch_cycles", 1, 1000), ("drop_wait_us", 0, 100_000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ZenohConfigError(f"{name}: {v!r} is not an integer in {lo}..{hi}")
        for name in ("enabled", "relay"):
            if not isinstance(getattr(self, name), bool):
                raise ZenohConfigError(f"{name}: expected true or false, got {getattr(self, name)!r}")

    @classmethod
    def client_of(cls, endpoint: str, **kw: Any) -> ZenohOptions:
        """A client connecting to one endpoint (a router, or the rig's peer listener)."""
        return cls(mode="client", listen=(), connect=(endpoint,), **kw)


def _base(mode: str, listen: list[str], connect: list[str]) -> dict:
    return {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
    }


def build_config_json5(options: ZenohOptions) -> str:
    """The session config for `options` (already validated by the dataclass)."""
    if not isinstance(options, ZenohOptions):
        raise ZenohConfigError(f"expected ZenohOptions, got {type(options).__name__}")
    doc = _base(options.mode, list(options.listen), list(options.connect))
    doc["transport"] = {
        "link": {
            "tx": {"queue": {"congestion_control": {"drop": {"wait_before_drop": options.drop_wait_us}}}}
        }
    }
    return json.dumps(doc)


def router_config_json5(
    listen: tuple[str, ...] | list[str] = (f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}",),
    connect: tuple[str, ...] | list[str] = (),
    allow_non_loopback: bool = False,
) -> str:
    """A router session (what `hil router` opens): explicit listeners, no scouting, no gossip."""
    listen_t = tuple(listen)
    if not listen_t:
        raise ZenohConfigError("listen: a router needs at least one listen endpoint")
    eps = _check_endpoints("listen", listen_t, allow_non_loopback, listening=True)
    _check_endpoints("connect", tuple(connect), allow_non_loopback, listening=False)
    if any(e.port == 0 for e in eps):
        raise ZenohConfigError("listen: give the router a fixed port (clients must know it), not 0")
    return json.dumps(_base("router", [str(e) for e in eps], list(connect)))
