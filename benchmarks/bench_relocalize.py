"""Relocalization against a map database: time per query scan and accuracy, from one run.

    .venv/bin/python benchmarks/bench_relocalize.py MAP_DB QUERY [--gt REF --map-gt REF]
        [--start N --stop N --step N] [--recognizer NAME] [--threads 2]

Runs `map relocalize`'s pipeline (odometry, places, global search, ICP checks; no report)
and prints the share of scans localized, the share within 0.5 m / 2 deg of the reference
(``--gt``/``--map-gt``: TUM files in one frame, or `map simulate` folders), the number
localized more than 2 m wrong, and wall-clock / CPU milliseconds per scan with the split
into odometry, place building and localization. ``--threads`` caps the threads of the
libraries (OpenMP, small_gicp, Open3D) so the figure stands for a machine of that many cores.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("database", type=Path)
    parser.add_argument("query", type=Path)
    parser.add_argument("--gt", type=Path, default=None)
    parser.add_argument("--map-gt", type=Path, default=None)
    parser.add_argument("--start", type=int, default=None)
    parser.add_argument("--stop", type=int, default=None)
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument("--recognizer", default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="also write the summary here")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the `map` command sets it (pipelines/cli.py)

    import open3d as o3d

    from pipelines.relocalize import RelocalizePipeline
    from slam.database import open_database

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    from slam.config import with_section

    database = open_database(args.database)
    database.loop_config()
    config = with_section(database.config, "relocalization", {})
    config.odometry.max_threads = args.threads
    with tempfile.TemporaryDirectory() as tmp:
        pipeline = RelocalizePipeline(
            args.database, args.query, Path(tmp) / "out", recognizer=args.recognizer, config=config,
            ground_truth=args.gt, map_ground_truth=args.map_gt, progress=False, report=False,
            scan_range=(args.start, args.stop, args.step),
        )
        start = time.perf_counter()
        summary = pipeline.run()
        total = time.perf_counter() - start
    ms = summary["ms_per_scan"]
    stages = summary["stage_ms_per_scan"]
    cpu = summary["stage_cpu_ms_per_scan"]
    print(f"query {args.query} against {args.database} ({summary['recognizer']}), {args.threads} threads")
    print(
        f"scans {summary['scans']}, localized {summary['localized_scans']} ({100 * summary['share_localized']:.1f} %), "
        f"first fix at scan {summary['first_fix_scan']}, locks {summary['locks']}, dropped {summary['losses']}, "
        f"searches {summary['global_searches']}, checks {summary['checks']} ({summary['failed_checks']} failed)"
    )
    print(
        f"ms per scan: mean {ms['mean']:.1f}, median {ms['median']:.1f}, p95 {ms['p95']:.1f}, max {ms['max']:.0f}, "
        f"cpu mean {ms['cpu_mean']:.1f}; split: odometry {stages['odometry']:.1f}, places {stages['places']:.1f}, "
        f"localization {stages['localization']:.1f} (cpu {cpu['odometry']:.1f} / {cpu['places']:.1f} / "
        f"{cpu['localization']:.1f}); total {total:.1f} s; load average {os.getloadavg()[0]:.1f}"
    )
    if "ground_truth" in summary:
        truth = summary["ground_truth"]
        print(
            f"within 0.5 m / 2 deg: {100 * truth['share_within_0.5m_2deg']:.1f} % of all scans; "
            f"> 2 m wrong: {truth['wrong_over_2m']}; error median {truth['error_median_m']} m, "
            f"max {truth['error_max_m']} m / {truth['error_max_deg']} deg ({truth['alignment']})"
        )
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
