"""Rerun dashboard fed by Zenoh telemetry or a saved run record."""
