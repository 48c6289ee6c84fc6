"""Simulator throughput: scans per second for generating *and* writing a bag.

    .venv/bin/python benchmarks/bench_simulate.py                # default orchard, vlp16, 600 scans
    .venv/bin/python benchmarks/bench_simulate.py --world indoor --sensor os1-64 --scans 300
    .venv/bin/python benchmarks/bench_simulate.py --randomize 1 4 10 22   # randomized scenarios, whole

Prints the end-to-end rate of ``run_simulate`` (world building, ray casting, bag encoding and
zstd compression, ground truth, world.json) and, separately, the fixed set-up cost and the
per-scan rate once the world is built.  Target: >= 50 scans/s end to end for vlp16 on 2 cores.
With ``--randomize`` each seed's scenario is simulated as drawn (its own scan count).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def _measure(scenario, workdir: Path) -> None:
    from pipelines.simulate import run_simulate
    from slam.simulator.session import Simulation

    # Set-up alone: world mesh, route, and the ray-casting acceleration structure (first cast).
    started = time.perf_counter()
    simulation = Simulation(scenario.with_options(scans=1))
    simulation.scan(0)
    setup_s = time.perf_counter() - started

    summary = run_simulate(scenario=scenario, out=workdir / "out", force=True, progress=False)
    elapsed = summary["elapsed_s"]
    bag_bytes = sum(p.stat().st_size for p in (workdir / "out" / "bag").iterdir())
    steady = summary["scans"] / max(elapsed - setup_s, 1e-9)
    print(f"world={scenario.world} sensor={scenario.sensor} season={scenario.season} scans={summary['scans']}"
          f" rate={simulation.preset.rate_hz:g} Hz")
    print(f"  triangles           {simulation.world.triangle_count:>10,d}")
    print(f"  points per scan     {summary['points'] / summary['scans']:>10,.0f}")
    print(f"  bag size            {bag_bytes / 2**20:>10,.1f} MiB ({bag_bytes / summary['scans'] / 1024:,.0f} KiB/scan)")
    print(f"  set-up              {setup_s:>10.2f} s")
    print(f"  total               {elapsed:>10.2f} s")
    print(f"  end-to-end          {summary['scans_per_s']:>10.1f} scans/s (incl. set-up and writing)")
    print(f"  steady state        {steady:>10.1f} scans/s (generation + writing, after set-up)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", default="orchard", choices=("orchard", "vineyard", "indoor"))
    parser.add_argument("--sensor", default="vlp16")
    parser.add_argument("--season", default="summer")
    parser.add_argument("--scans", type=int, default=600)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--randomize", type=int, nargs="+", metavar="SEED", help="randomized scenarios instead")
    args = parser.parse_args()

    from slam.simulator.scenario import Scenario, random_scenario

    if args.randomize:
        scenarios = [random_scenario(seed).resolved() for seed in args.randomize]
    else:
        scenarios = [Scenario.from_options(args.world, sensor=args.sensor, season=args.season, seed=args.seed,
                                           scans=args.scans).resolved()]
    workdir = Path(tempfile.mkdtemp(prefix="bench_simulate."))
    try:
        for scenario in scenarios:
            if args.randomize:
                print(f"--randomize {scenario.seed}")
            _measure(scenario, workdir)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
