"""`map train`: train a learned place recognizer on sessions with known poses.

Each ``--bag``/``--poses`` pair is sampled into places exactly as `map eval-recognition`
samples them (``pipelines.places``: `map build`'s keyframes and place clouds at the reference
poses); each place becomes the method's network input (``prepare``), and the method trains on
them (``LearnedRecognizer.train``), with positives and negatives decided by the reference
positions. Each place also gives ``--augment`` augmented copies (``augmented_place``: turned,
partly hidden, seen from up to 1 m aside), so that a model trained on a few sessions meets the
headings, occlusions and offsets of revisits it was not shown. Several sessions must share one
frame for their places to pair up (simulated ground truth does, through its ``world.json``).
Train on one bag/season and evaluate on another: `map eval-recognition ... -r NAME:model=FILE`.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from descriptors.learned.training import TrainingProgress
from slam.config import LoopmapConfig
from slam.errors import InputError
from slam.geometry import yaw_rotation

if TYPE_CHECKING:
    from descriptors.learned.training import TrainingSet
    from slam.types import Place

# Augmented copies of each training place by default (``augmented_place``), and the stream of
# the training seed they are drawn from (apart from the weights' and the triplets').
DEFAULT_AUGMENT = 1
AUGMENT_STREAM = 25


def is_learned(name: str) -> bool:
    """Whether ``name`` is a registered learned recognizer (one that takes ``model=``)."""
    from descriptors import recognizer_class, recognizer_names
    from descriptors.learned.base import LearnedRecognizer

    return name in recognizer_names() and issubclass(recognizer_class(name), LearnedRecognizer)


def learned_recognizer_class(name: str):
    """The class of a registered learned recognizer, or an ``InputError`` saying which are."""
    from descriptors import recognizer_class, recognizer_names

    learned = [n for n in recognizer_names() if is_learned(n)]
    if name not in learned:
        raise InputError(f"'{name}' is not a learned recognizer (trainable: {', '.join(learned)})")
    return recognizer_class(name)


def training_settings(cls, epochs: int | None, seed: int, overrides: dict[str, Any] | None = None):
    """The method's training defaults, then the user's choices."""
    from descriptors.learned.training import TrainingSettings

    values = {**cls.training_defaults, **(overrides or {}), "seed": seed}
    if epochs is not None:
        if epochs < 1:
            raise InputError("--epochs must be at least 1")
        values["epochs"] = epochs
    try:
        return TrainingSettings(**values)
    except TypeError as exc:
        raise InputError(f"training option: {exc}") from None


# Augmented copies (``--augment``): what a revisit changes that the training sessions may not
# show. A turn of the whole place (any heading), a wedge of it hidden (a vehicle or a person
# beside the sensor: up to a quarter turn), and the keyframe moved sideways (a revisit driven
# up to ``AUGMENT_SHIFT_M`` aside, issue 24's 0.3-1 m; within the positive radius of 1.5 m).
AUGMENT_MAX_WEDGE_RAD = np.pi / 2
AUGMENT_SHIFT_M = 1.0


def augmented_place(place: Place, rng: np.random.Generator) -> tuple[Place, np.ndarray]:
    """(place, offset): ``place`` turned by a random yaw, with a random azimuth wedge removed,
    seen from a keyframe moved by ``offset`` (3,) in the place's own frame (the copy's
    reference position is the original's moved by that offset)."""
    from slam.types import Place

    points = np.asarray(place.points, dtype=np.float64)
    intensity = None if place.intensity is None else np.asarray(place.intensity)
    start, width = rng.uniform(0.0, 2.0 * np.pi), rng.uniform(0.0, AUGMENT_MAX_WEDGE_RAD)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    keep = np.mod(azimuth - start, 2.0 * np.pi) >= width
    angle = rng.uniform(0.0, 2.0 * np.pi)
    heading = rng.uniform(0.0, 2.0 * np.pi)
    offset = np.array([np.cos(heading), np.sin(heading), 0.0]) * rng.uniform(0.0, AUGMENT_SHIFT_M)
    turn = yaw_rotation(angle)[:3, :3]
    # Seen from the moved keyframe, then turned about it.
    moved = (points[keep] - offset) @ turn.T
    copy = Place(place.keyframe_id, place.stamp_ns, moved, None if intensity is None else intensity[keep],
                 list(place.scan_indices))
    return copy, offset


