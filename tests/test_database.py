"""The map database: round trip, integrity checks, versions, and what `map build` writes."""

from __future__ import annotations

import hashlib
import io
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import run_map

from descriptors import from_state, make_recognizer
from slam.config import load_config
from slam.database import database_from_keyframes, open_database, write_database
from slam.errors import InputError
from slam.geometry import transform_points, voxel_downsample, yaw_rotation
from slam.types import Keyframe, LoopEdge, Place, SourceInfo


@pytest.fixture(scope="module")
def keyframes(kitti_scan: np.ndarray) -> list[Keyframe]:
    """Four keyframes whose places are the real KITTI scan seen from four poses."""
    recognizer = make_recognizer("scan-context")
    rng = np.random.default_rng(4)
    frames = []
    for k in range(4):
        pose = yaw_rotation(0.4 * k)
        pose[:3, 3] = [2.0 * k, 0.5 * k, 0.02 * k]
        points = transform_points(np.linalg.inv(pose), kitti_scan)
        place = Place(k, 1_700_000_000_000_000_000 + k * 10**8, points, rng.uniform(0, 255, len(points)), [10 * k])
        frame = Keyframe(k, 10 * k, place.stamp_ns, pose, 2.0 * k, place)
        frame.descriptor = recognizer.describe(place)
        frames.append(frame)
    return frames


@pytest.fixture(scope="module")
def database_file(keyframes: list[Keyframe], tmp_path_factory: pytest.TempPathFactory) -> Path:
    config = load_config("default", {"database": {"recognizers": ["mscd"]}})
    loop = LoopEdge(3, 0, 0, 0, 0.1, 0.0, accepted=True, reason="accepted", fitness=0.8, rmse=0.1,
                    transform=np.linalg.inv(keyframes[0].pose) @ keyframes[3].pose, information=np.eye(6) * 3)
    info = SourceInfo(path="/data/kitti.bag", kind="rosbag2-mcap", topic="/points", fields=["x", "y", "z", "intensity"])
    recognizers = [("scan-context", make_recognizer("scan-context")), ("mscd", make_recognizer("mscd"))]
    poses = np.stack([kf.pose for kf in keyframes])
    database = database_from_keyframes(keyframes, poses, [loop], config, info, recognizers, scans=40)
    path = tmp_path_factory.mktemp("db") / "map.db"
    write_database(path, database)
    return path


def test_round_trip_keeps_poses_descriptors_places_and_parameters(
    database_file: Path, keyframes: list[Keyframe]
) -> None:
    database = open_database(database_file)
    assert len(database) == 4 and database.default_recognizer == "scan-context"
    assert np.array_equal(database.poses, np.stack([kf.pose for kf in keyframes]))
    assert np.array_equal(database.stamps_ns, [kf.stamp_ns for kf in keyframes])
    assert np.array_equal(database.scan_indices, [0, 10, 20, 30])
    assert np.array_equal(database.recognizers["scan-context"].descriptors, np.stack([kf.descriptor for kf in keyframes]))
    assert database.recognizers["scan-context"].state == make_recognizer("scan-context").state()
    # The extra recognizer describes the same places as a fresh one built from its state.
    mscd = database.recognizers["mscd"]
    rebuilt = mscd.recognizer(from_state)
    assert np.allclose(rebuilt.describe(keyframes[2].place), mscd.descriptors[2])
    # Places: voxelized at the stored voxel, every point within half a quantum of the original.
    voxel = database.place_voxel_size
    for k, keyframe in enumerate(keyframes):
        expected = voxel_downsample(keyframe.place.points, voxel)[0]
        stored = database.place(k)
        assert stored.shape == expected.shape
        assert np.abs(stored - expected).max() <= database.place_quantum / 2 + 1e-9
    assert database.place_intensity is not None and len(database.place_intensity) == len(database.place_points)
    # faiss: the stored index finds each keyframe's own key first.
    entry = database.recognizers["scan-context"]
    recognizer = entry.recognizer(from_state)
    assert np.array_equal(entry.keys, [recognizer.retrieval_key(d) for d in entry.descriptors])
    for k in range(4):
        assert entry.search_index().search(recognizer.retrieval_key(entry.descriptors[k]), 1)[0][0] == k
    assert database.loops.tolist() == [[0, 3]]
    assert database.session_info[0]["input"] == "/data/kitti.bag" and database.session_info[0]["scans"] == 40
    assert database.loop_config() == load_config("default", {"database": {"recognizers": ["mscd"]}})
    # Writing what was read gives the same content.
    again = database_file.parent / "again.db"
    write_database(again, database)
    reread = open_database(again)
    assert np.array_equal(reread.place_points, database.place_points)
    assert np.array_equal(reread.recognizers["mscd"].descriptors, mscd.descriptors)


