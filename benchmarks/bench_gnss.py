"""GNSS priors and the floor constraint against the simulator's ground truth (docs/gnss.md).

    nice -n 10 .venv/bin/python benchmarks/bench_gnss.py --work /tmp/bench_gnss
    nice -n 10 .venv/bin/python benchmarks/bench_gnss.py --rows 4 --row-length 40 --cruises 2   # ~400 m

Orchard (orchard preset, RTK antenna 0.5 m above the LiDAR, ``gnss.lever_arm`` set to match):
one simulated session, built three ways: without GNSS (``gnss.enabled: false``), with the RTK
fixes, and with a second bag of the same session whose GNSS drops half the epochs and puts 5 %
of them in multipath bursts. ATE is ``map build --gt``'s (SE(3)-aligned RMSE); the
georeferenced error is the distance, unaligned, between each scan's position taken to WGS84
through the build's ENU frame and its true position (the simulator's world frame is the ENU
frame of world.json's origin).

Indoor (indoor preset): two laps of a small office ring, built with ``graph.floor`` off and
flat; z drift is the |z error| (world up, unaligned) of the last scan and the largest.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MAP = str(ROOT / ".venv" / "bin" / "map")
LEVER_ARM = (0.0, 0.0, 0.5)


def run(*args: str) -> None:
    subprocess.run([MAP, *args], check=True, stdout=subprocess.DEVNULL)


def simulate(out: Path, world: str, options: list[str]) -> None:
    if not (out / "world.json").exists():
        run("simulate", world, "-o", str(out), "-q", "--force", *options)


def build(bag: Path, out: Path, config: dict, reuse: bool = False) -> dict:
    import yaml

    if reuse and (out / "summary.json").exists():
        return json.loads((out / "summary.json").read_text())
    out.parent.mkdir(parents=True, exist_ok=True)
    config_file = out.parent / f"{out.name}.yaml"
    config_file.write_text(yaml.safe_dump(config))
    run("build", str(bag / "bag"), "-c", str(config_file), "-o", str(out), "--gt", str(bag / "ground_truth.tum"),
        "--force", "--no-report", "-q")
    return json.loads((out / "summary.json").read_text())


def world_positions(session: Path, poses: np.ndarray) -> np.ndarray:
    """(N,3) sensor positions in the simulator's world frame of map-frame ``poses``."""
    first = np.array(json.loads((session / "world.json").read_text())["first_scan_world_pose"])
    return (first[None] @ poses)[:, :3, 3]


def georeferenced_error(session: Path, out: Path, summary: dict) -> np.ndarray:
    """Per-scan distance between the build's georeferenced position and the true one (m)."""
    from slam.geodesy import EnuFrame
    from slam.trajectory import read_tum

    world = json.loads((session / "world.json").read_text())
    origin = world["gnss"]["origin"]
    truth_frame = EnuFrame(origin["latitude_deg"], origin["longitude_deg"], origin["height_m"])
    gnss = summary["gnss"]
    build_origin = gnss["origin"]
    build_frame = EnuFrame(build_origin["latitude_deg"], build_origin["longitude_deg"], build_origin["height_m"])
    stamps, poses = read_tum(out / "trajectory.tum")
    enu = (np.array(gnss["map_to_enu"])[None] @ poses)[:, :3, 3]
    geodetic = build_frame.to_geodetic(enu)
    estimated = truth_frame.to_enu(geodetic[:, 0], geodetic[:, 1], geodetic[:, 2])
    gt_stamps, gt_poses = read_tum(session / "ground_truth.tum")
    index = np.searchsorted(gt_stamps, stamps)
    truth = world_positions(session, gt_poses[np.clip(index, 0, len(gt_stamps) - 1)])
    return np.linalg.norm(estimated - truth, axis=1)


