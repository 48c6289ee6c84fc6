"""`map train`: train a learned place recognizer on sessions with known poses.

Each ``--bag``/``--poses`` pair is sampled into places exactly as `map eval-recognition`
samples them (``pipelines.places``: `map build`'s keyframes and place clouds at the reference
poses); each place becomes the method's network input (``prepare``), and the method trains on
them (``LearnedRecognizer.train``), with positives and negatives decided by the reference
positions. Several sessions must share one frame for their places to pair up (simulated
ground truth does, through its ``world.json``). Train on one bag/season and evaluate on
another: `map eval-recognition ... -r NAME:model=FILE`.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from descriptors.learned.training import TrainingProgress
from slam.config import LoopmapConfig
from slam.errors import InputError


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


def sample_training_set(recognizer, sessions: Sequence[tuple[Path, Path]], config: LoopmapConfig,
                        topic: str | None = None, progress: bool = True):
    """Prepared inputs of every place of every session (``TrainingSet``) and what sampling saw."""
    from descriptors.learned.training import TrainingSet
    from pipelines.places import PlaceSampler, read_reference_poses
    from pipelines.progress import progress_bar

    inputs, positions, session_ids, stamps, counts = [], [], [], [], []
    for index, (bag, poses) in enumerate(sessions):
        sampler = PlaceSampler(bag, read_reference_poses(poses), config, topic=topic)
        with progress_bar(f"places of {Path(bag).name}", len(sampler), progress) as bar:
            for sample in sampler.samples(bar.advance):
                inputs.append(recognizer.prepare(sample.place))
                positions.append(sample.position)
                session_ids.append(index)
                stamps.append(sample.stamp_ns)
        counts.append({"bag": str(bag), "poses": str(poses), "places": sampler.counts.keyframes,
                       "scans_used": sampler.counts.used, "warnings": sampler.counts.warnings})
    if len(inputs) < 2:
        raise InputError("the sessions gave fewer than 2 places: nothing to train on")
    data = TrainingSet(np.stack(inputs), np.array(positions, dtype=np.float64), np.array(session_ids),
                       np.array(stamps, dtype=np.int64))
    return data, counts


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
) -> dict[str, Any]:
    """Sample, train and write ``out`` (``.safetensors``) and its JSON; returns the record."""
    from descriptors.learned.model_file import sidecar_path

    out = Path(out)
    cls = learned_recognizer_class(name)
    if out.suffix != ".safetensors":
        raise InputError(f"--out {out}: the model file must end in .safetensors")
    if (out.exists() or sidecar_path(out).exists()) and not force:
        raise InputError(f"{out} (or its .json) exists: pass --force to replace it")
    if not out.parent.is_dir():
        raise InputError(f"folder of {out} does not exist")
    if not sessions:
        raise InputError("give at least one --bag with its --poses")
    options = dict(options or {})
    training_options = {k: options.pop(k) for k in list(options) if k in _training_keys()}
    settings = training_settings(cls, epochs, seed, training_options)
    try:
        recognizer = cls.untrained(seed=seed, **options)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: {exc}") from None

    start = time.perf_counter()
    data, counts = sample_training_set(recognizer, sessions, config, topic, progress)
    sampling_seconds = time.perf_counter() - start
    with _loss_progress(progress, f"training {name}") as report:
        try:
            recognizer.train(data, settings, report)
        except ValueError as exc:
            raise InputError(f"{name}: {exc}") from None
    record = {"sessions": counts, "places": len(data), "sampling_seconds": round(sampling_seconds, 1),
              "keyframes": config.keyframes.model_dump(), "odometry_max_range": config.odometry.max_range}
    from descriptors.learned.model_file import temporary_paths
    from slam.leftovers import removed_when_done

    with removed_when_done(temporary_paths(out)):  # a killed `map train` leaves no temporary
        recognizer.save(out, record)
    return {"method": name, "out": str(out), "places": len(data), **recognizer.training}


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
