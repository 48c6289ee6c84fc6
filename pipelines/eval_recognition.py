"""`map eval-recognition`: how well place recognizers find a query session's places in a
database session.

Both sessions become places as `map build` samples them, at reference poses
(``pipelines.places``). For each recognizer, every database and query place is described; a
query retrieves its ``top_k`` nearest database keys with faiss and re-ranks them with the
recognizer's ``compare``, as loop detection in `map build` does.

Protocol (see docs/recognition.md):

* a retrieved place is **correct** when its reference position is within ``radius`` (1.5 m)
  of the query's (TriLoc-NetVLAD);
* **Recall@N** = share of the queries *that have a correct database place* whose first N
  re-ranked candidates hold one;
* the **precision-recall curve** thresholds the top-1 descriptor distance: at a threshold a
  query is *detected* when its top-1 distance is at or below it; a detection is true when the
  top-1 is correct. Precision = true / detected over *all* queries (a detected query without
  any correct database place is always false), recall = true / queries that have a correct
  database place (cylindrical Gabor). **Max recall at precision 1** is the highest recall of a
  threshold with no false detection;
* **same session** (the same bag as database and query): database places closer in time than
  ``exclude_window_s`` to the query are left out of its search and of its correct set, so that a
  place does not find itself or its neighbours.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slam.config import LoopmapConfig
from slam.errors import InputError

RECALL_AT = (1, 5, 20)
RESULTS_FILE = "recognition.json"
PROTOCOL_FILE = "protocol.json"
QUERIES_FILE = "queries.csv"
PR_CURVE_FILE = "pr_curve.png"
PR_CURVES_FILE = "pr_curves.json"


# -- recognizer specs ----------------------------------------------------------------------
@dataclass
class RecognizerSpec:
    """``NAME[:key=value,...]`` from the command line; ``label=...`` names its results."""

    name: str
    options: dict[str, Any] = field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        if not self.label:
            self.label = self.name


def _split_options(text: str) -> list[str]:
    """Split ``a=1,b=[2,3],c=x`` on the commas outside brackets."""
    parts, depth, current = [], 0, ""
    for char in text:
        if char in "[{(":
            depth += 1
        elif char in "]})":
            depth -= 1
        if char == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += char
    parts.append(current)
    return [p.strip() for p in parts if p.strip()]


def parse_recognizer_spec(text: str) -> RecognizerSpec:
    """``mscd:variant=effective,layers_file=layers.yaml,label=mscd-effective`` -> spec.

    Values are read as YAML scalars/lists (``8`` is an int, ``[1,2]`` a list, ``true`` a bool).
    """
    import yaml

    name, _, rest = text.partition(":")
    name = name.strip()
    if not name:
        raise InputError(f"recognizer '{text}': no name before ':'")
    options: dict[str, Any] = {}
    label = ""
    for item in _split_options(rest):
        key, equals, value = item.partition("=")
        key = key.strip()
        if not equals or not key:
            raise InputError(f"recognizer '{text}': option '{item}' is not key=value")
        try:
            parsed = yaml.safe_load(value) if value.strip() else ""
        except yaml.YAMLError:
            parsed = value
        if key == "label":
            label = str(parsed)
        else:
            options[key] = parsed
    if not label:
        label = name if not options else f"{name}:{rest.strip()}"
    return RecognizerSpec(name, options, label)


def make_spec_recognizer(spec: RecognizerSpec):
    from descriptors import make_recognizer

    try:
        return make_recognizer(spec.name, spec.options)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        raise InputError(f"recognizer {spec.label}: {message}".replace("\n", " ")) from None


# -- metrics (pure functions of the retrieval results) -------------------------------------
def recall_at_n(candidate_errors: np.ndarray, has_true_match: np.ndarray, n_values=RECALL_AT,
                radius: float = 1.5) -> dict[int, float | None]:
    """Recall@N for each N.

    ``candidate_errors``: (Q, K) reference distance (m) from each query to its re-ranked
    candidates, best first (``inf`` pads queries with fewer than K); ``has_true_match``: (Q,)
    whether the database holds a place within ``radius`` of the query (the denominator).
    ``None`` where no query has a true match.
    """
    errors = np.asarray(candidate_errors, dtype=np.float64).reshape(len(has_true_match), -1)
    counted = np.asarray(has_true_match, dtype=bool)
    result: dict[int, float | None] = {}
    for n in n_values:
        if not counted.any():
            result[n] = None
            continue
        hit = (errors[counted, :n] <= radius).any(axis=1)
        result[n] = float(hit.mean())
    return result


def precision_recall_curve(top1_distance: np.ndarray, top1_correct: np.ndarray, positives: int
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, recall, threshold) at every distinct top-1 distance, ascending.

    Queries without any candidate have ``inf`` distance and are never detected. Queries tied
    at one distance are detected together (one threshold cannot split them).
    """
    distance = np.asarray(top1_distance, dtype=np.float64)
    correct = np.asarray(top1_correct, dtype=bool)
    finite = np.isfinite(distance)
    distance, correct = distance[finite], correct[finite]
    if len(distance) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    order = np.argsort(distance, kind="stable")
    distance, correct = distance[order], correct[order]
    true_so_far = np.cumsum(correct)
    detected = np.arange(1, len(distance) + 1)
    # Keep the last index of each run of equal distances.
    last_of_tie = np.append(distance[1:] != distance[:-1], True)
    true_so_far, detected, thresholds = true_so_far[last_of_tie], detected[last_of_tie], distance[last_of_tie]
    precision = true_so_far / detected
    recall = true_so_far / positives if positives > 0 else np.zeros(len(thresholds))
    return precision, recall, thresholds


