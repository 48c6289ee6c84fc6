"""Inference cost per place of trained recognizers, on CPU, against Scan Context.

    .venv/bin/python benchmarks/bench_learned.py BAG --poses TUM --model triloc-netvlad=FILE \\
        [--model iscat=FILE ...] [--config orchard] [--places 100]

Samples the bag's places once (as `map eval-recognition` does), then times, per recognizer and
per place, the input image (``prepare``) and the network (``embed`` of that one input) apart,
in wall and CPU seconds of this process, plus ``describe`` as `map build` calls it. Prints one
JSON object per recognizer.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _timed(function, *args):
    start, start_cpu = time.perf_counter(), time.process_time()
    value = function(*args)
    return value, time.perf_counter() - start, time.process_time() - start_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--poses", type=Path, required=True)
    parser.add_argument("--model", action="append", default=[], help="NAME=FILE (repeatable)")
    parser.add_argument("--config", default="orchard")
    parser.add_argument("--places", type=int, default=100)
    args = parser.parse_args()

    from descriptors import make_recognizer
    from pipelines.places import PlaceSampler, read_reference_poses
    from slam.config import load_config

    sampler = PlaceSampler(args.bag, read_reference_poses(args.poses), load_config(args.config))
    places = []
    for sample in sampler:
        places.append(sample.place)
        if len(places) >= args.places:
            break
    points = np.mean([len(p.points) for p in places])
    print(json.dumps({"bag": str(args.bag), "places": len(places), "points_per_place": round(float(points))}))
    recognizers = {"scan-context": make_recognizer("scan-context")}
    for item in args.model:
        name, _, path = item.partition("=")
        recognizers[name] = make_recognizer(name, {"model": path})
    for name, recognizer in recognizers.items():
        recognizer.describe(places[0])  # first call: lazy imports, allocator warm-up
        figures: dict[str, list[float]] = {k: [] for k in ("describe", "describe_cpu", "input", "input_cpu",
                                                          "network", "network_cpu")}
        for place in places:
            _, wall, cpu = _timed(recognizer.describe, place)
            figures["describe"].append(wall)
            figures["describe_cpu"].append(cpu)
            if hasattr(recognizer, "prepare"):
                prepared, wall, cpu = _timed(recognizer.prepare, place)
                figures["input"].append(wall)
                figures["input_cpu"].append(cpu)
                _, wall, cpu = _timed(recognizer.embed, prepared[None])
                figures["network"].append(wall)
                figures["network_cpu"].append(cpu)
        row = {"recognizer": name}
        row.update({f"{k}_ms": round(1000 * float(np.mean(v)), 2) for k, v in figures.items() if v})
        print(json.dumps(row))


if __name__ == "__main__":
    main()
