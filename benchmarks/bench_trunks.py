"""Trunk detection and row assignment (trunks.csv) against the simulator's trees, on a whole
orchard mapped with the exact ground truth (too slow for the test suite; docs/export.md).

    .venv/bin/python benchmarks/bench_trunks.py                      # default orchard, summer, seed 7
    .venv/bin/python benchmarks/bench_trunks.py --season spring --every 6

Maps every ``--every``-th scan of the whole route with the per-column ground truth
(``tests/conftest.simulated_map``, at the orchard preset's map voxel), runs the ground fit and
``slam.trunks.detect_trunks`` with the orchard preset's settings, and prints the share of
simulated trees found within 0.3 m, the centre error, the stems that are no tree, and whether
each simulated row lands in one detected row.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the tests' truth helpers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--season", default="summer")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--every", type=int, default=6, help="map every n-th scan")
    args = parser.parse_args()

    from scipy.spatial import cKDTree

    from conftest import simulated_map
    from pipelines.export import height_above_ground
    from slam.config import load_config
    from slam.trunks import detect_trunks
    from test_grid import _to_map, _true_trunks

    config = load_config("orchard")
    simulation, points, _ = simulated_map(
        "orchard", every=args.every, voxel_size=config.mapping.voxel_size, seed=args.seed, season=args.season
    )
    height = height_above_ground(points, config.grid)
    trunks = detect_trunks(points, height, band=tuple(config.grid.trunk_band))
    truth, rows = _true_trunks(simulation.world)
    truth = _to_map(truth, simulation.first_pose_world)[:, :2]
    distance, nearest = cKDTree(trunks.xy).query(truth)
    found = distance <= 0.3
    print(f"{args.season}, seed {args.seed}, {simulation.n_scans} scans (every {args.every}th mapped), "
          f"{len(points)} map points")
    print(f"trees found within 0.3 m: {found.sum()} / {len(truth)} ({100 * found.mean():.1f} %), centre error "
          f"median {100 * np.median(distance[found]):.1f} cm, p90 {100 * np.percentile(distance[found], 90):.1f} cm")
    other = cKDTree(truth).query(trunks.xy)[0] > 0.3
    print(f"other stems: {other.sum()} ({(other & (trunks.row >= 0)).sum()} in rows)")
    labels, true_rows = trunks.row[nearest[found]], rows[found]
    dominant = {}
    for row in np.unique(true_rows):
        values, counts = np.unique(labels[true_rows == row], return_counts=True)
        dominant[int(row)] = (int(values[np.argmax(counts)]), float(counts.max() / counts.sum()))
    distinct = len({label for label, _ in dominant.values()}) == len(dominant)
    print("simulated row -> detected row (share of its trees):",
          ", ".join(f"{r}->{label} ({share:.0%})" for r, (label, share) in dominant.items()),
          "; all distinct" if distinct else "; NOT distinct")


if __name__ == "__main__":
    main()
