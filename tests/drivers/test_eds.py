import configparser
import re
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import canopen

from drivers import objects as o
from drivers.eds import EDS_PATH, load_od

ROOT = Path(__file__).resolve().parents[2]


def test_shipped_eds_is_the_generator_output():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import gen_eds
    finally:
        sys.path.pop(0)
    assert EDS_PATH.read_text() == gen_eds.render()


def test_canopen_reads_the_eds_with_node_id_substitution():
    od = load_od(3)
    assert isinstance(od, canopen.ObjectDictionary)
    assert od[o.DEVICE_TYPE].default == o.DEVICE_TYPE_SERVO_402
    assert od[o.TPDO_COMM_BASE][1].default == 0x183
    assert od[o.RPDO_COMM_BASE][1].default == 0x203
    assert od[o.COB_ID_EMCY].default == 0x83
    for index in (
        o.CONTROLWORD,
        o.STATUSWORD,
        o.TARGET_TORQUE,
        o.POSITION_ACTUAL_VALUE,
        o.VELOCITY_ACTUAL_VALUE,
        o.MODES_OF_OPERATION,
    ):
        assert od[index].pdo_mappable, hex(index)
    assert od[o.RATED_TORQUE].default == 10_000 and od[o.MAX_TORQUE].default == 2300
    assert od[o.POSITION_ENCODER_RESOLUTION][1].default == 2**20
    assert o.DUMMY_INTEGER16 in od  # dummy mapping for the shared torque RPDO


def test_eds_parses_as_plain_ini():
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            f"import configparser;c=configparser.RawConfigParser();"
            f"c.read(r'{EDS_PATH}');print(len(c.sections()))",
        ],
        capture_output=True,
        text=True,
    )
    assert int(out.stdout) > 40


def _eds_sections() -> configparser.RawConfigParser:
    # Read the file on our own (not through drivers.eds or canopen), keys case-sensitive.
    c = configparser.RawConfigParser()
    c.optionxform = str  # type: ignore[assignment,method-assign]
    c.read_string(EDS_PATH.read_text())
    return c


def _object_list(c: configparser.RawConfigParser, section: str) -> list[int]:
    entries = c[section]
    n = int(entries["SupportedObjects"], 0)
    listed = [int(entries[str(i)], 0) for i in range(1, n + 1)]
    assert set(entries) == {"SupportedObjects", *map(str, range(1, n + 1))}, section
    return listed


