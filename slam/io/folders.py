"""Scans from folders of files: KITTI ``.bin`` scans, ``.pcd`` / ``.ply`` clouds.

Order is by file name in natural order (``scan_2`` before ``scan_10``; KITTI's zero-padded
names sort the same either way).  Files carry no stamps, so:

* KITTI: the sequence's ``times.txt`` (one float of seconds per scan, in the folder or its
  parent, as in ``sequences/00/{times.txt,velodyne/}``) when it has one line per scan;
  otherwise scan ``i`` is stamped ``i * 0.1 s`` -- KITTI's Velodyne spins at 10 Hz;
* PCD/PLY: scan ``i`` is stamped ``i * 0.1 s`` (the most common LiDAR rate).

Points are cleaned like bag scans: non-finite points and points at the origin are dropped.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from slam.errors import InputError
from slam.io.pointcloud2 import (
    INTENSITY_NAMES,
    RING_NAMES,
    TIME_NAMES,
    normalise_point_time,
    time_reading_note,
    valid_point_mask,
)
from slam.io.source import ScanSource
from slam.types import Scan, SourceInfo

KITTI_SUFFIXES = (".bin",)
CLOUD_SUFFIXES = (".pcd", ".ply")
DEFAULT_SCAN_PERIOD_NS = 100_000_000  # 10 Hz
KITTI_POINT_BYTES = 16  # x y z reflectance, float32 each
# CloudCompare (the usual source of .ply scans) names scalar fields "scalar_<name>".
PLY_SCALAR_PREFIX = "scalar_"


def natural_sort_key(path: Path) -> list[object]:
    """Sort key comparing digit runs numerically: ``scan_2`` < ``scan_10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


def scan_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Regular files of ``folder`` with one of ``suffixes`` (any case), naturally sorted."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes]
    return sorted(files, key=natural_sort_key)


def default_stamps(count: int) -> np.ndarray:
    return np.arange(count, dtype=np.int64) * DEFAULT_SCAN_PERIOD_NS


class KittiBinSource(ScanSource):
    """A folder of KITTI Velodyne scans: ``N x 4`` little-endian float32 x y z reflectance."""

    def __init__(self, folder: Path) -> None:
        files = scan_files(folder, KITTI_SUFFIXES)
        super().__init__(
            SourceInfo(path=str(folder), kind="kitti-bin", fields=["x", "y", "z", "intensity"])
        )
        self.files = []
        malformed = []
        for file in files:
            size = file.stat().st_size
            (self.files if size % KITTI_POINT_BYTES == 0 else malformed).append(file)
        if not self.files:
            raise InputError(
                f"{folder}: its .bin files are not KITTI scans (sizes are not a multiple of "
                f"{KITTI_POINT_BYTES} bytes: x y z reflectance float32)"
            )
        if malformed:
            names = ", ".join(f.name for f in malformed[:5]) + (
                " ..." if len(malformed) > 5 else ""
            )
            self.warn(f"ignored {len(malformed)} .bin files that are not KITTI scans: {names}")
        self.info.message_count = len(self.files)
        self.stamps_ns = self._stamps(folder)

    def _stamps(self, folder: Path) -> np.ndarray:
        for times_path in (folder / "times.txt", folder.parent / "times.txt"):
            if not times_path.is_file():
                continue
            try:
                seconds = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
            except ValueError:
                self.warn(f"{times_path} is not a column of numbers; stamps are index x 0.1 s")
                return default_stamps(len(self.files))
            if len(seconds) != len(self.files):
                self.warn(
                    f"{times_path} has {len(seconds)} stamps for {len(self.files)} scans; "
                    "stamps are index x 0.1 s"
                )
                return default_stamps(len(self.files))
            return np.round(seconds * 1e9).astype(np.int64)
        return default_stamps(len(self.files))

    def __len__(self) -> int:
        return len(self.files)

    def _raw_scans(self) -> Iterator[tuple[str, Scan]]:
        for position, file in enumerate(self.files):
            values = np.fromfile(file, dtype="<f4").reshape(-1, 4)
            points = values[:, :3].astype(np.float64)
            keep = valid_point_mask(points)
            yield (
                file.name,
                Scan(
                    index=position,
                    stamp_ns=int(self.stamps_ns[position]),
                    points=points[keep],
                    intensity=values[keep, 3].astype(np.float32),
                ),
            )


