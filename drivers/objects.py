"""Every CANopen index, sub-index, COB-ID and constant this project uses (CiA 301, CiA 402).

One module, so that a number appears once. Names follow the standards' object names.
"""

from __future__ import annotations

from typing import Final

# --- CiA 301 function codes: COB-ID = base + node id (pre-defined connection set) ---
NMT_COB_ID: Final = 0x000
SYNC_COB_ID: Final = 0x080
EMCY_BASE: Final = 0x080
TPDO1_BASE: Final = 0x180
RPDO1_BASE: Final = 0x200
TPDO2_BASE: Final = 0x280
RPDO2_BASE: Final = 0x300
SDO_TX_BASE: Final = 0x580  # server (drive) -> client (master)
SDO_RX_BASE: Final = 0x600  # client -> server
HEARTBEAT_BASE: Final = 0x700
FUNCTION_CODE_MASK: Final = 0x780
NODE_ID_MASK: Final = 0x07F
# RPDO1 of "node 0": no node can have id 0, so the pre-defined set never uses it; we use it
# for the shared torque RPDO that all drives receive (each maps its own 2 bytes).
SHARED_TORQUE_COB_ID: Final = 0x200
# COB-ID bit 31 in 0x14xx/0x18xx sub 1: 1 = PDO not valid (disabled).
PDO_COB_ID_INVALID: Final = 0x8000_0000

NODE_ID_MIN: Final = 1
NODE_ID_MAX: Final = 127

# --- NMT (CiA 301 7.2.8.3.1) ---
NMT_START: Final = 0x01
NMT_STOP: Final = 0x02
NMT_ENTER_PRE_OPERATIONAL: Final = 0x80
NMT_RESET_NODE: Final = 0x81
NMT_RESET_COMMUNICATION: Final = 0x82
# Heartbeat / boot-up state byte (CiA 301 7.2.8.3.2.1)
HB_BOOTUP: Final = 0x00
HB_STOPPED: Final = 0x04
HB_OPERATIONAL: Final = 0x05
HB_PRE_OPERATIONAL: Final = 0x7F
HEARTBEAT_STATE_NAMES: Final = {
    HB_BOOTUP: "INITIALISING",
    HB_STOPPED: "STOPPED",
    HB_OPERATIONAL: "OPERATIONAL",
    HB_PRE_OPERATIONAL: "PRE-OPERATIONAL",
}

# --- CiA 301 communication profile area ---
DEVICE_TYPE: Final = 0x1000
ERROR_REGISTER: Final = 0x1001
PREDEFINED_ERROR_FIELD: Final = 0x1003
COB_ID_SYNC: Final = 0x1005
COMMUNICATION_CYCLE_PERIOD: Final = 0x1006  # microseconds
MANUFACTURER_DEVICE_NAME: Final = 0x1008
COB_ID_EMCY: Final = 0x1014
CONSUMER_HEARTBEAT_TIME: Final = 0x1016  # sub n: (node id << 16) | time ms
PRODUCER_HEARTBEAT_TIME: Final = 0x1017  # ms
IDENTITY: Final = 0x1018
IDENTITY_VENDOR_ID: Final = 1
IDENTITY_PRODUCT_CODE: Final = 2
IDENTITY_REVISION: Final = 3
IDENTITY_SERIAL: Final = 4
SYNC_COUNTER_OVERFLOW: Final = 0x1019
RPDO_COMM_BASE: Final = 0x1400
RPDO_MAP_BASE: Final = 0x1600
TPDO_COMM_BASE: Final = 0x1800
TPDO_MAP_BASE: Final = 0x1A00
PDO_COMM_COB_ID: Final = 1
PDO_COMM_TRANSMISSION_TYPE: Final = 2
PDO_COMM_INHIBIT_TIME: Final = 3  # TPDO only, 100 us units
PDO_COMM_EVENT_TIMER: Final = 5  # ms
# Transmission types (CiA 301 7.5.2.35)
TRANS_SYNC_EVERY: Final = 1  # synchronous, every SYNC
TRANS_EVENT_MANUFACTURER: Final = 254
TRANS_EVENT_PROFILE: Final = 255  # event driven (on change) + event timer

