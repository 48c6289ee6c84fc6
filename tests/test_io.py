"""slam.io on real recordings: every input kind, the PointCloud2 decoder's edge cases, bad input.

Real data lives in ``shared/data/real`` beside the repository (see its README); it is read in
place.  Files the tests need to write (bags, PCD/PLY, cut-short copies) go to ``tmp_path``.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam.errors import InputError
from slam.io import open_source, write_bag
from slam.io.linear_readers import MCAP_MAGIC as MCAP_MAGIC_BYTES, LinearMcapReader
from slam.io.pointcloud2 import (
    decode_pointcloud2,
    decode_pointcloud2_with_notes,
    encode_pointcloud2,
    header_stamp_ns,
)
from slam.types import Scan

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
BALM_BAG = DATA / "balm_ouster" / "bag"
LIVOX_BAG = DATA / "hku_mb_livox" / "bag"
OUSTER_MCAP = DATA / "ouster_os1_64_ros1_mcap" / "ouster_os1_64.mcap"
OUSTER_TOPIC = "/os1_cloud_node/points"
KITTI_FRAMES = DATA / "kitti00_frames" / "consecutive"
PLY_PAIR = DATA / "registration_pair"

# Ouster OS1 driver layout of the ROS 1 mcap's clouds (point_step 48), written out by hand so
# the decoder is checked against an independent reading of the bytes.
OUSTER_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "u1"],
        "offsets": [0, 4, 8, 16, 20, 24, 26],
        "itemsize": 48,
    }
)


def ros2_typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(scope="module")
def balm_scans() -> list[Scan]:
    return list(itertools.islice(open_source(BALM_BAG), 4))


@pytest.fixture(scope="module")
def ouster_messages() -> list:
    return [
        deserialise() for _, deserialise in LinearMcapReader(OUSTER_MCAP).messages(OUSTER_TOPIC)
    ]


@pytest.fixture(scope="module")
def ouster_scans() -> list[Scan]:
    return list(open_source(OUSTER_MCAP))


def assert_same_scans(
    read: list[Scan], expected: list[Scan], *, time_as_float32: bool = True
) -> None:
    """Scans read back from a bag equal the written ones (the bag stores float32 values)."""
    assert len(read) == len(expected)
    for got, want in zip(read, expected, strict=True):
        assert got.index == want.index
        assert got.stamp_ns == want.stamp_ns
        np.testing.assert_array_equal(got.points, want.points.astype(np.float32).astype(np.float64))
        for name in ("intensity", "ring"):
            want_values = getattr(want, name)
            if want_values is None:
                assert getattr(got, name) is None
            else:
                np.testing.assert_array_equal(getattr(got, name), want_values)
        if want.time is None:
            assert got.time is None
        else:
            stored = (
                want.time.astype(np.float32).astype(np.float64) if time_as_float32 else want.time
            )
            np.testing.assert_array_equal(got.time, stored)


def one_line_input_error(call, *args, **kwargs) -> str:
    with pytest.raises(InputError) as caught:
        result = call(*args, **kwargs)
        list(result)  # some problems only show while iterating
    message = str(caught.value)
    assert message and "\n" not in message
    return message


# --------------------------------------------------------------------------- real bags


def test_rosbag2_mcap_folder_gives_every_scan_in_stamp_order() -> None:
    source = open_source(BALM_BAG)
    assert source.info.kind == "rosbag2-mcap"
    assert source.info.topic == "/os0/points"
    assert source.info.fields == ["x", "y", "z", "intensity"]
    assert len(source) == source.info.message_count == 177

    stamps, sizes = [], []
    for expected_index, scan in enumerate(source):
        assert scan.index == expected_index
        assert scan.points.dtype == np.float64 and scan.points.shape[1] == 3
        assert scan.intensity is not None and scan.intensity.dtype == np.float32
        assert scan.ring is None and scan.time is None
        assert np.isfinite(scan.points).all() and np.any(scan.points != 0, axis=1).all()
        stamps.append(scan.stamp_ns)
        sizes.append(len(scan.points))
    assert len(stamps) == 177 and np.all(np.diff(stamps) > 0)
    assert 10_000 < np.mean(sizes) < 17_000  # voxel-downsampled Ouster: ~13.5k points
    # The reference trajectory is stamped with the header stamps: they must agree.
    reference_seconds = np.loadtxt(DATA / "balm_ouster" / "reference_lio_tum.txt")[:, 0]
    np.testing.assert_allclose(
        np.asarray(stamps[: len(reference_seconds)]) * 1e-9, reference_seconds, atol=1e-6
    )
    assert source.info.warnings == []


def test_bare_mcap_file_reads_like_its_rosbag2_folder(balm_scans: list[Scan]) -> None:
    source = open_source(BALM_BAG / "bag.mcap")
    assert source.info.kind == "mcap-ros2" and source.info.topic == "/os0/points"
    assert len(source) == 177
    assert_same_scans(list(itertools.islice(source, 4)), balm_scans, time_as_float32=False)
    # metadata.yaml names the folder it describes.
    assert open_source(BALM_BAG / "metadata.yaml").info.kind == "rosbag2-mcap"


def test_livox_rosbag2_folder() -> None:
    source = open_source(LIVOX_BAG)
    assert source.info.topic == "/livox/points" and len(source) == 457
    scans = list(source)
    assert len(scans) == 457
    assert all(2_000 < len(s.points) < 10_000 for s in scans)


def test_ros1_profile_mcap_matches_an_independent_reading(
    ouster_scans: list[Scan], ouster_messages: list
) -> None:
    source = open_source(OUSTER_MCAP)
    assert source.info.kind == "mcap-ros1"
    assert source.info.topic == OUSTER_TOPIC  # picked among packets, IMU and image topics
    assert source.info.fields == [
        "x",
        "y",
        "z",
        "intensity",
        "t",
        "reflectivity",
        "ring",
        "noise",
        "range",
    ]
    assert len(source) == 2 and len(ouster_scans) == 2

    for scan, message in zip(ouster_scans, ouster_messages, strict=True):
        assert (message.height, message.width, message.point_step) == (64, 2048, 48)
        raw = np.frombuffer(message.data, dtype=OUSTER_DTYPE)
        xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=1).astype(np.float64)
        measured = np.isfinite(xyz).all(axis=1) & np.any(xyz != 0, axis=1)
        assert 20_000 < measured.sum() < 64 * 2048  # no-return beams are at the origin
        assert scan.stamp_ns == header_stamp_ns(message)
        np.testing.assert_array_equal(scan.points, xyz[measured])
        np.testing.assert_array_equal(scan.intensity, raw["intensity"][measured])
        np.testing.assert_array_equal(scan.ring, raw["ring"][measured])
        assert scan.ring.min() == 0 and scan.ring.max() == 63
        np.testing.assert_allclose(scan.time, raw["t"][measured] * 1e-9)  # uint32 ns -> s
        assert scan.time.min() >= 0.0 and scan.time.max() <= 0.1
    assert ouster_scans[0].stamp_ns < ouster_scans[1].stamp_ns


# --------------------------------------------------------------------- written bags


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_written_bags_read_back_identical(
    tmp_path: Path, storage: str, ouster_scans: list[Scan]
) -> None:
    path = tmp_path / ("scans.bag" if storage == "ros1" else "scans")
    poses = [(scan.stamp_ns, np.eye(4)) for scan in ouster_scans]
    write_bag(path, iter(ouster_scans), storage=storage, odometry=poses)

    source = open_source(path)
    expected_kind = {"mcap": "rosbag2-mcap", "sqlite3": "rosbag2-sqlite3", "ros1": "ros1-bag"}[
        storage
    ]
    assert source.info.kind == expected_kind
    assert source.info.topic == "/points"  # the odometry topic is not a candidate
    assert source.info.fields == ["x", "y", "z", "intensity", "ring", "time"]
    assert_same_scans(list(source), ouster_scans)

    if storage == "sqlite3":  # the lone .db3, without its metadata.yaml
        lone = open_source(path / "scans.db3")
        assert lone.info.kind == "sqlite3"
        assert_same_scans(list(lone), ouster_scans)


def test_written_bag_is_deterministic_and_carries_odometry(
    tmp_path: Path, balm_scans: list[Scan]
) -> None:
    from rosbags.highlevel import AnyReader
    from scipy.spatial.transform import Rotation

    poses = []
    for k, scan in enumerate(balm_scans):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("zyx", [0.3 * k, 0.05, -0.02]).as_matrix()
        pose[:3, 3] = [1.5 * k, -0.25 * k, 0.1]
        poses.append((scan.stamp_ns, pose))
    for run in ("first", "second"):
        write_bag(tmp_path / run / "bag", balm_scans, storage="mcap", odometry=poses)
        write_bag(tmp_path / run / "bag.bag", balm_scans, storage="ros1", odometry=poses)
    for name in ("bag/bag.mcap", "bag/metadata.yaml", "bag.bag"):
        assert (tmp_path / "first" / name).read_bytes() == (tmp_path / "second" / name).read_bytes()

    with pytest.raises(FileExistsError):
        write_bag(tmp_path / "first" / "bag", balm_scans)
    write_bag(tmp_path / "first" / "bag", balm_scans[:1], overwrite=True)
    assert len(open_source(tmp_path / "first" / "bag")) == 1

    with AnyReader([tmp_path / "second" / "bag"]) as reader:
        odometry = [c for c in reader.connections if c.topic == "/ground_truth"]
        assert odometry[0].msgtype == "nav_msgs/msg/Odometry"
        for (stamp_ns, pose), (_, _, raw) in zip(
            poses, reader.messages(connections=odometry), strict=True
        ):
            message = reader.deserialize(raw, odometry[0].msgtype)
            assert header_stamp_ns(message) == stamp_ns
            assert (message.header.frame_id, message.child_frame_id) == ("map", "lidar")
            p, q = message.pose.pose.position, message.pose.pose.orientation
            np.testing.assert_allclose([p.x, p.y, p.z], pose[:3, 3])
            np.testing.assert_allclose(
                Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), pose[:3, :3], atol=1e-12
            )


# ------------------------------------------------------------------------- folders


def test_kitti_folder(tmp_path: Path) -> None:
    source = open_source(KITTI_FRAMES)
    assert source.info.kind == "kitti-bin" and source.info.fields == ["x", "y", "z", "intensity"]
    files = sorted(KITTI_FRAMES.glob("*.bin"))
    assert len(source) == len(files) == 6
    scans = list(source)
    for k, (scan, file) in enumerate(zip(scans, files, strict=True)):
        raw = np.fromfile(file, dtype="<f4").reshape(-1, 4)
        measured = np.any(raw[:, :3] != 0, axis=1)
        assert scan.stamp_ns == k * 100_000_000  # no times.txt: index x 0.1 s
        np.testing.assert_array_equal(scan.points, raw[measured, :3])
        np.testing.assert_array_equal(scan.intensity, raw[measured, 3])
        assert len(scan.points) > 100_000

    # KITTI sequence layout: sequences/00/{times.txt, velodyne/*.bin}
    velodyne = tmp_path / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    for file in files:
        (velodyne / file.name).symlink_to(file)
    seconds = [0.0, 0.103, 0.2071, 0.31, 0.4142, 0.5182]
    (tmp_path / "00" / "times.txt").write_text("".join(f"{s:e}\n" for s in seconds))
    sequence = list(open_source(tmp_path / "00"))
    assert [s.stamp_ns for s in sequence] == [round(s * 1e9) for s in seconds]


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_pcd_and_ply_folders(tmp_path: Path, suffix: str, balm_scans: list[Scan]) -> None:
    import open3d as o3d

    # Names that sort wrongly as plain strings: natural order must win.
    for k, scan in enumerate(balm_scans):
        cloud = o3d.t.geometry.PointCloud()
        cloud.point.positions = o3d.core.Tensor(scan.points.astype(np.float32))
        cloud.point.intensity = o3d.core.Tensor(scan.intensity.reshape(-1, 1))
        assert o3d.t.io.write_point_cloud(str(tmp_path / f"scan_{k * 5}{suffix}"), cloud)
    source = open_source(tmp_path)
    assert source.info.kind == suffix.lstrip(".")
    assert source.info.fields == ["x", "y", "z", "intensity"]
    expected = [Scan(k, k * 100_000_000, s.points, s.intensity) for k, s in enumerate(balm_scans)]
    assert_same_scans(list(source), expected)


def test_real_ply_folder_with_cloudcompare_intensity() -> None:
    source = open_source(PLY_PAIR)
    assert source.info.kind == "ply"
    assert source.info.fields == ["x", "y", "z", "scalar_intensity"]
    scans = list(source)
    assert len(scans) == 2
    assert all(
        s.intensity is not None and len(s.intensity) == len(s.points) > 50_000 for s in scans
    )


# ------------------------------------------------------- PointCloud2 decoding edge cases


def make_cloud(
    columns: dict[str, np.ndarray],
    *,
    offsets: dict[str, int] | None = None,
    point_step: int | None = None,
    height: int = 1,
    row_padding: int = 0,
    big_endian: bool = False,
    is_dense: bool = True,
    stamp_ns: int = 1_600_000_000_123_456_789,
):
    """A real ``sensor_msgs/msg/PointCloud2`` with the given columns laid out as asked.

    Padding bytes are filled with noise so that reading them by mistake shows.
    """
    typestore = ros2_typestore()
    order = ">" if big_endian else "<"
    names = list(columns)
    formats = [np.dtype(order + columns[name].dtype.str[1:]) for name in names]
    if offsets is None:
        offsets, position = {}, 0
        for name, fmt in zip(names, formats, strict=True):
            offsets[name] = position
            position += fmt.itemsize
    point_step = point_step or max(
        offsets[n] + f.itemsize for n, f in zip(names, formats, strict=True)
    )
    dtype = np.dtype(
        {
            "names": names,
            "formats": formats,
            "offsets": [offsets[n] for n in names],
            "itemsize": point_step,
        }
    )

    count = len(next(iter(columns.values())))
    width = count // height
    row_step = width * point_step + row_padding
    data = np.random.default_rng(7).integers(0, 256, size=height * row_step, dtype=np.uint8)
    for row in range(height):
        start = row * row_step
        records = data[start : start + width * point_step].view(dtype)
        for name in names:
            records[name] = columns[name][row * width : (row + 1) * width]

    datatypes = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    field_type = typestore.types["sensor_msgs/msg/PointField"]
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return typestore.types["sensor_msgs/msg/PointCloud2"](
        header=typestore.types["std_msgs/msg/Header"](
            stamp=typestore.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
            frame_id="lidar",
        ),
        height=height,
        width=width,
        fields=[
            field_type(name=n, offset=offsets[n], datatype=datatypes[f.str[1:]], count=1)
            for n, f in zip(names, formats, strict=True)
        ],
        is_bigendian=big_endian,
        point_step=point_step,
        row_step=row_step,
        data=data,
        is_dense=is_dense,
    )


@pytest.fixture(scope="module")
def real_columns(ouster_scans: list[Scan]) -> dict[str, np.ndarray]:
    """Columns of a real Ouster scan, cut to a whole number of 64-point rows."""
    scan = ouster_scans[0]
    n = len(scan.points) // 64 * 64
    points = scan.points[:n].astype(np.float32)
    return {
        "x": points[:, 0],
        "y": points[:, 1],
        "z": points[:, 2],
        "intensity": scan.intensity[:n],
        "ring": scan.ring[:n].astype(np.uint16),
        "t": np.round(scan.time[:n] * 1e9).astype(np.uint32),
    }


def test_decode_honours_offsets_padding_and_row_step(real_columns: dict[str, np.ndarray]) -> None:
    packed = decode_pointcloud2(make_cloud(real_columns), 0, 0)
    padded = make_cloud(
        real_columns,
        offsets={"x": 4, "y": 12, "z": 20, "intensity": 28, "ring": 34, "t": 40},
        point_step=52,
        height=64,
        row_padding=13,
    )
    scan = decode_pointcloud2(padded, 3, 0)
    assert scan.index == 3 and len(scan.points) == len(real_columns["x"])
    for name in ("points", "intensity", "ring", "time"):
        np.testing.assert_array_equal(getattr(scan, name), getattr(packed, name))
    np.testing.assert_array_equal(scan.points[:, 2], real_columns["z"])


def test_decode_big_endian_equals_little_endian(real_columns: dict[str, np.ndarray]) -> None:
    little = decode_pointcloud2(make_cloud(real_columns), 0, 0)
    big_message = make_cloud(real_columns, big_endian=True, point_step=36)
    assert bytes(big_message.data[:4]) == real_columns["x"][:1].astype(">f4").tobytes()
    big = decode_pointcloud2(big_message, 0, 0)
    for name in ("points", "intensity", "ring", "time"):
        np.testing.assert_array_equal(getattr(big, name), getattr(little, name))


def test_decode_drops_nan_inf_and_origin_points_keeping_times_in_step(
    real_columns: dict[str, np.ndarray],
) -> None:
    columns = {name: values.copy() for name, values in real_columns.items()}
    n = len(columns["x"])
    columns["time"] = (np.arange(n) / n * 0.1).astype(np.float32)  # distinct value per point
    del columns["t"]
    nan_rows, inf_rows, origin_rows = np.arange(0, n, 7), np.arange(3, n, 11), np.arange(5, n, 13)
    columns["x"][nan_rows] = np.nan
    columns["z"][inf_rows] = -np.inf
    for axis in "xyz":
        columns[axis][origin_rows] = 0.0
    scan = decode_pointcloud2(make_cloud(columns, is_dense=False), 0, 0)

    keep = np.ones(n, dtype=bool)
    keep[np.concatenate([nan_rows, inf_rows, origin_rows])] = False
    assert len(scan.points) == keep.sum() < n
    assert np.isfinite(scan.points).all()
    np.testing.assert_array_equal(scan.time, columns["time"][keep].astype(np.float64))
    np.testing.assert_array_equal(scan.ring, columns["ring"][keep])
    np.testing.assert_array_equal(scan.points[:, 1], columns["y"][keep])


def test_decode_normalises_driver_time_conventions(real_columns: dict[str, np.ndarray]) -> None:
    stamp_ns = 1_600_000_000_123_456_789
    offsets_ns = real_columns["t"]  # real Ouster offsets, ~0.0035..0.098 s after the stamp
    seconds = offsets_ns * 1e-9
    from_earliest = seconds - seconds.min()
    xyz = {axis: real_columns[axis] for axis in "xyz"}
    # label: (field, stored values, expected seconds, tolerance, heuristics noted?)
    conventions = {
        "ouster t uint32 ns": ("t", offsets_ns, seconds, 1e-12, False),
        "livox offset_time uint32 ns": ("offset_time", offsets_ns, seconds, 1e-12, False),
        "velodyne time float32 s": ("time", seconds.astype(np.float32), seconds, 1e-8, False),
        "stamp at sweep end, float32 s": (
            "time",
            (seconds - 0.1).astype(np.float32),
            seconds - 0.1,
            1e-8,
            False,
        ),
        "hesai timestamp float64 absolute s": (
            "timestamp",
            stamp_ns * 1e-9 + seconds,
            seconds,
            1e-6,
            True,
        ),
        "livox ros2 timestamp float64 absolute ns": (
            "timestamp",
            (stamp_ns + offsets_ns.astype(np.int64)).astype(np.float64),
            seconds,
            1e-6,
            True,
        ),
        "float64 relative ns": ("time", offsets_ns.astype(np.float64), seconds, 1e-12, True),
        "float32 ms": ("time", (offsets_ns * 1e-6).astype(np.float32), seconds, 1e-8, True),
        "float64 us": ("time_stamp", offsets_ns * 1e-3, seconds, 1e-12, True),
        "sensor clock since boot, s": ("timestamp", 8_640.25 + seconds, from_earliest, 1e-9, True),
    }
    for label, (name, values, expected, tolerance, noted) in conventions.items():
        message = make_cloud({**xyz, name: values}, stamp_ns=stamp_ns)
        scan, note = decode_pointcloud2_with_notes(message, 0, stamp_ns)
        assert scan.time is not None and scan.time.dtype == np.float64, label
        np.testing.assert_allclose(scan.time, expected, rtol=0, atol=tolerance, err_msg=label)
        assert (note is not None) == noted, (label, note)
        assert decode_pointcloud2(message, 0, stamp_ns).time is not None


def test_decode_finds_driver_field_names(real_columns: dict[str, np.ndarray]) -> None:
    xyz = {axis: real_columns[axis] for axis in "xyz"}
    livox = decode_pointcloud2(
        make_cloud(
            {
                **xyz,
                "reflectivity": real_columns["ring"],
                "line": real_columns["ring"].astype(np.uint8),
            }
        ),
        0,
        0,
    )
    np.testing.assert_array_equal(livox.intensity, real_columns["ring"].astype(np.float32))
    np.testing.assert_array_equal(livox.ring, real_columns["ring"])
    bare = decode_pointcloud2(make_cloud(xyz), 0, 0)
    assert bare.intensity is None and bare.ring is None and bare.time is None

    message = one_line_input_error(
        decode_pointcloud2, make_cloud({"x": xyz["x"], "y": xyz["y"]}), 0, 0
    )
    assert "z" in message


def test_encode_then_decode_is_lossless_for_float32_values(ouster_scans: list[Scan]) -> None:
    from rosbags.typesys import Stores, get_typestore

    scan = ouster_scans[1]
    for typestore in (ros2_typestore(), get_typestore(Stores.ROS1_NOETIC)):
        message = encode_pointcloud2(scan, typestore, frame_id="os1")
        assert message.header.frame_id == "os1" and message.point_step == 24
        assert [f.name for f in message.fields] == ["x", "y", "z", "intensity", "ring", "time"]
        assert_same_scans([decode_pointcloud2(message, scan.index, scan.stamp_ns)], [scan])


# ------------------------------------------------------------------ topics and errors


def write_two_cloud_topics(path: Path, scans: list[Scan]) -> None:
    """A rosbag2 bag with two PointCloud2 topics and an odometry topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    typestore = ros2_typestore()
    cloud = "sensor_msgs/msg/PointCloud2"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        front = writer.add_connection("/front/points", cloud, typestore=typestore)
        rear = writer.add_connection("/rear/points", cloud, typestore=typestore)
        writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=typestore)
        for scan in scans:
            data = typestore.serialize_cdr(encode_pointcloud2(scan, typestore), cloud)
            writer.write(front, scan.stamp_ns, data)
            writer.write(rear, scan.stamp_ns, data)


