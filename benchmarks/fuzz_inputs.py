"""Fuzz campaign: broken inputs of every kind given to `map build` (and the other commands).

    nice -n 10 .venv/bin/python benchmarks/fuzz_inputs.py --cases 1000 --seed 0 --out /tmp/fuzz --jobs 2
    .venv/bin/python benchmarks/fuzz_inputs.py --cases 100 --mode reader   # in-process, the readers only
    ... --numbers 193,216 --keep --runner subprocess   # some cases again, as new `map` processes

Base inputs are small bags and scan folders written by loopmap's own writer
(:mod:`slam.io.writer`) from the first real scans of ``shared/data/real/balm_ouster`` (thinned,
so a case takes a second or two): rosbag2 mcap and sqlite3 folders, bare ``.mcap`` in the ROS 2
and the ROS 1 profile, a ROS 1 ``.bag``, a KITTI ``.bin`` folder and ``.pcd`` / ``.ply`` folders.
Each case mutates one of them: byte by byte (truncation, bit flips, zeroed, repeated, spliced
or garbage blocks, wrong CRCs, length fields claiming terabytes, sqlite pages, where the kind
has them); a bag's files and folder (metadata.yaml fields, missing, doubled or foreign data
files, a bare file renamed, emptied or beside another); message by message through the writer
(NaN/inf/huge coordinates, empty clouds, short data, layouts out of range, fields missing or of
other types, per-point times in other units, broken stamps, mixed sizes, several cloud topics,
other message types); or scan files (PCD/PLY encodings and headers, KITTI sizes and times).
Further cases give broken map databases (bytes, or members changed, dropped, added or swapped
from another map, re-signed so that the checks behind the content hash answer) to `map db
info` / `map relocalize` / `map merge`, broken trajectories to `map eval-trajectory` and broken
YAML to `--config`.

Every case runs as a `map` command under a memory limit (RLIMIT_AS, ``--memory-gib``) and a
timeout proportional to its input's size: by default forked from a worker that imported the
commands' modules once (``--runner subprocess``: a new process, as a user runs it, three times
the CPU), and ends in one of:

``ok``        exit 0, nothing lost (or lost with a warning: ``ok-warned``);
``error``     exit 2 with exactly one stderr line starting ``error:``;
``silent``    exit 0 with fewer scans than the input has messages and no warning;
``noisy``     exit 2 with more than the one line;
``traceback`` a Python traceback on stderr; ``hang`` the timeout; ``killed`` a signal / MemoryError;
``other``     any other exit status.

The targets: no ``traceback``, ``hang``, ``killed``, ``silent``, ``noisy`` or ``other``.  A cheap
invocation keeps the campaign short (``--no-report --quiet``); no default is changed for it.
``--mode reader`` runs only :func:`slam.io.open_source` and the iteration over every scan,
in this process (what ``tests/test_fuzz.py`` runs): ``ok``/``ok-warned``/``error``/``silent``/
``traceback`` (any exception other than ``InputError``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import resource
import shutil
import signal
import struct
import subprocess
import sys
import time
import zipfile
from collections import Counter, defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
REAL = REPO.parent / "shared" / "data" / "real"
BALM = REAL / "balm_ouster" / "bag"

BAG_KINDS = ("rosbag2-mcap", "rosbag2-sqlite3", "mcap-ros2", "mcap-ros1", "ros1-bag")
FOLDER_KINDS = ("kitti", "pcd", "ply")
INPUT_KINDS = BAG_KINDS + FOLDER_KINDS
OTHER_KINDS = ("db-info", "relocalize-db", "merge-db", "relocalize-query", "eval-trajectory", "config")
BASE_SCANS = 6
THIN = 8  # every 8th point of a real scan: ~1,500 points, a second per build
TOPIC = "/points"
FAILURES = ("traceback", "hang", "killed", "silent", "noisy", "other")


# -- base inputs ------------------------------------------------------------------------------

def base_scans(count: int = BASE_SCANS, thin: int = THIN) -> list:
    """The first ``count`` real scans of the balm bag, every ``thin``-th point."""
    import itertools

    from slam.io import open_source
    from slam.types import Scan

    scans = []
    for scan in itertools.islice(open_source(BALM), count):
        keep = slice(None, None, thin)
        scans.append(Scan(scan.index, scan.stamp_ns, scan.points[keep], scan.intensity[keep]))
    return scans


def bag_storage(kind: str) -> str:
    return {"rosbag2-mcap": "mcap", "mcap-ros2": "mcap", "rosbag2-sqlite3": "sqlite3",
            "ros1-bag": "ros1", "mcap-ros1": "mcap-ros1"}[kind]


def write_messages(path: Path, kind: str, entries: list[tuple[str, str, int, Callable[[Any], Any]]]) -> Path:
    """A bag of ``kind`` at ``path`` holding ``(topic, msgtype, log time, make(typestore))``
    messages in the given order, written with :class:`slam.io.writer.BagSink`; returns the input
    path to give `map build`."""
    from slam.io.writer import BagSink

    storage = bag_storage(kind)
    target = {"ros1-bag": path / "in.bag", "mcap-ros1": path / "in.mcap"}.get(kind, path / "bag")
    path.mkdir(parents=True, exist_ok=True)
    sink = BagSink(target, storage)
    connections: dict[str, Any] = {}
    for topic, msgtype, _, _ in entries:
        if topic not in connections:
            connections[topic] = sink.add_topic(topic, msgtype)
    for topic, msgtype, log_time, make in entries:
        message = make(sink.typestore)
        data = (sink.typestore.serialize_ros1 if sink.ros1 else sink.typestore.serialize_cdr)(message, msgtype)
        sink.writer.write(connections[topic], int(log_time), data)
    sink.close()
    if kind == "mcap-ros2":  # the bare file, out of its rosbag2 folder
        (mcap,) = target.glob("*.mcap")
        shutil.move(str(mcap), path / "in.mcap")
        shutil.rmtree(target)
        return path / "in.mcap"
    return target


def write_kitti(path: Path, scans: list, times: list[float] | None = None) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for number, scan in enumerate(scans):
        values = np.zeros((len(scan.points), 4), np.float32)
        values[:, :3] = scan.points
        if scan.intensity is not None:
            values[:, 3] = scan.intensity
        values.tofile(path / f"{number:06d}.bin")
    if times is not None:
        (path / "times.txt").write_text("".join(f"{t!r}\n" for t in times))
    return path


def cloud_file_bytes(suffix: str, columns: list[tuple[str, np.ndarray]], count: int | None = None) -> bytes:
    """A binary little-endian .pcd or .ply file of named columns (their dtypes as given)."""
    n = len(columns[0][1]) if columns else 0
    declared = n if count is None else count
    record = np.zeros(n, dtype=[(name, values.dtype) for name, values in columns])
    for name, values in columns:
        record[name] = values
    if suffix == ".pcd":
        kind = {"f": "F", "i": "I", "u": "U"}
        header = (
            "# .PCD v0.7\nVERSION 0.7\n"
            f"FIELDS {' '.join(n for n, _ in columns)}\n"
            f"SIZE {' '.join(str(v.dtype.itemsize) for _, v in columns)}\n"
            f"TYPE {' '.join(kind[v.dtype.kind] for _, v in columns)}\n"
            f"COUNT {' '.join('1' for _ in columns)}\n"
            f"WIDTH {declared}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {declared}\nDATA binary\n"
        )
    else:
        names = {"f4": "float", "f8": "double", "i2": "short", "u2": "ushort", "i1": "char",
                 "u1": "uchar", "i4": "int", "u4": "uint"}
        properties = "".join(f"property {names[v.dtype.str[1:]]} {n}\n" for n, v in columns)
        header = (
            f"ply\nformat binary_little_endian 1.0\nelement vertex {declared}\n{properties}end_header\n"
        )
    return header.encode() + record.tobytes()


def scan_columns(scan, dtype: str = "<f4") -> list[tuple[str, np.ndarray]]:
    columns = [(axis, scan.points[:, k].astype(dtype)) for k, axis in enumerate("xyz")]
    if scan.intensity is not None:
        columns.append(("intensity", scan.intensity.astype("<f4")))
    return columns


def write_cloud_folder(path: Path, suffix: str, files: list[bytes]) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for number, data in enumerate(files):
        (path / f"scan_{number}{suffix}").write_bytes(data)
    return path


def cloud_message(scan, **changes: Any) -> Callable[[Any], Any]:
    """``make(typestore)`` of a PointCloud2 of ``scan``, with fields of the message replaced."""
    from slam.io.pointcloud2 import encode_pointcloud2

    def make(typestore: Any) -> Any:
        message = encode_pointcloud2(scan, typestore)
        values = {k: (v(message, typestore) if callable(v) else v) for k, v in changes.items()}
        return dataclasses.replace(message, **values)

    return make


def cloud_entries(scans: list, stamps: list[int] | None = None, **changes: Any) -> list:
    """PointCloud2 entries of ``scans`` in order; the header stamps may differ from the log times."""
    entries = []
    for position, scan in enumerate(scans):
        header_stamp = scan.stamp_ns if stamps is None else stamps[position]
        stamped = dataclasses.replace(scan, stamp_ns=int(header_stamp))
        entries.append((TOPIC, "sensor_msgs/msg/PointCloud2", scan.stamp_ns, cloud_message(stamped, **changes)))
    return entries


# -- message-level mutations (inputs written by the writer) -------------------------------------

def _replace_points(scans: list, rng: random.Random, value: float, share: float) -> list:
    out = []
    for scan in scans:
        points = scan.points.copy()
        if rng.random() < 0.7:
            rows = np.random.default_rng(rng.randrange(1 << 30)).random(len(points)) < share
            points[rows, rng.randrange(3)] = value
        out.append(dataclasses.replace(scan, points=points))
    return out


def _first_points(scan, count: int):
    return dataclasses.replace(scan, points=scan.points[:count], intensity=scan.intensity[:count])


def _fields(layout: list[tuple[str, int, int]]) -> Callable[[Any, Any], Any]:
    """A ``fields`` replacement: ``(name, offset, datatype)`` per field."""
    def make(message: Any, typestore: Any) -> list:
        field_type = typestore.types["sensor_msgs/msg/PointField"]
        return [field_type(name=n, offset=o, datatype=d, count=1) for n, o, d in layout]
    return make


def _packed(scan, layout: list[tuple[str, str]], extra_time: np.ndarray | None = None) -> tuple[bytes, list, int]:
    """Data, (name, offset, datatype) fields and point_step of ``scan`` packed as ``layout``
    (name, numpy type) columns: x/y/z/intensity come from the scan, ``time`` from extra_time."""
    codes = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    names, formats, offsets, fields, offset = [], [], [], [], 0
    for name, code in layout:
        base = np.dtype("<" + code)
        offset = -(-offset // base.itemsize) * base.itemsize
        names.append(name); formats.append(base); offsets.append(offset)
        fields.append((name, offset, codes[code] if code in codes else 7))
        offset += base.itemsize
    step = -(-offset // 4) * 4
    records = np.zeros(len(scan.points), np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step}))
    for name, code in layout:
        if name in "xyz":
            values = scan.points[:, "xyz".index(name)]
            if code[0] in "iu":
                values = np.clip(values * 100, -30000, 30000)  # centimetres
        elif name == "intensity":
            values = np.clip(scan.intensity, 0, 255)
        else:
            values = extra_time
        records[name] = values
    return records.tobytes(), fields, step


def _layout_entries(scans: list, layout: list[tuple[str, str]], times: Callable[[Any, int], np.ndarray] | None = None) -> list:
    entries = []
    for position, scan in enumerate(scans):
        extra = times(scan, position) if times else None
        data, fields, step = _packed(scan, layout, extra)
        n = len(scan.points)
        entries.append((TOPIC, "sensor_msgs/msg/PointCloud2", scan.stamp_ns, cloud_message(
            scan, fields=_fields(fields), point_step=step, row_step=step * n,
            data=np.frombuffer(data, np.uint8).copy(), width=n,
        )))
    return entries


def message_mutations() -> dict[str, Callable[[list, random.Random], tuple[list, dict]]]:
    """name -> (scans, rng) -> (entries, expectations); expectations may hold ``args`` (extra
    command-line arguments) and ``messages`` (the number of cloud messages, when it differs)."""
    f4, u2 = 7, 4
    xyz_i = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")]

    def sweep(scan, _):
        return np.linspace(0.0, 0.1, len(scan.points))

    def stamps(scans, rule):
        return [int(rule(k, s.stamp_ns, scans)) for k, s in enumerate(scans)]

    def some(rng, n):
        return set(rng.sample(range(n), max(1, n // 3)))

    # The last stamp a ROS 2 header holds (int32 seconds): 2038, decades after the recording.
    far_future = (2**31 - 1) * 10**9

    def far_one(rng, scans):
        far = rng.randrange(len(scans))
        return lambda k, st, _: far_future - 10**9 if k == far else st

    def empty_some(scans, rng):
        chosen = some(rng, len(scans))
        return [dataclasses.replace(s, points=s.points[:0], intensity=s.intensity[:0]) if k in chosen else s
                for k, s in enumerate(scans)]

    table: dict[str, Callable[[list, random.Random], tuple[list, dict]]] = {
        "nan-points": lambda s, r: (cloud_entries(_replace_points(s, r, np.nan, r.random())), {}),
        "inf-points": lambda s, r: (cloud_entries(_replace_points(s, r, r.choice([np.inf, -np.inf]), r.random())), {}),
        "huge-points": lambda s, r: (cloud_entries(_replace_points(s, r, r.choice([1e30, -1e38, 3e38, 1e12]), r.random())), {}),
        "all-nan": lambda s, r: (cloud_entries([dataclasses.replace(x, points=x.points * np.nan) for x in s]), {}),
        "empty-some": lambda s, r: (cloud_entries(empty_some(s, r)), {}),
        "empty-all": lambda s, r: (cloud_entries([dataclasses.replace(x, points=x.points[:0], intensity=x.intensity[:0]) for x in s]), {}),
        "data-short": lambda s, r: (cloud_entries(s, data=lambda m, t: m.data[: r.randrange(len(m.data))]), {}),
        "data-long": lambda s, r: (cloud_entries(s, data=lambda m, t: np.concatenate([m.data, np.zeros(r.randrange(1, 999), np.uint8)])), {}),
        "point-step-small": lambda s, r: (cloud_entries(s, point_step=r.choice([0, 1, 4, 8])), {}),
        "point-step-huge": lambda s, r: (cloud_entries(s, point_step=r.choice([2**31, 2**32 - 1, 10**6])), {}),
        "row-step-odd": lambda s, r: (cloud_entries(s, row_step=r.choice([0, 1, 2**32 - 1]), height=r.choice([1, 2, 3])), {}),
        "width-huge": lambda s, r: (cloud_entries(s, width=r.choice([2**32 - 1, 10**9]), height=r.choice([1, 2**20])), {}),
        "offset-out-of-range": lambda s, r: (cloud_entries(s, fields=_fields([("x", r.choice([16, 1000, 2**32 - 1]), f4), ("y", 4, f4), ("z", 8, f4)])), {}),
        "missing-x": lambda s, r: (cloud_entries(s, fields=_fields([("y", 4, f4), ("z", 8, f4), ("intensity", 12, f4)])), {}),
        "no-fields": lambda s, r: (cloud_entries(s, fields=[]), {}),
        "unknown-datatype": lambda s, r: (cloud_entries(s, fields=_fields([("x", 0, r.choice([0, 9, 99])), ("y", 4, f4), ("z", 8, f4), ("intensity", 12, r.choice([0, 99]))])), {}),
        "duplicate-fields": lambda s, r: (cloud_entries(s, fields=_fields([("x", 0, f4), ("x", 4, f4), ("y", 4, f4), ("z", 8, f4), ("", 12, u2)])), {}),
        "x-float64": lambda s, r: (_layout_entries(s, [("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4")]), {}),
        "xyz-int16": lambda s, r: (_layout_entries(s, [("x", "i2"), ("y", "i2"), ("z", "i2"), ("intensity", "u1")]), {}),
        "intensity-uint8": lambda s, r: (_layout_entries(s, [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "u1")]), {}),
        "time-ns-uint32": lambda s, r: (_layout_entries(s, xyz_i + [("t", "u4")], lambda sc, k: sweep(sc, k) * 1e9), {}),
        "time-us-float": lambda s, r: (_layout_entries(s, xyz_i + [("time", "f4")], lambda sc, k: sweep(sc, k) * 1e6), {}),
        "time-absolute-s": lambda s, r: (_layout_entries(s, xyz_i + [("timestamp", "f8")], lambda sc, k: sc.stamp_ns * 1e-9 + sweep(sc, k)), {}),
        "time-absolute-ns": lambda s, r: (_layout_entries(s, xyz_i + [("timestamp", "f8")], lambda sc, k: sc.stamp_ns + sweep(sc, k) * 1e9), {}),
        "time-garbage": lambda s, r: (_layout_entries(s, xyz_i + [("time", "f4")], lambda sc, k: np.random.default_rng(k).normal(0, 1e30, len(sc.points)) * r.choice([1, np.nan])), {}),
        "stamps-duplicated": lambda s, r: (cloud_entries(s, stamps(s, lambda k, st, sc: sc[max(k - 1, 0)].stamp_ns if k % 2 else st)), {}),
        "stamps-equal": lambda s, r: (cloud_entries(s, stamps(s, lambda k, st, sc: sc[0].stamp_ns)), {}),
        "stamps-decreasing": lambda s, r: (cloud_entries(s, stamps(s, lambda k, st, sc: sc[-1 - k].stamp_ns)), {}),
        "stamps-shuffled": lambda s, r: (cloud_entries(s, r.sample([x.stamp_ns for x in s], len(s))), {}),
        "stamps-zero": lambda s, r: (cloud_entries(s, [0] * len(s)), {}),
        "stamps-far-future": lambda s, r: (cloud_entries(s, stamps(s, far_one(r, s))), {}),
        "stamps-all-far-future": lambda s, r: (cloud_entries(s, stamps(s, lambda k, st, sc: far_future - (len(sc) - k) * 10**8)), {}),
        "mixed-sizes": lambda s, r: (cloud_entries([_first_points(x, r.choice([1, 3, 50, 100_000])) for x in s]), {}),
        "tiny-scans": lambda s, r: (cloud_entries([_first_points(x, r.randrange(1, 20)) for x in s]), {}),
        "one-scan": lambda s, r: (cloud_entries(s[:1]), {"messages": 1}),
        "big-endian-flag": lambda s, r: (cloud_entries(s, is_bigendian=True), {}),
        "several-cloud-topics": lambda s, r: (
            cloud_entries(s) + [("/other", "sensor_msgs/msg/PointCloud2", x.stamp_ns + 1, cloud_message(x)) for x in s],
            {"args": r.choice([[], ["--topic", TOPIC], ["--topic", "/missing"]])},
        ),
        "other-types-only": lambda s, r: (
            [("/chatter", "std_msgs/msg/String", x.stamp_ns, lambda t: t.types["std_msgs/msg/String"](data="hi")) for x in s],
            {"args": r.choice([[], ["--topic", "/chatter"]])},
        ),
        "other-types-mixed": lambda s, r: (
            cloud_entries(s) + [("/chatter", "std_msgs/msg/String", x.stamp_ns + 7, lambda t: t.types["std_msgs/msg/String"](data="x" * 9)) for x in s],
            {},
        ),
        "no-messages": lambda s, r: ([], {}),
    }
    # a cloud topic without messages: the writer adds topics as messages come, so none here
    return table


def _kitti_like(kind: str, path: Path, scans: list, rng: random.Random, mutation: str) -> tuple[Path, dict]:
    """Folder kinds: the message-level mutations that mean something for scan files."""
    expect: dict = {}
    if mutation in ("nan-points", "inf-points", "huge-points"):
        value = {"nan-points": np.nan, "inf-points": np.inf, "huge-points": 1e30}[mutation]
        scans = _replace_points(scans, rng, value, rng.random())
    elif mutation == "all-nan":
        scans = [dataclasses.replace(x, points=x.points * np.nan) for x in scans]
    elif mutation in ("empty-some", "empty-all"):
        chosen = range(len(scans)) if mutation == "empty-all" else rng.sample(range(len(scans)), 2)
        scans = [dataclasses.replace(x, points=x.points[:0], intensity=x.intensity[:0]) if k in chosen else x
                 for k, x in enumerate(scans)]
    elif mutation == "tiny-scans":
        scans = [dataclasses.replace(x, points=x.points[:3], intensity=x.intensity[:3]) for x in scans]
    elif mutation == "one-scan":
        scans, expect = scans[:1], {"messages": 1}
    if kind == "kitti":
        times = None
        if mutation.startswith("stamps") or mutation.startswith("times"):
            base = [k * 0.1 for k in range(len(scans))]
            times = {
                "stamps-duplicated": [0.0, 0.0] + base[2:],
                "stamps-equal": [1.0] * len(scans),
                "stamps-decreasing": base[::-1],
                "stamps-shuffled": rng.sample(base, len(base)),
                "stamps-zero": [0.0] * len(scans),
                "stamps-far-future": base[:2] + [1e10] + base[3:],
                "stamps-all-far-future": [1e12 + b for b in base],
                "times-negative": [b - 1e3 for b in base],
            }.get(mutation, [float("nan")] * len(scans))
        if mutation == "velodyne-layout":  # sequences/00/{velodyne/*.bin, times.txt}
            times = rng.choice([None, [k * 0.1 for k in range(len(scans))], [0.0] * 2])
            write_kitti(path / "velodyne", scans)
            if times is not None:
                (path / "times.txt").write_text("".join(f"{t!r}\n" for t in times))
            return path, expect
        folder = write_kitti(path, scans, times)
        if mutation == "times-garbage":
            (folder / "times.txt").write_bytes(rng.randbytes(rng.randrange(1, 200)))
        elif mutation == "times-count":
            (folder / "times.txt").write_text("0.0\n0.1\n")
        elif mutation == "bin-odd-size":
            target = folder / "000001.bin"
            target.write_bytes(target.read_bytes()[:-rng.randrange(1, 16)])
        elif mutation == "all-odd-size":
            for target in folder.glob("*.bin"):
                target.write_bytes(target.read_bytes()[: -rng.randrange(1, 16)])
        elif mutation == "zero-byte-file":
            (folder / f"{rng.randrange(len(scans)):06d}.bin").write_bytes(b"")
        elif mutation == "extra-files":
            (folder / "README.txt").write_text("not a scan\n")
            (folder / "calib.bin.txt").write_text("P0: 1 0 0\n")
            (folder / "000099.bin").mkdir()  # a folder named like a scan
        elif mutation == "intensity-nan":
            for target in folder.glob("*.bin"):
                values = np.fromfile(target, "<f4").reshape(-1, 4)
                values[::2, 3] = rng.choice([np.nan, np.inf, -1e38])
                values.tofile(target)
        return folder, expect
    suffix = "." + kind
    if mutation in CLOUD_ONLY_MUTATIONS:
        return _cloud_folder_mutation(suffix, path, scans, rng, mutation), expect
    files = []
    for scan in scans:
        columns = scan_columns(scan)
        if mutation == "x-float64":
            columns = scan_columns(scan, "<f8")
        elif mutation == "xyz-int16":
            columns = [(a, np.clip(scan.points[:, k] * 100, -30000, 30000).astype("<i2")) for k, a in enumerate("xyz")]
        elif mutation == "intensity-uint8":
            columns = columns[:3] + [("intensity", np.clip(scan.intensity, 0, 255).astype("u1"))]
        elif mutation == "missing-x":
            columns = columns[1:]
        elif mutation.startswith("time-"):
            columns.append(("time", (np.linspace(0, 0.1, len(scan.points)) * rng.choice([1, 1e6, 1e9, 1.7e9])).astype("<f8")))
        count = None
        if mutation == "data-short":
            count = len(scan.points) + rng.randrange(1, 10**6)
        elif mutation == "width-huge":
            count = rng.choice([10**12, 2**63 - 1, 2**64 + 5, -5])
        files.append(cloud_file_bytes("." + kind, columns, count))
    return write_cloud_folder(path, "." + kind, files), expect


COMMON_FOLDER_MUTATIONS = (
    "nan-points", "inf-points", "huge-points", "all-nan", "empty-some", "empty-all", "tiny-scans",
    "one-scan",
)
KITTI_MUTATIONS = COMMON_FOLDER_MUTATIONS + (
    "stamps-duplicated", "stamps-equal", "stamps-decreasing", "stamps-shuffled",
    "stamps-zero", "stamps-far-future", "stamps-all-far-future", "times-garbage", "times-count",
    "times-nan", "times-negative", "bin-odd-size", "all-odd-size", "zero-byte-file", "extra-files",
    "intensity-nan", "velodyne-layout",
)
# PCD/PLY files carry no stamps (scan i is i x 0.1 s): their mutations are of the files.
CLOUD_ONLY_MUTATIONS = (
    "ascii", "ascii-garbage", "ascii-short", "compressed", "compressed-lengths", "header-mismatch",
    "count-2", "organised", "unknown-type", "zero-byte-file", "text-file", "mixed-suffixes",
    "folder-named-cloud", "big-endian", "mesh", "list-property",
)
CLOUD_MUTATIONS = COMMON_FOLDER_MUTATIONS + (
    "x-float64", "xyz-int16", "intensity-uint8", "missing-x", "time-units", "data-short", "width-huge",
) + CLOUD_ONLY_MUTATIONS


def _ascii_body(columns: list[tuple[str, np.ndarray]]) -> bytes:
    rows = np.column_stack([values.astype(np.float64) for _, values in columns])
    return "".join(" ".join(f"{v:.7g}" for v in row) + "\n" for row in rows).encode()


def _as_ascii(binary: bytes, columns: list[tuple[str, np.ndarray]]) -> bytes:
    """The binary file ``cloud_file_bytes`` wrote, as its ASCII variant."""
    marker = b"DATA binary\n" if binary.startswith(b"#") else b"end_header\n"
    header = binary[: binary.index(marker) + len(marker)]
    header = header.replace(b"DATA binary", b"DATA ascii").replace(b"binary_little_endian", b"ascii")
    return header + _ascii_body(columns)


def _compressed_pcd(scan) -> bytes:
    """A ``DATA binary_compressed`` PCD of ``scan`` (LZF), written by Open3D."""
    import tempfile

    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud()
    cloud.point["positions"] = o3d.core.Tensor(scan.points.astype(np.float32))
    cloud.point["intensity"] = o3d.core.Tensor(scan.intensity.astype(np.float32).reshape(-1, 1))
    with tempfile.TemporaryDirectory() as folder:
        target = Path(folder) / "c.pcd"
        o3d.t.io.write_point_cloud(str(target), cloud, write_ascii=False, compressed=True)
        return target.read_bytes()


def _cloud_folder_mutation(suffix: str, path: Path, scans: list, rng: random.Random, mutation: str) -> Path:
    """Folders of .pcd/.ply files damaged as files: encodings, headers, folder contents."""
    pcd = suffix == ".pcd"
    other = ".ply" if pcd else ".pcd"
    files: list[bytes] = []
    for number, scan in enumerate(scans):
        columns = scan_columns(scan)
        data = cloud_file_bytes(suffix, columns)
        if mutation in ("ascii", "ascii-garbage", "ascii-short"):
            data = _as_ascii(data, columns)
            if mutation == "ascii-garbage":
                lines = data.split(b"\n")
                first = next(k for k, line in enumerate(lines) if line in (b"DATA ascii", b"end_header")) + 1
                for _ in range(rng.choice([1, 5, 50])):
                    k = rng.randrange(first, len(lines) - 1)
                    words = lines[k].split()
                    if words:
                        words[rng.randrange(len(words))] = rng.choice([b"nan", b"abc", b"1e999", b"--", b"0x1F", b""])
                    lines[k] = b" ".join(words) if rng.random() < 0.8 else b" ".join(words[:-1])
                data = b"\n".join(lines)
            elif mutation == "ascii-short":
                data = data[: len(data) - rng.randrange(1, len(data) // 2)]
        elif mutation in ("compressed", "compressed-lengths"):
            if pcd:
                data = _compressed_pcd(scan)
                if mutation == "compressed-lengths":
                    at = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
                    compressed, uncompressed = struct.unpack_from("<II", data, at)
                    claimed = rng.choice([(2**32 - 1, 2**32 - 1), (compressed, 2**32 - 1), (compressed, 0),
                                          (0, 0), (1, uncompressed), (compressed // 2, uncompressed)])
                    data = data[:at] + struct.pack("<II", *claimed) + data[at + 8 :]
            else:  # PLY has no compression: its counts claim other sizes instead
                data = cloud_file_bytes(suffix, columns, rng.choice([0, 1, len(scan.points) // 2, 2**40]))
        elif mutation == "header-mismatch":
            if pcd:
                header, body = data.split(b"DATA binary\n", 1)
                line = rng.choice([b"SIZE 4 4 4 4", b"TYPE F F F F", b"COUNT 1 1 1 1", b"FIELDS x y z intensity"])
                shorter = b" ".join(line.split()[:-1])
                header = header.replace(line, shorter if rng.random() < 0.7 else line + b" 4")
                data = header + b"DATA binary\n" + body
            else:
                extra = rng.choice([b"property float extra\n", b"property\n", b"property float\n", b"element face\n"])
                data = data.replace(b"end_header\n", extra + b"end_header\n")
        elif mutation == "count-2":
            if pcd:  # intensity counted twice and written twice: a valid file
                doubled = columns + [("intensity2", columns[3][1])]
                data = cloud_file_bytes(suffix, doubled).replace(b"FIELDS x y z intensity intensity2", b"FIELDS x y z intensity")
                data = data.replace(b"SIZE 4 4 4 4 4", b"SIZE 4 4 4 4").replace(b"TYPE F F F F F", b"TYPE F F F F")
                data = data.replace(b"COUNT 1 1 1 1 1", b"COUNT 1 1 1 2")
            else:  # a property declared twice, both written
                doubled = columns + [("intensity2", columns[3][1])]
                data = cloud_file_bytes(suffix, doubled).replace(b"property float intensity2", b"property float intensity")
        elif mutation == "organised":
            n = len(scan.points) // 2 * 2
            half = [(name, values[:n]) for name, values in columns]
            data = cloud_file_bytes(suffix, half)
            if pcd:
                height = rng.choice([2, 3, 0])
                data = data.replace(f"WIDTH {n}\nHEIGHT 1".encode(), f"WIDTH {n // 2}\nHEIGHT {height}".encode())
        elif mutation == "unknown-type":
            if pcd:
                data = data.replace(b"TYPE F F F F", rng.choice([b"TYPE F F F X", b"TYPE F F F U", b"TYPE I I I F"]))
                data = data.replace(b"SIZE 4 4 4 4", rng.choice([b"SIZE 4 4 4 4", b"SIZE 4 4 4 3", b"SIZE 4 4 4 16"]))
            else:
                data = data.replace(b"property float intensity", rng.choice([b"property float128 intensity", b"property int24 intensity"]))
        elif mutation == "big-endian":
            if pcd:  # PCD is little-endian only; a header claiming otherwise
                data = data.replace(b"VERSION 0.7", rng.choice([b"VERSION 0.5", b"VERSION 9.9", b"VERSION"]))
            else:
                record = np.frombuffer(data[data.index(b"end_header\n") + 11 :], ">f4" if rng.random() < 0.5 else "<f4")
                header = data[: data.index(b"end_header\n") + 11].replace(b"binary_little_endian", b"binary_big_endian")
                data = header + record.astype("<f4").byteswap().tobytes()
        elif mutation in ("mesh", "list-property"):
            if pcd:  # PCD has neither: a viewpoint and a field name that are nonsense instead
                data = data.replace(b"VIEWPOINT 0 0 0 1 0 0 0", rng.choice([b"VIEWPOINT nan", b"VIEWPOINT 0 0 0 0 0 0 0", b""]))
            elif mutation == "mesh":
                faces = np.zeros(3, np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
                faces["n"] = 3
                faces["v"] = [[0, 1, 2], [1, 2, 3], [rng.choice([2**31 - 1, -1]), 0, 1]]
                data = data.replace(b"end_header\n", b"element face 3\nproperty list uchar int vertex_indices\nend_header\n")
                data += faces.tobytes()
            else:  # a list property in the vertex element itself
                data = data.replace(b"end_header\n", b"property list uchar float extra\nend_header\n")
        files.append(data)
    folder = write_cloud_folder(path, suffix, files)
    victim = folder / f"scan_{rng.randrange(len(scans))}{suffix}"
    if mutation == "zero-byte-file":
        victim.write_bytes(b"")
    elif mutation == "text-file":
        victim.write_bytes(rng.choice([b"hello\n", b"ply\n", b"# .PCD v0.7\nVERSION 0.7\n", b"\x00" * 64]))
    elif mutation == "mixed-suffixes":
        for number in rng.sample(range(len(scans)), len(scans) // 2):
            (folder / f"scan_{number}{suffix}").unlink()
            (folder / f"scan_{number}{other}").write_bytes(cloud_file_bytes(other, scan_columns(scans[number])))
    elif mutation == "folder-named-cloud":
        (folder / f"scan_{len(scans) // 2}b{suffix}").mkdir()
        (folder / f"scan_99{suffix}").symlink_to(folder / "missing")
    return folder


# -- byte-level mutations -------------------------------------------------------------------

def _mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of an MCAP's top-level records, as far as they frame."""
    records, position = [], 8
    while position + 9 <= len(data):
        opcode, length = data[position], struct.unpack_from("<Q", data, position + 1)[0]
        records.append((position, opcode, length))
        if position + 9 + length > len(data):
            break
        position += 9 + length
    return records


