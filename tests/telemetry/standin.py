"""A stand-in for the control process of issue 21 (the service loop the lead builds): a thread
that opens a real `TelemetryPublisher` in relay mode with the control plane on (so a real relay
process and a real Zenoh session serve hil/<rig>/control/*), and every millisecond takes the
waiting commands and answers each as the spec's section 1 says: {"ok", "op", "id", "cycle",
"state", ...} or a refusal for an unknown op or a missing field. It keeps every command it
received, so a test can tell what reached "the robot".
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from hil.telemetry.control import ControlOptions
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.zenoh_config import ZenohOptions

REQUIRED = {"run": ("controller",), "gains": ("set",), "stop": ("category",)}


@dataclass
class StandIn:
    """The stand-in control process; `with StandIn(...) as s:` opens it and starts its loop."""

    rig: str
    telemetry: ZenohOptions
    control: ControlOptions
    answer: bool = True  # False: take the commands and never answer (the relay's timeout)
    period_s: float = 0.001
    # set: the commands are taken and kept, their answers wait (in order) until it is cleared
    hold_answers: threading.Event = field(default_factory=threading.Event)
    _unanswered: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    _events: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    received: list[dict[str, Any]] = field(default_factory=list)
    cycle: int = 0
    pub: TelemetryPublisher | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __enter__(self) -> StandIn:
        self.pub = TelemetryPublisher.open(self.telemetry, self.rig, control=self.control)
        assert self.pub.enabled, self.pub.off_reason
        self._thread = threading.Thread(target=self._loop, name=f"standin-{self.rig}", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.pub is not None:
            self.pub.close()

    def commands(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.received)

    def emit(self, kind: str, **fields: Any) -> None:
        """An event, published by the loop's thread (the publisher has a single writer)."""
        with self._lock:
            self._events.append((kind, fields))

    def _loop(self) -> None:
        pub = self.pub
        assert pub is not None
        while not self._stop.is_set():
            self.cycle += 1
            got = pub.take_command()
            while got is not None:  # the service takes at most max_per_cycle; all here
                seq, raw = got
                cmd = json.loads(raw)
                with self._lock:
                    self.received.append(cmd)
                self._unanswered.append((seq, cmd))
                got = pub.take_command()
            if self.answer and not self.hold_answers.is_set():
                for seq, cmd in self._unanswered:
                    pub.answer_command(seq, json.dumps(self._reply(cmd)).encode())
                self._unanswered.clear()
            with self._lock:
                events, self._events = self._events, []
            for kind, fields in events:
                pub.event(kind, **fields)
            pub.poll(lambda: {"state": "holding", "cycle": self.cycle})
            time.sleep(self.period_s)

    def _reply(self, cmd: dict[str, Any]) -> dict[str, Any]:
        op = cmd.get("op")
        base = {"op": op, "id": cmd.get("id"), "cycle": self.cycle}
        missing = [k for k in REQUIRED.get(op, ()) if k not in cmd]
        if missing:
            return {"ok": False, **base, "error": f"{op}: missing {', '.join(missing)}"}
        if op == "stop" and cmd["category"] not in (0, 1):
            return {"ok": False, **base, "error": f"stop: category {cmd['category']!r} is not 0 or 1"}
        return {"ok": True, **base, "state": "holding", "received": len(self.received)}
