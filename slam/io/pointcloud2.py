"""``sensor_msgs/PointCloud2`` <-> :class:`~slam.types.Scan`, with numpy structured dtypes.

Decoding honours everything a PointCloud2 header can say about its byte layout: per-field
``offset``/``datatype``/``count``, ``point_step`` larger than the fields (padding), ``row_step``
larger than ``width * point_step`` (row padding, organised clouds), and ``is_bigendian``.
Only the fields loopmap uses are put in the structured dtype, so unknown or overlapping
driver-specific fields never get in the way.

Points that carry no measurement are dropped, together with their intensity/ring/time values
(the arrays stay aligned): non-finite coordinates (``is_dense=false`` clouds mark no-return
with NaN; inf is treated the same) and points exactly at the origin, which Ouster drivers emit
for no-return beams in organised clouds.

Per-point time is normalised to float64 seconds relative to the header stamp; see
:func:`normalise_point_time` for the unit heuristics.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from slam.errors import InputError
from slam.geometry import squared_norms
from slam.types import Scan

# sensor_msgs/PointField datatype constants -> numpy type characters (endianness added later).
POINTFIELD_DTYPES: dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}
POINTFIELD_UINT16 = 4
POINTFIELD_FLOAT32 = 7

# Driver field names, in order of preference (first present wins).  Ouster publishes both
# ``intensity`` (return strength) and ``reflectivity`` (calibrated); the former is what most
# pipelines call intensity, so it wins.
INTENSITY_NAMES = ("intensity", "intensities", "reflectivity", "reflectance", "i")
RING_NAMES = ("ring", "channel", "line", "laser_id", "ring_id", "scan_id")
TIME_NAMES = (
    "time",
    "t",
    "timestamp",
    "time_stamp",
    "offset_time",
    "time_offset",
    "point_time",
    "ts",
)

# A LiDAR sweep (or a Livox integration window) lasts well under this: float times spanning
# more cannot be seconds, and times further than this from 0 are not offsets from the stamp.
MAX_SWEEP_DURATION_S = 1.0
# How per-point times read when a driver follows the usual conventions; any other reading
# comes from the unit heuristics and deserves a line in ``SourceInfo.warnings``.
CONVENTIONAL_TIME_READINGS = (
    "integer nanoseconds relative to the header stamp",
    "seconds relative to the header stamp",
)


@dataclass(frozen=True)
class CloudLayout:
    """Which PointCloud2 fields a cloud's x/y/z/intensity/ring/time come from."""

    all_fields: tuple[str, ...]
    intensity: str | None
    ring: str | None
    time: str | None

    @property
    def used_fields(self) -> list[str]:
        """The fields loopmap reads, x y z first: what ``SourceInfo.fields`` reports."""
        optional = [name for name in (self.intensity, self.ring, self.time) if name]
        return ["x", "y", "z", *optional]


def _field_table(msg: Any) -> dict[str, tuple[int, int, int]]:
    """``name -> (offset, datatype, count)``; first occurrence wins, nameless padding skipped."""
    table: dict[str, tuple[int, int, int]] = {}
    for field in msg.fields:
        if field.name and field.name not in table:
            table[field.name] = (int(field.offset), int(field.datatype), max(int(field.count), 1))
    return table


def _pick(table: dict[str, tuple[int, int, int]], names: tuple[str, ...]) -> str | None:
    """First of ``names`` present with a known datatype."""
    for name in names:
        if name in table and table[name][1] in POINTFIELD_DTYPES:
            return name
    return None


def cloud_layout(msg: Any) -> CloudLayout:
    """Find the fields of a PointCloud2 loopmap reads, or raise :class:`InputError`."""
    table = _field_table(msg)
    missing = [axis for axis in ("x", "y", "z") if axis not in table]
    if missing:
        raise InputError(
            f"PointCloud2 has no {'/'.join(missing)} field (fields: {', '.join(table) or 'none'})"
        )
    for axis in ("x", "y", "z"):
        if table[axis][1] not in POINTFIELD_DTYPES:
            raise InputError(f"PointCloud2 field {axis!r} has unknown datatype {table[axis][1]}")
    return CloudLayout(
        all_fields=tuple(table),
        intensity=_pick(table, INTENSITY_NAMES),
        ring=_pick(table, RING_NAMES),
        time=_pick(table, TIME_NAMES),
    )


