"""Effective-layer selection for multi-layer polar descriptors (TriLoc-NetVLAD, Sec. III.B).

In repetitive scenes some height layers of a multi-layer descriptor (MSCD, multi-layer Scan
Context) look as much alike between different places as between visits of the same place.
The paper draws (query, positive, negative) triplets from a mapped sequence -- positive at
most 1.5 m from the query, negative at least 3 m away -- computes per layer the SSIM of
query/positive and of query/negative, and histograms the difference
``dif = SSIM(q, p) - SSIM(q, n)``: a useful layer has few negative differences and many
``>= 0.1``. Empty layers (above the trees) give ``dif == 0`` everywhere and are not useful
either, which the ``>= 0.1`` share catches.

This module is pure: descriptor stacks and positions in, the chosen layers and the per-layer
statistics out. ``map calibrate-layers`` builds the stacks from a bag and writes the result
with ``write_layers_file``; recognizers read it back with ``read_layers_file``.
Layer indices are 0-based from the bottom of the height range (the paper's layers 2-4 of 8
are ``[1, 2, 3]`` here).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from slam.types import InputError

# Histogram of the SSIM differences per layer, as in the paper's Fig. 5b.
DIFFERENCE_BIN_EDGES = (-np.inf, -0.3, -0.1, 0.0, 0.1, 0.3, np.inf)


@dataclass
class LayerSelection:
    """The chosen layers and the statistics they were chosen from (one row per layer)."""

    layers: list[int]
    negative_share: np.ndarray  # (L,) share of triplets with dif < 0
    strong_share: np.ndarray  # (L,) share with dif >= threshold
    mean_difference: np.ndarray  # (L,)
    score: np.ndarray  # (L,) strong_share - negative_share, what the choice ranks by
    histogram: np.ndarray  # (L, len(DIFFERENCE_BIN_EDGES) - 1) triplet counts
    triplets: int
    threshold: float
    bin_edges: tuple[float, ...] = DIFFERENCE_BIN_EDGES
    differences: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)  # (T, L)

    def to_dict(self) -> dict[str, Any]:
        """JSON/YAML-ready summary (what ``write_layers_file`` writes)."""
        edges = ["-inf" if np.isneginf(e) else "inf" if np.isposinf(e) else float(e) for e in self.bin_edges]
        return {
            "layers": [int(i) for i in self.layers],
            "triplets": int(self.triplets),
            "threshold": float(self.threshold),
            "per_layer": [
                {
                    "layer": index,
                    "negative_share": round(float(self.negative_share[index]), 4),
                    "strong_share": round(float(self.strong_share[index]), 4),
                    "mean_difference": round(float(self.mean_difference[index]), 4),
                    "score": round(float(self.score[index]), 4),
                    "histogram": [int(c) for c in self.histogram[index]],
                }
                for index in range(len(self.score))
            ],
            "histogram_bin_edges": edges,
        }


def calibration_gap(keyframes: Any) -> int:
    """``min_index_gap`` for a session sampled with these keyframe settings: a positive must be
    a revisit, at least a place's length of travel apart, not the next keyframe (which shares
    most of its scans)."""
    import math

    return math.ceil(keyframes.place_length / keyframes.distance)


def draw_triplets(
    positions: np.ndarray,
    count: int = 3000,
    positive_radius: float = 1.5,
    negative_radius: float = 3.0,
    min_index_gap: int = 0,
    seed: int = 0,
) -> np.ndarray:
    """(T, 3) index triplets (query, positive, negative) drawn at random from place positions.

    ``min_index_gap`` keeps positives at least that many places apart in sequence order, so
    that on a sequence which revisits its route the positive is a revisit rather than the next
    keyframe (which shares most scans with the query).
    """
    from scipy.spatial import cKDTree

    positions = np.asarray(positions, dtype=np.float64)
    tree = cKDTree(positions)
    near = tree.query_ball_point(positions, positive_radius)
    far_counts = len(positions) - np.array([len(n) for n in tree.query_ball_point(positions, negative_radius)])
    rng = np.random.default_rng(seed)
    candidates = []
    for query, neighbours in enumerate(near):
        positives = [p for p in neighbours if p != query and abs(p - query) >= max(min_index_gap, 1)]
        if positives and far_counts[query] > 0:
            candidates.append((query, positives))
    if not candidates:
        return np.zeros((0, 3), dtype=np.int64)
    triplets = []
    order = rng.permutation(len(candidates))
    for draw in range(count):
        query, positives = candidates[order[draw % len(candidates)]]
        positive = positives[rng.integers(len(positives))]
        # Rejection sampling of a negative: most places are far from any given one.
        while True:
            negative = int(rng.integers(len(positions)))
            if np.linalg.norm(positions[negative] - positions[query]) >= negative_radius:
                break
        triplets.append((query, positive, negative))
    return np.asarray(triplets, dtype=np.int64)


def _best_column_shift(query: np.ndarray, candidate: np.ndarray) -> int:
    """Circular sector shift that best aligns ``candidate`` (L,R,S) onto ``query`` (FFT
    cross-correlation over all layers and rings)."""
    spectrum = np.fft.rfft(query, axis=-1) * np.conj(np.fft.rfft(candidate, axis=-1))
    correlation = np.fft.irfft(spectrum.sum(axis=(0, 1)), n=query.shape[-1])
    return int(np.argmax(correlation))


def _mean_ssim(first: np.ndarray, second: np.ndarray, data_range: float, win_size: int) -> np.ndarray:
    """(N,) mean SSIM of each image pair ``first[i]``, ``second[i]`` (N, rows, cols): scikit-image's
    ``structural_similarity`` with its defaults (uniform window, sample covariance, K1 0.01,
    K2 0.03, the border of half a window left out of the mean), the same operations on a
    stack of images at once instead of a call per image."""
    from scipy.ndimage import uniform_filter

    if np.any(np.asarray(first.shape[1:]) < win_size):
        raise ValueError(f"SSIM window {win_size} exceeds the image extent {first.shape[1:]}")
    if win_size % 2 != 1:
        raise ValueError("SSIM window size must be odd")
    float_type = np.result_type(first.dtype, second.dtype, np.float32)
    im1, im2 = first.astype(float_type, copy=False), second.astype(float_type, copy=False)
    size = (1, win_size, win_size)  # one image at a time: nothing is filtered across the stack

    def mean_filter(image: np.ndarray) -> np.ndarray:
        return uniform_filter(image, size=size)

    points = win_size**2
    cov_norm = points / (points - 1)
    ux, uy = mean_filter(im1), mean_filter(im2)
    uxx, uyy, uxy = mean_filter(im1 * im1), mean_filter(im2 * im2), mean_filter(im1 * im2)
    vx = cov_norm * (uxx - ux * ux)
    vy = cov_norm * (uyy - uy * uy)
    vxy = cov_norm * (uxy - ux * uy)
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    a1, a2, b1, b2 = 2 * ux * uy + c1, 2 * vxy + c2, ux**2 + uy**2 + c1, vx + vy + c2
    ssim = (a1 * a2) / (b1 * b2)
    pad = (win_size - 1) // 2
    inner = ssim[:, pad:ssim.shape[1] - pad, pad:ssim.shape[2] - pad]
    return np.array([image.mean(dtype=np.float64) for image in inner])


def layer_ssim_differences(
    stacks: Sequence[np.ndarray], triplets: np.ndarray, align_yaw: bool = True, win_size: int = 7
) -> np.ndarray:
    """(T, L) SSIM(query, positive) - SSIM(query, negative) per layer of each triplet.

    SSIM (scikit-image's, see ``_mean_ssim``) runs on each layer as an image (rings x sectors)
    with one data range for all stacks, so that layers of different height are judged alike.
    With ``align_yaw`` the positive and negative are first turned (circular sector shift) onto
    the query, as a revisit rarely has the same heading.
    """
    data_range = max(float(np.max(s)) - min(float(np.min(s)), 0.0) for s in stacks) or 1.0
    layers = stacks[0].shape[0]
    differences = np.zeros((len(triplets), layers))
    chunk = 64  # triplets a batch: (2 * chunk * layers) images in memory at once
    for begin in range(0, len(triplets), chunk):
        queries, others = [], []
        for q, p, n in triplets[begin:begin + chunk]:
            query = stacks[q]
            for other_index in (p, n):
                other = stacks[other_index]
                if align_yaw:
                    other = np.roll(other, _best_column_shift(query, other), axis=-1)
                queries.append(query)
                others.append(other)
        scores = _mean_ssim(np.concatenate(queries), np.concatenate(others), data_range, win_size)
        scores = scores.reshape(-1, 2, layers)  # (triplet, positive | negative, layer)
        differences[begin:begin + len(scores)] = scores[:, 0] - scores[:, 1]
    return differences


def select_effective_layers(
    layer_stacks: Sequence[np.ndarray],
    positions: np.ndarray,
    *,
    triplets: int = 3000,
    positive_radius: float = 1.5,
    negative_radius: float = 3.0,
    min_index_gap: int = 0,
    threshold: float = 0.1,
    keep_ratio: float = 0.5,
    max_layers: int | None = None,
    align_yaw: bool = True,
    seed: int = 0,
) -> LayerSelection:
    """Choose the effective layers of multi-layer descriptors from a mapped sequence.

    Args:
        layer_stacks: one ``(L, rings, sectors)`` array per place (e.g. ``MSCD`` with
            ``variant="multi"``: ``describe(place)``; ``mscd.layer_stack`` for any cloud).
        positions: ``(P, 2|3)`` place positions in one metric frame (ground-truth or mapped
            poses), same order as ``layer_stacks``.
        triplets: how many (query, positive, negative) triplets to draw (paper: 3000).
        positive_radius / negative_radius: metres (paper: 1.5 / 3).
        min_index_gap: positives at least this many places apart in sequence order
            (use about place_length / keyframe spacing on a sequence that revisits itself).
        threshold: a difference at or above this counts as a strong vote (paper: 0.1).
        keep_ratio: keep every layer whose ``score = strong_share - negative_share`` is at
            least this fraction of the best layer's score (and positive).
        max_layers: keep at most this many (best first); ``None``: no limit.
        align_yaw: turn positives/negatives onto the query before SSIM.
        seed: triplet sampling seed.

    Returns:
        ``LayerSelection`` with ``layers`` sorted ascending (0-based) and per-layer statistics.

    Raises:
        InputError: fewer than two stacks, inconsistent shapes, or no triplet can be drawn
            (no place has a positive within ``positive_radius``).
    """
    if len(layer_stacks) < 2:
        raise InputError("layer selection needs at least two places")
    shapes = {np.shape(s) for s in layer_stacks}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3:
        raise InputError(f"layer stacks must all be (layers, rings, sectors); got shapes {sorted(shapes)}")
    positions = np.asarray(positions, dtype=np.float64)
    if len(positions) != len(layer_stacks):
        raise InputError(f"{len(positions)} positions for {len(layer_stacks)} layer stacks")
    if not 0 < keep_ratio <= 1:
        raise InputError("keep_ratio must be in (0, 1]")
    drawn = draw_triplets(positions, triplets, positive_radius, negative_radius, min_index_gap, seed)
    if len(drawn) == 0:
        raise InputError(
            f"no triplet: no place has another within {positive_radius} m "
            f"(at least {min_index_gap} places apart) and one beyond {negative_radius} m"
        )
    stacks = [np.asarray(s, dtype=np.float64) for s in layer_stacks]
    differences = layer_ssim_differences(stacks, drawn, align_yaw=align_yaw)
    negative_share = (differences < 0).mean(axis=0)
    strong_share = (differences >= threshold).mean(axis=0)
    score = strong_share - negative_share
    histogram = np.stack([np.histogram(column, bins=DIFFERENCE_BIN_EDGES)[0] for column in differences.T])
    best = float(score.max())
    if best <= 0:
        # No layer separates positives from negatives: keep the least bad one, rather than none.
        chosen = [int(np.argmax(score))]
    else:
        chosen = [int(i) for i in np.argsort(-score, kind="stable") if score[i] > 0 and score[i] >= keep_ratio * best]
        if max_layers is not None:
            chosen = chosen[: max(1, int(max_layers))]
    return LayerSelection(
        layers=sorted(chosen), negative_share=negative_share, strong_share=strong_share,
        mean_difference=differences.mean(axis=0), score=score, histogram=histogram,
        triplets=len(drawn), threshold=float(threshold), differences=differences,
    )


def write_layers_file(path: str | Path, selection: LayerSelection, extra: dict[str, Any] | None = None) -> None:
    """Write ``layers.yaml`` (the chosen layers first, then the statistics), atomically."""
    import yaml

    path = Path(path)
    data = selection.to_dict()
    if extra:
        data.update(extra)
    temporary = path.with_name(f".{path.name}.partial")
    temporary.write_text(yaml.safe_dump(data, sort_keys=False))
    temporary.replace(path)


def read_layers_file(path: str | Path) -> list[int]:
    """The ``layers`` list of a layers file (``write_layers_file``'s, or a hand-written
    ``layers: [1, 2, 3]``)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"layers file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"layers file {path} is not valid YAML: {exc}".replace("\n", " ")) from None
    layers = data.get("layers") if isinstance(data, dict) else None
    if not isinstance(layers, list) or not layers or not all(isinstance(i, int) and i >= 0 for i in layers):
        raise InputError(f"layers file {path} needs 'layers: [i, j, ...]' (0-based layer indices)")
    return sorted(set(layers))
