"""Delta HIL: control side and science. Imports neither CAN, Zenoh nor Rerun."""

__version__ = "0.1.0"
