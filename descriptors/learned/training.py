"""What every learned recognizer's training shares: the training places, seeding, triplet
mining by reference distance, and a triplet-loss loop.

Pairs follow TriLoc-NetVLAD's rule: a *positive* lies within ``positive_radius`` (1.5 m) of
the anchor, a *negative* at least ``negative_radius`` (3 m) away, and as many negatives as
positives are drawn. Places of one session that are neighbours in sequence share most of
their scans, so positives must be ``min_positive_gap_s`` apart in time (or come from another
session): the network has to learn revisits, not consecutive keyframes.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

# progress(steps_done, steps_total, running_loss)
TrainingProgress = Callable[[int, int, float], None]


@dataclass
class TrainingSet:
    """Network inputs of the training places with where they are.

    ``inputs``: ``(P, ...)`` float32/float16, one ``prepare(place)`` per place;
    ``positions``: ``(P, 3)`` reference positions in one metric frame;
    ``sessions``: ``(P,)`` int, which bag each place came from; ``stamps_ns``: ``(P,)``.
    """

    inputs: np.ndarray
    positions: np.ndarray
    sessions: np.ndarray
    stamps_ns: np.ndarray

    def __len__(self) -> int:
        return len(self.inputs)


@dataclass
class TrainingSettings:
    epochs: int = 10
    seed: int = 0
    batch_size: int = 8  # anchors per step
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    positive_radius: float = 1.5
    negative_radius: float = 3.0
    min_positive_gap_s: float = 10.0
    positives_per_anchor: int = 1
    negatives_per_anchor: int = 1
    margin: float = 0.5
    steps_per_epoch: int | None = None  # default: one pass over the anchors that have positives


@dataclass
class TrainingResult:
    epoch_losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    anchors: int = 0
    steps: int = 0
    extra: dict = field(default_factory=dict)

    def record(self) -> dict:
        return {"epoch_losses": [round(v, 6) for v in self.epoch_losses], "seconds": round(self.seconds, 1),
                "cpu_seconds": round(self.cpu_seconds, 1), "anchors": self.anchors, "steps": self.steps, **self.extra}


def seed_everything(seed: int) -> np.random.Generator:
    """Seed python, numpy and torch and make torch's CPU kernels deterministic; returns the
    numpy generator the caller draws its samples from."""
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    return np.random.default_rng(seed)


@dataclass
class PairTable:
    """Per place, the indices of its positives and of its negatives' complement."""

    positives: list[np.ndarray]
    near: list[np.ndarray]  # everything closer than the negative radius (not a negative)

    @property
    def anchors(self) -> np.ndarray:
        return np.array([i for i, p in enumerate(self.positives) if len(p)], dtype=np.int64)

    def sample_negatives(self, anchor: int, count: int, total: int, rng: np.random.Generator) -> np.ndarray:
        excluded = self.near[anchor]
        chosen: list[np.ndarray] = []
        found = 0
        while found < count:
            draw = rng.integers(0, total, size=2 * count + 4)
            kept = draw[~np.isin(draw, excluded)]
            chosen.append(kept)
            found += len(kept)
        return np.concatenate(chosen)[:count].astype(np.int64)


def pair_table(data: TrainingSet, settings: TrainingSettings) -> PairTable:
    """Positives within ``positive_radius`` (and ``min_positive_gap_s`` apart in time unless
    from another session); negatives are all places at ``negative_radius`` or more."""
    from scipy.spatial import cKDTree

    tree = cKDTree(data.positions)
    close = tree.query_ball_point(data.positions, settings.positive_radius)
    near = tree.query_ball_point(data.positions, settings.negative_radius)
    gap_ns = settings.min_positive_gap_s * 1e9
    positives = []
    for i, found in enumerate(close):
        found = np.array(found, dtype=np.int64)
        other_session = data.sessions[found] != data.sessions[i]
        far_in_time = np.abs(data.stamps_ns[found] - data.stamps_ns[i]) >= gap_ns
        positives.append(found[(found != i) & (other_session | far_in_time)])
    return PairTable(positives, [np.array(n, dtype=np.int64) for n in near])


def triplet_loss(anchor, positives, negatives, margin: float, lazy: bool = False):
    """Hinge on squared distances. ``anchor (B, D)``, ``positives (B, kp, D)``,
    ``negatives (B, kn, D)``. Plain: mean over all (positive, negative) combinations.
    Lazy (PointNetVLAD's lazy triplet, used by IS-CAT): the best (closest) positive against
    the hardest violation among the negatives, per anchor."""
    import torch

    d_pos = ((positives - anchor[:, None]) ** 2).sum(-1)  # (B, kp)
    d_neg = ((negatives - anchor[:, None]) ** 2).sum(-1)  # (B, kn)
    if lazy:
        hinge = torch.relu(margin + d_pos.min(dim=1, keepdim=True).values - d_neg)
        return hinge.max(dim=1).values.mean()
    return torch.relu(margin + d_pos[:, :, None] - d_neg[:, None, :]).mean()


def train_triplets(
    network,
    data: TrainingSet,
    settings: TrainingSettings,
    lazy: bool = False,
    progress: TrainingProgress | None = None,
    rng: np.random.Generator | None = None,
) -> TrainingResult:
    """Train ``network`` (``(B, ...)`` float32 tensor -> ``(B, D)`` descriptors) with a triplet
    loss over reference-distance pairs; Adam. Returns the per-epoch mean loss and timings."""
    import torch

    rng = rng if rng is not None else seed_everything(settings.seed)
    table = pair_table(data, settings)
    anchors = table.anchors
    if len(anchors) == 0:
        raise ValueError(
            f"no training place has a positive within {settings.positive_radius} m that is "
            f"{settings.min_positive_gap_s} s away or from another session: the bags need revisits"
        )
    steps_per_epoch = settings.steps_per_epoch or max(1, int(np.ceil(len(anchors) / settings.batch_size)))
    optimizer = torch.optim.Adam(network.parameters(), lr=settings.learning_rate, weight_decay=settings.weight_decay)
    result = TrainingResult(anchors=len(anchors))
    total_steps = settings.epochs * steps_per_epoch
    start, start_cpu = time.perf_counter(), time.process_time()
    network.train()
    for _epoch in range(settings.epochs):
        losses = []
        order = rng.permutation(anchors)
        for step in range(steps_per_epoch):
            batch = order[(step * settings.batch_size) % len(order):][: settings.batch_size]
            if len(batch) < settings.batch_size:
                batch = np.concatenate([batch, rng.choice(anchors, settings.batch_size - len(batch))])
            kp, kn = settings.positives_per_anchor, settings.negatives_per_anchor
            positive = np.stack([rng.choice(table.positives[a], kp) for a in batch])
            negative = np.stack([table.sample_negatives(a, kn, len(data), rng) for a in batch])
            members = np.concatenate([batch, positive.ravel(), negative.ravel()])
            unique, inverse = np.unique(members, return_inverse=True)
            embedded = network(torch.from_numpy(np.asarray(data.inputs[unique], dtype=np.float32)))
            embedded = embedded[torch.from_numpy(inverse)]
            b = len(batch)
            loss = triplet_loss(
                embedded[:b], embedded[b: b + b * kp].view(b, kp, -1), embedded[b + b * kp:].view(b, kn, -1),
                settings.margin, lazy=lazy,
            )
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            result.steps += 1
            if progress is not None:
                progress(result.steps, total_steps, float(np.mean(losses)))
        result.epoch_losses.append(float(np.mean(losses)))
    network.eval()
    result.seconds = time.perf_counter() - start
    result.cpu_seconds = time.process_time() - start_cpu
    return result
