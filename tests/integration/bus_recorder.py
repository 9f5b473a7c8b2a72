"""Every frame a bus receives, recorded by a thread of its own until `close()`: the bus
listeners of the cross-process tests (the bus itself is the test's choice)."""

from __future__ import annotations

import threading

import can


class BusRecorder:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.messages: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.messages.append(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()
