"""The shape every learned recognizer takes, so that `map train`, `map build`,
`map eval-recognition` and the map database treat them alike.

A subclass names its method (``name``, the registry name), its default hyper-parameters
(``defaults``: input size, network widths, loss settings), and implements

* ``prepare(place) -> np.ndarray``: the network input of one place (its descriptor image);
* ``build_network() -> torch.nn.Module``: maps a ``(B, ...)`` float32 batch of inputs to
  ``(B, D)`` global descriptors, built from ``self.hyper`` alone;
* ``fit_network(data, settings, progress) -> TrainingResult``: trains ``self.network`` on a
  ``TrainingSet`` of prepared inputs (a method may override ``retrieval_key``/``compare`` too,
  e.g. the dictionary method ranks by class votes).

Construction: ``Cls()`` loads the model shipped with loopmap (``shipped_model``: trained by
``benchmarks/train_shipped_models.py`` on simulated worlds only; docs/learned.md);
``Cls(model=FILE)`` loads a `map train` output (what ``--model`` passes);
``Cls(model=state["model"])`` is what a map database restores (the weights travel inside the
state, so a database needs no model file beside it); ``Cls.untrained(**hyper)`` is the fresh
network `map train` starts from. Any other keyword is a hyper-parameter and is only accepted
for an untrained network: a trained one is exactly what its file says.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from descriptors.learned.model_file import ModelData, load_model, save_model
from descriptors.learned.training import TrainingProgress, TrainingResult, TrainingSet, TrainingSettings
from slam.types import Place


# The models shipped with loopmap, one per learned method: ``<name>.safetensors`` (+ .json).
SHIPPED_MODELS = Path(__file__).resolve().parent / "models"


def shipped_model(name: str) -> Path:
    """Where the shipped model of the learned method ``name`` is (it may not exist)."""
    return SHIPPED_MODELS / f"{name}.safetensors"


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run torch on one thread inside the block. Describing one place is too little work to
    share: handing it to a second thread costs more than the work itself, the more so on a
    busy machine."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class LearnedRecognizer:
    name: ClassVar[str]
    defaults: ClassVar[dict[str, Any]] = {}
    training_defaults: ClassVar[dict[str, Any]] = {}  # TrainingSettings fields the method changes

    def __init__(self, model: str | Path | dict | ModelData | None = None, **hyper: Any) -> None:
        import torch

        if model is None:
            model = shipped_model(self.name)
            if not model.is_file():
                raise ValueError(
                    f"{self.name} is a learned recognizer and this install has no shipped model ({model}): "
                    f"train one with `map train {self.name} ...` and pass the file with --model FILE"
                )
        data = self._model_data(model)
        if data.method != self.name:
            raise ValueError(f"the model file holds a '{data.method}' network, not '{self.name}'")
        if hyper:
            raise ValueError(
                f"{self.name}: options {sorted(hyper)} cannot change a trained model (they are fixed by training)"
            )
        self.hyper = self._resolved(data.hyper)
        self.training = data.training
        self.network = self.build_network()
        state = {key: torch.from_numpy(np.asarray(value, dtype=np.float32)) for key, value in data.weights.items()}
        self.network.load_state_dict(state, strict=True)
        self.network.eval()
        self.trained = True

    @classmethod
    def untrained(cls, seed: int = 0, **hyper: Any) -> LearnedRecognizer:
        """A fresh network (weights from ``seed``) for `map train` and for tests."""
        import torch

        self = cls.__new__(cls)
        self.hyper = cls._resolved(hyper)
        self.training = {}
        torch.manual_seed(seed)
        self.network = self.build_network()
        self.network.eval()
        self.trained = False
        return self

    @classmethod
    def _resolved(cls, hyper: dict[str, Any]) -> dict[str, Any]:
        unknown = set(hyper) - set(cls.defaults)
        if unknown:
            raise TypeError(f"{cls.name}: unknown options {sorted(unknown)} (known: {sorted(cls.defaults)})")
        return {**cls.defaults, **hyper}

    @staticmethod
    def _model_data(model: str | Path | dict | ModelData) -> ModelData:
        if isinstance(model, ModelData):
            return model
        if isinstance(model, dict):
            return ModelData(model["method"], dict(model["hyper"]), dict(model["weights"]), dict(model.get("training", {})))
        return load_model(model)

    # -- what a method provides ------------------------------------------------------------
    def prepare(self, place: Place) -> np.ndarray:
        raise NotImplementedError

    def build_network(self):
        raise NotImplementedError

    def fit_network(self, data: TrainingSet, settings: TrainingSettings,
                    progress: TrainingProgress | None = None) -> TrainingResult:
        raise NotImplementedError

    # -- the Recognizer protocol -----------------------------------------------------------
    def embed(self, inputs: np.ndarray, batch_size: int = 32) -> np.ndarray:
        """``(B, ...)`` prepared inputs -> ``(B, D)`` float32 descriptors (inference mode)."""
        import torch

        self.network.eval()
        out = []
        with one_torch_thread(), torch.inference_mode():
            for start in range(0, len(inputs), batch_size):
                batch = torch.from_numpy(np.asarray(inputs[start: start + batch_size], dtype=np.float32))
                out.append(self.network(batch).numpy())
        return np.concatenate(out).astype(np.float32)

    def describe(self, place: Place) -> np.ndarray:
        return self.embed(self.prepare(place)[None])[0]

    def retrieval_key(self, descriptor: np.ndarray) -> np.ndarray:
        return np.asarray(descriptor, dtype=np.float32).ravel()

    def compare(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
        """Cosine distance ``1 - cos`` of the global descriptors, in [0, 2]: for unit-length
        descriptors ``|q - c|^2 / 2``, so faiss's L2 order is kept, and on the scale of Scan
        Context's distance that ``loops.max_descriptor_distance`` is set in. A global
        descriptor carries no yaw."""
        q, c = np.asarray(query, np.float64).ravel(), np.asarray(candidate, np.float64).ravel()
        norms = float(np.linalg.norm(q) * np.linalg.norm(c))
        return (1.0 - float(q @ c) / norms if norms > 0 else 1.0), None

    def state(self) -> dict[str, Any]:
        return {"model": {"method": self.name, "hyper": self.hyper, "weights": self.weights(),
                          "training": self.training}}

    # -- training and files ----------------------------------------------------------------
    def weights(self) -> dict[str, np.ndarray]:
        return {key: value.detach().cpu().numpy().astype(np.float32) for key, value in self.network.state_dict().items()}

    def train(self, data: TrainingSet, settings: TrainingSettings,
              progress: TrainingProgress | None = None) -> TrainingResult:
        result = self.fit_network(data, settings, progress)
        self.network.eval()
        self.trained = True
        self.training = {"settings": vars(settings).copy(), **result.record()}
        return result

    def save(self, path: str | Path, training: dict[str, Any] | None = None) -> tuple[Path, Path]:
        record = {**self.training, **(training or {})}
        return save_model(path, ModelData(self.name, self.hyper, self.weights(), record))
