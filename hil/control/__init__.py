"""The control cycle: controllers, safety supervisor, the 1 kHz loop and its clocks, the run
plan, the RobotIO interface and the in-process SimIO. Imports `hil.robot` and `hil.data` only;
no CAN, Zenoh or Rerun library.
"""
