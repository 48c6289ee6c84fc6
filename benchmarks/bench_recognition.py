"""Place recognition across seasons and driving directions on worlds nobody tuned to
(issue 24), for every recognizer with its default options.

    .venv/bin/python benchmarks/bench_recognition.py --work DIR [--pairs 10] [--first-seed 1] [--seeds S ...]
        [--recognizer NAME[:k=v,...] ...] [--no-real] [--no-indoor] [--json OUT [--resume]]

The corpus (all made here, cached in ``--work``; a rerun reuses sessions and sampled places):

* **randomized cross-season pairs**: the first ``--pairs`` seeds from ``--first-seed`` whose
  ``slam.simulator.random_scenario`` is an orchard or a vineyard. A pair is that world (its
  layout, sensor, platform, motion as drawn) with the route cut to two 20 m rows (so that the reversed query covers the same ground; the drawn routes are up to 150 m rows and
  would be cut by their scan budget at different ends), the platform at least 0.8 m/s and the
  sensor at 10 Hz (the slowest 20 Hz draws took 2000+ scans for 60 m; places come per metre). Database: the drawn season, two cruises the same
  way (the drawn offset between them). Queries, each one cruise in another season (drawn from
  the pair seed) shifted sideways (across the rows) by 0.3-1 m, sign and size drawn from the
  pair seed (0.3 m where the aisle has no room): **reversed**, the route driven backwards, and
  **same**, the route driven the database's way. A pair is two cases, one per direction;
* **indoor**: the first indoor seed from ``--first-seed`` whose lap takes at most 600 scans: the
  database two laps, the query one lap driven the other way, 0.3 m aside (no season indoors);
* **hku_mb_livox** (real, ``../shared/data/real``): the walk against itself at its optimized
  poses, database places within 10 s of a query excluded (with 30 s only 2 queries have a
  revisit; docs/recognition.md).

Places are sampled as `map build` samples them with the default config, at ground-truth poses
(``pipelines.places``); scoring is `map eval-recognition`'s (``score_recognizers``). A
recognizer with effective layers and none given has them chosen on the database session, as
`map build` chooses them on its mapping session (``pipelines.eval_recognition.describe_samples``).

Printed: Recall@1 per case and recognizer, then per recognizer the median and worst Recall@1
over the cases (both directions), the median Recall@1 per direction, median Recall@5/20 and max
recall @ precision 1, the indoor and hku Recall@1, and the speed: the bag time per place (at 1
place per metre) over describe + retrieval time per place, as a multiple of real time (worst
case). Each database is described once per recognizer, for both its queries.

``--json`` is rewritten (whole, by rename) as each pair finishes; with ``--resume`` the cases it
holds for the same recognizers are taken from it instead of being evaluated again.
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
# Every registered recognizer; the learned ones with the models loopmap ships
# (benchmarks/train_shipped_models.py, trained on other seeds than these pairs').
DEFAULT_RECOGNIZERS = (
    "scan-context", "scan-context-multi", "scan-context-effective", "mscd", "mscd-multi", "mscd-single",
    "cylindrical-gabor", "triloc-netvlad", "iscat", "sci-dictionary",
)
PAIR_STREAM = 24  # the pair rng's stream (issue 24), apart from the scenario's own streams


# -- the corpus ----------------------------------------------------------------------------
DIRECTIONS = ("same", "reversed")  # the query folders: query_same, query (reversed)


def pair_scenarios(seed: int, offset: float | None = None):
    """(database, {direction: query}, sideways offset) scenarios of the cross-season pair of
    ``seed``, or None when the seed draws an indoor world."""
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
    queries = {direction: one.with_options(season=season, reverse=direction == "reversed", route_offset=(shift, 0.0))
               for direction in DIRECTIONS}
    return database, queries, shift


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


def is_simulated(scenario, out: Path) -> bool:
    marker = out / "scenario.requested.yaml"
    return marker.is_file() and marker.read_text() == scenario.to_yaml() and (out / "ground_truth.tum").is_file()


def simulate(scenario, out: Path) -> Path:
    """Simulate ``scenario`` into ``out`` unless it is there already (same scenario.yaml)."""
    from pipelines.simulate import run_simulate

    if is_simulated(scenario, out):
        return out
    run_simulate(scenario=scenario, out=out, force=True, progress=False)
    (out / "scenario.requested.yaml").write_text(scenario.to_yaml())
    return out


def query_folder(folder: Path, direction: str) -> Path:
    return folder / ("query" if direction == "reversed" else f"query_{direction}")


def simulate_pair(seed: int, work: Path):
    """Simulate the pair (with a 0.3 m offset where the drawn one leaves no clearance):
    (folder, database scenario, {direction: query scenario}, offset)."""
    from slam.errors import LoopmapError

    db, queries, shift = pair_scenarios(seed)
    folder = work / f"pair{seed:03d}"
    simulate(db, folder / "db")
    fallback = pair_scenarios(seed, offset=0.3 if shift > 0 else -0.3)
    if shift != fallback[2] and is_simulated(fallback[1]["reversed"], query_folder(folder, "reversed")):
        _, queries, shift = fallback  # known already: the drawn offset has no clearance
    try:
        for direction, query in queries.items():
            simulate(query, query_folder(folder, direction))
    except LoopmapError:
        _, queries, shift = fallback
        for direction, query in queries.items():
            simulate(query, query_folder(folder, direction))
    return folder, db, queries, shift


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


def evaluate(db: CachedSamples, queries: dict[str, CachedSamples | None], specs, config,
             exclude_window_s: float = 30.0) -> dict[str, dict]:
    """Calibrate and describe the database once, then describe and score each query
    (``None``: the database against itself); {query name: {label: results}}."""
    from descriptors.layer_selection import calibration_gap
    from pipelines.eval_recognition import EvaluationSettings, describe_samples, make_spec_recognizer, score_recognizers

    recognizers = {spec.label: make_spec_recognizer(spec) for spec in specs}
    described_db = describe_samples(db.samples, recognizers, db.bag, db.reference, calibration_gap(config.keyframes))
    settings = EvaluationSettings(exclude_window_s=exclude_window_s, opposite_offset=calibration_gap(config.keyframes))
    out = {}
    for name, query in queries.items():
        # The recognizers keep the database's layers: a query is described as `map build`'s
        # stored recognizer would describe it.
        described_query = described_db if query is None else describe_samples(query.samples, recognizers, query.bag,
                                                                              query.reference)
        results = score_recognizers(recognizers, {s.label: s.options for s in specs}, described_db, described_query,
                                    query is None, settings)[0]
        # Real-time factor at 1 place per metre: the time the platform takes per metre over the
        # time one place costs (describe + key of one place, one query against the database).
        session = db if query is None else query
        seconds_per_metre = session.seconds / max(session.travel, 1e-9)
        for entry in results.values():
            cost_s = (entry["descriptor_ms"] + entry["query_ms"]) / 1000
            entry["x_real_time"] = round(seconds_per_metre / max(cost_s, 1e-9), 2)
        out[name] = results
    return out


# -- the report ----------------------------------------------------------------------------
def summarize(cases: dict[str, dict], indoor: dict | None, real: dict | None, labels: list[str]) -> list[dict]:
    """Per recognizer over the cases (``pairNNN-same`` / ``pairNNN-reversed``)."""
    rows = []
    for label in labels:
        per = [c[label] for c in cases.values()]
        r1 = np.array([e["recall@1"] or 0.0 for e in per])
        by_direction = {d: [c[label]["recall@1"] or 0.0 for name, c in cases.items() if name.endswith(f"-{d}")]
                        for d in DIRECTIONS}
        rows.append({
            "label": label, "cases": len(per),
            "median_recall@1": float(np.median(r1)), "worst_recall@1": float(r1.min()),
            **{f"median_recall@1_{d}": float(np.median(v)) if v else None for d, v in by_direction.items()},
            "median_recall@5": float(np.median([e["recall@5"] or 0.0 for e in per])),
            "median_recall@20": float(np.median([e["recall@20"] or 0.0 for e in per])),
            "median_max_recall_at_precision_1": float(np.median([e["max_recall_at_precision_1"] or 0.0 for e in per])),
            "indoor_recall@1": None if indoor is None else indoor[label]["recall@1"],
            "hku_recall@1": None if real is None else real[label]["recall@1"],
            "worst_x_real_time": float(min(e["x_real_time"] for e in per)),
            "median_ms_per_place": float(np.median([e["descriptor_ms"] + e["query_ms"] for e in per])),
        })
    return rows


def cell(value: float | None, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def case_table(cases: dict[str, dict], corpus: dict[str, dict], labels: list[str]) -> str:
    """Recall@1 per case (rows) and recognizer (columns)."""
    lines = ["| seed | direction | world, sensor, seasons, offset | places db / query | " + " | ".join(labels) + " |",
             "|---|---|---|---|" + "---|" * len(labels)]
    for name, results in cases.items():
        pair, direction = name.rsplit("-", 1)
        c = corpus[pair]
        first = next(iter(results.values()))
        lines.append(
            f"| {c['seed']} | {direction} | {c['world']}, {c['sensor']}, {c['seasons'][0]} → {c['seasons'][1]}, "
            f"{c['offset_m']:+.2f} m | {first['db_places']} / {first['query_places']} | "
            + " | ".join(cell(results[label]["recall@1"], 2) for label in labels) + " |"
        )
    return "\n".join(lines)


def markdown(rows: list[dict]) -> str:
    lines = [
        "| recognizer (defaults) | R@1 median | R@1 worst | R@1 median same / reversed | R@5 | R@20 | max R @ P=1 "
        "| indoor R@1 | hku R@1 | ms / place | x real time (worst) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['label']} | {cell(r['median_recall@1'])} | {cell(r['worst_recall@1'])} | "
            f"{cell(r['median_recall@1_same'])} / {cell(r['median_recall@1_reversed'])} | {cell(r['median_recall@5'])} | "
            f"{cell(r['median_recall@20'])} | {cell(r['median_max_recall_at_precision_1'])} | {cell(r['indoor_recall@1'])} | "
            f"{cell(r['hku_recall@1'])} | {r['median_ms_per_place']:.1f} | {r['worst_x_real_time']:.0f} |"
        )
    return "\n".join(lines)


def write_json(path: Path, document: dict) -> None:
    temporary = path.with_name(path.name + ".partial")
    temporary.write_text(json.dumps(document, indent=1) + "\n")
    temporary.replace(path)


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
    parser.add_argument("--json", type=Path, default=None, help="write every figure here (after each pair)")
    parser.add_argument("--resume", action="store_true",
                        help="take the cases --json holds already (same recognizers) instead of evaluating them again")
    args = parser.parse_args(argv)
    if args.resume and args.json is None:
        parser.error("--resume needs --json")

    specs = [parse_recognizer_spec(text) for text in (args.recognizer or DEFAULT_RECOGNIZERS)]
    labels = [s.label for s in specs]
    config = load_config(None)
    args.work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    done: dict = {}
    if args.resume and args.json.is_file():
        done = json.loads(args.json.read_text())
        if done.get("labels") != labels:
            done = {}  # other recognizers: nothing to take
    document = {"labels": labels, "default_recognizer": config.recognizer.name, "corpus": {}, "pairs": {},
                "indoor": None, "hku": None, "summary": []}

    def report(result: dict[str, dict], name: str) -> None:
        print(f"{name} {document['corpus'].get(name.rsplit('-', 1)[0], '')}: "
              + ", ".join(f"{k} {v['recall@1']}" for k, v in result.items()), flush=True)

    def save() -> None:
        if args.json:
            document["summary"] = summarize(document["pairs"], document["indoor"], document["hku"], labels) \
                if document["pairs"] else []
            write_json(args.json, document)

    seeds = list(args.seeds or [])
    seed = args.first_seed
    while len(document["corpus"]) < (len(seeds) if args.seeds else args.pairs):
        if args.seeds:
            seed = seeds[len(document["corpus"])]
            if pair_scenarios(seed) is None:
                parser.error(f"seed {seed} draws an indoor world, not a pair")
        elif pair_scenarios(seed) is None:
            seed += 1
            continue
        name = f"pair{seed:03d}"
        names = [f"{name}-{d}" for d in DIRECTIONS]
        if all(n in done.get("pairs", {}) for n in names) and name in done.get("corpus", {}):
            document["corpus"][name] = done["corpus"][name]
            results = {n: done["pairs"][n] for n in names}
        else:
            folder, db_scenario, query_scenarios, shift = simulate_pair(seed, args.work)
            db = CachedSamples(folder / "db" / "bag", folder / "db" / "ground_truth.tum", config, folder / "db" / "places.npz")
            queries = {}
            for direction in DIRECTIONS:
                q = query_folder(folder, direction)
                queries[f"{name}-{direction}"] = CachedSamples(q / "bag", q / "ground_truth.tum", config, q / "places.npz")
            results = evaluate(db, queries, specs, config)
            document["corpus"][name] = {
                "seed": seed, "world": db_scenario.world, "sensor": db_scenario.sensor,
                "rate_hz": db_scenario.sensor_setup.rate_hz, "seasons": [db_scenario.season, query_scenarios["same"].season],
                "offset_m": shift, "db_places": len(db.samples),
                "query_places": {n: len(q.samples) for n, q in queries.items()},
                "queries_with_true_match": {n: next(iter(r.values()))["queries_with_true_match"] for n, r in results.items()},
            }
        for n, result in results.items():
            document["pairs"][n] = result
            report(result, n)
        save()
        seed += 1
    if not args.no_indoor:
        if done.get("indoor") and "indoor" in done.get("corpus", {}):
            document["indoor"], document["corpus"]["indoor"] = done["indoor"], done["corpus"]["indoor"]
        else:
            indoor_seed, db_scenario, query_scenario = indoor_scenarios(args.first_seed)
            folder = args.work / f"indoor{indoor_seed:03d}"
            simulate(db_scenario, folder / "db")
            simulate(query_scenario, folder / "query")
            db = CachedSamples(folder / "db" / "bag", folder / "db" / "ground_truth.tum", config, folder / "db" / "places.npz")
            query = CachedSamples(folder / "query" / "bag", folder / "query" / "ground_truth.tum", config,
                                  folder / "query" / "places.npz")
            document["indoor"] = evaluate(db, {"indoor": query}, specs, config)["indoor"]
            document["corpus"]["indoor"] = {"seed": indoor_seed, "sensor": db_scenario.sensor,
                                            "db_places": len(db.samples), "query_places": len(query.samples)}
        report(document["indoor"], "indoor")
        save()
    if not args.no_real and HKU.is_dir():
        if done.get("hku") and "hku" in done.get("corpus", {}):
            document["hku"], document["corpus"]["hku"] = done["hku"], done["corpus"]["hku"]
        else:
            db = CachedSamples(HKU / "bag", HKU / "optimized_poses_tum.txt", config, args.work / "hku_places.npz")
            document["hku"] = evaluate(db, {"hku": None}, specs, config, exclude_window_s=10.0)["hku"]
            document["corpus"]["hku"] = {"places": len(db.samples), "exclude_window_s": 10.0}
        report(document["hku"], "hku")
        save()
    rows = summarize(document["pairs"], document["indoor"], document["hku"], labels) if document["pairs"] else []
    print(case_table(document["pairs"], document["corpus"], labels))
    print()
    print(markdown(rows))
    print(f"default recognizer (map build): {config.recognizer.name}")
    print(f"wall time {time.perf_counter() - started:.0f} s")
    save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
