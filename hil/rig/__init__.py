"""The rig wiring: the rig config schema, the CAN RobotIO and a whole run (bus, bring-up, loop,
telemetry). The only folder of `hil` that imports `drivers` and `sim_target`.
"""

from drivers.pycan import defer_mf4

defer_mf4()  # before python-can is first imported: its asammdf import waits for a .mf4 log


def run_rig(*args, **kwargs):  # the signature is runner.run_rig's
    """`hil.rig.runner.run_rig` (one whole run on the rig of a config); imported lazily so that
    reading a config does not load the runner."""
    from hil.rig.runner import run_rig as _run_rig

    return _run_rig(*args, **kwargs)


__all__ = ["run_rig"]
