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
# Flat floors stay flat (`graph.floor: flat`, docs/gnss.md): the keyframes that agree on one
# floor plane share it as a landmark, weighed by their fits' scatter and by the drift this bag
# shows (none measurable: the factors change nothing). On the randomized corpus's 16 office
# floors no optimized map got worse (worst ATE ratio 1.000; 1.003 on 7 of a fresh draw) and a
# fresh one drifting in height gained (0.162 -> 0.067 m); two office laps end 0.010 m from the
# true height (0.091 m without).
graph:
  floor: flat
