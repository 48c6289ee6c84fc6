"""TriLoc-NetVLAD: its MSCD input, the network's shapes, the yaw invariance it is built for
(whole-sector turns), a short training that lowers the triplet loss, and save/load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from descriptors.learned.triloc_netvlad import TriLocNetVLAD  # noqa: E402
from slam.types import Place  # noqa: E402

# Small enough to train in seconds; the layout (nine layers, fusion, attention, NetVLAD) is the default's.
TINY = {"channels": [4, 4, 8, 8, 8, 8, 8, 8, 8], "clusters": 4, "kmeans_places": 60}


def _rotated(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


@pytest.fixture(scope="module")
def orchard_places(orchard_sim: Path):
    """The small simulated orchard's places as TriLoc-NetVLAD inputs (default MSCD input)."""
    from pipelines.train import sample_training_sets
    from slam.config import load_config

    sim = orchard_sim
    recognizer = TriLocNetVLAD.untrained(seed=0, **TINY)
    sets, _ = sample_training_sets({"triloc": recognizer}, [(sim / "bag", sim / "ground_truth.tum")],
                                   load_config("orchard"), progress=False)
    return sets["triloc"]


def test_input_is_the_mscd_effective_layers_scaled(kitti_scan: np.ndarray, tmp_path: Path) -> None:
    from descriptors.mscd import MSCD

    place = Place(0, 0, kitti_scan)
    recognizer = TriLocNetVLAD.untrained(seed=0, **TINY)
    image = recognizer.prepare(place)
    assert image.shape == (3, 20, 60) and image.dtype == np.float32
    # The network's input is MSCD's image unlevelled (levelling is the handcrafted MSCD's
    # default; the shipped and trained models learned the sensor-frame image).
    expected = MSCD(layers=[1, 2, 3], level=False).describe(place) / 8.0
    np.testing.assert_allclose(image, expected, rtol=1e-6)
    assert 0 < image.max() <= 1 and (image > 0).mean() > 0.05

    # A layers file (`map calibrate-layers`) is read once: the model keeps the layers themselves.
    (tmp_path / "layers.yaml").write_text("layers: [0, 1, 2, 3]\n")
    chosen = TriLocNetVLAD.untrained(seed=0, layers_file=str(tmp_path / "layers.yaml"), **TINY)
    assert chosen.hyper["layers"] == [0, 1, 2, 3] and chosen.hyper["layers_file"] is None
    assert chosen.prepare(place).shape == (4, 20, 60)
    with pytest.raises(ValueError):
        TriLocNetVLAD.untrained(layers=[1], layers_file=str(tmp_path / "layers.yaml"))


def test_forward_shapes_and_unit_descriptors() -> None:
    recognizer = TriLocNetVLAD.untrained(seed=0, **TINY)
    batch = torch.rand(5, 3, 20, 60)
    local = recognizer.network.local_features(batch)
    # 20 rings halved three times (20 -> 10 -> 5 -> 3 rows), every sector kept.
    assert local.shape == (5, 8, 3 * 60)
    out = recognizer.network(batch)
    assert out.shape == (5, 4 * 8)
    assert torch.allclose(out.norm(dim=1), torch.ones(5), atol=1e-5)
    default = TriLocNetVLAD.untrained(seed=0)
    assert default.network(torch.rand(2, 3, 20, 60)).shape == (2, 16 * 64)
    other = TriLocNetVLAD.untrained(seed=0, rings=12, sectors=36, **TINY)
    assert other.network(torch.rand(2, 3, 12, 36)).shape == (2, 32)
    # yaw_jitter turns training inputs by a fraction of a sector; inference is untouched.
    jitter = TriLocNetVLAD.untrained(seed=0, yaw_jitter=True, **TINY)
    assert torch.equal(jitter.network(batch), out)
    jitter.network.train()
    recognizer.network.train()
    torch.manual_seed(5)
    assert not torch.allclose(jitter.network(batch), recognizer.network(batch), atol=1e-4)


