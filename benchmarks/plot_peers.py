"""Top view of every system's trajectory on one bag, each aligned (SE(3)) to the ground truth
or reference, and below it each one's position error over time, from the results of
`benchmarks/bench_peers.py`.

    .venv/bin/python benchmarks/plot_peers.py /tmp/loopmap-peers/results.json [--out docs/img]

writes OUT/peers_BAG.png per bag (bench_peers.py calls this itself at the end).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

# Peers often coincide (KISS-SLAM without closures is KISS-ICP): widths and dashes keep each visible.
STYLES = {
    "kiss-icp": {"color": "tab:orange", "lw": 3.0, "alpha": 0.5},
    "kiss-slam": {"color": "tab:red", "lw": 1.6, "ls": (0, (6, 3))},
    "kiss-slam-short": {"color": "tab:green", "lw": 1.2, "ls": (0, (2, 2))},
    "loopmap": {"color": "tab:blue", "lw": 1.0},
}


def plot_bag(name: str, title: str, truth_path: Path, truth_kind: str, runs: list[dict], out: Path) -> str:
    """One PNG: the truth and each run's trajectory, moved onto the truth by its ATE alignment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slam.evaluation import absolute_trajectory_error, apply_alignment
    from slam.trajectory import read_tum

    truth = read_tum(truth_path)
    span = np.ptp(truth[1][:, :2, 3], axis=0) + 1.0
    top_height = float(np.clip(9.0 * span[1] / span[0], 2.5, 9.0))
    fig, (ax, ax_err) = plt.subplots(
        2, 1, figsize=(9.0, top_height + 3.6), gridspec_kw={"height_ratios": [top_height, 2.2]}
    )
    ax.plot(truth[1][:, 0, 3], truth[1][:, 1, 3], "--", color="black", lw=0.8, label=truth_kind, zorder=5)
    start = truth[0][0]
    for run in sorted(runs, key=lambda r: list(STYLES).index(r["system"]) if r["system"] in STYLES else 0):
        estimate = read_tum(run["trajectory"])
        error = absolute_trajectory_error(estimate, truth)
        aligned = apply_alignment(estimate[1], error.alignment)
        loops = run.get("loops")
        loop_text = f", {loops['accepted']} loops ({loops['false']} false)" if loops else ""
        style = STYLES.get(run["system"], {"lw": 1.0})
        ax.plot(aligned[:, 0, 3], aligned[:, 1, 3], **style, label=f"{run['system']}: ATE {error.rmse:.3f} m{loop_text}")
        seconds = (estimate[0][error.est_indices] - start) * 1e-9
        ax_err.plot(seconds, error.errors, **{**style, "lw": min(style.get("lw", 1.0), 1.6)})
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{name}: {title} (top view, aligned to the {truth_kind})", fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=2, fontsize=8)
    ax_err.set_yscale("log")
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("position error (m)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return f"wrote {out}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "img")
    args = parser.parse_args()
    data = json.loads(args.results.read_text())
    for name, bag in data["bags"].items():
        # Records of the retired `loopmap-passive` system draw the same trajectory as loopmap.
        runs = [r for r in data["results"] if r["bag"] == name and "error" not in r and r["system"] != "loopmap-passive"]
        print(plot_bag(name, bag["note"], Path(bag["truth"]), bag["truth_kind"], runs, args.out / f"peers_{name}.png"))


if __name__ == "__main__":
    main()
