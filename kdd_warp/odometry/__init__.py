"""LiDAR odometry: configuration, scan preprocessing (crop, deskew, voxels), voxel hash map, adaptive threshold,
scan-to-scan front-ends, and the KDDOdometry pipeline."""
