"""Train the models loopmap ships for its learned recognizers (issue 24 section 3), from
simulated data only.

    .venv/bin/python benchmarks/train_shipped_models.py --work DIR [--worlds 6] [--first-seed 100001]
        [--seed 0] [--augment 1] [--out descriptors/learned/models] [--method NAME ...]

Training worlds (simulated into ``--work``, reused when there): the first ``--worlds`` seeds from
``--first-seed`` whose ``slam.simulator.random_scenario`` is an orchard or a vineyard, each as the
cross-season pair ``benchmarks/bench_recognition.py`` builds (the database two cruises of two
20 m rows; queries in another season, driven the same way and reversed, 0.3-1 m aside), and the
first indoor world from ``--first-seed`` whose lap takes at most 600 scans and whose walls leave
room for a lap 0.3 m aside (two laps, and one driven the other way 0.3 m aside). The seeds lie
far from bench_recognition's (from 1), so its pairs stay held out.

Every session is sampled once at its ground truth with the default config (the places `map
build` describes), each place with ``--augment`` augmented copies (``pipelines.train``), and
each method trains on them with its default settings and ``--seed``: what `map train` does
with these sessions. Writes ``<method>.safetensors`` and its ``.json`` (the training record:
sessions, places, losses, seconds) into ``--out``, replacing what is there; prints one JSON line
per model. docs/learned.md has the command that made the shipped files and their figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

METHODS = ("triloc-netvlad", "iscat", "sci-dictionary")


def training_sessions(work: Path, worlds: int, first_seed: int) -> tuple[list[tuple[Path, Path]], list[dict]]:
    """(bag, ground truth) of every training session, simulated into ``work``; and what they are."""
    from slam.errors import LoopmapError
    from bench_recognition import DIRECTIONS, indoor_scenarios, pair_scenarios, query_folder, simulate, simulate_pair

    sessions, described = [], []
    seed = first_seed
    while len([d for d in described if d["world"] != "indoor"]) < worlds:
        if pair_scenarios(seed) is not None:
            folder, db, queries, shift = simulate_pair(seed, work)
            for path in [folder / "db"] + [query_folder(folder, d) for d in DIRECTIONS]:
                sessions.append((path / "bag", path / "ground_truth.tum"))
            described.append({"seed": seed, "world": db.world, "sensor": db.sensor,
                              "seasons": [db.season, queries["same"].season], "offset_m": shift})
        seed += 1
    indoor_seed = first_seed - 1
    while True:  # the first indoor world whose reversed lap 0.3 m aside is clear of its walls
        indoor_seed, database, query = indoor_scenarios(indoor_seed + 1)
        try:
            paths = [simulate(scenario, work / f"indoor{indoor_seed:06d}" / name)
                     for name, scenario in (("db", database), ("query", query))]
        except LoopmapError:
            continue
        sessions += [(path / "bag", path / "ground_truth.tum") for path in paths]
        break
    described.append({"seed": indoor_seed, "world": "indoor", "sensor": database.sensor})
    return sessions, described


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True, help="scratch folder (simulated sessions are kept)")
    parser.add_argument("--worlds", type=int, default=6, help="orchard/vineyard training worlds")
    parser.add_argument("--first-seed", type=int, default=100001)
    parser.add_argument("--seed", type=int, default=0, help="training seed (weights, triplets, augmentation)")
    parser.add_argument("--augment", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "descriptors" / "learned" / "models")
    parser.add_argument("--method", action="append", choices=METHODS, help="default: all three")
    args = parser.parse_args()

    from pipelines.train import TrainingRun, train_recognizers
    from slam.config import load_config

    args.work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    sessions, worlds = training_sessions(args.work, args.worlds, args.first_seed)
    print(json.dumps({"worlds": worlds, "sessions": len(sessions), "simulated_s": round(time.perf_counter() - start, 1)}),
          flush=True)
    runs = [TrainingRun(name, args.out.resolve() / f"{name}.safetensors") for name in (args.method or METHODS)]
    # The models' records name their sessions relative to --work: what they hold does not depend
    # on where the scratch folder was.
    work = args.work.resolve()
    os.chdir(work)
    sessions = [(bag.resolve().relative_to(work), poses.resolve().relative_to(work)) for bag, poses in sessions]
    records = train_recognizers(runs, sessions, load_config(None), seed=args.seed, force=True, progress=False,
                                augment=args.augment)
    for record in records:
        print(json.dumps({key: record[key] for key in ("method", "out", "places", "epoch_losses", "seconds", "cpu_seconds")
                          if key in record}), flush=True)
    print(json.dumps({"wall_s": round(time.perf_counter() - start, 1)}))


if __name__ == "__main__":
    main()
