"""Shared fixtures: where the real data lives, and small real inputs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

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


def run_map(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """`map ARGS...` in a fresh interpreter from the repository root, its output captured as
    text: the one way the tests run the command line (``env``: the whole environment, when a
    test needs its own)."""
    return subprocess.run(
        [sys.executable, "-m", "pipelines.cli", *args], capture_output=True, text=True, timeout=900, cwd=REPO, env=env,
    )


def run_maps(*commands: list[str], env: dict[str, str] | None = None) -> list[subprocess.CompletedProcess]:
    """`run_map` of each of several independent commands (no one reads what another writes),
    as many at once as the machine has cores: a build, a training or a simulation runs
    mostly on one. The results come in the commands' order."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(lambda arguments: run_map(*arguments, env=env), commands))


@pytest.fixture(scope="session")
def balm_build(real_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`map build` of the real balm bag (default config, report included), built once per session."""
    out = tmp_path_factory.mktemp("balm") / "out"
    result = run_map("build", str(real_data / "balm_ouster" / "bag"), "--out", str(out), "--quiet")
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="session")
def orchard_sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small simulated orchard, 2 rows of 16 m driven twice (the second cruise revisits
    every aisle 0.3 m aside): 626 scans with exact ground truth, simulated once per session.
    Shared: tests read it and write elsewhere. A scan window of it (``--stop N``) is the
    session of ``scans=N`` (the simulator's scans are a prefix of the full run)."""
    from pipelines.simulate import run_simulate

    sim = tmp_path_factory.mktemp("orchard_sim") / "sim"
    run_simulate("orchard", sim, seed=3, rows=2, row_length=16.0, cruises=2, max_speed=2.0, progress=False)
    return sim


@pytest.fixture(scope="session")
def orchard_build(orchard_sim: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """`map build --gt` of ``orchard_sim`` (orchard config, report included): (sim, out)."""
    out = tmp_path_factory.mktemp("orchard") / "build"
    result = run_map(
        "build", str(orchard_sim / "bag"), "--config", "orchard", "--gt",
        str(orchard_sim / "ground_truth.tum"), "--out", str(out), "--quiet",
    )
    assert result.returncode == 0, result.stderr
    return orchard_sim, out


@pytest.fixture(scope="session")
def short_revisit_sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """250 scans of a smaller orchard (2 rows of 8 m), the route's return leg included: a few
    loops to verify and revisits to train on. Simulated once per session, read only."""
    from pipelines.simulate import run_simulate

    sim = tmp_path_factory.mktemp("short_revisit") / "sim"
    run_simulate("orchard", sim, seed=3, rows=2, row_length=8.0, cruises=2, max_speed=2.5, scans=250, progress=False)
    return sim


# The first cruise through both aisles and 20 m of the second, which revisits the first aisle
# 0.3 m aside: loops to find with any recognizer (3 accepted with MSCD and cylindrical Gabor).
REVISIT_SCANS = 420


@pytest.fixture(scope="session")
def mscd_orchard_build(orchard_sim: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`map build --recognizer mscd --gt` of the first ``REVISIT_SCANS`` of ``orchard_sim``
    (orchard config): the build that calibrates MSCD's layers on its own session, shared by
    the recognizer tests and the recognition-defaults tests."""
    out = tmp_path_factory.mktemp("mscd_build") / "out"
    result = run_map(
        "build", str(orchard_sim / "bag"), "--config", "orchard", "--recognizer", "mscd", "--stop", str(REVISIT_SCANS),
        "--gt", str(orchard_sim / "ground_truth.tum"), "--out", str(out), "--quiet",
    )
    assert result.returncode == 0, result.stderr
    return out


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