def max_recall_at_full_precision(precision: np.ndarray, recall: np.ndarray) -> float:
    """Highest recall among thresholds with precision 1 (0 when the first detection is false)."""
    perfect = np.asarray(precision) >= 1.0
    return float(np.max(np.asarray(recall)[perfect])) if perfect.any() else 0.0


# -- sessions ------------------------------------------------------------------------------
@dataclass
class DescribedSession:
    """Places of one session reduced to what evaluation needs: stamps, reference positions,
    and per recognizer label the descriptors, keys and the time describing took."""

    bag: Path
    reference: Any  # pipelines.places.ReferencePoses
    stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    descriptors: dict[str, list[np.ndarray]] = field(default_factory=dict)
    keys: dict[str, np.ndarray] = field(default_factory=dict)
    describe_seconds: dict[str, float] = field(default_factory=dict)
    layers: dict[str, list[int]] = field(default_factory=dict)  # per layered recognizer: the layers used
    counts: Any = None  # pipelines.places.SamplingCounts
    sampling_seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.stamps_ns)


def describe_session(bag: Path, poses: Path, config: LoopmapConfig, recognizers: dict[str, Any],
                     topic: str | None = None, progress: bool = False, title: str = "places"
                     ) -> DescribedSession:
    """Sample the places of ``bag`` at ``poses`` and describe each with every recognizer
    (place clouds are dropped once described; effective layers still to choose are chosen on
    this session, see ``describe_samples``)."""
    from descriptors.layer_selection import calibration_gap
    from pipelines.places import PlaceSampler, read_reference_poses
    from pipelines.progress import progress_bar

    reference = read_reference_poses(poses)
    sampler = PlaceSampler(bag, reference, config, topic=topic)
    start = time.perf_counter()
    with progress_bar(f"{title}: {Path(bag).parent.name}/{Path(bag).name}", len(sampler), progress) as bar:
        session = describe_samples(sampler.samples(bar.advance), recognizers, bag, reference,
                                   calibration_gap(config.keyframes))
    session.sampling_seconds = time.perf_counter() - start - sum(session.describe_seconds.values())
    session.counts = sampler.counts  # the sampler raised already if no scan had a pose
    return session


