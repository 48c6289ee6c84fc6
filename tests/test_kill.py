"""Kill -9: `map build`, `map merge`, `map relocalize` and `map train` killed at chosen moments
leave their output whole (the previous one or the new one, valid) or absent, and no temporary
file, folder or shared-memory segment once the process is gone.

A moment is an event of the file system (inotify), not a delay: the staging folder appearing,
map.db's temporary appearing in it, the new output swapped into place, the model's temporary.
benchmarks/kill_campaign.py kills at random times instead, many more times."""

from __future__ import annotations

import ctypes
import itertools
import json
import os
import select
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import pytest

from conftest import REPO

from slam.leftovers import watcher_pids

pytestmark = pytest.mark.slow  # builds, merges and a training, each killed

BALM_BAG = REPO.parent / "shared" / "data" / "real" / "balm_ouster" / "bag"
BUILD_FILES = ("trajectory.tum", "odometry.tum", "keyframes.tum", "loops.csv", "graph.g2o", "map.ply", "map.db",
               "config.yaml", "summary.json")
SAME_BYTES = ("trajectory.tum", "loops.csv", "graph.g2o", "map.ply", "map.db")  # tests/test_determinism.py
ENV = {**os.environ, "SOURCE_DATE_EPOCH": "1700000000"}

IN_OPEN, IN_CLOSE_WRITE, IN_MOVED_TO, IN_CREATE = 0x20, 0x08, 0x80, 0x100


class Watch:
    """inotify on folders: file-system events as they happen, read with a deadline."""

    def __init__(self, *folders: Path) -> None:
        self._libc = ctypes.CDLL(None, use_errno=True)
        self.fd = self._libc.inotify_init1(os.O_CLOEXEC)
        assert self.fd >= 0
        self._folders: dict[int, Path] = {}
        self._pending: list[tuple[Path, str, int]] = []
        for folder in folders:
            self.add(folder)

    def add(self, folder: Path) -> None:
        wd = self._libc.inotify_add_watch(self.fd, os.fsencode(folder), IN_OPEN | IN_CLOSE_WRITE | IN_MOVED_TO | IN_CREATE)
        assert wd >= 0, f"cannot watch {folder}"
        self._folders[wd] = folder

    def wait_for(self, wanted: Callable[[Path, str, int], bool], process: subprocess.Popen, timeout: float = 600) -> str:
        """The name of the first event ``wanted(folder, name, mask)`` accepts; fails if the
        process ends or the deadline passes first."""
        deadline = time.monotonic() + timeout
        while True:
            while self._pending:
                folder, name, mask = self._pending.pop(0)
                if wanted(folder, name, mask):
                    return name
            if process.poll() is not None:
                raise AssertionError(f"it ended (exit {process.returncode}) before the moment: {process.stderr.read()[-500:]!r}")
            left = deadline - time.monotonic()
            assert left > 0, "the moment did not come"
            if select.select([self.fd], [], [], min(left, 1.0))[0]:
                data = os.read(self.fd, 65536)
                offset = 0
                while offset < len(data):
                    wd, mask, _, length = struct.unpack_from("iIII", data, offset)
                    name = data[offset + 16: offset + 16 + length].rstrip(b"\0").decode()
                    self._pending.append((self._folders.get(wd, Path()), name, mask))
                    offset += 16 + length

    def close(self) -> None:
        os.close(self.fd)


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli", *args, "--quiet"], cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _kill(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL, "it had finished before the kill"


def assert_nothing_left(root: Path, shm_before: set[str], scratch_prefix: str | None = None) -> None:
    """Once the watchers are done: no hidden temporary under ``root``, no merge scratch of
    ``scratch_prefix`` in the temp folder, no new shared-memory segment."""
    for pid in watcher_pids(str(root), *([scratch_prefix] if scratch_prefix else [])):
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:
            continue
        assert select.select([fd], [], [], 120)[0], f"watcher {pid} still running"
        os.close(fd)
    hidden = [p for p in root.rglob(".*") if ".tmp" in p.name or ".old-" in p.name]
    assert not hidden, f"left behind: {hidden}"
    if scratch_prefix is not None:
        assert not list(Path(tempfile.gettempdir()).glob(f"{scratch_prefix}*"))
    assert set(os.listdir("/dev/shm")) <= shm_before


