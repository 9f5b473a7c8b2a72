import subprocess
import sys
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
