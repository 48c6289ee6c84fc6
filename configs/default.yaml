# General outdoor/hand-held bags; the code's defaults (slam/config.py) are these values, so a
# YAML without `preset:` runs the same. GICP against a local voxel map holds where KISS-ICP's
# constant-velocity point-to-point ICP loses track (2 Hz hand-held swings, narrow-FOV Livox):
# measured in docs/benchmarks.md.
# Each sweep is deskewed again from continuity with the last one's end and kept where it lies
# closer to the map (every preset): hand-held sway and bumps change the motion within a sweep.
# Odometry alone, without -> with it: on this preset 40 fixed corpus bags 32 better, 6 the same,
# 2 worse (both lost by every system), 40 fresh ones 26 better, 14 the same, none worse; the
# orchard preset's 47 fixed and fresh orchards 38 better (lost-by-all Livox 1032 3.19 -> 0.24 m),
# 8 the same, one lost either way on a bare headland turn; the indoor preset's 29 office floors
# 18 better, 10 the same, one lost by all worse. It costs about 1.5-2x the odometry's time
# (docs/odometry.md).
odometry:
  backend: gicp
  max_range: 60.0
  voxel_size: 0.25
  register_every: 1
  gicp:
    deskew_from_continuity: true
keyframes:
  distance: 1.0
  place_length: 10.0
