#!/usr/bin/env python3
"""Writes drivers/data/delta_drive.eds (CiA 306) from the table below.

The EDS is the shipped artefact; this script keeps it consistent with drivers.objects.
tests/drivers/test_eds.py checks that the shipped file equals this script's output.
Run: python scripts/gen_eds.py
"""

from __future__ import annotations

import sys
from datetime import datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers import objects as o

MANDATORY = (o.DEVICE_TYPE, o.ERROR_REGISTER, o.IDENTITY)  # CiA 306 [MandatoryObjects]
MANUFACTURER_FIRST, MANUFACTURER_LAST = 0x2000, 0x5FFF  # CiA 301 manufacturer-specific area

# CiA 301 data types
U8, U16, U32, I8, I16, I32, VSTR = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004, 0x0009
VAR, ARR, REC = 0x7, 0x8, 0x9

RATED_TORQUE_MNM = 10_000  # 10 N m continuous
MAX_TORQUE_PERMILLE = 2_300  # 23 N m peak, Table 1 of the paper
COUNTS_PER_REV = 2**20
# 0x1016 sub-entries: one for the master's heartbeat, spares for a second master or a
# supervisor (CiA 301 allows 1..127; 4 is what most drives ship).
CONSUMER_HEARTBEAT_ENTRIES = 4
# [FileInfo] dates are constants, not the wall clock, so regenerating gives the same file.
# Bump MODIFIED (and FILE_REVISION) when the object table changes.
CREATED = datetime(2026, 11, 2, 9, 0)
MODIFIED = datetime(2026, 12, 17, 23, 0)
FILE_VERSION = 1
FILE_REVISION = 1


def var(name, dtype, access, default, pdo=0, low=None, high=None):
    return {
        "name": name,
        "type": dtype,
        "access": access,
        "default": default,
        "pdo": pdo,
        "low": low,
        "high": high,
    }


def pdo_comm(kind: str, n: int):
    is_tpdo = kind == "T"
    base = (
        (o.TPDO1_BASE if n == 0 else o.TPDO2_BASE) if is_tpdo else (o.RPDO1_BASE if n == 0 else o.RPDO2_BASE)
    )
    trans = o.TRANS_SYNC_EVERY if n == 0 else o.TRANS_EVENT_PROFILE
    subs = {
        0: var("Highest sub-index supported", U8, "const", 5 if is_tpdo else 2),
        1: var("COB-ID used by " + ("TPDO" if is_tpdo else "RPDO"), U32, "rw", f"$NODEID+0x{base:X}"),
        2: var("Transmission type", U8, "rw", trans),
    }
    if is_tpdo:
        subs[3] = var("Inhibit time", U16, "rw", 0)
        subs[5] = var("Event timer", U16, "rw", 0 if n == 0 else 50)
    return subs


def pdo_map(entries):
    subs = {0: var("Number of mapped objects", U8, "rw", len(entries))}
    for i in range(1, 5):
        # CiA 306: a mapping entry is written as 8 hex digits (index, sub, bit length),
        # the unused ones as 0x00000000; checkers parse them with that pattern.
        value = entries[i - 1] if i <= len(entries) else 0
        subs[i] = var(f"Mapped object {i}", U32, "rw", f"0x{value:08X}")
    return subs


def m(index, sub, bits):
    return (index << 16) | (sub << 8) | bits


