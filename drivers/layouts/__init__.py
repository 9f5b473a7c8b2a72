"""PDO layouts: which objects the drives' PDOs carry, on which COB-IDs, and the codec the
cyclic master packs and unpacks them with. One `Layout` subclass per layout, named by the
`[drives] layout` string through `LAYOUTS`.

A new layout (a vendor's mapping) is one module here with its `Layout` subclass (its command
PDOs and its `CommandWriter`), an entry in `LAYOUTS`, and its tests in
tests/drivers/test_layouts.py: its bytes and mapping entries written out by hand.
"""

from __future__ import annotations

from typing import Any

from drivers.errors import LayoutError
from drivers.layouts.base import (
    EVENT_TIMER,
    REFRESH,
    CommandWriter,
    Frame,
    Layout,
    Pdo,
    pdo_map_entry,
    values_per_drive,
)
from drivers.layouts.per_drive import PerDriveLayout
from drivers.layouts.shared_torque import SharedTorqueLayout

LAYOUTS: dict[str, type[Layout]] = {cls.name: cls for cls in (PerDriveLayout, SharedTorqueLayout)}
LAYOUT_NAMES: tuple[str, ...] = tuple(LAYOUTS)

__all__ = [
    "EVENT_TIMER",
    "LAYOUTS",
    "LAYOUT_NAMES",
    "REFRESH",
    "CommandWriter",
    "Frame",
    "Layout",
    "Pdo",
    "PerDriveLayout",
    "SharedTorqueLayout",
    "layout_class",
    "make_layout",
    "pdo_map_entry",
    "values_per_drive",
]


def layout_class(name: str) -> type[Layout]:
    try:
        return LAYOUTS[name]
    except KeyError:
        raise LayoutError(f"unknown PDO layout {name!r}; layouts: {', '.join(LAYOUT_NAMES)}") from None


def make_layout(name: str, **options: Any) -> Layout:
    """The layout called `name` with the options it takes (see `Layout.from_options`)."""
    return layout_class(name).from_options(**options)
