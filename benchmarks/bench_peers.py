"""loopmap against its peers on the same bags, in one run: `map build` (as shipped), KISS-ICP
alone and KISS-SLAM (default config and one tuned for short runs).

    .venv/bin/python benchmarks/bench_peers.py                    # everything, fresh
    .venv/bin/python benchmarks/bench_peers.py --bags balm,orchard-small --resume

Run it with the project's venv. The peers live in a virtualenv of their own
(`benchmarks/.peers-venv/`, git-ignored), created here on first use with pinned versions:
kiss-slam and map-closures pin numpy < 2.3 and pull the full open3d, which must not enter the
project's venv. Each system runs as a separate process under `/usr/bin/time -v` (wall clock,
peak RSS; the peak is the larger of GNU time's and the process tree's summed RSS sampled every
0.1 s, since loopmap registers scans in a child process), in a folder of its own (the peers write their outputs relative to the working
directory). Their trajectories are then read back and evaluated with loopmap's own metrics
(`slam.evaluation`: ATE after SE(3) alignment, KITTI-style RPE), and every accepted loop is
checked against ground truth with one rule for all systems (see `judge_loops`).

With ``--rounds 2`` every system runs twice per bag, the second time in the reverse order
(loopmap, KISS-ICP, KISS-SLAM, KISS-SLAM short, then back): this machine's speed drifts by
tens of percent within minutes, and in one pass the first system of a bag and the last run
minutes apart. The reported wall and CPU times are the means of the rounds (which cancels
a steady drift), the peak RSS the larger; every round's figures are in results.json.

Writes WORK/results.json (every figure, the commands, machine, load averages), WORK/results.md
(the tables of docs/benchmarks.md "Against peers") and one plot per bag, docs/img/peers_BAG.png.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PEERS_VENV = ROOT / "benchmarks" / ".peers-venv"
# Pinned so a rerun measures the same peers; kiss-icp is the version in loopmap's venv too.
PEER_PACKAGES = [
    "kiss-slam==0.0.2", "map-closures==2.2.0", "kiss-icp==1.3.0", "numpy<2.3",
    "rosbags==0.11.9",  # KISS-ICP's rosbag dataloader
    "pillow", "matplotlib",  # imported by kiss_slam_pipeline but not declared by kiss-slam 0.0.2
]
REAL_DATA = ROOT.parent / "shared" / "data" / "real"
FALSE_LOOP_M = 3.0  # as pipelines/build.py `_false_loops`
# KISS-SLAM tuned for short orchard/indoor runs: its local maps are cut every 100 m of
# straight-line distance by default, so these few-hundred-metre runs hold one each and
# MapClosures has nothing to close. Chosen from a sweep on orchard-summer (docs/benchmarks.md).
SHORT_SPLITTING_M = 20.0


@dataclass
class Bag:
    name: str
    path: Path
    truth: Path
    preset: str
    truth_kind: str  # "ground truth" (simulated) or "reference" (another estimate)
    simulate: list[str] = field(default_factory=list)  # `map simulate` arguments, if simulated
    note: str = ""


def bag_catalogue(work: Path) -> dict[str, Bag]:
    bags = work / "bags"

    def simulated(name: str, preset: str, args: list[str], note: str) -> Bag:
        return Bag(name, bags / name / "bag", bags / name / "ground_truth.tum", preset, "ground truth", args, note)

    return {
        "orchard-summer": simulated(
            "orchard-summer", "orchard", ["orchard", "--rows", "4", "--row-length", "30"],
            "sim orchard summer, seed 7, 4 rows x 30 m, 2 cruises",
        ),
        "orchard-spring": simulated(
            "orchard-spring", "orchard", ["orchard", "--rows", "4", "--row-length", "30", "--season", "spring"],
            "sim orchard spring, seed 7, 4 rows x 30 m, 2 cruises",
        ),
        "indoor": simulated("indoor", "indoor", ["indoor"], "sim indoor defaults, 2 laps (last reversed)"),
        "balm": Bag(
            "balm", REAL_DATA / "balm_ouster" / "bag", REAL_DATA / "balm_ouster" / "reference_lio_tum.txt",
            "default", "reference", note="balm_ouster, 2 Hz hand-held Ouster, ref. LIO",
        ),
        "hku": Bag(
            "hku", REAL_DATA / "hku_mb_livox" / "bag", REAL_DATA / "hku_mb_livox" / "optimized_poses_tum.txt",
            "default", "reference", note="hku_mb_livox, Livox Avia, ref. FAST-LIO2 + SC optimized",
        ),
        # Small enough to check the whole chain in a few minutes.
        "orchard-small": simulated(
            "orchard-small", "orchard", ["orchard", "--seed", "3", "--rows", "2", "--row-length", "16"],
            "sim orchard summer, seed 3, 2 rows x 16 m, 2 cruises",
        ),
    }


DEFAULT_BAGS = ["orchard-summer", "orchard-spring", "indoor", "balm", "hku"]
SYSTEMS = ["loopmap", "kiss-icp", "kiss-slam", "kiss-slam-short"]
PEERS = ["kiss-icp", "kiss-slam", "kiss-slam-short"]
# loopmap sets OMP_WAIT_POLICY=PASSIVE itself (the `map` command); the earlier `loopmap-passive`
# system, which set it from outside, is therefore the same run as `loopmap` and is gone.
OURS = ["loopmap"]


# --- environment ---------------------------------------------------------------------------

def ensure_time_tool() -> Path:
    """GNU time (Debian's `time` package) for wall clock and peak RSS of a process."""
    tool = Path("/usr/bin/time")
    if not tool.exists():
        subprocess.run(["apt-get", "install", "-y", "time"], check=True)
    return tool


def ensure_peers_venv(venv: Path) -> dict[str, str]:
    """Create (once) the peers' virtualenv; the versions of what it runs."""
    python = venv / "bin" / "python"
    if not (venv / "bin" / "kiss_slam_pipeline").exists():
        subprocess.run([shutil.which("python3.11") or "python3.11", "-m", "venv", str(venv)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "-q", "--upgrade", "pip"], check=True)
        report = venv / "pip-report.json"
        subprocess.run(
            [str(python), "-m", "pip", "install", "-q", "--dry-run", "--report", str(report), *PEER_PACKAGES],
            check=True,
        )
        names = [item["metadata"]["name"].lower() for item in json.loads(report.read_text())["install"]]
        heavy = [n for n in names if n == "torch" or n.startswith("nvidia-")]
        if heavy:
            raise SystemExit(f"the peers would pull {heavy}: refusing (they do not need torch/CUDA)")
        subprocess.run([str(python), "-m", "pip", "install", "-q", *PEER_PACKAGES], check=True)
    listed = subprocess.run(
        [str(python), "-m", "pip", "list", "--format", "json"], check=True, capture_output=True, text=True
    ).stdout
    wanted = {"kiss-slam", "map_closures", "map-closures", "kiss-icp", "numpy", "open3d"}
    return {p["name"]: p["version"] for p in json.loads(listed) if p["name"].lower() in wanted}


def project_versions() -> dict[str, str]:
    from importlib.metadata import version

    return {name: version(name) for name in ("loopmap", "kiss-icp", "small_gicp", "open3d", "gtsam", "numpy")}


def machine() -> dict:
    cpu = next(
        (line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
         if line.startswith("model name")), platform.processor(),
    )
    memory_kib = int(re.search(r"MemTotal:\s+(\d+)", Path("/proc/meminfo").read_text()).group(1))
    return {
        "cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(memory_kib / 2**20, 1),
        "python": platform.python_version(), "kernel": platform.release(),
    }


def source_digest() -> str:
    """Digest of loopmap's code, taken at start and end: other work may change the tree mid-run."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted(p for d in ("slam", "descriptors", "pipelines", "configs") for p in (ROOT / d).rglob("*") if p.suffix in (".py", ".yaml")):
        digest.update(path.relative_to(ROOT).as_posix().encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def tree_rss_mib(pid: int) -> float:
    """Summed RSS (MiB) of ``pid`` and all its descendants, from /proc."""
    total, pending = 0.0, [pid]
    while pending:
        current = pending.pop()
        proc = Path(f"/proc/{current}")
        try:
            for line in (proc / "status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
            for task in (proc / "task").iterdir():
                pending += [int(child) for child in (task / "children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue  # ended while we looked
    return total


def load_average() -> list[float]:
    return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]


def prepare_bag(bag: Bag, map_cli: Path) -> None:
    if bag.truth.is_file() and bag.path.is_dir():
        return  # `map simulate` is deterministic: the same arguments give the same bag
    if not bag.simulate:
        raise SystemExit(f"missing input {bag.path} / {bag.truth}")
    out = bag.path.parent
    subprocess.run([str(map_cli), "simulate", *bag.simulate, "--out", str(out), "--force", "--quiet"], check=True)


# --- running one system --------------------------------------------------------------------

def system_command(system: str, bag: Bag, run_dir: Path, map_cli: Path, venv: Path, splitting_m: float) -> list[str]:
    peers = venv / "bin"
    if system in OURS:
        return [str(map_cli), "build", str(bag.path), "--out", str(run_dir / "out"), "--config", bag.preset, "--quiet"]
    if system == "kiss-icp":
        return [str(peers / "kiss_icp_pipeline"), str(bag.path), "--dataloader", "rosbag"]
    if system in ("kiss-slam", "kiss-slam-short"):
        command = [str(peers / "kiss_slam_pipeline"), str(bag.path), "--dataloader", "rosbag"]
        if system == "kiss-slam-short":
            config = run_dir / "kiss_slam_short.yaml"
            config.write_text(f"local_mapper:\n  splitting_distance: {splitting_m}\n")
            command += ["--config", str(config)]
        return command
    raise ValueError(system)


def parse_gnu_time(path: Path) -> dict:
    text = path.read_text()

    def value(label: str) -> str:
        return re.search(rf"{re.escape(label)}: (.+)", text).group(1).strip()

    clock = [float(p) for p in value("Elapsed (wall clock) time (h:mm:ss or m:ss)").split(":")]
    wall = sum(p * 60**i for i, p in enumerate(reversed(clock)))
    return {
        "wall_s": round(wall, 2),
        "user_s": float(value("User time (seconds)")),
        "system_s": float(value("System time (seconds)")),
        "cpu_percent": value("Percent of CPU this job got"),
        "peak_rss_mib": round(int(value("Maximum resident set size (kbytes)")) / 1024, 1),
        "exit_status": int(value("Exit status")),
    }


def run_system(
    system: str, bag: Bag, run_dir: Path, map_cli: Path, venv: Path, time_tool: Path, splitting_m: float,
    extra_env: dict[str, str] | None = None,
) -> dict:
    """One run of ``system`` on ``bag`` in ``run_dir``; ``extra_env`` is added to the library
    defaults (bench_corpus.py points PYTHONPATH at the checkout it measures)."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    command = system_command(system, bag, run_dir, map_cli, venv, splitting_m)
    # Each system gets the library defaults, whatever the caller's shell has set.
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "OMP_WAIT_POLICY")}
    env["MPLBACKEND"] = "Agg"
    env.update(extra_env or {})
    load_before = load_average()
    with open(run_dir / "stdout.txt", "w") as out, open(run_dir / "stderr.txt", "w") as err:
        process = subprocess.Popen(
            [str(time_tool), "-v", "-o", str(run_dir / "time.txt"), *command],
            cwd=run_dir, env=env, stdout=out, stderr=err,
        )
        tree_peak = 0.0
        while process.poll() is None:
            tree_peak = max(tree_peak, tree_rss_mib(process.pid))
            time.sleep(0.1)
        rc = process.returncode
    timed = parse_gnu_time(run_dir / "time.txt")
    # GNU time's figure is the largest single process; loopmap reads and registers scans in a
    # child process, so the sum over the process tree, sampled every 0.1 s, is what counts.
    timed["peak_rss_time_v_mib"] = timed["peak_rss_mib"]
    timed["peak_rss_tree_mib"] = round(tree_peak, 1)
    timed["peak_rss_mib"] = max(timed["peak_rss_mib"], round(tree_peak, 1))
    record = {
        "system": system, "bag": bag.name, "command": command, "cwd": str(run_dir), "rc": rc,
        "env": {"OMP_WAIT_POLICY": env["OMP_WAIT_POLICY"]} if "OMP_WAIT_POLICY" in env else {},
        "source_digest": source_digest(),
        "load_before": load_before, "load_after": load_average(), **timed,
    }
    (run_dir / "run.json").write_text(json.dumps(record, indent=2))
    return record


