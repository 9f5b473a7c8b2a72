"""Telemetry over Zenoh (docs/telemetry.md). Imports `hil.data` only, and zenoh only in the
modules that talk to it:

- `wire`: key names, the 32-byte batch header, encodings, the JSON of events and status (pure);
- `shm`: the shared-memory ring of slots the control loop writes and the relay reads (pure);
- `publisher`: `TelemetryPublisher`, the control process's side; imports zenoh (through
  `link`) only when `relay = false`;
- `link`: the Zenoh session, publishers and queryables (imports zenoh);
- `relay`: the relay process, `python -m hil.telemetry.relay ...` (imports zenoh);
- `zenoh_config`: loopback-safe Zenoh configurations (pure).
"""
