"""Scan Context (Kim & Kim, IROS 2018): a polar grid of the maximum height per bin.

The place cloud is split into ``rings`` x ``sectors`` bins around the keyframe origin; each
bin keeps the highest point (plus ``height_offset`` so that occupied bins stay positive).
Retrieval uses the rotation-invariant *ring key* (mean of each ring); re-ranking compares
column vectors under every circular shift, and the best shift gives the yaw between places.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from slam.types import Place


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


class ScanContext:
    name: ClassVar[str] = "scan-context"

    def __init__(
        self,
        rings: int = 20,
        sectors: int = 60,
        max_radius: float = 40.0,
        height_offset: float = 2.0,
    ) -> None:
        if rings < 1 or sectors < 2 or max_radius <= 0:
            raise ValueError("scan-context needs rings >= 1, sectors >= 2 and max_radius > 0")
        self.rings = int(rings)
        self.sectors = int(sectors)
        self.max_radius = float(max_radius)
        self.height_offset = float(height_offset)

    def describe(self, place: Place) -> np.ndarray:
        ring, sector, inside = polar_bins(place.points, self.rings, self.sectors, self.max_radius)
        height = np.maximum(place.points[inside, 2] + self.height_offset, 1e-3)
        grid = np.zeros(self.rings * self.sectors)
        np.maximum.at(grid, ring * self.sectors + sector, height)
        return grid.reshape(self.rings, self.sectors)

    def retrieval_key(self, descriptor: np.ndarray) -> np.ndarray:
        return descriptor.mean(axis=1).astype(np.float32)

    def compare(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
        # All circular shifts of the candidate at once: shifted[s] = candidate rolled by s.
        columns = np.arange(self.sectors)
        shift_index = (columns[None, :] + np.arange(self.sectors)[:, None]) % self.sectors
        shifted = candidate[:, shift_index].transpose(1, 0, 2)  # (shift, ring, sector)
        dot = np.einsum("rc,src->sc", query, shifted)
        norms = np.linalg.norm(query, axis=0)[None, :] * np.linalg.norm(shifted, axis=1)
        both = norms > 0
        similarity = np.where(both, dot / np.where(both, norms, 1.0), 0.0)
        counted = np.maximum(both.sum(axis=1), 1)
        distance = 1.0 - similarity.sum(axis=1) / counted
        best = int(np.argmin(distance))
        yaw = best * 2 * np.pi / self.sectors
        return float(distance[best]), float(np.angle(np.exp(1j * yaw)))

    def state(self) -> dict[str, Any]:
        return {
            "rings": self.rings,
            "sectors": self.sectors,
            "max_radius": self.max_radius,
            "height_offset": self.height_offset,
        }
