"""A seeded sample of the fuzz campaign (benchmarks/fuzz_inputs.py): broken inputs of every
kind end in usable scans (with a warning where something was skipped) or one `error:` line,
never a traceback, a hang or unbounded memory."""

from __future__ import annotations

import importlib.util
import json
import random
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from conftest import run_map

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "fuzz_inputs.py"
CLEAN = {"ok", "ok-warned", "error"}


@pytest.fixture(scope="module")
def fuzz():
    spec = importlib.util.spec_from_file_location("fuzz_inputs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_inputs"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bases(fuzz, tmp_path_factory: pytest.TempPathFactory):
    """The campaign's unbroken inputs of every kind (six thinned real scans each)."""
    return fuzz.Bases(tmp_path_factory.mktemp("fuzz") / "base")


def test_a_hundred_broken_inputs_of_every_kind_read_cleanly(tmp_path: Path) -> None:
    """The readers on 104 seeded cases (13 of each input kind, byte- and message-level), in a
    process limited to 4 GiB of address space, each case under a 60 s alarm."""
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--mode", "reader", "--cases", "104", "--seed", "11",
         "--out", str(tmp_path), "--memory-gib", "4"],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    records = [json.loads(line) for line in (tmp_path / "results-reader-seed11.jsonl").read_text().splitlines()]
    assert len(records) == 104
    outcomes = Counter(r["outcome"] for r in records)
    bad = [f"{r['case']}: {r['outcome']}: {r['detail'][-300:]}" for r in records if r["outcome"] not in CLEAN | {"skipped"}]
    assert not bad, "\n".join(bad)
    assert outcomes["skipped"] <= 2  # mutations the writer itself cannot write
    # Both ends are exercised: inputs that keep usable scans and inputs that are refused.
    assert outcomes["ok-warned"] >= 10 and outcomes["error"] >= 10 and outcomes["ok"] >= 10
    per_kind = Counter(r["kind"] for r in records)
    assert set(per_kind) == {"rosbag2-mcap", "rosbag2-sqlite3", "mcap-ros2", "mcap-ros1", "ros1-bag", "kitti", "pcd", "ply"}


@pytest.mark.parametrize(
    ("kind", "mutation", "expected"),
    [
        ("mcap-ros2", "bytes:repeat-block", {"ok-warned", "error"}),  # was a MemoryError
        ("ros1-bag", "empty-all", {"error"}),
    ],
)
def test_map_build_on_broken_bags(fuzz, bases, tmp_path: Path, kind: str, mutation: str, expected: set[str]) -> None:
    """The whole command in a subprocess under RLIMIT_AS, classified like the campaign."""
    record = fuzz.run_case(fuzz.Case(0, kind, mutation, seed=5), bases, tmp_path / "cases", memory_gib=4, keep=False)
    assert record["outcome"] in expected, record


def test_skipped_stamps_are_told_on_stderr_and_in_the_summary(fuzz, bases, tmp_path: Path) -> None:
    """Stamps that do not increase (all equal was a ValueError from the trajectory's slerp)."""
    entries, _ = fuzz.message_mutations()["stamps-decreasing"](list(bases.scans), random.Random(0))
    bag = fuzz.write_messages(tmp_path / "in", "rosbag2-mcap", entries)
    out = tmp_path / "out"
    result = run_map("build", str(bag), "--out", str(out), "--no-report")
    assert result.returncode == 0, result.stderr
    warnings = json.loads((out / "summary.json").read_text())["warnings"]
    (stamps,) = [w for w in warnings if "stamps" in w]
    assert stamps.startswith(f"{fuzz.BASE_SCANS - 1} of {fuzz.BASE_SCANS} messages")
    assert "warning:" in result.stderr and "decreasing stamps" in " ".join(result.stderr.split())


def test_broken_trajectories_and_config_files_are_one_line_errors(fuzz, tmp_path: Path) -> None:
    """`map eval-trajectory`'s and `--config`'s readers, in process, on every mutation."""
    from pipelines.eval_trajectory import evaluate_files
    from slam.config import load_config
    from slam.errors import LoopmapError

    outcomes: Counter = Counter()

    def attempt(call, *args, **kwargs) -> None:
        try:
            call(*args, **kwargs)
            outcomes["ok"] += 1
        except LoopmapError as error:
            assert str(error) and "\n" not in str(error)
            outcomes["error"] += 1

    estimate, truth = tmp_path / "estimate.txt", tmp_path / "truth.txt"
    for mutation in fuzz.OTHER_MUTATIONS["eval-trajectory"]:
        for seed in range(3):
            rng = random.Random(seed)
            estimate.write_text(fuzz._broken_trajectory(rng, mutation), encoding="latin-1")
            truth.write_text("\n".join(fuzz._tum_lines(rng)) + "\n")
            attempt(evaluate_files, estimate, truth, align="se3", tolerance_s=0.02)
            attempt(evaluate_files, truth, estimate, align="sim3", tolerance_s=0.02)
    for mutation in fuzz.OTHER_MUTATIONS["config"]:
        config = tmp_path / mutation / "config.yaml"
        config.parent.mkdir()
        fuzz.write_broken_config(config, random.Random(1), mutation)
        attempt(load_config, str(config), {})
    assert outcomes["error"] >= 40 and outcomes["ok"] >= 10


