"""Write scans (and optional reference poses) as a ROS bag: for the simulator and for tests.

Storage choices, all through rosbags' own writers:

* ``"mcap"``: rosbag2 folder with one ``.mcap`` file, zstd-compressed chunks (what
  ``ros2 bag record --storage mcap --compression-mode storage`` style recordings look like;
  zstd is deterministic, so output bytes are reproducible);
* ``"sqlite3"``: rosbag2 folder with one ``.db3`` file, uncompressed (rosbag2's sqlite3 plugin
  only knows per-message/file compression, which few tools read);
* ``"ros1"``: a ROS 1 ``.bag`` file, uncompressed chunks (readable by every ROS 1 tool and
  recoverable with ``rosbag reindex`` if a write is cut short);
* ``"mcap-ros1"``: a bare ``.mcap`` file with the ROS 1 profile (``ros1msg`` schemas, ROS 1
  serialisation), as the ``mcap`` CLI's conversions of ROS 1 bags are; rosbags writes no such
  file, so :class:`Ros1McapWriter` writes its records (unchunked, no summary: the footer's
  summary offset is 0, which the MCAP spec allows).

Messages are written in stamp order (scans and odometry interleaved), with the log time equal
to the header stamp, and nothing time- or host-dependent goes into the files: the same scans
give the same bytes.
"""

from __future__ import annotations

import shutil
import struct
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from slam.io.pointcloud2 import encode_pointcloud2, make_header
from slam.types import Scan

STORAGES = ("mcap", "sqlite3", "ros1", "mcap-ros1")
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"


def encode_odometry(
    typestore: Any, stamp_ns: int, pose: np.ndarray, child_frame_id: str, seq: int = 0
) -> Any:
    """A ``nav_msgs/msg/Odometry`` in frame ``map`` for a 4x4 sensor->map pose (zero twist)."""
    from scipy.spatial.transform import Rotation

    pose = np.asarray(pose, dtype=np.float64).reshape(4, 4)
    qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
    types = typestore.types
    return types[ODOMETRY](
        header=make_header(typestore, stamp_ns, "map", seq=seq),
        child_frame_id=child_frame_id,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](
            pose=types["geometry_msgs/msg/Pose"](
                position=types["geometry_msgs/msg/Point"](
                    x=float(pose[0, 3]), y=float(pose[1, 3]), z=float(pose[2, 3])
                ),
                orientation=types["geometry_msgs/msg/Quaternion"](
                    x=float(qx), y=float(qy), z=float(qz), w=float(qw)
                ),
            ),
            covariance=np.zeros(36, dtype=np.float64),
        ),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=types["geometry_msgs/msg/Twist"](
                linear=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                angular=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            ),
            covariance=np.zeros(36, dtype=np.float64),
        ),
    )


class Ros1McapWriter:
    """The part of rosbags' writer interface :class:`BagSink` uses, for ROS 1 profile MCAP."""

    MAGIC = b"\x89MCAP0\r\n"

    def __init__(self, path: Path, typestore: Any) -> None:
        self.path = path
        self.typestore = typestore
        self.stream: Any = None
        self.channels = 0
        self.sequence = 0

    @staticmethod
    def _string(text: str) -> bytes:
        data = text.encode()
        return struct.pack("<I", len(data)) + data

    def _record(self, opcode: int, body: bytes) -> None:
        self.stream.write(struct.pack("<BQ", opcode, len(body)) + body)

    def open(self) -> None:
        self.stream = self.path.open("wb")
        self.stream.write(self.MAGIC)
        self._record(0x01, self._string("ros1") + self._string("loopmap"))

    def add_connection(self, topic: str, msgtype: str, typestore: Any) -> int:
        self.channels += 1
        definition, _ = typestore.generate_msgdef(msgtype, ros_version=1)
        ros1_name = msgtype.replace("/msg/", "/")
        schema = struct.pack("<H", self.channels) + self._string(ros1_name) + self._string("ros1msg")
        self._record(0x03, schema + self._string(definition))
        channel = struct.pack("<HH", self.channels, self.channels) + self._string(topic)
        self._record(0x04, channel + self._string("ros1") + struct.pack("<I", 0))
        return self.channels

    def write(self, channel: int, stamp_ns: int, data: bytes) -> None:
        self._record(0x05, struct.pack("<HIQQ", channel, self.sequence, stamp_ns, stamp_ns) + bytes(data))
        self.sequence += 1

    def close(self) -> None:
        self._record(0x0F, struct.pack("<I", 0))  # DataEnd, no CRC
        self._record(0x02, struct.pack("<QQI", 0, 0, 0))  # Footer: no summary
        self.stream.write(self.MAGIC)
        self.stream.close()

    def abort(self) -> None:
        self.stream.close()


