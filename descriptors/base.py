"""The interface every place recognizer implements: ``slam.types.Recognizer`` (defined there,
so that ``slam`` takes recognizers without importing this package), plus ``Calibratable``.

A recognizer turns a ``slam.types.Place`` (cloud in the keyframe frame, optional intensity)
into a descriptor, exposes a float32 ``retrieval_key`` that faiss searches, and re-ranks the
retrieved candidates with its own ``compare`` (which may also estimate the yaw between the
two places).

Parameters travel as ``state()``: the constructor's keyword arguments, as JSON values and
numpy arrays (never pickle), so ``descriptors.from_state(name, state)`` (the same as
``make_recognizer(name, state)``) rebuilds a recognizer that gives identical descriptors.
That is what the map database stores.

Two optional parts, found by duck typing so the protocol stays small:

* ``fit(places, positions, **options)`` (``Calibratable``): calibrate on a mapped sequence
  (MSCD / multi-layer Scan Context choose their effective layers); afterwards ``state()``
  holds the result.
* ``sequence_length`` / ``sequence_stride`` attributes (``int``, 0 / 1 when absent): the
  method matches a place together with its ``sequence_length`` previous places,
  ``sequence_stride`` places apart (cylindrical Gabor's sequence-based temporal consistency).
  ``slam.sequences`` builds and compares such sequences from per-place descriptors,
  so ``describe`` itself stays a pure function of one place.
"""

from __future__ import annotations

from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from slam.types import Place, Recognizer

__all__ = ["Calibratable", "Recognizer"]


@runtime_checkable
class Calibratable(Protocol):
    """A recognizer with a calibration step on a mapped sequence."""

    def fit(self, places: Sequence[Place], positions: np.ndarray, **options: Any) -> Any:
        """Calibrate from places and their positions ``(P, 2|3)`` in one metric frame;
        returns what the calibration found (method-specific, e.g. a ``LayerSelection``)."""