def combine_rounds(records: list[dict]) -> dict:
    """One record of a system's runs on a bag: the first run's outputs (evaluated), the mean
    wall and CPU times, the largest peak RSS, and each run's own figures under "rounds"."""
    if len(records) == 1:
        return records[0]
    failed = [r for r in records if r["rc"] != 0]
    if failed:
        return failed[0]
    combined = dict(records[0])
    for key in ("wall_s", "user_s", "system_s"):
        combined[key] = round(float(np.mean([r[key] for r in records])), 2)
    for key in ("peak_rss_mib", "peak_rss_tree_mib", "peak_rss_time_v_mib"):
        combined[key] = max(r[key] for r in records)
    combined["rounds"] = [
        {k: r[k] for k in ("cwd", "wall_s", "user_s", "system_s", "peak_rss_mib", "load_before")} for r in records
    ]
    return combined


# --- reading the outputs -------------------------------------------------------------------

def peer_result_dir(run_dir: Path, system: str) -> Path:
    # KISS-ICP writes results/<date>/, KISS-SLAM slam_output/<date>/, each with a `latest` link.
    return run_dir / ("results" if system == "kiss-icp" else "slam_output") / "latest"


def trajectory_of(system: str, run_dir: Path) -> Path:
    if system in OURS:
        return run_dir / "out" / "trajectory.tum"
    found = [p for p in peer_result_dir(run_dir, system).glob("*_poses_tum.txt") if "_gt_" not in p.name]
    if len(found) != 1:
        raise FileNotFoundError(f"no single *_poses_tum.txt in {peer_result_dir(run_dir, system)}")
    return found[0]