OBJECTS = {
    o.DEVICE_TYPE: ("Device type", VAR, var("Device type", U32, "ro", o.DEVICE_TYPE_SERVO_402)),
    o.ERROR_REGISTER: ("Error register", VAR, var("Error register", U8, "ro", 0, pdo=1)),
    o.PREDEFINED_ERROR_FIELD: (
        "Pre-defined error field",
        ARR,
        {
            0: var("Number of errors", U8, "rw", 0),
            **{i: var(f"Standard error field {i}", U32, "ro", 0) for i in range(1, 9)},
        },
    ),
    o.COB_ID_SYNC: ("COB-ID SYNC", VAR, var("COB-ID SYNC", U32, "rw", o.SYNC_COB_ID)),
    o.COMMUNICATION_CYCLE_PERIOD: (
        "Communication cycle period",
        VAR,
        var("Communication cycle period", U32, "rw", 1000),
    ),
    o.MANUFACTURER_DEVICE_NAME: (
        "Manufacturer device name",
        VAR,
        var("Manufacturer device name", VSTR, "const", "Delta HIL direct drive"),
    ),
    o.COB_ID_EMCY: ("COB-ID EMCY", VAR, var("COB-ID EMCY", U32, "rw", f"$NODEID+0x{o.EMCY_BASE:X}")),
    o.CONSUMER_HEARTBEAT_TIME: (
        "Consumer heartbeat time",
        ARR,
        {
            0: var("Highest sub-index supported", U8, "const", CONSUMER_HEARTBEAT_ENTRIES),
            **{
                i: var(f"Consumer heartbeat time {i}", U32, "rw", 0)
                for i in range(1, CONSUMER_HEARTBEAT_ENTRIES + 1)
            },
        },
    ),
    o.PRODUCER_HEARTBEAT_TIME: ("Producer heartbeat time", VAR, var("Producer heartbeat time", U16, "rw", 0)),
    o.IDENTITY: (
        "Identity object",
        REC,
        {
            0: var("Highest sub-index supported", U8, "const", 4),
            1: var("Vendor-ID", U32, "ro", 0x00D17A00),
            2: var("Product code", U32, "ro", 0x00000402),
            3: var("Revision number", U32, "ro", 0x00010000),
            4: var("Serial number", U32, "ro", 0),
        },
    ),
    o.SYNC_COUNTER_OVERFLOW: (
        "Synchronous counter overflow value",
        VAR,
        var("Synchronous counter overflow value", U8, "rw", 0),
    ),
    o.EDS_FILE_REVISION: (
        "EDS file revision",
        VAR,
        var("EDS file revision", U16, "const", f"0x{(FILE_VERSION << 8) | FILE_REVISION:04X}"),
    ),
    o.RPDO_COMM_BASE: ("RPDO1 communication parameter", REC, pdo_comm("R", 0)),
    o.RPDO_COMM_BASE + 1: ("RPDO2 communication parameter", REC, pdo_comm("R", 1)),
    o.RPDO_MAP_BASE: (
        "RPDO1 mapping parameter",
        REC,
        pdo_map([m(o.TARGET_TORQUE, 0, 16), m(o.CONTROLWORD, 0, 16)]),
    ),
    o.RPDO_MAP_BASE + 1: ("RPDO2 mapping parameter", REC, pdo_map([m(o.CONTROLWORD, 0, 16)])),
    o.TPDO_COMM_BASE: ("TPDO1 communication parameter", REC, pdo_comm("T", 0)),
    o.TPDO_COMM_BASE + 1: ("TPDO2 communication parameter", REC, pdo_comm("T", 1)),
    o.TPDO_MAP_BASE: (
        "TPDO1 mapping parameter",
        REC,
        pdo_map([m(o.POSITION_ACTUAL_VALUE, 0, 32), m(o.VELOCITY_ACTUAL_VALUE, 0, 32)]),
    ),
    o.TPDO_MAP_BASE + 1: ("TPDO2 mapping parameter", REC, pdo_map([m(o.STATUSWORD, 0, 16)])),
    o.ABORT_CONNECTION_OPTION_CODE: (
        "Abort connection option code",
        VAR,
        var("Abort connection option code", I16, "rw", o.ABORT_CONNECTION_FAULT),
    ),
    o.ERROR_CODE: ("Error code", VAR, var("Error code", U16, "ro", 0, pdo=1)),
    o.CONTROLWORD: ("Controlword", VAR, var("Controlword", U16, "rww", 0, pdo=1)),
    o.STATUSWORD: ("Statusword", VAR, var("Statusword", U16, "ro", 0, pdo=1)),
    o.QUICK_STOP_OPTION_CODE: ("Quick stop option code", VAR, var("Quick stop option code", I16, "rw", 2)),
    o.MODES_OF_OPERATION: ("Modes of operation", VAR, var("Modes of operation", I8, "rww", 0, pdo=1)),
    o.MODES_OF_OPERATION_DISPLAY: (
        "Modes of operation display",
        VAR,
        var("Modes of operation display", I8, "ro", 0, pdo=1),
    ),
    o.POSITION_ACTUAL_VALUE: (
        "Position actual value",
        VAR,
        var("Position actual value", I32, "ro", 0, pdo=1),
    ),
    o.VELOCITY_ACTUAL_VALUE: (
        "Velocity actual value",
        VAR,
        var("Velocity actual value", I32, "ro", 0, pdo=1),
    ),
    o.TARGET_TORQUE: ("Target torque", VAR, var("Target torque", I16, "rww", 0, pdo=1)),
    o.MAX_TORQUE: ("Max torque", VAR, var("Max torque", U16, "rw", MAX_TORQUE_PERMILLE)),
    o.RATED_TORQUE: ("Motor rated torque", VAR, var("Motor rated torque", U32, "rw", RATED_TORQUE_MNM)),
    o.TORQUE_ACTUAL_VALUE: ("Torque actual value", VAR, var("Torque actual value", I16, "ro", 0, pdo=1)),
    o.SOFTWARE_POSITION_LIMIT: (
        "Software position limit",
        ARR,
        {
            0: var("Highest sub-index supported", U8, "const", 2),
            1: var("Min position limit", I32, "rw", -(COUNTS_PER_REV // 4)),  # -90 deg
            2: var("Max position limit", I32, "rw", COUNTS_PER_REV // 4),  # +90 deg
        },
    ),
    o.POSITION_ENCODER_RESOLUTION: (
        "Position encoder resolution",
        ARR,
        {
            0: var("Highest sub-index supported", U8, "const", 2),
            1: var("Encoder increments", U32, "rw", COUNTS_PER_REV),
            2: var("Motor revolutions", U32, "rw", 1),
        },
    ),
    o.SUPPORTED_DRIVE_MODES: (
        "Supported drive modes",
        VAR,
        var("Supported drive modes", U32, "ro", o.SUPPORTED_MODE_CST_BIT),
    ),
}


def object_lists() -> tuple[list[int], list[int], list[int]]:
    """CiA 306 object lists: (mandatory, optional, manufacturer); each defined index in one.

    Mandatory: 0x1000, 0x1001, 0x1018. Manufacturer: 0x2000-0x5FFF. Optional: every other
    index, the CiA 301 communication objects and the CiA 402 profile objects (0x6000-0x9FFF).
    """
    mandatory = [i for i in sorted(OBJECTS) if i in MANDATORY]
    manufacturer = [i for i in sorted(OBJECTS) if MANUFACTURER_FIRST <= i <= MANUFACTURER_LAST]
    optional = [i for i in sorted(OBJECTS) if i not in mandatory and i not in manufacturer]
    return mandatory, optional, manufacturer


def _eds_time(t: datetime) -> str:
    return t.strftime("%I:%M%p")  # CiA 306: hh:mm(AM|PM)


def _eds_date(t: datetime) -> str:
    return t.strftime("%m-%d-%Y")  # CiA 306: mm-dd-yyyy


def _value(v):
    if isinstance(v, str) and not v.startswith("$NODEID"):
        return v
    if isinstance(v, int) and v >= 0:
        return f"0x{v:X}" if v > 9 else str(v)
    return str(v)


def _var_lines(v):
    lines = [
        f"ParameterName={v['name']}",
        "ObjectType=0x7",
        f"DataType=0x{v['type']:04X}",
        f"AccessType={v['access']}",
        f"DefaultValue={_value(v['default'])}",
        f"PDOMapping={v['pdo']}",
    ]
    return lines


def render() -> str:
    mandatory, optional, manufacturer = object_lists()
    out = [
        "; Delta HIL direct-drive servo drive, CiA 402 cyclic synchronous torque (mode 10).",
        "; Generated by scripts/gen_eds.py; do not edit by hand.",
        "[FileInfo]",
        "FileName=delta_drive.eds",
        f"FileVersion={FILE_VERSION}",
        f"FileRevision={FILE_REVISION}",
        "EDSVersion=4.0",
        "Description=Delta HIL direct drive (CiA 402, CST)",
        f"CreationTime={_eds_time(CREATED)}",
        f"CreationDate={_eds_date(CREATED)}",
        "CreatedBy=Delta HIL developers",
        f"ModificationTime={_eds_time(MODIFIED)}",
        f"ModificationDate={_eds_date(MODIFIED)}",
        "ModifiedBy=Delta HIL developers (scripts/gen_eds.py)",
        "",
        "[DeviceInfo]",
        "VendorName=Delta HIL",
        "VendorNumber=0x00D17A00",
        "ProductName=Delta HIL direct drive",
        "ProductNumber=0x00000402",
        "RevisionNumber=0x00010000",
        "OrderCode=DHIL-DD-23",
        "BaudRate_10=0",
        "BaudRate_20=0",
        "BaudRate_50=0",
        "BaudRate_125=1",
        "BaudRate_250=1",
        "BaudRate_500=1",
        "BaudRate_800=1",
        "BaudRate_1000=1",
        "SimpleBootUpMaster=0",
        "SimpleBootUpSlave=1",
        "Granularity=8",
        "DynamicChannelsSupported=0",
        "GroupMessaging=0",
        "NrOfRXPDO=2",
        "NrOfTXPDO=2",
        "LSS_Supported=0",
        "",
        "[DummyUsage]",
        "Dummy0001=0",
        "Dummy0002=1",
        "Dummy0003=1",
        "Dummy0004=1",
        "Dummy0005=1",
        "Dummy0006=1",
        "Dummy0007=1",
        "",
        "[Comments]",
        "Lines=3",
        # No '=' inside a line: parsers split the entry at every '=' (eds-utils crashed).
        f"Line1=Rated torque 0x6076 is {RATED_TORQUE_MNM} mN m; max torque 0x6072 is "
        f"{MAX_TORQUE_PERMILLE} per mille (23 N m).",
        f"Line2=Encoder: {COUNTS_PER_REV} increments per revolution (0x608F); velocity in increments/s.",
        "Line3=Torque quantum on the wire: 1 per mille of rated torque, that is 0.01 N m.",
        "",
    ]
    for title, ids in (
        ("MandatoryObjects", mandatory),
        ("OptionalObjects", optional),
        ("ManufacturerObjects", manufacturer),
    ):
        out.append(f"[{title}]")
        out.append(f"SupportedObjects={len(ids)}")
        out.extend(f"{i + 1}=0x{idx:04X}" for i, idx in enumerate(ids))
        out.append("")
    for idx in sorted(OBJECTS):
        name, otype, body = OBJECTS[idx]
        out.append(f"[{idx:04X}]")
        if otype == VAR:
            out.extend(_var_lines(body))
        else:
            out += [f"ParameterName={name}", f"ObjectType=0x{otype:X}", f"SubNumber={len(body)}"]
        out.append("")
        if otype != VAR:
            for sub, v in body.items():
                out.append(f"[{idx:04X}sub{sub:X}]")
                out.extend(_var_lines(v))
                out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    path = Path(__file__).resolve().parents[1] / "drivers" / "data" / "delta_drive.eds"
    path.write_text(render())
    print(f"wrote {path}")
