# Office floors: short ranges, long featureless corridors where point-to-point ICP stalls.
odometry:
  backend: gicp
  max_range: 40.0
  voxel_size: 0.2
keyframes:
  distance: 1.0
  place_length: 15.0
loops:
  temporal_consistency: 3
