"""Trained models on disk: ``NAME.safetensors`` (the weights) plus ``NAME.json`` (the method, its
hyper-parameters and how it was trained).

The hyper-parameters are also stored in the safetensors header, so the weights file alone is
enough to rebuild the network; the JSON is there for people and for `map train`'s record.
Both files are written to temporary names and renamed, so a failed or interrupted training
never leaves a half-written model.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slam.errors import InputError

FORMAT = "loopmap-learned-recognizer/1"


@dataclass
class ModelData:
    """What a model file holds: the registry name of its method, the hyper-parameters that
    build the network and its input, and the weights as float32 numpy arrays."""

    method: str
    hyper: dict[str, Any]
    weights: dict[str, np.ndarray]
    training: dict[str, Any] = field(default_factory=dict)


def sidecar_path(path: str | Path) -> Path:
    """The JSON beside a weights file: ``model.safetensors`` -> ``model.json``."""
    path = Path(path)
    return path.with_suffix(".json")


def save_model(path: str | Path, model: ModelData) -> tuple[Path, Path]:
    """Write the weights and the JSON; returns both paths."""
    from safetensors.numpy import save_file

    path = Path(path)
    if path.suffix != ".safetensors":
        raise InputError(f"{path}: a model file must end in .safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    # One metadata entry: safetensors keeps the metadata in a hash map, so with several keys
    # their order in the header (and the file's bytes) would change from run to run.
    metadata = {"loopmap": json.dumps({"format": FORMAT, "method": model.method, "hyper": model.hyper}, sort_keys=True)}
    weights = {name: np.ascontiguousarray(value, dtype=np.float32) for name, value in model.weights.items()}
    sidecar = sidecar_path(path)
    record = {"format": FORMAT, "method": model.method, "weights": path.name, "hyper": model.hyper,
              "training": model.training}
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary_json = sidecar.with_name(f".{sidecar.name}.{os.getpid()}.tmp")
    try:
        save_file(weights, str(temporary), metadata=metadata)
        temporary_json.write_text(json.dumps(record, indent=2, sort_keys=False) + "\n")
        os.replace(temporary, path)
        os.replace(temporary_json, sidecar)
    finally:
        for leftover in (temporary, temporary_json):
            leftover.unlink(missing_ok=True)
    return path, sidecar


def load_model(path: str | Path) -> ModelData:
    """Read a model written by ``save_model``; a missing or foreign file is an ``InputError``."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such model file (train one with `map train`)")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="numpy") as handle:
            metadata = handle.metadata() or {}
        weights = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise InputError(f"{path}: not a safetensors model file ({exc})") from None
    try:
        header = json.loads(metadata["loopmap"])
    except (KeyError, ValueError):
        header = {}
    if header.get("format") != FORMAT or "method" not in header:
        raise InputError(f"{path}: not a loopmap model (no '{FORMAT}' header)")
    training: dict[str, Any] = {}
    sidecar = sidecar_path(path)
    if sidecar.is_file():
        try:
            training = json.loads(sidecar.read_text()).get("training", {})
        except ValueError:
            training = {}
    return ModelData(header["method"], dict(header.get("hyper", {})), dict(weights), training)
