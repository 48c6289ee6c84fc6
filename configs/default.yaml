# General outdoor/hand-held bags; the code's defaults (slam/config.py) are these values, so a
# YAML without `preset:` runs the same. GICP against a local voxel map holds where KISS-ICP's
# constant-velocity point-to-point ICP loses track (2 Hz hand-held swings, narrow-FOV Livox):
# measured in docs/benchmarks.md.
odometry:
  backend: gicp
  max_range: 60.0
  voxel_size: 0.25
  register_every: 1
keyframes:
  distance: 1.0
  place_length: 10.0
