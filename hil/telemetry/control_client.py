"""A small Python client of a rig's control plane (`hil ctl` and the tests use it).

    with ControlClient("demo") as ctl:                     # tcp/127.0.0.1:7448, no auth
        ctl.status()                                       # {"ok": true, "state": ..., ...}
        ctl.gains_set(alpha1=400.0)                        # {"ok": true, "cycle": 12345, ...}

    ControlClient("lab1", connect="tls/10.0.0.5:7447", ca="ca.pem", cert="me.pem", key="me.key")
    ControlClient("lab1", connect="tcp/127.0.0.1:7447", user="alice", password_file="alice.pw")

Each method sends one query to `hil/<rig>/control/<op>` (the command JSON without "op") and
returns the reply dict: `{"ok": true, ...}`, or `{"ok": false, "error": ...}` for a command
the control process (or the relay) refused: a refusal is an answer, not an exception.
Exceptions are for the transport: `ControlUnreachableError` (the session cannot open, or nobody
answers the key: no service, control off, or the access control denies this session, which
Zenoh does not tell apart), `ControlTimeoutError` (no answer in time), `ControlError` (the base
class; a transport error or a reply that is not a JSON object).

The Zenoh session is opened lazily at the first command and kept until `close()`; pure of
zenoh itself: the session is `hil.telemetry.link.QueryLink`'s.
"""

from __future__ import annotations

import json
from typing import Any

from hil.telemetry.control import (
    COMMAND_ANSWER_TIMEOUT_S,
    MAX_COMMAND_BYTES,
    OPS,
    client_config_json5,
    control_key,
)
from hil.telemetry.wire import short_error
from hil.telemetry.zenoh_config import DEFAULT_PEER_PORT, ZenohConfigError, parse_endpoint, validate_rig_name

__all__ = ["ControlClient", "ControlError", "ControlTimeoutError", "ControlUnreachableError"]

# longer than the relay's own answer timeout, so that a slow control process gets the
# relay's refusal ("did not answer within 2 s") rather than a client-side timeout
DEFAULT_TIMEOUT_S = COMMAND_ANSWER_TIMEOUT_S + 3.0


class ControlError(RuntimeError):
    """The command could not be sent or its answer not read (the message says why)."""


class ControlUnreachableError(ControlError):
    """No session to the rig, or nobody answered its control key."""


class ControlTimeoutError(ControlError):
    """The query went out but no answer came within the timeout."""


class ControlClient:
    """Commands to the rig `rig`; see the module docstring."""

    def __init__(
        self,
        rig: str,
        connect: str = f"tcp/127.0.0.1:{DEFAULT_PEER_PORT}",
        *,
        user: str | None = None,
        password: str | None = None,
        password_file: str | None = None,
        cert: str | None = None,
        key: str | None = None,
        ca: str | None = None,
        allow_non_loopback: bool = False,
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> None:
        """ZenohConfigError (a ValueError) for a bad rig name, endpoint or credentials."""
        self.rig = validate_rig_name(rig)
        if not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
            raise ZenohConfigError(f"timeout_s: {timeout_s!r} is not a positive number of seconds")
        self._config = client_config_json5(
            connect, allow_non_loopback=allow_non_loopback, user=user, password=password,
            password_file=password_file, ca=ca, cert=cert, key=key,
        )  # fmt: skip
        self.connect = str(parse_endpoint(connect, "connect"))
        self.timeout_s = float(timeout_s)
        self._link: Any = None

    # ------------------------------------------------------------------ transport
    def _session(self) -> Any:
        if self._link is None:
            from hil.telemetry.link import QueryLink

            try:
                self._link = QueryLink(self._config)
            except Exception as exc:
                raise ControlUnreachableError(
                    f"cannot reach {self.connect}: {short_error(exc)} (nothing listens there, or it "
                    "refused this session's credentials)"
                ) from None
        return self._link

    def command(self, op: str, **args: Any) -> dict[str, Any]:
        """Send {"op": op, **args}; the reply dict (see the module docstring)."""
        if op not in OPS:
            raise ValueError(f"unknown op {op!r}: one of {', '.join(OPS)}")
        payload = json.dumps(args, allow_nan=False).encode("utf-8")
        if len(payload) > MAX_COMMAND_BYTES:
            raise ValueError(f"command of {len(payload)} bytes: at most {MAX_COMMAND_BYTES}")
        return self.send_raw(op, payload)

    def send_raw(self, op: str, payload: bytes) -> dict[str, Any]:
        """Send `payload` as it is to the key of `op` (the tests send malformed ones)."""
        key = control_key(self.rig, op)
        link = self._session()
        try:
            replies, waited_s = link.get(key, payload, self.timeout_s)
        except Exception as exc:
            raise ControlError(f"{key}: {short_error(exc)}") from None
        if not replies:
            if waited_s >= self.timeout_s * 0.95:
                raise ControlTimeoutError(f"{key}: no answer within {self.timeout_s:g} s")
            raise ControlUnreachableError(
                f"{key}: nobody answered (links: {link.links()}): is the rig's service running with "
                "[control] enabled, and may this session command it (the access control answers "
                "a denied query with silence)?"
            )
        ok, raw = replies[0]
        text = raw.decode("utf-8", "replace")
        if not ok:
            raise ControlError(f"{key}: transport error: {text[:300]}")
        try:
            doc = json.loads(text)
        except ValueError:
            raise ControlError(f"{key}: the reply is not JSON: {text[:200]!r}") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("ok"), bool):
            raise ControlError(f"{key}: the reply is not a reply object: {text[:200]!r}")
        return doc

    # ------------------------------------------------------------------ the ops
    def status(self) -> dict[str, Any]:
        return self.command("status")

    def run(
        self,
        controller: str | None = None,
        *,
        gains: dict[str, float] | None = None,
        trajectory: dict[str, Any] | None = None,
        cycles: int | None = None,
        command_id: str | None = None,
    ) -> dict[str, Any]:
        """A job: `controller` (None: the rig config's law), its gains, a [trajectory] table, a
        number of path cycles (the pick-and-place)."""
        args: dict[str, Any] = {} if controller is None else {"controller": controller}
        if gains:
            args["gains"] = dict(gains)
        if trajectory is not None:
            args["trajectory"] = dict(trajectory)
        if cycles is not None:
            args["cycles"] = cycles
        return self.command("run", **_with_id(args, command_id))

    def gains_set(self, command_id: str | None = None, **gains: float) -> dict[str, Any]:
        return self.command("gains", **_with_id({"set": gains}, command_id))

    def hold(self) -> dict[str, Any]:
        return self.command("hold")

    def resume(self) -> dict[str, Any]:
        return self.command("resume")

    def stop(self, category: int = 1) -> dict[str, Any]:
        return self.command("stop", category=category)

    def estop(self) -> dict[str, Any]:
        return self.command("estop")

    def shutdown(self) -> dict[str, Any]:
        return self.command("shutdown")

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            link.close()

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _with_id(args: dict[str, Any], command_id: str | None) -> dict[str, Any]:
    return args if command_id is None else {**args, "id": command_id}
