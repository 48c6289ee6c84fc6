"""The page `map relocalize` writes beside its outputs: the query path over the map.

Built with the pieces the `map report` page is made of (``pipelines.reporting``), so both
pages look alike; the page is ``templates/relocalization_report.html.j2``. Images first, the
page last, each through a temporary name.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines.reporting import (
    IMAGE_PREFIX, figure, figure_style, map_figure, number, publish, read_map, render_page, save_png,
)

MAP_VOXEL_M = 0.4


def map_points(database, database_path: Path | None = None, voxel: float = MAP_VOXEL_M, margin: float = 12.0) -> np.ndarray:
    """The map to draw: the build's ``map.ply`` beside a one-session database, else every
    stored place moved by its keyframe pose and voxelized; points more than ``margin`` from
    every keyframe left out (far, sparse returns would only speckle the picture)."""
    from scipy.spatial import cKDTree

    from slam.geometry import transform_points, voxel_downsample

    points = None
    if database_path is not None and len(database.session_info) == 1:
        points = read_map(Path(database_path).parent / "map.ply")
    if points is None:
        parts = [transform_points(database.poses[row], database.place(row)) for row in range(len(database))]
        if not parts:
            return np.empty((0, 3))
        points = voxel_downsample(np.concatenate(parts), voxel)[0]
    distance, _ = cKDTree(database.poses[:, :2, 3]).query(points[:, :2])
    return points[distance <= margin]


def _figures(database, results, errors, folder: Path, database_path: Path | None = None) -> dict[str, str]:
    images = {}
    keyframes = database.poses[:, :3, 3]
    localized = np.array([r.pose is not None for r in results])
    positions = np.array([r.pose[:3, 3] if r.pose is not None else [np.nan] * 3 for r in results])
    points = map_points(database, database_path)
    if len(points):
        fig = map_figure(points, np.concatenate([keyframes, positions[localized]]) if localized.any() else keyframes)
        ax = fig.axes[0]
        ax.lines[0].set_data(keyframes[:, 0], keyframes[:, 1])
        ax.lines[0].set_label("map keyframes")
        ax.lines[0].set_color("black")
        ax.lines[0].set_linestyle("--")
        if errors is not None and localized.any():
            shown = ax.scatter(positions[:, 0], positions[:, 1], c=np.clip(errors[0], 0, 0.5), s=6,
                               cmap="RdYlGn_r", vmin=0, vmax=0.5, label="query (colour: error)", zorder=3)
            fig.colorbar(shown, ax=ax, label="query error (m, clipped at 0.5)", shrink=0.6)
        else:
            ax.plot(positions[:, 0], positions[:, 1], color="red", lw=1.2, label="query, localized")
        ax.set_title(f"query path over the map ({int(localized.sum())} of {len(results)} scans localized)")
        ax.legend(loc="upper right", fontsize=8)
        images["map"] = f"{IMAGE_PREFIX}map.png"
        save_png(fig, folder / images["map"], dpi=110)

    scans = np.array([r.index for r in results])
    rows = 3 if errors is not None else 2
    fig = figure(9, 1.6 + 1.6 * rows)
    axes = fig.subplots(rows, 1, sharex=True)
    axes[0].fill_between(scans, 0, localized.astype(float), step="mid", color="#1a9e3a", alpha=0.6, label="localized")
    checks = [r.index for r in results if r.match is not None and r.match.accepted]
    failed = [r.index for r in results if r.match is not None and not r.match.accepted]
    axes[0].plot(checks, np.full(len(checks), 1.05), "|", color="#1f5fbf", label="ICP accepted")
    axes[0].plot(failed, np.full(len(failed), 1.1), "|", color="#d62728", label="ICP rejected")
    axes[0].set_yticks([])
    axes[0].set_ylim(0, 1.2)
    axes[0].legend(loc="lower right", fontsize=8, ncol=3)
    axes[0].set_title("status along the query")
    axes[1].plot(scans, [1e3 * r.seconds for r in results], lw=0.6, color="#444")
    axes[1].set_ylabel("ms per scan")
    axes[1].set_yscale("log")
    if errors is not None:
        axes[2].plot(scans, errors[0], lw=0.8, color="#1f5fbf")
        axes[2].axhline(0.5, color="#d62728", lw=0.6, ls="--")
        axes[2].set_ylabel("error (m)")
    axes[-1].set_xlabel("query scan")
    images["timeline"] = f"{IMAGE_PREFIX}timeline.png"
    save_png(fig, folder / images["timeline"], dpi=110)
    return images


def render_html(summary: dict, results, images: dict[str, str], seconds: float) -> str:
    import slam

    ms = summary["ms_per_scan"]
    share = summary["share_localized"]
    cards = [
        (f"{100 * share:.1f} %", "scans localized", "good" if share >= 0.95 else "warn"),
        ("–" if summary["first_fix_scan"] is None else f"scan {summary['first_fix_scan']}", "first fix", ""),
        (f"{ms['mean']:.1f} ms", "mean time per scan", "good" if ms["mean"] < 100 else "warn"),
        (f"{ms['p95']:.1f} ms", "95th percentile", ""),
        (str(summary["locks"]), "locks", ""),
        (str(summary["losses"]), "locks dropped", ""),
        (f"{summary['checks']} / {summary['failed_checks']}", "checks / failed", ""),
    ]
    truth = summary.get("ground_truth")
    if truth:
        right = truth["share_within_0.5m_2deg"]
        cards += [
            (f"{100 * right:.1f} %", "within 0.5 m / 2°", "good" if right >= 0.95 else "bad"),
            (str(truth["wrong_over_2m"]), "localized > 2 m wrong", "good" if truth["wrong_over_2m"] == 0 else "bad"),
            (number(truth["error_median_m"], 3, " m"), "median error", ""),
        ]
    events = []
    for r in results:
        if not r.event:
            continue
        m = r.match
        events.append([
            str(r.index), r.status, "" if m is None else str(m.row),
            "" if m is None else f"{m.fitness:.2f}", "" if m is None else f"{m.structure_fitness:.2f}",
            r.event, f"{1e3 * r.seconds:.1f}",
        ])
    return render_page(
        "relocalization_report.html.j2", summary=summary, truth=truth, cards=cards, events=events,
        images=images, version=slam.__version__, seconds=seconds,
    )


def write_relocalization_report(
    out_dir: str | Path, database, results, summary: dict, errors, database_path: Path | None = None
) -> Path:
    """Write ``out_dir/report.html`` and its PNGs; returns the page's path."""
    start = time.perf_counter()
    out_dir = Path(out_dir)
    scratch = Path(tempfile.mkdtemp(prefix=".report-", dir=out_dir))
    try:
        with figure_style():
            images = _figures(database, results, errors, scratch, database_path)
        return publish(scratch, out_dir, render_html(summary, results, images, time.perf_counter() - start), images)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
