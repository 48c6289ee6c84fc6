# Office floors: short ranges, featureless corridors.
odometry:
  max_range: 40.0
  voxel_size: 0.25
keyframes:
  distance: 1.0
  place_length: 15.0
loops:
  temporal_consistency: 3