def test_descriptor_is_invariant_to_whole_sector_yaw(kitti_scan: np.ndarray) -> None:
    recognizer = TriLocNetVLAD.untrained(seed=3, **TINY)
    image = recognizer.prepare(Place(0, 0, kitti_scan))
    base = recognizer.embed(image[None])[0]
    # Exact (up to float sums): the input turned by 7 and 31 sectors.
    for shift in (7, 31):
        np.testing.assert_allclose(recognizer.embed(np.roll(image, shift, axis=-1)[None])[0], base, atol=2e-6)
    # The real cloud turned by 12 sectors (72 deg; a few points change bins at sector edges)
    # stays far closer than the same cloud moved 4 m, which the network does tell apart.
    turned = recognizer.describe(Place(0, 0, _rotated(kitti_scan, 12 * 2 * np.pi / 60)))
    moved = recognizer.describe(Place(0, 0, kitti_scan + [4.0, 0.0, 0.0]))
    flipped = recognizer.embed(np.flip(image, axis=1).copy()[None])[0]  # rings reversed: not a yaw
    assert np.linalg.norm(turned - base) < 0.01 * np.linalg.norm(moved - base)
    assert np.linalg.norm(flipped - base) > 10 * np.linalg.norm(turned - base)


def _fixed_triplets(data, seed: int = 0, count: int = 64):
    from descriptors.learned.training import TrainingSettings, pair_table

    table = pair_table(data, TrainingSettings())
    rng = np.random.default_rng(seed)
    anchors = rng.choice(table.anchors, count)
    positives = np.array([rng.choice(table.positives[a]) for a in anchors])
    negatives = np.array([table.sample_negatives(a, 1, len(data), rng)[0] for a in anchors])
    return anchors, positives, negatives


def _loss(recognizer, data, triplets, margin: float = 0.5) -> float:
    descriptors = recognizer.embed(data.inputs)
    a, p, n = (descriptors[i] for i in triplets)
    d_pos, d_neg = ((a - p) ** 2).sum(1), ((a - n) ** 2).sum(1)
    return float(np.maximum(margin + d_pos - d_neg, 0).mean())


@pytest.mark.slow
def test_short_training_lowers_the_loss_and_the_model_file_round_trips(orchard_places, tmp_path: Path) -> None:
    from descriptors import from_state, make_recognizer
    from descriptors.learned.training import TrainingSettings

    data = orchard_places
    assert len(data) > 20 and data.inputs.shape[1:] == (3, 20, 60)
    triplets = _fixed_triplets(data)
    recognizer = TriLocNetVLAD.untrained(seed=1, **TINY)
    settings = TrainingSettings(**{**TriLocNetVLAD.training_defaults, "epochs": 3, "steps_per_epoch": 12, "seed": 1})
    # NetVLAD starts from k-means of training features (what train does first, with the same seed).
    from descriptors.learned.training import seed_everything

    recognizer.initialize_clusters(data, seed_everything(1))
    before = _loss(recognizer, data, triplets)
    result = recognizer.train(data, settings)
    after = _loss(recognizer, data, triplets)
    assert result.steps == 36 and result.extra["kmeans_features"] > 4 * 39
    assert after < 0.8 * before, (before, after, result.epoch_losses)

    path, sidecar = recognizer.save(tmp_path / "triloc.safetensors", {"places": len(data)})
    assert sidecar.is_file()
    loaded = make_recognizer("triloc-netvlad", {"model": str(path)})
    restored = from_state("triloc-netvlad", loaded.state())  # what a map database keeps
    for other in (loaded, restored):
        assert other.hyper == recognizer.hyper
        assert np.array_equal(other.embed(data.inputs[:16]), recognizer.embed(data.inputs[:16]))
    place = Place(0, 0, _rotated(np.random.default_rng(0).uniform(-20, 20, (5000, 3)) * [1, 1, 0.2], 0.3))
    assert np.array_equal(loaded.describe(place), recognizer.describe(place))
    with pytest.raises(ValueError):
        make_recognizer("triloc-netvlad", {"model": str(path), "clusters": 8})  # a trained model is fixed
