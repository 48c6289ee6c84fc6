"""IS-CAT (descriptors/learned/iscat.py): I-S images, shapes, the yaw property the network
claims (column-shift equivariant features, yaw-invariant descriptor), a short training that
lowers the lazy triplet loss, and identical descriptors after save/load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from descriptors import make_recognizer  # noqa: E402
from descriptors.learned.iscat import ISCAT  # noqa: E402
from descriptors.learned.training import TrainingSet, TrainingSettings, triplet_loss  # noqa: E402
from slam.types import Place  # noqa: E402

TINY = {"rows": 8, "columns": 36, "leg_channels": [4, 8, 8], "d_model": 8, "heads": 2, "ffn": 16,
        "clusters": 4, "head_dim": 8, "netvlad_init_places": 8}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """These networks are tiny: on 2 shared cores a second torch thread only adds waiting at
    every barrier (several times slower under load), so this module runs on one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _kitti(real_data: Path, name: str) -> Place:
    """A real HDL-64E scan with its intensities (KITTI 00); a third of its points keeps the test quick."""
    raw = np.fromfile(real_data / "kitti00_frames" / name, dtype=np.float32).reshape(-1, 4)[::3]
    return Place(0, 0, raw[:, :3].astype(np.float64), raw[:, 3].astype(np.float64))


@pytest.fixture(scope="module")
def kitti_place(real_data: Path) -> Place:
    return _kitti(real_data, "consecutive/000000.bin")


def _rotated(place: Place, yaw: float) -> Place:
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Place(place.keyframe_id, place.stamp_ns, place.points @ rotation.T, place.intensity)


def test_images_and_descriptor_shapes(kitti_place: Place) -> None:
    recognizer = ISCAT.untrained(seed=0)
    hyper = recognizer.hyper
    images = recognizer.prepare(kitti_place)
    assert images.dtype == np.float16
    assert images.shape == (4, len(hyper["range_edges"]), hyper["rows"], hyper["columns"])
    assert 0.0 <= images.min() and images.max() <= 1.0
    # the last layer of each set spans every interval: it is filled wherever a layer is
    assert np.all(images[:, -1] >= images[:, :-1].max(axis=1))
    assert (images[1] > 0).any() and (images[3] > 0).any()  # intensity images
    descriptors = recognizer.embed(np.stack([images, images]))
    assert descriptors.shape == (2, 4 * hyper["head_dim"]) and descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)

    without = Place(0, 0, kitti_place.points, None)
    blank = recognizer.prepare(without)
    assert not blank[[1, 3]].any() and np.array_equal(blank[[0, 2]], images[[0, 2]])
    assert recognizer.describe(without).shape == (4 * hyper["head_dim"],)


def test_paper_sized_network_builds() -> None:
    # the paper's legs (7 layers from 32 rows), widths and 1024-float descriptor; fewer columns
    # than its 900 keep the test fast (the network does not depend on the column count)
    paper = ISCAT.untrained(rows=32, columns=60, range_edges=[0, 15, 30, 45, 60], height_edges=[-4, 0, 4, 8, 12],
                            leg_channels=[16, 32, 64, 64, 128, 128, 128], d_model=128, heads=4, ffn=1024,
                            clusters=64, head_dim=256)
    assert paper.embed(np.zeros((1, 4, 5, 32, 60), np.float32)).shape == (1, 1024)


