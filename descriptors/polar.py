"""Polar bird's-eye grids shared by Scan Context and MSCD: binning, height layers, the
column-shift comparison, and the single / multi / effective layer variants.

A descriptor here is a stack ``(layers, rings, sectors)``: each layer is a polar image of
one height slice of the place (``single``: one slice, the whole height). Comparison treats
each sector as one column vector through all used layers and rings (Scan Context's
column-wise cosine distance), tried under every circular sector shift; the best shift is
the yaw between the two places. The retrieval key is the rotation-invariant ring key
(mean over sectors of each ring of each used layer).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from slam.types import Place

VARIANTS = ("single", "multi", "effective")


def polar_bins(
    points: np.ndarray, rings: int, sectors: int, max_radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ring and sector index of each point inside ``max_radius`` and the mask of those points."""
    radius = np.hypot(points[:, 0], points[:, 1])
    inside = (radius < max_radius) & (radius > 1e-6)
    azimuth = np.arctan2(points[inside, 1], points[inside, 0])  # (-pi, pi]
    ring = np.minimum((radius[inside] / max_radius * rings).astype(np.int64), rings - 1)
    sector = np.minimum(((azimuth + np.pi) / (2 * np.pi) * sectors).astype(np.int64), sectors - 1)
    return ring, sector, inside


