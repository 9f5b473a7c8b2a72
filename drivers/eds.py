"""The drive's EDS (CiA 306) shipped with the package, the object dictionary from it, and the
standard objects' dictionary the master uses when it is given no EDS.

The master does not depend on any EDS: what it reads and writes are standard CiA 301 / 402
objects, whose names and types `standard_od` takes from `drivers.objects`. A vendor's EDS,
when given (`[drives] eds`, `--eds`), adds its names and manufacturer objects and is checked
against the drive (`eds_identity`).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from drivers import objects as obj

EDS_PATH: Path = Path(str(resources.files("drivers") / "data" / "delta_drive.eds"))


class EdsError(ValueError):
    """An EDS file that cannot be read (missing, not an EDS, broken syntax)."""


def load_od(node_id: int, path: str | Path | None = None):
    """`canopen.ObjectDictionary` of one drive (canopen imported here, not at package import)."""
    import canopen

    return canopen.import_od(str(path or EDS_PATH), node_id)


def _var_section(name: str, data_type: int, access: str, default: str | None = None) -> list[str]:
    lines = [f"ParameterName={name}", "ObjectType=0x7", f"DataType=0x{data_type:04X}", f"AccessType={access}"]
    if default is not None:
        lines.append(f"DefaultValue={default}")
    return [*lines, "PDOMapping=0"]


def standard_eds_text() -> str:
    """A minimal EDS with the standard objects of `drivers.objects` (names and types only, no
    values): what the master knows of any CiA 402 drive."""
    out = ["[FileInfo]", "FileName=standard.eds", "EDSVersion=4.0", "", "[DeviceInfo]", "NrOfRXPDO=4",
           "NrOfTXPDO=4", ""]  # fmt: skip
    for index, name, dtype, access in obj.STANDARD_VARIABLES:
        out += [f"[{index:04X}]", *_var_section(name, dtype, access), ""]
    records = list(obj.STANDARD_RECORDS)
    for n in range(obj.STANDARD_PDO_COUNT):
        for comm, mapping, what in (
            (obj.RPDO_COMM_BASE + n, obj.RPDO_MAP_BASE + n, f"RPDO{n + 1}"),
            (obj.TPDO_COMM_BASE + n, obj.TPDO_MAP_BASE + n, f"TPDO{n + 1}"),
        ):
            subs = [(obj.PDO_COMM_COB_ID, "COB-ID", obj.UNSIGNED32, "rw"),
                    (obj.PDO_COMM_TRANSMISSION_TYPE, "Transmission type", obj.UNSIGNED8, "rw")]  # fmt: skip
            if what.startswith("T"):
                subs += [(obj.PDO_COMM_INHIBIT_TIME, "Inhibit time", obj.UNSIGNED16, "rw"),
                         (obj.PDO_COMM_EVENT_TIMER, "Event timer", obj.UNSIGNED16, "rw")]  # fmt: skip
            records.append(
                (comm, f"{what} communication parameter", "Highest sub-index supported", tuple(subs))
            )
            entries = tuple(
                (k, f"Mapping entry {k}", obj.UNSIGNED32, "rw") for k in range(1, obj.PDO_MAP_ENTRIES + 1)
            )
            records.append((mapping, f"{what} mapping parameter", "Number of mapped objects", entries))
    for index, name, sub0, subs in records:
        top = max(s[0] for s in subs)
        out += [f"[{index:04X}]", f"ParameterName={name}", "ObjectType=0x9", f"SubNumber={top + 1}", ""]
        out += [f"[{index:04X}sub0]", *_var_section(sub0, obj.UNSIGNED8, "ro", str(top)), ""]
        for sub, sname, dtype, access in subs:
            out += [f"[{index:04X}sub{sub:X}]", *_var_section(sname, dtype, access), ""]
    return "\n".join(out) + "\n"


def standard_od(node_id: int | None = None):
    """The standard objects as a `canopen.ObjectDictionary` (names and types, no values)."""
    import canopen

    src = io.StringIO(standard_eds_text())
    src.name = "standard.eds"  # canopen picks the parser by the file name's suffix
    return canopen.import_od(src, node_id)


def od_for(node_id: int | None, eds: str | Path | None):
    """The drive's EDS if one is given (EdsError if it cannot be read), else the standard
    objects: the object dictionary the master names and types objects with."""
    if not eds:
        return standard_od(node_id)
    p = Path(eds)
    if not p.is_file():
        raise EdsError(f"EDS {p}: no such file")
    import canopen

    try:
        return canopen.import_od(str(p), node_id)
    except Exception as exc:  # configparser, ValueError, KeyError: all mean "not a usable EDS"
        raise EdsError(f"EDS {p}: cannot be read: {type(exc).__name__}: {exc}") from exc


@dataclass(frozen=True)
class EdsIdentity:
    """What an EDS says of the device it describes ([DeviceInfo], 0x1000 default)."""

    vendor_name: str | None
    product_name: str | None
    vendor_id: int | None
    product_code: int | None
    revision: int | None
    device_type: int | None

    def mismatches(self, device_type: int | None, vendor: int | None, product: int | None,
                   revision: int | None) -> list[str]:  # fmt: skip
        """What the drive reports that differs from the EDS (None on either side: not compared)."""
        out = []
        for what, eds_v, drive_v in (
            ("device type 0x1000", self.device_type, device_type),
            ("vendor-ID 0x1018:01", self.vendor_id, vendor),
            ("product code 0x1018:02", self.product_code, product),
            ("revision 0x1018:03", self.revision, revision),
        ):
            if eds_v is not None and drive_v is not None and eds_v != drive_v:
                out.append(f"{what} is 0x{drive_v:08X}, the EDS says 0x{eds_v:08X}")
        return out


def eds_identity(od) -> EdsIdentity:
    info = od.device_information
    dt = None
    if obj.DEVICE_TYPE in od:
        var = od[obj.DEVICE_TYPE]
        raw = var.value if getattr(var, "value", None) is not None else var.default
        dt = int(raw) if isinstance(raw, int) else None

    def num(v) -> int | None:
        return int(v) if isinstance(v, int) and v else None

    return EdsIdentity(
        vendor_name=info.vendor_name or None,
        product_name=info.product_name or None,
        vendor_id=num(info.vendor_number),
        product_code=num(info.product_number),
        revision=num(info.revision_number),
        device_type=dt,
    )
