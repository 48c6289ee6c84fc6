"""`map batch` on a local Ray with 2 CPUs, and `map merge` of N sessions.

Bags (simulated once per module, 200 scans each, 2 rows x 16 m): an orchard in summer, the
same orchard in spring driven 0.3 m / 0.2 m aside, an orchard of another layout seed (same
design, other trees, terrain and headland: driven the same way, its loops with the first
agree on one transform, and about a third of its places pass ICP's gates there), and a file
that is no bag. The first batch builds them all; the tests read its outputs, resume it and
kill a worker.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import run_map

ray = pytest.importorskip("ray")

# Every test here needs the module's batch of simulated bags built (or a Ray cluster started).
pytestmark = pytest.mark.slow

from pipelines.batch import build_session, expand_inputs, run_batch  # noqa: E402
from slam.config import load_config  # noqa: E402


def _simulate(root: Path, **options) -> Path:
    from pipelines.simulate import run_simulate

    run_simulate("orchard", root, rows=2, row_length=16.0, cruises=1, scans=200, progress=False, **options)
    return root


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    broken = root / "broken.mcap"
    broken.write_bytes(b"not a bag at all\n" * 1000)
    return {
        "summer": _simulate(root / "summer", season="summer", seed=7),
        "spring": _simulate(root / "spring", season="spring", seed=7, route_offset=(0.3, 0.2)),
        "other": _simulate(root / "other", season="summer", seed=9),
        "broken": broken,
    }


@pytest.fixture(scope="module")
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=128 << 20, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def config():
    return load_config("orchard", {})


@pytest.fixture(scope="module")
def first_batch(bags, local_ray, config, tmp_path_factory):
    # A list file names the bags: one of the input forms, and the order of the sessions.
    listing = tmp_path_factory.mktemp("inputs") / "bags.txt"
    listing.write_text("".join(f"{bags[n] / 'bag' if n != 'broken' else bags[n]}\n" for n in ("summer", "spring", "other", "broken")))
    out = tmp_path_factory.mktemp("batch") / "out"
    return run_batch([listing], out, config, progress=False)


def _bag(result, name: str) -> dict:
    return next(b for b in result.bags if b["name"] == name)


def test_inputs_expand_from_folders_globs_and_lists(bags, tmp_path: Path) -> None:
    root = bags["summer"].parent
    # A folder of bags, sorted; `map simulate` outputs hold theirs in bag/.
    assert expand_inputs([root]) == [bags["broken"]] + [bags[n] / "bag" for n in ("other", "spring", "summer")]
    assert expand_inputs([str(root / "s*" / "bag")]) == [bags["spring"] / "bag", bags["summer"] / "bag"]


def test_tasks_carry_a_runtime_env_only_where_the_workers_lack_the_drivers_policy(local_ray, monkeypatch) -> None:
    from pipelines.batch import _environment_option

    policy = os.environ["OMP_WAIT_POLICY"]  # conftest's, set before the module's Ray started
    probe = ray.remote(lambda: os.environ.get("OMP_WAIT_POLICY"))
    # A Ray the caller started in this process: its workers inherited the driver's policy.
    assert _environment_option(ray, "caller") == {}
    assert ray.get(probe.options(num_cpus=0).remote()) == policy
    # The driver's policy changed after that Ray started: its workers still have the old one,
    # so the tasks ship the new one, and a task with it runs with it.
    changed = "ACTIVE" if policy != "ACTIVE" else "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", changed)
    option = _environment_option(ray, "caller")
    assert option == {"runtime_env": {"env_vars": {"OMP_WAIT_POLICY": changed}}}
    assert ray.get(probe.options(num_cpus=0).remote()) == policy
    assert ray.get(probe.options(num_cpus=0, **option).remote()) == changed
    # A joined cluster ships it whatever its workers have; a driver without one ships the default.
    monkeypatch.setenv("OMP_WAIT_POLICY", policy)
    assert _environment_option(ray, "joined") == {"runtime_env": {"env_vars": {"OMP_WAIT_POLICY": policy}}}
    monkeypatch.delenv("OMP_WAIT_POLICY")
    assert _environment_option(ray, "caller") == {"runtime_env": {"env_vars": {"OMP_WAIT_POLICY": "PASSIVE"}}}


def test_map_batch_on_the_local_ray_it_starts_ships_no_runtime_env(tmp_path: Path) -> None:
    # `map batch` without --address starts a Ray of its own (its workers forked from it, with
    # the policy the command sets): its tasks carry none. One bag that fails at once: no build.
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not a bag at all\n" * 1000)
    out = tmp_path / "out"
    result = run_map("batch", str(broken), "--out", str(out), "--num-cpus", "1", "--no-merge", "--quiet")
    assert result.returncode == 2, result.stderr
    record = json.loads((out / "batch.json").read_text())
    assert record["failed"] == ["broken"] and record["runtime_env"] is None


def test_a_broken_bag_is_reported_and_the_rest_go_on(first_batch, bags) -> None:
    assert first_batch.exit_code == 3
    broken = _bag(first_batch, "broken")
    assert broken["status"] == "failed" and broken["error"] and "\n" not in broken["error"]
    record = json.loads((first_batch.out / "batch.json").read_text())
    assert record["failed"] == ["broken"] and record["exit_code"] == 3
    assert record["succeeded"] == ["summer", "spring", "other"]
    assert record["runtime_env"] is None  # this process's Ray: its workers have the policy
    for name in record["succeeded"]:
        session = first_batch.out / "sessions" / name
        assert _bag(first_batch, name)["status"] == "built"
        for output in ("map.db", "map.ply", "trajectory.tum", "summary.json", "session.json"):
            assert (session / output).is_file(), (name, output)


def test_the_two_seasons_join_and_the_other_orchard_stays_apart(first_batch, bags) -> None:
    from pipelines.relocalize import read_reference
    from slam.database import open_database
    from slam.evaluation import associate
    from slam.relocalization import map_alignment, pose_errors
    from slam.trajectory import read_tum

    merged = first_batch.out / "merged"
    summary = json.loads((merged / "merge.json").read_text())
    assert summary["components"] == [["summer", "spring"], ["other"]]
    assert summary["merged_map_sessions"] == ["summer", "spring"] and summary["apart"] == ["other"]
    (pair,) = [p for p in summary["pairs"] if p["sessions"] == ["summer", "spring"]]
    assert pair["joined"] and pair["consistent"] >= summary["min_loops_to_join"]
    other = next(s for s in summary["sessions"] if s["name"] == "other")
    assert other["apart"] and other["reason"]
    # The other orchard's pairs held enough agreeing loops to join, and were undone: most of
    # the places they put together fail ICP's gates there.
    for first in ("summer", "spring"):
        (cross,) = [p for p in summary["pairs"] if p["sessions"] == [first, "other"]]
        assert not cross["joined"] and cross["consistent"] >= summary["min_loops_to_join"], cross
        assert cross["places"]["refuted"] > cross["places"]["confirmed"] and "contradicted" in cross["reason"]
    assert pair["places"]["refuted"] == 0 and pair["places"]["confirmed"] >= summary["min_loops_to_join"]
    assert summary["batch"]["failed"][0]["name"] == "broken"
    report = (merged / "report.html").read_text()
    assert "Stayed apart" in report and "other" in report and "broken" in report
    database = open_database(merged / "map.db")
    assert len(database.session_info) == 2 and database.poses.shape[0] == summary["keyframes"]
    # The spring session's scans in the merged (summer) frame, against their truth moved there.
    summer_db = open_database(first_batch.out / "sessions" / "summer" / "map.db")
    to_map = np.linalg.inv(map_alignment(summer_db, read_reference(bags["summer"])))
    truth = read_reference(bags["spring"])
    stamps, poses = read_tum(merged / "trajectories" / "spring.tum")
    est, ref = associate(stamps, truth[0])
    translation, rotation = pose_errors(poses[est], to_map @ truth[1][ref])
    assert len(est) == len(stamps) == 200
    assert translation.max() < 0.5 and rotation.max() < 3.0, (translation.max(), rotation.max())
    for name in ("summer", "spring", "other"):
        assert (merged / "trajectories" / f"{name}.tum").is_file()


def test_resuming_rebuilds_nothing(first_batch, bags, config) -> None:
    sessions = first_batch.out / "sessions"
    before = {name: (sessions / name / "map.db").stat().st_mtime_ns for name in ("summer", "spring", "other")}
    merged_before = (first_batch.out / "merged" / "map.db").stat().st_mtime_ns
    again = run_batch([bags[n] / "bag" for n in ("summer", "spring", "other")] + [bags["broken"]],
                      first_batch.out, config, progress=False)
    assert again.exit_code == 3
    assert [b["status"] for b in again.bags] == ["reused", "reused", "reused", "failed"]
    assert before == {name: (sessions / name / "map.db").stat().st_mtime_ns for name in before}
    assert (first_batch.out / "merged" / "map.db").stat().st_mtime_ns == merged_before
    assert json.loads((first_batch.out / "batch.json").read_text())["merge"]["status"] == "reused"


def test_a_worker_killed_mid_task_is_retried(first_batch, bags, config, tmp_path: Path) -> None:
    marker = str(tmp_path / "killed")

    def killed_once(bag, out_dir, config, hash_mode, report):
        # The first attempt kills its own worker process (a real SIGKILL); later ones build.
        if not os.path.exists(marker):
            with open(marker, "w") as f:
                f.write(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return build_session(bag, out_dir, config, hash_mode, report)

    result = run_batch([bags["summer"] / "bag"], first_batch.out, config, max_retries=1, merge=False,
                       progress=False, build=killed_once)
    (summer,) = result.bags
    assert result.exit_code == 0 and summer["status"] == "reused"
    assert summer["pid"] != int(Path(marker).read_text())  # answered by another worker
    # Without retries the same death fails the bag, and the batch says so.
    os.remove(marker)
    result = run_batch([bags["summer"] / "bag"], first_batch.out, config, max_retries=0, merge=False,
                       progress=False, build=killed_once)
    assert result.exit_code == 2 and "worker died" in result.bags[0]["error"]


def test_map_merge_of_two_databases_writes_the_merged_folder(first_batch, tmp_path: Path) -> None:
    sessions = first_batch.out / "sessions"
    out = tmp_path / "merged"
    result = run_map("merge", str(sessions / "summer" / "map.db"), str(sessions / "spring" / "map.db"),
                     "--out", str(out), "--quiet")
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "merge.json").read_text())
    assert summary["components"] == [["summer", "spring"]] and summary["apart"] == []
    assert summary["inter_session_inliers"] >= summary["min_loops_to_join"]
    for name in ("map.db", "map.ply", "report.html", "trajectories/summer.tum", "trajectories/spring.tum"):
        assert (out / name).is_file(), name


# -- a two-node cluster of `ray start` processes on this machine's loopback ---------------------

LOOPBACK = "127.0.0.2"  # Ray turns 127.0.0.1 into the machine's network address; 127.0.0.2 it keeps


def _start_node(arguments: list[str], env: dict) -> subprocess.Popen:
    """`ray start ... --block` (the process owns its node's processes and stops them on
    SIGTERM), returned once it says the node runs."""
    node = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", *arguments, "--num-cpus", "1",
         "--node-ip-address", LOOPBACK, "--object-store-memory", str(100 << 20), "--disable-usage-stats", "--block"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )
    lines = []
    for line in node.stdout:
        lines.append(line)
        if "Ray runtime started" in line:
            threading.Thread(target=lambda: [None for _ in node.stdout], daemon=True).start()
            return node
    node.wait()
    raise AssertionError("ray start failed:\n" + "".join(lines[-20:]))


def test_map_batch_on_a_two_node_cluster(bags, tmp_path: Path) -> None:
    with socket.socket() as probe:
        probe.bind((LOOPBACK, 0))
        port = probe.getsockname()[1]
    # Ray's token authentication, with a token of this test's own for the nodes and the driver.
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    nodes = []
    try:
        nodes.append(_start_node(["--head", "--port", str(port), "--include-dashboard", "false"], env))
        nodes.append(_start_node(["--address", f"{LOOPBACK}:{port}"], env))
        out = tmp_path / "out"
        # What runs where is under test here, not the preset: the default one's odometry is
        # small_gicp's native GICP, a fraction of the orchard preset's time.
        result = run_map("batch", str(bags["summer"] / "bag"), str(bags["spring"] / "bag"), "--out", str(out),
                         "--config", "default", "--address", f"{LOOPBACK}:{port}", "--no-merge", "--quiet", env=env)
        assert result.returncode == 0, result.stderr
        record = json.loads((out / "batch.json").read_text())
        assert [b["status"] for b in record["bags"]] == ["built", "built"]
        # Nodes of `ray start` have their own environment: the tasks carry the driver's policy.
        assert record["runtime_env"] == {"env_vars": {"OMP_WAIT_POLICY": os.environ["OMP_WAIT_POLICY"]}}
        # One CPU a node and one a bag: the two builds ran on the two nodes.
        assert len({b["node"] for b in record["bags"]}) == 2
        assert (out / "sessions" / "spring" / "map.db").is_file()
    finally:
        for node in reversed(nodes):
            node.send_signal(signal.SIGTERM)
        for node in nodes:
            node.wait(timeout=120)
