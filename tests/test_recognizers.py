"""The recognizers (Scan Context single/multi, MSCD, cylindrical Gabor) on real KITTI scans and
simulated orchard places: the invariances each method claims, same place closer than a
distant one, parameter round trips, the SSIM layer selection on a constructed case, the
sequence matching, the IVF index, and `map build --recognizer ...` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import REVISIT_SCANS, ahead, revisit_build

from descriptors import from_state, make_recognizer, recognizer_names
from descriptors.layer_selection import read_layers_file, select_effective_layers, write_layers_file
from slam.retrieval import KeyIndex
from slam.sequences import BACKWARD, FORWARD, compare_sequences, sequence_key
from slam.errors import InputError
from slam.geometry import transform_points, yaw_rotation
from slam.types import Place

ALL = ["scan-context", "scan-context-multi", "mscd", "mscd-multi", "mscd-single", "cylindrical-gabor"]


def _place(points: np.ndarray, keyframe_id: int = 0) -> Place:
    return Place(keyframe_id=keyframe_id, stamp_ns=0, points=points)


def _kitti(real_data: Path, name: str) -> np.ndarray:
    raw = np.fromfile(real_data / "kitti00_frames" / name, dtype=np.float32)
    return raw.reshape(-1, 4)[:, :3].astype(np.float64)


def _yaw_error(a: float, b: float) -> float:
    return abs(float(np.angle(np.exp(1j * (a - b)))))


# -- registry and parameters -----------------------------------------------------------------
def test_registry_has_the_methods_and_their_variants() -> None:
    assert set(ALL) <= set(recognizer_names())
    assert make_recognizer("mscd").variant == "effective" and make_recognizer("mscd").layers == [1, 2, 3]
    assert make_recognizer("mscd-multi").variant == "multi"
    assert make_recognizer("scan-context").variant == "single"
    with pytest.raises(TypeError):
        make_recognizer("mscd", {"no_such_option": 1})
    with pytest.raises(ValueError, match="layers"):
        make_recognizer("mscd", {"layers": [9]})
    with pytest.raises(ValueError, match="variant"):
        make_recognizer("mscd", {"variant": "all"})


@pytest.mark.parametrize("name", ALL)
def test_state_round_trip_gives_identical_descriptors(name: str, kitti_scan: np.ndarray) -> None:
    options = {"layers": [0, 2, 5]} if name == "mscd" else {}
    recognizer = make_recognizer(name, options)
    state = json.loads(json.dumps(recognizer.state()))  # what a database stores: JSON values
    rebuilt = from_state(name, state)
    assert rebuilt.state() == recognizer.state()
    place = _place(kitti_scan)
    assert np.array_equal(rebuilt.describe(place), recognizer.describe(place))


@pytest.mark.parametrize("name", ["scan-context", "mscd", "cylindrical-gabor"])
def test_a_state_from_before_levelling_rebuilds_unlevelled(name: str, kitti_scan: np.ndarray) -> None:
    """A map.db written before places were levelled stored no ``level``: its recognizer must
    describe queries as it described the map's places, unlevelled."""
    state = json.loads(json.dumps(make_recognizer(name).state()))
    state.pop("level")
    old = from_state(name, state)
    assert old.level is False
    place = _place(kitti_scan)
    assert np.array_equal(old.describe(place), make_recognizer(name, {"level": False}).describe(place))


def test_layers_file_round_trip(tmp_path: Path) -> None:
    (tmp_path / "bad.yaml").write_text("layers: [a]\n")
    with pytest.raises(InputError, match="layers"):
        read_layers_file(tmp_path / "bad.yaml")
    (tmp_path / "layers.yaml").write_text("layers: [3, 1, 2]\n")
    assert make_recognizer("mscd", {"layers_file": str(tmp_path / "layers.yaml")}).layers == [1, 2, 3]