def _structured_dtype(msg: Any, layout: CloudLayout) -> np.dtype:
    """A dtype of itemsize ``point_step`` holding only the used fields at their offsets."""
    table = _field_table(msg)
    byte_order = ">" if msg.is_bigendian else "<"
    point_step = int(msg.point_step)
    if point_step > max(len(msg.data), 1):
        # Also what keeps a damaged point_step (up to 4 GiB) from becoming a dtype's itemsize.
        raise InputError(f"PointCloud2 point_step {point_step} is larger than its {len(msg.data)} bytes of data")
    names, formats, offsets = [], [], []
    for name in layout.used_fields:
        # Of a multi-count field only the first element is read: for x/y/z/intensity/ring/
        # time a count > 1 is a driver oddity, and the first element is the value.
        offset, datatype, _ = table[name]
        base = np.dtype(byte_order + POINTFIELD_DTYPES[datatype])
        if offset + base.itemsize > point_step:
            raise InputError(
                f"PointCloud2 field {name!r} (offset {offset}, {base.itemsize} bytes) "
                f"lies outside point_step {point_step}"
            )
        names.append(name)
        formats.append(base)
        offsets.append(offset)
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )


def _point_records(msg: Any, dtype: np.dtype) -> np.ndarray:
    """The ``height * width`` point records as a flat structured array (a view when possible)."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    data = np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8)
    n_points = height * width
    if n_points == 0:
        return np.zeros(0, dtype=dtype)
    row_bytes = width * point_step
    # Some writers leave row_step at 0 for unorganised clouds; the rows are then contiguous.
    if row_step < row_bytes:
        if row_step != 0 and height > 1:
            raise InputError(f"PointCloud2 row_step {row_step} < width*point_step {row_bytes}")
        row_step = row_bytes
    needed = (height - 1) * row_step + row_bytes
    if len(data) < needed:
        raise InputError(
            f"PointCloud2 data has {len(data)} bytes, {height}x{width} points of "
            f"{point_step} bytes need {needed}"
        )
    if row_step == row_bytes:
        return np.frombuffer(data, dtype=dtype, count=n_points)
    # Padded rows: drop each row's tail, then reinterpret the packed bytes.
    padded = np.lib.stride_tricks.as_strided(data, shape=(height, row_bytes), strides=(row_step, 1))
    return np.ascontiguousarray(padded).reshape(-1).view(dtype)


def normalise_point_time(raw: np.ndarray, stamp_ns: int) -> tuple[np.ndarray, str]:
    """Per-point times -> float64 seconds relative to the header stamp, and how they were read.

    Drivers disagree on unit and origin, so both are inferred:

    * integer fields are nanoseconds relative to the header stamp.  That is what the integer
      drivers do (Ouster ``t`` uint32, Livox ``offset_time`` uint32), and a 32-bit integer
      cannot hold an absolute time in ns anyway.
    * float fields: the **unit** comes from the span of the values.  The points of one
      message cover one sweep (or a Livox integration window), well under
      :data:`MAX_SWEEP_DURATION_S`; so the unit is the largest of s, ms, us, ns that makes
      the span fit (Velodyne/Hesai/Robosense seconds stay seconds; a span of 1e8 is ns).
      Then the **origin**: values within a sweep of zero are offsets from the header stamp
      (Velodyne ``time``, also negative when the stamp is the sweep's end); values within a
      sweep of the header stamp are absolute readings of the same clock (Hesai/Robosense
      float64 ``timestamp`` in s, Livox ROS 2 driver ``timestamp`` in ns) and get the stamp
      subtracted.  Anything else is a clock unrelated to the stamp (sensor time since boot,
      a PTP clock out of sync with ROS time): the times are made relative to the earliest
      point, i.e. the stamp is taken as the sweep start.

    A genuine sweep longer than 1 s in seconds would be misread as ms; no spinning LiDAR is
    that slow.  The decision uses all finite values of the message, so it is consistent
    within a sweep.
    """
    if raw.dtype.kind in "iu":
        return raw.astype(np.float64) * 1e-9, "integer nanoseconds relative to the header stamp"
    values = raw.astype(np.float64)
    finite_mask = np.isfinite(values)
    # The common all-finite message is read in place: no copy of its finite values.
    finite = values if finite_mask.all() else values[finite_mask]
    if finite.size == 0:
        return values, "seconds relative to the header stamp"
    lowest, highest = float(finite.min()), float(finite.max())
    span = highest - lowest
    units = ((1.0, "seconds"), (1e-3, "milliseconds"), (1e-6, "microseconds"))
    scale, unit = next(
        ((s, u) for s, u in units if span * s <= MAX_SWEEP_DURATION_S), (1e-9, "nanoseconds")
    )
    # The median lies between the extremes: when both are within a sweep of zero, so is it,
    # and the sort it takes is spared (a quarter of reading a message's times).
    if max(abs(lowest), abs(highest)) * scale <= MAX_SWEEP_DURATION_S:
        typical = 0.0
    else:
        typical = float(np.median(finite)) * scale
    if abs(typical) <= MAX_SWEEP_DURATION_S:
        return (values if scale == 1.0 else values * scale), f"{unit} relative to the header stamp"

    stamp_sec, stamp_nsec = divmod(int(stamp_ns), 1_000_000_000)
    if abs(typical - (stamp_sec + stamp_nsec * 1e-9)) <= MAX_SWEEP_DURATION_S:
        # Subtract the stamp in the field's own unit, whole seconds first: with float64 values
        # near 1.7e9 s or 1.7e18 ns this keeps the sub-microsecond part of each time.
        relative = (values - stamp_sec / scale) - stamp_nsec * 1e-9 / scale
        how = f"absolute {unit}"
        if raw.dtype.itemsize < 8:
            how += " (float32 cannot resolve absolute times: expect coarse per-point times)"
        return relative * scale, how
    earliest = lowest
    return (values - earliest) * scale, (
        f"{unit} on a clock unrelated to the header stamp, made relative to the earliest point"
    )


def valid_point_mask(points: np.ndarray) -> np.ndarray:
    """Points that are measurements: finite and not exactly at the origin (no-return)."""
    # One squared norm flags both (inf and nan propagate; beyond 1e154 m it overflows, which
    # no measurement reaches).
    squared = squared_norms(points)
    return np.isfinite(squared) & (squared > 0.0)


def decode_pointcloud2(msg: Any, index: int, stamp_ns: int) -> Scan:
    """Decode a deserialised ``sensor_msgs/PointCloud2`` (ROS 1 or ROS 2) into a :class:`Scan`.

    ``stamp_ns`` is the header stamp the per-point times are made relative to.  The scan
    keeps only points with finite, non-origin coordinates; it may be empty.
    Raises :class:`InputError` when the message layout is unusable.
    """
    scan, _ = decode_pointcloud2_with_notes(msg, index, stamp_ns)
    return scan


UNUSABLE_TIMES = "non-finite or spanning more than a sweep"


def usable_point_times(time: np.ndarray) -> bool:
    """Whether normalised per-point times can deskew a sweep: all finite, within a sweep of
    the stamp and spanning at most one (damaged data give NaN or values of 1e30)."""
    if time.size == 0:
        return True
    lowest, highest = float(time.min()), float(time.max())
    return (
        np.isfinite(lowest) and np.isfinite(highest)
        and highest - lowest <= MAX_SWEEP_DURATION_S
        and max(abs(lowest), abs(highest)) <= 2 * MAX_SWEEP_DURATION_S
    )


def unusable_times_note(field: str) -> str:
    return f"per-point time field {field!r} is {UNUSABLE_TIMES} in some scans: those scans are not deskewed"


def time_reading_note(field: str, how: str) -> str | None:
    """A line for ``SourceInfo.warnings`` when per-point times were read unconventionally."""
    if how in CONVENTIONAL_TIME_READINGS:
        return None
    return f"per-point time field {field!r} read as {how}"


def decode_pointcloud2_with_notes(msg: Any, index: int, stamp_ns: int) -> tuple[Scan, str | None]:
    """:func:`decode_pointcloud2`, and a note when the time field needed unit heuristics."""
    # Damaged data hold signalling NaNs and values no float32/int32 holds: their casts are
    # what they are (the points are dropped), not a line of numpy warnings on stderr each.
    with np.errstate(invalid="ignore", over="ignore"):
        return _decode(msg, index, stamp_ns)


def _decode(msg: Any, index: int, stamp_ns: int) -> tuple[Scan, str | None]:
    layout = cloud_layout(msg)
    records = _point_records(msg, _structured_dtype(msg, layout))

    xyz = np.empty((len(records), 3), dtype=np.float64)
    # astype converts from the declared byte order, so big-endian data is swapped correctly.
    for column, axis in enumerate(("x", "y", "z")):
        xyz[:, column] = records[axis]
    valid = valid_point_mask(xyz)
    # The common dense case avoids copying every field a second time.
    keep = slice(None) if valid.all() else valid

    intensity = ring = time = None
    time_note = None
    if layout.intensity:
        intensity = records[layout.intensity][keep].astype(np.float32)
    if layout.ring:
        ring = records[layout.ring][keep].astype(np.int32)
    if layout.time:
        time, how = normalise_point_time(records[layout.time][keep], stamp_ns)
        time_note = time_reading_note(layout.time, how)
        if not usable_point_times(time):
            time, time_note = None, unusable_times_note(layout.time)
    scan = Scan(
        index=index,
        stamp_ns=int(stamp_ns),
        points=xyz[keep],
        intensity=intensity,
        ring=ring,
        time=time,
    )
    return scan, time_note


def header_stamp_ns(msg: Any) -> int:
    """Header stamp of a ROS 1 or ROS 2 message in integer nanoseconds."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_header(typestore: Any, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
    """A ``std_msgs/msg/Header`` of ``typestore`` (ROS 1 headers also get ``seq``)."""
    header_type = typestore.types["std_msgs/msg/Header"]
    time_type = typestore.types["builtin_interfaces/msg/Time"]
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    kwargs: dict[str, Any] = {"stamp": time_type(sec=sec, nanosec=nanosec), "frame_id": frame_id}
    if "seq" in header_type.__dataclass_fields__:
        kwargs["seq"] = int(seq) & 0xFFFFFFFF
    return header_type(**kwargs)


def encode_pointcloud2(
    scan: Scan,
    typestore: Any,
    frame_id: str = "lidar",
    msgtype: str = "sensor_msgs/msg/PointCloud2",
) -> Any:
    """A PointCloud2 of ``typestore`` holding ``scan`` as an unorganised little-endian cloud.

    Fields: x y z (float32), intensity (float32), ring (uint16), time (float32 seconds
    relative to the header stamp) -- the optional ones only when the scan has them.  Each
    field sits at a multiple of its size so readers that map the buffer directly are happy.
    """
    columns: list[tuple[str, int, np.ndarray]] = [
        ("x", POINTFIELD_FLOAT32, scan.points[:, 0]),
        ("y", POINTFIELD_FLOAT32, scan.points[:, 1]),
        ("z", POINTFIELD_FLOAT32, scan.points[:, 2]),
    ]
    if scan.intensity is not None:
        columns.append(("intensity", POINTFIELD_FLOAT32, scan.intensity))
    if scan.ring is not None:
        columns.append(("ring", POINTFIELD_UINT16, scan.ring))
    if scan.time is not None:
        columns.append(("time", POINTFIELD_FLOAT32, scan.time))

    names, formats, offsets = [], [], []
    offset = 0
    for name, datatype, _ in columns:
        base = np.dtype("<" + POINTFIELD_DTYPES[datatype])
        offset = -(-offset // base.itemsize) * base.itemsize  # align to the field's size
        names.append(name)
        formats.append(base)
        offsets.append(offset)
        offset += base.itemsize
    point_step = -(-offset // 4) * 4  # keep every point 4-byte aligned
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )

    # np.zeros so padding bytes are deterministic (identical input -> identical bag bytes).
    records = np.zeros(len(scan.points), dtype=dtype)
    for name, _, values in columns:
        records[name] = values

    field_type = typestore.types["sensor_msgs/msg/PointField"]
    cloud_type = typestore.types[msgtype]
    return cloud_type(
        header=make_header(typestore, scan.stamp_ns, frame_id, seq=scan.index),
        height=1,
        width=len(records),
        fields=[
            field_type(name=name, offset=off, datatype=datatype, count=1)
            for (name, datatype, _), off in zip(columns, offsets, strict=True)
        ],
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * len(records),
        data=records.view(np.uint8).reshape(-1).copy(),
        is_dense=True,
    )
