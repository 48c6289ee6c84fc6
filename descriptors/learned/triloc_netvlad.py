"""TriLoc-NetVLAD (Ou et al., orchard long-term place recognition): MSCD effective layers
through a weight-shared triplet CNN (TriLocNet) and NetVLAD.

The input is the place's MSCD (``descriptors.mscd``, Sec. III.A) restricted to its effective
layers (Sec. III.B), one layer per channel: ``(layers, rings, sectors)``, heights scaled to
[0, 1] by the height range. TriLocNet (Sec. III.C) has nine convolutional layers with
asymmetric kernels, alternating ``(3, 1)`` along the rings (every other one with stride 2 along
the rings) and ``(1, 3)`` along the azimuth; the features of the 3rd layer (shallow, fine) are
pooled to the rows of the 7th (deep) and concatenated with them (cascaded fusion), two more
layers follow, a squeeze-and-excitation channel attention re-weights the channels, and NetVLAD
(``descriptors.learned.netvlad``) aggregates every (row, sector) feature into the global
descriptor. The three branches (anchor, positive, negative) of the paper's triplet network
share their weights, so they are one network run on the anchors, positives and negatives of
a batch (``training.train_triplets``: positives within 1.5 m, negatives 3 m or more, as many
negatives as positives).

Yaw: the paper states no rotation invariance (its Fig. 6 reports yaw differences of correct
matches; it cites OverlapTransformer [20], whose asymmetric kernels keep the azimuth axis).
Here the MSCD columns are azimuth sectors, so the network never strides along them and pads
them circularly: every feature map is shifted, not changed, when the place turns by whole
sectors, and the channel attention (a global mean) and NetVLAD (a sum over positions) do not
see the shift. The descriptor is thus exactly invariant to yaw in steps of
``360 / sectors`` degrees (a reversed route, the orchard's summer -> spring session, needs
that), but not in between: a fraction of a sector changes the input itself, and a network
trained on one session is sensitive to it. ``yaw_jitter`` (not in the paper) trains on inputs
turned by random fractions of a sector.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from descriptors.learned.base import LearnedRecognizer
from descriptors.learned.training import TrainingProgress, TrainingResult, TrainingSet, TrainingSettings, train_triplets
from slam.types import Place


def _network_classes():
    """The torch modules, built on first use so importing this module needs no torch."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    from descriptors.learned.netvlad import NetVLAD

    class AsymmetricConv(nn.Module):
        """One ``(3, 1)`` (rings) or ``(1, 3)`` (azimuth) convolution + batch norm + ReLU.
        Rings are zero-padded (the grid ends at the centre and at max_radius); the azimuth
        wraps around, so it is padded circularly."""

        def __init__(self, inputs: int, outputs: int, along: str, stride: int = 1) -> None:
            super().__init__()
            self.along = along
            kernel, step = ((3, 1), (stride, 1)) if along == "rings" else ((1, 3), (1, 1))
            self.conv = nn.Conv2d(inputs, outputs, kernel, stride=step, bias=False)
            self.norm = nn.BatchNorm2d(outputs)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            if self.along == "rings":
                x = F.pad(x, (0, 0, 1, 1))
            else:
                x = F.pad(x, (1, 1, 0, 0), mode="circular")
            return F.relu(self.norm(self.conv(x)))

    class ChannelAttention(nn.Module):
        """Squeeze-and-excitation: channel weights from the global mean of each channel."""

        def __init__(self, channels: int, reduction: int) -> None:
            super().__init__()
            hidden = max(1, channels // reduction)
            self.gate = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, channels), nn.Sigmoid())

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x * self.gate(x.mean(dim=(2, 3)))[:, :, None, None]

    class TriLocNet(nn.Module):
        """``(B, C, rings, sectors)`` -> ``(B, clusters * channels[-1])`` unit descriptors."""

        def __init__(self, in_channels: int, channels: list[int], clusters: int, reduction: int,
                     yaw_jitter: bool = False) -> None:
            super().__init__()
            self.yaw_jitter = yaw_jitter
            if len(channels) != 9:
                raise ValueError(f"triloc-netvlad: channels must list the 9 layers' widths, got {len(channels)}")
            # Layers 1..7: rings/azimuth alternating, rings halved at layers 3, 5 and 7.
            plan = [("rings", 1), ("azimuth", 1), ("rings", 2), ("azimuth", 1),
                    ("rings", 2), ("azimuth", 1), ("rings", 2)]
            widths = [in_channels, *channels[:7]]
            self.stem = nn.ModuleList(
                AsymmetricConv(widths[i], widths[i + 1], along, stride) for i, (along, stride) in enumerate(plan)
            )
            self.fused = nn.Sequential(
                AsymmetricConv(channels[2] + channels[6], channels[7], "azimuth"),
                AsymmetricConv(channels[7], channels[8], "rings"),
            )
            self.attention = ChannelAttention(channels[8], reduction)
            self.netvlad = NetVLAD(clusters, channels[8])

        def local_features(self, x: torch.Tensor) -> torch.Tensor:
            """``(B, D, rows * sectors)`` local features, before NetVLAD."""
            shallow = None
            for index, layer in enumerate(self.stem):
                x = layer(x)
                if index == 2:
                    shallow = x
            # Cascaded fusion: the 3rd layer's map pooled along the rings to the 7th's rows.
            shallow = F.adaptive_avg_pool2d(shallow, (x.shape[2], x.shape[3]))
            x = self.attention(self.fused(torch.cat([shallow, x], dim=1)))
            return x.flatten(2)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            if self.training and self.yaw_jitter:
                # Turn each training input by a random fraction of a sector (linear
                # interpolation of neighbouring columns): whole sectors change nothing.
                fraction = torch.rand(x.shape[0], 1, 1, 1)
                x = (1 - fraction) * x + fraction * torch.roll(x, 1, dims=3)
            return self.netvlad(self.local_features(x))

    return TriLocNet


