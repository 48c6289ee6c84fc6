"""Tell what an input path is and open the matching reader (behind :func:`slam.io.open_source`).

Files are recognised by their first bytes, not their suffix, so a renamed bag still opens and
a text file named ``.bag`` gets a clear error; folders by what they contain.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from slam.errors import InputError
from slam.io.folders import (
    CLOUD_SUFFIXES,
    KITTI_SUFFIXES,
    CloudFileSource,
    KittiBinSource,
    scan_files,
)
from slam.io.linear_readers import MCAP_MAGIC, ROS1_MAGIC, read_mcap_profile
from slam.io.source import ScanSource

if TYPE_CHECKING:
    from slam.io.bags import UnreadableBag

SQLITE_MAGIC = b"SQLite format 3\x00"
BAG_FILE_SUFFIXES = (".mcap", ".db3", ".bag")
SUPPORTED = (
    "a rosbag2 folder, a .mcap, .db3 or ROS 1 .bag file, "
    "or a folder of KITTI .bin or .pcd/.ply scans"
)


def _magic(path: Path) -> bytes:
    with path.open("rb") as stream:
        return stream.read(16)


def open_detected(path: Path, topic: str | None) -> ScanSource:
    """Open ``path`` with the reader its content calls for (see :mod:`slam.io`)."""
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        source = _open_folder(path, topic)
    elif path.name == "metadata.yaml":
        source = _open_folder(path.parent, topic)
    else:
        source = _open_file(path, topic)
    if topic is not None and source.info.topic is None:
        source.warn(f"topic {topic} ignored: {source.info.kind} scans have no topics")
    return source


def _open_file(path: Path, topic: str | None) -> ScanSource:
    from slam.io.bags import UnreadableBag, open_bag, open_linear_bag

    try:
        magic = _magic(path)
    except OSError as error:
        raise InputError(f"{path}: cannot read: {error.strerror}") from None
    if not magic:
        raise InputError(f"{path}: file is empty")
    if magic.startswith(MCAP_MAGIC):
        return _open_mcap(path, topic)
    if magic.startswith(ROS1_MAGIC):
        if path.suffix != ".bag":
            # rosbags tells ROS 1 from ROS 2 by the suffix; the record walker does not care.
            return open_linear_bag(path, "ros1-bag", topic)
        try:
            return open_bag(path, "ros1-bag", topic)
        except UnreadableBag as error:
            return open_linear_bag(path, "ros1-bag", topic, _fallback_reason(path, error))
    if magic.startswith(SQLITE_MAGIC):
        return open_bag(path, "sqlite3", topic)
    suffix = path.suffix.lower()
    if suffix in KITTI_SUFFIXES + CLOUD_SUFFIXES:
        raise InputError(
            f"{path}: a single scan file; pass the folder holding the scans ({path.parent})"
        )
    if suffix in BAG_FILE_SUFFIXES:
        raise InputError(f"{path}: not a valid {suffix} file (unrecognised header bytes)")
    raise InputError(f"{path}: unknown input format; expected {SUPPORTED}")


def _open_mcap(path: Path, topic: str | None) -> ScanSource:
    from slam.io.bags import UnreadableBag, open_bag, open_linear_bag

    profile = read_mcap_profile(path)
    if profile != "ros2" or path.suffix != ".mcap":
        # rosbags' MCAP reader only accepts the ros2 profile, and tells formats by the suffix.
        return open_linear_bag(path, f"mcap-{profile or 'unknown-profile'}", topic)
    try:
        return open_bag(path, "mcap-ros2", topic)
    except UnreadableBag as error:
        return open_linear_bag(path, "mcap-ros2", topic, _fallback_reason(path, error))


def _fallback_reason(path: Path, error: UnreadableBag) -> str:
    """The warning saying why a bag is read record by record."""
    return f"{path.name} is damaged or truncated (rosbags: {error.detail}); read record by record"


def _open_folder(folder: Path, topic: str | None) -> ScanSource:
    from slam.io.bags import UnreadableBag, open_bag, open_linear_bag

    metadata = folder / "metadata.yaml"
    if metadata.is_file():
        storage = _rosbag2_storage(metadata)
        kind = f"rosbag2-{storage}"
        try:
            return open_bag(folder, kind, topic)
        except UnreadableBag as error:
            # A cut-short copy or a recorder killed mid-write leaves an MCAP without footer:
            # read the MCAP file by its records instead.
            bag_files = scan_files(folder, (".mcap",))
            if storage != "mcap" or len(bag_files) != 1:
                raise
            reason = _fallback_reason(bag_files[0], error)
            return open_linear_bag(bag_files[0], kind, topic, reason, shown_path=folder)

    bag_files = scan_files(folder, BAG_FILE_SUFFIXES)
    if len(bag_files) == 1:
        return _open_file(bag_files[0], topic)
    if len(bag_files) > 1:
        names = ", ".join(f.name for f in bag_files)
        raise InputError(
            f"{folder}: several bag files and no metadata.yaml ({names}); pass one of them"
        )

    # KITTI sequence layout: sequences/00/{velodyne/*.bin, times.txt}
    velodyne = folder / "velodyne"
    kitti_files = scan_files(folder, KITTI_SUFFIXES)
    if not kitti_files and velodyne.is_dir() and scan_files(velodyne, KITTI_SUFFIXES):
        return KittiBinSource(velodyne)
    cloud_files = scan_files(folder, CLOUD_SUFFIXES)
    if kitti_files and cloud_files:
        raise InputError(f"{folder}: holds both .bin and .pcd/.ply scans; keep one kind per folder")
    if kitti_files:
        return KittiBinSource(folder)
    if cloud_files:
        return CloudFileSource(folder)
    raise InputError(f"{folder}: no LiDAR data found; expected {SUPPORTED}")


def _rosbag2_storage(metadata: Path) -> str:
    import yaml

    try:
        content = yaml.safe_load(metadata.read_text())
        return str(content["rosbag2_bagfile_information"].get("storage_identifier") or "sqlite3")
    except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError, AttributeError) as error:
        # ValueError: not UTF-8 text; YAML's messages span lines, the error is told on one.
        reason = " ".join(str(error).split())
        raise InputError(f"{metadata}: not a rosbag2 metadata file ({reason})") from None