def test_every_defined_object_is_in_exactly_one_object_list():
    c = _eds_sections()
    defined = {int(s, 16) for s in c.sections() if re.fullmatch(r"[0-9A-Fa-f]{4}", s)}
    lists = {s: _object_list(c, s) for s in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects")}
    listed = [i for ids in lists.values() for i in ids]
    assert len(listed) == len(set(listed)), "an index is listed twice"
    assert set(listed) == defined, (
        f"defined, not listed: {sorted(map(hex, defined - set(listed)))}; "
        f"listed, not defined: {sorted(map(hex, set(listed) - defined))}"
    )
    # CiA 306 4.5.2: which list an index belongs to.
    assert sorted(lists["MandatoryObjects"]) == [0x1000, 0x1001, 0x1018]
    assert all(0x2000 <= i <= 0x5FFF for i in lists["ManufacturerObjects"])
    assert not any(0x2000 <= i <= 0x5FFF for i in lists["OptionalObjects"])
    for index in (o.CONTROLWORD, o.STATUSWORD, o.TARGET_TORQUE, o.ABORT_CONNECTION_OPTION_CODE):
        assert index in lists["OptionalObjects"], hex(index)  # the CiA 402 profile is visible


def test_eds_file_info_has_cia306_dates_and_no_equals_in_comments():
    c = _eds_sections()
    info = c["FileInfo"]
    for key in ("CreationTime", "ModificationTime"):
        assert re.fullmatch(r"(0[1-9]|1[0-2]):[0-5][0-9](AM|PM)", info[key]), key
    for key in ("CreationDate", "ModificationDate"):
        assert re.fullmatch(r"(0[1-9]|1[0-2])-(0[1-9]|[12][0-9]|3[01])-[0-9]{4}", info[key]), key
    assert info["ModifiedBy"] and info["CreatedBy"]
    created = datetime.strptime(f"{info['CreationDate']} {info['CreationTime']}", "%m-%d-%Y %I:%M%p")
    modified = datetime.strptime(f"{info['ModificationDate']} {info['ModificationTime']}", "%m-%d-%Y %I:%M%p")
    assert created <= modified
    raw = EDS_PATH.read_text().split("[Comments]\n", 1)[1].split("\n\n", 1)[0].splitlines()
    assert int(raw[0].removeprefix("Lines=")) == len(raw) - 1
    for line in raw:
        assert line.count("=") == 1, line


def test_mapping_entries_are_eight_hex_digits_including_the_unused_ones():
    c = _eds_sections()
    seen_unused = 0
    for s in c.sections():
        m = re.fullmatch(r"(1[67A-Ba-b][0-9A-Fa-f]{2})sub([1-9A-Fa-f][0-9A-Fa-f]?)", s)
        if not m or not 0x1600 <= int(m[1], 16) <= 0x1BFF or 0x1800 <= int(m[1], 16) <= 0x19FF:
            continue
        value = c[s]["DefaultValue"]
        assert re.fullmatch(r"0x[0-9A-F]{8}", value), (s, value)
        seen_unused += value == "0x00000000"
    assert seen_unused > 0


def test_abort_connection_option_and_heartbeat_consumers_for_a_master():
    od = load_od(5)
    abort = od[o.ABORT_CONNECTION_OPTION_CODE]
    assert abort.data_type == canopen.objectdictionary.INTEGER16
    assert abort.writable and abort.readable
    assert abort.default == o.ABORT_CONNECTION_FAULT
    consumers = od[o.CONSUMER_HEARTBEAT_TIME]
    n = consumers[0].default
    assert n >= 4
    for sub in range(1, n + 1):
        assert consumers[sub].writable and consumers[sub].data_type == canopen.objectdictionary.UNSIGNED32
    c = _eds_sections()
    assert od[o.EDS_FILE_REVISION].default == (
        int(c["FileInfo"]["FileVersion"]) << 8 | int(c["FileInfo"]["FileRevision"])
    )


def test_an_independent_cia306_checker_finds_no_error_and_fixes_nothing():
    exe = Path(sys.executable).parent / "eds-validate"
    assert exe.exists(), "eds-validate (PyPI eds-utils) is a test dependency"
    out = subprocess.run([str(exe), str(EDS_PATH)], capture_output=True, text=True, timeout=20)
    # eds-validate prints each error (auto-fixes are 'AUTO-FIXED: ...') on stderr, exits 1.
    assert (out.returncode, out.stdout, out.stderr) == (0, "", "")


def test_the_checker_does_catch_what_the_old_generator_wrote(tmp_path):
    # The checker is not a rubber stamp: an object dropped from its list, a short mapping
    # entry and an '=' in a comment line each make it fail. (eds-utils 0.3.1 words the
    # unlisted case backwards, "was in [OptionalObjects], but does not exist".)
    text = EDS_PATH.read_text()
    broken = {
        "unlisted": (re.sub(r"\n\d+=0x6040\n", "\n", text), "0x6040 was in [OptionalObjects]"),
        "short_mapping": (text.replace("DefaultValue=0x00000000", "DefaultValue=0", 1), "misformatted"),
        "comment_equals": (text.replace("Line3=Torque quantum", "Line3=Torque = quantum"), "Traceback"),
    }
    exe = Path(sys.executable).parent / "eds-validate"
    for name, (body, complaint) in broken.items():
        assert body != text, name
        path = tmp_path / f"{name}.eds"
        path.write_text(body)
        out = subprocess.run([str(exe), str(path)], capture_output=True, text=True, timeout=20)
        assert out.returncode != 0 and complaint in out.stderr, (name, out.stderr[-300:])


def test_the_emulated_drive_serves_the_new_entries_over_sdo():
    # sim_target builds its dictionary from this EDS: a master reaches 0x1016:1-4, 0x6007 and
    # 0x2000 by SDO (canopen's client, the emulator in its thread on a virtual bus).
    import can

    from sim_target.emulator import DeltaEmulator
    from sim_target.options import EmulatorOptions

    channel = f"test-eds-{id(object())}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    emu = DeltaEmulator(emu_bus, EmulatorOptions())
    net = canopen.Network(can.Bus(interface="virtual", channel=channel))
    net.connect()
    emu.start()
    try:
        node = net.add_node(1, str(EDS_PATH))
        for sub in range(1, 5):
            value = ((100 + sub) << 16) | 500  # producer 101..104, 500 ms
            node.sdo[o.CONSUMER_HEARTBEAT_TIME][sub].raw = value
            assert node.sdo[o.CONSUMER_HEARTBEAT_TIME][sub].raw == value
        node.sdo[o.ABORT_CONNECTION_OPTION_CODE].raw = o.ABORT_CONNECTION_QUICK_STOP
        assert node.sdo[o.ABORT_CONNECTION_OPTION_CODE].raw == o.ABORT_CONNECTION_QUICK_STOP
        assert node.sdo[o.EDS_FILE_REVISION].raw == load_od(1)[o.EDS_FILE_REVISION].default
    finally:
        net.disconnect()
        emu.stop()
        emu_bus.shutdown()
