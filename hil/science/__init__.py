"""The science harnesses: the direct closed loop, the paper's experiments and report, the
fault matrix. They import the core and run rigs through `hil.rig.runner`.
"""
