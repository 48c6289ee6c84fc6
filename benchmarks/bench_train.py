"""Default `map train` cost at a few thousand places, for each learned recognizer.

    .venv/bin/python benchmarks/bench_train.py BAG --poses TUM [--config orchard] [--places 3000]
                     [--method triloc-netvlad --method iscat --method sci-dictionary]

One sampling pass over the bag gives its places (timed: that pass is what grows with the data),
each turned into every method's network input (timed per method). The inputs are then repeated
to ``--places`` — copy ``r`` turned by ``4 r`` azimuth columns, with a little noise, and moved
``1000 r`` m away so that it pairs only with itself — and each method trains on them with its
default settings, as `map train` runs it. Prints wall and CPU seconds per stage as JSON lines;
the total for a real session of that size is its sampling pass plus the training printed here.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--poses", type=Path, required=True)
    parser.add_argument("--config", default="orchard")
    parser.add_argument("--places", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", action="append", default=None)
    args = parser.parse_args()

    from descriptors.learned.training import TrainingSet
    from pipelines.places import PlaceSampler, read_reference_poses
    from pipelines.train import learned_recognizer_class, training_settings
    from slam.config import load_config

    methods = args.method or ["triloc-netvlad", "iscat", "sci-dictionary"]
    recognizers = {name: learned_recognizer_class(name).untrained(seed=args.seed) for name in methods}
    inputs = {name: [] for name in methods}
    prepare_s = dict.fromkeys(methods, 0.0)
    positions, stamps = [], []
    sampler = PlaceSampler(args.bag, read_reference_poses(args.poses), load_config(args.config))
    start, start_cpu = time.perf_counter(), time.process_time()
    for sample in sampler:
        for name, recognizer in recognizers.items():
            began = time.process_time()
            inputs[name].append(recognizer.prepare(sample.place))
            prepare_s[name] += time.process_time() - began
        positions.append(sample.position)
        stamps.append(sample.stamp_ns)
    sampling_wall, sampling_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    base = len(positions)
    print(json.dumps({"bag": str(args.bag), "scans": sampler.counts.used, "places": base,
                      "sampling_wall_s": round(sampling_wall, 1), "sampling_cpu_s": round(sampling_cpu, 1),
                      "prepare_cpu_ms_per_place": {k: round(1000 * v / base, 1) for k, v in prepare_s.items()}}))
    copies = int(np.ceil(args.places / base))
    rng = np.random.default_rng(args.seed)
    positions_all = np.concatenate([np.asarray(positions) + [1000.0 * r, 0.0, 0.0] for r in range(copies)])[: args.places]
    stamps_all = np.concatenate([np.asarray(stamps)] * copies)[: args.places]
    for name, recognizer in recognizers.items():
        one = np.stack(inputs[name])
        repeated = [one] + [
            (np.roll(one, 4 * r, axis=-1) + rng.normal(0, 0.02, one.shape)).astype(one.dtype) for r in range(1, copies)
        ]
        data = TrainingSet(np.concatenate(repeated)[: args.places], positions_all,
                           np.zeros(args.places, dtype=int), stamps_all)
        settings = training_settings(type(recognizer), None, args.seed)
        start, start_cpu = time.perf_counter(), time.process_time()
        result = recognizer.train(data, settings)
        print(json.dumps({"method": name, "places": len(data), "epochs": settings.epochs, "steps": result.steps,
                          "train_wall_s": round(time.perf_counter() - start, 1),
                          "train_cpu_s": round(time.process_time() - start_cpu, 1),
                          "loss_first_last": [round(result.epoch_losses[0], 4), round(result.epoch_losses[-1], 4)],
                          "inputs_mib": round(data.inputs.nbytes / 2**20, 1)}))


if __name__ == "__main__":
    main()
