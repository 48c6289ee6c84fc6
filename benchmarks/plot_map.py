"""Top view of a `map build` output: the corrected map beside the trajectories.

    .venv/bin/python benchmarks/plot_map.py BUILD_DIR --gt ground_truth.tum --out docs/img/orchard.png

Left: the map (map.ply) seen from above, coloured by height. Right: odometry, optimized
trajectory and ground truth (aligned to the optimized one, SE(3)), with accepted loops.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("build_dir", type=Path)
    parser.add_argument("--gt", type=Path, default=None)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", default=None)
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import open3d as o3d

    from slam.evaluation import absolute_trajectory_error, associate
    from slam.trajectory import read_tum

    cloud = o3d.t.io.read_point_cloud(str(args.build_dir / "map.ply"))
    points = cloud.point.positions.numpy()
    keep = np.random.default_rng(0).permutation(len(points))[: 400_000]
    points = points[keep]
    optimized = read_tum(args.build_dir / "trajectory.tum")
    odometry = read_tum(args.build_dir / "odometry.tum")
    keyframes = read_tum(args.build_dir / "keyframes.tum")

    fig, (ax_map, ax_traj) = plt.subplots(1, 2, figsize=(14, 6.5))
    low, high = np.percentile(points[:, 2], [2, 98])
    ax_map.scatter(points[:, 0], points[:, 1], c=np.clip(points[:, 2], low, high), s=0.05, cmap="viridis", linewidths=0)
    ax_map.plot(optimized[1][:, 0, 3], optimized[1][:, 1, 3], color="red", lw=0.8)
    ax_map.set_title("corrected map (top view, colour = height) and trajectory")
    ax_traj.plot(odometry[1][:, 0, 3], odometry[1][:, 1, 3], label="odometry", lw=1.0, color="tab:orange")
    ax_traj.plot(optimized[1][:, 0, 3], optimized[1][:, 1, 3], label="optimized", lw=1.0, color="tab:blue")
    if args.gt is not None:
        truth = read_tum(args.gt)
        error = absolute_trajectory_error(optimized, truth)
        aligned = np.linalg.inv(error.alignment) @ truth[1]
        ax_traj.plot(aligned[:, 0, 3], aligned[:, 1, 3], "--", label=f"ground truth (ATE {error.rmse:.3f} m)", lw=1.0, color="black")
    with open(args.build_dir / "loops.csv") as f:
        for row in csv.DictReader(f):
            if row["accepted"] != "1":
                continue
            stamps = (np.array([float(row["query_stamp"]), float(row["match_stamp"])]) * 1e9).astype(np.int64)
            found, _ = associate(keyframes[0], stamps, tolerance_s=1e-3)
            ends = keyframes[1][found, :3, 3]
            ax_traj.plot(ends[:, 0], ends[:, 1], color="green", lw=0.8)
    ax_traj.plot([], [], color="green", label="accepted loops")
    ax_traj.legend(loc="best", fontsize=8)
    ax_traj.set_title("trajectories (map frame = first scan)")
    for ax in (ax_map, ax_traj):
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    if args.title:
        fig.suptitle(args.title)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