# Dummy mapping objects (CiA 301 7.4.7.1): map to skip bytes of a shared PDO.
DUMMY_INTEGER16: Final = 0x0003

# --- Manufacturer-specific area (0x2000-0x5FFF) ---
# The revision of the EDS the drive's object dictionary was built from ([FileInfo]
# FileVersion << 8 | FileRevision): a master reads it by SDO to check it holds the same EDS.
EDS_FILE_REVISION: Final = 0x2000

# --- CiA 402 device profile ---
DEVICE_TYPE_SERVO_402: Final = 0x0002_0192  # profile 402, additional info 0x0002 servo drive
DEVICE_PROFILE_402: Final = 0x0192
# 0x6007: the drive's reaction when it loses its master (heartbeat consumer 0x1016 timeout,
# CiA 402 6.2.1 / 8.4.1). INTEGER16; values below, -32768..-1 are manufacturer specific.
ABORT_CONNECTION_OPTION_CODE: Final = 0x6007
ABORT_CONNECTION_NO_ACTION: Final = 0
ABORT_CONNECTION_FAULT: Final = 1  # fault signal: Fault reaction active, then Fault
ABORT_CONNECTION_DISABLE_VOLTAGE: Final = 2  # disable voltage command
ABORT_CONNECTION_QUICK_STOP: Final = 3  # quick stop command (follows 0x605A)
ABORT_CONNECTION_OPTION_NAMES: Final = {
    ABORT_CONNECTION_NO_ACTION: "no action",
    ABORT_CONNECTION_FAULT: "fault signal",
    ABORT_CONNECTION_DISABLE_VOLTAGE: "disable voltage",
    ABORT_CONNECTION_QUICK_STOP: "quick stop",
}
ERROR_CODE: Final = 0x603F
CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
QUICK_STOP_OPTION_CODE: Final = 0x605A
MODES_OF_OPERATION: Final = 0x6060
MODES_OF_OPERATION_DISPLAY: Final = 0x6061
POSITION_ACTUAL_VALUE: Final = 0x6064  # increments
VELOCITY_ACTUAL_VALUE: Final = 0x606C  # increments / s
TARGET_TORQUE: Final = 0x6071  # per mille of rated torque
MAX_TORQUE: Final = 0x6072  # per mille of rated torque
RATED_TORQUE: Final = 0x6076  # mN m
TORQUE_ACTUAL_VALUE: Final = 0x6077  # per mille of rated torque
SOFTWARE_POSITION_LIMIT: Final = 0x607D  # sub 1 min, sub 2 max, increments
POSITION_ENCODER_RESOLUTION: Final = 0x608F  # sub 1 increments, sub 2 motor revolutions
SUPPORTED_DRIVE_MODES: Final = 0x6502

MODE_CYCLIC_SYNC_TORQUE: Final = 10  # CiA 402 mode "cst"
SUPPORTED_MODE_CST_BIT: Final = 1 << 9

# --- Error register 0x1001 bits (CiA 301 7.5.2.2) ---
ERROR_REGISTER_BITS: Final = {
    0: "generic",
    1: "current",
    2: "voltage",
    3: "temperature",
    4: "communication",
    5: "device profile specific",
    7: "manufacturer specific",
}