def _ros1_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, header length, data length) of a ROS 1 bag's top-level records."""
    records, position = [], 13
    while position + 4 <= len(data):
        header = struct.unpack_from("<I", data, position)[0]
        if position + 8 + header > len(data):
            break
        size = struct.unpack_from("<I", data, position + 4 + header)[0]
        records.append((position, header, size))
        position += 8 + header + size
    return records


def byte_mutation(data: bytes, rng: random.Random, name: str, file_kind: str) -> bytes:
    """``data`` damaged the ``name`` way (``file_kind``: mcap, bag, db3, bin, pcd, ply, text)."""
    out = bytearray(data)
    n = len(out)

    def span() -> tuple[int, int]:
        start = rng.randrange(max(n, 1))
        return start, min(n, start + rng.choice([1, 8, 64, 512, 4096, 65536, n]))

    if name == "truncate":
        cut = rng.choice([rng.randrange(max(n, 1)), rng.randrange(min(n, 64) or 1), n - rng.randrange(1, min(n, 64) or 2)])
        return bytes(out[: max(cut, 0)])
    if name == "bitflip":
        for _ in range(rng.choice([1, 2, 8, 32])):
            position = rng.randrange(n)
            out[position] ^= 1 << rng.randrange(8)
        return bytes(out)
    if name == "zero-block":
        a, b = span()
        out[a:b] = bytes(b - a)
        return bytes(out)
    if name == "repeat-block":
        a, b = span()
        return bytes(out[:b] + out[a:b] + out[b:])
    if name == "splice-block":
        a, b = span()
        target = rng.randrange(n)
        piece = out[a:b]
        out[target : target + len(piece)] = piece
        return bytes(out[:n] if rng.random() < 0.5 else out)
    if name == "garbage-insert":
        at = rng.randrange(n + 1)
        return bytes(out[:at] + rng.randbytes(rng.choice([1, 9, 100, 5000])) + out[at:])
    if name == "garbage-overwrite":
        a, b = span()
        out[a:b] = rng.randbytes(b - a)
        return bytes(out)
    if name == "wrong-crc" and file_kind == "mcap":
        # A chunk's CRC (after start, end, uncompressed size), the data end's or the footer's.
        places = [offset + 9 + 24 for offset, opcode, _ in _mcap_records(data) if opcode == 0x06]
        places += [offset + 9 for offset, opcode, _ in _mcap_records(data) if opcode == 0x0F]
        places += [offset + 9 + 16 for offset, opcode, _ in _mcap_records(data) if opcode == 0x02]
        places = [p for p in places if p + 4 <= n]
        if places:
            offset = rng.choice(places)
            out[offset : offset + 4] = rng.randbytes(4)
            return bytes(out)
    if name == "huge-length":
        if file_kind == "mcap":
            records = _mcap_records(data)
            if records:
                offset = rng.choice(records)[0]
                out[offset + 1 : offset + 9] = struct.pack("<Q", rng.choice([2**40, 2**62, 2**64 - 1, 2**63]))
                return bytes(out)
        if file_kind == "bag":
            records = _ros1_records(data)
            if records:
                offset, header, _ = rng.choice(records)
                where = offset if rng.random() < 0.5 else offset + 4 + header
                out[where : where + 4] = struct.pack("<I", rng.choice([2**32 - 1, 2**31, 2**30]))
                return bytes(out)
        if file_kind == "db3" and n > 100:
            out[28:32] = struct.pack(">I", 2**31 - 1)  # the database size in pages
            out[16:18] = rng.choice([b"\x00\x01", b"\xff\xff", b"\x00\x00"])  # page size
            return bytes(out)
        if file_kind in ("pcd", "ply"):
            text = bytes(out)
            for key in (b"POINTS ", b"WIDTH ", b"element vertex "):
                at = text.find(key)
                if at >= 0:
                    end = text.find(b"\n", at)
                    text = text[: at + len(key)] + str(rng.choice([10**12, 2**64, 2**31])).encode() + text[end:]
            return text
    if name == "sqlite-page" and file_kind == "db3" and n >= 1024:
        page_size = struct.unpack_from(">H", data, 16)[0] or 65536
        pages = max(n // page_size, 1)
        page = rng.randrange(pages)
        start = page * page_size + (100 if page == 0 else 0)
        end = min(n, (page + 1) * page_size)
        out[start:end] = rng.choice([bytes(end - start), rng.randbytes(end - start)])
        return bytes(out)
    return byte_mutation(data, rng, "bitflip", file_kind)


BYTE_MUTATIONS = (
    "truncate", "bitflip", "zero-block", "repeat-block", "splice-block", "garbage-insert",
    "garbage-overwrite", "wrong-crc", "huge-length", "sqlite-page",
)
GENERIC_BYTE_MUTATIONS = BYTE_MUTATIONS[:7]
# The format-specific ones, where the input kind has what they damage (others: not planned).
BYTE_MUTATIONS_OF = {
    "rosbag2-mcap": GENERIC_BYTE_MUTATIONS + ("wrong-crc", "huge-length"),
    "mcap-ros2": GENERIC_BYTE_MUTATIONS + ("wrong-crc", "huge-length"),
    "mcap-ros1": GENERIC_BYTE_MUTATIONS + ("wrong-crc", "huge-length"),
    "rosbag2-sqlite3": GENERIC_BYTE_MUTATIONS + ("huge-length", "sqlite-page"),
    "ros1-bag": GENERIC_BYTE_MUTATIONS + ("huge-length",),
    "kitti": GENERIC_BYTE_MUTATIONS,
    "pcd": GENERIC_BYTE_MUTATIONS + ("huge-length",),
    "ply": GENERIC_BYTE_MUTATIONS + ("huge-length",),
}


# -- a bag's files and folder ------------------------------------------------------------------

ROSBAG2_STRUCTURE = (
    "metadata-counts", "metadata-missing-file", "metadata-extra-file", "metadata-storage",
    "metadata-topic-type", "metadata-no-topics", "metadata-garbage", "metadata-empty",
    "metadata-version", "bag-file-missing", "bag-file-duplicated", "bag-file-foreign",
)
FILE_STRUCTURE = (
    "renamed-suffix", "empty-file", "magic-only", "first-record-only", "in-folder-alone",
    "in-folder-with-another", "folder-metadata-garbage",
)
STRUCTURE_MUTATIONS_OF = {
    "rosbag2-mcap": ROSBAG2_STRUCTURE, "rosbag2-sqlite3": ROSBAG2_STRUCTURE,
    "mcap-ros2": FILE_STRUCTURE, "mcap-ros1": FILE_STRUCTURE, "ros1-bag": FILE_STRUCTURE,
}


def _structure_input(kind: str, mutation: str, bases: Bases, directory: Path, rng: random.Random) -> tuple[Path, dict]:
    """A bag whose messages are intact but whose files or folder are not: a rosbag2 folder's
    metadata.yaml and data files, a bare file's name, length and neighbours."""
    import yaml

    path = _copy_input(bases.inputs[kind], directory / "in")
    expect: dict = {}
    if kind in ("rosbag2-mcap", "rosbag2-sqlite3"):
        metadata = path / "metadata.yaml"
        document = yaml.safe_load(metadata.read_text())
        info = document["rosbag2_bagfile_information"]
        data_file = path / info["relative_file_paths"][0]
        if mutation == "metadata-counts":
            count = rng.choice([0, -1, 10**12, 2**64, "many"])
            info["message_count"] = count
            for entry in info["topics_with_message_count"]:
                entry["message_count"] = count
        elif mutation == "metadata-missing-file":
            info["relative_file_paths"] = [rng.choice(["nope" + data_file.suffix, "../" + data_file.name, "/dev/null", ""])]
        elif mutation == "metadata-extra-file":
            info["relative_file_paths"].append("bag_1" + data_file.suffix)
        elif mutation == "metadata-storage":
            info["storage_identifier"] = rng.choice(["sqlite3" if kind == "rosbag2-mcap" else "mcap", "foo", "", None])
        elif mutation == "metadata-topic-type":
            for entry in info["topics_with_message_count"]:
                entry["topic_metadata"]["type"] = rng.choice(["std_msgs/msg/String", "nonsense", "", "sensor_msgs/msg/PointCloud3"])
                entry["topic_metadata"]["serialization_format"] = rng.choice(["cdr", "ros1", "json"])
        elif mutation == "metadata-no-topics":
            info["topics_with_message_count"] = rng.choice([[], None, "none"])
        elif mutation == "metadata-version":
            info["version"] = rng.choice([999, 0, "nine", None])
        elif mutation == "bag-file-missing":
            data_file.unlink()
        elif mutation == "bag-file-duplicated":  # every message twice, in a second file
            shutil.copy(data_file, path / ("bag_1" + data_file.suffix))
            info["relative_file_paths"].append("bag_1" + data_file.suffix)
            expect["messages"] = 2 * BASE_SCANS
        elif mutation == "bag-file-foreign":  # the other storage's file under this one's name
            other = "rosbag2-sqlite3" if kind == "rosbag2-mcap" else "rosbag2-mcap"
            (foreign,) = [p for p in bases.inputs[other].iterdir() if p.suffix in (".mcap", ".db3")]
            shutil.copy(foreign, data_file)
        if mutation == "metadata-garbage":
            metadata.write_bytes(rng.choice([rng.randbytes(rng.randrange(1, 400)), b"rosbag2_bagfile_information: 5\n", b"[1, 2\n"]))
        elif mutation == "metadata-empty":
            metadata.write_bytes(b"")
        else:
            metadata.write_text(yaml.safe_dump(document))
        return path, expect
    data = path.read_bytes()
    if mutation == "renamed-suffix":
        renamed = path.with_name("in" + rng.choice([".bag", ".mcap", ".db3", ".txt", ""]))
        if renamed == path:
            renamed = path.with_name("in.data")
        path.rename(renamed)
        return renamed, expect
    if mutation == "empty-file":
        path.write_bytes(b"")
    elif mutation == "magic-only":
        path.write_bytes(data[: 8 if kind.startswith("mcap") else 13])
    elif mutation == "first-record-only":
        records = _mcap_records(data) if kind.startswith("mcap") else _ros1_records(data)
        offset, _, length = records[0]
        end = offset + 9 + length if kind.startswith("mcap") else offset + 8 + records[0][1] + length
        path.write_bytes(data[:end])
    elif mutation == "in-folder-alone":
        return path.parent, expect
    elif mutation == "in-folder-with-another":
        shutil.copy(path, path.with_name("copy" + path.suffix))
        return path.parent, expect
    elif mutation == "folder-metadata-garbage":  # a stray metadata.yaml beside a bare file
        (path.parent / "metadata.yaml").write_bytes(rng.choice([b"", b"rosbag2_bagfile_information: {}\n", rng.randbytes(50)]))
        return (path.parent if rng.random() < 0.5 else path), expect
    return path, expect


# -- cases ----------------------------------------------------------------------------------

@dataclasses.dataclass
class Case:
    number: int
    kind: str  # input kind, or one of OTHER_KINDS
    mutation: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.number:04d}-{self.kind}-{self.mutation}"


