"""Shared fixtures and helpers: where the real data lives, small real inputs, the one way the
tests run `map` (``run_map``, ``run_maps`` side by side), and the shared simulated sessions and
builds, made ahead of the tests that read them (``ahead``: on the cores the tests leave idle)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pytest


REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    assert REAL_DATA.is_dir(), f"real test data missing: {REAL_DATA} (see ../shared/data/README.md)"
    return REAL_DATA


@pytest.fixture(scope="session")
def kitti_scan(real_data: Path) -> np.ndarray:
    """A real HDL-64E scan (KITTI 00, frame 0) as (N,3) float64."""
    raw = np.fromfile(real_data / "kitti00_frames" / "consecutive" / "000000.bin", dtype=np.float32)
    return raw.reshape(-1, 4)[:, :3].astype(np.float64)


# `map` commands run beside the tests (run_maps, inputs made ahead) take one of these slots
# each while they run: no more of them at once than the machine has cores. They run at a
# lower priority than the tests, so that they take the cores the tests leave idle rather
# than slow down the test running (a Ray batch, a build under load).
_SIDE_SLOTS = threading.BoundedSemaphore(os.cpu_count() or 1)
SIDE_NICENESS = 10
_SIDE_PROCESSES: set[subprocess.Popen] = set()  # running; killed when the session ends first
_SESSION_ENDED = threading.Event()  # no side command starts after it


def run_map(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """`map ARGS...` in a fresh interpreter from the repository root, its output captured as
    text: the one way the tests run the command line (``env``: the whole environment, when a
    test needs its own). Called beside the tests (off the main thread: an input made ahead),
    it waits for a slot and runs ``SIDE_NICENESS`` below the tests."""
    return _run_map(args, env, beside=threading.current_thread() is not threading.main_thread())


def run_maps(*commands: list[str], env: dict[str, str] | None = None) -> list[subprocess.CompletedProcess]:
    """`run_map` of each of several independent commands (no one reads what another writes),
    as many at once as the machine has cores: a build, a training or a simulation runs
    mostly on one. The results come in the commands' order. Called by a test, they are the
    test's own commands (its priority, no slot); by an input made ahead, side commands."""
    beside = threading.current_thread() is not threading.main_thread()
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(lambda arguments: _run_map(arguments, env, beside), commands))


def _run_map(args: Sequence[str], env: dict[str, str] | None, beside: bool) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "pipelines.cli", *args]
    if not beside:
        return subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=REPO, env=env)
    with _SIDE_SLOTS:
        if _SESSION_ENDED.is_set():
            raise RuntimeError("the test session has ended")
        with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                              env=env) as process:
            _SIDE_PROCESSES.add(process)
            os.setpriority(os.PRIO_PROCESS, process.pid, min(19, os.getpriority(os.PRIO_PROCESS, 0) + SIDE_NICENESS))
            try:
                stdout, stderr = process.communicate(timeout=900)
            except subprocess.TimeoutExpired:
                process.kill()
                raise
            finally:
                _SIDE_PROCESSES.discard(process)
            return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def simulate_command(out: Path, world: str, **options: Any) -> list[str]:
    """The `map simulate` command of ``run_simulate(world, out, **options)`` (the same files):
    a tuple is the values of one of the command's own options (``route_offset=(0.5, 0.0)``),
    a list one scenario value (``gnss_lever_arm=[0, 0, 0.5]``)."""
    arguments = ["simulate", world, "--out", str(out), "--quiet"]
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            arguments.append(flag)
        elif isinstance(value, tuple):
            arguments += [flag, *map(str, value)]
        else:
            arguments += [flag, ",".join(map(str, value)) if isinstance(value, list) else str(value)]
    return arguments


def simulate(out: Path, world: str, **options: Any) -> Path:
    """``out``, simulated by `map simulate` (``simulate_command``)."""
    result = run_map(*simulate_command(out, world, **options))
    assert result.returncode == 0, result.stderr
    return out


# -- inputs made ahead -----------------------------------------------------------------------
class Ahead:
    """Inputs the tests share, each made once a session by `map` commands, beside the tests:
    from the session's start, the inputs its tests need are made in the order they are first
    needed, on as many threads as there are cores (each waits on its commands; run_map's slots
    keep the commands to one a core); a test that needs one before it is made waits for it.
    A build or a simulation runs mostly on one core, and most tests too: the other core makes
    the next inputs."""

    def __init__(self) -> None:
        self.makers: dict[str, tuple[Callable[..., Any], tuple[str, ...]]] = {}
        self._made: dict[str, Future] = {}
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self._folders: pytest.TempPathFactory | None = None

    def begin(self, folders: pytest.TempPathFactory, names: list[str]) -> None:
        self._folders = folders
        self._pool = ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix="ahead")
        for name in names:
            self._start(name)

    def end(self) -> None:
        """What no test waited for (the session stopped early) is not made: the queued
        inputs are dropped and the running commands killed."""
        if self._pool is not None:
            _SESSION_ENDED.set()
            self._pool.shutdown(wait=False, cancel_futures=True)
            for process in list(_SIDE_PROCESSES):
                process.kill()
            self._pool.shutdown(wait=True)

    def get(self, name: str) -> Any:
        return self._start(name).result()

    def _start(self, name: str) -> Future:
        make, needs = self.makers[name]
        with self._lock:
            if name in self._made:
                return self._made[name]
        started = [self._start(need) for need in needs]  # before this one: a maker never waits on a later one
        folder = self._folders.mktemp(name)
        with self._lock:
            if name not in self._made:
                self._made[name] = self._pool.submit(lambda: make(folder, *[need.result() for need in started]))
            return self._made[name]


