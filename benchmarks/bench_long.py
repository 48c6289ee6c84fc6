"""Hour-long bags: `map build` of the first N scans of one long simulated session, peak RSS and
wall time against N, and each stage's time, to see that nothing grows faster than the scans.

    nice -n 10 .venv/bin/python benchmarks/bench_long.py --scans 1000 2000 4000 --out /tmp/long
    nice -n 10 .venv/bin/python benchmarks/bench_long.py --scans 4000 12000 36000 --out /tmp/long   # the hour

The session: 10 Hz VLP-16 on a robot driving the same 6-row, 40 m orchard block over and over
(50 cruises of 310 m, about 2,700 scans each, 1 cm aside of the last), so that from the second cruise
on every keyframe has revisits to retrieve and verify, as a day's work in one block has. It is
simulated once for the largest N (``map simulate --scans``); each N is `map build --config
orchard --stop N` of it, in a process of its own, whose peak RSS is the kernel's
(``wait4``'s ru_maxrss). Stage times are summary.json's ``stage_seconds``; the exponent of a
stage is the slope of log(seconds) against log(scans) between the smallest and the largest N
(1: linear, 2: quadratic). Writes results.json to --out and the RSS figure to --plot.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WORLD = ["orchard", "--rows", "6", "--row-length", "40", "--cruises", "50", "--cruise-offset", "0.01", "--seed", "11",
         "--sensor", "vlp16"]


def _map(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipelines.cli", *args]


def simulate(bag_dir: Path, scans: int) -> Path:
    world = bag_dir / "world.json"
    if world.is_file() and json.loads(world.read_text()).get("scans", 0) >= scans:
        return bag_dir  # simulated before, long enough
    subprocess.run(_map("simulate", *WORLD, "--scans", str(scans), "--out", str(bag_dir), "--force", "--quiet",
                        "--gt-topic", ""), check=True, cwd=REPO)
    simulated = json.loads(world.read_text())["scans"]
    if simulated < scans:
        raise SystemExit(f"the route holds only {simulated} scans (asked {scans})")
    return bag_dir


def build(bag: Path, scans: int, out: Path) -> dict:
    """`map build --stop scans` in a child: its summary, wall time and peak RSS."""
    start = time.perf_counter()
    process = subprocess.Popen(
        _map("build", str(bag), "--config", "orchard", "--stop", str(scans), "--out", str(out), "--force",
             "--no-report", "--quiet"), cwd=REPO, stderr=subprocess.PIPE, text=True,
    )
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - start
    stderr = process.stderr.read()
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        raise SystemExit(f"build of {scans} scans failed: {stderr[-500:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {
        "scans": summary["scans"], "keyframes": summary["keyframes"], "candidates": summary["candidates"],
        "verified": summary["verified"], "accepted_loops": summary["accepted_loops"],
        "wall_s": round(wall, 1), "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
        "stage_seconds": summary["stage_seconds"], "map_points": summary["map_points"],
        "load_average": round(os.getloadavg()[0], 1),
    }


def exponent(small: float, large: float, n_small: int, n_large: int) -> float | None:
    if small <= 0 or large <= 0:
        return None
    return math.log(large / small) / math.log(n_large / n_small)


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scans = [r["scans"] for r in results]
    figure, rss_axis = plt.subplots(figsize=(6.4, 3.6))
    rss_axis.plot(scans, [r["peak_rss_mib"] for r in results], "o-", color="tab:blue", label="peak RSS")
    rss_axis.set_xlabel("scans (10 Hz VLP-16)")
    rss_axis.set_ylabel("peak RSS (MiB)", color="tab:blue")
    rss_axis.set_ylim(bottom=0)
    wall_axis = rss_axis.twinx()
    wall_axis.plot(scans, [r["wall_s"] for r in results], "s--", color="tab:orange", label="wall time")
    wall_axis.set_ylabel("wall time (s)", color="tab:orange")
    wall_axis.set_ylim(bottom=0)
    rss_axis.set_title("map build of the first N scans of one long orchard session")
    rss_axis.grid(alpha=0.3)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)


def table(results: list[dict]) -> str:
    stages = sorted({s for r in results for s in r["stage_seconds"]}, key=lambda s: -results[-1]["stage_seconds"].get(s, 0))
    lines = ["| scans | keyframes | candidates | verified | loops | wall s | peak RSS MiB | "
             + " | ".join(f"{s} s" for s in stages) + " |", "|" + "---|" * (7 + len(stages))]
    for r in results:
        lines.append(f"| {r['scans']} | {r['keyframes']} | {r['candidates']} | {r['verified']} | {r['accepted_loops']} | "
                     f"{r['wall_s']} | {r['peak_rss_mib']} | "
                     + " | ".join(f"{r['stage_seconds'].get(s, 0):.1f}" for s in stages) + " |")
    first, last = results[0], results[-1]
    if len(results) > 1:
        slopes = [exponent(first["stage_seconds"].get(s, 0), last["stage_seconds"].get(s, 0), first["scans"], last["scans"])
                  for s in stages]
        wall = exponent(first["wall_s"], last["wall_s"], first["scans"], last["scans"])
        rss = exponent(first["peak_rss_mib"], last["peak_rss_mib"], first["scans"], last["scans"])
        lines.append(f"| exponent {first['scans']}->{last['scans']} | | | | | {wall:.2f} | {rss:.2f} | "
                     + " | ".join("" if e is None else f"{e:.2f}" for e in slopes) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scans", type=int, nargs="+", default=[1000, 2000, 4000])
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench_long"))
    parser.add_argument("--plot", type=Path, default=REPO / "docs" / "img" / "long_rss.png")
    args = parser.parse_args()
    sizes = sorted(args.scans)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    bag = simulate(args.out / "sim", sizes[-1]) / "bag"
    print(f"simulated {sizes[-1]} scans in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    # The N-scan bag is the first N scans of any longer one (same world and seed): sizes
    # built by an earlier run into --out are kept.
    cached = args.out / "results.json"
    done = {r["scans"]: r for r in json.loads(cached.read_text())} if cached.is_file() else {}
    results = []
    for n in sizes:
        results.append(done.get(n) or build(bag, n, args.out / f"build_{n}"))
        print(json.dumps(results[-1]), file=sys.stderr)
        cached.write_text(json.dumps(sorted({**done, **{r["scans"]: r for r in results}}.values(),
                                            key=lambda r: r["scans"]), indent=1) + "\n")
    plot(results, args.plot)
    print(table(results))


if __name__ == "__main__":
    main()