def plan_cases(count: int, seed: int, kinds: tuple[str, ...] = INPUT_KINDS + OTHER_KINDS) -> list[Case]:
    """``count`` cases, the input kinds ~85 % of them in turn (45 % byte mutations, 10 % of a
    bag's files and folder where it has them, the rest message / file mutations), the other
    commands the rest; the same seed gives the same cases."""
    rng = random.Random(seed)
    messages = tuple(message_mutations())
    input_kinds = [k for k in kinds if k in INPUT_KINDS]
    other_kinds = [k for k in kinds if k in OTHER_KINDS]
    cases = []
    for number in range(count):
        if other_kinds and (not input_kinds or rng.random() < 0.15):
            kind = rng.choice(other_kinds)
            mutation = rng.choice(OTHER_MUTATIONS[kind])
        else:
            kind = input_kinds[number % len(input_kinds)]
            draw = rng.random()
            if draw < 0.45:
                mutation = "bytes:" + rng.choice(BYTE_MUTATIONS_OF[kind])
            elif draw < 0.55 and kind in STRUCTURE_MUTATIONS_OF:
                mutation = rng.choice(STRUCTURE_MUTATIONS_OF[kind])
            else:
                mutation = rng.choice({"kitti": KITTI_MUTATIONS, "pcd": CLOUD_MUTATIONS, "ply": CLOUD_MUTATIONS}.get(kind, messages))
        cases.append(Case(number, kind, mutation, rng.randrange(1 << 31)))
    return cases