# -- regressions of what the campaign found ----------------------------------------------------

def test_a_message_count_no_file_could_hold_is_not_used(fuzz, bases, tmp_path: Path) -> None:
    """metadata.yaml claiming 2**64 messages made len() raise OverflowError mid-build."""
    import shutil

    import yaml

    from slam.io import open_source

    bag = tmp_path / "bag"
    shutil.copytree(bases.inputs["rosbag2-mcap"], bag)
    document = yaml.safe_load((bag / "metadata.yaml").read_text())
    information = document["rosbag2_bagfile_information"]
    information["message_count"] = 2**64
    for entry in information["topics_with_message_count"]:
        entry["message_count"] = 2**64
    (bag / "metadata.yaml").write_text(yaml.safe_dump(document))
    source = open_source(bag)
    assert len(source) == 0  # unknown until read
    assert len(list(source)) == fuzz.BASE_SCANS and len(source) == fuzz.BASE_SCANS
    (warning,) = [w for w in source.info.warnings if "messages on /points" in w]
    assert f"lists {2**64} messages" in warning and "not used" in warning


def _cloud_cases(fuzz, scan) -> dict[str, tuple[str, bytes]]:
    """name -> (suffix, file) that Open3D crashed on or filled with whatever memory held."""
    ply = fuzz.cloud_file_bytes(".ply", fuzz.scan_columns(scan))
    pcd = fuzz.cloud_file_bytes(".pcd", fuzz.scan_columns(scan))
    ascii_pcd = fuzz._as_ascii(pcd, fuzz.scan_columns(scan))
    ascii_ply = fuzz._as_ascii(ply, fuzz.scan_columns(scan))
    return {
        "bare property line (segfault)": (".ply", ply.replace(b"end_header\n", b"property\nend_header\n")),
        "list without its types (segfault)": (".ply", ply.replace(b"end_header\n", b"property list uchar\nend_header\n")),
        "no x (garbage x)": (".ply", ply.replace(b"property float x\n", b"")),
        "int16 coordinates (skipped by Open3D)": (".ply", ply.replace(b"property float", b"property short", 3)),
        "ascii cut short (garbage points)": (".pcd", ascii_pcd[: len(ascii_pcd) * 2 // 3]),
        "ascii non-number (garbage points)": (".ply", ascii_ply.replace(b"\n", b"\n0x1F ", 40)),
        "fields and sizes disagree": (".pcd", pcd.replace(b"SIZE 4 4 4 4", b"SIZE 4 4 4")),
    }


@pytest.mark.parametrize("case", ["bare property line (segfault)", "list without its types (segfault)",
                                  "no x (garbage x)", "int16 coordinates (skipped by Open3D)",
                                  "ascii cut short (garbage points)", "ascii non-number (garbage points)",
                                  "fields and sizes disagree"])
def test_cloud_files_open3d_would_misread_are_skipped_with_their_reason(fuzz, bases, tmp_path: Path, case: str) -> None:
    """A damaged file among good ones is skipped with a warning naming it and why; a folder of
    only such files is one error line that says why (was: "no scan has any valid point")."""
    from slam.errors import InputError
    from slam.io import open_source

    suffix, damaged = _cloud_cases(fuzz, bases.scans[0])[case]
    good = [fuzz.cloud_file_bytes(suffix, fuzz.scan_columns(s)) for s in bases.scans[1:3]]
    mixed = fuzz.write_cloud_folder(tmp_path / "mixed", suffix, [damaged, *good])
    source = open_source(mixed)
    assert len(list(source)) == 2
    (warning,) = [w for w in source.info.warnings if w.startswith(f"skipped scan_0{suffix}")]
    assert "not a readable" in warning
    only = fuzz.write_cloud_folder(tmp_path / "only", suffix, [damaged, damaged])
    with pytest.raises(InputError) as caught:
        list(open_source(only))
    assert "skipped 2 of 2; the first, scan_0" in str(caught.value) and warning.split(": ", 1)[1] in str(caught.value)



def test_trajectories_with_no_rotation_or_no_motion_are_refused_not_scored(fuzz, tmp_path: Path) -> None:
    """KITTI poses of all zeros scored ATE 0.000 m under sim3 (a zero scale), with a numpy
    warning; a reference that stands still did the same."""
    from pipelines.eval_trajectory import evaluate_files
    from slam.errors import InputError

    moving = tmp_path / "moving.txt"
    moving.write_text("\n".join(fuzz._tum_lines(random.Random(0))) + "\n")
    zeros = tmp_path / "zeros.txt"
    zeros.write_text(fuzz._broken_trajectory(random.Random(0), "kitti-singular"))
    still = tmp_path / "still.txt"
    still.write_text("".join(f"{0.1 * k:.1f} 1 2 3 0 0 0 1\n" for k in range(30)))
    with pytest.raises(InputError, match="not a rotation"):
        evaluate_files(moving, zeros, align="se3")
    for estimate, truth in ((moving, still), (still, moving)):
        with pytest.raises(InputError, match="stands still"):
            evaluate_files(estimate, truth, align="sim3")
    assert evaluate_files(still, moving, align="se3")["matched"] == 30  # rigid alignment is defined
    for tolerance in (-1.0, float("nan")):  # was "only 0 poses match within nan s"
        with pytest.raises(InputError, match="--tolerance must be 0 s or more"):
            evaluate_files(moving, moving, tolerance_s=tolerance)


@pytest.mark.parametrize("text", ["odometry:\n  voxel_size: .inf\n", "keyframes:\n  distance: .inf\n",
                                  "odometry:\n  voxel_size: .nan\n"])
def test_infinite_or_nan_settings_are_refused(tmp_path: Path, text: str) -> None:
    """`voxel_size: .inf` passed gt=0 and a build ran to exit 0 on it."""
    from slam.config import load_config
    from slam.errors import LoopmapError

    config = tmp_path / "config.yaml"
    config.write_text(text)
    with pytest.raises(LoopmapError, match="finite number|greater than 0"):
        load_config(str(config), {})


def test_scans_too_small_to_register_are_told(fuzz, bases, tmp_path: Path) -> None:
    """Scans under input.min_points were left out of a build with exit 0 and no warning."""
    scans = [fuzz._first_points(s, 5) if k in (1, 3) else s for k, s in enumerate(bases.scans)]
    bag = fuzz.write_messages(tmp_path / "in", "rosbag2-sqlite3", fuzz.cloud_entries(scans))
    out = tmp_path / "out"
    result = run_map("build", str(bag), "--out", str(out), "--no-report", "--quiet")
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"] == fuzz.BASE_SCANS - 2
    assert f"2 of {fuzz.BASE_SCANS} scans have fewer than input.min_points = 50 valid points (the first is scan 1): skipped" in summary["warnings"]


def test_an_mcap_chunk_that_fails_its_crc_is_not_read_as_points(fuzz, bases, tmp_path: Path) -> None:
    """rosbags does not check chunk CRCs: a flipped bit in a chunk's points came out as a
    changed point, exit 0 and no warning. A chunk whose CRC is right still reads as before."""
    import shutil
    import struct
    import zlib

    from slam.errors import InputError
    from slam.io import open_source
    from slam.io.linear_readers import mcap_chunk_records

    for right in (True, False):
        bag = tmp_path / f"bag-{right}"
        shutil.copytree(bases.inputs["rosbag2-mcap"], bag)
        (mcap,) = bag.glob("*.mcap")
        data = bytearray(mcap.read_bytes())
        chunks = [offset for offset, opcode, _ in fuzz._mcap_records(bytes(data)) if opcode == 0x06]
        for offset in chunks:  # rosbags writes no CRC (0): the one a recorder would write, or not
            length = struct.unpack_from("<Q", data, offset + 1)[0]
            crc = zlib.crc32(mcap_chunk_records(bytes(data[offset + 9 : offset + 9 + length])))
            struct.pack_into("<I", data, offset + 9 + 24, crc if right else crc ^ 1)
        mcap.write_bytes(bytes(data))
        if right:
            source = open_source(bag)
            assert len(list(source)) == fuzz.BASE_SCANS and not source.info.warnings
        else:
            with pytest.raises(InputError, match=r"no messages \(skipped a corrupt chunk at byte \d+ \(size or CRC mismatch\)\)"):
                list(open_source(bag))


def test_a_config_key_given_twice_is_refused(tmp_path: Path) -> None:
    """PyYAML keeps the last of two `odometry:` sections: the first was dropped without a word."""
    from slam.config import load_config
    from slam.errors import LoopmapError

    config = tmp_path / "config.yaml"
    config.write_text("odometry:\n  voxel_size: 0.5\nloops: {}\nodometry:\n  max_range: 40\n")
    with pytest.raises(LoopmapError, match="key 'odometry' given twice") as caught:
        load_config(str(config), {})
    assert "line 4" in str(caught.value)


def test_counts_and_names_that_are_off_are_not_called_damage(fuzz, bases, tmp_path: Path) -> None:
    """Two copies of a bag file listed in metadata.yaml were '6 of 6 messages' duplicated (of
    12 read); an MCAP named .bag was 'damaged or truncated'."""
    import shutil

    from slam.io import open_source

    path, _ = fuzz._structure_input("rosbag2-mcap", "bag-file-duplicated", bases, tmp_path / "twice", random.Random(0))
    source = open_source(path)
    assert len(list(source)) == fuzz.BASE_SCANS
    assert any(w.startswith(f"{fuzz.BASE_SCANS} of {2 * fuzz.BASE_SCANS} messages have duplicated") for w in source.info.warnings)
    renamed = tmp_path / "in.bag"
    shutil.copy(bases.inputs["mcap-ros2"], renamed)
    source = open_source(renamed)
    assert len(list(source)) == fuzz.BASE_SCANS and not source.info.warnings
