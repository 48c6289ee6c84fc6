"""loopmap on a randomized corpus (issue 22): bags nobody tuned to, against KISS-ICP alone.

    .venv/bin/python benchmarks/bench_corpus.py                       # the 40 fixed seeds + real bags
    .venv/bin/python benchmarks/bench_corpus.py --limit 8 --resume    # the first 8 bags of that list
    .venv/bin/python benchmarks/bench_corpus.py --bags seed1003,balm_ouster --no-kiss-slam
    .venv/bin/python benchmarks/bench_corpus.py --fresh 20            # 20 new seeds, printed for replay

The corpus is the randomized scenarios of ``FIXED_SEEDS`` (``map simulate --randomize SEED``)
plus every folder of ../shared/data/real that holds a rosbag2 bag and reference poses. Each bag
is mapped three ways, each as its own process timed by bench_peers.py's runner (GNU time, peak
RSS of the process tree):

- loopmap, ``map build BAG --config PRESET``, with the preset a user would pick from knowing
  the site: ``orchard`` for orchards and vineyards, ``indoor`` for office floors, ``default``
  otherwise (the real bags);
- KISS-ICP alone, its own ``kiss_icp_pipeline BAG --dataloader rosbag`` (the kiss-icp package
  in loopmap's venv, the same version bench_peers.py pins);
- KISS-SLAM, in the peers' virtualenv of bench_peers.py (made on first use; skipped with a note
  when it cannot be made, or with ``--no-kiss-slam``).

Per bag: ATE and RPE of loopmap's odometry and optimized trajectories and of the peers'; the
accepted loops, *false* loops (places more than 3 m apart in truth) and *wrong* loops (measured
relative pose more than 0.5 m or 2 deg from the truth's, ``slam.evaluation.loop_errors``);
scans/s (scans / process wall time) and peak RSS.

Targets (issue 22, section 3), printed pass/fail and written to docs/benchmarks.md between the
``bench_corpus`` markers, with the plot docs/img/corpus_ate_ratio.png:

- on the bags where KISS-ICP *keeps track* -- its ATE at most ``TRACK_SHARE`` (2 %) of the
  ground-truth path length -- loopmap's optimized ATE over KISS-ICP's: worst <= 1.0, median <= 0.5;
- no false and no wrong loop on any bag;
- optimized ATE never more than 5 % above loopmap's own odometry ATE;
- throughput: median over the bags of loopmap's scans/s over KISS-ICP's >= 0.8.

Results: WORK/corpus.json (every figure and run record). ``--resume`` reuses finished runs.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_peers as peers  # noqa: E402  the runners, the peers' venv recipe, loop judging

ROOT = peers.ROOT
REAL_DATA = peers.REAL_DATA
DOCS = ROOT / "docs" / "benchmarks.md"
PLOT = ROOT / "docs" / "img" / "corpus_ate_ratio.png"
BEGIN, END = "<!-- bench_corpus:begin -->", "<!-- bench_corpus:end -->"

# Fixed once; never retune them away. `--fresh N` draws others.
FIXED_SEEDS = [
    1001, 1002, 1003, 1004, 1005, 1006, 1007, 1008, 1009, 1010,
    1011, 1012, 1013, 1014, 1015, 1016, 1017, 1018, 1019, 1020,
    1021, 1022, 1023, 1024, 1025, 1026, 1027, 1028, 1029, 1030,
    1031, 1032, 1033, 1034, 1035, 1036, 1037, 1038, 1039, 1040,
]
# KISS-ICP "keeps track" on a bag when its ATE is at most this share of the true path length:
# beyond it, its trajectory no longer describes the route (balm: 6.8 m on 74 m), and a ratio
# against it says nothing about loopmap.
TRACK_SHARE = 0.02
FALSE_LOOP_M = peers.FALSE_LOOP_M
ODOMETRY_SLACK = 1.05  # optimized ATE may exceed odometry's by at most 5 %
THROUGHPUT_MIN = 0.8
WORST_RATIO_MAX, MEDIAN_RATIO_MAX = 1.0, 0.5
# Preset a user picks from the kind of site (the scenario's world kind).
PRESET_BY_KIND = {"orchard": "orchard", "vineyard": "orchard", "indoor": "indoor", "office": "indoor"}
# Reference poses of a real folder, best first (hku_mb_livox has odometry and optimized poses).
REFERENCE_PREFERENCE = ("optimized", "reference", "")


# --- the corpus -----------------------------------------------------------------------------

def real_bags() -> list[peers.Bag]:
    """Every folder of ../shared/data/real with a rosbag2 bag and a TUM reference."""
    found = []
    for folder in sorted(p for p in REAL_DATA.iterdir() if p.is_dir()) if REAL_DATA.is_dir() else []:
        references = sorted(folder.glob("*_tum.txt"))
        if not (folder / "bag" / "metadata.yaml").is_file() or not references:
            continue
        truth = next(r for key in REFERENCE_PREFERENCE for r in references if key in r.name)
        found.append(peers.Bag(folder.name, folder / "bag", truth, "default", "reference", note=f"real, ref. {truth.name}"))
    return found


def randomized_bag(seed: int, work: Path) -> peers.Bag:
    folder = work / "bags" / f"seed{seed}"
    # The preset is set once the scenario is simulated and its world kind known (prepare).
    return peers.Bag(
        f"seed{seed}", folder / "bag", folder / "ground_truth.tum", "default", "ground truth",
        ["--randomize", str(seed)], note=f"map simulate --randomize {seed}",
    )


def world_kind(folder: Path) -> str:
    """The simulated site's kind, from the randomizer's scenario.yaml or else world.json."""
    import yaml

    scenario = folder / "scenario.yaml"
    if scenario.is_file():
        data = yaml.safe_load(scenario.read_text()) or {}
        for holder in (data, data.get("world") if isinstance(data.get("world"), dict) else {}):
            for key in ("kind", "world", "site"):
                if isinstance(holder.get(key), str):
                    return holder[key]
    return json.loads((folder / "world.json").read_text())["world"]


def preset_for(kind: str) -> str:
    return next((preset for name, preset in PRESET_BY_KIND.items() if name in kind.lower()), "default")


def prepare(bag: peers.Bag, map_cli: Path) -> None:
    if bag.simulate:
        peers.prepare_bag(bag, map_cli)
        folder = bag.path.parent
        bag.preset = preset_for(world_kind(folder))
        world = json.loads((folder / "world.json").read_text())
        sensor = world.get("sensor")
        name = sensor.get("name") if isinstance(sensor, dict) else sensor
        bag.note = f"{world_kind(folder)}, {name} {world.get('rate_hz', 10):g} Hz"


# --- evaluation -----------------------------------------------------------------------------

# A scan's odometry is *wrong* when its relative pose over the last WINDOW_S seconds misses
# the truth's by more than the metres given (the self-diagnosis is judged against both).
DIAGNOSIS_WINDOWS = ((1.0, 0.1), (5.0, 0.2))


def accepted_loops(out: Path) -> list[dict]:
    """loopmap's accepted loops with their measured relative pose."""
    return _measured_loops(out, lambda row: row["accepted"] == "1")


