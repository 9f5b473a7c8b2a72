"""CAN driver layer, master side: CANopen CiA 301/402, cyclic synchronous torque.

Knows nothing of Delta robots and imports no other package of this project.
"""
