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

import io
import re
import struct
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
    unusable_times_note,
    usable_point_times,
    valid_point_mask,
)
from slam.io.source import ScanSource
from slam.types import Scan, SourceInfo

KITTI_SUFFIXES = (".bin",)
CLOUD_SUFFIXES = (".pcd", ".ply")
DEFAULT_SCAN_PERIOD_NS = 100_000_000  # 10 Hz
KITTI_POINT_BYTES = 16  # x y z reflectance, float32 each
INT64_SECONDS = 9.2e9  # stamps in int64 nanoseconds end here (year 2262)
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
            if not (np.isfinite(seconds).all() and np.abs(seconds).max() < INT64_SECONDS):
                self.warn(f"{times_path} holds stamps that are not finite or out of range; stamps are index x 0.1 s")
                return default_stamps(len(self.files))
            return np.round(seconds * 1e9).astype(np.int64)
        return default_stamps(len(self.files))

    def __len__(self) -> int:
        return len(self.files)

    def _raw_scans(self) -> Iterator[tuple[str, Scan]]:
        for position, file in enumerate(self.files):
            values = np.fromfile(file, dtype="<f4").reshape(-1, 4)
            with np.errstate(invalid="ignore"):  # signalling NaNs of damaged files: dropped below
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


# Bytes a value takes at least in an ASCII cloud file: one digit and a separator.
_MIN_ASCII_VALUE_BYTES = 2
_PLY_TYPE_BYTES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
    "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}
# PCD "binary_compressed" data are LZF: it expands at most this much.
_MAX_LZF_RATIO = 1000


def _header_lines(head: bytes, end_marker: str) -> tuple[list[list[str]], int] | None:
    """The header's lines split in words, and where the data start; None without the marker."""
    lines, position = [], 0
    while True:
        end = head.find(b"\n", position)
        if end < 0:
            return None
        words = head[position:end].decode("ascii", errors="replace").split()
        position = end + 1
        if words and not words[0].startswith("#"):
            lines.append(words)
            if words[0] == end_marker:
                return lines, position


def _int_values(words: list[str]) -> list[int]:
    return [int(word) for word in words]


_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_PLY_COORDINATE_TYPES = ("float", "float32", "double", "float64", "int", "int32", "uchar", "uint8", "uint16")
_PCD_SIZES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}  # TYPE -> the SIZEs PCD defines
_PCD_ENCODINGS = ("ascii", "binary", "binary_compressed")


def cloud_file_problem(path: Path) -> str | None:
    """Why Open3D must not read ``path``, or None.

    Open3D trusts a header: it allocates the points it promises before reading, crashes on
    some malformed PLY property lines, and fills the points it cannot read (data cut short,
    a value that is not a number) with whatever memory held, reporting that only in a log
    line.  So a header must be well formed, binary data must be as long as the header says,
    and ASCII data must hold every promised point as a line of numbers.
    """
    size = path.stat().st_size
    with path.open("rb") as stream:
        head = stream.read(1 << 16)
    try:
        if path.suffix.lower() == ".pcd":
            return _pcd_problem(path, head, size)
        if path.suffix.lower() == ".ply":
            return _ply_problem(path, head, size)
    except (ValueError, IndexError, OverflowError, struct.error):
        return "a malformed header"
    return None