def left_out_loops(out: Path) -> list[dict]:
    """The verified loops the self-diagnosis left out (``slam.health.reject_unsound_loops``)."""
    from slam.health import UNSOUND_REASON

    return _measured_loops(out, lambda row: row["reason"].startswith(UNSOUND_REASON))


def _measured_loops(out: Path, wanted) -> list[dict]:
    """The loops.csv rows ``wanted`` keeps that were measured, with their relative pose
    (loops.csv row for row with loops_detail.json; keyframe stamps from keyframes.tum, one row
    per keyframe id)."""
    from slam.trajectory import read_tum, tum_rows_to_poses

    stamps, _ = read_tum(out / "keyframes.tum")
    details = json.loads((out / "loops_detail.json").read_text())["loops"]
    with open(out / "loops.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    loops = []
    for row, detail in zip(rows, details, strict=True):
        if not wanted(row) or detail["measured"] is None:
            continue
        query, match = int(row["query_id"]), int(row["match_id"])
        measured = tum_rows_to_poses(np.array([[0.0, *detail["measured"]]]))[0]
        loops.append({
            "query_id": query, "match_id": match, "query_stamp_ns": int(stamps[query]),
            "match_stamp_ns": int(stamps[match]), "measured": measured, "fitness": float(row["fitness"]),
            "graph_weight": detail.get("graph_weight"),
        })
    return loops


def rejection_reasons(out: Path, top: int = 3) -> list[tuple[str, int]]:
    """The commonest reasons loops.csv gives for rejected candidates, numbers blanked to N."""
    import re
    from collections import Counter

    with open(out / "loops.csv", newline="") as f:
        reasons = Counter(re.sub(r"-?\d+(\.\d+)?", "N", row["reason"]) for row in csv.DictReader(f) if row["accepted"] != "1")
    return reasons.most_common(top)


def odometry_agreement(loop: dict, keyframe_odometry: np.ndarray) -> dict:
    """How far a loop's measured relative pose is from the odometry's own (``keyframe_odometry``:
    the odometry poses of the keyframes, by id): a loop that repeats the odometry carries its
    error, whatever the truth says of either."""
    from slam.geometry import rotation_angle

    odometry = np.linalg.inv(keyframe_odometry[loop["match_id"]]) @ keyframe_odometry[loop["query_id"]]
    deviation = np.linalg.inv(odometry) @ loop["measured"]
    return {"from_odometry_m": round(float(np.linalg.norm(deviation[:3, 3])), 3),
            "from_odometry_deg": round(float(np.degrees(rotation_angle(deviation))), 2)}


def diagnosis_against_truth(out: Path, truth) -> dict:
    """Per scan, whether the odometry is wrong (``DIAGNOSIS_WINDOWS``) and whether the build's
    self-diagnosis (summary.json ``health.odometry``) put it in an unreliable or a weakly
    constrained span: counts, pooled over the corpus by ``diagnosis_table``."""
    from slam.geometry import interpolate_poses
    from slam.trajectory import read_tum

    stamps, poses = read_tum(out / "odometry.tum")
    with open(out / "health.csv", newline="") as f:
        scans = np.array([int(row["scan_index"]) for row in csv.DictReader(f)])
    odometry = json.loads((out / "summary.json").read_text())["health"]["odometry"]

    def within(spans: list[dict]) -> np.ndarray:
        inside = np.zeros(len(scans), dtype=bool)
        for span in spans:
            inside |= (scans >= span["first_scan"]) & (scans <= span["last_scan"])
        return inside

    unreliable, weak = within(odometry["unreliable"]), within(odometry.get("weakly_constrained", []))
    true_stamps, true_poses = truth
    origin = int(true_stamps[0])
    true = interpolate_poses((true_stamps - origin) * 1e-9, true_poses, (np.asarray(stamps) - origin) * 1e-9)
    period = float(np.median(np.diff(stamps))) * 1e-9
    counts = {"scans": len(scans), "unreliable": int(unreliable.sum()), "weak": int(weak.sum())}
    for seconds, metres in DIAGNOSIS_WINDOWS:
        k = max(1, int(round(seconds / period)))
        wrong = np.zeros(len(scans), dtype=bool)
        ours = np.linalg.inv(poses[:-k]) @ poses[k:]  # relative pose over the last k scans, at each scan
        theirs = np.linalg.inv(true[:-k]) @ true[k:]
        wrong[k:] = np.linalg.norm((np.linalg.inv(theirs) @ ours)[:, :3, 3], axis=1) > metres
        key = f"{seconds:g}s"
        counts |= {f"wrong_{key}": int(wrong.sum()), f"caught_{key}": int((wrong & unreliable).sum()),
                   f"weak_caught_{key}": int((wrong & weak).sum()),
                   f"either_caught_{key}": int((wrong & (unreliable | weak)).sum())}
    return counts


def keyframe_odometry(out: Path) -> np.ndarray:
    """(K,4,4) the odometry poses of a build's keyframes (keyframes.tum holds the optimized
    ones): odometry.tum's rows at the keyframes' stamps."""
    from slam.trajectory import read_tum

    stamps, _ = read_tum(out / "keyframes.tum")
    scan_stamps, poses = read_tum(out / "odometry.tum")
    rows = {int(stamp): row for row, stamp in enumerate(scan_stamps)}
    return np.stack([poses[rows[int(stamp)]] for stamp in stamps])


def checked_loops(loops: list[dict], truth, keyframe_poses: np.ndarray) -> list[dict]:
    """Each loop against the truth (``slam.evaluation.loop_errors``) and the odometry."""
    from slam.evaluation import loop_errors

    errors = loop_errors([(loop["query_stamp_ns"], loop["match_stamp_ns"], loop["measured"]) for loop in loops], truth)
    return [
        {k: v for k, v in loop.items() if k != "measured"} | {
            "separation_m": round(e.separation_m, 3), "error_m": round(e.translation_error_m, 3),
            "error_deg": round(e.rotation_error_deg, 2), "wrong": e.wrong(), "false": e.separation_m > FALSE_LOOP_M,
            **odometry_agreement(loop, keyframe_poses),
        }
        for loop, e in zip(loops, errors)
    ]


def loopmap_diagnostics(result: dict, bag: peers.Bag) -> dict:
    """Odometry against optimized, every accepted loop (and every one the self-diagnosis left
    out) against the truth, and the self-diagnosis against the truth."""
    from slam.evaluation import evaluate_trajectory
    from slam.trajectory import read_tum

    out = Path(result["cwd"]) / "out"
    truth = read_tum(bag.truth)
    odometry = evaluate_trajectory(read_tum(out / "odometry.tum"), truth).as_dict()
    keyframe_poses = keyframe_odometry(out)
    checked = checked_loops(accepted_loops(out), truth, keyframe_poses)
    summary = json.loads((out / "summary.json").read_text())
    return {
        "odometry_evaluation": odometry,
        "loop_checks": checked,
        "left_out_loops": checked_loops(left_out_loops(out), truth, keyframe_poses),
        "diagnosis": diagnosis_against_truth(out, truth),
        "wrong_loops": [c for c in checked if c["wrong"]],
        "false_loops_apart": sum(c["false"] for c in checked),
        "max_loop_error_m": max((c["error_m"] for c in checked), default=None),
        "max_loop_error_deg": max((c["error_deg"] for c in checked), default=None),
        "summary_warnings": summary.get("warnings", []),
        "degenerate_share": (summary.get("degeneracy") or {}).get("degenerate_share"),
        "graph_final_error": (summary.get("graph") or {}).get("final_error"),
        "candidates": summary.get("candidates"), "verified": summary.get("verified"),
        "rejections": rejection_reasons(out),
        "stderr_tail": (Path(result["cwd"]) / "stderr.txt").read_text(errors="replace").strip().splitlines()[-5:],
    }


def evaluate_bag(bag: peers.Bag, records: dict[str, dict]) -> dict:
    row: dict = {"bag": bag.name, "preset": bag.preset, "note": bag.note, "truth": str(bag.truth), "runs": {}}
    scenario = bag.path.parent / "scenario.yaml"
    if bag.simulate and scenario.is_file():
        row["scenario"] = scenario.read_text()  # replays the bag (`map simulate --scenario`) if the randomizer changes
    for system, record in records.items():
        try:
            result = peers.evaluate_run(record, bag)
            if system == "loopmap" and "error" not in result:
                result |= loopmap_diagnostics(result, bag)
        except Exception as error:  # a run that wrote no usable output is a result too
            result = {**record, "error": f"{type(error).__name__}: {error}"}
        row["runs"][system] = result
    ours, icp = row["runs"].get("loopmap", {}), row["runs"].get("kiss-icp", {})
    if "evaluation" in ours:
        row["gt_length_m"] = ours["evaluation"]["gt_length_m"]
    if "evaluation" in ours and "evaluation" in icp:
        icp_ate = icp["evaluation"]["ate_rmse_m"]
        row["kiss_icp_tracks"] = icp_ate <= TRACK_SHARE * icp["evaluation"]["gt_length_m"]
        row["ate_ratio"] = ours["evaluation"]["ate_rmse_m"] / icp_ate
        row["throughput_ratio"] = ours["scans_per_s"] / icp["scans_per_s"]
    if "odometry_evaluation" in ours:
        row["optimized_over_odometry"] = ours["evaluation"]["ate_rmse_m"] / ours["odometry_evaluation"]["ate_rmse_m"]
    return row


def targets(rows: list[dict]) -> list[dict]:
    """Issue 22's targets over the rows: name, value shown, pass."""
    tracked = [r for r in rows if r.get("kiss_icp_tracks") and "ate_ratio" in r]
    ratios = [r["ate_ratio"] for r in tracked]
    built = [r for r in rows if "evaluation" in r["runs"].get("loopmap", {})]
    failed = [r["bag"] for r in rows if r not in built]
    false = sum(r["runs"]["loopmap"]["false_loops_apart"] for r in built)
    wrong = sum(len(r["runs"]["loopmap"]["wrong_loops"]) for r in built)
    worse = [r for r in built if r.get("optimized_over_odometry", 0) > ODOMETRY_SLACK]
    throughput = [r["throughput_ratio"] for r in rows if "throughput_ratio" in r]
    lost_by_all = [r["bag"] for r in rows if r.get("kiss_icp_tracks") is False
                   and r["runs"]["loopmap"].get("evaluation", {}).get("ate_rmse_m", np.inf) > TRACK_SHARE * r.get("gt_length_m", 0)]
    out = [
        {"target": f"worst ATE ratio loopmap / KISS-ICP <= {WORST_RATIO_MAX} ({len(tracked)} bags where KISS-ICP keeps track)",
         "value": f"{max(ratios):.2f} ({max(tracked, key=lambda r: r['ate_ratio'])['bag']})" if ratios else "–",
         "pass": bool(ratios) and max(ratios) <= WORST_RATIO_MAX},
        {"target": f"median ATE ratio <= {MEDIAN_RATIO_MAX}", "value": f"{np.median(ratios):.2f}" if ratios else "–",
         "pass": bool(ratios) and float(np.median(ratios)) <= MEDIAN_RATIO_MAX},
        {"target": "no false loop (places > 3 m apart in truth)", "value": str(false), "pass": false == 0 and not failed},
        {"target": "no wrong loop (> 0.5 m or 2 deg off the truth)", "value": str(wrong), "pass": wrong == 0 and not failed},
        {"target": f"optimized ATE <= {ODOMETRY_SLACK:.2f} x odometry ATE on every bag",
         "value": ", ".join(f"{r['bag']} {r['optimized_over_odometry']:.2f}" for r in worse) or "all",
         "pass": not worse and not failed},
        {"target": f"median throughput loopmap / KISS-ICP >= {THROUGHPUT_MIN}",
         "value": f"{np.median(throughput):.2f}" if throughput else "–",
         "pass": bool(throughput) and float(np.median(throughput)) >= THROUGHPUT_MIN},
    ]
    if failed:
        out.append({"target": "every loopmap build finishes", "value": ", ".join(failed), "pass": False})
    if lost_by_all:
        # Issue 22 section 5: where every method loses track loopmap must say so; shown, not judged here.
        out.append({"target": "bags every method loses (loopmap must warn; see its stderr in corpus.json)",
                    "value": ", ".join(lost_by_all), "pass": None})
    return out


# --- tables and plot ------------------------------------------------------------------------

def _f(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def bag_table(rows: list[dict]) -> str:
    lines = [
        "| bag | site → preset | scans | path m | KISS-ICP ATE m | keeps track | loopmap odometry ATE m | loopmap optimized ATE m | "
        "ratio opt. / KISS-ICP | opt. / odom. | RPE 10 m % odom. → opt. | loops acc. / false / wrong (max error m, deg) | "
        "KISS-SLAM ATE m (loops acc. / false) | scans/s loopmap / KISS-ICP | peak RSS MiB loopmap / KISS-ICP |",
        "|" + "---|" * 15,
    ]
    for r in rows:
        ours, icp, slam = (r["runs"].get(s, {}) for s in ("loopmap", "kiss-icp", "kiss-slam"))
        if "evaluation" not in ours:
            lines.append(f"| {r['bag']} | {r['note']} → {r['preset']} | loopmap failed: {str(ours.get('error', 'not run'))[:100]} |" + " |" * 12)
            continue
        odom = ours["odometry_evaluation"]
        loops = (f"{len(ours['loop_checks'])} / {ours['false_loops_apart']} / {len(ours['wrong_loops'])}"
                 f" ({_f(ours['max_loop_error_m'], 2)}, {_f(ours['max_loop_error_deg'], 1)})")
        slam_cell = "skipped" if not slam else (
            f"{_f(slam['evaluation']['ate_rmse_m'], 3)} ({slam['loops']['accepted']} / {slam['loops']['false']})"
            if "evaluation" in slam else "failed")
        icp_ok = "evaluation" in icp
        lines.append(
            f"| {r['bag']} | {r['note']} → {r['preset']} | {ours['scans']} | {_f(r.get('gt_length_m'), 0)} | "
            f"{_f(icp['evaluation']['ate_rmse_m'], 3) if icp_ok else 'failed'} | "
            f"{'yes' if r.get('kiss_icp_tracks') else 'no' if icp_ok else '–'} | {_f(odom['ate_rmse_m'], 3)} | "
            f"{_f(ours['evaluation']['ate_rmse_m'], 3)} | {_f(r.get('ate_ratio'), 2)} | {_f(r.get('optimized_over_odometry'), 2)} | "
            f"{_f(peers.rpe_10m({'evaluation': odom})[0], 2)} → {_f(peers.rpe_10m(ours)[0], 2)} | {loops} | {slam_cell} | "
            f"{_f(ours['scans_per_s'], 1)} / {_f(icp.get('scans_per_s'), 1)} | "
            f"{_f(ours['peak_rss_mib'], 0)} / {_f(icp.get('peak_rss_mib'), 0)} |"
        )
    return "\n".join(lines)


def diagnostics_table(rows: list[dict]) -> str:
    """Where the loops went, and how well the odometry was constrained, per bag."""
    lines = ["| bag | keyframes | candidates | verified (ICP) | accepted | commonest rejections | degenerate scans | graph final error |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ours = r["runs"].get("loopmap", {})
        if "loop_checks" not in ours:
            continue
        reasons = "; ".join(f"{reason} ×{count}" for reason, count in ours["rejections"]) or "–"
        share = ours.get("degenerate_share")
        lines.append(
            f"| {r['bag']} | {ours.get('loopmap_summary', {}).get('keyframes', '–')} | {ours['candidates']} | {ours['verified']} | "
            f"{len(ours['loop_checks'])} | {reasons} | {'–' if share is None else f'{100 * share:.0f} %'} | "
            f"{_f(ours.get('graph_final_error'), 3)} |"
        )
    return "\n".join(lines)


def diagnosis_table(rows: list[dict]) -> str:
    """The self-diagnosis against the truth, pooled over the bags: how many of the scans it
    calls unreliable (or weakly constrained) are wrong, and how many wrong scans it names."""
    counts = [r["runs"]["loopmap"]["diagnosis"] for r in rows if "diagnosis" in r["runs"].get("loopmap", {})]
    if not counts:
        return "No build to judge."

    def total(key: str) -> int:
        return sum(c[key] for c in counts)

    def share(part: int, whole: int) -> str:
        return f"{part / whole:.2f}" if whole else "–"

    keys = [f"{seconds:g}s" for seconds, _ in DIAGNOSIS_WINDOWS]
    windows = " / ".join(f"{seconds:g} s > {metres:g} m" for seconds, metres in DIAGNOSIS_WINDOWS)
    lines = [f"| spans | scans in them | precision ({windows}) | recall ({windows}) | bags with ≥ 90 % of their scans in them |",
             "|---|---|---|---|---|"]
    for label, flagged, caught in (("unreliable", "unreliable", "caught"), ("weakly constrained", "weak", "weak_caught")):
        most = [r["bag"] for r in rows if "diagnosis" in r["runs"].get("loopmap", {})
                and r["runs"]["loopmap"]["diagnosis"][flagged] >= 0.9 * r["runs"]["loopmap"]["diagnosis"]["scans"]]
        lines.append(
            f"| {label} | {total(flagged)} of {total('scans')} | "
            f"{' / '.join(share(total(f'{caught}_{k}'), total(flagged)) for k in keys)} | "
            f"{' / '.join(share(total(f'{caught}_{k}'), total(f'wrong_{k}')) for k in keys)} | "
            f"{len(most)}{': ' + ', '.join(most) if most and len(most) <= 8 else ''} |"
        )
    lines.append(f"| either | – | – | {' / '.join(share(total(f'either_caught_{k}'), total(f'wrong_{k}')) for k in keys)} | – |")
    left_out = [c for r in rows for c in r["runs"].get("loopmap", {}).get("left_out_loops", [])]
    lines += ["", f"Verified loops left out because a place of theirs was made on unreliable odometry: "
              f"{len(left_out)}, {sum(c['wrong'] for c in left_out)} of them wrong against the truth"
              + (" (" + ", ".join(sorted({r['bag'] for r in rows for _ in r['runs'].get('loopmap', {}).get('left_out_loops', [])})) + ")"
                 if left_out else "") + "."]
    return "\n".join(lines)


def target_table(checks: list[dict]) -> str:
    lines = ["| target | value | pass |", "|---|---|---|"]
    for c in checks:
        lines.append(f"| {c['target']} | {c['value']} | {'–' if c['pass'] is None else '✓' if c['pass'] else '✗'} |")
    return "\n".join(lines)


def wrong_loop_table(rows: list[dict], key: str = "wrong_loops") -> str:
    """The loops of each row's ``runs.loopmap[key]`` (the wrong accepted ones, or the
    ``left_out_loops``) against the truth and the odometry."""
    lines = ["| bag | query → match keyframe | places apart in truth m | error m | error deg | from odometry m / deg | fitness | graph weight |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for c in r["runs"].get("loopmap", {}).get(key, []):
            lines.append(f"| {r['bag']} | {c['query_id']} → {c['match_id']} | {c['separation_m']:.2f} | {c['error_m']:.2f} | "
                         f"{c['error_deg']:.1f} | {c.get('from_odometry_m', float('nan')):.3f} / "
                         f"{c.get('from_odometry_deg', float('nan')):.2f} | {c['fitness']:.3f} | {_f(c['graph_weight'], 3)} |")
    return "\n".join(lines) if len(lines) > 2 else "None."


def plot_ratios(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in rows if "ate_ratio" in r]
    figure, axes = plt.subplots(figsize=(max(7.0, 0.45 * len(shown) + 2), 3.8))
    ratios = np.array([r["ate_ratio"] for r in shown])
    tracked = np.array([bool(r["kiss_icp_tracks"]) for r in shown])
    x = np.arange(len(shown))
    # A stem from 1.0 to each ratio: below the red line loopmap is the more accurate.
    axes.vlines(x, np.minimum(ratios, 1.0), np.maximum(ratios, 1.0), color="0.8", lw=2)
    axes.scatter(x[tracked], ratios[tracked], color="tab:blue", zorder=3, label="KISS-ICP keeps track")
    axes.scatter(x[~tracked], ratios[~tracked], color="tab:gray", marker="x", zorder=3, label="KISS-ICP lost track")
    if len(ratios):
        axes.set_ylim(min(ratios.min(), 0.5) / 2, max(ratios.max(), 1.0) * 2)
    axes.axhline(1.0, color="tab:red", lw=1, label="1.0: worst allowed")
    axes.axhline(0.5, color="tab:green", lw=1, ls="--", label="0.5: median target")
    axes.set_yscale("log")
    axes.set_xticks(range(len(shown)), [r["bag"] for r in shown], rotation=60, ha="right", fontsize=8)
    axes.set_ylabel("optimized ATE, loopmap / KISS-ICP")
    axes.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=4, frameon=False)
    figure.subplots_adjust(left=0.12, right=0.98, top=0.88, bottom=0.25)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def commit_of_tree(checkout: Path) -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=checkout, capture_output=True, text=True).stdout.strip()

    dirty = git("status", "--porcelain", "--", "slam", "descriptors", "pipelines", "configs")
    return git("rev-parse", "--short", "HEAD") + (" (with uncommitted changes in the code)" if dirty else "")


def docs_section(rows: list[dict], checks: list[dict], header: dict, plot: Path | None, docs: Path) -> str:
    ran = ", ".join(r["bag"] for r in rows)
    text = [
        f"Generated by `{header['command']}` on {header['finished']} UTC, commit {header['commit']}, "
        f"load average {header['load_at_start'][0]:.1f} at the start and {header['load_at_end'][0]:.1f} at the end "
        f"(2 cores; KISS-SLAM {header['kiss_slam']}).",
        "",
        f"Bags ({len(rows)}): {ran}.",
        "",
        target_table(checks),
        "",
        bag_table(rows),
        "",
        "Self-diagnosis against the truth ([loops.md](loops.md#self-diagnosis-slamhealthpy)): per scan, the "
        "odometry is *wrong* when its relative pose over the last second (or 5 s) misses the truth's by more "
        "than 0.1 m (0.2 m); precision is the share of the scans in a kind of span that are wrong, recall the "
        "share of the wrong scans in it.",
        "",
        diagnosis_table(rows),
        "",
        "Per bag: loop candidates, rejections and odometry health, and every wrong loop, in "
        "[corpus.md](corpus.md) (written by the same command).",
    ]
    if plot is not None:
        # Linked from the page that shows it, wherever the checkout measured is.
        relative = os.path.relpath(plot.resolve(), docs.resolve().parent)
        text += ["", f"![loopmap / KISS-ICP ATE per bag]({Path(relative).as_posix()})"]
    return "\n".join(text)


def details_page(rows: list[dict], header: dict) -> str:
    """docs/corpus.md: what docs/benchmarks.md's corpus table leaves out, per bag."""
    wrong = [c for r in rows for c in r["runs"].get("loopmap", {}).get("wrong_loops", [])]
    repeating = sum(1 for c in wrong if c.get("from_odometry_m", 1e9) < 0.15 and c.get("from_odometry_deg", 1e9) < 2.0)
    left_out = [c for r in rows for c in r["runs"].get("loopmap", {}).get("left_out_loops", [])]
    return "\n".join([
        "# Randomized corpus: per-bag details",
        "",
        f"Written by `{header['command']}` on {header['finished']} UTC, commit {header['commit']}, with the "
        "table in [benchmarks.md](benchmarks.md#randomized-corpus-bench_corpuspy).",
        "",
        "## Loop candidates and odometry health (loopmap)",
        "",
        diagnostics_table(rows),
        "",
        "## Wrong loops",
        "",
        "Accepted loops whose measured relative pose misses the truth's by more than 0.5 m or 2°. "
        "*From odometry*: how far the measurement is from the odometry's own relative pose of the "
        "two keyframes"
        + (f"; {repeating} of {len(wrong)} are within 0.15 m and 2° of it, i.e. they repeat the odometry "
           "(and its error) rather than contradict it." if wrong else "."),
        "",
        wrong_loop_table(rows),
        "",
        "## Loops left out by the self-diagnosis",
        "",
        "Verified loops a place of which holds scans of an unreliable odometry span "
        f"(`slam.health.reject_unsound_loops`, docs/loops.md): {len(left_out)}, "
        f"{sum(c['wrong'] for c in left_out)} of them wrong against the truth.",
        "",
        wrong_loop_table(rows, "left_out_loops"),
        "",
    ])


def write_docs(path: Path, section: str) -> None:
    text = path.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{path} has no {BEGIN} ... {END} markers")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{BEGIN}\n{section}\n{END}{tail}")


# --- main -----------------------------------------------------------------------------------

def selected_bags(args: argparse.Namespace) -> list[peers.Bag]:
    if args.fresh:
        fresh_seed = args.fresh_seed if args.fresh_seed is not None else time.time_ns() % 2**32
        seeds = [int(s) for s in np.random.default_rng(fresh_seed).choice(9_000_000, args.fresh, replace=False) + 1_000_000]
        print(f"fresh seeds from --fresh-seed {fresh_seed}: {','.join(map(str, seeds))} "
              f"(replay with --seeds {','.join(map(str, seeds))})", flush=True)
    elif args.seeds:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    else:
        seeds = FIXED_SEEDS
    bags = [randomized_bag(seed, args.work) for seed in seeds] + ([] if args.no_real else real_bags())
    if args.bags:
        wanted = [n for n in args.bags.split(",") if n]
        by_name = {b.name: b for b in bags} | {f"seed{s}": randomized_bag(int(s[4:]), args.work) for s in wanted if s.startswith("seed")}
        unknown = [n for n in wanted if n not in by_name]
        if unknown:
            raise SystemExit(f"unknown bags {unknown}: seedNNNN or one of {', '.join(b.name for b in real_bags())}")
        bags = [by_name[n] for n in wanted]
    return bags[: args.limit] if args.limit else bags


def kiss_slam_venv(args: argparse.Namespace) -> tuple[Path | None, str]:
    if args.no_kiss_slam:
        return None, "not run (--no-kiss-slam)"
    try:
        versions = peers.ensure_peers_venv(args.venv)
    except (subprocess.CalledProcessError, SystemExit, OSError) as error:
        print(f"note: KISS-SLAM skipped, its venv {args.venv} could not be made: {error}", flush=True)
        return None, f"skipped: its venv could not be made ({error})"
    return args.venv, "kiss-slam " + versions.get("kiss-slam", "?")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/tmp/loopmap-corpus"), help="bags, runs and corpus.json")
    parser.add_argument("--bags", default="", help="comma list of bag names (seedNNNN, real folder names)")
    parser.add_argument("--limit", type=int, default=0, help="only the first K bags of the selection")
    parser.add_argument("--seeds", default="", help="comma list of scenario seeds instead of the fixed ones")
    parser.add_argument("--fresh", type=int, default=0, help="N new seeds instead of the fixed ones")
    parser.add_argument("--fresh-seed", type=int, default=None, help="seed for --fresh's draw (default: the clock)")
    parser.add_argument("--no-real", action="store_true", help="leave out the real bags")
    parser.add_argument("--no-kiss-slam", action="store_true", help="skip the KISS-SLAM leg")
    parser.add_argument("--venv", type=Path, default=peers.PEERS_VENV, help="KISS-SLAM's virtualenv (made if missing)")
    parser.add_argument("--resume", action="store_true", help="reuse finished runs found in WORK/runs")
    parser.add_argument("--checkout", type=Path, default=ROOT,
                        help="the loopmap source tree whose `map build` is measured (e.g. a git worktree of another commit)")
    parser.add_argument("--docs", default=str(DOCS), help="markdown file whose bench_corpus section is rewritten ('' for none)")
    parser.add_argument("--details", default=str(ROOT / "docs" / "corpus.md"),
                        help="markdown page of per-bag diagnostics and wrong loops ('' for none)")
    parser.add_argument("--plot", default=str(PLOT), help="the ATE-ratio plot ('' for none)")
    args = parser.parse_args()

    bags = selected_bags(args)
    time_tool = peers.ensure_time_tool()
    map_cli = Path(sys.prefix) / "bin" / "map"
    project_venv = Path(sys.prefix)
    slam_venv, slam_note = kiss_slam_venv(args)
    systems = ["loopmap", "kiss-icp"] + (["kiss-slam"] if slam_venv else [])
    header = {
        "command": "benchmarks/bench_corpus.py " + " ".join(sys.argv[1:]), "commit": commit_of_tree(args.checkout),
        "machine": peers.machine(), "load_at_start": peers.load_average(), "kiss_slam": slam_note,
        "project": peers.project_versions(), "track_share": TRACK_SHARE,
    }
    rows = []
    for bag in bags:
        try:
            prepare(bag, map_cli)
        except subprocess.CalledProcessError as error:
            # A scenario the simulator cannot make is the simulator's bug, not a bag: named
            # here and in corpus.json, and the corpus goes on.
            print(f"[{bag.name}] not simulated: {error}", flush=True)
            header.setdefault("not_simulated", []).append(bag.name)
            continue
        records = {}
        for system in systems:
            run_dir = args.work / "runs" / bag.name / system
            previous = run_dir / "run.json"
            if args.resume and previous.is_file() and json.loads(previous.read_text())["rc"] == 0:
                records[system] = json.loads(previous.read_text())
                continue
            print(f"[{bag.name}] {system} ({bag.preset if system == 'loopmap' else 'defaults'}) ...", flush=True)
            venv = slam_venv if system == "kiss-slam" else project_venv
            # loopmap of the measured checkout, wherever the venv's editable install points.
            extra_env = {"PYTHONPATH": str(args.checkout.resolve())} if system == "loopmap" else None
            records[system] = peers.run_system(
                system, bag, run_dir, map_cli, venv, time_tool, peers.SHORT_SPLITTING_M, extra_env=extra_env,
            )
        row = evaluate_bag(bag, records)
        rows.append(row)
        ours = row["runs"]["loopmap"]
        print(
            f"[{bag.name}] loopmap odometry {ours.get('odometry_evaluation', {}).get('ate_rmse_m')} m, optimized "
            f"{ours.get('evaluation', {}).get('ate_rmse_m')} m, loops {len(ours.get('loop_checks', []))} "
            f"({len(ours.get('wrong_loops', []))} wrong, {ours.get('false_loops_apart')} false); KISS-ICP "
            f"{row['runs']['kiss-icp'].get('evaluation', {}).get('ate_rmse_m')} m; ratio {_f(row.get('ate_ratio'), 2)}"
            + (f"; error: {ours['error']}" if "error" in ours else ""),
            flush=True,
        )
    checks = targets(rows)
    header["load_at_end"] = peers.load_average()
    header["finished"] = time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "corpus.json").write_text(json.dumps({**header, "targets": checks, "bags": rows}, indent=2, default=str))
    print(target_table(checks))
    print(bag_table(rows))
    print(diagnostics_table(rows))
    print(wrong_loop_table(rows))
    plot = Path(args.plot) if args.plot else None
    if plot is not None:
        plot_ratios(rows, plot)
    if args.docs:
        write_docs(Path(args.docs), docs_section(rows, checks, header, plot, Path(args.docs)))
        print(f"rewrote the corpus section of {args.docs}")
    if args.details:
        Path(args.details).write_text(details_page(rows, header))
        print(f"wrote {args.details}")
    print(f"wrote {args.work / 'corpus.json'}")


if __name__ == "__main__":
    main()