def z_drift(session: Path, out: Path) -> tuple[float, float]:
    """(|z error| of the last scan, largest |z error|) in the world frame (m), unaligned."""
    from slam.trajectory import read_tum

    stamps, poses = read_tum(out / "trajectory.tum")
    gt_stamps, gt_poses = read_tum(session / "ground_truth.tum")
    index = np.clip(np.searchsorted(gt_stamps, stamps), 0, len(gt_stamps) - 1)
    error = world_positions(session, poses)[:, 2] - world_positions(session, gt_poses[index])[:, 2]
    return float(abs(error[-1])), float(np.max(np.abs(error)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_gnss"))
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--rows", type=int, default=4)
    parser.add_argument("--row-length", type=float, default=40.0)
    parser.add_argument("--cruises", type=int, default=2)
    parser.add_argument("--ring-length", type=float, default=24.0)
    parser.add_argument("--ring-width", type=float, default=14.0)
    parser.add_argument("--skip-orchard", action="store_true")
    parser.add_argument("--skip-indoor", action="store_true")
    parser.add_argument("--reuse", action="store_true", help="reuse builds already in --work (same code only)")
    args = parser.parse_args()
    work = args.work
    rows: list[tuple[str, ...]] = []
    lever = ",".join(str(v) for v in LEVER_ARM)
    if not args.skip_orchard:
        block = ["--seed", str(args.seed), "--rows", str(args.rows), "--row-length", str(args.row_length),
                 "--cruises", str(args.cruises), "--gnss", "--gnss-lever-arm", lever]
        rtk, degraded = work / "orchard_rtk", work / "orchard_degraded"
        simulate(rtk, "orchard", block)
        simulate(degraded, "orchard", [*block, "--gnss-dropout", "0.5", "--gnss-multipath", "0.05"])
        world = json.loads((rtk / "world.json").read_text())
        length = world["driven_length_m"]
        config = {"preset": "orchard", "gnss": {"lever_arm": list(LEVER_ARM)}}
        cases = [
            ("no GNSS", rtk, {**config, "gnss": {"enabled": False}}),
            ("RTK GNSS", rtk, config),
            ("half the fixes, 5 % multipath", degraded, config),
        ]
        for name, session, case in cases:
            out = work / f"build_{session.name}_{'off' if not case['gnss'].get('enabled', True) else 'on'}"
            summary = build(session, out, case, args.reuse)
            gt = summary["ground_truth"]
            gnss = summary.get("gnss", {})
            geo = georeferenced_error(session, out, summary) if gnss.get("used") else None
            epochs = json.loads((session / "world.json").read_text())["gnss"]["epochs"]
            mix = (f"{epochs['fixed']}/{epochs['float']}/{epochs['none']}/{epochs['multipath']}"
                   if gnss.get("used") else "-")
            rows.append((
                f"orchard {length:.0f} m, {name}", str(summary["scans"]), mix,
                str(len(gnss.get("outliers", []))) if gnss.get("used") else "-",
                f"{gt['optimized_ate_rmse_m']:.3f}",
                f"{np.sqrt(np.mean(geo**2)):.3f} / {geo.max():.3f}" if geo is not None else "-",
                "-",
            ))
            print(" | ".join(rows[-1]), flush=True)
    if not args.skip_indoor:
        office = work / "indoor"
        simulate(office, "indoor", ["--seed", str(args.seed), "--cruises", "2", "--ring-length", str(args.ring_length),
                                    "--ring-width", str(args.ring_width)])
        length = json.loads((office / "world.json").read_text())["driven_length_m"]
        for floor in ("off", "flat"):
            out = work / f"build_indoor_{floor}"
            summary = build(office, out, {"preset": "indoor", "graph": {"floor": floor}}, args.reuse)
            rows.append((
                f"indoor 2 laps {length:.0f} m, floor {floor}", str(summary["scans"]), "-", "-",
                f"{summary['ground_truth']['optimized_ate_rmse_m']:.3f}", "-",
                "{:.3f} / {:.3f}".format(*z_drift(office, out)),
            ))
            print(" | ".join(rows[-1]), flush=True)
    header = ("case", "scans", "epochs fixed/float/none/multipath", "outliers listed", "ATE RMSE (m)",
              "georef error RMSE / max (m)", "z error end / max (m)")
    print("\n| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    sys.exit(main())
