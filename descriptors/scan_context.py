"""Scan Context (Kim & Kim, IROS 2018): a polar grid of the maximum height per bin.

The place cloud is split into ``rings`` x ``sectors`` bins around the keyframe origin; each
bin keeps the highest point (plus ``height_offset`` so that occupied bins stay positive).
Retrieval uses the rotation-invariant *ring key* (mean of each ring); re-ranking compares
column vectors under every circular shift, and the best shift gives the yaw between places.

``variant="multi"`` is the multi-layer form (as in DiSCO and the TriLoc-NetVLAD comparison):
``n_layers`` height slices of ``height_range``, each bin keeping the highest point of its
slice (height above the bottom of the range); ``variant="effective"`` keeps only ``layers``
(chosen with ``fit`` / ``map calibrate-layers``). Shared machinery: ``descriptors.polar``.
"""

from __future__ import annotations

from typing import Any, ClassVar, Sequence

import numpy as np

from descriptors.polar import LayeredPolarContext, polar_bins

__all__ = ["ScanContext", "polar_bins"]


class ScanContext(LayeredPolarContext):
    name: ClassVar[str] = "scan-context"
    default_variant = "single"

    def __init__(
        self,
        rings: int = 20,
        sectors: int = 60,
        max_radius: float = 40.0,
        height_offset: float = 2.0,
        variant: str | None = None,
        n_layers: int = 8,
        height_range: Sequence[float] = (-2.0, 6.0),
        layers: Sequence[int] | None = None,
        layers_file: str | None = None,
        level: bool = True,
    ) -> None:
        super().__init__(rings, sectors, max_radius, variant, n_layers, height_range, layers, layers_file, level)
        self.height_offset = float(height_offset)

    def _single(self, points: np.ndarray) -> np.ndarray:
        # The original form: every point counts, heights shifted by height_offset.
        ring, sector, inside = polar_bins(points, self.rings, self.sectors, self.max_radius)
        height = np.maximum(points[inside, 2] + self.height_offset, 1e-3)
        grid = np.zeros(self.rings * self.sectors)
        np.maximum.at(grid, ring * self.sectors + sector, height)
        return grid.reshape(self.rings, self.sectors)

    def _fill(self, points: np.ndarray, flat: np.ndarray, cells: int) -> np.ndarray:
        # Highest point per bin, measured from the bottom of the height range (> 0 when occupied).
        height = np.maximum(points[:, 2] - self.height_range[0], 1e-3)
        grid = np.zeros(cells)
        np.maximum.at(grid, flat, height)
        return grid

    def state(self) -> dict[str, Any]:
        return {**super().state(), "height_offset": self.height_offset}