def describe_samples(samples, recognizers: dict[str, Any], bag: Path, reference: Any,
                     calibration_gap: int | None = None) -> DescribedSession:
    """Describe ``pipelines.places.PlaceSample``s (any iterable, in stamp order) with every
    recognizer; the place clouds are not kept. ``sampling_seconds`` and ``counts`` are the
    caller's to fill.

    A recognizer that wants its effective layers chosen (``needs_calibration``: effective
    variant, no layers given) has them chosen on these places, as `map build` chooses them on
    its mapping session: ``fit_stacks`` on the places' layer stacks, positives revisits at
    least ``calibration_gap`` places apart; a session without a revisit keeps the default
    layers. Describe the database session first: the query session then uses its layers.
    """
    session = DescribedSession(Path(bag), reference)
    stamps, positions = [], []
    descriptors: dict[str, list[np.ndarray]] = {label: [] for label in recognizers}
    keys: dict[str, list[np.ndarray]] = {label: [] for label in recognizers}
    seconds = dict.fromkeys(recognizers, 0.0)
    stacks = {label: [] for label, r in recognizers.items() if getattr(r, "needs_calibration", False)}
    for sample in samples:
        stamps.append(sample.stamp_ns)
        positions.append(sample.position.copy())
        for label, recognizer in recognizers.items():
            tic = time.perf_counter()
            if label in stacks:
                stacks[label].append(recognizer.layer_stack(sample.place.points))
            else:
                descriptor = recognizer.describe(sample.place)
                descriptors[label].append(descriptor)
                keys[label].append(np.asarray(recognizer.retrieval_key(descriptor), dtype=np.float32))
            seconds[label] += time.perf_counter() - tic
    session.stamps_ns = np.asarray(stamps, dtype=np.int64)
    session.positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    for label, layer_stacks in stacks.items():
        recognizer = recognizers[label]
        tic = time.perf_counter()
        try:
            recognizer.fit_stacks(layer_stacks, session.positions, min_index_gap=calibration_gap or 0)
        except InputError:
            pass  # no revisit (or too few places): the default layers stay
        for stack in layer_stacks:
            descriptor = recognizer.describe_stack(stack)
            descriptors[label].append(descriptor)
            keys[label].append(np.asarray(recognizer.retrieval_key(descriptor), dtype=np.float32))
        seconds[label] += time.perf_counter() - tic
    session.layers = {label: list(r.layers) for label, r in recognizers.items() if hasattr(r, "layer_stack")}
    session.descriptors = descriptors
    session.keys = {label: np.stack(k) if k else np.zeros((0, 0), dtype=np.float32) for label, k in keys.items()}
    session.describe_seconds = seconds
    return session


# -- retrieval -----------------------------------------------------------------------------
@dataclass
class Retrieval:
    """Per query: re-ranked database ids and their compare distances (``-1`` / ``inf`` pad)."""

    ranked_ids: np.ndarray  # (Q, K) int
    ranked_distances: np.ndarray  # (Q, K) float
    query_seconds: float


def sequence_keys(recognizer, descriptors: list[np.ndarray], keys: np.ndarray, direction: int,
                  opposite_offset: int = 0) -> np.ndarray:
    """(P, D') retrieval keys of every place's sequence (``slam.sequences``); a place
    whose sequence leaves the session uses its own key repeated, which keeps the dimension
    and the distance scale (``compare_sequences`` then compares the places alone)."""
    from slam.sequences import sequence_key, sequence_settings

    length, _ = sequence_settings(recognizer)
    if length == 0:
        return keys
    repeated = np.tile(keys, (1, length + 1)) / np.sqrt(length + 1)
    rows = [sequence_key(recognizer, descriptors, index, direction, opposite_offset) for index in range(len(descriptors))]
    return np.stack([row if row is not None else repeated[i] for i, row in enumerate(rows)]).astype(np.float32)