def test_places_made_on_unreliable_odometry_are_kept_and_merge_closes_no_loop_on_them(
    database_file: Path, tmp_path: Path
) -> None:
    """map.db keeps which places the build made on unreliable odometry, and `map merge`
    verifies no candidate on them, as the session's own build did not; a database written
    before the flag has none."""
    from pipelines.merge import find_inter_session_loops, merge_databases
    from slam.health import UNSOUND_REASON

    sound = open_database(database_file)
    assert sound.unsound_places is None and not sound.unsound(0)
    flagged = open_database(database_file)
    flagged.unsound_places = np.array([False, True, True, True])
    flagged_file = tmp_path / "flagged.db"
    write_database(flagged_file, flagged)
    assert open_database(flagged_file).unsound_places.tolist() == [False, True, True, True]

    config = sound.loop_config().loops
    (as_is,) = find_inter_session_loops([sound, sound], "scan-context", config, [database_file, database_file])
    assert as_is.verified >= 3 and as_is.accepted >= 3  # the same places: each finds itself
    (kept_out,) = find_inter_session_loops([sound, open_database(flagged_file)], "scan-context", config,
                                           [database_file, flagged_file])
    assert kept_out.rejected.get(UNSOUND_REASON, 0) >= 3
    assert all(edge.query_id == 0 for edge in kept_out.loops)
    merged = merge_databases([sound, open_database(flagged_file)], [sound.poses, sound.poses], [])
    assert merged.unsound_places.tolist() == [False] * 4 + [False, True, True, True]


def test_places_written_a_place_at_a_time_are_the_bytes_of_the_whole(
    keyframes: list[Keyframe], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A build's map.db reads its places a place at a time as it writes them (they are on
    disk) and cuts every other place member into slices: the file is the one the whole
    arrays, written member by member in one piece, make."""
    import dataclasses

    from slam import database as db

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    info = SourceInfo(path="/data/kitti.bag", kind="rosbag2-mcap", topic="/points", fields=["x", "y", "z", "intensity"])
    poses = np.stack([kf.pose for kf in keyframes])
    streamed = database_from_keyframes(keyframes, poses, [], load_config("default"), info,
                                       [("scan-context", make_recognizer("scan-context"))], scans=40)
    assert isinstance(streamed.place_points, db.PlaceColumn) and isinstance(streamed.place_intensity, db.PlaceColumn)
    points, offsets, quantum, intensity = db.quantize_places([kf.place for kf in keyframes], streamed.place_voxel_size)
    assert np.array_equal(offsets, streamed.place_offsets) and quantum == streamed.place_quantum
    whole = dataclasses.replace(streamed, place_points=points, place_intensity=intensity)
    write_database(tmp_path / "streamed.db", streamed)
    monkeypatch.setattr(db, "_SLICE_BYTES", 1000)  # many slices of the whole arrays too
    write_database(tmp_path / "sliced.db", whole)

    def in_one_piece(archive, name, array, compression):
        data = db._npy_bytes(array)
        if compression == zipfile.ZIP_DEFLATED:
            db._write_member(archive, name, data)
        else:
            archive.writestr(db._member_info(name), data, compress_type=zipfile.ZIP_STORED)

    monkeypatch.setattr(db, "_write_array_in_slices", in_one_piece)
    write_database(tmp_path / "whole.db", whole)
    reference = (tmp_path / "whole.db").read_bytes()
    assert (tmp_path / "streamed.db").read_bytes() == reference == (tmp_path / "sliced.db").read_bytes()
    reread = open_database(tmp_path / "streamed.db")
    assert np.array_equal(reread.place_points, points) and np.array_equal(reread.place_intensity, intensity)


def _info_error(path: Path) -> str:
    result = run_map("db", "info", str(path))
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def test_db_info_prints_a_summary(database_file: Path) -> None:
    result = run_map("db", "info", str(database_file))
    assert result.returncode == 0, result.stderr
    assert "4 keyframes in 1 session(s), 1 loops" in result.stdout
    assert "recognizer scan-context (default): descriptor 20x60" in result.stdout
    assert "recognizer mscd" in result.stdout
    summary = json.loads(run_map("db", "info", str(database_file), "--json").stdout)
    assert summary["keyframes"] == 4 and summary["sha256"] == open_database(database_file).digest


def test_truncated_file_is_rejected(database_file: Path, tmp_path: Path) -> None:
    data = database_file.read_bytes()
    truncated = tmp_path / "truncated.db"
    truncated.write_bytes(data[: len(data) * 2 // 3])
    assert "damaged or truncated" in _info_error(truncated)
    with pytest.raises(InputError, match="damaged or truncated"):
        open_database(truncated)


@pytest.mark.parametrize("where", [0.1, 0.5, 0.97])
def test_one_changed_byte_is_rejected(database_file: Path, tmp_path: Path, where: float) -> None:
    data = bytearray(database_file.read_bytes())
    data[int(len(data) * where)] ^= 0x01
    tampered = tmp_path / "tampered.db"
    tampered.write_bytes(bytes(data))
    assert "damaged or was modified" in _info_error(tampered)


def test_other_files_are_not_databases(tmp_path: Path) -> None:
    text = tmp_path / "notes.db"
    text.write_text("hello\n")
    assert "not a loopmap map database" in _info_error(text)
    assert "not found" in _info_error(tmp_path / "missing.db")


def _rewrite(source: Path, target: Path, manifest_update: dict, trailer_version: int = 1,
             members: dict[str, bytes] | None = None) -> None:
    """Rewrite a database with a changed manifest (and ``members`` replaced) and a valid digest,
    following docs/database.md."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as new:
        for item in old.infolist():
            content = (members or {}).get(item.filename) or old.read(item.filename)
            if item.filename == "manifest.json":
                content = json.dumps({**json.loads(content), **manifest_update}).encode()
            new.writestr(item.filename, content)
        for name in set(members or {}) - set(old.namelist()):
            new.writestr(name, members[name])
        new.comment = f"loopmap-map-db/{trailer_version} sha256:".encode() + b"0" * 64
    data = buffer.getvalue()
    digest = hashlib.sha256(data[:-64]).hexdigest().encode()
    target.write_bytes(data[:-64] + digest)


