"""Trajectory evaluation: KITTI odometry errors, ATE, RPE (:mod:`.metrics`) and plots (:mod:`.plots`)."""