def test_topic_choice(tmp_path: Path, balm_scans: list[Scan]) -> None:
    bag = tmp_path / "two_lidars"
    write_two_cloud_topics(bag, balm_scans[:2])

    message = one_line_input_error(open_source, bag)
    assert "/front/points" in message and "/rear/points" in message and "--topic" in message
    assert "/odom" not in message
    assert open_source(bag, topic="/rear/points").info.topic == "/rear/points"
    assert len(list(open_source(bag, topic="/rear/points"))) == 2

    message = one_line_input_error(open_source, bag, topic="/lidar")
    assert "'/lidar'" in message and "/front/points" in message and "/rear/points" in message
    message = one_line_input_error(open_source, bag, topic="/odom")
    assert "nav_msgs/msg/Odometry" in message and "/front/points" in message

    message = one_line_input_error(open_source, OUSTER_MCAP, topic="/os1_cloud_node/imu")
    assert "sensor_msgs/msg/Imu" in message and OUSTER_TOPIC in message


def test_missing_unknown_and_empty_inputs(tmp_path: Path) -> None:
    assert "no such file" in one_line_input_error(open_source, tmp_path / "nowhere.mcap")

    notes = tmp_path / "notes.txt"
    notes.write_text("not lidar data\n")
    assert "unknown input format" in one_line_input_error(open_source, notes)
    fake_bag = tmp_path / "fake.bag"
    fake_bag.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    assert "not a valid .bag" in one_line_input_error(open_source, fake_bag)
    empty_file = tmp_path / "empty.mcap"
    empty_file.touch()
    assert "empty" in one_line_input_error(open_source, empty_file)
    (tmp_path / "empty_folder").mkdir()
    assert "no LiDAR data" in one_line_input_error(open_source, tmp_path / "empty_folder")
    single_scan = tmp_path / "kitti"
    single_scan.mkdir()
    (single_scan / "000000.bin").symlink_to(sorted(KITTI_FRAMES.glob("*.bin"))[0])
    assert "folder" in one_line_input_error(open_source, single_scan / "000000.bin")


