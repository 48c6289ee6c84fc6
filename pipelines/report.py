"""`map report`: the drift-correction report of a `map build` output folder.

Answers "how much did the odometry drift, where, and can I trust the loops?" with one HTML
page (``report.html``) and the PNGs it shows (``report_*.png``) beside it, computed from the
output folder alone: summary.json, the three trajectories, loops.csv, loops_detail.json, the
map, and degeneracy.csv when the build wrote one. With ground truth it adds ATE/RPE and a
true/false label for every loop. No script, stylesheet or font is loaded from outside.

Three steps: ``load_build_output`` reads the folder, ``compute_facts`` derives what the page
shows, ``write_report`` draws the figures (``pipelines.reporting``) and renders the page
(``templates/build_report.html.j2``).
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipelines.reporting import (
    IMAGE_PREFIX, figure, figure_style, map_figure, number, publish, read_map, render_page, save_png,
)
from pipelines.build_outputs import DEGENERACY_COLUMNS
from slam.errors import InputError
from slam.evaluation import FALSE_LOOP_M

if TYPE_CHECKING:
    from matplotlib.figure import Figure

REQUIRED_FILES = ("summary.json", "odometry.tum", "trajectory.tum", "keyframes.tum", "loops.csv")
# A loop whose measurement the optimized graph still misses by this much was not absorbed:
# either the graph overruled it (GNC weight ~0) or it fights the odometry.
SUSPECT_TRANSLATION_M = 0.3
SUSPECT_ROTATION_DEG = 2.0
SUSPECT_WEIGHT = 0.5
# Ground-truth labels of a loop by the true distance of its two keyframes: true up to
# TRUE_LOOP_M, false from slam.evaluation.FALSE_LOOP_M, ambiguous between.
TRUE_LOOP_M = 2.0
# The report's figures, by key (file report_<key>.png), in the order the page shows them.
FIGURES = ("top_view", "map", "drift", "loop_residuals", "errors", "degeneracy")

COLOURS = {
    "odometry": "#e07b00", "optimized": "#1f5fbf", "truth": "#222222",
    "accepted": "#1a9e3a", "rejected": "#d62728", "suspect": "#9b30d0", "degenerate": "#ffb000",
}


@dataclass
class BuildOutput:
    """The files of one `map build` output folder, read."""

    folder: Path
    summary: dict
    odometry: tuple[np.ndarray, np.ndarray]
    optimized: tuple[np.ndarray, np.ndarray]
    keyframes: tuple[np.ndarray, np.ndarray]
    loops: list[dict]
    loop_details: list[dict] | None
    degeneracy: dict[str, np.ndarray] | None
    map_points: np.ndarray | None


@dataclass
class LoopRow:
    query_id: int
    match_id: int
    distance: float
    yaw: float | None
    fitness: float
    rmse: float
    accepted: bool
    reason: str
    weight: float | None = None
    before_m: float = float("nan")
    before_deg: float = float("nan")
    after_m: float = float("nan")
    after_deg: float = float("nan")
    truth_m: float = float("nan")
    suspect: bool = False

    @property
    def truth_label(self) -> str:
        if not np.isfinite(self.truth_m):
            return ""
        if self.truth_m <= TRUE_LOOP_M:
            return "true"
        return "false" if self.truth_m >= FALSE_LOOP_M else "ambiguous"


@dataclass
class ReportFacts:
    """Everything the page shows, computed once."""

    travel: np.ndarray  # per scan (m along the odometry path)
    keyframe_travel: np.ndarray
    keyframe_odometry: np.ndarray
    correction_m: np.ndarray  # per keyframe
    correction_deg: np.ndarray
    loops: list[LoopRow]
    reason_counts: list[tuple[str, int]]
    truth: dict | None = None
    degeneracy: dict | None = None
    notes: list[str] = field(default_factory=list)


# -- reading ---------------------------------------------------------------------------

def load_build_output(
    folder: str | Path, map_points: np.ndarray | None = None, summary: dict | None = None,
) -> BuildOutput:
    """Read what the report needs from a `map build` output folder. ``map_points`` and
    ``summary``: what the caller (the build) still holds, which spares re-reading ``map.ply``
    and lets the report start before the summary is written."""
    from slam.trajectory import read_tum

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"not a folder: {folder}")
    required = [name for name in REQUIRED_FILES if summary is None or name != "summary.json"]
    missing = [name for name in required if not (folder / name).is_file()]
    if missing:
        raise InputError(f"{folder} is not a `map build` output: missing {', '.join(missing)}")
    if summary is None:
        try:
            summary = json.loads((folder / "summary.json").read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{folder / 'summary.json'} is not valid JSON: {exc}") from None
    with open(folder / "loops.csv", newline="") as f:
        loops = list(csv.DictReader(f))
    details = None
    if (folder / "loops_detail.json").is_file():
        details = json.loads((folder / "loops_detail.json").read_text()).get("loops")
        if details is not None and len(details) != len(loops):
            details = None  # not from the same run: residuals are left out rather than wrong
    return BuildOutput(
        folder=folder, summary=summary, odometry=read_tum(folder / "odometry.tum"),
        optimized=read_tum(folder / "trajectory.tum"), keyframes=read_tum(folder / "keyframes.tum"),
        loops=loops, loop_details=details, degeneracy=read_degeneracy(folder / "degeneracy.csv"),
        map_points=map_points if map_points is not None else read_map(folder / "map.ply"),
    )


def read_degeneracy(path: Path) -> dict[str, np.ndarray] | None:
    """degeneracy.csv (one row per scan) as columns, or None when the build wrote none."""
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    missing = [name for name in DEGENERACY_COLUMNS if name not in rows[0]]
    if missing:
        raise InputError(f"{path}: missing columns {', '.join(missing)}")
    try:
        columns = {name: np.array([float(row[name] or "nan") for row in rows]) for name in DEGENERACY_COLUMNS}
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: not a number in a row: {exc}") from None
    stamps = columns["stamp"]
    # Seconds as in loops.csv; tolerate integer nanoseconds.
    columns["stamp_ns"] = np.round(stamps if np.nanmedian(stamps) > 1e14 else stamps * 1e9).astype(np.int64)
    columns["degenerate"] = columns["degenerate"] > 0.5
    return columns


def _float(text: str) -> float:
    return float(text) if text not in ("", None) else float("nan")


# -- computing -------------------------------------------------------------------------

def _residual(relative_estimate: np.ndarray, measured: np.ndarray) -> tuple[float, float]:
    from slam.geometry import rotation_angle

    error = np.linalg.inv(relative_estimate) @ measured
    return float(np.linalg.norm(error[:3, 3])), float(np.degrees(rotation_angle(error)))


def reason_category(reason: str) -> str:
    """The reason with its numbers blanked, so that counts group alike decisions."""
    return re.sub(r"\d+(\.\d+)?", "#", reason) or "(none)"


def compute_facts(build: BuildOutput, ground_truth: tuple[np.ndarray, np.ndarray] | None) -> ReportFacts:
    from slam.evaluation import associate, path_distances
    from slam.geometry import interpolate_poses, rotation_angle
    from slam.trajectory import tum_rows_to_poses

    odo_stamps, odo_poses = build.odometry
    kf_stamps, kf_poses = build.keyframes
    notes: list[str] = []
    travel = path_distances(odo_poses)
    # Keyframes are scans: their odometry pose is the scan's row of odometry.tum.
    kf_idx, odo_idx = associate(kf_stamps, odo_stamps, tolerance_s=1e-3)
    if len(kf_idx) != len(kf_stamps):
        raise InputError(f"{build.folder}: keyframes.tum and odometry.tum do not share stamps")
    keyframe_odometry = odo_poses[odo_idx]
    keyframe_travel = travel[odo_idx]
    corrections = kf_poses @ np.linalg.inv(keyframe_odometry)
    correction_m = np.linalg.norm(corrections[:, :3, 3], axis=1)
    correction_deg = np.degrees([rotation_angle(c) for c in corrections])

    truth_positions = None
    if ground_truth is not None:
        # Where each keyframe truly was (NaN outside the ground truth's time span).
        gt_stamps, gt_poses = ground_truth
        origin = gt_stamps[0]
        truth_positions = interpolate_poses(
            (gt_stamps - origin) * 1e-9, gt_poses, (kf_stamps - origin) * 1e-9
        )[:, :3, 3]
        truth_positions[(kf_stamps < gt_stamps[0] - 2e7) | (kf_stamps > gt_stamps[-1] + 2e7)] = np.nan

    rows: list[LoopRow] = []
    for i, raw in enumerate(build.loops):
        try:
            row = LoopRow(
                query_id=int(raw["query_id"]), match_id=int(raw["match_id"]), distance=_float(raw["distance"]),
                yaw=None if raw["yaw"] == "" else float(raw["yaw"]), fitness=_float(raw["fitness"]),
                rmse=_float(raw["rmse"]), accepted=raw["accepted"] == "1", reason=raw["reason"] or "",
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{build.folder / 'loops.csv'}: unreadable row {i + 1} ({exc})") from None
        if not (0 <= row.query_id < len(kf_poses) and 0 <= row.match_id < len(kf_poses)):
            raise InputError(f"{build.folder / 'loops.csv'}: keyframe id out of range in row {i + 1}")
        detail = build.loop_details[i] if build.loop_details is not None else None
        if detail is not None and detail.get("measured") is not None:
            measured = tum_rows_to_poses(np.array([[0.0, *detail["measured"]]]))[0]
            q, m = row.query_id, row.match_id
            row.before_m, row.before_deg = _residual(np.linalg.inv(keyframe_odometry[m]) @ keyframe_odometry[q], measured)
            row.after_m, row.after_deg = _residual(np.linalg.inv(kf_poses[m]) @ kf_poses[q], measured)
            row.weight = detail.get("graph_weight")
        if row.accepted:
            row.suspect = bool(
                row.after_m > SUSPECT_TRANSLATION_M or row.after_deg > SUSPECT_ROTATION_DEG
                or (row.weight is not None and row.weight < SUSPECT_WEIGHT)
            )
        if truth_positions is not None:
            row.truth_m = float(np.linalg.norm(truth_positions[row.query_id] - truth_positions[row.match_id]))
        rows.append(row)
    if build.loop_details is None and build.loops:
        notes.append("loops_detail.json is missing or from another run: loop residuals are not shown")

    facts = ReportFacts(
        travel=travel, keyframe_travel=keyframe_travel, keyframe_odometry=keyframe_odometry,
        correction_m=correction_m, correction_deg=correction_deg, loops=rows,
        reason_counts=Counter(reason_category(r.reason) for r in rows).most_common(), notes=notes,
    )
    if ground_truth is not None:
        facts.truth = _truth_facts(build, ground_truth, travel, notes)
    if build.degeneracy is not None:
        facts.degeneracy = _degeneracy_facts(build, travel)
    return facts


def _truth_facts(build: BuildOutput, ground_truth, travel: np.ndarray, notes: list[str]) -> dict | None:
    from slam.evaluation import evaluate_trajectory

    result = {"truth_poses": ground_truth[1]}
    for name, trajectory in (("odometry", build.odometry), ("optimized", build.optimized)):
        try:
            evaluation = evaluate_trajectory(trajectory, ground_truth, align="se3")
        except ValueError as exc:
            notes.append(f"ground truth not usable: {exc}")
            return None
        result[name] = evaluation
        result[f"{name}_travel"] = travel[evaluation.ate.est_indices]
    return result


def _degeneracy_facts(build: BuildOutput, travel: np.ndarray) -> dict:
    columns = build.degeneracy
    odo_stamps = build.odometry[0]
    seconds = (columns["stamp_ns"] - odo_stamps[0]) * 1e-9
    odo_seconds = (odo_stamps - odo_stamps[0]) * 1e-9
    opt = build.optimized[1][:, :3, 3]
    positions = np.column_stack([np.interp(seconds, odo_seconds, opt[:, axis]) for axis in range(3)])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = columns["eig_min"] / columns["eig_max"]
    return {
        "travel": np.interp(seconds, odo_seconds, travel), "positions": positions,
        "eig_min": columns["eig_min"], "ratio": ratio, "degenerate": columns["degenerate"],
        "share": float(np.mean(columns["degenerate"])), "scans": len(seconds),
    }


# -- figures ---------------------------------------------------------------------------

def _figures(build: BuildOutput, facts: ReportFacts, folder: Path, keys: tuple[str, ...]) -> dict[str, str]:
    """Write the PNGs of ``keys`` (those the build's outputs have data for) into ``folder``;
    returns {key: file name}."""
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.ticker import MaxNLocator

    written: dict[str, str] = {}

    def save(fig: Figure, key: str) -> None:
        name = f"{IMAGE_PREFIX}{key}.png"
        save_png(fig, folder / name, dpi=100)
        written[key] = name

    optimized = build.optimized[1][:, :3, 3]
    odometry = build.odometry[1][:, :3, 3]
    keyframes = build.keyframes[1][:, :3, 3]

    # Top view: trajectories, loop edges, degenerate stretches.
    if "top_view" in keys:
        span = np.ptp(np.vstack([optimized[:, :2], odometry[:, :2]]), axis=0) + 2.0
        fig = figure(9, float(np.clip(8.0 * span[1] / span[0] + 1.8, 4.0, 10.0)), bottom=1.2)
        ax = fig.subplots()
        ax.plot(odometry[:, 0], odometry[:, 1], color=COLOURS["odometry"], lw=1.2, label="odometry")
        ax.plot(optimized[:, 0], optimized[:, 1], color=COLOURS["optimized"], lw=1.2, label="optimized")
        if facts.truth is not None:
            aligned = np.linalg.inv(facts.truth["optimized"].ate.alignment) @ facts.truth["truth_poses"]
            ax.plot(aligned[:, 0, 3], aligned[:, 1, 3], "--", color=COLOURS["truth"], lw=1.0,
                    label="ground truth (aligned to optimized)")
        if facts.degeneracy is not None and facts.degeneracy["degenerate"].any():
            where = facts.degeneracy["positions"][facts.degeneracy["degenerate"]]
            ax.scatter(where[:, 0], where[:, 1], s=30, color=COLOURS["degenerate"], alpha=0.6,
                       label="degenerate scans", zorder=1)
        for kind, colour, width, alpha in (("rejected", COLOURS["rejected"], 0.5, 0.35),
                                           ("accepted", COLOURS["accepted"], 1.4, 0.9)):
            segments = [
                keyframes[[row.query_id, row.match_id], :2] for row in facts.loops
                if (row.accepted == (kind == "accepted")) and not row.suspect
            ]
            if segments:
                ax.add_collection(LineCollection(segments, colors=colour, linewidths=width, alpha=alpha, zorder=3))
            ax.plot([], [], color=colour, lw=width, label=f"{kind} loop candidates" if kind == "rejected" else "accepted loops")
        suspects = [keyframes[[row.query_id, row.match_id], :2] for row in facts.loops if row.suspect]
        if suspects:
            ax.add_collection(LineCollection(suspects, colors=COLOURS["suspect"], linewidths=2.0, zorder=4))
            ax.plot([], [], color=COLOURS["suspect"], lw=2.0, label="suspect loops")
        ax.plot(*optimized[0, :2], "o", color="black", ms=5, label="start")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("top view (map frame = first scan); loops drawn between optimized keyframes")
        fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=4, fontsize=8, frameon=False)
        ax.grid(alpha=0.3)
        save(fig, "top_view")

    if "map" in keys and build.map_points is not None and len(build.map_points):
        save(map_figure(build.map_points, optimized), "map")

    # Correction per keyframe along the path, loops marked where they were closed.
    if "drift" in keys:
        fig = figure(9, 5.5)
        ax_m, ax_deg = fig.subplots(2, 1, sharex=True)
        ax_m.plot(facts.keyframe_travel, facts.correction_m, color=COLOURS["optimized"], lw=1.3)
        ax_deg.plot(facts.keyframe_travel, facts.correction_deg, color=COLOURS["odometry"], lw=1.3)
        accepted = [row for row in facts.loops if row.accepted]
        if accepted:  # one LineCollection per axes: a figure's artists stay few however many loops
            marks = [[(facts.keyframe_travel[row.query_id], 0.0), (facts.keyframe_travel[row.query_id], 1.0)]
                     for row in accepted]
            colours = [COLOURS["suspect" if row.suspect else "accepted"] for row in accepted]
            for ax in (ax_m, ax_deg):
                ax.add_collection(LineCollection(marks, colors=colours, linewidths=0.6, alpha=0.5,
                                                 transform=ax.get_xaxis_transform()), autolim=False)
        ax_m.set_ylabel("correction (m)")
        ax_deg.set_ylabel("correction (deg)")
        ax_deg.set_xlabel("distance travelled (m, odometry)")
        ax_m.set_title("correction applied per keyframe (optimized vs odometry); vertical lines: accepted loops")
        for ax in (ax_m, ax_deg):
            ax.grid(alpha=0.3)
        save(fig, "drift")

    if "loop_residuals" in keys:
        with_residual = [row for row in facts.loops if row.accepted and np.isfinite(row.before_m)]
        if with_residual:
            fig = figure(9, 3.6, top=0.5)
            ax_m, ax_deg = fig.subplots(1, 2)
            labels = np.arange(len(with_residual))
            for ax, before, after, unit, threshold in (
                (ax_m, [r.before_m for r in with_residual], [r.after_m for r in with_residual], "m", SUSPECT_TRANSLATION_M),
                (ax_deg, [r.before_deg for r in with_residual], [r.after_deg for r in with_residual], "deg",
                 SUSPECT_ROTATION_DEG),
            ):
                ax.plot(labels, before, "o", color=COLOURS["odometry"], ms=4, label="before (odometry)")
                ax.plot(labels, after, "s", color=COLOURS["optimized"], ms=4, label="after optimization")
                flagged = [i for i, r in enumerate(with_residual) if r.suspect]
                if flagged:
                    ax.plot(flagged, np.array(after)[flagged], "x", color=COLOURS["suspect"], ms=9, mew=2, label="suspect")
                # The suspect threshold only where the residuals come near it: it would flatten them.
                if max(before + after) > threshold / 2:
                    ax.axhline(threshold, color=COLOURS["suspect"], lw=0.8, ls=":", label="suspect above")
                ax.set_ylim(bottom=0)
                ax.set_xlim(-0.5, len(with_residual) - 0.5)
                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
                ax.set_xlabel("accepted loop (in order)")
                ax.set_ylabel(f"residual ({unit})")
                ax.grid(alpha=0.3)
            ax_m.legend(fontsize=7, loc="best")
            fig.suptitle("loop residual: measured relative pose vs the trajectory's", fontsize=10)
            save(fig, "loop_residuals")

    if "errors" in keys and facts.truth is not None:
        fig = figure(9, 3.8)
        ax = fig.subplots()
        for name in ("odometry", "optimized"):
            evaluation = facts.truth[name]
            ax.plot(facts.truth[f"{name}_travel"], evaluation.ate.errors, color=COLOURS[name], lw=1.2,
                    label=f"{name} (ATE RMSE {evaluation.ate.rmse:.3f} m)")
        ax.set_xlabel("distance travelled (m, odometry)")
        ax.set_ylabel("position error (m)")
        ax.set_title("error against ground truth along the path (each SE(3)-aligned)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        save(fig, "errors")

    if "degeneracy" in keys and facts.degeneracy is not None:
        deg = facts.degeneracy
        fig = figure(9, 4.8)
        ax_eig, ax_ratio = fig.subplots(2, 1, sharex=True)
        ax_eig.semilogy(deg["travel"], np.maximum(deg["eig_min"], 1e-12), color=COLOURS["optimized"], lw=1.0)
        ax_ratio.plot(deg["travel"], deg["ratio"], color=COLOURS["odometry"], lw=1.0)
        # One PolyCollection of bands per axes, not a patch per degenerate stretch.
        bands = [[(start, 0.0), (end, 0.0), (end, 1.0), (start, 1.0)]
                 for start, end in _stretches(deg["travel"], deg["degenerate"])]
        for ax in (ax_eig, ax_ratio):
            ax.add_collection(PolyCollection(bands, transform=ax.get_xaxis_transform(), facecolors=COLOURS["degenerate"],
                                             alpha=0.35, linewidths=0), autolim=False)
        ax_eig.set_ylabel("smallest eigenvalue")
        ax_ratio.set_ylabel("eig_min / eig_max")
        ax_ratio.set_xlabel("distance travelled (m, odometry)")
        ax_eig.set_title("odometry constraint per scan (translation information); shaded: degenerate")
        for ax in (ax_eig, ax_ratio):
            ax.grid(alpha=0.3)
        save(fig, "degeneracy")
    return written


def _stretches(travel: np.ndarray, flags: np.ndarray) -> list[tuple[float, float]]:
    """[start, end] travel of each run of consecutive flagged scans."""
    spans, start = [], None
    for i, flag in enumerate(flags):
        if flag and start is None:
            start = i
        if start is not None and (not flag or i == len(flags) - 1):
            end = i if flag else i - 1
            spans.append((float(travel[start]), float(travel[end]) + 1e-3))
            start = None
    return spans


# -- the page --------------------------------------------------------------------------

def page_context(build: BuildOutput, facts: ReportFacts, images: dict[str, str], truth_source: str | None,
                 seconds: float) -> dict:
    """The values ``templates/build_report.html.j2`` lays out (plain strings and numbers)."""
    import slam

    summary = build.summary
    travel = float(facts.travel[-1]) if len(facts.travel) else 0.0
    final_m = float(facts.correction_m[-1]) if len(facts.correction_m) else 0.0
    final_deg = float(facts.correction_deg[-1]) if len(facts.correction_deg) else 0.0
    drift_percent = 100.0 * final_m / travel if travel > 0 else float("nan")
    accepted = [row for row in facts.loops if row.accepted]
    suspects = [row for row in accepted if row.suspect]
    cards = [
        (f"{final_m:.2f} m / {final_deg:.1f}°", "final correction (odometry end moved by)", ""),
        (number(drift_percent, 2, " %"), "drift before correction, % of distance",
         "warn" if np.isfinite(drift_percent) and drift_percent > 2 else ""),
        (f"{float(facts.correction_m.max()) if len(facts.correction_m) else 0:.2f} m", "largest correction", ""),
        (f"{len(accepted)} / {len(facts.loops)}", "loops accepted / candidates", ""),
        (str(len(suspects)), "suspect loops", "bad" if suspects else "good"),
    ]
    truth, truth_table = facts.truth, None
    if truth is not None:
        odo, opt = truth["odometry"].ate, truth["optimized"].ate
        cards.append((f"{odo.rmse:.3f} → {opt.rmse:.3f} m", "ATE RMSE odometry → optimized",
                      "good" if opt.rmse <= odo.rmse else "bad"))
        false_loops = sum(1 for row in accepted if row.truth_label == "false")
        cards.append((str(false_loops), "false accepted loops (ground truth)", "bad" if false_loops else "good"))
        truth_table = _truth_table(truth)
    degeneracy = None
    if facts.degeneracy is not None:
        share = facts.degeneracy["share"]
        cards.append((f"{100 * share:.1f} %", "degenerate scans", "warn" if share > 0.05 else ""))
        degeneracy = {"flagged": int(facts.degeneracy["degenerate"].sum()), "scans": facts.degeneracy["scans"],
                      "share": share}
    run_rows = [
        ["input", str(summary.get("input", ""))], ["input kind", str(summary.get("input_kind", ""))],
        ["topic", str(summary.get("topic") or "–")], ["point fields found", ", ".join(summary.get("fields", [])) or "–"],
        ["scans (skipped)", f"{summary.get('scans', '–')} ({summary.get('skipped_scans', 0)})"],
        ["keyframes", str(summary.get("keyframes", len(facts.keyframe_travel)))],
        ["recognizer", str(summary.get("recognizer", "–"))], ["map points", f"{summary.get('map_points', 0):,}"],
        ["wall time", f"{summary.get('wall_seconds', float('nan'))} s ({summary.get('scans_per_second', '–')} scans/s)"],
        ["config digest", str(summary.get("config_digest", "–"))],
        ["loopmap version (build / report)", f"{summary.get('version', 'unknown')} / {slam.__version__}"],
    ] + [["warning", str(warning)] for warning in summary.get("warnings", [])]
    return {
        "health": _health_banner(summary.get("health")),
        "title": Path(str(summary.get("input", build.folder))).name, "summary": summary,
        "scans": summary.get("scans", len(facts.travel)), "travel": travel, "final_m": final_m,
        "final_deg": final_deg, "drift_percent": drift_percent, "cards": cards, "notes": facts.notes,
        "images": images, "truth_source": truth_source, "truth_table": truth_table, "degeneracy": degeneracy,
        "loops": _loop_table(facts, with_truth=truth is not None), "run_rows": run_rows,
        "stages": [[k, f"{v:.2f}"] for k, v in summary.get("stage_seconds", {}).items()],
        "written": time.strftime("%Y-%m-%d %H:%M:%S"), "seconds": seconds,
    }


HEADLINES = {
    "corrected": ("good", "Map corrected: every accepted loop agrees with the optimized graph."),
    "odometry only": ("warn", "Odometry only: no loop was accepted, so drift was not corrected."),
    "doubtful": ("bad", "Correction doubtful: accepted loops disagree with the optimized graph."),
}


def _health_banner(health: dict | None) -> dict | None:
    """The build's self-diagnosis (summary.json ``health``, ``slam.health``) for the top of
    the page: its map status and every warning; a doubtful odometry span turns a corrected
    map's banner to a warning (None for builds made before the diagnosis existed)."""
    if not health:
        return None
    tone, headline = HEADLINES.get(health.get("map_status"), ("warn", f"Map status: {health.get('map_status')}"))
    lines = [str(line) for line in health.get("warnings", [])]
    odometry = health.get("odometry") or {}
    if (odometry.get("unreliable") or odometry.get("weakly_constrained")) and tone == "good":
        tone, headline = "warn", headline + " Parts of the odometry are doubtful:"
    return {"tone": tone, "headline": headline, "lines": lines}


def _truth_table(truth: dict) -> dict:
    header = ["trajectory", "matched", "ATE RMSE (m)", "ATE mean (m)", "ATE max (m)"]
    for segment in truth["optimized"].rpe:
        header += [f"RPE {segment.length_m:g} m (%)", f"RPE {segment.length_m:g} m (deg/m)"]
    rows = []
    for name in ("odometry", "optimized"):
        ate = truth[name].ate
        row = [name, str(ate.matched), number(ate.rmse, 4), number(ate.mean, 4), number(ate.max, 4)]
        for segment in truth[name].rpe:
            row += [number(segment.translation_percent, 3), number(segment.rotation_deg_per_m, 5)]
        rows.append(row)
    short = [f"{s.length_m:g} m" for s in truth["optimized"].rpe if s.pairs == 0]
    return {"header": header, "rows": rows, "short": short, "path_m": truth["optimized"].gt_length_m}


def _loop_table(facts: ReportFacts, with_truth: bool) -> dict:
    header = ["query", "match", "descriptor distance", "fitness", "RMSE (m)", "decision", "reason",
              "residual before (m / °)", "residual after (m / °)", "graph weight"]
    if with_truth:
        header += ["true distance (m)", "label"]
    rows, classes = [], []
    for row in facts.loops:
        cells = [
            str(row.query_id), str(row.match_id), number(row.distance, 4), number(row.fitness, 3), number(row.rmse, 3),
            ("accepted" + (" – suspect" if row.suspect else "")) if row.accepted else "rejected", row.reason,
            "–" if not np.isfinite(row.before_m) else f"{row.before_m:.3f} / {row.before_deg:.2f}",
            "–" if not np.isfinite(row.after_m) else f"{row.after_m:.3f} / {row.after_deg:.2f}",
            "–" if row.weight is None else f"{row.weight:.2f}",
        ]
        if with_truth:
            cells += [number(row.truth_m, 2), row.truth_label]
        rows.append(cells)
        classes.append(" ".join(filter(None, [
            "accepted" if row.accepted else "", "suspect" if row.suspect else "",
            "false" if row.truth_label == "false" else "",
        ])))
    return {
        "candidates": len(facts.loops), "accepted": sum(1 for row in facts.loops if row.accepted),
        "suspect_m": SUSPECT_TRANSLATION_M, "suspect_deg": SUSPECT_ROTATION_DEG, "suspect_weight": SUSPECT_WEIGHT,
        "true_m": TRUE_LOOP_M, "false_m": FALSE_LOOP_M, "reasons": [[reason, str(count)] for reason, count in facts.reason_counts],
        "header": header, "rows": rows, "classes": classes,
    }


def render_html(build: BuildOutput, facts: ReportFacts, images: dict[str, str], truth_source: str | None,
                seconds: float) -> str:
    return render_page("build_report.html.j2", **page_context(build, facts, images, truth_source, seconds))


# -- writing ---------------------------------------------------------------------------

def write_report(
    out_dir: str | Path,
    ground_truth: tuple[np.ndarray, np.ndarray] | str | Path | None = None,
    ground_truth_path: str | Path | None = None,
    map_points: np.ndarray | None = None,
    summary: dict | None = None,
) -> Path:
    """Write ``out_dir/report.html`` and its ``report_*.png``; returns the page's path.

    ``ground_truth`` is a trajectory or a TUM/KITTI file; left out, the ground truth the build
    was given (its path in summary.json) is used when that file still exists. ``map_points``
    and ``summary``: what a build still holds (spares re-reading map.ply / summary.json). The
    images are written first and the page last, each through a temporary name, so a failure
    never leaves a page pointing at missing images, and a failed report leaves nothing.
    """
    from slam.trajectory import read_trajectory

    start = time.perf_counter()
    out_dir = Path(out_dir)
    build = load_build_output(out_dir, map_points, summary)
    truth_source = None
    if ground_truth is None:
        recorded = (build.summary.get("ground_truth") or {}).get("path")
        if recorded and Path(recorded).is_file():
            ground_truth = Path(recorded)
    if isinstance(ground_truth, (str, Path)):
        truth_source = str(ground_truth)
        ground_truth = read_trajectory(ground_truth)
    elif ground_truth is not None:
        truth_source = str(ground_truth_path) if ground_truth_path is not None else "given to map build"
    facts = compute_facts(build, ground_truth)
    try:
        scratch = Path(tempfile.mkdtemp(prefix=".report-", dir=out_dir))
    except OSError as exc:
        raise InputError(f"cannot write the report into {out_dir}: {exc}") from None
    try:
        images = draw_figures(build, facts, scratch, FIGURES)
        ordered = {key: images[key] for key in FIGURES if key in images}
        page = render_html(build, facts, ordered, truth_source, time.perf_counter() - start)
        path = publish(scratch, out_dir, page, ordered)
        for stale in out_dir.glob(f"{IMAGE_PREFIX}*.png"):
            if stale.name not in ordered.values():
                stale.unlink()
        return path
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def draw_figures(build: BuildOutput, facts: ReportFacts, folder: Path, keys: tuple[str, ...]) -> dict[str, str]:
    """The figures of ``keys`` (those the build's outputs have data for) drawn into
    ``folder``: {key: file name}."""
    with figure_style():
        return _figures(build, facts, folder, keys)
