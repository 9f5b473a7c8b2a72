"""The rig wiring: the rig config schema, the CAN RobotIO and a whole run (bus, bring-up, loop,
telemetry). The only folder of `hil` that imports `drivers` and `sim_target`.
"""

from drivers.pycan import defer_mf4

defer_mf4()  # before python-can is first imported: its asammdf import waits for a .mf4 log