class Bases:
    """The unmutated inputs (and a map database for the commands that read one), made once."""

    def __init__(self, root: Path) -> None:
        self.root = root
        shutil.rmtree(root, ignore_errors=True)
        self.scans = base_scans()
        self.inputs: dict[str, Path] = {}
        for kind in BAG_KINDS:
            self.inputs[kind] = write_messages(root / kind, kind, cloud_entries(self.scans))
        self.inputs["kitti"] = write_kitti(root / "kitti", self.scans)
        for suffix in ("pcd", "ply"):
            self.inputs[suffix] = write_cloud_folder(
                root / suffix, "." + suffix, [cloud_file_bytes("." + suffix, scan_columns(s)) for s in self.scans]
            )
        self._maps: dict[str, Path] = {}

    def map_db(self, name: str = "map") -> Path:
        """A map.db of the base mcap bag (``other``: a second map to take parts from), built
        the first time it is asked for."""
        if name not in self._maps:
            out = self.root / f"{name}_build"
            source = self.inputs["rosbag2-mcap"]
            if name == "other":  # the scans a quarter turn round and thinned: no member alike
                turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
                source = write_kitti(self.root / "other_kitti", [
                    dataclasses.replace(s, points=s.points[::2] @ turn.T, intensity=s.intensity[::2]) for s in self.scans
                ])
            command = [sys.executable, "-m", "pipelines.cli", "build", str(source),
                       "--out", str(out), "--no-report", "--quiet", "--force"]
            subprocess.run(command, check=True, cwd=REPO, capture_output=True)
            self._maps[name] = out / "map.db"
        return self._maps[name]


