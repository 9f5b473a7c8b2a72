"""Virtual Delta plant: three emulated CiA 402 drives over the rigid-body model."""

from drivers.pycan import defer_mf4  # python-can without asammdf until a .mf4 log is opened

defer_mf4()
