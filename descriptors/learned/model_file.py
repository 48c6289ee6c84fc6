"""Trained models on disk: ``NAME.safetensors`` (the weights) plus ``NAME.json`` (the method, its
hyper-parameters and how it was trained).

The hyper-parameters are also stored in the safetensors header, so the weights file alone is
enough to rebuild the network; the JSON is there for people and for `map train`'s record.
Both files are written to temporary names and renamed, so a failed or interrupted training
never leaves a half-written model.

Integrity: the header carries the SHA-256 of the method, the hyper-parameters and every
tensor (name, dtype, shape, bytes), and that of the training record; the JSON repeats the
first.  A weights file whose content was changed, a tensor swapped in from another model, or
a JSON that belongs to another weights file or was edited is refused on load.  Nothing is
unpickled: safetensors holds raw tensor bytes and JSON only.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slam.types import InputError

FORMAT = "loopmap-learned-recognizer/2"  # 2: content digests
FORMAT_PREFIX = "loopmap-learned-recognizer/"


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


def content_digest(method: str, hyper: dict[str, Any], weights: dict[str, np.ndarray]) -> str:
    """SHA-256 of what rebuilds the network: method, hyper-parameters, tensors in name order."""
    hasher = hashlib.sha256(json.dumps({"method": method, "hyper": hyper}, sort_keys=True).encode())
    for name in sorted(weights):
        value = np.ascontiguousarray(weights[name])
        hasher.update(json.dumps([name, value.dtype.str, list(value.shape)]).encode())
        hasher.update(value.tobytes())
    return hasher.hexdigest()


def _reproducible(value: Any) -> Any:
    """The training record without its timings (keys ``seconds`` or ``*_seconds``, at any
    depth): what the same command and seed reproduce, so that the weights file's bytes do."""
    if isinstance(value, dict):
        return {k: _reproducible(v) for k, v in value.items()
                if not (isinstance(k, str) and (k == "seconds" or k.endswith("_seconds")))}
    if isinstance(value, list):
        return [_reproducible(v) for v in value]
    return value


def _record_digest(training: dict[str, Any]) -> str:
    """SHA-256 of the training record's reproducible part (``_reproducible``): the timings in
    the JSON beside the weights are reported, not checked."""
    return hashlib.sha256(json.dumps(_reproducible(training), sort_keys=True).encode()).hexdigest()


def temporary_paths(path: str | Path) -> tuple[Path, Path]:
    """The temporaries ``save_model`` writes the weights and the JSON of ``path`` to, beside
    them, before renaming (a caller that must not leave them behind if killed watches them)."""
    path = Path(path)
    sidecar = sidecar_path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp"), sidecar.with_name(f".{sidecar.name}.{os.getpid()}.tmp")


def save_model(path: str | Path, model: ModelData) -> tuple[Path, Path]:
    """Write the weights and the JSON; returns both paths."""
    from safetensors.numpy import save

    path = Path(path)
    if path.suffix != ".safetensors":
        raise InputError(f"{path}: a model file must end in .safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    # One metadata entry: safetensors keeps the metadata in a hash map, so with several keys
    # their order in the header (and the file's bytes) would change from run to run.
    weights = {name: np.ascontiguousarray(value, dtype=np.float32) for name, value in model.weights.items()}
    # JSON round trip first: the digests are of what load_model will read back.
    hyper, training = json.loads(json.dumps(model.hyper)), json.loads(json.dumps(model.training))
    digest = content_digest(model.method, hyper, weights)
    header = {"format": FORMAT, "method": model.method, "hyper": hyper, "sha256": digest,
              "training_sha256": _record_digest(training)}
    metadata = {"loopmap": json.dumps(header, sort_keys=True)}
    sidecar = sidecar_path(path)
    record = {"format": FORMAT, "method": model.method, "weights": path.name, "weights_sha256": digest,
              "hyper": hyper, "training": training}
    temporary, temporary_json = temporary_paths(path)
    try:
        # The bytes, written here: safetensors' save_file goes through a temporary of its own
        # (.tmpXXXXXX), which a kill would leave behind under a name no one knows.
        temporary.write_bytes(save(weights, metadata=metadata))
        temporary_json.write_text(json.dumps(record, indent=2, sort_keys=False) + "\n")
        # Stopped at any moment, the model is the old pair, its weights alone, the new weights
        # alone or the new pair: each loads (the JSON is optional), where new weights beside
        # the old JSON would be refused as a mismatch.
        sidecar.unlink(missing_ok=True)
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
    if not isinstance(header, dict) or "method" not in header or not str(header.get("format", "")).startswith(FORMAT_PREFIX):
        raise InputError(f"{path}: not a loopmap model (no '{FORMAT}' header)")
    if header["format"] != FORMAT:
        raise InputError(f"{path}: model file format {header['format']!r}, this loopmap reads {FORMAT!r}: retrain it with `map train`")
    hyper = header.get("hyper", {})
    if not isinstance(hyper, dict) or not isinstance(header["method"], str):
        raise InputError(f"{path}: the model's header is malformed")
    if content_digest(header["method"], hyper, weights) != header.get("sha256"):
        raise InputError(f"{path}: the model file is damaged or was modified: its content hash does not match")
    training: dict[str, Any] = {}
    sidecar = sidecar_path(path)
    if sidecar.is_file():
        try:
            record = json.loads(sidecar.read_text())
            training = record["training"]
            belongs = record["weights_sha256"] == header["sha256"]
        except (ValueError, KeyError, TypeError):
            raise InputError(f"{sidecar}: not the record of a loopmap model") from None
        if not belongs:
            raise InputError(f"{sidecar} belongs to another model than {path.name} (its weights hash differs)")
        if _record_digest(training) != header.get("training_sha256"):
            raise InputError(f"{sidecar}: its training record was modified (its hash does not match {path.name})")
    return ModelData(header["method"], dict(hyper), dict(weights), training)
