"""`map batch` against sequential `map build`, its scaling with CPUs, and the N-session merge.

    python benchmarks/bench_batch.py --out /tmp/bench_batch [--bags 8] [--scans 200] [--json results.json]

Bags: ``--bags`` simulated orchards (2 rows x 16 m, ``--scans`` scans each), in pairs: seed
``k`` in summer and the same layout in spring driven 0.3 m / 0.2 m aside, so a merge of them
has ``bags / 2`` places to join. Every build uses the orchard preset with one odometry thread.

Measured, in this order (all wall seconds on the machine it runs on):

1. sequential: ``BuildPipeline`` of each bag, one after another, in this process;
2. ``run_batch`` on a local Ray limited to 1 CPU (``num_cpus=1``), then to 2 CPUs, each from
   empty session folders, merge off; the overhead is (1 CPU batch) / sequential - 1, the
   scaling is (1 CPU batch) / (2 CPU batch);
3. the merge (``merge_sessions`` with Ray verification tasks, 2 CPUs) of the first 2, 4, ...
   sessions, and what it joined: each orchard's two seasons, and no two orchards (the seeds
   share one block design and route, so the cross-orchard pairs find agreeing loops; the
   merge's component check undoes them, ``undone_pairs``);
4. memory: each build worker's peak RSS (``ru_maxrss``, over the worker's life) as the tasks
   report it; CPU time per scan of the builds and per verification of the merges (the
   tasks' process CPU time: less sensitive than wall time to a shared machine's load).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
# As the `map` command (pipelines/cli.py), before any library loads OpenMP: the sequential
# builds then run as `map build` would, and the local Ray's workers inherit it (run_batch ships
# a runtime_env, so a new worker process a slot, only to workers without the driver's policy).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def simulate_bags(root: Path, count: int, scans: int) -> list[Path]:
    import yaml

    from pipelines.simulate import run_simulate

    bags = []
    for k in range(count):
        seed, spring = 7 + k // 2, k % 2 == 1
        folder = root / f"orchard{seed}-{'spring' if spring else 'summer'}"
        scenario = folder / "scenario.yaml"  # a bag of an earlier run is reused at the same length
        if not (folder / "bag").exists() or not scenario.is_file() or yaml.safe_load(scenario.read_text())["scans"] != scans:
            run_simulate(
                "orchard", folder, rows=2, row_length=16.0, cruises=1, scans=scans, seed=seed,
                season="spring" if spring else "summer", route_offset=(0.3, 0.2) if spring else (0.0, 0.0),
                progress=False, force=True,
            )
        bags.append(folder / "bag")
    return bags


def sequential(bags: list[Path], out: Path, config) -> dict:
    from pipelines.build import BuildPipeline

    start = time.perf_counter()
    for bag in bags:
        BuildPipeline(bag, config, out / bag.parent.name, force=True, progress=False).run()
    return {"wall_s": round(time.perf_counter() - start, 2)}


def batch(bags: list[Path], out: Path, config, cpus: int) -> dict:
    import ray

    from pipelines.batch import run_batch

    shutil.rmtree(out, ignore_errors=True)
    ray.init(address="local", num_cpus=cpus, include_dashboard=False, object_store_memory=128 << 20, log_to_driver=False)
    try:
        start = time.perf_counter()
        result = run_batch(bags, out, config, threads=1, merge=False, progress=False)
        wall = time.perf_counter() - start
    finally:
        ray.shutdown()
    rss = [b.get("worker_max_rss_mib") for b in result.bags if b.get("worker_max_rss_mib")]
    scans = sum(b["summary"]["scans"] for b in result.bags if b.get("summary"))
    return {
        "cpus": cpus, "wall_s": round(wall, 2), "exit_code": result.exit_code,
        "worker_max_rss_mib": max(rss) if rss else None,
        "build_s": [b.get("seconds") for b in result.bags],
        "cpu_ms_per_scan": round(1000 * sum(b.get("cpu_seconds", 0) for b in result.bags) / max(scans, 1), 1),
    }


def merges(out: Path, names: list[str], config, counts: list[int]) -> list[dict]:
    import ray

    from pipelines.batch import ray_verifier
    from pipelines.merge import SessionInput, merge_sessions

    rows = []
    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=128 << 20, log_to_driver=False)
    try:
        for count in counts:
            sessions = [SessionInput(n, n, out / n / "map.db", out / n) for n in names[:count]]
            start = time.perf_counter()
            summary = merge_sessions(sessions, out.parent / f"merged{count}", config, force=True,
                                     verify=ray_verifier(ray, 1))
            verified = sum(p["verified"] for p in summary["pairs"])
            rows.append({
                "sessions": count, "wall_s": round(time.perf_counter() - start, 2),
                "pairs": len(summary["pairs"]), "components": summary["components"],
                "joined_pairs": [p["sessions"] for p in summary["pairs"] if p["joined"]],
                "undone_pairs": [p["sessions"] for p in summary["pairs"]
                                 if not p["joined"] and p["consistent"] >= summary["min_loops_to_join"]],
                "optimizations": summary["graph"]["optimizations"],
                "inter_session_loops": summary["inter_session_loops"], "stage_s": summary["seconds"],
                "verifications": verified,
                "cpu_s_per_verification": round(sum(p["cpu_seconds"] for p in summary["pairs"]) / max(verified, 1), 3),
            })
    finally:
        ray.shutdown()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--bags", type=int, default=8)
    parser.add_argument("--scans", type=int, default=200)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--merge-only", action="store_true", help="only the merges, of the sessions a previous run built")
    args = parser.parse_args()

    from slam.config import load_config

    config = load_config("orchard", {"odometry": {"max_threads": 1}})
    bags = simulate_bags(args.out / "bags", args.bags, args.scans)
    results = {"bags": args.bags, "scans": args.scans, "load_average_at_start": os.getloadavg()}
    names = [bag.parent.name for bag in bags]
    counts = [c for c in (2, 4, 8) if c <= args.bags]
    if args.merge_only:
        results["merge"] = merges(args.out / "batch2" / "sessions", names, config, counts)
        results["load_average_at_end"] = os.getloadavg()
        print(json.dumps(results, indent=2))
        return
    results["sequential"] = sequential(bags, args.out / "sequential", config)
    results["sequential"]["driver_max_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    results["batch_1cpu"] = batch(bags, args.out / "batch1", config, 1)
    results["batch_2cpu"] = batch(bags, args.out / "batch2", config, 2)
    results["overhead"] = round(results["batch_1cpu"]["wall_s"] / results["sequential"]["wall_s"] - 1, 3)
    results["scaling"] = round(results["batch_1cpu"]["wall_s"] / results["batch_2cpu"]["wall_s"], 3)
    results["merge"] = merges(args.out / "batch2" / "sessions", names, config, counts)
    results["load_average_at_end"] = os.getloadavg()
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