def assert_valid_build(out: Path, reference: Path) -> None:
    from slam.database import open_database

    for name in BUILD_FILES:
        assert (out / name).is_file(), f"{out} lacks {name}"
    json.loads((out / "summary.json").read_text())
    open_database(out / "map.db")
    for name in SAME_BYTES:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """12 thinned real Ouster scans and their build: (bag, reference output)."""
    from slam.io import open_source, write_bag
    from slam.types import Scan

    root = tmp_path_factory.mktemp("kill")
    scans = [Scan(s.index, s.stamp_ns, s.points[::4], s.intensity[::4]) for s in itertools.islice(open_source(BALM_BAG), 12)]
    write_bag(root / "bag", scans)
    process = _start("build", str(root / "bag"), "--out", str(root / "reference"), "--no-report")
    assert process.wait() == 0, process.stderr.read().decode()
    return root / "bag", root / "reference"


def _staging_of(out: Path) -> Callable[[Path, str, int], bool]:
    return lambda folder, name, mask: folder == out.parent and name.startswith(f".{out.name}.tmp-") and bool(mask & IN_CREATE)


def test_build_killed_while_writing_leaves_no_output(tiny, tmp_path: Path) -> None:
    bag, reference = tiny
    shm = set(os.listdir("/dev/shm"))
    out = tmp_path / "out"
    watch = Watch(tmp_path)
    process = _start("build", str(bag), "--out", str(out), "--no-report")
    watch.wait_for(_staging_of(out), process)
    _kill(process)
    watch.close()
    assert not out.exists()
    assert_nothing_left(tmp_path, shm)


def test_build_killed_while_its_segments_are_on_disk_leaves_nothing(tiny, tmp_path: Path) -> None:
    """Killed once a map segment waits in the staging folder (slam.cloud_files; the places
    wait beside them): the files go with the staging folder."""
    bag, reference = tiny
    shm = set(os.listdir("/dev/shm"))
    out = tmp_path / "out"
    watch = Watch(tmp_path)
    process = _start("build", str(bag), "--out", str(out), "--no-report")
    staging = out.parent / watch.wait_for(_staging_of(out), process)
    watch.add(staging)  # before looking, so that nothing made after the look is missed
    segments = staging / ".segments"
    if not segments.exists():
        watch.wait_for(lambda folder, name, mask: folder == staging and name == ".segments", process)
    watch.add(segments)
    if not any(segments.glob("*.points.npy")):
        watch.wait_for(lambda folder, name, mask: folder == segments and name.endswith(".points.npy"), process)
    _kill(process)
    watch.close()
    assert not out.exists()
    assert_nothing_left(tmp_path, shm)
    assert not list(tmp_path.rglob("*.npy"))


@pytest.mark.parametrize("moment", ["reading", "map.db", "swapped"])
def test_killed_force_rebuild_keeps_a_whole_output(tiny, tmp_path: Path, moment: str) -> None:
    """Killed while it reads the bag, while it writes map.db, or just after the new output
    took the old one's place: the folder is the previous build or the new one, whole."""
    bag, reference = tiny
    shm = set(os.listdir("/dev/shm"))
    out = tmp_path / "out"
    process = _start("build", str(bag), "--out", str(out), "--no-report")
    assert process.wait() == 0
    (out / "mark").write_text("previous")  # tells the previous output from the new one
    watch = Watch(tmp_path, next(bag.glob("*.mcap")).parent)
    process = _start("build", str(bag), "--out", str(out), "--no-report", "--force")
    if moment == "reading":
        watch.wait_for(lambda folder, name, mask: name.endswith(".mcap") and bool(mask & IN_OPEN), process)
    elif moment == "map.db":
        staging = out.parent / watch.wait_for(_staging_of(out), process)
        watch.add(staging)
        watch.wait_for(lambda folder, name, mask: folder == staging and name.startswith(".map.db.tmp-"), process)
    else:
        watch.wait_for(lambda folder, name, mask: folder == tmp_path and name == "out" and bool(mask & IN_MOVED_TO),
                       process)
    _kill(process)
    watch.close()
    assert_valid_build(out, reference)
    assert (out / "mark").exists() == (moment != "swapped")
    assert_nothing_left(tmp_path, shm)


