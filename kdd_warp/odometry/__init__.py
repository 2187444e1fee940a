"""LiDAR odometry: configuration, voxel hash map, adaptive threshold, deskew, and the KDDOdometry pipeline."""