def test_empty_bags_and_bags_without_clouds(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    typestore = ros2_typestore()
    with Writer(tmp_path / "nothing", version=9, storage_plugin=StoragePlugin.MCAP):
        pass
    assert "empty" in one_line_input_error(open_source, tmp_path / "nothing")

    write_bag(tmp_path / "no_messages.bag", [], storage="ros1")
    assert "no messages" in one_line_input_error(open_source, tmp_path / "no_messages.bag")

    with Writer(tmp_path / "imu_only", version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=typestore)
    message = one_line_input_error(open_source, tmp_path / "imu_only")
    assert "no sensor_msgs/PointCloud2 topic" in message and "/imu" in message


def test_scans_without_valid_points_are_skipped(tmp_path: Path, balm_scans: list[Scan]) -> None:
    def no_return(scan: Scan) -> Scan:
        return Scan(scan.index, scan.stamp_ns, np.zeros_like(scan.points), scan.intensity)

    mixed = [balm_scans[0], no_return(balm_scans[1]), balm_scans[2], no_return(balm_scans[3])]
    write_bag(tmp_path / "mixed", mixed)
    source = open_source(tmp_path / "mixed")
    assert len(source) == 4
    scans = list(source)
    assert [s.index for s in scans] == [0, 1]
    assert [s.stamp_ns for s in scans] == [balm_scans[0].stamp_ns, balm_scans[2].stamp_ns]
    assert any("message 1" in w and "no valid points" in w for w in source.info.warnings)
    assert any("message 3" in w for w in source.info.warnings)

    write_bag(tmp_path / "blank", [no_return(s) for s in balm_scans])
    assert "no scan" in one_line_input_error(open_source, tmp_path / "blank")


def test_truncated_mcap_gives_the_scans_before_the_cut(tmp_path: Path) -> None:
    full = (BALM_BAG / "bag.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full[: len(full) // 2])
    source = open_source(cut)
    assert any("truncated" in w for w in source.info.warnings)
    scans = list(source)
    assert 20 < len(scans) < 177
    original = list(itertools.islice(open_source(BALM_BAG), len(scans)))
    assert_same_scans(scans, original, time_as_float32=False)

    # The same inside a rosbag2 folder whose metadata.yaml promises all 177 messages.
    folder = tmp_path / "cut_bag"
    folder.mkdir()
    (folder / "metadata.yaml").write_bytes((BALM_BAG / "metadata.yaml").read_bytes())
    (folder / "bag.mcap").write_bytes(cut.read_bytes())
    from_folder = open_source(folder)
    assert from_folder.info.kind == "rosbag2-mcap" and from_folder.info.warnings
    assert len(list(from_folder)) == len(scans)

    (tmp_path / "stub.mcap").write_bytes(full[:200])  # only the header survived
    one_line_input_error(open_source, tmp_path / "stub.mcap")


def test_truncated_ros1_bag_gives_the_scans_before_the_cut(tmp_path: Path) -> None:
    scans = list(itertools.islice(open_source(BALM_BAG), 40))
    bag = tmp_path / "full.bag"
    write_bag(bag, scans, storage="ros1")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    source = open_source(cut)
    assert source.info.kind == "ros1-bag"
    assert any("truncated" in w for w in source.info.warnings)
    read = list(source)
    assert 5 < len(read) < 40
    assert_same_scans(read, scans[: len(read)], time_as_float32=False)


def test_import_is_cheap() -> None:
    heavy = "('rosbags', 'open3d', 'scipy')"
    code = f"import sys, slam.io; print(sorted(m for m in {heavy} if m in sys.modules))"
    output = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert output.strip() == "[]"


def test_valid_point_mask_drops_the_origin_and_non_finite_points() -> None:
    from slam.io.pointcloud2 import valid_point_mask

    points = np.array([
        [0.0, 0.0, 0.0], [np.nan, 1.0, 1.0], [1.0, -np.inf, 0.0], [1e-3, 0.0, 0.0], [-5.0, 5.0, 5.0],
    ])
    assert valid_point_mask(points).tolist() == [False, False, False, True, True]


def test_scans_whose_stamps_do_not_increase_are_skipped_with_a_warning(tmp_path: Path) -> None:
    folder = tmp_path / "kitti"
    folder.mkdir()
    scan = np.fromfile(KITTI_FRAMES / "000000.bin", dtype="<f4").reshape(-1, 4)[::50]
    seconds = [0.0, 0.1, 0.1, 0.05, 100.0, 0.3]  # duplicated, decreasing, one far ahead
    for number in range(len(seconds)):
        scan.tofile(folder / f"{number:06d}.bin")
    (folder / "times.txt").write_text("\n".join(str(s) for s in seconds) + "\n")
    source = open_source(folder)
    read = list(source)
    assert [s.stamp_ns for s in read] == [0, 100_000_000, 300_000_000]
    assert [s.index for s in read] == [0, 1, 2]
    (warning,) = [w for w in source.info.warnings if "stamps" in w]
    assert warning.startswith("3 of 6 messages have duplicated or decreasing stamps")
    assert "1 duplicated" in warning and "1 decreasing" in warning and "skipped" in warning

    for same in ([5.0] * 6, [float(6 - n) for n in range(6)]):  # every stamp equal; all decreasing
        (folder / "times.txt").write_text("\n".join(str(s) for s in same) + "\n")
        source = open_source(folder)
        assert len(list(source)) == 1
        assert any(w.startswith("5 of 6 messages") for w in source.info.warnings)


def test_damaged_length_fields_are_never_allocated(tmp_path: Path) -> None:
    """A block repeated inside an MCAP shifts what its summary points at, and a length field
    may claim terabytes: both are refused by their bounds, and the readable scans come out."""
    import resource

    full = (BALM_BAG / "bag.mcap").read_bytes()
    start, end = len(full) // 3, len(full) // 3 + 150_000
    repeated = tmp_path / "repeated.mcap"
    repeated.write_bytes(full[:end] + full[start:end] + full[end:])
    huge = bytearray(full)
    first_chunk = len(MCAP_MAGIC_BYTES) + 9 + int.from_bytes(full[9:17], "little")  # after the header
    huge[first_chunk + 1 : first_chunk + 9] = (1 << 40).to_bytes(8, "little")
    (tmp_path / "huge.mcap").write_bytes(huge)
    for path in (repeated, tmp_path / "huge.mcap"):
        try:
            source = open_source(path)
            scans = list(source)
        except InputError as error:
            assert "\n" not in str(error)
            continue
        assert scans and any("damaged" in w for w in source.info.warnings)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss < 4 << 20  # KiB: under 4 GiB


def test_written_ros1_profile_mcap_reads_back_identical(tmp_path: Path, ouster_scans: list[Scan]) -> None:
    path = tmp_path / "scans.mcap"
    poses = [(scan.stamp_ns, np.eye(4)) for scan in ouster_scans]
    write_bag(path, iter(ouster_scans), storage="mcap-ros1", odometry=poses)
    source = open_source(path)
    assert source.info.kind == "mcap-ros1" and source.info.topic == "/points"
    assert source.info.fields == ["x", "y", "z", "intensity", "ring", "time"]
    assert_same_scans(list(source), ouster_scans)
    assert not source.info.warnings


def test_record_walkers_resume_after_a_damaged_block(tmp_path: Path) -> None:
    """A block repeated inside a bag costs the chunks it touches, not the rest of the file."""
    scans = [
        Scan(s.index, s.stamp_ns, s.points[::4], s.intensity[::4])
        for s in itertools.islice(open_source(BALM_BAG), 40)
    ]
    for storage, name in (("ros1", "in.bag"), ("mcap-ros1", "in.mcap")):
        bag = tmp_path / name
        write_bag(bag, scans, storage=storage)
        data = bag.read_bytes()
        start, end = len(data) // 3, len(data) // 3 + len(data) // 10
        damaged = tmp_path / f"damaged_{name}"
        damaged.write_bytes(data[:end] + data[start:end] + data[end:])
        source = open_source(damaged)
        read = list(source)
        assert 30 <= len(read) <= 40, (storage, len(read), source.info.warnings)
        assert any("skipped to the next intact" in w for w in source.info.warnings)
        assert [s.stamp_ns for s in read] == sorted({s.stamp_ns for s in read})  # the repeats dropped
