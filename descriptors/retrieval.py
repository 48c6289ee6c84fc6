"""Nearest-neighbour search over recognizers' retrieval keys (faiss)."""

from __future__ import annotations

import numpy as np


class KeyIndex:
    """An exact L2 faiss index whose items carry the caller's integer ids."""

    def __init__(self, dimension: int) -> None:
        import faiss

        self._index = faiss.IndexIDMap2(faiss.IndexFlatL2(dimension))

    def __len__(self) -> int:
        return self._index.ntotal

    def add(self, item_id: int, key: np.ndarray) -> None:
        self._index.add_with_ids(
            np.ascontiguousarray(key, dtype=np.float32)[None, :], np.array([item_id], dtype=np.int64)
        )

    def search(self, key: np.ndarray, k: int) -> list[tuple[int, float]]:
        """Up to ``k`` (id, squared L2 distance) pairs, nearest first."""
        if len(self) == 0:
            return []
        distances, ids = self._index.search(
            np.ascontiguousarray(key, dtype=np.float32)[None, :], min(k, len(self))
        )
        return [(int(i), float(d)) for i, d in zip(ids[0], distances[0]) if i >= 0]
