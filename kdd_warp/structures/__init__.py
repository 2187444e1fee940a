"""Stateful device objects: buffers that live on the device and are reused across calls (the voxel hash map, the
sweep preprocessor, the device Gauss-Newton loop, the nearest-neighbour index)."""
