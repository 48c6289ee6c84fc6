"""`map build` end to end on real bags and on a simulated orchard, through the CLI."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from slam.evaluation import absolute_trajectory_error
from slam.trajectory import read_tum

OUTPUTS = (
    "map.ply", "trajectory.tum", "odometry.tum", "keyframes.tum", "loops.csv",
    "graph.g2o", "config.yaml", "summary.json",
)
LOOP_HEADER = "query_id,match_id,query_stamp,match_stamp,distance,yaw,fitness,rmse,accepted,reason"


def run_map(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipelines.cli", *args], capture_output=True, text=True, timeout=900
    )


def _loops(out: Path) -> list[dict]:
    with open(out / "loops.csv") as f:
        return list(csv.DictReader(f))


# balm_build and orchard_build are session fixtures in conftest.py (the report tests share them).


def test_balm_outputs_are_complete(balm_build: Path) -> None:
    for name in OUTPUTS:
        assert (balm_build / name).stat().st_size > 0, name
    assert (balm_build / "loops.csv").read_text().splitlines()[0] == LOOP_HEADER
    summary = json.loads((balm_build / "summary.json").read_text())
    assert summary["scans"] == 177
    assert summary["keyframes"] > 20
    assert set(summary["stage_seconds"]) >= {"odometry", "keyframes", "loops", "optimization", "mapping"}
    stamps, poses = read_tum(balm_build / "trajectory.tum")
    assert len(stamps) == 177 and np.allclose(poses[0], np.eye(4), atol=1e-6)
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(balm_build / "map.ply"))
    assert len(cloud.point.positions) == summary["map_points"] > 10_000
    assert "intensity" in cloud.point


def test_balm_closes_the_revisit(balm_build: Path, real_data: Path) -> None:
    """Scans ~114 and ~176 are 2.2 m apart: the end of the walk must be tied back to it."""
    reference = read_tum(real_data / "balm_ouster" / "reference_lio_tum.txt")
    scan_stamps = reference[0] * 1e-9
    accepted = [row for row in _loops(balm_build) if row["accepted"] == "1"]
    assert accepted, "no loop accepted"
    revisit = [
        row for row in accepted
        if float(row["query_stamp"]) >= scan_stamps[160] and scan_stamps[100] <= float(row["match_stamp"]) <= scan_stamps[125]
    ]
    assert revisit, f"no accepted loop at the revisit: {accepted}"


def test_balm_trajectory_matches_the_reference(balm_build: Path, real_data: Path) -> None:
    # The reference is the authors' lidar-inertial odometry; consecutive poses agree to
    # 5-8 cm, so 0.25 m RMSE (measured: 0.06 m) is far below any tracking failure
    # (KISS-ICP with its defaults ends at 6.8 m on this bag).
    reference = read_tum(real_data / "balm_ouster" / "reference_lio_tum.txt")
    optimized = absolute_trajectory_error(read_tum(balm_build / "trajectory.tum"), reference)
    odometry = absolute_trajectory_error(read_tum(balm_build / "odometry.tum"), reference)
    assert optimized.rmse < 0.25
    assert optimized.rmse <= odometry.rmse + 0.02


def test_hku_livox_lands_near_the_optimized_reference(real_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "hku"
    result = run_map("build", str(real_data / "hku_mb_livox" / "bag"), "--out", str(out), "--quiet")
    assert result.returncode == 0, result.stderr
    reference = read_tum(real_data / "hku_mb_livox" / "optimized_poses_tum.txt")
    error = absolute_trajectory_error(read_tum(out / "trajectory.tum"), reference)
    assert error.rmse < 0.5  # KISS-ICP alone: 1.5 m; measured here: 0.09 m
    summary = json.loads((out / "summary.json").read_text())
    assert summary["accepted_loops"] >= 1  # the walk turns back on itself several times


def test_orchard_build_accepts_no_false_loop_and_never_worsens_odometry(orchard_build) -> None:
    sim, out = orchard_build
    summary = json.loads((out / "summary.json").read_text())
    gt = summary["ground_truth"]
    assert gt["false_loops"] == 0
    assert gt["optimized_ate_rmse_m"] <= gt["odometry_ate_rmse_m"] + 0.02
    assert gt["optimized_ate_rmse_m"] < 0.5
    # Every accepted loop joins places within 3 m in ground truth.
    truth = read_tum(sim / "ground_truth.tum")
    for row in _loops(out):
        if row["accepted"] != "1":
            continue
        ids = np.searchsorted(truth[0], [float(row["query_stamp"]) * 1e9 - 1e3, float(row["match_stamp"]) * 1e9 - 1e3])
        a, b = truth[1][ids[0], :3, 3], truth[1][ids[1], :3, 3]
        assert np.linalg.norm(a - b) <= 3.0


# -- bad input: one line on stderr, exit code 2, nothing written --------------------------

def _assert_clean_failure(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


def test_missing_path(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _assert_clean_failure(run_map("build", str(tmp_path / "nope.mcap"), "--out", str(out)), "nope.mcap")
    assert not out.exists()


def test_unknown_format(tmp_path: Path) -> None:
    bogus = tmp_path / "scan.txt"
    bogus.write_text("not a bag\n")
    _assert_clean_failure(run_map("build", str(bogus), "--out", str(tmp_path / "out")))
    assert not (tmp_path / "out").exists()


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    _assert_clean_failure(run_map("build", str(tmp_path / "empty"), "--out", str(tmp_path / "out")))


def test_unknown_config_names_the_choices(real_data: Path, tmp_path: Path) -> None:
    result = run_map("build", str(real_data / "balm_ouster" / "bag"), "--config", "nosuch", "--out", str(tmp_path / "o"))
    _assert_clean_failure(result, "nosuch", "orchard")


def test_invalid_config_value_names_the_key(real_data: Path, tmp_path: Path) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text("loops:\n  verification:\n    min_fitness: 2.0\n")
    result = run_map("build", str(real_data / "balm_ouster" / "bag"), "--config", str(config), "--out", str(tmp_path / "o"))
    _assert_clean_failure(result, "loops.verification.min_fitness")


def test_existing_output_is_kept_without_force(real_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    result = run_map("build", str(real_data / "balm_ouster" / "bag"), "--out", str(out))
    _assert_clean_failure(result, "--force")
    assert [p.name for p in out.iterdir()] == ["precious.txt"]


def test_dump_config_resolves_derived_values() -> None:
    result = run_map("dump-config", "orchard")
    assert result.returncode == 0, result.stderr
    import yaml

    config = yaml.safe_load(result.stdout)
    assert config["odometry"]["voxel_size"] > 0
    assert config["loops"]["exclude_recent"] == config["keyframes"]["place_length"] / 2


def test_the_odometry_process_is_spawned_before_the_heavy_imports() -> None:
    # `map build` imports the process's module to spawn it first thing, and the spawned
    # process imports the program's main module again: neither may pull in numpy, pydantic
    # or typer, whose import would delay the first scan.
    probe = (
        "import sys, slam.odometry_process, pipelines.__main__\n"
        "print(sorted(m for m in ('numpy', 'pydantic', 'typer', 'slam.odometry') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_odometry_process_streams_what_odometry_in_this_process_computes(real_data: Path) -> None:
    from slam.config import load_config
    from slam.io import open_source
    from slam.io.source import ScanWindow
    from slam.odometry import make_odometry
    from slam.odometry_process import OdometryProcess

    bag = real_data / "balm_ouster" / "bag"
    # One thread: small_gicp's two-thread reductions differ in the last bit from run to run.
    config = load_config("default", {"odometry": {"max_threads": 1}}).odometry
    here = make_odometry(config)
    expected = [(scan.index, here.register(scan)) for scan in ScanWindow(open_source(bag), 5, 25)]
    # min_points above some scans' counts: those come through as skipped, in order.
    counts = {scan.index: len(scan.points) for scan in ScanWindow(open_source(bag), 5, 25)}
    threshold = sorted(counts.values())[3]
    with OdometryProcess() as front_end:
        streamed = list(front_end.scans(bag, None, (5, 25), config, min_points=1))
    assert [r.index for r in streamed] == [index for index, _ in expected]
    for registered, (_, step) in zip(streamed, expected):
        assert np.array_equal(registered.step.pose, step.pose)
        assert np.array_equal(registered.step.points, step.points)
    assert front_end.report.odometry_seconds > 0
    assert front_end._ring is None  # the sweeps' shared memory is gone once the scans are
    with OdometryProcess() as front_end:
        skipped = [r.index for r in front_end.scans(bag, None, (5, 25), config, min_points=threshold) if r.step is None]
    assert skipped == sorted(index for index, count in counts.items() if count < threshold)


_RING_WRITER = """
import json, sys
import numpy as np
from slam.shared_ring import SharedRing
from multiprocessing import resource_tracker
ring = SharedRing(name=sys.argv[1])
# Not the reader's multiprocessing child, this process has a resource tracker of its own,
# which would remove the segment when it exits.
resource_tracker.unregister(ring._memory._name, "shared_memory")
rng = np.random.default_rng(5)
for i in range(120):
    # 80 B (in the pickle), 40 kB, 320 kB and 800 kB (over half the ring: all in the pickle).
    message = {"i": i, "big": rng.standard_normal((10, 5000, 40000, 100000)[i % 4]), "pose": np.eye(4) * i}
    data, places = ring.put(message, wait=lambda: None)
    print(data.hex(), json.dumps(places), flush=True)
