"""Cost and accuracy of each odometry backend on one bag, scans read once into memory.

    .venv/bin/python benchmarks/bench_odometry.py BAG [--config indoor] [--gt TUM] [--scans N]
                     [--backend gicp --backend kiss-icp]

Reading and decoding are done before the clock starts, so the figure is the backend's own
cost per scan (sweep preparation, deskew, registration, map update) — what the issue's
"<= 30 ms/scan on 2 cores" target is about. Wall and CPU time are both printed: CPU time of all
threads bounds the idle wall time from above, so it stays meaningful on a busy machine. With --gt it also prints the ATE, the distance
travelled against the truth, the end-point drift in % of distance and, for the GICP backend,
the share of scans flagged degenerate.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--config", default="indoor")
    parser.add_argument("--gt", type=Path, default=None)
    parser.add_argument("--scans", type=int, default=None, help="only the first N scans")
    parser.add_argument("--backend", action="append", choices=["gicp", "kiss-icp"], default=None)
    args = parser.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the `map` command sets it (pipelines/cli.py)

    from slam.config import load_config
    from slam.evaluation import absolute_trajectory_error
    from slam.geometry import interpolate_poses
    from slam.io import open_source
    from slam.odometry import make_backend
    from slam.odometry.degeneracy import scan_constraint
    from slam.trajectory import read_tum

    scans = list(itertools.islice(open_source(args.bag), args.scans))
    points = np.mean([len(s.points) for s in scans])
    print(f"{args.bag}: {len(scans)} scans, {points:.0f} points/scan on average")
    ground_truth = read_tum(args.gt) if args.gt else None
    for backend in args.backend or ["gicp", "kiss-icp"]:
        config = load_config(args.config, {"odometry": {"backend": backend}})
        odometry = make_backend(config.odometry)
        steps = []
        start, start_cpu = time.perf_counter(), time.process_time()
        for scan in scans:
            steps.append(odometry.register(scan))
        elapsed, cpu = time.perf_counter() - start, time.process_time() - start_cpu
        # CPU seconds of this process (all its threads): with the scans in memory nothing waits,
        # so on an idle machine the wall time per scan is at most this, however busy it is now.
        line = f"{backend:9s} {1000 * elapsed / len(scans):6.1f} ms/scan wall, {1000 * cpu / len(scans):6.1f} ms CPU"
        if ground_truth is not None:
            stamps = np.array([s.stamp_ns for s in scans])
            poses = np.stack([s.pose for s in steps])
            error = absolute_trajectory_error((stamps, poses), ground_truth)
            origin = ground_truth[0][0]
            truth = interpolate_poses(
                (ground_truth[0] - origin) * 1e-9, ground_truth[1], (stamps - origin) * 1e-9
            )
            true_travel = float(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum())
            travel = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
            # Both trajectories start at the first scan's frame: the end-point gap is the drift.
            end_drift = float(np.linalg.norm(poses[-1, :3, 3] - truth[-1, :3, 3]))
            line += (
                f"  ATE {error.rmse:7.3f} m  travel {travel:7.1f}/{true_travel:.1f} m"
                f"  end drift {100 * end_drift / true_travel:5.2f} %"
            )
        constraints = [
            scan_constraint(s.information, s.pose, config.odometry.degenerate_ratio)
            for s in steps if s.information is not None
        ]
        if constraints:
            line += f"  degenerate {100 * np.mean([c.degenerate for c in constraints]):4.1f} %"
        print(line, flush=True)


if __name__ == "__main__":
    main()