# --- EMCY error codes (CiA 301 table 21, CiA 402 table) we emit or decode by name ---
EMCY_NO_ERROR: Final = 0x0000
EMCY_GENERIC: Final = 0x1000
EMCY_CURRENT: Final = 0x2000
EMCY_OVERCURRENT_DEVICE_OUTPUT: Final = 0x2310
EMCY_VOLTAGE: Final = 0x3000
EMCY_DC_LINK_UNDER_VOLTAGE: Final = 0x3220
EMCY_TEMPERATURE: Final = 0x4000
EMCY_DEVICE_HARDWARE: Final = 0x5000
EMCY_SOFTWARE: Final = 0x6000
EMCY_MONITORING: Final = 0x8000
EMCY_COMMUNICATION: Final = 0x8100
EMCY_CAN_OVERRUN: Final = 0x8110
EMCY_CAN_PASSIVE: Final = 0x8120
EMCY_HEARTBEAT_ERROR: Final = 0x8130
EMCY_CAN_BUS_OFF_RECOVERED: Final = 0x8140
EMCY_PDO_LENGTH: Final = 0x8210
EMCY_RPDO_TIMEOUT: Final = 0x8250
EMCY_POSITION_CONTROL: Final = 0x8600  # CiA 402: positioning controller
EMCY_FOLLOWING_ERROR: Final = 0x8611
EMCY_SYNC_ERROR: Final = 0x8700  # CiA 402: sync controller
EMCY_SOFTWARE_POSITION_LIMIT: Final = 0xFF01  # manufacturer specific: position limit hit
# Longest prefix first: a code is described by the most specific known entry.
EMCY_DESCRIPTIONS: Final = {
    EMCY_NO_ERROR: "error reset or no error",
    EMCY_GENERIC: "generic error",
    EMCY_CURRENT: "current",
    EMCY_OVERCURRENT_DEVICE_OUTPUT: "overcurrent at device output",
    EMCY_VOLTAGE: "voltage",
    EMCY_DC_LINK_UNDER_VOLTAGE: "DC link under-voltage",
    EMCY_TEMPERATURE: "temperature",
    EMCY_DEVICE_HARDWARE: "device hardware",
    EMCY_SOFTWARE: "device software",
    EMCY_MONITORING: "monitoring",
    EMCY_COMMUNICATION: "communication",
    EMCY_CAN_OVERRUN: "CAN overrun (objects lost)",
    EMCY_CAN_PASSIVE: "CAN in error passive mode",
    EMCY_HEARTBEAT_ERROR: "life guard or heartbeat error",
    EMCY_CAN_BUS_OFF_RECOVERED: "recovered from bus off",
    EMCY_PDO_LENGTH: "PDO not processed due to length error",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
    EMCY_POSITION_CONTROL: "positioning controller",
    EMCY_FOLLOWING_ERROR: "following error",
    EMCY_SYNC_ERROR: "sync controller (SYNC lost)",
    EMCY_SOFTWARE_POSITION_LIMIT: "software position limit exceeded",
}

# --- SDO abort codes (CiA 301 table 22) the master tells apart ---
ABORT_OBJECT_DOES_NOT_EXIST: Final = 0x0602_0000
ABORT_SUBINDEX_DOES_NOT_EXIST: Final = 0x0609_0011
ABORT_VALUE_RANGE: Final = 0x0609_0030
ABORTS_ABSENT: Final = (ABORT_OBJECT_DOES_NOT_EXIST, ABORT_SUBINDEX_DOES_NOT_EXIST)

# --- CiA 301 data types (7.4.7.1) ---
BOOLEAN: Final = 0x0001
INTEGER8: Final = 0x0002
INTEGER16: Final = 0x0003
INTEGER32: Final = 0x0004
UNSIGNED8: Final = 0x0005
UNSIGNED16: Final = 0x0006
UNSIGNED32: Final = 0x0007
VISIBLE_STRING: Final = 0x0009
DATA_TYPE_NAMES: Final = {
    BOOLEAN: "BOOLEAN",
    INTEGER8: "INTEGER8",
    INTEGER16: "INTEGER16",
    INTEGER32: "INTEGER32",
    UNSIGNED8: "UNSIGNED8",
    UNSIGNED16: "UNSIGNED16",
    UNSIGNED32: "UNSIGNED32",
    VISIBLE_STRING: "VISIBLE_STRING",
}
# Short names accepted on the command line (`hil drives sdo ... --type u16`).
DATA_TYPE_SHORT: Final = {
    "bool": BOOLEAN,
    "i8": INTEGER8,
    "i16": INTEGER16,
    "i32": INTEGER32,
    "u8": UNSIGNED8,
    "u16": UNSIGNED16,
    "u32": UNSIGNED32,
    "str": VISIBLE_STRING,
}