def _main_file(path: Path, rng: random.Random, mutation: str) -> Path:
    """The file of an input that byte mutations damage (a generic mutation sometimes hits a
    rosbag2 folder's metadata.yaml or a KITTI folder's times.txt)."""
    if path.is_file():
        return path
    candidates = [p for p in sorted(path.iterdir()) if p.suffix in (".mcap", ".db3", ".bag", ".bin", ".pcd", ".ply")]
    if mutation in GENERIC_BYTE_MUTATIONS:
        if (path / "metadata.yaml").is_file() and rng.random() < 0.1:
            return path / "metadata.yaml"
        if (path / "times.txt").is_file() and rng.random() < 0.2:
            return path / "times.txt"
    return rng.choice(candidates)


def _copy_input(source: Path, target_dir: Path) -> Path:
    target_dir.mkdir(parents=True, exist_ok=True)
    if source.is_dir():
        destination = target_dir / source.name
        shutil.copytree(source, destination)
    else:
        destination = target_dir / source.name
        shutil.copy(source, destination)
    return destination


def _file_kind(path: Path) -> str:
    return {".mcap": "mcap", ".bag": "bag", ".db3": "db3", ".bin": "bin", ".pcd": "pcd", ".ply": "ply"}.get(path.suffix, "text")


def make_input(case: Case, bases: Bases, directory: Path) -> tuple[Path, dict]:
    """The damaged input of an input-kind case: (path to give `map build`, expectations)."""
    rng = random.Random(case.seed)
    if case.mutation.startswith("bytes:"):
        path = _copy_input(bases.inputs[case.kind], directory)
        target = _main_file(path, rng, case.mutation[6:])
        target.write_bytes(byte_mutation(target.read_bytes(), rng, case.mutation[6:], _file_kind(target)))
        return path, {}
    if case.mutation in STRUCTURE_MUTATIONS_OF.get(case.kind, ()):
        return _structure_input(case.kind, case.mutation, bases, directory, rng)
    if case.kind in FOLDER_KINDS:
        return _kitti_like(case.kind, directory / "in", list(bases.scans), rng, case.mutation)
    entries, expect = message_mutations()[case.mutation](list(bases.scans), rng)
    return write_messages(directory / "in", case.kind, entries), expect


