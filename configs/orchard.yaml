# Orchards: repetitive rows ~3.5 m apart. Aliasing loops between neighbouring aisles look
# perfect to ICP, so loops must agree with odometry (which drifts little there) and with
# several consecutive queries.
# Trunks and canopy register as well from 0.35 m voxel means as from 0.25 m ones, for 20 %
# less time (docs/benchmarks.md); the places and the map keep the finer voxels.
# Every scan registered: every second one interpolated cost 2.4x ATE on an orchard made
# outside this repository (issue 22); `odometry.register_every: 2` stays an option.
# The voxel map at the registration voxel too: 0.5 m Gaussians average posts, wires and
# thin canopy into blobs that the 0.35 m voxel means fit loosely. On the 13 orchards and
# vineyards of the fixed corpus, 9 drifted less (a spring vineyard 0.82 -> 0.15 m), 3 the same
# and one Livox orchard more (0.040 -> 0.051 m); on office floors 0.2 m maps drifted more, so
# the code default stays 0.5 m (docs/odometry.md).
# Nearest-mean correspondences: matched to the voxel a point falls in, the fit along a row
# (held by trunks and posts a few voxels wide) jittered by several centimetres scan to scan;
# to the nearest voxel mean it does not, and canopy and grass count as scatter, not as planes
# of arbitrary normals (docs/odometry.md, with what each costs).
odometry:
  backend: gicp
  max_range: 60.0
  voxel_size: 0.35
  register_every: 1
  gicp:
    map_voxel_size: 0.35
    correspondences: nearest
keyframes:
  distance: 1.0
  place_length: 20.0
  place_voxel_size: 0.25
mapping:
  voxel_size: 0.125
loops:
  temporal_consistency: 4
  verification:
    drift_fraction: 0.01
    max_odometry_disagreement: 0.5
# trunks.csv beside the grid: trunk positions and rows (docs/export.md).
grid:
  trunks: true
