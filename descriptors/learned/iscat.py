"""IS-CAT: intensity-spatial cross-attention transformer (Joo & Kim, Sensors 2024).

A place becomes four multi-layer "I-S image" sets that share one azimuth axis (columns):

* range view (rows = elevation): ``SR`` the largest range and ``IR`` the largest intensity
  of the points of each cell, one layer per range interval plus one over the whole range;
* bird's eye view (rows = horizontal distance): ``SB`` the largest height and ``IB`` the
  largest intensity of each cell, one layer per height interval plus one over all heights.

Each set goes through its own conv leg (OverlapNet's leg: kernels one column wide with
vertical strides, so every column is processed alone and the leg is yaw-equivariant) and a
transformer encoder over the columns; the leg's features and the attended ones are
concatenated (``S = [F, A]``). SCAT cross-attends the spatial range and BEV features (range
queries BEV and BEV queries range), concatenates both and refines them with a transformer;
ICAT does the same for intensity. NetVLAD-MLP heads turn ``Z(S)``, ``Z(I)``, ``S_SR`` and
``S_IR`` into ``g_s, g_i, g_sr, g_ir``; their concatenation is the descriptor. Nothing in the
network has a column position (no positional encoding), so a yaw rotation of the place by
whole columns shifts every feature map and leaves the descriptor unchanged. The training is
the lazy triplet loss (``k_p = 6, k_n = 7``, margin 0.5) on distance-defined pairs.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from descriptors.learned.base import LearnedRecognizer
from descriptors.learned.netvlad import NetVLAD
from descriptors.learned.training import (
    TrainingProgress,
    TrainingResult,
    TrainingSet,
    TrainingSettings,
    seed_everything,
    train_triplets,
)
from descriptors.polar import polar_bins
from slam.types import Place

IMAGE_SETS = ("SR", "IR", "SB", "IB")  # order of the four sets in a prepared input


def _interval_layers(values: np.ndarray, edges: list[float]) -> np.ndarray:
    """Layer of each point (``-1`` outside ``[edges[0], edges[-1])``) for the intervals."""
    layer = np.searchsorted(np.asarray(edges, dtype=np.float64), values, side="right") - 1
    return np.where((values >= edges[0]) & (values < edges[-1]), layer, -1)


def _layered_max(rows: np.ndarray, columns: np.ndarray, layers: np.ndarray, values: np.ndarray,
                 n_layers: int, height: int, width: int) -> np.ndarray:
    """``(n_layers + 1, height, width)`` per-cell maxima of ``values`` (>= 0): one image per
    interval layer, the last over all points; empty cells stay 0."""
    image = np.zeros((n_layers + 1) * height * width, dtype=np.float32)
    cell = rows * width + columns
    inside = layers >= 0
    np.maximum.at(image, layers[inside] * height * width + cell[inside], values[inside])
    np.maximum.at(image, n_layers * height * width + cell, values)
    return image.reshape(n_layers + 1, height, width)


def is_images(place: Place, hyper: dict[str, Any]) -> np.ndarray:
    """The place's I-S images ``(4, layers + 1, rows, columns)`` in ``IMAGE_SETS`` order, each
    scaled to [0, 1] (0: empty cell). Without intensity the IR and IB images are zero."""
    height, width = int(hyper["rows"]), int(hyper["columns"])
    range_edges, height_edges = list(hyper["range_edges"]), list(hyper["height_edges"])
    n_range, n_height = len(range_edges) - 1, len(height_edges) - 1
    layers = max(n_range, n_height)
    out = np.zeros((4, layers + 1, height, width), dtype=np.float32)
    points = np.asarray(place.points, dtype=np.float64)
    intensity = None if place.intensity is None else np.asarray(place.intensity, dtype=np.float64)
    if intensity is not None:
        # Sensors report intensity on their own scales (8 bit, 16 bit, reflectivity in [0, 1]):
        # a robust per-place scale keeps the network's input in one range.
        scale = np.percentile(intensity, 99.0) if len(intensity) else 1.0
        intensity = np.clip(intensity / max(scale, 1e-9), 0.0, 1.0)

    # Range view: column from the azimuth (polar_bins' sectors), row from the elevation.
    distance = np.linalg.norm(points, axis=1)
    fov_up, fov_down = np.radians(hyper["fov_up_deg"]), np.radians(hyper["fov_down_deg"])
    elevation = np.arcsin(np.clip(points[:, 2] / np.maximum(distance, 1e-9), -1.0, 1.0))
    _, columns, keep = polar_bins(points, 1, width, np.inf)
    elevation, distance_kept = elevation[keep], distance[keep]
    in_view = (elevation <= fov_up) & (elevation >= fov_down) & (distance_kept < range_edges[-1])
    rows = np.minimum(((fov_up - elevation[in_view]) / (fov_up - fov_down) * height).astype(np.int64), height - 1)
    columns_view = columns[in_view]
    r = distance_kept[in_view]
    range_layers = _interval_layers(r, range_edges)
    sr = _layered_max(rows, columns_view, range_layers, r / range_edges[-1], n_range, height, width)
    out[0, :n_range], out[0, layers] = sr[:n_range], sr[n_range]
    if intensity is not None:
        # a small floor so that a zero-intensity return still marks its cell as seen
        ir = _layered_max(rows, columns_view, range_layers, 0.05 + 0.95 * intensity[keep][in_view],
                          n_range, height, width)
        out[1, :n_range], out[1, layers] = ir[:n_range], ir[n_range]

    # Bird's eye view: polar_bins' rings are the rows (horizontal distance), sectors the columns.
    rings, sectors, inside = polar_bins(points, height, width, float(hyper["bev_max_radius"]))
    z = points[inside, 2]
    in_height = (z >= height_edges[0]) & (z < height_edges[-1])
    rings, sectors, z = rings[in_height], sectors[in_height], z[in_height]
    height_layers = _interval_layers(z, height_edges)
    low, high = height_edges[0], height_edges[-1]
    sb = _layered_max(rings, sectors, height_layers, 0.05 + 0.95 * (z - low) / (high - low), n_height, height, width)
    out[2, :n_height], out[2, layers] = sb[:n_height], sb[n_height]
    if intensity is not None:
        bev_intensity = intensity[inside][in_height]
        ib = _layered_max(rings, sectors, height_layers, 0.05 + 0.95 * bev_intensity, n_height, height, width)
        out[3, :n_height], out[3, layers] = ib[:n_height], ib[n_height]
    return out


class ISCAT(LearnedRecognizer):
    name: ClassVar[str] = "iscat"
    # Small enough to train on 2 CPU cores in minutes (2-degree columns, 16-float tokens); the
    # paper's network is rows=32, columns=900, range_edges 0-60 m in 4 intervals, height_edges
    # -4..12 m in 4, leg_channels [16, 32, 64, 64, 128, 128, 128], d_model 128, heads 4,
    # ffn 1024, clusters 64, head_dim 256 (a 1024-float descriptor).
    defaults: ClassVar[dict[str, Any]] = {
        "rows": 16,
        "columns": 180,
        "range_edges": [0.0, 6.0, 12.0, 24.0, 50.0],  # m, range-view layers (+ one over all)
        "height_edges": [-3.0, -1.0, 0.0, 1.5, 5.0],  # m in the place frame, BEV layers (+ one)
        "fov_up_deg": 16.0,
        "fov_down_deg": -26.0,
        "bev_max_radius": 50.0,
        "leg_channels": [8, 16, 16, 16],  # the last is replaced by d_model
        "d_model": 16,
        "heads": 2,
        "ffn": 64,
        "clusters": 16,
        "head_dim": 64,
        "dropout": 0.0,
        "netvlad_init_places": 64,
    }
    # The paper's lazy triplet (k_p = 6, k_n = 7, margin 0.5). A fixed number of steps
    # (epochs x steps_per_epoch) rather than passes over the places keeps a default run's
    # time independent of how many places the bags give.
    training_defaults: ClassVar[dict[str, Any]] = {
        "epochs": 4,
        "steps_per_epoch": 100,
        "batch_size": 4,
        "learning_rate": 1e-3,
        "positives_per_anchor": 6,
        "negatives_per_anchor": 7,
        "margin": 0.5,
    }

    def prepare(self, place: Place) -> np.ndarray:
        # float16 halves what `map train` holds in memory for thousands of places; the values
        # are in [0, 1], where float16 keeps 3 significant digits.
        return is_images(place, self.hyper).astype(np.float16)

    def build_network(self) -> nn.Module:
        hyper = self.hyper
        for key in ("range_edges", "height_edges"):
            edges = [float(v) for v in hyper[key]]
            if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
                raise ValueError(f"iscat: {key} must be at least 2 increasing values, got {hyper[key]}")
        if int(hyper["rows"]) < 1 or int(hyper["columns"]) < 2 or not hyper["leg_channels"]:
            raise ValueError("iscat needs rows >= 1, columns >= 2 and at least one leg channel")
        if int(hyper["d_model"]) % int(hyper["heads"]):
            raise ValueError(f"iscat: d_model ({hyper['d_model']}) must be a multiple of heads ({hyper['heads']})")
        if not hyper["fov_up_deg"] > hyper["fov_down_deg"] or hyper["bev_max_radius"] <= 0:
            raise ValueError("iscat needs fov_up_deg > fov_down_deg and bev_max_radius > 0")
        return ISCATNetwork(hyper)

    def fit_network(self, data: TrainingSet, settings: TrainingSettings,
                    progress: TrainingProgress | None = None) -> TrainingResult:
        rng = seed_everything(settings.seed)
        count = min(len(data), int(self.hyper["netvlad_init_places"]))
        sample = np.sort(rng.choice(len(data), count, replace=False))
        self.network.initialize_netvlad(np.asarray(data.inputs[sample], dtype=np.float32), seed=settings.seed)
        return train_triplets(self.network, data, settings, lazy=True, progress=progress, rng=rng)


def _leg(in_channels: int, channels: list[int], rows: int) -> nn.Sequential:
    """OverlapNet's leg: convolutions one column wide, the first with a 5-row kernel, then
    3-row kernels with vertical stride 2 and a last kernel over the remaining rows, so that
    the output has one row and as many columns as the input; layers left once a single row
    remains are 1x1 convolutions. Each convolution is normalized per place and channel over
    all its cells (instance norm, shift-invariant like the rest): without it the differences
    between places drown in the constant response to empty cells, and unlike batch norm it
    gives the same descriptor in training and inference, whatever the batch."""
    layers, height = [], rows
    for index, out_channels in enumerate(channels):
        if index == len(channels) - 1 or height <= 3:
            kernel, stride = height, 1  # collapse what remains (1x1 once a single row is left)
        elif index == 0:
            kernel, stride = min(5, height - 2), 1
        else:
            kernel, stride = 3, 2
        layers += [nn.Conv2d(in_channels, out_channels, (kernel, 1), stride=(stride, 1), bias=False),
                   nn.InstanceNorm2d(out_channels, affine=True), nn.ReLU()]
        height = (height - kernel) // stride + 1
        in_channels = out_channels
    return nn.Sequential(*layers)


def _encoder(dim: int, hyper: dict[str, Any]) -> nn.TransformerEncoderLayer:
    return nn.TransformerEncoderLayer(dim, int(hyper["heads"]), dim_feedforward=int(hyper["ffn"]),
                                      dropout=float(hyper["dropout"]), batch_first=True)


class ConvTransformer(nn.Module):
    """Leg + transformer encoder of one image set: ``(B, L, H, W)`` -> ``S = [F, A]``
    ``(B, W, 2 d_model)``, one token per column."""

    def __init__(self, hyper: dict[str, Any], in_channels: int) -> None:
        super().__init__()
        channels = [*hyper["leg_channels"][:-1], int(hyper["d_model"])]
        self.leg = _leg(in_channels, channels, int(hyper["rows"]))
        self.encoder = _encoder(int(hyper["d_model"]), hyper)

    def leg_features(self, images: torch.Tensor) -> torch.Tensor:
        """``F``: ``(B, W, d_model)``, column ``c`` computed from image column ``c`` alone."""
        return self.leg(images).squeeze(2).transpose(1, 2)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        features = self.leg_features(images)
        return torch.cat([features, self.encoder(features)], dim=2)


class CrossAttentionToConcatenation(nn.Module):
    """SCAT / ICAT: BEV features query range features and range features query BEV ones;
    the two results are concatenated per column and refined by a transformer:
    ``Z`` ``(B, W, 4 d_model)``."""

    def __init__(self, hyper: dict[str, Any]) -> None:
        super().__init__()
        dim, heads = 2 * int(hyper["d_model"]), int(hyper["heads"])
        self.attend_range = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.attend_bev = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_range, self.norm_bev = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.refine = _encoder(2 * dim, hyper)

    def forward(self, range_view: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        # Z(R) = MHSA(Q = S_B, K = V = S_R); Z(B) = MHSA(Q = S_R, K = V = S_B)
        z_range = self.attend_range(bev, range_view, range_view, need_weights=False)[0]
        z_bev = self.attend_bev(range_view, bev, bev, need_weights=False)[0]
        # residual to the query and a norm, like every attention block of the encoders
        z_range = self.norm_range(z_range + bev)
        z_bev = self.norm_bev(z_bev + range_view)
        return self.refine(torch.cat([z_range, z_bev], dim=2))


class NetVLADHead(nn.Module):
    """NetVLAD over the columns' features, then a linear layer (the "MLP") to ``head_dim``,
    L2-normalized."""

    def __init__(self, clusters: int, dim: int, out_dim: int) -> None:
        super().__init__()
        self.vlad = NetVLAD(clusters, dim)
        self.project = nn.Linear(self.vlad.output_dim, out_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.project(self.vlad(tokens.transpose(1, 2))), dim=1)


class ISCATNetwork(nn.Module):
    """``(B, 4, L, H, W)`` I-S images -> ``(B, 4 head_dim)`` unit descriptors
    ``[g_i, g_s, g_sr, g_ir] / 2``."""

    HEADS = ("i", "s", "sr", "ir")

    def __init__(self, hyper: dict[str, Any]) -> None:
        super().__init__()
        layers = max(len(hyper["range_edges"]), len(hyper["height_edges"]))  # intervals + full
        self.branches = nn.ModuleList([ConvTransformer(hyper, layers) for _ in IMAGE_SETS])
        self.scat, self.icat = CrossAttentionToConcatenation(hyper), CrossAttentionToConcatenation(hyper)
        d, clusters, out = int(hyper["d_model"]), int(hyper["clusters"]), int(hyper["head_dim"])
        self.heads = nn.ModuleDict({"i": NetVLADHead(clusters, 4 * d, out), "s": NetVLADHead(clusters, 4 * d, out),
                                    "sr": NetVLADHead(clusters, 2 * d, out), "ir": NetVLADHead(clusters, 2 * d, out)})

    def features(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """The token maps ``(B, W, C)`` the four heads aggregate."""
        s_sr, s_ir, s_sb, s_ib = (branch(images[:, k]) for k, branch in enumerate(self.branches))
        return {"i": self.icat(s_ir, s_ib), "s": self.scat(s_sr, s_sb), "sr": s_sr, "ir": s_ir}

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        maps = self.features(images)
        # four unit vectors concatenated, halved: a unit descriptor
        return torch.cat([self.heads[key](maps[key]) for key in self.HEADS], dim=1) / 2.0

    @torch.no_grad()
    def initialize_netvlad(self, images: np.ndarray, seed: int = 0) -> None:
        """NetVLAD centres from k-means of the features of some training places."""
        was_training = self.training
        self.eval()
        maps = self.features(torch.from_numpy(images))
        for key in self.HEADS:
            self.heads[key].vlad.initialize(maps[key].reshape(-1, maps[key].shape[-1]).numpy(), seed=seed)
        self.train(was_training)
