"""Scan Context on real clouds: yaw invariance of the column shift, place discrimination."""

from __future__ import annotations

import numpy as np
import pytest

from descriptors import make_recognizer, recognizer_names
from slam.retrieval import KeyIndex
from slam.geometry import transform_points, yaw_rotation
from slam.types import Place


def _place(points: np.ndarray, keyframe_id: int = 0) -> Place:
    return Place(keyframe_id=keyframe_id, stamp_ns=0, points=points)


def test_registry_lists_scan_context_and_rejects_unknown() -> None:
    assert "scan-context" in recognizer_names()
    with pytest.raises(KeyError, match="unknown recognizer"):
        make_recognizer("no-such-method")


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, 90.0, -150.0])
def test_column_shift_recovers_yaw_of_a_rotated_real_scan(kitti_scan: np.ndarray, yaw_deg: float) -> None:
    sc = make_recognizer("scan-context")
    yaw = np.radians(yaw_deg)
    # The query sensor is the candidate's sensor turned by -yaw, so the yaw that turns the
    # query frame into the candidate frame is +yaw.
    query = transform_points(np.linalg.inv(yaw_rotation(yaw)), kitti_scan)
    distance, estimated = sc.compare(sc.describe(_place(query)), sc.describe(_place(kitti_scan)))
    assert distance < 0.12  # off-grid yaws leave some sector discretisation
    sector = 2 * np.pi / sc.sectors
    assert abs(np.angle(np.exp(1j * (estimated - yaw)))) <= sector


def test_same_place_scores_closer_than_a_distant_one(real_data) -> None:
    def load(name: str) -> np.ndarray:
        raw = np.fromfile(real_data / "kitti00_frames" / name, dtype=np.float32)
        return raw.reshape(-1, 4)[:, :3].astype(np.float64)

    sc = make_recognizer("scan-context")
    first = sc.describe(_place(load("consecutive/000000.bin")))
    next_scan = sc.describe(_place(load("consecutive/000005.bin")))
    far_away = sc.describe(_place(load("pairs/000198.bin")))
    assert sc.compare(first, next_scan)[0] < sc.compare(first, far_away)[0]


def test_ring_key_index_returns_the_nearest_ids(kitti_scan: np.ndarray) -> None:
    sc = make_recognizer("scan-context")
    index = KeyIndex(sc.rings)
    descriptors = {}
    for item_id, shift in enumerate([0.0, 5.0, 40.0]):
        moved = kitti_scan + np.array([shift, 0.0, 0.0])
        descriptors[item_id] = sc.describe(_place(moved))
        index.add(item_id + 100, sc.retrieval_key(descriptors[item_id]))
    hits = index.search(sc.retrieval_key(descriptors[0]), k=2)
    assert hits[0][0] == 100 and hits[0][1] == pytest.approx(0.0, abs=1e-6)
    assert len(hits) == 2
