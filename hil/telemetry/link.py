"""The Zenoh side of the telemetry: one session, two publishers, two queryables (and, with
`[control] enabled`, the control plane's queryable `hil/<rig>/control/*`); and `QueryLink`,
the client session of `hil ctl` (hil.telemetry.control_client).

Used by the relay process (`relay = true`) or by the control process itself (`relay =
false`, imported lazily by the publisher then). The only telemetry module that imports zenoh.
The session's config comes from `hil.telemetry.zenoh_config`: multicast scouting and gossip
off, explicit loopback endpoints unless the options allow others; `hil.telemetry.control`
adds Zenoh's authentication, TLS and access control.

No Python callback of Zenoh anywhere: the queryables deliver into ring channels that the
owner empties with `try_recv()`, so a late poller loses old queries and never blocks Zenoh's
receive thread. Both publishers use congestion control DROP: a slow, stalled or killed
subscriber cannot block the caller.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import zenoh

from hil.telemetry.control import ControlOptions, session_config_json5
from hil.telemetry.wire import ENCODING_EVENTS, ENCODING_TELEMETRY, short_error
from hil.telemetry.zenoh_config import ZenohOptions

__all__ = ["CONTROL_QUEUE", "QueryLink", "ZenohLink", "open_failure_reason"]

# control queries waiting in the queryable's ring channel for the relay's next poll (it polls
# every millisecond or so; past this the oldest are dropped and their queriers get no reply)
CONTROL_QUEUE = 256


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

    def __init__(
        self,
        options: ZenohOptions,
        keys: dict[str, str],
        schema_text: str,
        control: ControlOptions | None = None,
    ) -> None:
        self.keys = keys
        self.schema_text = schema_text
        self.q_control: Any = None
        self.session = zenoh.open(zenoh.Config.from_json5(session_config_json5(options, control)))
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
            if control is not None and control.enabled:
                # one queryable for every op (the last chunk of the key): an unknown op gets a
                # refusal rather than silence, and a wildcard query never fans out into ops
                base = keys["status"].rsplit("/", 1)[0]
                self.q_control = s.declare_queryable(
                    f"{base}/control/*", zenoh.handlers.RingChannel(CONTROL_QUEUE)
                )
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

    def reply_json(self, q: Any, text: bytes) -> bool:
        """Answer query `q` with JSON `text` on its own key; False when the querier is gone."""
        try:
            q.reply(q.key_expr, text, encoding=ENCODING_EVENTS)
            return True
        except Exception:
            return False  # the querier went away, or its query timed out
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
        for name in ("q_control", "q_status", "q_schema", "pub_tel", "pub_ev"):
            obj = getattr(self, name, None)
            setattr(self, name, None)
            if obj is not None:
                with contextlib.suppress(Exception):
                    obj.undeclare()
        s, self.session = getattr(self, "session", None), None
        if s is not None:
            with contextlib.suppress(Exception):
                s.close()


class QueryLink:
    """A client session that sends one query at a time and waits for its replies (the
    control client's transport). ZError (or any zenoh exception) when the session cannot open."""

    def __init__(self, config_json5: str) -> None:
        self.session = zenoh.open(zenoh.Config.from_json5(config_json5))

    def links(self) -> int:
        try:
            return len(self.session.info.transports())
        except Exception:
            return 0

    def get(self, key: str, payload: bytes, timeout_s: float) -> tuple[list[tuple[bool, bytes]], float]:
        """([(ok, payload bytes), ...] of every reply, seconds waited). A reply_err is
        (False, its payload); no reply at all is an empty list."""
        t0 = time.monotonic()
        replies = self.session.get(key, payload=payload, timeout=timeout_s)
        out: list[tuple[bool, bytes]] = []
        for r in replies:
            if r.ok is not None:
                out.append((True, r.ok.payload.to_bytes()))
            else:
                out.append((False, r.err.payload.to_bytes()))
        return out, time.monotonic() - t0

    def close(self) -> None:
        s, self.session = getattr(self, "session", None), None
        if s is not None:
            with contextlib.suppress(Exception):
                s.close()
