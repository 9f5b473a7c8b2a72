"""Control laws: the public API (`Law`, `Signal`, `gain`, `Kernels`) and the registry that
finds the built-ins and a user's laws alike. See `hil.control.laws.api` for the contract."""

from hil.control.laws.api import (
    GainError,
    GainWarning,
    Kernels,
    Law,
    LawError,
    Signal,
    check_law_class,
    gain,
    gain_specs,
)
from hil.control.laws.registry import ENTRY_POINT_GROUP, find_law, list_laws, make_law

__all__ = [
    "ENTRY_POINT_GROUP",
    "GainError",
    "GainWarning",
    "Kernels",
    "Law",
    "LawError",
    "Signal",
    "check_law_class",
    "find_law",
    "gain",
    "gain_specs",
    "list_laws",
    "make_law",
]
