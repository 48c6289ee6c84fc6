"""The shared machinery of the learned recognizers (model files, pair mining, losses, NetVLAD,
`map train`) and each learned method end to end: trained by `map train` on a simulated orchard,
then used by `map build`, stored in its map database and used again by `map relocalize`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import ahead, run_map, run_maps

torch = pytest.importorskip("torch")

LEARNED = ["triloc-netvlad", "iscat", "sci-dictionary"]


# -- model files -----------------------------------------------------------------------------

def test_model_file_round_trip_and_foreign_files(tmp_path: Path) -> None:
    from descriptors.learned.model_file import ModelData, load_model, save_model
    from slam.errors import InputError

    weights = {"a.weight": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(4, np.float32)}
    path, sidecar = save_model(tmp_path / "m.safetensors", ModelData("toy", {"width": 3}, weights, {"epochs": 2}))
    assert sidecar == tmp_path / "m.json" and json.loads(sidecar.read_text())["hyper"] == {"width": 3}
    loaded = load_model(path)
    assert loaded.method == "toy" and loaded.hyper == {"width": 3} and loaded.training == {"epochs": 2}
    assert all(np.array_equal(loaded.weights[k], weights[k]) for k in weights)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]  # no temp files left

    from safetensors.numpy import save_file

    save_file({"x": np.zeros(2, np.float32)}, str(tmp_path / "other.safetensors"))
    (tmp_path / "text.safetensors").write_text("not a model")
    for bad in ("other.safetensors", "text.safetensors", "missing.safetensors"):
        with pytest.raises(InputError):
            load_model(tmp_path / bad)


# -- augmentation ------------------------------------------------------------------------------

def test_an_augmented_place_is_the_place_turned_partly_hidden_and_seen_from_aside() -> None:
    from pipelines.train import AUGMENT_MAX_WEDGE_RAD, AUGMENT_SHIFT_M, augmented_place
    from slam.types import Place

    rng = np.random.default_rng(3)
    points = rng.uniform(-20, 20, size=(4000, 3))
    place = Place(7, 123, points, np.arange(4000, dtype=np.float32), [5])
    for trial in range(20):
        copy, offset = augmented_place(place, np.random.default_rng(trial))
        assert copy.keyframe_id == 7 and copy.stamp_ns == 123 and copy.scan_indices == [5]
        assert 0 <= np.linalg.norm(offset) <= AUGMENT_SHIFT_M and offset[2] == 0
        # Intensity follows its points: it names which points were kept.
        kept = points[copy.intensity.astype(int)]
        assert len(kept) >= len(points) * (1 - AUGMENT_MAX_WEDGE_RAD / (2 * np.pi)) - 100
        # What is left is the original seen from the offset, turned about z: a rigid motion.
        moved = kept - offset
        rotation, *_ = np.linalg.lstsq(moved, copy.points, rcond=None)
        assert np.allclose(moved @ rotation, copy.points, atol=1e-9)
        assert np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-9) and np.isclose(rotation[2, 2], 1.0)
        # The hidden points are one wedge of azimuth seen from the original keyframe.
        hidden = np.setdiff1d(np.arange(4000), copy.intensity.astype(int))
        azimuth = np.sort(np.arctan2(points[hidden, 1], points[hidden, 0]))
        if len(hidden) > 1:
            gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 2 * np.pi]))
            assert 2 * np.pi - gaps.max() <= AUGMENT_MAX_WEDGE_RAD + 1e-9


# -- pairs, losses, NetVLAD ----------------------------------------------------------------------

def test_pairs_follow_the_distance_rule_and_skip_consecutive_places() -> None:
    from descriptors.learned.training import TrainingSet, TrainingSettings, pair_table

    # Two passes along a line, 1 m apart per place, the second 100 s later and 0.3 m aside.
    x = np.arange(10.0)
    positions = np.concatenate([np.stack([x, 0 * x, 0 * x], 1), np.stack([x, 0 * x + 0.3, 0 * x], 1)])
    stamps = np.concatenate([x, x + 100]) * 1e9
    data = TrainingSet(np.zeros((20, 1), np.float32), positions, np.zeros(20, int), stamps.astype(np.int64))
    table = pair_table(data, TrainingSettings(min_positive_gap_s=10))
    for i in range(20):
        positives = table.positives[i]
        assert len(positives) > 0
        assert all(np.linalg.norm(positions[j] - positions[i]) <= 1.5 for j in positives)
        assert all(abs(stamps[j] - stamps[i]) >= 10e9 for j in positives)  # revisits only
        negatives = table.sample_negatives(i, 50, 20, np.random.default_rng(i))
        assert all(np.linalg.norm(positions[j] - positions[i]) >= 3.0 for j in negatives)


def test_lazy_triplet_loss_uses_the_best_positive_and_the_worst_negative() -> None:
    from descriptors.learned.training import triplet_loss

    anchor = torch.zeros(1, 2)
    positives = torch.tensor([[[1.0, 0.0], [0.1, 0.0]]])  # squared distances 1, 0.01
    negatives = torch.tensor([[[0.5, 0.0], [3.0, 0.0]]])  # squared distances 0.25, 9
    lazy = triplet_loss(anchor, positives, negatives, margin=0.5, lazy=True)
    assert float(lazy) == pytest.approx(0.5 + 0.01 - 0.25)
    plain = triplet_loss(anchor, positives, negatives, margin=0.5)
    assert float(plain) == pytest.approx(np.mean([0.5 + 1 - 0.25, 0, 0.5 + 0.01 - 0.25, 0]))


def test_netvlad_is_orderless_unit_length_and_starts_from_kmeans() -> None:
    from descriptors.learned.netvlad import NetVLAD

    torch.manual_seed(0)
    layer = NetVLAD(clusters=4, dim=8)
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(4, 8)) * 5
    samples = np.concatenate([c + rng.normal(size=(200, 8)) * 0.1 for c in centres]).astype(np.float32)
    layer.initialize(samples, seed=0)
    unit = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    learned = layer.centres.detach().numpy()
    assert np.abs(unit @ learned.T).max(axis=1).min() > 0.99  # every true centre found
    features = torch.randn(2, 8, 30)
    out = layer(features)
    assert out.shape == (2, 32) and torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)
    shuffled = features[:, :, torch.randperm(30)]
    assert torch.allclose(layer(shuffled), out, atol=1e-5)


# -- the commands ----------------------------------------------------------------------------------

@pytest.mark.slow
def test_map_train_and_build_refuse_bad_requests(short_revisit_sim: Path, tmp_path: Path) -> None:
    sim = short_revisit_sim
    bag, poses = str(sim / "bag"), str(sim / "ground_truth.tum")
    cases = [
        (["train", "scan-context", "--bag", bag, "--poses", poses, "--out", str(tmp_path / "m.safetensors")],
         "not a learned recognizer"),
        (["train", "triloc-netvlad", "--bag", bag, "--bag", bag, "--poses", poses, "--out", str(tmp_path / "m.safetensors")],
         "2 --bag but 1 --poses"),
        (["train", "triloc-netvlad", "--bag", bag, "--poses", poses, "--out", str(tmp_path / "m.pt")], ".safetensors"),
        (["train", "triloc-netvlad:no_such_option=1", "--bag", bag, "--poses", poses, "--out", str(tmp_path / "m.safetensors")],
         "no_such_option"),
        (["build", bag, "--recognizer", "iscat", "--model", str(tmp_path / "none.safetensors"), "--out", str(tmp_path / "b")],
         "no such model file"),
    ]
    results = run_maps(*[args for args, _ in cases])  # side by side: each is refused before it writes anything
    for (args, message), result in zip(cases, results):
        assert result.returncode == 2, (args, result.stderr)
        assert message in result.stderr and "Traceback" not in result.stderr, (args, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not (tmp_path / "b").exists() and not (tmp_path / "m.safetensors").exists()


def test_without_a_shipped_model_a_learned_recognizer_names_map_train(monkeypatch, tmp_path: Path) -> None:
    import descriptors.learned.base as base
    from descriptors import recognizer_class

    monkeypatch.setattr(base, "SHIPPED_MODELS", tmp_path)  # an install whose models are missing
    for name in LEARNED:
        with pytest.raises(ValueError, match=f"map train {name}"):
            recognizer_class(name)()


def _train(name: str, sim: Path, out: Path) -> list[str]:
    return ["train", f"{name}:steps_per_epoch=3", "--bag", str(sim / "bag"), "--poses", str(sim / "ground_truth.tum"),
            "--config", "orchard", "--epochs", "1", "--seed", "1", "--out", str(out), "--quiet"]


@ahead("short_revisit_sim")
def trainings(folder: Path, short_revisit_sim: Path) -> dict[str, Path]:
    """Each learned method trained briefly by `map train` on a small simulated orchard whose
    route comes back (conftest.py), and TriLoc-NetVLAD a second time by the same command
    ("again"), the trainings side by side."""
    models = {name: folder / f"{name}.safetensors" for name in LEARNED}
    models["again"] = folder / "again.safetensors"
    commands = [_train(name, short_revisit_sim, out) for name, out in models.items() if name != "again"]
    commands.append(_train("triloc-netvlad", short_revisit_sim, models["again"]))
    for result in run_maps(*commands):
        assert result.returncode == 0, result.stderr
    return models


@pytest.fixture(scope="module")
def trained(trainings: dict[str, Path]) -> dict[str, Path]:
    return {name: trainings[name] for name in LEARNED}


@ahead("short_revisit_sim", "trainings")
def learned_maps(folder: Path, short_revisit_sim: Path, trainings: dict[str, Path]) -> dict[str, tuple[Path, Path]]:
    """Each learned method's `map build --gt` of the session it was trained on (its return
    leg: loops for the network to propose), then `map relocalize` of the bag's first 60 scans
    in it: {name: (build, relocalized)}."""
    sim = short_revisit_sim
    outs = {name: (folder / f"{name}-build", folder / f"{name}-reloc") for name in LEARNED}
    builds = run_maps(*[
        ["build", str(sim / "bag"), "--config", "orchard", "--recognizer", name, "--model", str(trainings[name]),
         "--gt", str(sim / "ground_truth.tum"), "--out", str(build), "--quiet", "--no-report"]
        for name, (build, _) in outs.items()
    ], ["build", str(sim / "bag"), "--config", "orchard", "--recognizer", "triloc-netvlad", "--out",
        str(folder / "shipped-build"), "--quiet", "--no-report"])
    for result in builds:
        assert result.returncode == 0, result.stderr
    relocalizations = run_maps(*[
        ["relocalize", str(build / "map.db"), str(sim / "bag"), "--out", str(reloc), "--quiet", "--no-report",
         "--stop", "60"]
        for build, reloc in outs.values()
    ])
    for result in relocalizations:
        assert result.returncode == 0, result.stderr
    return outs


@pytest.mark.slow
@pytest.mark.parametrize("name", LEARNED)
def test_map_train_writes_weights_and_a_record(trained: dict[str, Path], name: str) -> None:
    from descriptors import make_recognizer
    from descriptors.learned.model_file import load_model

    record = json.loads(trained[name].with_suffix(".json").read_text())
    assert record["method"] == name and record["training"]["places"] > 20
    assert record["training"]["settings"]["seed"] == 1 and len(record["training"]["epoch_losses"]) == 1
    model = load_model(trained[name])
    assert model.method == name and model.weights
    recognizer = make_recognizer(name, {"model": str(trained[name])})
    again = make_recognizer(name, recognizer.state())  # what a map database restores
    rng = np.random.default_rng(0)
    from slam.types import Place

    place = Place(0, 0, rng.uniform(-15, 15, (4000, 3)) * [1, 1, 0.2], rng.uniform(0, 100, 4000))
    assert np.array_equal(recognizer.describe(place), again.describe(place))


@pytest.mark.slow
@pytest.mark.parametrize("name", LEARNED)
def test_a_learned_recognizer_maps_and_relocalizes(learned_maps, name: str) -> None:
    out, relocalized = learned_maps[name]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["keyframes"] > 20 and summary["ground_truth"]["false_loops"] == 0
    # Never worse than odometry alone, whatever a briefly trained network proposes.
    assert summary["ground_truth"]["optimized_ate_rmse_m"] <= summary["ground_truth"]["odometry_ate_rmse_m"] + 0.02
    info = run_map("db", "info", str(out / "map.db"))
    assert info.returncode == 0 and name in info.stdout, info.stderr
    assert (relocalized / "summary.json").is_file()


@pytest.mark.slow
def test_map_build_without_a_model_uses_the_shipped_one(learned_maps) -> None:
    from descriptors import from_state
    from descriptors.learned.base import shipped_model
    from descriptors.learned.model_file import load_model
    from slam.database import open_database

    out = learned_maps["triloc-netvlad"][0].parent / "shipped-build"
    recognizer = open_database(out / "map.db").recognizers["triloc-netvlad"].recognizer(from_state)
    shipped = load_model(shipped_model("triloc-netvlad"))
    assert recognizer.training == shipped.training  # the map database carries the shipped weights
    # (a BatchNorm's step count is a 0-d tensor in the network and a 1-element array in a file)
    assert all(np.array_equal(np.ravel(value), np.ravel(shipped.weights[key])) for key, value in recognizer.weights().items())


@pytest.mark.slow
def test_map_train_is_deterministic_with_its_seed(trainings: dict[str, Path]) -> None:
    """The same command again gives the same file, byte for byte (weights and header)."""
    assert trainings["again"].read_bytes() == trainings["triloc-netvlad"].read_bytes()