# -- real clouds ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["scan-context-multi", "mscd", "mscd-multi"])
@pytest.mark.parametrize("yaw_deg", [37.0, 90.0, -150.0])
def test_column_shift_recovers_the_yaw_of_a_rotated_real_scan(kitti_scan: np.ndarray, name: str,
                                                               yaw_deg: float) -> None:
    recognizer = make_recognizer(name)
    yaw = np.radians(yaw_deg)
    query = recognizer.describe(_place(transform_points(np.linalg.inv(yaw_rotation(yaw)), kitti_scan)))
    unrelated = recognizer.compare(query, recognizer.describe(_place(kitti_scan + [30.0, 0, 0])))[0]
    distance, estimated = recognizer.compare(query, recognizer.describe(_place(kitti_scan)))
    assert distance < 0.5 * unrelated
    assert _yaw_error(estimated, yaw) <= 2 * np.pi / recognizer.sectors


def test_cylindrical_gabor_pca_matches_an_opposite_viewpoint(kitti_scan: np.ndarray, real_data: Path) -> None:
    """The same cloud turned by pi (a revisit driven the other way), 0.3 m aside: with PCA the
    descriptors agree and the yaw comes out near pi; without PCA the image is half a turn off.
    An unrelated real place (KITTI frame 198, ~100 m away) gives the scale of "different"."""
    turned = transform_points(np.linalg.inv(yaw_rotation(np.pi)), kitti_scan) + [0.3, 0.2, 0.0]
    with_pca = make_recognizer("cylindrical-gabor")
    without = make_recognizer("cylindrical-gabor", {"pca": False})
    other = _place(_kitti(real_data, "pairs/000198.bin"))
    d_pca, yaw = with_pca.compare(with_pca.describe(_place(turned)), with_pca.describe(_place(kitti_scan)))
    d_plain, _ = without.compare(without.describe(_place(turned)), without.describe(_place(kitti_scan)))
    d_other, _ = with_pca.compare(with_pca.describe(other), with_pca.describe(_place(kitti_scan)))
    assert d_pca < 0.25 * d_plain and d_pca < 0.5 * d_other
    assert _yaw_error(yaw, np.pi) < np.radians(5)


@pytest.mark.parametrize("name", ALL)
def test_same_real_place_scores_closer_than_a_distant_one(real_data: Path, name: str) -> None:
    recognizer = make_recognizer(name)
    first = recognizer.describe(_place(_kitti(real_data, "consecutive/000000.bin")))
    next_scan = recognizer.describe(_place(_kitti(real_data, "consecutive/000005.bin")))
    far_away = recognizer.describe(_place(_kitti(real_data, "pairs/000198.bin")))
    assert recognizer.compare(first, next_scan)[0] < recognizer.compare(first, far_away)[0]


# -- simulated orchard places ---------------------------------------------------------------
def _simulated_place(simulation, centre_xy: np.ndarray, half_window: float = 5.0) -> np.ndarray:
    """Scans whose sensor is within ``half_window`` of ``centre_xy`` (along its aisle), merged in
    the frame of the scan nearest to it: a place centred on that spot."""
    poses = simulation.world_poses
    offset = poses[:, :2, 3] - centre_xy
    in_aisle = (np.abs(offset[:, 0]) < 1.0) & (np.abs(offset[:, 1]) < half_window)
    indices = np.flatnonzero(in_aisle)
    anchor = indices[np.argmin(np.linalg.norm(offset[indices], axis=1))]
    # The first pass only (a session revisits each aisle), every 3rd scan.
    indices = indices[np.abs(indices - anchor) < 10 * half_window][::3]
    frame = np.linalg.inv(poses[anchor])
    clouds = [transform_points(frame @ poses[i], simulation.scan(i).points) for i in indices]
    return np.concatenate(clouds)