class TriLocNetVLAD(LearnedRecognizer):
    name: ClassVar[str] = "triloc-netvlad"
    defaults: ClassVar[dict[str, Any]] = {
        # the MSCD input (descriptors.mscd defaults; layers 1-3 = the paper's effective layers 2-4 of 8)
        "rings": 20,
        "sectors": 60,
        "max_radius": 40.0,
        "n_layers": 8,
        "height_range": [-2.0, 6.0],
        "variant": "effective",
        "layers": [1, 2, 3],
        "layers_file": None,  # read once, into `layers`, when the network is made
        "min_points": 10,
        # TriLocNet (the paper gives no widths): the nine layers, NetVLAD clusters, attention reduction
        "channels": [16, 16, 32, 32, 64, 64, 64, 64, 64],
        "clusters": 16,
        "attention_reduction": 4,
        # NetVLAD's k-means start: features of this many training places
        "kmeans_places": 400,
        "lazy_triplet": False,
        # not in the paper: train on inputs turned by random fractions of a sector
        "yaw_jitter": False,
    }
    # Margin 0.5 as in PointNetVLAD, whose metric-learning framework the paper follows;
    # "as many negatives as positives". An epoch is a fixed 150 steps (1200 anchors), not a
    # pass over the places, so the default's time does not grow with the place count
    # (steps_per_epoch=null makes it one pass again).
    training_defaults: ClassVar[dict[str, Any]] = {
        "epochs": 10, "steps_per_epoch": 150, "batch_size": 8, "learning_rate": 1e-3, "margin": 0.5,
        "positives_per_anchor": 2, "negatives_per_anchor": 2,
    }

    @classmethod
    def _resolved(cls, hyper: dict[str, Any]) -> dict[str, Any]:
        resolved = super()._resolved(hyper)
        if resolved["layers_file"] is not None:
            from descriptors.layer_selection import read_layers_file

            if "layers" in hyper:
                raise ValueError("triloc-netvlad: give layers or layers_file, not both")
            # The model keeps the layers themselves: the file need not travel with it.
            resolved["layers"] = read_layers_file(resolved["layers_file"])
            resolved["layers_file"] = None
        resolved["layers"] = [int(i) for i in resolved["layers"]]
        resolved["height_range"] = [float(v) for v in resolved["height_range"]]
        resolved["channels"] = [int(c) for c in resolved["channels"]]
        return resolved

    @property
    def context(self):
        """The MSCD that makes the network input (built once per recognizer)."""
        if getattr(self, "_context", None) is None:
            from descriptors.mscd import MSCD

            h = self.hyper
            # Unlevelled, as the models so far were trained (levelling is not a hyperparameter yet).
            self._context = MSCD(h["rings"], h["sectors"], h["max_radius"], h["variant"], h["n_layers"],
                                 h["height_range"], layers=h["layers"], min_points=h["min_points"], level=False)
        return self._context

    @property
    def in_channels(self) -> int:
        return len(self.context.used_layers)

    def prepare(self, place: Place) -> np.ndarray:
        low, high = self.hyper["height_range"]
        return (self.context.describe(place) / (high - low)).astype(np.float32)

    def build_network(self):
        h = self.hyper
        if h["rings"] < 1 or h["sectors"] < 3:
            raise ValueError("triloc-netvlad needs rings >= 1 and sectors >= 3")
        if h["clusters"] < 1 or h["attention_reduction"] < 1 or min(h["channels"]) < 1:
            raise ValueError("triloc-netvlad: clusters, attention_reduction and channels must be >= 1")
        return _network_classes()(self.in_channels, h["channels"], h["clusters"], h["attention_reduction"],
                                  bool(h["yaw_jitter"]))

    def fit_network(self, data: TrainingSet, settings: TrainingSettings,
                    progress: TrainingProgress | None = None) -> TrainingResult:
        from descriptors.learned.training import seed_everything

        rng = seed_everything(settings.seed)
        used = self.initialize_clusters(data, rng)
        result = train_triplets(self.network, data, settings, lazy=bool(self.hyper["lazy_triplet"]),
                                progress=progress, rng=rng)
        result.extra["kmeans_features"] = used
        return result

    def initialize_clusters(self, data: TrainingSet, rng: np.random.Generator) -> int:
        """Start NetVLAD's centres from k-means (faiss) of the local features of up to
        ``kmeans_places`` training places, subsampled to 200 per centre (faiss wants at least
        39 per centre; more only costs time). Returns how many features it used."""
        import torch

        count = min(len(data), int(self.hyper["kmeans_places"]))
        chosen = np.sort(rng.choice(len(data), count, replace=False))
        # Batch statistics, as the training steps will see them. The batch norms' running
        # statistics restart as the plain mean over these places: the inputs' variance is far
        # below the initial running variance of 1, which would otherwise linger in inference
        # through hundreds of steps.
        norms = [m for m in self.network.modules() if isinstance(m, torch.nn.BatchNorm2d)]
        momenta = [m.momentum for m in norms]
        for norm in norms:
            norm.reset_running_stats()
            norm.momentum = None  # cumulative average
        self.network.train()
        out = []
        with torch.no_grad():
            for start in range(0, count, 64):
                batch = torch.from_numpy(np.asarray(data.inputs[chosen[start: start + 64]], dtype=np.float32))
                if len(batch) < 2:  # batch norm needs two samples
                    batch = torch.cat([batch, batch])
                local = self.network.local_features(batch)  # (B, D, N)
                out.append(local.permute(0, 2, 1).reshape(-1, local.shape[1]).numpy())
        self.network.eval()
        for norm, momentum in zip(norms, momenta):
            norm.momentum = momentum
        features = np.concatenate(out)
        limit = 200 * self.hyper["clusters"]
        if len(features) > limit:
            features = features[np.sort(rng.choice(len(features), limit, replace=False))]
        self.network.netvlad.initialize(features, seed=int(rng.integers(2**31)))
        return int(len(features))
