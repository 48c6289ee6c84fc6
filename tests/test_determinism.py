"""Determinism: one input and one config give the same bytes of trajectory.tum, loops.csv,
map.ply, graph.g2o and map.db, however loaded the machine and on 1 or 2 threads.

The registrations' sums (small_gicp's odometry, Open3D's loop verification) run on one
thread; what runs on several is per point. ``map.db`` records its creation time: with
``SOURCE_DATE_EPOCH`` set it is that, and the file is the same bytes too (docs/database.md)."""

from __future__ import annotations

import calendar
import json
import os
import subprocess
import sys
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pytest

from conftest import ahead, run_map

pytestmark = pytest.mark.slow  # three builds

OUTPUTS = ("trajectory.tum", "loops.csv", "map.ply", "graph.g2o", "map.db")
EPOCH = "1700000000"


@pytest.fixture(scope="module")
def small_bag(short_revisit_sim: Path) -> Path:
    """250 scans of a small orchard, the route's return leg included: a few loops to verify
    (the session's, conftest.py)."""
    return short_revisit_sim / "bag"


def _build(bag: Path, out: Path, threads: int) -> Path:
    config = out.parent / f"{out.name}.yaml"
    config.write_text(f"preset: orchard\nodometry:\n  max_threads: {threads}\n")
    env = {**os.environ, "SOURCE_DATE_EPOCH": EPOCH, "OMP_NUM_THREADS": str(threads)}
    result = run_map("build", str(bag), "--config", str(config), "--out", str(out), "--quiet", "--no-report",
                     env=env)
    assert result.returncode == 0, result.stderr
    return out


@contextmanager
def _cpu_load() -> Iterator[None]:
    """A busy loop on every core for as long as the block runs."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 1)]
    try:
        yield
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


def _manifest_and_members(path: Path) -> tuple[dict, dict[str, bytes]]:
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    return json.loads(members.pop("manifest.json")), members


@ahead("short_revisit_sim")
def reference(folder: Path, short_revisit_sim: Path) -> Path:
    """The build on two threads, on whatever else the machine is doing."""
    return _build(short_revisit_sim / "bag", folder / "two", threads=2)


@ahead("short_revisit_sim")
def single(folder: Path, short_revisit_sim: Path) -> Path:
    """The build on one thread, on whatever else the machine is doing."""
    return _build(short_revisit_sim / "bag", folder / "one", threads=1)


def test_same_bytes_under_load_and_on_one_or_two_threads(small_bag: Path, reference: Path, single: Path,
                                                          tmp_path: Path) -> None:
    with _cpu_load():
        loaded = _build(small_bag, tmp_path / "loaded", threads=2)

    accepted = [line for line in (reference / "loops.csv").read_text().splitlines()[1:]
                if line.split(",")[8] == "1"]
    assert accepted, "no accepted loop: verification and the graph would go untested"
    for name in OUTPUTS:
        assert (loaded / name).read_bytes() == (reference / name).read_bytes(), f"{name} changed under load"
    for name in OUTPUTS[:-1]:
        assert (single / name).read_bytes() == (reference / name).read_bytes(), f"{name} changed on 1 thread"
    # map.db keeps the resolved config, whose thread count is the one thing that differs.
    manifest, members = _manifest_and_members(reference / "map.db")
    single_manifest, single_members = _manifest_and_members(single / "map.db")
    assert single_members == members
    assert single_manifest["config"]["odometry"].pop("max_threads") == 1
    assert manifest["config"]["odometry"].pop("max_threads") == 2
    assert single_manifest == manifest


def test_map_db_differs_only_in_its_creation_time(reference: Path, tmp_path: Path, monkeypatch) -> None:
    from slam.database import open_database, write_database

    database = open_database(reference / "map.db")
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1800000000")
    database.created_utc = ""
    write_database(tmp_path / "later.db", database)
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    database.created_utc = ""
    write_database(tmp_path / "now.db", database)
    now = time.time()

    manifest, members = _manifest_and_members(reference / "map.db")
    assert manifest.pop("created_utc") == "2023-11-14T22:13:20Z"  # the builds' SOURCE_DATE_EPOCH
    later_manifest, later_members = _manifest_and_members(tmp_path / "later.db")
    assert later_manifest.pop("created_utc") == "2027-01-15T08:00:00Z"
    now_manifest, now_members = _manifest_and_members(tmp_path / "now.db")
    created = calendar.timegm(time.strptime(now_manifest.pop("created_utc"), "%Y-%m-%dT%H:%M:%SZ"))
    assert abs(created - now) < 120
    assert later_members == members and now_members == members
    assert later_manifest == manifest and now_manifest == manifest
    assert open_database(tmp_path / "later.db").created_utc == "2027-01-15T08:00:00Z"  # its digest holds


def test_a_creation_time_that_is_no_number_is_one_line(reference: Path, tmp_path: Path, monkeypatch) -> None:
    from slam.database import open_database, write_database
    from slam.errors import InputError

    database = open_database(reference / "map.db")
    database.created_utc = ""
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    with pytest.raises(InputError, match="SOURCE_DATE_EPOCH"):
        write_database(tmp_path / "map.db", database)
    assert not list(tmp_path.iterdir())
