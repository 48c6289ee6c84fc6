"""The scan-context-image dictionary (BGF system): shapes, yaw invariance of the CNNs, the
faiss key + compare giving exactly the dictionary's repetition ranking, a tiny training run
(both stages lower their loss) and save/load giving identical descriptors.

Places are synthetic orchards: trunks and canopies as point clouds, seen from a route that
passes every place twice with another heading (the revisits the triplet stage needs).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from descriptors import from_state
from descriptors.learned.sci_dictionary import SECTOR_STRIDE, PlaceDictionary, SCIDictionary
from descriptors.learned.training import TrainingSet, TrainingSettings
from slam.retrieval import KeyIndex
from slam.geometry import transform_points, yaw_rotation
from slam.types import Place

TINY = {"channels": [8, 16, 16, 16], "feature_dim": 32, "projected_dim": 16, "classifier_hidden": 32,
        "dropout": 0.0, "classifier_epochs": 20, "classifier_learning_rate": 3e-3, "places_per_class": 6,
        "lookup_classes": 3}  # three words per place: repetitions 0-3 to rank by


def orchard_points(rng: np.random.Generator, trees: int = 150, size: float = 60.0) -> np.ndarray:
    """Tree trunks (vertical lines) and canopies (blobs) of random heights over flat ground."""
    centres = rng.uniform(-size, size, (trees, 2))
    heights = rng.uniform(1.5, 5.0, trees)
    clouds = []
    for (x, y), h in zip(centres, heights):
        z = np.linspace(-1.5, h, 12)
        clouds.append(np.c_[np.full(12, x), np.full(12, y), z])
        clouds.append(np.c_[x + rng.normal(0, 0.8, 30), y + rng.normal(0, 0.8, 30), h + rng.normal(0, 0.4, 30)])
    ground = np.c_[rng.uniform(-size, size, (800, 2)), np.full(800, -1.7)]
    return np.concatenate(clouds + [ground])


def place_at(world: np.ndarray, xy: np.ndarray, yaw: float, rng: np.random.Generator, stamp: int) -> Place:
    pose = yaw_rotation(yaw)
    pose[:2, 3] = xy
    local = transform_points(np.linalg.inv(pose), world)
    local = local[np.hypot(local[:, 0], local[:, 1]) < 45.0] + rng.normal(0, 0.03, (1, 3))
    return Place(keyframe_id=stamp, stamp_ns=stamp * 10**9, points=local)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny networks: one thread is faster than two on a shared 2-core machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def orchard_set() -> tuple[list[Place], TrainingSet]:
    """40 places on a line, each seen twice (second pass 60 s later, heading turned by 0-360 deg)."""
    rng = np.random.default_rng(3)
    world = orchard_points(rng)
    line = np.c_[np.linspace(-30, 30, 20), np.zeros(20)]
    places, positions, stamps = [], [], []
    for lap in range(2):
        for i, xy in enumerate(line):
            stamp = lap * 60 + 2 * i
            places.append(place_at(world, xy + rng.normal(0, 0.2, 2), rng.uniform(-np.pi, np.pi), rng, stamp))
            positions.append([*xy, 0.0])
            stamps.append(stamp * 10**9)
    prepared = SCIDictionary.untrained(**TINY)
    inputs = np.stack([prepared.prepare(p) for p in places])
    data = TrainingSet(inputs, np.array(positions), np.zeros(len(places), dtype=np.int64), np.array(stamps))
    return places, data


@pytest.fixture(scope="module")
def trained(orchard_set) -> SCIDictionary:
    _, data = orchard_set
    recognizer = SCIDictionary.untrained(seed=1, **TINY)
    recognizer.train(data, TrainingSettings(epochs=6, batch_size=8, seed=1, learning_rate=3e-3))
    return recognizer


def test_shapes(orchard_set, trained: SCIDictionary) -> None:
    places, data = orchard_set
    assert data.inputs.shape == (len(places), 40, 120) and data.inputs.dtype == np.float32
    assert data.inputs.max() > 0 and np.all(data.inputs >= 0)
    k, t, p = trained.classes, trained.lookups, TINY["projected_dim"]
    assert k == len(places) // TINY["places_per_class"] and t == 3
    with torch.inference_mode():
        out = trained.network(torch.from_numpy(data.inputs[:5]))
    assert out.shape == (5, k + p)
    np.testing.assert_allclose(out[:, :k].sum(dim=1).numpy(), 1.0, atol=1e-5)  # class probabilities
    np.testing.assert_allclose(out[:, k:].norm(dim=1).numpy(), 1.0, atol=1e-5)  # unit projected feature
    descriptor = trained.describe(places[0])
    assert descriptor.shape == (2 * t + p + 40 * 120,) and descriptor.dtype == np.float32
    classes, probabilities, feature, image = trained.split(descriptor)
    assert len(set(classes.tolist())) == t and np.all(np.diff(probabilities) <= 0)
    np.testing.assert_array_equal(image, data.inputs[0])
    key = trained.retrieval_key(descriptor)
    assert key.shape == (k + p,) and key[:k].sum() == t and set(np.flatnonzero(key[:k])) == set(classes.tolist())


@pytest.mark.parametrize("columns", [SECTOR_STRIDE, 60, 120 - 3 * SECTOR_STRIDE])
def test_cnn_outputs_are_invariant_to_column_shifts(orchard_set, trained: SCIDictionary, columns: int) -> None:
    """Circular padding + global pooling: a yaw of any multiple of 12 deg (180 deg included)
    rolls the image by a multiple of the sector stride and leaves the outputs unchanged."""
    _, data = orchard_set
    images = torch.from_numpy(data.inputs[:6])
    with torch.inference_mode():
        plain = trained.network(images)
        rolled = trained.network(torch.roll(images, columns, dims=-1))
    torch.testing.assert_close(rolled, plain, atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("yaw_deg", [90.0, 180.0, -36.0])
def test_rotated_place_keeps_its_words_and_compare_gives_the_yaw(orchard_set, trained, yaw_deg) -> None:
    """A multiple of 12 deg (4 sectors) keeps every word and the match; any yaw (90 deg is 30
    sectors) keeps the first word, and the image column shift gives the yaw."""
    places, data = orchard_set
    yaw = np.radians(yaw_deg)
    # as in Scan Context's test: the query sensor is the candidate's turned by -yaw
    candidate = places[5]
    query = Place(0, 0, transform_points(np.linalg.inv(yaw_rotation(yaw)), candidate.points))
    q, c = trained.describe(query), trained.describe(candidate)
    assert trained.split(q)[0][0] == trained.split(c)[0][0]
    distance, estimated = trained.compare(q, c)
    assert abs(np.angle(np.exp(1j * (estimated - yaw)))) <= 2 * np.pi / 120 + 1e-9
    if round(yaw_deg / 12) * 12 == yaw_deg:
        assert trained.repetition(q, c) == trained.lookups
        elsewhere = np.linalg.norm(data.positions - data.positions[5], axis=1) > 3.0
        others = [trained.compare(q, d)[0] for d in trained.describe_images(data.inputs[elsewhere])]
        assert distance < 0.1 / (trained.lookups + 1) and distance < min(others)


def test_faiss_key_and_compare_rank_exactly_as_the_dictionary(orchard_set) -> None:
    """Untrained network with many classes, so the place words differ: for every query, faiss
    over the keys, then compare, gives the explicit inverted index's repetition ranking."""
    places, data = orchard_set
    recognizer = SCIDictionary.untrained(seed=4, **{**TINY, "classes": 7})
    descriptors = recognizer.describe_images(data.inputs)
    dictionary, index = PlaceDictionary(), KeyIndex(recognizer.classes + TINY["projected_dim"])
    for i, d in enumerate(descriptors):
        classes, _, feature, _ = recognizer.split(d)
        dictionary.add(i, classes, feature)
        index.add(i, recognizer.retrieval_key(d))
    repetitions_seen = set()
    for q, query in enumerate(descriptors):
        classes, _, feature, _ = recognizer.split(query)
        expected = dictionary.lookup(classes, feature)
        repetitions_seen |= {r for _, r in expected}
        found = [i for i, _ in index.search(recognizer.retrieval_key(query), len(descriptors))]
        by_compare = sorted(found, key=lambda i: recognizer.compare(query, descriptors[i])[0])
        ranked = [i for i, _ in expected]
        assert found[: len(ranked)] == ranked  # faiss's order is already the dictionary's
        assert by_compare[: len(ranked)] == ranked
        for i, repetition in expected:
            assert recognizer.repetition(query, descriptors[i]) == repetition
        assert by_compare[0] == q and recognizer.compare(query, query)[0] == 0.0
    assert len(repetitions_seen) >= 2  # the test saw more than one repetition level