def sample_training_sets(recognizers: Mapping[str, Any], sessions: Sequence[tuple[Path, Path]],
                         config: LoopmapConfig, topic: str | None = None, progress: bool = True,
                         augment: int = 0, seed: int = 0) -> tuple[dict[str, TrainingSet], list[dict]]:
    """({name: TrainingSet}, what sampling saw): every place of every session, sampled once
    and prepared by each recognizer, with ``augment`` augmented copies of each
    (``augmented_place``; drawn from ``seed``). A copy keeps its place's session and stamp, so
    it never pairs with its original (``min_positive_gap_s``): copies teach through the other
    sessions' places and as negatives."""
    from descriptors.learned.training import TrainingSet
    from pipelines.places import PlaceSampler, read_reference_poses
    from pipelines.progress import progress_bar

    rng = np.random.default_rng([seed, AUGMENT_STREAM])
    inputs: dict[str, list] = {name: [] for name in recognizers}
    positions, session_ids, stamps, counts = [], [], [], []
    for index, (bag, poses) in enumerate(sessions):
        sampler = PlaceSampler(bag, read_reference_poses(poses), config, topic=topic)
        with progress_bar(f"places of {Path(bag).name}", len(sampler), progress) as bar:
            for sample in sampler.samples(bar.advance):
                versions = [(sample.place, np.zeros(3))]
                versions += [augmented_place(sample.place, rng) for _ in range(augment)]
                for place, offset in versions:
                    for name, recognizer in recognizers.items():
                        inputs[name].append(recognizer.prepare(place))
                    positions.append(sample.position + sample.pose[:3, :3] @ offset)
                    session_ids.append(index)
                    stamps.append(sample.stamp_ns)
        counts.append({"bag": str(bag), "poses": str(poses), "places": sampler.counts.keyframes,
                       "scans_used": sampler.counts.used, "warnings": sampler.counts.warnings})
    if len(positions) < 2:
        raise InputError("the sessions gave fewer than 2 places: nothing to train on")
    where = (np.array(positions, dtype=np.float64), np.array(session_ids), np.array(stamps, dtype=np.int64))
    return {name: TrainingSet(np.stack(values), *where) for name, values in inputs.items()}, counts


@dataclass
class TrainingRun:
    """One model to train: the method, where to write it, its options (``NAME:key=value``)."""

    name: str
    out: Path
    options: dict[str, Any] = field(default_factory=dict)


def train_recognizers(
    runs: Sequence[TrainingRun],
    sessions: Sequence[tuple[Path, Path]],
    config: LoopmapConfig,
    epochs: int | None = None,
    seed: int = 0,
    topic: str | None = None,
    force: bool = False,
    progress: bool = True,
    augment: int = DEFAULT_AUGMENT,
) -> list[dict[str, Any]]:
    """Sample the sessions once, train each run's method on them and write its ``out``
    (``.safetensors``) and JSON; returns their records."""
    from descriptors.learned.model_file import sidecar_path, temporary_paths
    from slam.leftovers import removed_when_done

    if not sessions:
        raise InputError("give at least one --bag with its --poses")
    if augment < 0:
        raise InputError("--augment must be 0 or more")
    prepared = []
    for run in runs:
        out = Path(run.out)
        cls = learned_recognizer_class(run.name)
        if out.suffix != ".safetensors":
            raise InputError(f"--out {out}: the model file must end in .safetensors")
        if (out.exists() or sidecar_path(out).exists()) and not force:
            raise InputError(f"{out} (or its .json) exists: pass --force to replace it")
        if not out.parent.is_dir():
            raise InputError(f"folder of {out} does not exist")
        options = dict(run.options)
        training_options = {k: options.pop(k) for k in list(options) if k in _training_keys()}
        settings = training_settings(cls, epochs, seed, training_options)
        try:
            recognizer = cls.untrained(seed=seed, **options)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{run.name}: {exc}") from None
        prepared.append((run, out, settings, recognizer))

    start = time.perf_counter()
    # Keyed by position: two runs may train one method with other options.
    sets, counts = sample_training_sets(
        {str(i): recognizer for i, (_, _, _, recognizer) in enumerate(prepared)}, sessions, config, topic, progress,
        augment, seed,
    )
    sampling_seconds = time.perf_counter() - start
    records = []
    for i, (run, out, settings, recognizer) in enumerate(prepared):
        data = sets[str(i)]
        with _loss_progress(progress, f"training {run.name}") as report:
            try:
                recognizer.train(data, settings, report)
            except ValueError as exc:
                raise InputError(f"{run.name}: {exc}") from None
        record = {"sessions": counts, "places": len(data), "augment": augment,
                  "sampling_seconds": round(sampling_seconds, 1),
                  "keyframes": config.keyframes.model_dump(), "odometry_max_range": config.odometry.max_range}
        with removed_when_done(temporary_paths(out)):  # a killed `map train` leaves no temporary
            recognizer.save(out, record)
        records.append({"method": run.name, "out": str(out), "places": len(data), **recognizer.training})
    return records


def train_recognizer(
    name: str,
    sessions: Sequence[tuple[Path, Path]],
    out: Path,
    config: LoopmapConfig,
    epochs: int | None = None,
    seed: int = 0,
    options: dict[str, Any] | None = None,
    topic: str | None = None,
    force: bool = False,
    progress: bool = True,
    augment: int = DEFAULT_AUGMENT,
) -> dict[str, Any]:
    """``train_recognizers`` for one method (`map train`)."""
    return train_recognizers([TrainingRun(name, Path(out), dict(options or {}))], sessions, config, epochs, seed,
                             topic, force, progress, augment)[0]


def _training_keys() -> set[str]:
    from dataclasses import fields

    from descriptors.learned.training import TrainingSettings

    return {f.name for f in fields(TrainingSettings)} - {"epochs", "seed"}


@contextmanager
def _loss_progress(enabled: bool, title: str) -> Iterator[TrainingProgress | None]:
    """A bar over training steps showing the running loss (stderr); yields the training's
    progress callback, None when not ``enabled``."""
    from pipelines.progress import progress_bar

    with progress_bar(title, None, enabled, loss=float("nan")) as bar:
        yield (lambda done, total, loss: bar.update(done, total, loss=loss)) if enabled else None