def test_database_of_another_version_is_refused_clearly(database_file: Path, tmp_path: Path) -> None:
    # A well-formed file (valid digest) whose manifest says another loopmap wrote it.
    other = tmp_path / "other_version.db"
    _rewrite(database_file, other, {"software_version": "0.0.9"})
    message = _info_error(other)
    assert re.search(r"made by loopmap 0\.0\.9; this is loopmap \S+: rebuild", message), message
    # A future format version is named as such before anything else is read.
    future = tmp_path / "format2.db"
    _rewrite(database_file, future, {}, trailer_version=2)
    assert "uses map database format 2" in _info_error(future)
    # The rewritten files are otherwise valid: the same manifest opens.
    same = tmp_path / "same.db"
    _rewrite(database_file, same, {})
    assert len(open_database(same)) == 4


def test_an_array_whose_header_claims_terabytes_is_refused_before_it_is_allocated(
    database_file: Path, tmp_path: Path
) -> None:
    """A re-signed file whose .npy headers claim huge shapes (numpy allocates what a header
    claims) was a MemoryError traceback in the fuzz campaign; now one line naming the member."""
    claims = [("places/offsets.npy", "<i8", (2**40,)), ("keyframes/poses.npy", "<f8", (10**7, 10**7, 4)),
              ("keyframes/travel.npy", "<f8", (2**62, 2**62)), ("keyframes/stamps_ns.npy", "|O", (4,))]
    for number, (name, descr, shape) in enumerate(claims):
        member = io.BytesIO()
        np.lib.format.write_array_header_1_0(member, {"descr": descr, "fortran_order": False, "shape": shape})
        target = tmp_path / f"claims-{number}.db"
        _rewrite(database_file, target, {}, members={name: member.getvalue() + bytes(32)})
        with pytest.raises(InputError, match=f"member {name} claims"):
            open_database(target)
    assert "is not a readable map database: member keyframes/stamps_ns.npy claims" in _info_error(target)


def test_a_member_the_manifest_does_not_list_is_refused(database_file: Path, tmp_path: Path) -> None:
    """A re-signed file with a member added afterwards opened as if it were not there."""
    target = tmp_path / "added.db"
    _rewrite(database_file, target, {}, members={"keyframes/extra.npy": b"\x93NUMPY"})
    with pytest.raises(InputError, match=r"holds members its manifest does not list \(keyframes/extra.npy\)"):
        open_database(target)


def test_a_stored_config_missing_a_setting_is_refused(database_file: Path, tmp_path: Path) -> None:
    """A re-signed manifest whose config lost a key loaded it as the default, unsaid."""
    config = open_database(database_file).config
    del config["grid"]["trunk_band"]
    target = tmp_path / "no-trunk-band.db"
    _rewrite(database_file, target, {"config": config})
    with pytest.raises(InputError, match="the database's config lacks 'grid.trunk_band'"):
        open_database(target).loop_config()


@pytest.mark.slow
def test_map_build_writes_the_database(orchard_build: tuple[Path, Path]) -> None:
    from slam.trajectory import read_tum

    _, out = orchard_build
    database = open_database(out / "map.db")
    stamps, poses = read_tum(out / "keyframes.tum")
    assert np.array_equal(database.stamps_ns, stamps)
    assert np.allclose(database.poses, poses, atol=1e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert len(database) == summary["keyframes"] and len(database.loops) == summary["accepted_loops"]
    assert database.session_info[0]["scans"] == summary["scans"]
    assert database.default_recognizer == database.loop_config().recognizer.name
    assert database.loop_config().digest() == summary["config_digest"]
    assert "database" in summary["stage_seconds"]
    # Which places were made on unreliable odometry (none without an unreliable span).
    assert database.unsound_places is not None and len(database.unsound_places) == len(database)
    if not summary["health"]["odometry"]["unreliable"]:
        assert not database.unsound_places.any()
