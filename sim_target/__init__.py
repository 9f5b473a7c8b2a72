"""Virtual Delta plant: three emulated CiA 402 drives over the rigid-body model."""
