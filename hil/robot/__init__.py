"""The physics: the Delta robot's model (Table 1), the plant integrator and the reference
trajectories. Imports nothing of ours outside this folder, and no CAN, Zenoh or Rerun library.
"""