AHEAD = Ahead()


def ahead(*needs: str):
    """Decorator: ``make(folder, *needs)`` (a fresh folder, then the inputs it needs, by
    fixture name) becomes the session fixture of its name, made ahead (``Ahead``). ``make``
    runs only `map` commands (run_map), so the tests' interpreter stays free."""
    def register(make: Callable[..., Any]):
        assert make.__name__ not in AHEAD.makers, f"two inputs made ahead are called {make.__name__}"
        AHEAD.makers[make.__name__] = (make, needs)

        def fixture() -> Any:
            return AHEAD.get(make.__name__)

        fixture.__doc__ = make.__doc__
        return pytest.fixture(scope="session", name=make.__name__)(fixture)

    return register


@pytest.fixture(scope="session", autouse=True)
def _inputs_ahead(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    needed = [name for item in request.session.items for name in getattr(item, "fixturenames", ()) if name in AHEAD.makers]
    AHEAD.begin(tmp_path_factory, list(dict.fromkeys(needed)))
    yield
    AHEAD.end()


@ahead()
def balm_build(folder: Path) -> Path:
    """`map build` of the real balm bag (default config, report included)."""
    result = run_map("build", str(REAL_DATA / "balm_ouster" / "bag"), "--out", str(folder / "out"), "--quiet")
    assert result.returncode == 0, result.stderr
    return folder / "out"


@ahead()
def orchard_sim(folder: Path) -> Path:
    """A small simulated orchard, 2 rows of 16 m driven twice (the second cruise revisits
    every aisle 0.3 m aside): 626 scans with exact ground truth. Shared: tests read it and
    write elsewhere. A scan window of it (``--stop N``) is the session of ``scans=N`` (the
    simulator's scans are a prefix of the full run)."""
    return simulate(folder / "sim", "orchard", seed=3, rows=2, row_length=16.0, cruises=2, max_speed=2.0)


@ahead("orchard_sim")
def orchard_build(folder: Path, orchard_sim: Path) -> tuple[Path, Path]:
    """`map build --gt` of ``orchard_sim`` (orchard config, report included): (sim, out)."""
    out = folder / "build"
    result = run_map(
        "build", str(orchard_sim / "bag"), "--config", "orchard", "--gt",
        str(orchard_sim / "ground_truth.tum"), "--out", str(out), "--quiet",
    )
    assert result.returncode == 0, result.stderr
    return orchard_sim, out


@ahead()
def short_revisit_sim(folder: Path) -> Path:
    """250 scans of a smaller orchard (2 rows of 8 m), the route's return leg included: a few
    loops to verify and revisits to train on. Read only."""
    return simulate(folder / "sim", "orchard", seed=3, rows=2, row_length=8.0, cruises=2, max_speed=2.5, scans=250)


@ahead()
def rows_sim(folder: Path) -> Path:
    """150 scans along a short orchard (3 rows of 20 m, seed 5), where both odometry backends
    track. Read only."""
    return simulate(folder / "sim", "orchard", seed=5, scans=150, rows=3, row_length=20.0)


# The first cruise through both aisles and 20 m of the second, which revisits the first aisle
# 0.3 m aside: loops to find with any recognizer (3 accepted with MSCD and cylindrical Gabor).
REVISIT_SCANS = 420


def revisit_command(orchard_sim: Path, out: Path, recognizer: str, *options: str) -> list[str]:
    """`map build --gt` of the first ``REVISIT_SCANS`` of ``orchard_sim`` with ``recognizer``
    (orchard config)."""
    return ["build", str(orchard_sim / "bag"), "--config", "orchard", "--recognizer", recognizer, *options,
            "--stop", str(REVISIT_SCANS), "--gt", str(orchard_sim / "ground_truth.tum"), "--out", str(out), "--quiet"]


def revisit_build(orchard_sim: Path, out: Path, recognizer: str, *options: str) -> Path:
    """``out``, built by ``revisit_command``."""
    result = run_map(*revisit_command(orchard_sim, out, recognizer, *options))
    assert result.returncode == 0, result.stderr
    return out


@ahead("orchard_sim")
def mscd_orchard_build(folder: Path, orchard_sim: Path) -> Path:
    """The revisit build with MSCD, which calibrates its layers on its own session: shared by
    the recognizer tests and the recognition-defaults tests."""
    return revisit_build(orchard_sim, folder / "out", "mscd")


# As `map` does (pipelines/cli.py), before any test imports a library that loads OpenMP:
# libgomp's spin-wait would burn the other core between OpenMP regions. A user's own wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def simulated_map(world: str, every: int = 3, voxel_size: float = 0.125, **options):
    """(simulation, points, intensity): the map cloud a perfect mapper makes of a simulated
    session, every ``every``-th scan placed by the exact per-column ground truth, in the map
    frame (the first scan's), one point per ``voxel_size`` voxel as `map build` keeps it."""
    from slam.geometry import voxel_downsample
    from slam.simulator import Simulation, SimulationConfig

    simulation = Simulation(SimulationConfig.from_options(world, **options))
    to_map = np.linalg.inv(simulation.first_pose_world)
    points, intensity = [], []
    for index in range(0, simulation.n_scans, every):
        sweep = simulation.measure(index)
        poses = (to_map[None] @ simulation.column_poses(index))[sweep.column]
        points.append(np.einsum("nij,nj->ni", poses[:, :3, :3], sweep.points) + poses[:, :3, 3])
        intensity.append(sweep.intensity)
    map_points, map_intensity = voxel_downsample(np.concatenate(points), voxel_size, np.concatenate(intensity))
    return simulation, map_points, map_intensity
