"""LiDAR odometry: the KDDOdometry pipeline (``pipeline``), its grouped config (``config``), the front-end policy and
front-ends, the guess validation, the bootstrap, the adaptive threshold and the motion model. The voxel map and the
sweep preprocessor it drives are in :mod:`kdd_warp.structures`."""