def test_yaw_rotation_shifts_features_and_keeps_descriptor(kitti_place: Place, real_data: Path) -> None:
    recognizer = ISCAT.untrained(seed=1)
    columns = recognizer.hyper["columns"]
    images = recognizer.prepare(kitti_place)
    network = recognizer.network
    for shift in (1, columns // 4):
        rotated = recognizer.prepare(_rotated(kitti_place, shift * 2 * np.pi / columns))
        # a yaw of whole columns moves every point by `shift` columns of both views
        mismatch = np.mean(np.roll(images, shift, axis=-1) != rotated)
        assert mismatch < 1e-3
        with torch.no_grad():
            before = network.features(torch.from_numpy(images[None].astype(np.float32)))
            after = network.features(torch.from_numpy(np.roll(images, shift, axis=-1)[None].astype(np.float32)))
            leg = network.branches[0].leg_features(torch.from_numpy(images[None, 0].astype(np.float32)))
            leg_rolled = network.branches[0].leg_features(
                torch.from_numpy(np.roll(images[None, 0], shift, axis=-1).astype(np.float32)))
        torch.testing.assert_close(leg_rolled, torch.roll(leg, shift, dims=1), atol=1e-5, rtol=1e-4)
        for key in before:  # every token map the heads read (SCAT, ICAT, S_SR, S_IR) is shifted
            torch.testing.assert_close(after[key], torch.roll(before[key], shift, dims=1), atol=1e-4, rtol=1e-3)
        assert np.linalg.norm(recognizer.describe(_rotated(kitti_place, shift * 2 * np.pi / columns))
                              - recognizer.describe(kitti_place)) < 1e-3
    # between columns the descriptor moves, but far less than to another place (even untrained)
    other = _kitti(real_data, "pairs/000198.bin")
    half_column = np.linalg.norm(recognizer.describe(_rotated(kitti_place, np.pi / columns))
                                 - recognizer.describe(kitti_place))
    assert half_column < 0.3 * np.linalg.norm(recognizer.describe(other) - recognizer.describe(kitti_place))


def _scene_places(count: int, seed: int) -> tuple[list[Place], np.ndarray, np.ndarray]:
    """Two sessions of ``count`` places on a line 5 m apart; each place is its own random
    scene of poles and walls (with intensities), seen again in session 1 under another yaw
    with noise. Returns the places, their positions and sessions."""
    rng = np.random.default_rng(seed)
    places, positions, sessions = [], [], []
    scenes = []
    for _ in range(count):
        centres = rng.uniform(-20, 20, size=(12, 2))
        heights = rng.uniform(1.0, 4.0, size=12)
        reflectivity = rng.uniform(0, 255, size=12)
        pts, inten = [], []
        for (x, y), h, r in zip(centres, heights, reflectivity):
            block = np.column_stack([x + rng.normal(0, 0.3, 200), y + rng.normal(0, 0.3, 200),
                                     rng.uniform(-1.5, h, 200)])
            pts.append(block)
            inten.append(np.full(200, r))
        ground = np.column_stack([rng.uniform(-25, 25, 1500), rng.uniform(-25, 25, 1500), np.full(1500, -1.6)])
        scenes.append((np.vstack([*pts, ground]), np.concatenate([*inten, np.full(1500, 10.0)])))
    for session in (0, 1):
        for index, (points, intensity) in enumerate(scenes):
            noisy = points + rng.normal(0, 0.05, points.shape)
            place = Place(index, index, noisy, intensity)
            if session:
                place = _rotated(place, rng.uniform(0, 2 * np.pi))
            places.append(place)
            positions.append([5.0 * index, 0.0, 0.0])
            sessions.append(session)
    return places, np.array(positions), np.array(sessions)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    places, positions, sessions = _scene_places(10, seed=4)
    recognizer = ISCAT.untrained(seed=0, **TINY)
    inputs = np.stack([recognizer.prepare(p) for p in places])
    data = TrainingSet(inputs, positions, sessions, np.arange(len(places), dtype=np.int64) * 10**9)

    def held_out_loss() -> float:
        # every anchor against its other-session twin and fixed negatives: the lazy triplet
        # loss the training minimizes, on triplets fixed before training
        embedded = torch.from_numpy(recognizer.embed(inputs))
        n = len(places) // 2
        twin = (np.arange(len(places)) + n) % len(places)
        negatives = np.stack([(np.arange(len(places)) + k) % len(places) for k in (1, 2, 3)], axis=1)
        negatives = np.where(negatives % n == np.arange(len(places))[:, None] % n, (negatives + 1) % len(places),
                             negatives)
        return float(triplet_loss(embedded, embedded[twin][:, None], embedded[negatives], 0.5, lazy=True))

    before = held_out_loss()
    settings = TrainingSettings(**{**ISCAT.training_defaults, "epochs": 4, "steps_per_epoch": 6, "seed": 0})
    result = recognizer.train(data, settings)
    after = held_out_loss()
    path = tmp_path_factory.mktemp("iscat") / "model.safetensors"
    recognizer.save(path)
    return recognizer, result, before, after, path, places


def test_training_lowers_the_lazy_triplet_loss(trained) -> None:
    _recognizer, result, before, after, _path, _places = trained
    assert result.steps == 24 and len(result.epoch_losses) == 4
    assert result.epoch_losses[-1] < 0.5 * result.epoch_losses[0], result.epoch_losses
    # and on fixed triplets, in inference mode (batch norm's running statistics)
    assert after < 0.9 * before, (before, after)


def test_save_load_gives_identical_descriptors(trained) -> None:
    recognizer, _result, _before, _after, path, places = trained
    assert path.exists() and path.with_suffix(".json").exists()
    loaded = make_recognizer("iscat", {"model": str(path)})
    assert loaded.hyper == recognizer.hyper and loaded.trained
    restored = ISCAT(model=recognizer.state()["model"])
    for place in places[:3]:
        expected = recognizer.describe(place)
        np.testing.assert_array_equal(loaded.describe(place), expected)
        np.testing.assert_array_equal(restored.describe(place), expected)
    with pytest.raises(ValueError):
        ISCAT(model=str(path), columns=90)  # a trained network's sizes are fixed
