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
# The flat-floor factor (`graph: {floor: flat}`, docs/gnss.md) stays opt-in: on the
# randomized corpus's office floors it made optimized maps worse than their own odometry
# (seed 1031: 0.066 -> 1.38 m; 1029: 0.0064 -> 0.0095 m; 1023: 0.0238 -> 0.0272 m, 0.0237 m
# without it), where the benchmark's one office ring gained (docs/benchmarks.md).