def retrieve(recognizer, db: DescribedSession, query: DescribedSession, label: str, top_k: int,
             excluded: np.ndarray | None, opposite_offset: int = 0) -> Retrieval:
    """faiss top-k over the database keys, then re-rank by ``recognizer.compare`` (by
    ``compare_sequences`` for a recognizer that matches sequences of places: the database
    then holds each place's sequence in both directions, for opposite-direction revisits).

    ``excluded``: (Q, D) bool, database places a query must not retrieve (same session);
    ``opposite_offset``: the database side of an opposite-direction sequence starts that many
    places further on (``slam.sequences``).
    """
    from slam.retrieval import KeyIndex
    from slam.sequences import BACKWARD, FORWARD, compare_sequences, sequence_settings

    db_descriptors, query_descriptors = db.descriptors[label], query.descriptors[label]
    matches_sequences = sequence_settings(recognizer)[0] > 0
    query_keys = sequence_keys(recognizer, query_descriptors, query.keys[label], FORWARD)
    directions = (FORWARD, BACKWARD) if matches_sequences else (FORWARD,)
    db_keys = [sequence_keys(recognizer, db_descriptors, db.keys[label], d, opposite_offset) for d in directions]
    index = KeyIndex(db_keys[0].shape[1])
    for item in range(len(db)):
        for d, keys in enumerate(db_keys):
            index.add(item * len(directions) + d, keys[item])
    ranked_ids = np.full((len(query), top_k), -1, dtype=np.int64)
    ranked_distances = np.full((len(query), top_k), np.inf)
    start = time.perf_counter()
    for q in range(len(query)):
        # Ask faiss for as many more as this query excludes, so k survive the filter.
        extra = int(excluded[q].sum()) if excluded is not None else 0
        found: list[int] = []
        for entry, _ in index.search(query_keys[q], (top_k + extra) * len(directions)):
            item = entry // len(directions)
            if item not in found and (excluded is None or not excluded[q, item]):
                found.append(item)
        found = found[:top_k]
        if matches_sequences:
            scored = [(compare_sequences(recognizer, query_descriptors, q, db_descriptors, i, opposite_offset)[0], i)
                      for i in found]
        else:
            scored = [(recognizer.compare(query_descriptors[q], db_descriptors[i])[0], i) for i in found]
        scored.sort(key=lambda item: item[0])
        for rank, (distance, item) in enumerate(scored):
            ranked_ids[q, rank] = item
            ranked_distances[q, rank] = distance
    return Retrieval(ranked_ids, ranked_distances, time.perf_counter() - start)


# -- the evaluation ------------------------------------------------------------------------
@dataclass
class EvaluationSettings:
    top_k: int = 25
    radius: float = 1.5
    exclude_window_s: float = 30.0
    topic: str | None = None
    # Database side of opposite-direction sequences this many places on (slam.sequences);
    # None: place_length / keyframe distance of the config.
    opposite_offset: int | None = None


def _same_session(db_bag: Path, query_bag: Path) -> bool:
    return Path(db_bag).resolve() == Path(query_bag).resolve()