# -- the other commands ---------------------------------------------------------------------

def _tum_lines(rng: random.Random, count: int = 30) -> list[str]:
    lines = []
    for k in range(count):
        angle = 0.05 * k
        lines.append(f"{k * 0.1:.3f} {k * 0.5:.6f} {np.sin(angle):.6f} 0 0 0 {np.sin(angle / 2):.6f} {np.cos(angle / 2):.6f}")
    return lines


def _broken_trajectory(rng: random.Random, mutation: str) -> str:
    lines = _tum_lines(rng)
    if mutation == "empty":
        return ""
    if mutation == "comments-only":
        return "# t x y z qx qy qz qw\n"
    if mutation == "nan":
        k = rng.randrange(len(lines)); parts = lines[k].split(); parts[rng.randrange(8)] = rng.choice(["nan", "inf", "-inf"]); lines[k] = " ".join(parts)
    elif mutation == "zero-quaternion":
        k = rng.randrange(len(lines)); parts = lines[k].split(); parts[4:8] = ["0", "0", "0", "0"]; lines[k] = " ".join(parts)
    elif mutation == "wrong-columns":
        k = rng.randrange(len(lines)); lines[k] = " ".join(lines[k].split()[: rng.randrange(1, 12)])
    elif mutation == "text":
        lines[rng.randrange(len(lines))] = "not a pose at all"
    elif mutation == "binary":
        return rng.randbytes(rng.randrange(1, 500)).decode("latin-1")
    elif mutation == "duplicate-stamps":
        lines = [line.replace(line.split()[0], "1.000", 1) for line in lines]
    elif mutation == "decreasing-stamps":
        lines = lines[::-1]
    elif mutation == "huge-values":
        lines = [" ".join(["1e308"] + line.split()[1:]) if k % 3 == 0 else line for k, line in enumerate(lines)]
    elif mutation == "one-pose":
        lines = lines[:1]
    elif mutation == "kitti-broken":
        rows = [" ".join(["1", "0", "0", str(k), "0", "1", "0", "0", "0", "0", "1", "0"]) for k in range(20)]
        rows[rng.randrange(20)] = rng.choice(["1 0 0", "nan " * 12, "x " * 12, ""])
        return "\n".join(rows) + "\n"
    elif mutation == "kitti-singular":
        return "\n".join(" ".join(["0"] * 12) for _ in range(20)) + "\n"
    elif mutation == "disjoint-stamps":
        lines = [" ".join([str(1000 + float(line.split()[0]))] + line.split()[1:]) for line in lines]
    elif mutation == "crlf":
        return "\r\n".join(lines) + "\r\n"
    elif mutation == "commas":
        lines = [",".join(line.split()) for line in lines]
    elif mutation == "bom":
        return "\xef\xbb\xbf" + "\n".join(lines) + "\n"  # UTF-8 BOM bytes, written as latin-1
    elif mutation == "negative-stamps":
        lines = [" ".join([str(float(line.split()[0]) - 1e6)] + line.split()[1:]) for line in lines]
    elif mutation == "far-stamps":
        lines = [" ".join([str(float(line.split()[0]) * 1e300 + 1e20)] + line.split()[1:]) for line in lines]
    elif mutation == "unnormalised-quaternion":
        lines = [" ".join(line.split()[:4] + [str(float(v) * 1e6) for v in line.split()[4:]]) for line in lines]
    elif mutation == "kitti-times-broken":
        return "".join(" ".join(["1", "0", "0", str(k), "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n" for k in range(20))
    return "\n".join(lines) + "\n"


def write_broken_config(path: Path, rng: random.Random, mutation: str) -> None:
    """The ``--config`` file of a config case at ``path`` (a folder, or nothing, for some)."""
    if mutation == "folder":
        path.mkdir()
    elif mutation in ("preset-loop", "preset-unknown"):
        path.write_text(f"preset: {path}\n" if mutation == "preset-loop" else "preset: no_such_preset\n")
    elif mutation != "missing-file":
        path.write_text(_broken_yaml(rng, mutation), encoding="latin-1")


def _broken_yaml(rng: random.Random, mutation: str) -> str:
    return {
        "syntax": "odometry: [unclosed\n  - : :",
        "wrong-type": rng.choice(["odometry: 5\n", "odometry:\n  voxel_size: fast\n", "loops: [1, 2]\n"]),
        "unknown-key": "no_such_section:\n  x: 1\n",
        "negative": rng.choice(["odometry:\n  voxel_size: -1\n", "odometry:\n  voxel_size: 0\n", "keyframes:\n  distance: -5\n"]),
        "nan": rng.choice(["odometry:\n  voxel_size: .nan\n", "odometry:\n  voxel_size: .inf\n", "loops:\n  verification:\n    voxel_size: 1e308\n"]),
        "binary": rng.randbytes(rng.randrange(1, 300)).decode("latin-1"),
        "empty": "",
        "list-top": "- a\n- b\n",
        "deep": "a: " * 200 + "1\n",
        "anchors": "a: &a [*a]\n",
        "huge-int": "odometry:\n  max_points: 99999999999999999999999999\n",
        "python-tag": "odometry: !!python/object/apply:os.system ['true']\n",
        "missing-file": "",
        "nested-unknown": rng.choice(["odometry:\n  no_such_option: 1\n", "loops:\n  verification:\n    bogus: 2\n"]),
        "duplicate-keys": "odometry:\n  voxel_size: 0.5\nodometry:\n  voxel_size: 1.0\n",
        "tabs": "odometry:\n\tvoxel_size: 0.5\n",
        "bom": "\xef\xbb\xbfodometry:\n  voxel_size: 0.5\n",  # UTF-8 BOM bytes, written as latin-1
        "null-section": rng.choice(["odometry: null\n", "odometry: ~\nloops: ~\n", "~\n"]),
    }[mutation]


def _npy_with_header(data: bytes, rng: random.Random, what: str) -> bytes:
    """An .npy member whose header claims another shape or type (its data unchanged)."""
    import ast

    size_bytes = 2 if data[6] == 1 else 4
    length = int.from_bytes(data[8 : 8 + size_bytes], "little")
    header = ast.literal_eval(data[8 + size_bytes : 8 + size_bytes + length].decode("latin-1"))
    body = data[8 + size_bytes + length :]
    if what == "shape":  # a length field claiming terabytes, or shapes that do not fit
        header["shape"] = rng.choice([(2**40,), (10**7, 10**7), (2**62, 4, 4), (), (0,), (3, 0, 7)])
    else:
        header["descr"] = rng.choice(["|O", "<U8", ">f8", "|V16", "<c16", "<M8[ns]", "|b1"])
        header["fortran_order"] = rng.random() < 0.3
    text = repr(header)
    text += " " * ((-(10 + len(text) + 1)) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin-1") + body


def _manifest_edited(content: bytes, rng: random.Random) -> bytes:
    """manifest.json with one field (at any depth) replaced by a value of another kind."""
    manifest = json.loads(content)
    paths: list[tuple] = []

    def walk(node: Any, where: tuple) -> None:
        paths.append(where)
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, (*where, key))
        elif isinstance(node, list):
            for index, value in enumerate(node[:3]):
                walk(value, (*where, index))

    walk(manifest, ())
    where = rng.choice(paths[1:])
    node = manifest
    for key in where[:-1]:
        node = node[key]
    replacement = rng.choice([None, -1, 0, 10**18, 1e308, "x", [], {}, True, [1, 2], {"a": 1}])
    if rng.random() < 0.15 and isinstance(node, dict):
        del node[where[-1]]
    else:
        node[where[-1]] = replacement
    return json.dumps(manifest).encode()


def _signed(archive: bytes) -> bytes:
    """The archive with a valid loopmap trailer: what someone rewriting a map.db on purpose
    (or a buggy tool) makes, so that the checks behind the content hash are what answers."""
    import hashlib

    from slam.database import FORMAT, FORMAT_VERSION

    prefix = f"{FORMAT}/{FORMAT_VERSION} sha256:".encode()
    assert archive.endswith(prefix + b"0" * 64)
    return archive[:-64] + hashlib.sha256(archive[:-64]).hexdigest().encode()


def _tamper_db(data: bytes, rng: random.Random, mutation: str, other: bytes) -> bytes:
    """``data`` (a map.db) damaged: bytes, or members (``signed:``: with a new valid content
    hash); ``other`` is another map's database, to take members from."""
    if mutation.startswith("bytes:"):
        return byte_mutation(data, rng, mutation[6:], "db")
    import io

    signed = mutation.startswith("signed:")
    mutation = mutation.removeprefix("signed:")
    if mutation == "not-zip":
        return rng.choice([b"", b"PK\x03\x04", rng.randbytes(300), b"loopmap-map-db/1 sha256:" + b"0" * 64])
    source = zipfile.ZipFile(io.BytesIO(data))
    donor = zipfile.ZipFile(io.BytesIO(other))
    names = source.namelist()
    npy = [n for n in names if n.endswith(".npy")]
    victim = {"manifest-edited": "manifest.json", "manifest-garbage": "manifest.json"}.get(mutation)
    if mutation == "member-swapped":  # one the other map holds different bytes of
        differing = [n for n in npy if n not in donor.namelist() or donor.read(n) != source.read(n)]
        victim = rng.choice(differing or npy)
    victim = victim or rng.choice(npy if mutation.startswith("npy-") else names)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as target:
        for name in names:
            content = source.read(name)
            if name == victim:
                if mutation == "member-dropped":
                    continue
                content = {
                    "member-garbage": lambda: rng.randbytes(rng.randrange(1, 200)),
                    "member-truncated": lambda: content[: rng.randrange(len(content))],
                    "member-swapped": lambda: donor.read(name) if name in donor.namelist() else donor.read(rng.choice(npy)),
                    "npy-shape": lambda: _npy_with_header(content, rng, "shape"),
                    "npy-dtype": lambda: _npy_with_header(content, rng, "dtype"),
                    "manifest-edited": lambda: _manifest_edited(content, rng),
                    "manifest-garbage": lambda: rng.choice([b"{", b"[]", b"null", b'{"format": "loopmap-map-db"}', rng.randbytes(40)]),
                    "member-renamed": lambda: content,
                    "member-added": lambda: content,
                }[mutation]()
                if mutation == "member-renamed":
                    name = name + rng.choice(["x", ".bak"])
            target.writestr(name, content)
        if mutation == "member-added":
            target.writestr(rng.choice(["extra.npy", "../escape.npy", "keyframes/extra.npy"]), rng.randbytes(64))
        target.comment = source.comment[:-64] + b"0" * 64 if signed else source.comment
    archive = buffer.getvalue()
    return _signed(archive) if signed else archive


DB_MUTATIONS = tuple("bytes:" + m for m in GENERIC_BYTE_MUTATIONS + ("huge-length",)) + (
    "not-zip", "member-dropped", "member-garbage", "member-truncated",
) + tuple("signed:" + m for m in (
    "member-dropped", "member-garbage", "member-truncated", "member-swapped", "member-renamed",
    "member-added", "npy-shape", "npy-dtype", "manifest-edited", "manifest-garbage",
))


OTHER_MUTATIONS: dict[str, tuple[str, ...]] = {
    "db-info": DB_MUTATIONS,
    "relocalize-db": DB_MUTATIONS,
    "merge-db": DB_MUTATIONS,
    "relocalize-query": tuple("bytes:" + m for m in GENERIC_BYTE_MUTATIONS) + (
        "empty-all", "empty-some", "stamps-equal", "stamps-decreasing", "nan-points", "data-short",
        "one-scan", "tiny-scans", "time-garbage", "xyz-int16", "several-cloud-topics", "other-types-only"),
    "eval-trajectory": ("empty", "comments-only", "nan", "zero-quaternion", "wrong-columns", "text", "binary",
                        "duplicate-stamps", "decreasing-stamps", "huge-values", "one-pose", "kitti-broken",
                        "kitti-singular", "disjoint-stamps", "crlf", "commas", "bom", "negative-stamps",
                        "far-stamps", "unnormalised-quaternion", "kitti-times-broken", "options"),
    "config": ("syntax", "wrong-type", "unknown-key", "negative", "nan", "binary", "empty", "list-top", "deep",
               "anchors", "huge-int", "python-tag", "missing-file", "preset-loop", "preset-unknown",
               "nested-unknown", "duplicate-keys", "tabs", "bom", "null-section", "folder"),
}


def case_command(case: Case, bases: Bases, directory: Path) -> tuple[list[str], dict, int]:
    """(map arguments, expectations, input bytes) of a case, its inputs made in ``directory``."""
    out = directory / "out"
    cheap = ["--no-report", "--quiet"]
    if case.kind in INPUT_KINDS:
        path, expect = make_input(case, bases, directory)
        return ["build", str(path), "--out", str(out), *cheap, *expect.get("args", [])], expect, _size(path)
    rng = random.Random(case.seed)
    if case.kind == "relocalize-query":
        query_kind = rng.choice(BAG_KINDS)
        inner = Case(case.number, query_kind, case.mutation, case.seed)
        path, expect = make_input(inner, bases, directory)
        return ["relocalize", str(bases.map_db()), str(path), "--out", str(out), "--no-report", "--quiet"], expect, _size(path)
    if case.kind in ("db-info", "relocalize-db", "merge-db"):
        db = directory / "map.db"
        db.parent.mkdir(parents=True, exist_ok=True)
        db.write_bytes(_tamper_db(bases.map_db().read_bytes(), rng, case.mutation, bases.map_db("other").read_bytes()))
        if case.kind == "db-info":
            return ["db", "info", str(db)], {}, _size(db)
        if case.kind == "relocalize-db":
            return ["relocalize", str(db), str(bases.inputs["rosbag2-mcap"]), "--out", str(out), "--no-report", "--quiet"], {}, _size(db)
        first, second = (db, bases.map_db()) if rng.random() < 0.5 else (bases.map_db(), db)
        return ["merge", str(first), str(second), "--out", str(directory / "merged.db"), "--quiet"], {}, _size(db)
    if case.kind == "eval-trajectory":
        directory.mkdir(parents=True, exist_ok=True)
        estimate, truth = directory / "estimate.txt", directory / "truth.txt"
        estimate.write_text(_broken_trajectory(rng, case.mutation), encoding="latin-1")
        truth.write_text("\n".join(_tum_lines(rng)) + "\n")
        if case.mutation == "kitti-times-broken":  # KITTI poses take their stamps from times.txt beside them
            (directory / "times.txt").write_bytes(rng.choice([b"", b"0.0\n0.1\n", b"nan\n" * 20, rng.randbytes(60)]))
        if rng.random() < 0.5:
            estimate, truth = truth, estimate
        options: list[str] = []
        if case.mutation == "options":
            options = rng.choice([["--tolerance", "-1"], ["--tolerance", "nan"], ["--tolerance", "1e308"],
                                  ["--tolerance", "0"], ["--align", "sim3"], ["--align", "none"], ["--align", "bogus"]])
        return ["eval-trajectory", str(estimate), str(truth), *options], {}, _size(directory)
    if case.kind == "config":
        directory.mkdir(parents=True, exist_ok=True)
        config = directory / "config.yaml"
        write_broken_config(config, rng, case.mutation)
        return ["build", str(bases.inputs["rosbag2-mcap"]), "--config", str(config), "--out", str(out), *cheap], {}, _size(directory)
    raise ValueError(case.kind)


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


# -- running and classifying ----------------------------------------------------------------

def _limit_memory(limit_bytes: int) -> Callable[[], None]:
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))
        os.setpgrp()  # so a timeout can end the odometry process too
    return apply