# --- The standard objects a master uses, with the names and types CiA 301 / CiA 402 give them.
# The master needs no drive's EDS: every object it reads or writes is one of these (a
# vendor's EDS, when given, only adds names and its manufacturer objects). Tuple: (index,
# sub or None for a plain variable, name, data type, access). Records list their subs.
STANDARD_VARIABLES: Final = (
    (DEVICE_TYPE, "Device type", UNSIGNED32, "ro"),
    (ERROR_REGISTER, "Error register", UNSIGNED8, "ro"),
    (COB_ID_SYNC, "COB-ID SYNC message", UNSIGNED32, "rw"),
    (COMMUNICATION_CYCLE_PERIOD, "Communication cycle period", UNSIGNED32, "rw"),
    (MANUFACTURER_DEVICE_NAME, "Manufacturer device name", VISIBLE_STRING, "const"),
    (0x1009, "Manufacturer hardware version", VISIBLE_STRING, "const"),
    (0x100A, "Manufacturer software version", VISIBLE_STRING, "const"),
    (COB_ID_EMCY, "COB-ID EMCY", UNSIGNED32, "rw"),
    (PRODUCER_HEARTBEAT_TIME, "Producer heartbeat time", UNSIGNED16, "rw"),
    (SYNC_COUNTER_OVERFLOW, "Synchronous counter overflow value", UNSIGNED8, "rw"),
    (ABORT_CONNECTION_OPTION_CODE, "Abort connection option code", INTEGER16, "rw"),
    (ERROR_CODE, "Error code", UNSIGNED16, "ro"),
    (CONTROLWORD, "Controlword", UNSIGNED16, "rw"),
    (STATUSWORD, "Statusword", UNSIGNED16, "ro"),
    (QUICK_STOP_OPTION_CODE, "Quick stop option code", INTEGER16, "rw"),
    (MODES_OF_OPERATION, "Modes of operation", INTEGER8, "rw"),
    (MODES_OF_OPERATION_DISPLAY, "Modes of operation display", INTEGER8, "ro"),
    (POSITION_ACTUAL_VALUE, "Position actual value", INTEGER32, "ro"),
    (VELOCITY_ACTUAL_VALUE, "Velocity actual value", INTEGER32, "ro"),
    (TARGET_TORQUE, "Target torque", INTEGER16, "rw"),
    (MAX_TORQUE, "Max torque", UNSIGNED16, "rw"),
    (RATED_TORQUE, "Motor rated torque", UNSIGNED32, "rw"),
    (TORQUE_ACTUAL_VALUE, "Torque actual value", INTEGER16, "ro"),
    (SUPPORTED_DRIVE_MODES, "Supported drive modes", UNSIGNED32, "ro"),
)
# (index, name, sub 0 name, ((sub, name, type, access), ...))
STANDARD_RECORDS: Final = (
    (
        PREDEFINED_ERROR_FIELD,
        "Pre-defined error field",
        "Number of errors",
        tuple((k, f"Standard error field {k}", UNSIGNED32, "ro") for k in range(1, 9)),
    ),
    (
        CONSUMER_HEARTBEAT_TIME,
        "Consumer heartbeat time",
        "Number of entries",
        tuple((k, f"Consumer heartbeat time {k}", UNSIGNED32, "rw") for k in range(1, 5)),
    ),
    (
        IDENTITY,
        "Identity object",
        "Number of entries",
        (
            (IDENTITY_VENDOR_ID, "Vendor-ID", UNSIGNED32, "ro"),
            (IDENTITY_PRODUCT_CODE, "Product code", UNSIGNED32, "ro"),
            (IDENTITY_REVISION, "Revision number", UNSIGNED32, "ro"),
            (IDENTITY_SERIAL, "Serial number", UNSIGNED32, "ro"),
        ),
    ),
    (
        SOFTWARE_POSITION_LIMIT,
        "Software position limit",
        "Highest sub-index supported",
        ((1, "Min position limit", INTEGER32, "rw"), (2, "Max position limit", INTEGER32, "rw")),
    ),
    (
        POSITION_ENCODER_RESOLUTION,
        "Position encoder resolution",
        "Highest sub-index supported",
        ((1, "Encoder increments", UNSIGNED32, "rw"), (2, "Motor revolutions", UNSIGNED32, "rw")),
    ),
)
STANDARD_PDO_COUNT: Final = 4  # PDOs 1-4 of each direction (the pre-defined connection set)
PDO_MAP_ENTRIES: Final = 8
