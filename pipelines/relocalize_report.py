"""The page `map relocalize` writes beside its outputs: the query path over the map.

Built with the plotting and HTML pieces of ``pipelines.report`` (the `map report` page), so
both pages look alike. Images first, the page last, each through a temporary name.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

REPORT_NAME = "report.html"
IMAGE_PREFIX = "report_"
MAP_VOXEL_M = 0.4


def map_points(database, database_path: Path | None = None, voxel: float = MAP_VOXEL_M, margin: float = 12.0) -> np.ndarray:
    """The map to draw: the build's ``map.ply`` beside a one-session database, else every
    stored place moved by its keyframe pose and voxelized; points more than ``margin`` from
    every keyframe left out (far, sparse returns would only speckle the picture)."""
    from scipy.spatial import cKDTree

    from pipelines.report import _read_map
    from slam.geometry import transform_points, voxel_downsample

    points = None
    if database_path is not None and len(database.session_info) == 1:
        points = _read_map(Path(database_path).parent / "map.ply")
    if points is None:
        parts = [transform_points(database.poses[row], database.place(row)) for row in range(len(database))]
        if not parts:
            return np.empty((0, 3))
        points = voxel_downsample(np.concatenate(parts), voxel)[0]
    distance, _ = cKDTree(database.poses[:, :2, 3]).query(points[:, :2])
    return points[distance <= margin]


def _figures(database, results, errors, folder: Path, database_path: Path | None = None) -> dict[str, str]:
    from pipelines.report import _figure, _map_figure, save_png

    images = {}
    keyframes = database.poses[:, :3, 3]
    localized = np.array([r.pose is not None for r in results])
    positions = np.array([r.pose[:3, 3] if r.pose is not None else [np.nan] * 3 for r in results])
    points = map_points(database, database_path)
    if len(points):
        fig = _map_figure(points, np.concatenate([keyframes, positions[localized]]) if localized.any() else keyframes)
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
    fig = _figure(9, 1.6 + 1.6 * rows)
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
    from pipelines.report import STYLE, _card, _e, _image, _n, _table

    ms = summary["ms_per_scan"]
    share = summary["share_localized"]
    cards = [
        _card(f"{100 * share:.1f} %", "scans localized", "good" if share >= 0.95 else "warn"),
        _card("–" if summary["first_fix_scan"] is None else f"scan {summary['first_fix_scan']}", "first fix"),
        _card(f"{ms['mean']:.1f} ms", "mean time per scan", "good" if ms["mean"] < 100 else "warn"),
        _card(f"{ms['p95']:.1f} ms", "95th percentile"),
        _card(str(summary["locks"]), "locks"),
        _card(str(summary["losses"]), "locks dropped"),
        _card(f"{summary['checks']} / {summary['failed_checks']}", "checks / failed"),
    ]
    truth = summary.get("ground_truth")
    if truth:
        right = truth["share_within_0.5m_2deg"]
        cards += [
            _card(f"{100 * right:.1f} %", "within 0.5 m / 2°", "good" if right >= 0.95 else "bad"),
            _card(str(truth["wrong_over_2m"]), "localized > 2 m wrong", "good" if truth["wrong_over_2m"] == 0 else "bad"),
            _card(_n(truth["error_median_m"], 3, " m"), "median error"),
        ]
    rows = []
    for r in results:
        if not r.event:
            continue
        m = r.match
        rows.append([
            str(r.index), r.status, "" if m is None else str(m.row),
            "" if m is None else f"{m.fitness:.2f}", "" if m is None else f"{m.structure_fitness:.2f}",
            r.event, f"{1e3 * r.seconds:.1f}",
        ])
    table = _table(["scan", "status", "keyframe", "fitness", "structure", "event", "ms"], rows, text_columns=(1, 5))
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>loopmap relocalization</title>",
        f"<style>{STYLE}</style></head><body>",
        "<h1>Relocalization</h1>",
        f"<p class='sub'>{_e(summary['query'])} against {_e(summary['database'])} "
        f"(recognizer {_e(summary['recognizer'])}); loopmap {_e(slam.__version__)}, page made in {seconds:.1f} s</p>",
        f"<div class='cards'>{''.join(cards)}</div>",
        _image(images, "map", "query path over the map"),
        _image(images, "timeline", "status, time and error along the query"),
        "<h2>Searches and checks</h2>",
        "<p>Every scan where a global search or an ICP check ran (the others are tracked by odometry).</p>",
        f"<div class='scroll'>{table}</div>",
    ]
    if truth:
        parts.append(f"<p class='sub'>Ground truth: {_e(truth['alignment'])}.</p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_relocalization_report(
    out_dir: str | Path, database, results, summary: dict, errors, database_path: Path | None = None
) -> Path:
    """Write ``out_dir/report.html`` and its PNGs; returns the page's path."""
    from pipelines.report import figure_style

    start = time.perf_counter()
    out_dir = Path(out_dir)
    scratch = Path(tempfile.mkdtemp(prefix=".report-", dir=out_dir))
    try:
        with figure_style():
            images = _figures(database, results, errors, scratch, database_path)
        page = render_html(summary, results, images, time.perf_counter() - start)
        (scratch / REPORT_NAME).write_text(page, encoding="utf-8")
        for name in images.values():
            os.replace(scratch / name, out_dir / name)
        os.replace(scratch / REPORT_NAME, out_dir / REPORT_NAME)
    finally:
        for leftover in scratch.iterdir():
            leftover.unlink()
        scratch.rmdir()
    return out_dir / REPORT_NAME