def classify(returncode: int | None, stderr: str, summary: dict | None, messages: int) -> str:
    if returncode is None:
        return "hang"
    if "Traceback" in stderr:
        return "traceback"
    if returncode < 0 or returncode == 137 or "MemoryError" in stderr:
        return "killed"
    if returncode == 0:
        if summary is not None and summary.get("warnings"):
            return "ok-warned"
        if summary is not None and int(summary.get("scans", messages)) < messages:
            return "silent"
        return "ok"
    if returncode == 2:
        lines = [line for line in stderr.splitlines() if line.strip()]
        return "error" if len(lines) == 1 and lines[0].startswith("error:") else "noisy"
    return "other"


# What `map` commands import on their way (most of them lazily), imported once by a campaign
# that forks its cases: ~2.4 of a build's ~3.5 CPU seconds are these imports.
PRELOAD = (
    "pipelines.cli", "pipelines.build", "pipelines.relocalize", "pipelines.merge",
    "pipelines.eval_trajectory", "slam.database", "slam.io.bags", "slam.io.folders",
    "rosbags.highlevel", "rosbags.typesys", "open3d", "scipy.interpolate", "scipy.spatial.transform",
    "gtsam", "kiss_icp", "small_gicp", "faiss", "yaml",
)


def preload() -> None:
    import importlib

    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:  # an optional one: the case imports what it needs itself
            pass


def _forked_cli(arguments: list[str], stderr_path: Path, memory_bytes: int, timeout: float) -> tuple[int | None, int]:
    """``map ARGUMENTS`` in a forked child of this (single-threaded, preloaded) process, as the
    `map` program runs it: its exit status (negative: the signal; None after ``timeout``) and
    its peak resident memory in bytes (the preloaded modules' pages included)."""
    pid = os.fork()
    if pid == 0:  # the child: never returns
        code = 1
        try:
            os.setpgrp()
            os.chdir(REPO)
            resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
            errors = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(errors, 2)
            os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
            from pipelines.cli import app

            try:
                app(arguments, prog_name="map")
                code = 0
            except SystemExit as exit:
                code = exit.code if isinstance(exit.code, int) else (0 if exit.code is None else 1)
            except BaseException:  # what the interpreter would print for the `map` program
                import traceback

                traceback.print_exc()
                code = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
    deadline = time.monotonic() + timeout
    pause = 0.02
    while True:
        done, status, usage = os.wait4(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status), usage.ru_maxrss * 1024
        if time.monotonic() > deadline:
            os.killpg(pid, signal.SIGKILL)
            _, _, usage = os.wait4(pid, 0)
            return None, usage.ru_maxrss * 1024
        time.sleep(pause)
        pause = min(pause * 1.5, 0.5)


