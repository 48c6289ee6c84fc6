# Orchards: repetitive rows ~3.5 m apart. Aliasing loops between neighbouring aisles look
# perfect to ICP, so loops must agree with odometry (which drifts little there) and with
# several consecutive queries.
odometry:
  backend: gicp
  max_range: 60.0
  voxel_size: 0.25
keyframes:
  distance: 1.0
  place_length: 20.0
loops:
  temporal_consistency: 4
  verification:
    drift_fraction: 0.01
    max_odometry_disagreement: 0.5
