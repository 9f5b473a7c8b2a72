"""Free loopback ports: for the Zenoh endpoints and udp_multicast buses that tests, benchmarks
and rigs pick for themselves. Imports nothing of ours, so any folder may use it.

A port found free can be taken by another process before it is bound again; callers that bind
it (a Zenoh listener, a bus) report that as their own error, with the port in the message.
"""

from __future__ import annotations

import socket

__all__ = ["free_tcp_port", "free_udp_port"]


def _free(family: socket.AddressFamily, kind: socket.SocketKind, host: str) -> int:
    with socket.socket(family, kind) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a Zenoh `tcp/127.0.0.1:PORT` endpoint)."""
    return _free(socket.AF_INET, socket.SOCK_STREAM, "127.0.0.1")


def free_udp_port() -> int:
    """A UDP port free on ::1 now (for a udp_multicast bus on the interface-local group)."""
    return _free(socket.AF_INET6, socket.SOCK_DGRAM, "::1")
