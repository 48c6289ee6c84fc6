"""Where `map build`'s peak memory goes: RSS per pipeline step and the numpy arrays the
pipeline holds when tracking ends.

    .venv/bin/python benchmarks/profile_build_memory.py BAG --config orchard [--stop N]

Runs BuildPipeline in this process, samples its RSS (with its children's) every 0.1 s and
attributes each sample to
the step running (``STEPS``, in BuildPipeline.run's order); after `_track` it sums the bytes of the numpy arrays reachable
from the pipeline's attributes, per attribute. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from bench_peers import tree_rss_mib  # this script's folder is on sys.path

STEPS = ("_track", "_optimize", "_correct_trajectory", "_diagnose", "_write_trajectories_and_loops", "_assemble_map",
         "_write_map_and_summary")


def rss_mib() -> float:
    """RSS of this process plus its children's."""
    return tree_rss_mib(os.getpid())


def array_bytes(root: object) -> int:
    """Bytes of the distinct numpy arrays reachable from ``root`` through lists, tuples, dicts
    and object attributes (each base buffer counted once)."""
    seen: set[int] = set()
    total = 0
    stack = [root]
    while stack:
        item = stack.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, np.ndarray):
            if item.base is None:
                total += item.nbytes
            elif isinstance(item.base, np.ndarray):
                stack.append(item.base)  # a view: count the array that owns the buffer
            else:
                total += item.nbytes  # a view of a foreign buffer (bytes, memoryview)
        elif isinstance(item, (list, tuple, set)):
            stack.extend(item)
        elif isinstance(item, dict):
            stack.extend(item.values())
        elif hasattr(item, "__dict__") and not isinstance(item, type):
            stack.extend(vars(item).values())
        elif hasattr(item, "__slots__"):
            stack.extend(getattr(item, s) for s in item.__slots__ if hasattr(item, s))
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--config", default="default")
    parser.add_argument("--stop", type=int, default=None, help="the first STOP scans only (map build --stop)")
    args = parser.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the `map` command sets it (pipelines/cli.py)

    from pipelines.build import BuildPipeline
    from slam.config import load_config

    current = ["imports"]
    peaks: dict[str, float] = defaultdict(float)
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peaks[current[0]] = max(peaks[current[0]], rss_mib())
            time.sleep(0.1)

    peaks["imports"] = rss_mib()
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    held: dict[str, float] = {}
    counts: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        pipeline = BuildPipeline(args.bag, load_config(args.config), Path(tmp) / "out", progress=False,
                                 scan_range=(None, args.stop))
        for step in STEPS:
            original = getattr(pipeline, step)

            def wrapped(*a, _original=original, _step=step, **k):
                current[0] = _step
                result = _original(*a, **k)
                peaks[_step] = max(peaks[_step], rss_mib())
                if _step == "_track":
                    held.update({
                        name: round(array_bytes(value) / 2**20, 1) for name, value in vars(pipeline).items()
                    })
                    # Both on disk (slam.cloud_files): read back one at a time to count them.
                    counts["segment_points"] = int(sum(len(s.points) for s in pipeline.tracker.segments))
                    counts["place_points"] = int(sum(len(k.place.points) for k in pipeline.tracker.keyframes))
                return result

            setattr(pipeline, step, wrapped)
        current[0] = "setup"
        summary = pipeline.run()
        current[0] = "after"
    stop.set()
    sampler.join()
    print(json.dumps({
        "bag": str(args.bag), "scans": summary["scans"], "keyframes": summary["keyframes"],
        "peak_rss_mib_by_step": {k: round(v, 1) for k, v in peaks.items()},
        "numpy_mib_held_after_track": {k: v for k, v in sorted(held.items(), key=lambda kv: -kv[1]) if v >= 1.0},
        **counts, "map_points": summary["map_points"],
    }, indent=2))


if __name__ == "__main__":
    main()