def test_training_lowers_both_losses_and_fixes_the_model(trained: SCIDictionary) -> None:
    record = trained.training
    assert record["feature_epoch_losses"][-1] < record["feature_epoch_losses"][0]
    assert record["classifier_epoch_losses"][-1] < 0.8 * record["classifier_epoch_losses"][0]
    assert record["classes"] == trained.hyper["classes"] == trained.classes
    assert record["training_accuracy"] > 0.5
    # the k-means centres are the trained ones (unit-norm features: centres inside the ball)
    centres = trained.network.centres.numpy()
    assert np.all(np.linalg.norm(centres, axis=1) > 0.1) and np.all(np.linalg.norm(centres, axis=1) <= 1.0 + 1e-5)


def test_save_load_and_state_give_identical_descriptors(orchard_set, trained, tmp_path) -> None:
    places, _ = orchard_set
    path, sidecar = trained.save(tmp_path / "model.safetensors")
    assert sidecar.is_file()
    loaded = SCIDictionary(model=path)
    for name in ("projection", "centres"):
        np.testing.assert_array_equal(getattr(loaded.network, name).numpy(), getattr(trained.network, name).numpy())
    restored = from_state("sci-dictionary", loaded.state())
    for place in places[:4]:
        expected = trained.describe(place)
        np.testing.assert_array_equal(loaded.describe(place), expected)
        np.testing.assert_array_equal(restored.describe(place), expected)
    with pytest.raises(ValueError, match="cannot change a trained model"):
        SCIDictionary(model=path, lookup_classes=1)


def test_image_size_must_suit_the_strides() -> None:
    with pytest.raises(ValueError, match="multiple"):
        SCIDictionary.untrained(rings=30)