@pytest.fixture(scope="module")
def orchard_places() -> dict[str, np.ndarray]:
    """One spot of an orchard aisle seen in summer driving one way and in spring driving the other
    way 0.35 m aside (as in the cross-season evaluation), and a spot 10 m further on in spring."""
    from slam.simulator import Simulation, SimulationConfig

    layout = {"rows": 2, "row_length": 20.0, "cruises": 1, "max_speed": 2.0}
    summer = Simulation(SimulationConfig.from_options("orchard", seed=4, season="summer", **layout))
    spring = Simulation(SimulationConfig.from_options(
        "orchard", seed=4, season="spring", reverse=True, route_offset=(0.0, 0.35), **layout
    ))
    # A spot in the first aisle (rows run along +y from 0 to 20 m), and one 9 m further on.
    xy = summer.world_poses[: summer.n_scans // 2, :2, 3]
    aisle_x = float(np.median(xy[(xy[:, 1] > 2.0) & (xy[:, 1] < 18.0), 0]))
    return {
        "summer": _simulated_place(summer, np.array([aisle_x, 7.0])),
        "spring": _simulated_place(spring, np.array([aisle_x, 7.0])),
        "spring_far": _simulated_place(spring, np.array([aisle_x, 16.0])),
    }


@pytest.mark.parametrize("name", ALL)
def test_same_simulated_place_across_seasons_and_directions_is_closer(orchard_places, name: str) -> None:
    recognizer = make_recognizer(name)
    summer, spring, far = (recognizer.describe(_place(orchard_places[k])) for k in ("summer", "spring", "spring_far"))
    same, yaw = recognizer.compare(spring, summer)
    assert same < recognizer.compare(far, summer)[0]
    if yaw is not None:  # the spring drive faces the other way
        assert _yaw_error(yaw, np.pi) < np.radians(20)


# -- the methods' definitions on constructed clouds -----------------------------------------
def test_mscd_bin_is_occupied_above_the_point_threshold_with_its_mean_height() -> None:
    mscd = make_recognizer("mscd-multi", {"rings": 4, "sectors": 8, "max_radius": 8.0, "n_layers": 4,
                                           "height_range": [0.0, 4.0]})
    rng = np.random.default_rng(0)
    # 11 points in ring 1, sector 0 (azimuth just above -pi), layer 1 (z in [1, 2)): occupied;
    # 10 points in ring 2, layer 2: not (the paper's "more than 10").
    dense = np.column_stack([-3.0 * np.ones(11), -0.01 * np.ones(11), rng.uniform(1.2, 1.8, 11)])
    sparse = np.column_stack([-5.0 * np.ones(10), -0.01 * np.ones(10), rng.uniform(2.2, 2.8, 10)])
    stack = mscd.describe(_place(np.vstack([dense, sparse])))
    assert stack.shape == (4, 4, 8)
    assert stack[1, 1, 0] == pytest.approx(dense[:, 2].mean())
    assert np.count_nonzero(stack) == 1


def test_cylindrical_image_of_a_smooth_wall_is_bright_and_empty_elsewhere() -> None:
    """Points on a vertical cylinder of radius 6 round the origin: neighbouring voxels hold
    nearly collinear points (small angle -> bright pixels), a jagged wall (random radius per
    point) gives darker ones; above and below the wall, nothing."""
    gabor = make_recognizer("cylindrical-gabor", {"binarize": False, "pca": False, "origin": "sensor"})
    azimuth, z = np.meshgrid(np.linspace(-np.pi, np.pi, 1440, endpoint=False), np.linspace(-2.0, 2.0, 200))
    radius = np.full(azimuth.size, 6.0)
    wall = np.column_stack([radius * np.cos(azimuth.ravel()), radius * np.sin(azimuth.ravel()), z.ravel()])
    radius = np.random.default_rng(0).uniform(4.0, 8.0, azimuth.size)
    jagged = np.column_stack([radius * np.cos(azimuth.ravel()), radius * np.sin(azimuth.ravel()), z.ravel()])
    image = gabor.image(wall)
    rows = np.flatnonzero(image.any(axis=1))
    inner = image[rows[1]: rows[-1]]
    rough = gabor.image(jagged)[rows[1]: rows[-1]]
    assert np.median(inner) > 220 and np.median(inner) > np.median(rough) + 40
    low, high = (np.arctan(np.array([-2.0, 2.0]) / gabor.height_scale) + np.pi / 2) / np.pi * gabor.rows
    assert rows[0] >= int(low) and rows[-1] <= int(high) + 1
    binary = make_recognizer("cylindrical-gabor", {"pca": False, "origin": "sensor"}).image(wall)
    assert set(np.unique(binary)) == {0.0, 255.0}
    assert make_recognizer("cylindrical-gabor").describe(_place(wall)).shape == (4 * 4 * 16 + 1,)


# -- effective-layer selection ----------------------------------------------------------------
def test_layer_selection_keeps_the_layers_that_tell_places_apart() -> None:
    """8 layers: 0-1 pure noise, 2-3 a pattern that changes with position, 4-7 empty (above
    the trees). Two passes along a 60 m line, 0.3 m apart."""
    rng = np.random.default_rng(1)
    from scipy.ndimage import gaussian_filter

    field = gaussian_filter(rng.random((600, 60)), sigma=(3, 2), mode="wrap")
    field = (field - field.min()) / (field.max() - field.min())
    along = np.concatenate([np.arange(0, 60, 0.5), np.arange(0, 60, 0.5)[::-1] + 0.1])
    positions = np.column_stack([along, np.r_[np.zeros(120), 0.3 * np.ones(120)]])
    stacks = []
    for x in along:
        stack = np.zeros((8, 20, 60))
        stack[:2] = rng.random((2, 20, 60))
        start = int(round(x * 3))
        stack[2] = field[start: start + 20]
        stack[3] = field[start + 300: start + 320] * 0.8
        stack[2:4] += 0.05 * rng.random((2, 20, 60))
        stacks.append(stack)
    selection = select_effective_layers(stacks, positions, triplets=400, min_index_gap=20, seed=0)
    assert selection.layers == [2, 3]
    assert np.all(selection.strong_share[2:4] > 0.7) and np.all(selection.negative_share[2:4] < 0.2)
    assert np.all(selection.negative_share[:2] > 0.4) and np.all(np.abs(selection.mean_difference[:2]) < 0.05)
    assert np.all(selection.strong_share[4:] == 0)  # empty layers: SSIM 1 for both, no vote
    assert selection.histogram.sum(axis=1).tolist() == [selection.triplets] * 8


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_layer_ssim_is_scikit_image_s_ssim_of_each_layer(dtype) -> None:
    """The stacked SSIM of the layer selection gives scikit-image's `structural_similarity`
    of each layer pair, to the bit, empty layers included."""
    from skimage.metrics import structural_similarity

    from descriptors.layer_selection import _best_column_shift, layer_ssim_differences

    rng = np.random.default_rng(4)
    stacks = [np.where(rng.random((5, 9, 16)) < 0.3, 0, rng.uniform(0, 6, (5, 9, 16))).astype(dtype) for _ in range(7)]
    stacks[2][3:] = 0
    triplets = rng.integers(0, 7, (70, 3))  # more than one batch
    data_range = max(float(s.max()) for s in stacks)
    expected = np.zeros((len(triplets), 5))
    for row, (q, p, n) in enumerate(triplets):
        ssim = [[structural_similarity(stacks[q][layer], np.roll(stacks[o], _best_column_shift(stacks[q], stacks[o]), -1)[layer],
                                       data_range=data_range) for layer in range(5)] for o in (p, n)]
        expected[row] = np.subtract(*ssim)
    assert np.array_equal(layer_ssim_differences(stacks, triplets), expected)
    with pytest.raises(ValueError, match="window"):
        layer_ssim_differences([s[:, :5] for s in stacks], triplets)


def test_layer_selection_writes_a_file_mscd_reads(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    stacks = [rng.random((4, 8, 12)) for _ in range(6)]
    positions = np.array([[0, 0], [1, 0], [10, 0], [11, 0], [20, 0], [21, 0]], dtype=float)
    selection = select_effective_layers(stacks, positions, triplets=50)
    write_layers_file(tmp_path / "layers.yaml", selection, extra={"recognizer": "mscd"})
    assert read_layers_file(tmp_path / "layers.yaml") == selection.layers
    with pytest.raises(InputError, match="no triplet"):
        select_effective_layers(stacks, positions * 100, triplets=10)


# -- sequences and retrieval -----------------------------------------------------------------
def test_sequence_matching_finds_an_opposite_direction_run() -> None:
    gabor = make_recognizer("cylindrical-gabor", {"sequence_length": 2, "sequence_stride": 2, "pca": False})
    rng = np.random.default_rng(3)
    database = [np.append(v / np.linalg.norm(v), 0.0) for v in rng.random((12, gabor.feature_size))]
    # The query session drives the database's route backwards, with small differences.
    queries = [np.append(d[:-1] + 0.01 * rng.random(gabor.feature_size), 0.0) for d in database[::-1]]
    distance, _, direction = compare_sequences(gabor, queries, 6, database, 5)
    assert direction == BACKWARD and distance < 0.15
    wrong, _, _ = compare_sequences(gabor, queries, 6, database, 3)
    assert wrong > 3 * distance
    assert compare_sequences(gabor, queries, 1, database, 10)[2] == FORWARD  # too early: places alone
    assert sequence_key(gabor, database, 3, FORWARD) is None
    assert sequence_key(gabor, database, 3, BACKWARD).shape == (3 * gabor.feature_size,)


def test_key_index_switches_to_ivf_and_still_finds_the_nearest() -> None:
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(40, 16))
    keys = (centres[rng.integers(40, size=2500)] + 0.05 * rng.normal(size=(2500, 16))).astype(np.float32)
    ivf, exact = KeyIndex(16, ivf_min_keys=1000), KeyIndex(16, ivf_min_keys=10**6)
    for item, key in enumerate(keys):
        ivf.add(item + 5, key)
        exact.add(item + 5, key)
    assert ivf.kind == "ivf" and exact.kind == "exact" and len(ivf) == 2500
    queries = keys[:100] + 0.01
    agree = np.mean([ivf.search(q, 1)[0][0] == exact.search(q, 1)[0][0] for q in queries])
    assert agree >= 0.95
    assert ivf.search(keys[7], 1)[0][0] == 12


# -- map build end to end ------------------------------------------------------------------
@ahead("orchard_sim")
def gabor_orchard_build(folder: Path, orchard_sim: Path) -> Path:
    """The revisit build (conftest.py) with cylindrical Gabor."""
    return revisit_build(orchard_sim, folder / "out", "cylindrical-gabor")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mscd", "cylindrical-gabor"])
def test_map_build_runs_with_the_recognizer(mscd_orchard_build: Path, gabor_orchard_build: Path, name: str) -> None:
    """Both on the first REVISIT_SCANS of the shared orchard (conftest.py): a cruise through
    both aisles and 20 m of the second, revisiting the first aisle 0.3 m aside. The MSCD build
    is the one test_recognition_defaults reads too."""
    out = {"mscd": mscd_orchard_build, "cylindrical-gabor": gabor_orchard_build}[name]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["recognizer"] == name and summary["scans"] == REVISIT_SCANS
    assert summary["keyframes"] > 20 and summary["stage_seconds"]["recognition"] > 0
    assert summary["accepted_loops"] >= 1 and summary["ground_truth"]["false_loops"] == 0
    header = (out / "loops.csv").read_text().splitlines()[0]
    assert header.startswith("query_id,match_id")