ring.close()
"""


def test_the_shared_ring_carries_arrays_to_another_process_in_order() -> None:
    """Many more bytes than the ring holds, so the writer wraps around and waits for the
    reader; arrays too large for the ring, and small ones, travel in the pickle instead."""
    from multiprocessing import shared_memory

    import pytest

    from slam.shared_ring import SharedRing

    ring = SharedRing(1 << 20)
    writer = subprocess.Popen([sys.executable, "-c", _RING_WRITER, ring.name], stdout=subprocess.PIPE, text=True)
    rng = np.random.default_rng(5)
    through_ring = 0
    for i, line in enumerate(writer.stdout):
        data, places = line.split(" ", 1)
        places = json.loads(places)
        message = ring.take(bytes.fromhex(data), places)
        expected = rng.standard_normal((10, 5000, 40000, 100000)[i % 4])
        assert message["i"] == i and np.array_equal(message["big"], expected)
        assert np.array_equal(message["pose"], np.eye(4) * i)
        assert (places is None) == (i % 4 == 3) and (places == [] if i % 4 == 0 else True)
        through_ring += sum(size for _, size in places or [])
    assert writer.wait(timeout=60) == 0 and i == 119
    assert through_ring > 10 * ring.capacity
    name = ring.name
    ring.close(unlink=True)
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)


def test_odometry_process_deskews_for_a_consumer_that_falls_behind(real_data: Path) -> None:
    import pickle
    import time

    import pytest

    from slam.config import load_config
    from slam.io import open_source
    from slam.io.source import ScanWindow
    from slam.odometry import make_odometry
    from slam.odometry_process import OdometryProcess

    bag = real_data / "balm_ouster" / "bag"
    config = load_config("default", {"odometry": {"max_threads": 1}}).odometry
    here = make_odometry(config)
    voxel = 0.1
    expected = [here.register(scan).sweep.deskewed_sample(voxel) for scan in ScanWindow(open_source(bag), 0, 16)]
    kept = []
    with OdometryProcess(queue_depth=4) as front_end:
        for registered in front_end.scans(bag, None, (0, 16), config, 1, sweep_voxel=voxel):
            time.sleep(0.3)  # slower than registering: the queue fills
            kept.append(registered.step.sweep._sample is not None)
            points, intensity = registered.step.sweep.deskewed_sample(voxel)
            assert np.array_equal(points, expected[len(kept) - 1][0])
            assert np.array_equal(intensity, expected[len(kept) - 1][1])
    # The first scans came while the queue was filling; later ones were sampled by the process.
    assert not kept[0] and sum(kept) >= 8
    sampled = registered.step.sweep
    with pytest.raises(RuntimeError, match="sample only"):
        sampled.deskewed_sample(0.2)
    with pytest.raises(RuntimeError, match="sample only"):
        sampled.points
    assert np.array_equal(pickle.loads(pickle.dumps(sampled)).deskewed_sample(voxel)[0], expected[-1][0])


def test_odometry_process_raises_the_childs_errors(real_data: Path, tmp_path: Path) -> None:
    import pytest

    from slam.config import load_config
    from slam.errors import InputError
    from slam.odometry_process import OdometryProcess

    config = load_config("default").odometry
    with pytest.raises(InputError, match="nowhere"):
        with OdometryProcess() as front_end:
            list(front_end.scans(tmp_path / "nowhere.mcap", None, None, config, 1))
    with pytest.raises(RuntimeError, match="odometry process failed"):
        with OdometryProcess() as front_end:
            list(front_end.scans(real_data / "balm_ouster" / "bag", None, None, None, 1))  # type: ignore[arg-type]


def test_a_failing_recognizer_stops_the_build_and_writes_nothing(real_data: Path, tmp_path: Path) -> None:
    import pytest

    from pipelines.build import BuildPipeline
    from slam.config import load_config

    pipeline = BuildPipeline(
        real_data / "balm_ouster" / "bag", load_config("default"), tmp_path / "out",
        progress=False, report=False, scan_range=(0, 40),
    )

    def broken(place):
        raise RuntimeError("descriptor failed")

    pipeline.recognizer.describe = broken
    with pytest.raises(RuntimeError, match="descriptor failed"):
        pipeline.run()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_the_odometry_process_ends_when_its_parent_is_killed_after_the_last_scan(real_data: Path) -> None:
    """A short bag is read to its end before the queue fills: the odometry process must not
    then wait forever to hand its scans to a parent that is gone."""
    import os
    import signal
    import time

    parent = subprocess.Popen(
        [sys.executable, "-c", (
            "import sys, time\n"
            "from slam.config import load_config\n"
            "from slam.odometry_process import OdometryProcess\n"
            "if __name__ == '__main__':\n"
            "    config = load_config('default', {'odometry': {'max_threads': 1}}).odometry\n"
            "    with OdometryProcess() as f:\n"
            f"        f.scans({str(real_data / 'balm_ouster' / 'bag')!r}, None, (0, 12), config, 1)\n"
            "        print(f._process.pid, flush=True)\n"
            "        time.sleep(120)\n"
        )],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    child = int(parent.stdout.readline())
    time.sleep(8.0)  # 12 scans read, registered and queued: fewer than the queue holds
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    assert _ends_within([child], 15), "odometry process outlived its killed parent"


def test_the_odometry_process_ends_when_its_parent_dies_before_giving_it_an_input() -> None:
    import os
    import signal

    parent = subprocess.Popen(
        [sys.executable, "-c", (
            "import time\n"
            "from slam.odometry_process import OdometryProcess\n"
            "if __name__ == '__main__':\n"
            "    with OdometryProcess() as f:\n"
            "        print(f._process.pid, flush=True)\n"
            "        time.sleep(120)\n"
        )],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    child = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    assert _ends_within([child], 15), "odometry process waited for an input from a dead parent"


def test_an_odometry_process_reads_one_input(real_data: Path) -> None:
    import pytest

    from slam.config import load_config
    from slam.odometry_process import OdometryProcess

    config = load_config("default", {"odometry": {"max_threads": 1}}).odometry
    with OdometryProcess() as front_end:
        assert len(list(front_end.scans(real_data / "balm_ouster" / "bag", None, (0, 3), config, 1))) == 3
        with pytest.raises(RuntimeError, match="one input"):
            front_end.scans(real_data / "balm_ouster" / "bag", None, (0, 3), config, 1)


def test_the_odometry_process_runs_the_callers_calls_after_its_scans(real_data: Path) -> None:
    """Done with the scans, the process frees its local map and runs what the build hands it
    (the report's figures): results come back, and a call's error is raised here by name."""
    import math
    import os
    import pickle

    import pytest

    from slam.config import load_config
    from slam.odometry_process import OdometryProcess

    config = load_config("default", {"odometry": {"max_threads": 1}}).odometry
    with OdometryProcess() as front_end:
        scans = front_end.scans(real_data / "balm_ouster" / "bag", None, (0, 3), config, 1, then_import=("json",))
        assert len(list(scans)) == 3
        assert front_end.call(os.getpid).result() == front_end._process.pid != os.getpid()
        assert front_end.call(math.hypot, 3.0, 4.0).result() == 5.0
        with pytest.raises(RuntimeError, match="ValueError: math domain error"):
            front_end.call(math.sqrt, -1.0).result()
        assert front_end.call(sorted, [2, 1]).result() == [1, 2]  # still serving after an error
        with pytest.raises((pickle.PicklingError, AttributeError, TypeError)):
            front_end.call(sorted, [lambda: 0])  # unpicklable: raised here, not lost in a queue
        assert front_end.call(sorted, [3, 1]).result() == [1, 3]
        front_end._process.kill()
        with pytest.raises(RuntimeError, match="ended without a word"):
            front_end.call(os.getpid).result()


def _ends_within(pids: list[int], seconds: float) -> bool:
    """True once none of ``pids`` runs (gone or a zombie) within ``seconds``."""
    import time

    def running(pid: int) -> bool:
        status = Path(f"/proc/{pid}/status")
        try:
            return "Z" not in status.read_text().split("State:")[1][:4]
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and any(running(pid) for pid in pids):
        time.sleep(0.2)
    return not any(running(pid) for pid in pids)


def test_the_odometry_process_ends_when_the_build_is_killed(real_data: Path, tmp_path: Path) -> None:
    import os
    import signal
    import time

    build = subprocess.Popen(
        [sys.executable, "-m", "pipelines.cli", "build", str(real_data / "balm_ouster" / "bag"),
         "--out", str(tmp_path / "out"), "--quiet", "--no-report"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    children: list[int] = []
    deadline = time.monotonic() + 60
    while not children and time.monotonic() < deadline and build.poll() is None:
        time.sleep(0.2)
        for task in Path(f"/proc/{build.pid}/task").iterdir():
            children += [int(pid) for pid in (task / "children").read_text().split()]
    assert children, "map build started no odometry process"
    time.sleep(2.0)  # it goes on filling the queue that nobody will empty
    os.kill(build.pid, signal.SIGKILL)
    build.wait()
    assert _ends_within(children, 20), f"odometry process {children} outlived the killed build"