def graph_loops(g2o: Path, node_stamps_ns: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    """(stamp_a, stamp_b, measured X_a^-1 X_b) of every edge of a pose graph that is not the
    odometry chain (the first edge between consecutive nodes)."""
    import gtsam

    graph, _ = gtsam.readG2o(str(g2o), True)
    chain_seen: set[int] = set()
    loops = []
    for i in range(graph.size()):
        factor = graph.at(i)
        if not isinstance(factor, gtsam.BetweenFactorPose3):
            continue
        a, b = (int(k) for k in factor.keys())
        if abs(a - b) == 1 and min(a, b) not in chain_seen:
            chain_seen.add(min(a, b))
            continue
        loops.append((int(node_stamps_ns[a]), int(node_stamps_ns[b]), factor.measured().matrix()))
    return loops


def loopmap_loops(run_dir: Path) -> list[tuple[int, int, np.ndarray]]:
    from slam.trajectory import read_tum

    stamps, _ = read_tum(run_dir / "out" / "keyframes.tum")  # one row per graph vertex
    return graph_loops(run_dir / "out" / "graph.g2o", stamps)


def kiss_slam_loops(run_dir: Path, scan_stamps_ns: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    """KISS-SLAM's closures join local maps (local_maps/local_map_graph.g2o, one vertex per
    local map, the closure constraints as extra edges). A local map's vertex is its keypose,
    the pose of the scan that started it. Which scan that is: the per-scan graph
    (trajectory.g2o) FIXes, per local map, the scan before the one that starts the next map."""
    result = peer_result_dir(run_dir, "kiss-slam")
    fixed = sorted(
        int(line.split()[1]) for line in (result / "trajectory.g2o").read_text().splitlines() if line.startswith("FIX ")
    )
    first_scans = np.array([0] + [f + 1 for f in fixed if f > 0])
    return graph_loops(result / "local_maps" / "local_map_graph.g2o", scan_stamps_ns[np.minimum(first_scans, len(scan_stamps_ns) - 1)])


def judge_loops(loops: list[tuple[int, int, np.ndarray]], truth: tuple[np.ndarray, np.ndarray]) -> dict:
    """One rule for every system: a loop is false when the relative pose it puts in the graph
    misses the true one by more than 3 m. (loopmap's own `_false_loops` counts loops whose
    keyframes are > 3 m apart in truth; its loops join places <= 2.8 m apart, so both rules
    agree on it, while KISS-SLAM's join local-map origins that may lie tens of metres apart.)"""
    from slam.geometry import interpolate_poses

    stamps, poses = truth
    origin = stamps[0]
    errors, separations = [], []
    for stamp_a, stamp_b, measured in loops:
        a, b = interpolate_poses((stamps - origin) * 1e-9, poses, (np.array([stamp_a, stamp_b]) - origin) * 1e-9)
        true_relative = np.linalg.inv(a) @ b
        errors.append(float(np.linalg.norm(true_relative[:3, 3] - measured[:3, 3])))
        separations.append(float(np.linalg.norm(true_relative[:3, 3])))
    errors_arr = np.array(errors)
    return {
        "accepted": len(loops),
        "false": int((errors_arr > FALSE_LOOP_M).sum()),
        "max_error_m": round(float(errors_arr.max()), 3) if len(loops) else None,
        "median_error_m": round(float(np.median(errors_arr)), 3) if len(loops) else None,
        "max_separation_m": round(max(separations), 2) if loops else None,
        "apart_over_3m": int((np.array(separations) > FALSE_LOOP_M).sum()),
    }


def peer_log_figures(system: str, run_dir: Path) -> dict:
    """What the peer reports itself: its per-scan processing rate (excludes reading and
    writing), and for KISS-SLAM how many closures MapClosures proposed."""
    figures: dict = {}
    log = peer_result_dir(run_dir, system) / "result_metrics.log"
    if log.is_file():
        match = re.search(r"Average Frequency\s*\|\s*([\d.]+)", log.read_text())
        figures["own_frequency_hz"] = float(match.group(1)) if match else None
    if system.startswith("kiss-slam"):
        stdout = (run_dir / "stdout.txt").read_text(errors="replace")
        figures["closures_detected"] = stdout.count("KissSLAM| Closure Detected")
        figures["closures_accepted_log"] = stdout.count("KissSLAM| Closure Accepted")
    return figures


def evaluate_run(record: dict, bag: Bag) -> dict:
    from slam.evaluation import evaluate_trajectory
    from slam.trajectory import read_tum

    run_dir = Path(record["cwd"])
    if record["rc"] != 0:
        tail = (run_dir / "stderr.txt").read_text(errors="replace").strip().splitlines()[-3:]
        return {**record, "error": " | ".join(tail)}
    truth = read_tum(bag.truth)
    trajectory_path = trajectory_of(record["system"], run_dir)
    estimate = read_tum(trajectory_path)
    evaluation = evaluate_trajectory(estimate, truth).as_dict()
    scans = len(estimate[0])
    out = {
        **record, "trajectory": str(trajectory_path), "scans": scans,
        "scans_per_s": round(scans / record["wall_s"], 2),
        # CPU seconds (user + system, all threads) are what a loaded machine distorts least.
        "cpu_s": round(record["user_s"] + record["system_s"], 2),
        "scans_per_cpu_s": round(scans / (record["user_s"] + record["system_s"]), 2),
        "evaluation": evaluation,
    }
    if record["system"] in OURS:
        summary = json.loads((run_dir / "out" / "summary.json").read_text())
        out["loops"] = judge_loops(loopmap_loops(run_dir), truth)
        out["loopmap_summary"] = {
            k: summary.get(k) for k in (
                "scans", "keyframes", "candidates", "verified", "accepted_loops", "stage_seconds", "wall_seconds", "config_digest",
            )
        }
        # Process wall minus the pipeline's own clock: interpreter start, imports, teardown
        # (averaged over the rounds, as the wall is).
        own_clocks = [
            run["wall_s"] - json.loads((Path(run["cwd"]) / "out" / "summary.json").read_text())["wall_seconds"]
            for run in record.get("rounds", [record])
        ]
        out["startup_and_exit_s"] = round(float(np.mean(own_clocks)), 2)
        out["scans"] = summary["scans"]
        out["scans_per_s"] = round(summary["scans"] / record["wall_s"], 2)
        out["scans_per_cpu_s"] = round(summary["scans"] / out["cpu_s"], 2)
    elif record["system"].startswith("kiss-slam"):
        out["loops"] = judge_loops(kiss_slam_loops(run_dir, estimate[0]), truth)
    out.update(peer_log_figures(record["system"], run_dir))
    return out


# --- tables ---------------------------------------------------------------------------------

def _f(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def rpe_10m(result: dict) -> tuple[float | None, float | None]:
    for segment in result["evaluation"]["rpe"]:
        if segment["length_m"] == 10.0:
            return segment["translation_percent"], segment["rotation_deg_per_m"]
    return None, None


def markdown_tables(results: list[dict], bags: dict[str, Bag]) -> str:
    lines = [
        "| bag | system | scans | ATE m | RPE 10 m % | RPE 10 m deg/m | loops accepted / false | wall s | scans/s | CPU s | scans/CPU-s | peak RSS MiB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['bag']} | {r['system']} | failed (rc {r['rc']}): {r['error'][:120]} |||||||| ")
            continue
        t, rot = rpe_10m(r)
        loops = f"{r['loops']['accepted']} / {r['loops']['false']}" if "loops" in r else "–"
        lines.append(
            f"| {r['bag']} | {r['system']} | {r['scans']} | {_f(r['evaluation']['ate_rmse_m'], 3)} | {_f(t, 2)} | "
            f"{_f(rot, 4)} | {loops} | {_f(r['wall_s'], 1)} | {_f(r['scans_per_s'], 1)} | {_f(r['cpu_s'], 1)} | "
            f"{_f(r['scans_per_cpu_s'], 1)} | {_f(r['peak_rss_mib'], 0)} |"
        )
    lines += ["", ratio_table(results), "", target_table(results), ""]
    if any("rounds" in r for r in results):
        lines += [rounds_table(results), ""]
    return "\n".join(lines)


def rounds_table(results: list[dict]) -> str:
    """Each round's wall time (s) per bag and system, in the order they ran."""
    most = max(len(r.get("rounds", [])) for r in results)
    lines = ["| bag | system | " + " | ".join(f"round {i + 1} wall s" for i in range(most)) + " |",
             "|---|---|" + "---|" * most]
    for r in results:
        walls = [f"{run['wall_s']:.1f}" for run in r.get("rounds", [])]
        lines.append(f"| {r['bag']} | {r['system']} | " + " | ".join(walls + ["–"] * (most - len(walls))) + " |")
    return "\n".join(lines)


def ratio_table(results: list[dict]) -> str:
    """loopmap / peer from the same run, with the targets of issue 8."""
    by_key = {(r["bag"], r["system"]): r for r in results if "error" not in r}
    lines = [
        "| bag | ratio | ATE (target ≤ 0.5 vs KISS-SLAM) | scans/s (target ≥ 1.5 vs KISS-SLAM, ≥ 0.8 vs KISS-ICP) | scans/CPU-s | peak RSS (target ≤ 1 vs KISS-SLAM) |",
        "|---|---|---|---|---|---|",
    ]
    for bag in dict.fromkeys(r["bag"] for r in results):
        for us, peer in ((us, peer) for us in OURS for peer in PEERS):
            ours, theirs = by_key.get((bag, us)), by_key.get((bag, peer))
            if ours is None or theirs is None:
                continue
            ate = ours["evaluation"]["ate_rmse_m"] / theirs["evaluation"]["ate_rmse_m"]
            rate = ours["scans_per_s"] / theirs["scans_per_s"]
            rss = ours["peak_rss_mib"] / theirs["peak_rss_mib"]
            cpu_rate = ours["scans_per_cpu_s"] / theirs["scans_per_cpu_s"]
            lines.append(f"| {bag} | {us} / {peer} | {ate:.3f} | {rate:.2f} | {cpu_rate:.2f} | {rss:.2f} |")
    return "\n".join(lines)


def target_table(results: list[dict]) -> str:
    """Issue 8's targets per bag and loopmap variant, against the stronger KISS-SLAM config on
    each metric."""
    by_key = {(r["bag"], r["system"]): r for r in results if "error" not in r}

    def mark(ok: bool, text: str) -> str:
        return f"{'✓' if ok else '✗'} {text}"

    lines = [
        "| bag | system | ATE ≤ 0.5× KISS-SLAM | 0 false loops | scans/s ≥ 1.5× KISS-SLAM | scans/s ≥ 0.8× KISS-ICP | peak RSS ≤ KISS-SLAM |",
        "|---|---|---|---|---|---|---|",
    ]
    for bag, us in ((bag, us) for bag in dict.fromkeys(r["bag"] for r in results) for us in OURS):
        ours = by_key.get((bag, us))
        slams = [by_key[(bag, s)] for s in ("kiss-slam", "kiss-slam-short") if (bag, s) in by_key]
        icp = by_key.get((bag, "kiss-icp"))
        if ours is None:
            continue
        cells = [bag, us]
        if slams:
            ate = ours["evaluation"]["ate_rmse_m"] / min(r["evaluation"]["ate_rmse_m"] for r in slams)
            cells.append(mark(ate <= 0.5, f"{ate:.3f}"))
        else:
            cells.append("–")
        false = ours["loops"]["false"]
        cells.append(mark(false == 0, str(false)))
        if slams:
            rate = ours["scans_per_s"] / max(r["scans_per_s"] for r in slams)
            cells.append(mark(rate >= 1.5, f"{rate:.2f}"))
        else:
            cells.append("–")
        if icp is not None:
            rate = ours["scans_per_s"] / icp["scans_per_s"]
            cells.append(mark(rate >= 0.8, f"{rate:.2f}"))
        else:
            cells.append("–")
        if slams:
            rss = ours["peak_rss_mib"] / min(r["peak_rss_mib"] for r in slams)
            cells.append(mark(rss <= 1.0, f"{rss:.2f}"))
        else:
            cells.append("–")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- main -----------------------------------------------------------------------------------

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/tmp/loopmap-peers"), help="bags, runs and results")
    parser.add_argument("--bags", default=",".join(DEFAULT_BAGS), help=f"comma list of {', '.join(bag_catalogue(Path('.')))}")
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--venv", type=Path, default=PEERS_VENV, help="the peers' virtualenv (created if missing)")
    parser.add_argument("--plots", default=str(ROOT / "docs" / "img"), help="where peers_BAG.png go ('' for none)")
    parser.add_argument("--resume", action="store_true", help="reuse finished runs found in WORK/runs")
    parser.add_argument("--rounds", type=int, default=1, help="runs per system and bag, every other one in reverse order")
    parser.add_argument("--short-splitting", type=float, default=SHORT_SPLITTING_M, help="kiss-slam-short's splitting_distance (m)")
    args = parser.parse_args()

    catalogue = bag_catalogue(args.work)
    names = [n for n in args.bags.split(",") if n]
    unknown = [n for n in names if n not in catalogue]
    systems = [s for s in args.systems.split(",") if s]
    if unknown or set(systems) - set(SYSTEMS):
        raise SystemExit(f"unknown bag or system: {unknown or sorted(set(systems) - set(SYSTEMS))}")

    time_tool = ensure_time_tool()
    map_cli = Path(sys.prefix) / "bin" / "map"
    header = {
        "machine": machine(), "load_at_start": load_average(), "source_digest_at_start": source_digest(),
        "peers": ensure_peers_venv(args.venv), "project": project_versions(),
        "short_splitting_m": args.short_splitting,
        "bags": {n: {"path": str(catalogue[n].path), "truth": str(catalogue[n].truth), "truth_kind": catalogue[n].truth_kind,
                     "preset": catalogue[n].preset, "simulate": catalogue[n].simulate, "note": catalogue[n].note} for n in names},
    }
    results = []
    for name in names:
        bag = catalogue[name]
        prepare_bag(bag, map_cli)
        rounds: dict[str, list[dict]] = {system: [] for system in systems}
        for round_index in range(args.rounds):
            for system in (systems if round_index % 2 == 0 else systems[::-1]):
                run_dir = args.work / "runs" / name / (system if round_index == 0 else f"{system}.round{round_index + 1}")
                previous = run_dir / "run.json"
                if args.resume and previous.is_file() and json.loads(previous.read_text())["rc"] == 0:
                    record = json.loads(previous.read_text())
                else:
                    print(f"[{name}] {system} ..." + (f" (round {round_index + 1})" if args.rounds > 1 else ""), flush=True)
                    record = run_system(system, bag, run_dir, map_cli, args.venv, time_tool, args.short_splitting)
                rounds[system].append(record)
        for system in systems:
            result = evaluate_run(combine_rounds(rounds[system]), bag)
            results.append(result)
            shown = result.get("error") or f"ATE {result['evaluation']['ate_rmse_m']} m, {result['scans_per_s']} scans/s, {result['peak_rss_mib']} MiB, loops {result.get('loops', {}).get('accepted', '-')}/{result.get('loops', {}).get('false', '-')}"
            print(f"[{name}] {system}: {result['wall_s']} s, {shown}", flush=True)
    header["load_at_end"] = load_average()
    header["source_digest_at_end"] = source_digest()
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "results.json").write_text(json.dumps({**header, "results": results}, indent=2))
    tables = markdown_tables(results, catalogue)
    (args.work / "results.md").write_text(tables)
    print(tables)
    if args.plots:
        from plot_peers import plot_bag

        for name in names:
            bag = catalogue[name]
            runs = [r for r in results if r["bag"] == name and "error" not in r]
            print(plot_bag(bag.name, bag.note, bag.truth, bag.truth_kind, runs, Path(args.plots) / f"peers_{name}.png"))
    print(f"wrote {args.work / 'results.json'} and {args.work / 'results.md'}")


if __name__ == "__main__":
    main()