def _attribute_names(cloud: object) -> dict[str, str]:
    """Lower-cased attribute name (``scalar_`` prefix stripped) -> actual name."""
    names = {}
    for name in cloud.point:  # type: ignore[attr-defined]
        plain = name.lower()
        if plain.startswith(PLY_SCALAR_PREFIX):
            plain = plain[len(PLY_SCALAR_PREFIX) :]
        names.setdefault(plain, name)
    return names


def _first_attribute(names: dict[str, str], candidates: tuple[str, ...]) -> str | None:
    return next((names[c] for c in candidates if c in names), None)


def read_cloud_file(path: Path, index: int, stamp_ns: int) -> tuple[Scan, list[str], str | None]:
    """One ``.pcd``/``.ply`` file as a scan, the fields it had, and how its time was read."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.t.io.read_point_cloud(str(path))
    names = _attribute_names(cloud)
    if "positions" not in names:
        return Scan(index=index, stamp_ns=stamp_ns, points=np.zeros((0, 3))), [], None
    points = cloud.point["positions"].numpy().astype(np.float64).reshape(-1, 3)
    keep = valid_point_mask(points)

    def column(name: str | None) -> np.ndarray | None:
        if name is None:
            return None
        values = cloud.point[name].numpy()
        return values.reshape(len(points), -1)[keep, 0]

    intensity_name = _first_attribute(names, INTENSITY_NAMES)
    ring_name = _first_attribute(names, RING_NAMES)
    time_name = _first_attribute(names, TIME_NAMES)
    intensity, ring, raw_time = column(intensity_name), column(ring_name), column(time_name)
    time, time_reading = (None, None)
    if raw_time is not None:
        # A file has no header stamp: offsets stay as they are, and absolute clock readings
        # are made relative to the file's earliest point (the "unrelated clock" case).
        time, how = normalise_point_time(raw_time, 0)
        time_reading = time_reading_note(time_name, how)
    fields = ["x", "y", "z"] + [n for n in (intensity_name, ring_name, time_name) if n]
    scan = Scan(
        index=index,
        stamp_ns=stamp_ns,
        points=points[keep],
        intensity=None if intensity is None else intensity.astype(np.float32),
        ring=None if ring is None else ring.astype(np.int32),
        time=time,
    )
    return scan, fields, time_reading


class CloudFileSource(ScanSource):
    """A folder of ``.pcd`` and/or ``.ply`` scans read with Open3D's tensor I/O."""

    def __init__(self, folder: Path) -> None:
        self.files = scan_files(folder, CLOUD_SUFFIXES)
        kinds = sorted({f.suffix.lower().lstrip(".") for f in self.files})
        super().__init__(
            SourceInfo(path=str(folder), kind="+".join(kinds), message_count=len(self.files))
        )
        if not self.files:
            raise InputError(f"{folder}: no .pcd or .ply files")
        self.stamps_ns = default_stamps(len(self.files))
        # Reading the first file up front fails early on unreadable data and tells the fields.
        _, fields, _ = read_cloud_file(self.files[0], 0, 0)
        self.info.fields = fields or ["x", "y", "z"]

    def __len__(self) -> int:
        return len(self.files)

    def _raw_scans(self) -> Iterator[tuple[str, Scan]]:
        for position, file in enumerate(self.files):
            scan, _, time_reading = read_cloud_file(file, position, int(self.stamps_ns[position]))
            if time_reading:
                self.warn(time_reading)
            yield file.name, scan