class BagSink:
    """The writers of every storage behind one small interface: add topics, write messages
    (in any order and with any log times: tests write bags with broken stamps through it)."""

    def __init__(self, path: Path, storage: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = storage in ("ros1", "mcap-ros1")
        if storage == "mcap-ros1":
            self.typestore = get_typestore(Stores.ROS1_NOETIC)
            self.writer: Any = Ros1McapWriter(path, self.typestore)
        elif self.ros1:
            from rosbags.rosbag1 import Writer as Ros1Writer

            self.typestore = get_typestore(Stores.ROS1_NOETIC)
            self.writer = Ros1Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Ros2Writer
            from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

            self.typestore = get_typestore(Stores.ROS2_HUMBLE)
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Ros2Writer(path, version=Ros2Writer.VERSION_LATEST, storage_plugin=plugin)
            if storage == "mcap":
                self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()

    def add_topic(self, topic: str, msgtype: str) -> Any:
        return self.writer.add_connection(topic, msgtype, typestore=self.typestore)

    def write(self, connection: Any, stamp_ns: int, message: Any, msgtype: str) -> None:
        if self.ros1:
            data = self.typestore.serialize_ros1(message, msgtype)
        else:
            data = self.typestore.serialize_cdr(message, msgtype)
        self.writer.write(connection, int(stamp_ns), data)

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        self.writer.abort()


def write_bag(
    path: Path,
    scans: Iterable[Scan],
    *,
    storage: str = "mcap",
    topic: str = "/points",
    frame_id: str = "lidar",
    odometry: Sequence[tuple[int, np.ndarray]] | None = None,
    odometry_topic: str = "/ground_truth",
    extra: Sequence[tuple[str, str, Sequence[tuple[int, Callable[[Any, int], Any]]]]] = (),
    overwrite: bool = False,
) -> None:
    """Write ``scans`` as PointCloud2 messages on ``topic`` (and ``odometry`` poses) to a bag.

    ``storage`` "mcap"/"sqlite3" creates a rosbag2 folder at ``path``; "ros1" creates a ROS 1
    ``.bag`` file at ``path``, "mcap-ros1" a ROS 1 profile ``.mcap`` file.  ``odometry`` is a list of ``(stamp_ns, 4x4 sensor->map pose)``
    written as ``nav_msgs/msg/Odometry`` (frame ``map``, child ``frame_id``).  Scans are
    consumed one at a time (a generator works) and must come in stamp order.  An existing
    ``path`` is an error unless ``overwrite`` is set.
    """
    path = Path(path)
    if storage not in STORAGES:
        raise ValueError(f"unknown bag storage {storage!r}; expected one of {', '.join(STORAGES)}")
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{path} exists already (pass overwrite=True to replace it)")
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)

    pending_poses = sorted(odometry or [], key=lambda item: int(item[0]))
    sink = BagSink(path, storage)
    try:
        cloud_connection = sink.add_topic(topic, POINTCLOUD2)
        odometry_connection = sink.add_topic(odometry_topic, ODOMETRY) if pending_poses else None
        # Every non-scan message as (stamp, order, connection, msgtype, encode), in stamp order.
        pending: list[tuple[int, int, Any, str, Callable[[], Any]]] = []
        for seq, (pose_stamp, pose) in enumerate(pending_poses):
            pending.append((int(pose_stamp), 0, odometry_connection, ODOMETRY,
                            lambda s=int(pose_stamp), p=pose, q=seq: encode_odometry(sink.typestore, s, p, frame_id, q)))
        for order, (extra_topic, msgtype, messages) in enumerate(extra, start=1):
            connection = sink.add_topic(extra_topic, msgtype)
            for seq, (stamp, encode) in enumerate(messages):
                pending.append((int(stamp), order, connection, msgtype,
                                lambda e=encode, q=seq: e(sink.typestore, q)))
        pending.sort(key=lambda item: (item[0], item[1]))
        next_pose = 0

        def write_poses_until(stamp_ns: int | None) -> None:
            nonlocal next_pose
            while next_pose < len(pending) and (stamp_ns is None or pending[next_pose][0] <= stamp_ns):
                stamp, _, connection, msgtype, encode = pending[next_pose]
                sink.write(connection, stamp, encode(), msgtype)
                next_pose += 1

        previous_stamp: int | None = None
        for scan in scans:
            if previous_stamp is not None and scan.stamp_ns < previous_stamp:
                raise ValueError(
                    f"scan {scan.index} stamp {scan.stamp_ns} precedes the previous scan's "
                    f"{previous_stamp}; write_bag needs scans in stamp order"
                )
            previous_stamp = scan.stamp_ns
            write_poses_until(scan.stamp_ns)
            message = encode_pointcloud2(scan, sink.typestore, frame_id=frame_id)
            sink.write(cloud_connection, scan.stamp_ns, message, POINTCLOUD2)
        write_poses_until(None)
    except BaseException:
        # Leave no half-written bag behind that a later run could mistake for a good one.
        try:
            sink.abort()
        finally:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            elif path.exists():
                path.unlink()
        raise
    sink.close()
