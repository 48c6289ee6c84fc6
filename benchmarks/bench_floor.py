"""The ground constraints (``graph.floor``, docs/gnss.md) with and without, on simulated bags.

    nice -n 10 .venv/bin/python benchmarks/bench_floor.py --preset indoor --floor flat BAG_DIR [BAG_DIR ...]
    nice -n 10 .venv/bin/python benchmarks/bench_floor.py --preset orchard --floor terrain BAG_DIR ...

A BAG_DIR is a `map simulate` folder (bag/, ground_truth.tum, world.json). Each bag is
tracked once, as `map build` tracks it (odometry, keyframes, loops: ``BuildPipeline._track``),
and its graph optimized twice, with ``graph.floor: off`` and with ``--floor``, then the scans
corrected as the build corrects them: the two differ in the floor factors only. Printed per
bag (the columns of docs/gnss.md's table): the simulated sensor and its rate, the keyframes,
the floor factors in the graph (made and not dropped as out of line), the SE(3)-aligned ATE
RMSE (as `map build --gt`), its part along the world's up (the aligned height error), and the
height error of the last scan and the largest, unaligned (world up, as bench_gnss.py's).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def track(bag: Path, preset: str):
    """The build's tracking of ``bag``: (pipeline, keyframes, segments in memory)."""
    from pipelines.build import BuildPipeline
    from slam.cloud_files import CloudFiles
    from slam.config import load_config
    from slam.keyframes import Segment

    with tempfile.TemporaryDirectory() as tmp:
        pipeline = BuildPipeline(bag / "bag", load_config(preset), Path(tmp) / "out", progress=False, report=False)
        staging = Path(tmp) / "staging"
        staging.mkdir()
        pipeline.segment_folder = staging / ".segments"
        pipeline.place_files = CloudFiles(staging / ".places")
        pipeline._track()
        segments = [Segment(s.keyframe_id, np.asarray(s.points), None) for s in pipeline.tracker.segments]
    return pipeline, segments


def evaluate(bag: Path, pipeline, segments, preset: str, floor: str) -> dict:
    from slam.config import load_config
    from slam.evaluation import absolute_trajectory_error
    from slam.floor import floor_planes
    from slam.graph import optimize
    from slam.mapping import correct_scan_poses
    from slam.terrain import terrain_planes
    from slam.trajectory import read_tum

    config = load_config(preset, {"graph": {"floor": floor}})
    keyframes = pipeline.tracker.keyframes
    odometry = np.stack([keyframe.pose for keyframe in keyframes])
    planes = []
    if floor == "flat":
        planes = floor_planes(keyframes, odometry, segments, config.graph)
    elif floor == "terrain":
        planes = terrain_planes(keyframes, odometry, segments, config.graph)
    graph = optimize(odometry, pipeline.loops, config.graph, config.loops.verification,
                     pipeline.odometry_shapes, floor=planes)
    stamps = np.array(pipeline.scan_stamps)
    poses = correct_scan_poses(stamps, np.stack(pipeline.scan_poses),
                               np.array([keyframe.stamp_ns for keyframe in keyframes]), odometry, graph.poses)
    truth = read_tum(bag / "ground_truth.tum")
    ate = absolute_trajectory_error((stamps, poses), truth)
    first = np.array(json.loads((bag / "world.json").read_text())["first_scan_world_pose"])
    up = first[2, :3]  # the world's up in the map frame
    aligned = poses[ate.est_indices][:, :3, 3] @ ate.alignment[:3, :3].T + ate.alignment[:3, 3]
    height = (aligned - truth[1][ate.gt_indices][:, :3, 3]) @ up
    unaligned = (first[None] @ poses[ate.est_indices])[:, 2, 3] - (first[None] @ truth[1][ate.gt_indices])[:, 2, 3]
    return {"factors": len(planes) - len(graph.floor_rejected), "ate": ate.rmse,
            "height": float(np.sqrt(np.mean(height**2))), "end": float(abs(unaligned[-1])),
            "max": float(np.abs(unaligned).max())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="+", type=Path)
    parser.add_argument("--preset", default="indoor")
    parser.add_argument("--floor", default="flat", choices=["flat", "terrain"])
    args = parser.parse_args()
    # docs/gnss.md's per-bag table has these columns.
    print(f"| bag | sensor | keyframes | {args.floor} factors | ATE off / {args.floor} (m) "
          f"| aligned height error off / {args.floor} (m) | height error end, max: off / {args.floor} (m) |")
    print("|---|---|---|---|---|---|---|")
    for bag in args.bags:
        pipeline, segments = track(bag, args.preset)
        off = evaluate(bag, pipeline, segments, args.preset, "off")
        on = evaluate(bag, pipeline, segments, args.preset, args.floor)
        world = json.loads((bag / "world.json").read_text())
        sensor = f"{world['sensor']['name']} {world['rate_hz']:g} Hz"
        print(f"| {bag.name} | {sensor} | {len(pipeline.tracker.keyframes)} | {on['factors']} | {off['ate']:.4f} / {on['ate']:.4f} "
              f"| {off['height']:.4f} / {on['height']:.4f} | {off['end']:.3f}, {off['max']:.3f} / {on['end']:.3f}, {on['max']:.3f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