def _pcd_problem(path: Path, head: bytes, size: int) -> str | None:
    parsed = _header_lines(head, "DATA")
    if parsed is None:
        return "no PCD header (DATA line missing)"
    lines, start = parsed
    fields = {words[0].upper(): words[1:] for words in lines}
    names = fields.get("FIELDS", [])
    sizes = _int_values(fields.get("SIZE", []))
    types = [word.upper() for word in fields.get("TYPE", [])]
    counts = _int_values(fields.get("COUNT", ["1"] * len(sizes)))
    if not names or not len(names) == len(sizes) == len(types) == len(counts):
        return "a PCD header whose FIELDS, SIZE, TYPE and COUNT lines do not match"
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        return f"its FIELDS ({' '.join(names)[:60]}) have no {'/'.join(missing)}"
    for name, kind, width, count in zip(names, types, sizes, counts):
        if width not in _PCD_SIZES.get(kind, ()) or count < 1:
            return f"a PCD field {name!r} of TYPE {kind} SIZE {width} COUNT {count}, which PCD does not define"
    points = int(fields["POINTS"][0]) if "POINTS" in fields else (
        int(fields.get("WIDTH", [0])[0]) * int(fields.get("HEIGHT", [1])[0])
    )
    if points < 0:
        return "a PCD header with a negative point count"
    point_bytes = sum(a * b for a, b in zip(sizes, counts))
    encoding = (fields.get("DATA") or ["ascii"])[0].lower()
    if encoding not in _PCD_ENCODINGS:
        return f"an unknown PCD data encoding {encoding[:40]!r}"
    remaining = size - start
    if encoding == "ascii":
        return _ascii_rows_problem(path, start, 0, points, sum(counts))
    if encoding == "binary":
        needed = points * point_bytes
    else:
        compressed, uncompressed = struct.unpack_from("<II", head, start) if len(head) >= start + 8 else (0, 0)
        if compressed > remaining - 8 or uncompressed > max(compressed, 1) * _MAX_LZF_RATIO:
            return "compressed PCD data larger than the file or than LZF can expand"
        needed = points * point_bytes if points * point_bytes <= uncompressed else uncompressed + 1
        remaining = uncompressed
    if needed > remaining:
        return f"its header promises {points} points, more than its {size} bytes can hold"
    return None


def _ply_problem(path: Path, head: bytes, size: int) -> str | None:
    parsed = _header_lines(head, "end_header")
    if parsed is None or not head.startswith(b"ply"):
        return "no PLY header (end_header missing)"
    lines, start = parsed
    encoding = None
    elements: list[tuple[str, int, list[list[str]]]] = []  # name, count, property lines
    for words in lines[1:-1]:
        key = words[0]
        if key in ("comment", "obj_info"):
            continue
        if key == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                return f"an unknown PLY format ({' '.join(words[1:])[:60]})"
            encoding = words[1]
        elif key == "element":
            if len(words) != 3:
                return "a malformed PLY element line"
            if int(words[2]) < 0:
                return "a PLY element with a negative count"
            elements.append((words[1], int(words[2]), []))
        elif key == "property":
            scalar = len(words) == 3 and words[1] in _PLY_TYPE_BYTES
            listed = (len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPE_BYTES
                      and words[3] in _PLY_TYPE_BYTES)
            if not elements or not (scalar or listed):
                return f"a PLY property line it cannot be ({' '.join(words)[:60]})"
            elements[-1][2].append(words)
        else:
            return f"an unknown PLY header line ({' '.join(words)[:60]})"
    if lines[0] != ["ply"] or encoding is None:
        return "a PLY header without its ply and format lines"
    names = [name for name, _, _ in elements]
    if "vertex" not in names:
        return None  # no points: an empty scan
    through_vertex = elements[: names.index("vertex") + 1]
    if any(words[1] == "list" for _, _, properties in through_vertex for words in properties):
        # Rows of varying length before the points end: their extent is unknown until read.
        return "list properties in or before the PLY vertex element"
    # Open3D's tensor reader skips coordinates of other types, and fills a skipped or missing
    # one with whatever memory held.
    types = {words[2]: words[1] for words in through_vertex[-1][2]}
    missing = [axis for axis in "xyz" if axis not in types]
    if missing:
        return f"its vertex element has no {'/'.join(missing)} property"
    unread = sorted({types[axis] for axis in "xyz"} - set(_PLY_COORDINATE_TYPES))
    if unread:
        return f"its coordinates are {'/'.join(unread)}, which Open3D does not read (it reads {', '.join(_PLY_COORDINATE_TYPES)})"
    if encoding == "ascii":
        earlier = sum(count for _, count, _ in through_vertex[:-1])
        _, count, properties = through_vertex[-1]
        return _ascii_rows_problem(path, start, earlier, count, len(properties))
    needed = sum(count * sum(_PLY_TYPE_BYTES[w[1]] for w in properties) for _, count, properties in through_vertex)
    for _, count, properties in elements[len(through_vertex) :]:
        # At least the count of each list, whatever its entries.
        needed += count * sum(_PLY_TYPE_BYTES[w[2] if w[1] == "list" else w[1]] for w in properties)
    if needed > size - start:
        return f"its header promises more data than its {size} bytes hold"
    return None


