"""CAN driver layer, master side: CANopen CiA 301/402, cyclic synchronous torque.

Knows nothing of Delta robots and imports no other package of this project.
"""

from drivers.pycan import defer_mf4

defer_mf4()  # python-can's asammdf import (0.55 s per process) waits for a .mf4 log
