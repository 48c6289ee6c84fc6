"""MSCD: Multi-layer Spatial Context based on point Density (TriLoc-NetVLAD, Sec. III.A).

The place cloud is partitioned into ``n_layers`` (N_l) height layers x ``rings`` (N_r) x
``sectors`` (N_s) bins around the keyframe origin. A bin is *occupied* when it holds more
than ``min_points`` points (paper: 10); its value is the mean height of its points times
the occupancy (Eq. 2), the height measured from the bottom of ``height_range`` so an
occupied bin is never 0. Variants, as in the paper's Table II:

* ``single``: one layer spanning the height range;
* ``multi``: all ``n_layers`` layers;
* ``effective`` (default): only ``layers`` -- 0-based, bottom first; default ``[1, 2, 3]``,
  the paper's layers 2-4 of 8 -- or those of a ``layers_file`` written by
  ``map calibrate-layers`` (``fit`` does the same in Python; see ``layer_selection``).

The paper feeds MSCD to a triplet network + NetVLAD; loopmap uses the descriptor directly:
ring-key retrieval (faiss) and Scan Context's column-shift cosine distance as re-ranking,
whose best shift is the yaw estimate. Point counts depend on the place voxel size
(``keyframes.place_voxel_size``), so ``min_points`` is worth revisiting when it changes.
"""

from __future__ import annotations

from typing import Any, ClassVar, Sequence

import numpy as np

from descriptors.polar import LayeredPolarContext


class MSCD(LayeredPolarContext):
    name: ClassVar[str] = "mscd"
    default_variant = "effective"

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
        min_points: int = 10,
        level: bool = True,
    ) -> None:
        super().__init__(rings, sectors, max_radius, variant, n_layers, height_range, layers, layers_file, level)
        if min_points < 0:
            raise ValueError("mscd: min_points must be >= 0")
        self.min_points = int(min_points)

    def _fill(self, points: np.ndarray, flat: np.ndarray, cells: int) -> np.ndarray:
        count = np.bincount(flat, minlength=cells)
        height_sum = np.bincount(flat, weights=points[:, 2] - self.height_range[0], minlength=cells)
        occupied = count > self.min_points
        value = np.zeros(cells)
        # Heights at the very bottom of the range would read as empty: keep them just above 0.
        value[occupied] = np.maximum(height_sum[occupied] / count[occupied], 1e-3)
        return value

    def state(self) -> dict[str, Any]:
        return {**super().state(), "min_points": self.min_points}
