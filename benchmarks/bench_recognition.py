"""Place recognition across seasons and driving directions on worlds nobody tuned to
(issue 24), for every recognizer with its default options.

    .venv/bin/python benchmarks/bench_recognition.py --work DIR [--pairs 10] [--first-seed 1] [--seeds S ...]
        [--recognizer NAME[:k=v,...] ...] [--no-real] [--no-indoor] [--json OUT]

The corpus (all made here, cached in ``--work``; a rerun reuses sessions and sampled places):

* **randomized cross-season pairs**: the first ``--pairs`` seeds from ``--first-seed`` whose
  ``slam.simulator.random_scenario`` is an orchard or a vineyard. A pair is that world (its
  layout, sensor, platform, motion as drawn) with the route cut to two 20 m rows (so that the reversed query covers the same ground; the drawn routes are up to 150 m rows and
  would be cut by their scan budget at different ends), the platform at least 0.8 m/s and the
  sensor at 10 Hz (the slowest 20 Hz draws took 2000+ scans for 60 m; places come per metre). Database: the drawn season, two cruises the same
  way (the drawn offset between them). Query: one cruise in another season
  (drawn from the pair seed), the route driven backwards and shifted sideways (across the rows)
  by 0.3-1 m, sign and size drawn from the pair seed (0.3 m where the aisle has no room);
* **indoor**: the first indoor seed from ``--first-seed`` whose lap takes at most 600 scans: the
  database two laps, the query one lap driven the other way, 0.3 m aside (no season indoors);
* **hku_mb_livox** (real, ``../shared/data/real``): the walk against itself at its optimized
  poses, database places within 10 s of a query excluded (with 30 s only 2 queries have a
  revisit; docs/recognition.md).

Places are sampled as `map build` samples them with the default config, at ground-truth poses
(``pipelines.places``); scoring is `map eval-recognition`'s (``score_recognizers``). A
recognizer with effective layers and none given has them chosen on the database session, as
`map build` chooses them on its mapping session (``pipelines.eval_recognition.describe_samples``).

Printed: per recognizer the median and worst Recall@1 over the pairs, median Recall@5/20 and
max recall @ precision 1, the indoor and hku Recall@1, and the speed: the bag time per place
(at 1 place per metre) over describe + retrieval time per place, as a multiple of real time
(worst pair).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

HKU = ROOT.parent / "shared" / "data" / "real" / "hku_mb_livox"
SEASONS = ("spring", "summer", "autumn")
# Handcrafted recognizers: the learned ones need a model and are reported as such.
DEFAULT_RECOGNIZERS = (
    "scan-context", "scan-context-multi", "scan-context-effective", "mscd", "mscd-multi", "mscd-single",
    "cylindrical-gabor",
)
LEARNED = ("triloc-netvlad", "iscat", "sci-dictionary")
PAIR_STREAM = 24  # the pair rng's stream (issue 24), apart from the scenario's own streams


# -- the corpus ----------------------------------------------------------------------------
def pair_scenarios(seed: int, offset: float | None = None):
    """(database, query, sideways offset) scenarios of the cross-season pair of ``seed``,
    or None when the seed draws an indoor world."""
    from slam.simulator.scenario import random_scenario

    drawn = random_scenario(seed)
    if drawn.world == "indoor":
        return None
    rng = np.random.default_rng([seed, PAIR_STREAM])
    others = [s for s in SEASONS if s != drawn.season]
    season = others[int(rng.integers(len(others)))]
    size, sign = float(rng.uniform(0.3, 1.0)), float(rng.choice([-1.0, 1.0]))
    shift = round(sign * size if offset is None else offset, 3)
    one = drawn.with_options(cruises=1, rows=2, row_length=20.0, scans=None, rate_hz=10.0,
                             max_speed=max(drawn.vehicle["max_speed"], 0.8))
    # The database drives the block twice the same way (its revisits are what effective layers
    # are chosen on, as `map build` would); rows run along y, so sideways is x.
    database = one.with_options(cruises=2, opposite_cruise=False)
    query = one.with_options(season=season, reverse=True, route_offset=(shift, 0.0))
    return database, query, shift


def indoor_scenarios(first_seed: int, max_lap_scans: int = 600):
    """(seed, database, query) of the first indoor seed whose lap takes at most
    ``max_lap_scans``: the database two laps the same way, the query one lap reversed 0.3 m
    aside."""
    from slam.simulator.scenario import estimated_duration, random_scenario

    seed = first_seed
    while True:
        drawn = random_scenario(seed)
        if drawn.world == "indoor" and (
            estimated_duration("indoor", drawn.layout, drawn.vehicle, 1) * drawn.sensor_setup.rate_hz <= max_lap_scans
        ):
            break
        seed += 1
    one = drawn.with_options(cruises=1, scans=None)
    return seed, one.with_options(cruises=2, opposite_cruise=False), one.with_options(reverse=True, route_offset=(0.0, 0.3))


def simulate(scenario, out: Path) -> Path:
    """Simulate ``scenario`` into ``out`` unless it is there already (same scenario.yaml)."""
    from pipelines.simulate import run_simulate

    marker = out / "scenario.requested.yaml"
    if marker.is_file() and marker.read_text() == scenario.to_yaml() and (out / "ground_truth.tum").is_file():
        return out
    run_simulate(scenario=scenario, out=out, force=True, progress=False)
    marker.write_text(scenario.to_yaml())
    return out


def simulate_pair(seed: int, work: Path):
    """Simulate the pair (retrying with a 0.3 m offset where the drawn one leaves no clearance)."""
    from slam.errors import LoopmapError

    db, query, shift = pair_scenarios(seed)
    folder = work / f"pair{seed:03d}"
    simulate(db, folder / "db")
    try:
        simulate(query, folder / "query")
    except LoopmapError:
        db, query, shift = pair_scenarios(seed, offset=0.3 if shift > 0 else -0.3)
        simulate(query, folder / "query")
    return folder / "db", folder / "query", db, query, shift


# -- places, cached ------------------------------------------------------------------------
class CachedSamples:
    """The places of a session at its reference poses, sampled once and kept in an npz."""

    def __init__(self, bag: Path, poses: Path, config, cache: Path) -> None:
        from pipelines.places import PlaceSample, PlaceSampler, read_reference_poses
        from slam.types import Place

        self.reference = read_reference_poses(poses)
        self.bag = bag
        if not cache.is_file():
            sampler = PlaceSampler(bag, self.reference, config)
            start = time.perf_counter()
            samples = list(sampler.samples())
            seconds = time.perf_counter() - start
            points = [s.place.points.astype(np.float32) for s in samples]
            temporary = cache.with_name(cache.name + ".partial.npz")
            np.savez(
                temporary, seconds=seconds, stamps=np.array([s.stamp_ns for s in samples], dtype=np.int64),
                ids=np.array([s.keyframe_id for s in samples]), poses=np.stack([s.pose for s in samples]),
                travel=np.array([s.travel for s in samples]), counts=np.cumsum([0] + [len(p) for p in points]),
                points=np.concatenate(points),
            )
            temporary.replace(cache)
        data = np.load(cache)
        self.sampling_seconds = float(data["seconds"])
        cuts = data["counts"]
        self.samples = [
            PlaceSample(int(i), int(t), pose, float(travel),
                        Place(int(i), int(t), data["points"][cuts[k]:cuts[k + 1]].astype(np.float64)))
            for k, (i, t, pose, travel) in enumerate(zip(data["ids"], data["stamps"], data["poses"], data["travel"]))
        ]

    @property
    def seconds(self) -> float:
        """Bag time the places span."""
        return (self.samples[-1].stamp_ns - self.samples[0].stamp_ns) * 1e-9 if len(self.samples) > 1 else 0.0

    @property
    def travel(self) -> float:
        return self.samples[-1].travel if self.samples else 0.0


def evaluate(db: CachedSamples, query: CachedSamples | None, specs, config, exclude_window_s: float = 30.0):
    """Calibrate, describe and score one pair (``query`` None: the database against itself)."""
    from descriptors.layer_selection import calibration_gap
    from pipelines.eval_recognition import EvaluationSettings, describe_samples, make_spec_recognizer, score_recognizers

    recognizers = {spec.label: make_spec_recognizer(spec) for spec in specs}
    described_db = describe_samples(db.samples, recognizers, db.bag, db.reference, calibration_gap(config.keyframes))
    described_query = described_db if query is None else describe_samples(query.samples, recognizers, query.bag, query.reference)
    settings = EvaluationSettings(exclude_window_s=exclude_window_s, opposite_offset=calibration_gap(config.keyframes))
    results = score_recognizers(recognizers, {s.label: s.options for s in specs}, described_db, described_query,
                                query is None, settings)[0]
    # Real-time factor at 1 place per metre: the time the platform takes per metre over the
    # time one place costs (describe + key of one place, one query against the database).
    session = db if query is None else query
    seconds_per_metre = session.seconds / max(session.travel, 1e-9)
    for label, entry in results.items():
        cost_s = (entry["descriptor_ms"] + entry["query_ms"]) / 1000
        entry["x_real_time"] = round(seconds_per_metre / max(cost_s, 1e-9), 2)
    return results


# -- the report ----------------------------------------------------------------------------
def summarize(pairs: dict[str, dict], indoor: dict | None, real: dict | None, labels: list[str]) -> list[dict]:
    rows = []
    for label in labels:
        per = [p[label] for p in pairs.values()]
        r1 = np.array([e["recall@1"] or 0.0 for e in per])
        rows.append({
            "label": label,
            "median_recall@1": float(np.median(r1)), "worst_recall@1": float(r1.min()),
            "median_recall@5": float(np.median([e["recall@5"] or 0.0 for e in per])),
            "median_recall@20": float(np.median([e["recall@20"] or 0.0 for e in per])),
            "median_max_recall_at_precision_1": float(np.median([e["max_recall_at_precision_1"] or 0.0 for e in per])),
            "indoor_recall@1": None if indoor is None else indoor[label]["recall@1"],
            "hku_recall@1": None if real is None else real[label]["recall@1"],
            "worst_x_real_time": float(min(e["x_real_time"] for e in per)),
            "median_ms_per_place": float(np.median([e["descriptor_ms"] + e["query_ms"] for e in per])),
        })
    return rows


def markdown(rows: list[dict]) -> str:
    def cell(v):
        return "–" if v is None else f"{v:.3f}"

    lines = [
        "| recognizer (defaults) | R@1 median | R@1 worst | R@5 | R@20 | max R @ P=1 | indoor R@1 | hku R@1 | ms / place | x real time (worst) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['label']} | {cell(r['median_recall@1'])} | {cell(r['worst_recall@1'])} | {cell(r['median_recall@5'])} | "
            f"{cell(r['median_recall@20'])} | {cell(r['median_max_recall_at_precision_1'])} | {cell(r['indoor_recall@1'])} | "
            f"{cell(r['hku_recall@1'])} | {r['median_ms_per_place']:.1f} | {r['worst_x_real_time']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from pipelines.eval_recognition import parse_recognizer_spec
    from slam.config import load_config

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True, help="scratch folder (sessions and places are cached)")
    parser.add_argument("--pairs", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=1)
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="exactly these pair seeds (orchard or vineyard draws) instead of --pairs / --first-seed")
    parser.add_argument("--recognizer", "-r", action="append", default=None)
    parser.add_argument("--no-real", action="store_true", help="leave out hku_mb_livox")
    parser.add_argument("--no-indoor", action="store_true")
    parser.add_argument("--json", type=Path, default=None, help="write every figure here")
    args = parser.parse_args(argv)

    specs = [parse_recognizer_spec(text) for text in (args.recognizer or DEFAULT_RECOGNIZERS)]
    labels = [s.label for s in specs]
    config = load_config(None)
    args.work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    pairs: dict[str, dict] = {}
    described: dict[str, dict] = {}
    seeds = list(args.seeds or [])
    seed = args.first_seed
    while len(pairs) < (len(seeds) if args.seeds else args.pairs):
        if args.seeds:
            seed = seeds[len(pairs)]
            if pair_scenarios(seed) is None:
                parser.error(f"seed {seed} draws an indoor world, not a pair")
        elif pair_scenarios(seed) is None:
            seed += 1
            continue
        db_dir, query_dir, db_scenario, query_scenario, shift = simulate_pair(seed, args.work)
        db = CachedSamples(db_dir / "bag", db_dir / "ground_truth.tum", config, db_dir / "places.npz")
        query = CachedSamples(query_dir / "bag", query_dir / "ground_truth.tum", config, query_dir / "places.npz")
        result = evaluate(db, query, specs, config)
        name = f"pair{seed:03d}"
        pairs[name] = result
        described[name] = {
            "seed": seed, "world": db_scenario.world, "sensor": db_scenario.sensor,
            "rate_hz": db_scenario.sensor_setup.rate_hz, "seasons": [db_scenario.season, query_scenario.season],
            "offset_m": shift, "db_places": len(db.samples), "query_places": len(query.samples),
            "queries_with_true_match": next(iter(result.values()))["queries_with_true_match"],
        }
        print(f"{name} {described[name]}: " + ", ".join(f"{k} {v['recall@1']:.3f}" for k, v in result.items()), flush=True)
        seed += 1
    indoor = real = None
    if not args.no_indoor:
        indoor_seed, db_scenario, query_scenario = indoor_scenarios(args.first_seed)
        folder = args.work / f"indoor{indoor_seed:03d}"
        simulate(db_scenario, folder / "db")
        simulate(query_scenario, folder / "query")
        db = CachedSamples(folder / "db" / "bag", folder / "db" / "ground_truth.tum", config, folder / "db" / "places.npz")
        query = CachedSamples(folder / "query" / "bag", folder / "query" / "ground_truth.tum", config,
                              folder / "query" / "places.npz")
        indoor = evaluate(db, query, specs, config)
        described["indoor"] = {"seed": indoor_seed, "sensor": db_scenario.sensor, "db_places": len(db.samples),
                               "query_places": len(query.samples)}
        print(f"indoor {described['indoor']}: " + ", ".join(f"{k} {v['recall@1']:.3f}" for k, v in indoor.items()), flush=True)
    if not args.no_real and HKU.is_dir():
        db = CachedSamples(HKU / "bag", HKU / "optimized_poses_tum.txt", config, args.work / "hku_places.npz")
        real = evaluate(db, None, specs, config, exclude_window_s=10.0)
        described["hku"] = {"places": len(db.samples), "exclude_window_s": 10.0}
        print("hku: " + ", ".join(f"{k} {v['recall@1']}" for k, v in real.items()), flush=True)
    rows = summarize(pairs, indoor, real, labels)
    print(markdown(rows))
    print("learned recognizers (" + ", ".join(LEARNED) + "): no shipped default model, not evaluated")
    print(f"wall time {time.perf_counter() - started:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"corpus": described, "pairs": pairs, "indoor": indoor, "hku": real,
                                         "summary": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