def test_killed_merge_and_relocalize_keep_the_previous_output(tiny, tmp_path: Path) -> None:
    from slam.database import open_database

    bag, reference = tiny
    shm = set(os.listdir("/dev/shm"))
    database = str(reference / "map.db")
    commands = {
        "merged": ("merge", database, database),
        "relocalized": ("relocalize", database, str(bag), "--no-report"),
    }
    for name, command in commands.items():
        out = tmp_path / name
        process = _start(*command, "--out", str(out))
        assert process.wait() == 0, process.stderr.read().decode()
        before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
        watch = Watch(tmp_path)
        process = _start(*command, "--out", str(out), "--force")
        staging = out.parent / watch.wait_for(_staging_of(out), process)
        if name == "merged":  # well into the writing: map.db's temporary
            watch.add(staging)
            watch.wait_for(lambda folder, file, mask: folder == staging and file.startswith(".map.db.tmp-"), process)
        _kill(process)
        watch.close()
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
        if name == "merged":
            open_database(out / "map.db")
        assert_nothing_left(tmp_path, shm, scratch_prefix=f"loopmap-merge-{process.pid}-")


def test_killed_merge_of_bags_leaves_no_scratch(tiny, tmp_path: Path) -> None:
    """`map merge` of bags builds them in a scratch folder first: killed then, it goes too."""
    bag, _ = tiny
    shm = set(os.listdir("/dev/shm"))
    watch = Watch(Path(tempfile.gettempdir()))
    process = _start("merge", str(bag), str(bag), "--out", str(tmp_path / "merged"))
    prefix = f"loopmap-merge-{process.pid}-"
    scratch = Path(tempfile.gettempdir()) / watch.wait_for(lambda folder, name, mask: name.startswith(prefix), process)
    watch.add(scratch)
    watch.wait_for(lambda folder, name, mask: folder == scratch, process)  # its first build started
    _kill(process)
    watch.close()
    assert not (tmp_path / "merged").exists()
    assert_nothing_left(tmp_path, shm, scratch_prefix=prefix)


@pytest.fixture(scope="module")
def revisited(short_revisit_sim: Path) -> Path:
    """A small simulated orchard whose route comes back (places with revisits to train on):
    the session's, conftest.py."""
    return short_revisit_sim


@pytest.mark.parametrize("moment", ["temporary", "weights"])
def test_killed_training_leaves_a_model_that_loads(revisited: Path, tmp_path: Path, moment: str) -> None:
    """Killed as it writes the weights' temporary, or once the new weights replaced the old
    (before their JSON): the model loads, the old one or the new one."""
    from descriptors.learned.model_file import ModelData, load_model, save_model

    shm = set(os.listdir("/dev/shm"))
    model = tmp_path / "models" / "m.safetensors"
    save_model(model, ModelData("sci-dictionary", {}, {}, {"previous": True}))  # stands for an older training
    watch = Watch(model.parent)
    # A short training (3 steps a stage): what is killed is the writing of its model.
    process = _start("train", "sci-dictionary:steps_per_epoch=3", "--bag", str(revisited / "bag"), "--poses",
                     str(revisited / "ground_truth.tum"), "--out", str(model), "--epochs", "1", "--force")
    if moment == "temporary":
        watch.wait_for(lambda folder, name, mask: name.startswith(".m.safetensors.") and bool(mask & IN_CREATE), process)
    else:
        watch.wait_for(lambda folder, name, mask: name == "m.safetensors" and bool(mask & IN_MOVED_TO), process)
    _kill(process)
    watch.close()
    loaded = load_model(model)  # whatever the moment, a model that loads
    new = bool(loaded.weights)  # the older training stood for has no weights
    if moment == "weights":
        assert new
    # The kill lands a little after the event it waits for: at the temporary, the command may
    # already have written its JSON's temporary and removed the old JSON, leaving the old
    # weights alone; never old weights with a new record, or new weights with the old one.
    assert not (new and loaded.training.get("previous"))
    assert new or loaded.training in ({"previous": True}, {})
    assert_nothing_left(tmp_path, shm)
