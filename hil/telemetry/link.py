"""The Zenoh side of the telemetry: one session, two publishers, two queryables.

Used by the relay process (`relay = true`) or by the control process itself (`relay =
false`, imported lazily by the publisher then). The only telemetry module that imports zenoh.
The session's config comes from `hil.telemetry.zenoh_config`: multicast scouting and gossip
off, explicit loopback endpoints unless the options allow others.

No Python callback of Zenoh anywhere: the queryables deliver into ring channels that the
owner empties with `try_recv()`, so a late poller loses old queries and never blocks Zenoh's
receive thread. Both publishers use congestion control DROP: a slow, stalled or killed
subscriber cannot block the caller.
"""

from __future__ import annotations

import contextlib
from typing import Any

import zenoh

from hil.telemetry.wire import ENCODING_EVENTS, ENCODING_TELEMETRY, short_error
from hil.telemetry.zenoh_config import ZenohOptions, build_config_json5

__all__ = ["ZenohLink", "open_failure_reason"]


def open_failure_reason(options: ZenohOptions, exc: BaseException) -> str:
    """The "telemetry off" reason when the session of `options` cannot open."""
    where = ", ".join(options.connect or options.listen)
    if options.mode == "client":
        return f"no Zenoh router reachable at {where} ({short_error(exc)})"
    return f"Zenoh peer could not open on {where} ({short_error(exc)})"


class ZenohLink:
    """One session, two DROP publishers, two queryables on ring channels; no callbacks.

    The owner calls `pub_tel.put(payload, attachment=header)`, `pub_ev.put(text)` and
    `q_status.try_recv()` itself (they are in its per-cycle path: no extra call), and answers
    each status query with `reply_status`.
    """

    def __init__(self, options: ZenohOptions, keys: dict[str, str], schema_text: str) -> None:
        self.keys = keys
        self.schema_text = schema_text
        self.session = zenoh.open(zenoh.Config.from_json5(build_config_json5(options)))
        try:
            s = self.session
            drop = zenoh.CongestionControl.DROP
            self.pub_tel = s.declare_publisher(
                keys["telemetry"],
                encoding=zenoh.Encoding(ENCODING_TELEMETRY),
                congestion_control=drop,
                priority=zenoh.Priority.DATA,
            )
            # events are rare and matter more: their own, higher priority queue, still DROP
            self.pub_ev = s.declare_publisher(
                keys["events"],
                encoding=zenoh.Encoding(ENCODING_EVENTS),
                congestion_control=drop,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )
            self.q_status = s.declare_queryable(keys["status"], zenoh.handlers.RingChannel(16))
            self.q_schema = s.declare_queryable(keys["schema"], zenoh.handlers.RingChannel(16))
            s.put(
                keys["schema"], schema_text, encoding=zenoh.Encoding(ENCODING_EVENTS), congestion_control=drop
            )
        except Exception:
            self.close()
            raise

    def serve_schema(self) -> int:
        """Answer every waiting `schema` query; returns how many."""
        n = 0
        q = self.q_schema.try_recv()
        while q is not None:
            try:
                q.reply(self.keys["schema"], self.schema_text, encoding=ENCODING_EVENTS)
            except Exception:
                pass  # the querier went away
            finally:
                q.drop()
            n += 1
            q = self.q_schema.try_recv()
        return n

    def reply_status(self, q: Any, text: str | None, error: str | None) -> None:
        """Answer a status query with JSON `text`, or with `error` when it is not None."""
        try:
            if error is None:
                q.reply(self.keys["status"], text, encoding=ENCODING_EVENTS)
            else:
                q.reply_err(error)
        except Exception:
            pass  # the querier went away
        finally:
            q.drop()

    def links(self) -> int:
        """Open transports (a client connected to this peer counts, as do routers and peers)."""
        # transports, not peers_zid/routers_zid: a client connected to this peer is neither
        try:
            return len(self.session.info.transports())
        except Exception:
            return 0

    def subscribers(self) -> bool:
        """Whether a subscriber matches the telemetry key now."""
        try:
            return bool(self.pub_tel.matching_status.matching)
        except Exception:
            return False

    def close(self) -> None:
        for name in ("q_status", "q_schema", "pub_tel", "pub_ev"):
            obj = getattr(self, name, None)
            setattr(self, name, None)
            if obj is not None:
                with contextlib.suppress(Exception):
                    obj.undeclare()
        s, self.session = getattr(self, "session", None), None
        if s is not None:
            with contextlib.suppress(Exception):
                s.close()