def evaluate_recognition(
    db_bag: Path, db_poses: Path, query_bag: Path, query_poses: Path, specs: list[RecognizerSpec],
    config: LoopmapConfig, out_dir: Path, settings: EvaluationSettings | None = None,
    force: bool = False, progress: bool = True,
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Run the evaluation and write ``out_dir`` (atomically); returns the per-recognizer
    results (``recognition.json``) and the protocol (``protocol.json``)."""
    from pipelines.output import check_output_dir

    settings = settings or EvaluationSettings()
    if settings.opposite_offset is None:
        from dataclasses import replace

        from descriptors.layer_selection import calibration_gap

        settings = replace(settings, opposite_offset=calibration_gap(config.keyframes))
    if settings.top_k < max(RECALL_AT):
        raise InputError(f"--top-k must be at least {max(RECALL_AT)} for Recall@{max(RECALL_AT)}")
    if not specs:
        raise InputError("give at least one --recognizer")
    labels = [spec.label for spec in specs]
    if len(set(labels)) != len(labels):
        raise InputError(f"two recognizers share a label ({', '.join(labels)}): add label=... to one")
    out_dir = Path(out_dir)
    check_output_dir(out_dir, force)
    for path in (db_poses, query_poses):
        if not Path(path).is_file():
            raise InputError(f"pose file not found: {path}")
    recognizers = {spec.label: make_spec_recognizer(spec) for spec in specs}

    same_session = _same_session(db_bag, query_bag)
    db = describe_session(db_bag, db_poses, config, recognizers, settings.topic, progress, "database")
    if same_session and Path(db_poses).resolve() == Path(query_poses).resolve():
        query = db
    else:
        query = describe_session(query_bag, query_poses, config, recognizers, settings.topic, progress, "queries")

    results, pr_curves, per_query_rows, curves, has_true_match = score_recognizers(
        recognizers, {spec.label: spec.options for spec in specs}, db, query, same_session, settings
    )

    protocol = {
        "db": str(db_bag), "db_poses": str(db_poses), "db_pose_frame": db.reference.frame,
        "query": str(query_bag), "query_poses": str(query_poses), "query_pose_frame": query.reference.frame,
        "same_session": same_session,
        "exclude_window_s": settings.exclude_window_s if same_session else None,
        "radius_m": settings.radius, "top_k": settings.top_k,
        "config_digest": config.digest(),
        "keyframes": {"distance": config.keyframes.distance, "place_length": config.keyframes.place_length,
                      "place_voxel_size": config.keyframes.place_voxel_size,
                      "place_max_range": config.keyframes.place_max_range},
        "db_places": len(db), "query_places": len(query),
        "queries_with_true_match": int(has_true_match.sum()),
        "db_scans": _counts(db.counts),
        "query_scans": _counts(query.counts),
        "sampling_seconds": round(db.sampling_seconds + (0.0 if query is db else query.sampling_seconds), 2),
        "warnings": _sampling_warnings(db) + ([] if query is db else _sampling_warnings(query)),
    }
    _write_outputs(out_dir, force, results, protocol, pr_curves, per_query_rows, curves)
    return results, protocol


def score_recognizers(recognizers: dict[str, Any], options: dict[str, dict[str, Any]], db: DescribedSession,
                      query: DescribedSession, same_session: bool, settings: EvaluationSettings):
    """Retrieve every query place in the database with each recognizer and score it: returns
    (per-label results, per-label precision-recall curves, ``queries.csv`` rows, per-label
    (precision, recall) arrays, (Q,) has-a-true-match mask). ``query is db`` for one session."""
    gap_s = np.abs(query.stamps_ns[:, None] - db.stamps_ns[None, :]) * 1e-9
    excluded = gap_s < settings.exclude_window_s if same_session else None
    separation = np.linalg.norm(query.positions[:, None, :] - db.positions[None, :, :], axis=2)
    reachable = separation <= settings.radius
    if excluded is not None:
        reachable &= ~excluded
    has_true_match = reachable.any(axis=1)

    results: dict[str, dict[str, Any]] = {}
    per_query_rows: list[list[Any]] = []
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    pr_curves: dict[str, dict[str, list[float]]] = {}
    for label, recognizer in recognizers.items():
        retrieval = retrieve(recognizer, db, query, label, settings.top_k, excluded, settings.opposite_offset or 0)
        valid = retrieval.ranked_ids >= 0
        errors = np.where(valid, separation[np.arange(len(query))[:, None], np.maximum(retrieval.ranked_ids, 0)], np.inf)
        recalls = recall_at_n(errors, has_true_match, RECALL_AT, settings.radius)
        top1_correct = errors[:, 0] <= settings.radius
        precision, recall, thresholds = precision_recall_curve(
            retrieval.ranked_distances[:, 0], top1_correct, int(has_true_match.sum())
        )
        curves[label] = (precision, recall)
        described = len(db) + (0 if query is db else len(query))
        describe_total = db.describe_seconds[label] + (0.0 if query is db else query.describe_seconds[label])
        results[label] = {
            "recognizer": recognizer.name,
            "options": options[label],
            **{f"recall@{n}": _rounded(recalls[n]) for n in RECALL_AT},
            "max_recall_at_precision_1": round(max_recall_at_full_precision(precision, recall), 4)
            if has_true_match.any() else None,
            "descriptor_ms": round(1000 * describe_total / max(described, 1), 3),
            "query_ms": round(1000 * retrieval.query_seconds / max(len(query), 1), 3),
            "db_places": len(db),
            "query_places": len(query),
            "queries_with_true_match": int(has_true_match.sum()),
            "top1_correct": int(top1_correct[has_true_match].sum()),
            "layers": db.layers.get(label),
        }
        pr_curves[label] = {
            "precision": [round(float(v), 4) for v in precision],
            "recall": [round(float(v), 4) for v in recall],
            "threshold": [round(float(v), 6) for v in thresholds],
        }
        for q in range(len(query)):
            top = int(retrieval.ranked_ids[q, 0])
            per_query_rows.append([
                label, q, _seconds(query.stamps_ns[q]), top, "" if top < 0 else _seconds(db.stamps_ns[top]),
                "" if top < 0 else f"{retrieval.ranked_distances[q, 0]:.5f}",
                "" if top < 0 else f"{errors[q, 0]:.3f}",
                f"{np.min(np.where(excluded[q], np.inf, separation[q])) if excluded is not None else separation[q].min():.3f}",
                int(has_true_match[q]), int(bool(top1_correct[q])),
            ])

    return results, pr_curves, per_query_rows, curves, has_true_match


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 4)


def _seconds(stamp_ns: int) -> str:
    return f"{int(stamp_ns) // 10**9}.{int(stamp_ns) % 10**9:09d}"


def _sampling_warnings(session: DescribedSession) -> list[str]:
    counts = session.counts
    warnings = [f"{session.bag}: {w}" for w in counts.warnings]
    if counts.outside_poses:
        warnings.append(
            f"{session.bag}: {counts.outside_poses} of {counts.scans} scans have no pose in "
            f"{session.reference.path} (outside its time span or in a gap of it) and were skipped"
        )
    return warnings


def _counts(counts) -> dict[str, int]:
    return {
        "scans": counts.scans, "used": counts.used, "too_few_points": counts.too_few_points,
        "outside_poses": counts.outside_poses,
    }


def _write_outputs(out_dir: Path, force: bool, results: dict, protocol: dict, pr_curves: dict,
                   rows: list, curves: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    from pipelines.output import staged_output_dir

    with staged_output_dir(out_dir, force) as staging:
        (staging / RESULTS_FILE).write_text(json.dumps(results, indent=2) + "\n")
        (staging / PROTOCOL_FILE).write_text(json.dumps(protocol, indent=2) + "\n")
        (staging / PR_CURVES_FILE).write_text(json.dumps(pr_curves) + "\n")
        with open(staging / QUERIES_FILE, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow([
                "recognizer", "query", "query_stamp", "top1", "top1_stamp", "top1_distance",
                "top1_error_m", "nearest_db_m", "has_true_match", "top1_correct",
            ])
            writer.writerows(rows)
        plot_pr_curves(staging / PR_CURVE_FILE, curves, protocol)


def plot_pr_curves(path: Path, curves: dict[str, tuple[np.ndarray, np.ndarray]], protocol: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6, 5), dpi=110)
    for label, (precision, recall) in curves.items():
        # Step from (0, 1): below the first threshold nothing is detected.
        axes.step(np.concatenate([[0.0], recall]), np.concatenate([[1.0], precision]), where="post", label=label)
    axes.set_xlabel("recall")
    axes.set_ylabel("precision")
    axes.set_xlim(0, 1.0)
    axes.set_ylim(0, 1.02)
    axes.grid(alpha=0.3)
    kind = "same session" if protocol["same_session"] else "cross session"
    axes.set_title(f"{Path(protocol['query']).parent.name or protocol['query']} ({kind}, "
                   f"{protocol['queries_with_true_match']}/{protocol['query_places']} queries revisit)", fontsize=9)
    axes.legend(fontsize=8, loc="lower left")
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def results_table(results: dict[str, dict[str, Any]]):
    """A rich table of the headline figures."""
    from rich.table import Table

    table = Table(title="place recognition")
    for column in ("recognizer", "R@1", "R@5", "R@20", "max R @ P=1", "descr. ms", "query ms", "queries"):
        table.add_column(column, justify="left" if column == "recognizer" else "right")

    def cell(value):
        return "–" if value is None else f"{value:.3f}"

    for label, entry in results.items():
        table.add_row(
            label, cell(entry["recall@1"]), cell(entry["recall@5"]), cell(entry["recall@20"]),
            cell(entry["max_recall_at_precision_1"]), f"{entry['descriptor_ms']:.1f}",
            f"{entry['query_ms']:.1f}", f"{entry['queries_with_true_match']}/{entry['query_places']}",
        )
    return table
