"""Throughput of `map build` against KISS-ICP alone on the same bag, from one run.

    .venv/bin/python benchmarks/bench_build.py BAG [--config NAME] [--gt TUM]

Prints scans/s of loopmap's whole pipeline (read, odometry, keyframes, loops, graph, map,
outputs), of KISS-ICP alone (the `kiss-icp` package with its default config, reading the same
bag with the same reader) and their ratio (target >= 0.8),
plus ATE of both when --gt is given. Timings are wall clock on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def kiss_icp_alone(bag: Path, topic: str | None) -> tuple[float, int, np.ndarray, np.ndarray]:
    """Seconds to read every scan and register it with KISS-ICP (as `kiss_icp_pipeline` does),
    scans, stamps, poses."""
    from kiss_icp.config.parser import load_config
    from kiss_icp.kiss_icp import KissICP

    from slam.io import open_source

    odometry = KissICP(load_config(None))
    stamps, poses = [], []
    start = time.perf_counter()
    for scan in open_source(bag, topic=topic):
        odometry.register_frame(scan.points, scan.time if scan.time is not None else np.empty(0))
        stamps.append(scan.stamp_ns)
        poses.append(odometry.last_pose.copy())
    elapsed = time.perf_counter() - start
    return elapsed, len(stamps), np.array(stamps), np.stack(poses)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--config", default="default")
    parser.add_argument("--topic", default=None)
    parser.add_argument("--gt", type=Path, default=None)
    args = parser.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the `map` command sets it (pipelines/cli.py)

    from pipelines.build import BuildPipeline
    from slam.config import load_config
    from slam.evaluation import absolute_trajectory_error
    from slam.trajectory import read_tum

    config = load_config(args.config, {"input": {"topic": args.topic}} if args.topic else None)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        summary = BuildPipeline(args.bag, config, Path(tmp) / "out", ground_truth=args.gt, progress=False).run()
        loopmap_seconds = time.perf_counter() - start
    kiss_seconds, kiss_scans, kiss_stamps, kiss_poses = kiss_icp_alone(args.bag, args.topic)

    loopmap_rate = summary["scans"] / loopmap_seconds
    kiss_rate = kiss_scans / kiss_seconds
    result = {
        "bag": str(args.bag),
        "config": args.config,
        "backend": config.odometry.backend,
        "scans": summary["scans"],
        "loopmap_scans_per_s": round(loopmap_rate, 2),
        "kiss_icp_scans_per_s": round(kiss_rate, 2),
        "ratio": round(loopmap_rate / kiss_rate, 3),
        "loopmap_stage_seconds": summary["stage_seconds"],
        "accepted_loops": summary["accepted_loops"],
    }
    if args.gt is not None:
        truth = read_tum(args.gt)
        result["loopmap_ate_m"] = summary["ground_truth"]["optimized_ate_rmse_m"]
        result["kiss_icp_ate_m"] = round(absolute_trajectory_error((kiss_stamps, kiss_poses), truth).rmse, 4)
        result["false_loops"] = summary["ground_truth"]["false_loops"]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
