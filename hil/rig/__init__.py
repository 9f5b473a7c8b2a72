"""The rig wiring: the rig config schema, the CAN RobotIO and a whole run (bus, bring-up, loop,
telemetry). The only folder of `hil` that imports `drivers` and `sim_target`.
"""
