"""The interface every place recognizer implements.

A recognizer turns a ``slam.types.Place`` (cloud in the keyframe frame, optional intensity)
into a descriptor, exposes a float32 ``retrieval_key`` that faiss searches, and re-ranks the
retrieved candidates with its own ``compare`` (which may also estimate the yaw between the
two places). ``state``/``from_state`` carry its parameters (learned or calibrated) into the
map database as plain arrays and JSON values — never pickle.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from slam.types import Place


@runtime_checkable
class Recognizer(Protocol):
    name: ClassVar[str]

    def describe(self, place: Place) -> np.ndarray:
        """Descriptor of a place (fixed shape for a given configuration)."""

    def retrieval_key(self, descriptor: np.ndarray) -> np.ndarray:
        """(D,) float32 vector for nearest-neighbour search (L2)."""

    def compare(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
        """Distance (lower = more alike) and the yaw (rad) that turns the query place's frame
        into the candidate's, or ``None`` when the method gives none."""

    def state(self) -> dict[str, Any]:
        """Parameters needed to rebuild this recognizer (JSON values and numpy arrays)."""
