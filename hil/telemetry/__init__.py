"""Telemetry over Zenoh: the wire format, the shared-memory ring, the relay process and the
loopback-safe Zenoh configuration. Imports `hil.data` only; Zenoh is imported only by the
modules that talk to it.
"""