def run_case(case: Case, bases: Bases, root: Path, memory_gib: float, keep: bool, fork: bool = False) -> dict:
    """One case in a `map` subprocess (``fork``: a forked child of this preloaded process,
    which must be single-threaded)."""
    directory = root / case.name
    shutil.rmtree(directory, ignore_errors=True)
    started = time.monotonic()
    try:
        arguments, expect, size = case_command(case, bases, directory)
    except Exception as error:  # a mutation the writer itself refuses: not a case
        shutil.rmtree(directory, ignore_errors=True)
        return {"case": case.name, "kind": case.kind, "mutation": case.mutation, "outcome": "skipped",
                "detail": f"{type(error).__name__}: {error}"[:300]}
    # Generous: a healthy case takes 2-8 s on an idle 2-core machine, 35 s at a load of 20.
    timeout = 180 + 60 * size / 1e6
    if fork:
        directory.mkdir(parents=True, exist_ok=True)
        stderr_path = directory / "stderr.txt"
        returncode, peak_bytes = _forked_cli(arguments, stderr_path, int(memory_gib * 2**30), timeout)
        stderr = stderr_path.read_text(errors="replace")
    else:
        peak_bytes = None
        process = subprocess.Popen(
            [sys.executable, "-m", "pipelines.cli", *arguments], cwd=REPO, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, errors="replace", preexec_fn=_limit_memory(int(memory_gib * 2**30)),
        )
        try:
            _, stderr = process.communicate(timeout=timeout)
            returncode = process.returncode
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            _, stderr = process.communicate()
            returncode = None
    summary = None
    summary_path = directory / "out" / "summary.json"
    if returncode == 0 and summary_path.is_file():
        summary = json.loads(summary_path.read_text())
    messages = expect.get("messages", BASE_SCANS)
    outcome = classify(returncode, stderr, summary, messages)
    record = {
        "case": case.name, "kind": case.kind, "mutation": case.mutation, "outcome": outcome,
        "returncode": returncode, "seconds": round(time.monotonic() - started, 2), "bytes": size,
        "peak_mib": None if peak_bytes is None else round(peak_bytes / 2**20, 1), "timeout_s": round(timeout),
        "stderr": stderr[-1500:] if outcome in FAILURES or outcome == "error" else "",
        "warnings": (summary or {}).get("warnings", [])[:3],
    }
    if not keep or outcome not in FAILURES:
        shutil.rmtree(directory, ignore_errors=True)
    return record


def reader_outcome(path: Path, messages: int) -> tuple[str, str]:
    """In-process: open the input and read every scan; (outcome, detail)."""
    from slam.errors import InputError
    from slam.io import open_source

    try:
        source = open_source(path)
        scans = sum(1 for _ in source)
    except InputError as error:
        text = str(error)
        return ("error" if text and "\n" not in text else "noisy"), text[:300]
    except Exception as error:  # what the CLI would show as a traceback
        import traceback

        return "traceback", "".join(traceback.format_exception(error))[-1500:]
    if source.info.warnings:
        return "ok-warned", "; ".join(source.info.warnings)[:300]
    return ("silent" if scans < messages else "ok"), f"{scans} scans"


def run_reader_case(case: Case, bases: Bases, root: Path, seconds: int = 60) -> dict:
    directory = root / case.name
    shutil.rmtree(directory, ignore_errors=True)
    try:
        path, expect = make_input(case, bases, directory)
    except Exception as error:
        shutil.rmtree(directory, ignore_errors=True)
        return {"case": case.name, "kind": case.kind, "mutation": case.mutation, "outcome": "skipped",
                "detail": f"{type(error).__name__}: {error}"[:300]}

    def timed_out(*_: Any) -> None:
        raise TimeoutError

    previous = signal.signal(signal.SIGALRM, timed_out)
    signal.alarm(seconds)
    try:
        outcome, detail = reader_outcome(path, expect.get("messages", BASE_SCANS))
    except TimeoutError:
        outcome, detail = "hang", f"over {seconds} s"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    shutil.rmtree(directory, ignore_errors=True)
    return {"case": case.name, "kind": case.kind, "mutation": case.mutation, "outcome": outcome, "detail": detail}


def results_table(results: list[dict]) -> str:
    """Markdown: outcomes per kind."""
    outcomes = ["ok", "ok-warned", "error", *FAILURES]
    counts: dict[str, Counter] = defaultdict(Counter)
    for result in results:
        counts[result["kind"]][result["outcome"]] += 1
    kinds = [k for k in (*INPUT_KINDS, *OTHER_KINDS) if k in counts]
    lines = ["| kind | cases | " + " | ".join(outcomes) + " |", "|---|---:|" + "---:|" * len(outcomes)]
    total: Counter = Counter()
    for kind in kinds:
        row = counts[kind]
        total.update(row)
        cases = sum(v for k, v in row.items() if k != "skipped")
        lines.append(f"| {kind} | {cases} | " + " | ".join(str(row[o]) for o in outcomes) + " |")
    lines.append(f"| **all** | {sum(v for k, v in total.items() if k != 'skipped')} | " + " | ".join(f"**{total[o]}**" for o in outcomes) + " |")
    by_family: dict[str, Counter] = defaultdict(Counter)
    for result in results:
        by_family[mutation_family(result["kind"], result["mutation"])][result["outcome"]] += 1
    lines += ["", "| mutation family | cases | " + " | ".join(outcomes) + " |", "|---|---:|" + "---:|" * len(outcomes)]
    for family in FAMILIES:
        if family in by_family:
            row = by_family[family]
            cases = sum(v for k, v in row.items() if k != "skipped")
            lines.append(f"| {family} | {cases} | " + " | ".join(str(row[o]) for o in outcomes) + " |")
    timed = [r for r in results if r.get("seconds") is not None and r["outcome"] != "skipped"]
    if timed:
        slowest = max(timed, key=lambda r: r["seconds"])
        closest = max(timed, key=lambda r: r["seconds"] / max(r.get("timeout_s") or 1, 1))
        peaks = [r["peak_mib"] for r in timed if r.get("peak_mib") is not None]
        lines += ["", f"Slowest case {slowest['seconds']:.1f} s ({slowest['case']}, bound {slowest.get('timeout_s')} s); "
                  f"closest to its bound {closest['seconds'] / max(closest.get('timeout_s') or 1, 1):.1%}"
                  + (f"; peak RSS {max(peaks):.0f} MiB (median {sorted(peaks)[len(peaks) // 2]:.0f})" if peaks else "")
                  + f"; {sum(1 for r in results if r['outcome'] == 'skipped')} skipped (mutations the writer refuses)."]
    return "\n".join(lines)


FAMILIES = ("byte-level", "bag files and folder", "message-level", "scan files", "map.db members",
            "trajectory text", "YAML")


def mutation_family(kind: str, mutation: str) -> str:
    if mutation.startswith("bytes:"):
        return "byte-level"
    if kind in ("db-info", "relocalize-db", "merge-db"):
        return "map.db members"
    if kind == "eval-trajectory":
        return "trajectory text"
    if kind == "config":
        return "YAML"
    if mutation in STRUCTURE_MUTATIONS_OF.get(kind, ()):
        return "bag files and folder"
    return "scan files" if kind in FOLDER_KINDS else "message-level"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("/tmp/loopmap_fuzz"))
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--mode", choices=("cli", "reader"), default="cli")
    parser.add_argument("--kinds", default=",".join(INPUT_KINDS + OTHER_KINDS), help="comma-separated kinds")
    parser.add_argument("--first", type=int, default=0, help="skip the cases before this number (resume)")
    parser.add_argument("--numbers", default="", help="comma-separated case numbers to run (again) only")
    parser.add_argument("--memory-gib", type=float, default=4.0)
    parser.add_argument("--keep", action="store_true", help="keep the inputs of failing cases")
    parser.add_argument("--runner", choices=("fork", "subprocess"), default="fork",
                        help="each cli case a forked child of a preloaded worker (cheaper), or a new `map` process")
    args = parser.parse_args()
    kinds = tuple(args.kinds.split(","))
    if args.mode == "reader":
        kinds = tuple(k for k in kinds if k in INPUT_KINDS)
    args.out.mkdir(parents=True, exist_ok=True)
    bases = Bases(args.out / "base")
    cases = plan_cases(args.cases, args.seed, kinds)[args.first :]
    if args.numbers:
        wanted = {int(n) for n in args.numbers.split(",")}
        cases = [c for c in cases if c.number in wanted]
    if args.mode == "reader":  # the cases run in this process: the limit is this process's
        limit = int(args.memory_gib * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    if args.mode == "cli" and any(c.kind in ("db-info", "relocalize-db", "merge-db", "relocalize-query") for c in cases):
        bases.map_db()  # made before the cases run in parallel
        bases.map_db("other")
    results_path = args.out / f"results-{args.mode}-seed{args.seed}.jsonl"
    started = time.monotonic()

    fork = args.mode == "cli" and args.runner == "fork"
    global _CAMPAIGN
    _CAMPAIGN = (args.mode, bases, args.out / "cases", args.memory_gib, args.keep, fork)
    results = []
    # The reader mode's alarm works in the main thread only: its cases run one after another.
    jobs = 1 if args.mode == "reader" else max(1, args.jobs)
    if fork:
        # Forked cases need single-threaded parents: worker processes (forked before any
        # thread exists), each forking its cases; the imports are made once, here.
        import multiprocessing

        preload()
        pool = multiprocessing.get_context("fork").Pool(jobs) if jobs > 1 else None
        outcomes = pool.imap(_campaign_case, cases) if pool else map(_campaign_case, cases)
    else:
        pool = ThreadPoolExecutor(jobs) if jobs > 1 else None
        outcomes = pool.map(_campaign_case, cases) if pool else map(_campaign_case, cases)
    with results_path.open("a") as log:
        for result in outcomes:
            results.append(result)
            log.write(json.dumps(result) + "\n")
            log.flush()
            if result["outcome"] in FAILURES:
                print(f"{result['case']}: {result['outcome']}: {(result.get('stderr') or result.get('detail') or '')[-400:]}", flush=True)
    if pool is not None:
        (pool.close() if fork else pool.shutdown())
    print(results_table(results))
    print(f"{len(results)} cases in {time.monotonic() - started:.0f} s; results in {results_path}")


_CAMPAIGN: tuple = ()  # (mode, bases, cases folder, memory GiB, keep, fork), set by main


def _campaign_case(case: Case) -> dict:
    mode, bases, root, memory_gib, keep, fork = _CAMPAIGN
    if mode == "reader":
        return run_reader_case(case, bases, root)
    return run_case(case, bases, root, memory_gib, keep, fork)


if __name__ == "__main__":
    main()
