"""Nearest-neighbour search over recognizers' retrieval keys (faiss).

Small databases are searched exactly (``IndexFlatL2``). Once ``ivf_min_keys`` keys are in,
the index switches to an inverted file (``IndexIVFFlat``: k-means cells, search in the
``nprobe`` nearest cells), trained on the keys so far and retrained each time the database
has doubled since, so the cells keep following the data of a long session. Below that size
exact search costs microseconds, so nothing is gained by approximating.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import numpy as np

# faiss wants about 39 training points per cell.
POINTS_PER_CELL = 39


@contextmanager
def _one_thread():
    """Run faiss on one thread: one key at a time is far less work than starting OpenMP's
    threads for it. Restores the caller's setting."""
    import faiss

    previous = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(previous)


class KeyIndex:
    """An L2 faiss index whose items carry the caller's integer ids: exact, then IVF."""

    def __init__(self, dimension: int, ivf_min_keys: int = 20_000, nprobe: int = 16) -> None:
        if dimension < 1 or ivf_min_keys < 2 * POINTS_PER_CELL or nprobe < 1:
            raise ValueError(f"KeyIndex needs dimension >= 1, ivf_min_keys >= {2 * POINTS_PER_CELL}, nprobe >= 1")
        self.dimension = int(dimension)
        self.ivf_min_keys = int(ivf_min_keys)
        self.nprobe = int(nprobe)
        self._keys = np.zeros((0, self.dimension), dtype=np.float32)
        self._ids = np.zeros(0, dtype=np.int64)
        self._count = 0
        self._trained_on = 0  # keys the current IVF was trained on (0: exact index)
        self._quantizer = None  # kept referenced: the IVF index does not own it
        self._index = self._exact_index()

    def __len__(self) -> int:
        return self._count

    @property
    def kind(self) -> str:
        """``"exact"`` or ``"ivf"`` (what searches use now)."""
        return "ivf" if self._trained_on else "exact"

    def _exact_index(self):
        import faiss

        return faiss.IndexIDMap2(faiss.IndexFlatL2(self.dimension))

    def _rebuild_ivf(self) -> None:
        import faiss

        keys, ids = self._keys[: self._count], self._ids[: self._count]
        cells = max(1, min(int(4 * math.sqrt(self._count)), self._count // POINTS_PER_CELL))
        self._quantizer = faiss.IndexFlatL2(self.dimension)
        index = faiss.IndexIVFFlat(self._quantizer, self.dimension, cells, faiss.METRIC_L2)
        index.cp.seed = 1234  # deterministic k-means: the same bag gives the same loops
        index.train(keys)
        index.add_with_ids(keys, ids)
        index.nprobe = min(self.nprobe, cells)
        self._index = index
        self._trained_on = self._count

    def add(self, item_id: int, key: np.ndarray) -> None:
        key = np.ascontiguousarray(key, dtype=np.float32).reshape(1, -1)
        if key.shape[1] != self.dimension:
            raise ValueError(f"key of dimension {key.shape[1]} for an index of dimension {self.dimension}")
        if self._count == len(self._keys):
            grown = max(64, 2 * len(self._keys))
            self._keys = np.resize(self._keys, (grown, self.dimension))
            self._ids = np.resize(self._ids, grown)
        self._keys[self._count] = key[0]
        self._ids[self._count] = item_id
        self._count += 1
        trained = self._trained_on
        if (not trained and self._count >= self.ivf_min_keys) or (trained and self._count >= 2 * trained):
            self._rebuild_ivf()
        else:
            with _one_thread():
                self._index.add_with_ids(key, np.array([item_id], dtype=np.int64))

    def search(self, key: np.ndarray, k: int) -> list[tuple[int, float]]:
        """Up to ``k`` (id, squared L2 distance) pairs, nearest first."""
        if len(self) == 0:
            return []
        with _one_thread():
            distances, ids = self._index.search(
                np.ascontiguousarray(key, dtype=np.float32).reshape(1, -1), min(k, len(self))
            )
        return [(int(i), float(d)) for i, d in zip(ids[0], distances[0]) if i >= 0]