def layered_bins(
    points: np.ndarray, layers: int, rings: int, sectors: int, max_radius: float,
    height_range: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Flat bin index ``(layer * rings + ring) * sectors + sector`` of each point inside the
    radius and the height range, and the mask of those points."""
    low, high = height_range
    ring, sector, inside = polar_bins(points, rings, sectors, max_radius)
    z = points[inside, 2]
    in_height = (z >= low) & (z < high)
    layer = np.minimum(((z[in_height] - low) / (high - low) * layers).astype(np.int64), layers - 1)
    flat = (layer * rings + ring[in_height]) * sectors + sector[in_height]
    mask = inside.copy()
    mask[np.flatnonzero(inside)[~in_height]] = False
    return flat, mask


def shift_distances(query: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """(sectors,) column-wise cosine distance of two stacks (any leading shape, sectors last)
    with the candidate rolled by every shift: ``distances[s]`` compares query column ``c``
    with candidate column ``c + s``. Columns empty in either stack do not count."""
    sectors = query.shape[-1]
    q = query.reshape(-1, sectors)
    c = candidate.reshape(-1, sectors)
    shift_index = (np.arange(sectors)[None, :] + np.arange(sectors)[:, None]) % sectors
    shifted = c[:, shift_index].transpose(1, 0, 2)  # (shift, rows, sector)
    dot = np.einsum("rc,src->sc", q, shifted)
    norms = np.linalg.norm(q, axis=0)[None, :] * np.linalg.norm(c, axis=0)[shift_index]
    both = norms > 0
    similarity = np.where(both, dot / np.where(both, norms, 1.0), 0.0)
    counted = np.maximum(both.sum(axis=1), 1)
    return 1.0 - similarity.sum(axis=1) / counted


def best_shift(query: np.ndarray, candidate: np.ndarray) -> tuple[float, float]:
    """Distance under the best circular shift and the yaw (rad, in (-pi, pi]) it stands for:
    the yaw that turns the query place's frame into the candidate's."""
    distance = shift_distances(query, candidate)
    best = int(np.argmin(distance))
    yaw = best * 2 * np.pi / query.shape[-1]
    return float(distance[best]), float(np.angle(np.exp(1j * yaw)))


class LayeredPolarContext:
    """Common part of the polar recognizers: options, layer variants, compare, fit, state.

    Subclasses define ``_fill(points, flat_bins, cells) -> (cells,) values`` (what a bin
    holds) and may override ``_single`` for the classic one-layer form.
    """

    name = "layered-polar"
    default_variant = "multi"

    def __init__(
        self,
        rings: int = 20,
        sectors: int = 60,
        max_radius: float = 40.0,
        variant: str | None = None,
        n_layers: int = 8,
        height_range: Sequence[float] = (-2.0, 6.0),
        layers: Sequence[int] | None = None,
        layers_file: str | None = None,
        level: bool = True,
    ) -> None:
        variant = variant or self.default_variant
        if variant not in VARIANTS:
            raise ValueError(f"{self.name}: variant must be one of {', '.join(VARIANTS)}, not '{variant}'")
        if rings < 1 or sectors < 2 or max_radius <= 0 or n_layers < 1:
            raise ValueError(f"{self.name} needs rings >= 1, sectors >= 2, max_radius > 0 and n_layers >= 1")
        low, high = (float(v) for v in height_range)
        if not high > low:
            raise ValueError(f"{self.name}: height_range must be [low, high] with high > low")
        if layers is not None and layers_file is not None:
            raise ValueError(f"{self.name}: give layers or layers_file, not both")
        if layers_file is not None:
            from descriptors.layer_selection import read_layers_file

            layers = read_layers_file(Path(layers_file))
        if layers is not None:
            layers = sorted({int(i) for i in layers})
            if not layers or layers[0] < 0 or layers[-1] >= n_layers:
                raise ValueError(f"{self.name}: layers must be indices in [0, {n_layers - 1}], got {layers}")
        # Levelled on its ground first (descriptors.leveling): a pitched mount or a slope
        # tilts the place frame differently for each driving direction.
        self.level = bool(level)
        self.rings = int(rings)
        self.sectors = int(sectors)
        self.max_radius = float(max_radius)
        self.variant = variant
        self.n_layers = int(n_layers)
        self.height_range = (low, high)
        # Effective layers not given: `map build` (and `map eval-recognition`) choose them on
        # the mapping session with ``fit``; until then, and where the session has no revisit
        # to choose from, the paper's effective layers of 8 (its layers 2-4, 0-based here).
        self.needs_calibration = self.variant == "effective" and layers is None
        self.layers = layers if layers is not None else [i for i in (1, 2, 3) if i < self.n_layers]

    # -- what subclasses provide --------------------------------------------------------
    def _fill(self, points: np.ndarray, flat: np.ndarray, cells: int) -> np.ndarray:
        raise NotImplementedError

    def _single(self, points: np.ndarray) -> np.ndarray:
        """The one-layer form: one slice spanning the height range."""
        flat, mask = layered_bins(points, 1, self.rings, self.sectors, self.max_radius, self.height_range)
        return self._fill(points[mask], flat, self.rings * self.sectors).reshape(1, self.rings, self.sectors)

    # -- the recognizer interface --------------------------------------------------------
    @property
    def used_layers(self) -> list[int]:
        if self.variant == "effective":
            return list(self.layers)
        return list(range(1 if self.variant == "single" else self.n_layers))

    def prepared(self, points: np.ndarray) -> np.ndarray:
        """The place cloud as the grid is made of it: levelled on its ground with ``level``."""
        if not self.level:
            return points
        from descriptors.leveling import level

        return level(points)

    def layer_stack(self, points: np.ndarray) -> np.ndarray:
        """All ``n_layers`` layers ``(n_layers, rings, sectors)`` of a cloud (what layer
        selection works on), whatever the variant."""
        points = self.prepared(points)
        flat, mask = layered_bins(
            points, self.n_layers, self.rings, self.sectors, self.max_radius, self.height_range
        )
        cells = self.n_layers * self.rings * self.sectors
        return self._fill(points[mask], flat, cells).reshape(self.n_layers, self.rings, self.sectors)

    def describe(self, place: Place) -> np.ndarray:
        if self.variant == "single":
            return self._single(self.prepared(place.points))
        stack = self.layer_stack(place.points)
        return stack if self.variant == "multi" else stack[self.layers]

    def retrieval_key(self, descriptor: np.ndarray) -> np.ndarray:
        return descriptor.mean(axis=-1).reshape(-1).astype(np.float32)

    def compare(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
        return best_shift(query, candidate)

    def fit(self, places: Sequence[Place], positions: np.ndarray, **options: Any):
        """Choose the effective layers on a mapped sequence (``select_effective_layers``
        options pass through) and switch to the ``effective`` variant; returns the
        ``LayerSelection``."""
        from descriptors.layer_selection import select_effective_layers

        return self.fit_stacks([self.layer_stack(p.points) for p in places], positions, **options)

    def fit_stacks(self, stacks: Sequence[np.ndarray], positions: np.ndarray, **options: Any):
        """``fit`` on the places' ``layer_stack``s (what a build keeps per keyframe until the
        session is mapped, instead of the clouds)."""
        from descriptors.layer_selection import select_effective_layers

        selection = select_effective_layers(stacks, positions, **options)
        self.layers = list(selection.layers)
        self.variant = "effective"
        self.needs_calibration = False
        return selection

    def describe_stack(self, stack: np.ndarray) -> np.ndarray:
        """The descriptor of a place from its full ``layer_stack`` (``describe`` for the
        multi-layer variants)."""
        if self.variant == "single":
            raise ValueError(f"{self.name}: the single-layer variant is not made from a layer stack")
        return stack if self.variant == "multi" else stack[self.layers]

    def state(self) -> dict[str, Any]:
        return {
            "rings": self.rings,
            "sectors": self.sectors,
            "max_radius": self.max_radius,
            "variant": self.variant,
            "n_layers": self.n_layers,
            "height_range": list(self.height_range),
            "layers": list(self.layers),
            "level": self.level,
        }
