"""The drive's EDS (CiA 306) shipped with the package, and the object dictionary from it."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

EDS_PATH: Path = Path(str(resources.files("drivers") / "data" / "delta_drive.eds"))


def load_od(node_id: int, path: str | Path | None = None):
    """`canopen.ObjectDictionary` of one drive (canopen imported here, not at package import)."""
    import canopen

    return canopen.import_od(str(path or EDS_PATH), node_id)
