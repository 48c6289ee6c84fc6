# Office floors: short ranges, long featureless corridors where point-to-point ICP stalls.
# A corridor lets ICP slide a place along it with a perfect fit, so a loop must also agree
# with the odometry, which drifts about 0.3 % of distance here (docs/benchmarks.md).
# Every scan registered: every second one interpolated cost 2.4x ATE on an orchard made
# outside this repository (issue 22); `odometry.register_every: 2` stays an option.
odometry:
  backend: gicp
  max_range: 40.0
  voxel_size: 0.2
  register_every: 1
keyframes:
  distance: 1.0
  place_length: 15.0
loops:
  temporal_consistency: 3
  verification:
    drift_fraction: 0.02
# One flat floor per map: a ground-plane factor per keyframe holds its height and tilt to the
# floor it sees (z error after two laps of an office ring 0.091 -> 0.009 m, docs/benchmarks.md,
# GNSS and flat floors); `graph: {floor: off}` for ramps, stairs or several storeys.
graph:
  floor: flat