def _ascii_rows_problem(path: Path, start: int, skip: int, rows: int, values: int) -> str | None:
    """Why the ASCII data from byte ``start`` do not hold, after ``skip`` lines, ``rows`` lines
    of ``values`` numbers each; None when they do."""
    if rows * values * _MIN_ASCII_VALUE_BYTES - 1 > path.stat().st_size - start:
        return f"its header promises {rows} points, more than its {path.stat().st_size} bytes can hold"
    with path.open("rb") as stream:
        stream.seek(start)
        lines = stream.read().splitlines()[skip : skip + rows]
    if len(lines) < rows:
        return f"its data end after {len(lines)} of the {rows} points its header promises"
    try:
        # numpy's parser, not a Python loop over the points: it names the row where the count
        # of values changes or a value is not a number.
        parsed = np.loadtxt(io.StringIO(b"\n".join(lines).decode("latin-1")), dtype=np.float64, ndmin=2, comments=None)
    except ValueError as error:
        return f"its data are not {values} numbers a point ({' '.join(str(error).split())[:80]})"
    if parsed.shape != (rows, values):
        return f"its data hold {parsed.shape[0]} points of {parsed.shape[1]} values, not {rows} of {values}"
    return None


def read_cloud_file(path: Path, index: int, stamp_ns: int) -> tuple[Scan, list[str], str | None]:
    """One ``.pcd``/``.ply`` file as a scan, the fields it had, and how its time was read;
    :class:`InputError` for a file that cannot be read as a cloud."""
    # Damaged files hold signalling NaNs and values out of float32/int32 range: their casts
    # are what they are (such points are dropped), not numpy warnings on stderr.
    with np.errstate(invalid="ignore", over="ignore"):
        return _read_cloud_file(path, index, stamp_ns)


def _read_cloud_file(path: Path, index: int, stamp_ns: int) -> tuple[Scan, list[str], str | None]:
    import open3d as o3d

    problem = cloud_file_problem(path)
    if problem is not None:
        raise InputError(f"{path.name} is not a readable {path.suffix} cloud: {problem}")
    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.t.io.read_point_cloud(str(path))
    except RuntimeError as error:  # Open3D's readers raise RuntimeError for damaged files
        reason = " ".join(re.sub(r"\x1b\[[0-9;]*m", "", str(error)).split())
        raise InputError(f"{path.name} is not a readable {path.suffix} cloud: {reason}") from None
    names = _attribute_names(cloud)
    empty = Scan(index=index, stamp_ns=stamp_ns, points=np.zeros((0, 3)))
    if "positions" not in names:
        return empty, [], None
    points = cloud.point["positions"].numpy().astype(np.float64).reshape(-1, 3)
    if len(points) == 0:
        return empty, ["x", "y", "z"], None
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
        if not usable_point_times(time):
            time, time_reading = None, unusable_times_note(time_name)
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
        # The first file is read up front to tell the fields; a damaged one is skipped when
        # iterating, so it does not decide here either.
        try:
            _, fields, _ = read_cloud_file(self.files[0], 0, 0)
        except InputError:
            fields = []
        self.info.fields = fields or ["x", "y", "z"]

    def __len__(self) -> int:
        return len(self.files)

    def _raw_scans(self) -> Iterator[tuple[str, Scan]]:
        for position, file in enumerate(self.files):
            try:
                scan, _, time_reading = read_cloud_file(file, position, int(self.stamps_ns[position]))
            except InputError as error:
                self._warn_skipped(file.name, str(error).removeprefix(f"{file.name} ").removeprefix("is "))
                continue
            if time_reading:
                self.warn(time_reading)
            yield file.name, scan
