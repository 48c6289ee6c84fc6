"""The `map` command line: the only module that knows about flags.

Heavy modules (open3d, gtsam, kiss-icp, torch) are imported inside the commands so that
``map --help`` answers at once.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    name="map",
    help="loopmap: offline LiDAR SLAM mapping with loop closure.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _program() -> None:
    # Runs before every command, so before small_gicp, faiss, open3d or torch load OpenMP:
    # libgomp's default spin-wait would burn the other cores through the stretches of
    # single-threaded Python between OpenMP regions. It changes no result, only how the cores
    # are shared. A user's own setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@contextmanager
def _user_errors():
    """One line on stderr and exit 2 for problems with the user's input, no traceback."""
    from slam.errors import LoopmapError

    try:
        yield
    except LoopmapError as exc:
        # One line whatever the message quotes (a library's multi-line reason, a file's text).
        typer.echo(f"error: {' '.join(str(exc).split())}", err=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        typer.echo("interrupted: nothing was written", err=True)
        raise typer.Exit(130) from None


def _config(config: Optional[str], overrides: dict):
    from slam.config import load_config

    return load_config(config or "default", overrides)


@app.command()
def build(
    path: Path = typer.Argument(..., help="bag (.mcap, .db3, .bag, rosbag2 folder) or folder of .bin/.pcd/.ply scans"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="output folder (default: <input>_loopmap beside the input)"),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="preset name (default, orchard, indoor) or YAML file"),
    topic: Optional[str] = typer.Option(None, help="PointCloud2 topic, when the bag has several"),
    gnss_topic: Optional[str] = typer.Option(None, "--gnss-topic", help="NavSatFix topic, when the bag has several (docs/gnss.md)"),
    recognizer: Optional[str] = typer.Option(None, help="place recognizer (see `map recognizers`)"),
    model: Optional[Path] = typer.Option(None, "--model", help="trained weights of a learned recognizer (`map train`)"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground-truth TUM trajectory: adds ATE and false-loop counts"),
    force: bool = typer.Option(False, "--force", help="replace a non-empty output folder"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar or summary"),
    report: bool = typer.Option(True, "--report/--no-report", help="write report.html (see `map report`)"),
    start: Optional[int] = typer.Option(None, "--start", help="first scan (index in the input) to map"),
    stop: Optional[int] = typer.Option(None, "--stop", help="map the scans before this index only"),
    step: Optional[int] = typer.Option(None, "--step", help="map every STEP-th scan from --start"),
) -> None:
    """Build a corrected map from a LiDAR bag: odometry, loop closure, pose graph."""
    with _user_errors():
        from pipelines.build import BuildPipeline, default_output_dir

        overrides: dict = {}
        if topic:
            overrides["input"] = {"topic": topic}
        if gnss_topic:
            overrides["gnss"] = {"topic": gnss_topic}
        if recognizer:
            overrides["recognizer"] = {"name": recognizer}
        if model:
            overrides.setdefault("recognizer", {})["options"] = {"model": str(model.absolute())}
        resolved = _config(config, overrides)
        out_dir = out or default_output_dir(path)
        summary = BuildPipeline(
            path, resolved, out_dir, ground_truth=gt, force=force, progress=not quiet, report=report,
            scan_range=(start, stop, step),
        ).run()
        if not quiet:
            _print_build_summary(summary, out_dir)


def _print_build_summary(summary: dict, out_dir: Path) -> None:
    from rich.console import Console

    console = Console(stderr=True)
    console.print(
        f"[bold]{summary['scans']}[/] scans, {summary['keyframes']} keyframes, "
        f"{summary['travel_m']:.1f} m travelled, {summary['candidates']} loop candidates, "
        f"[bold]{summary['accepted_loops']}[/] accepted; final correction "
        f"{summary['total_correction_m']:.2f} m / {summary['total_correction_deg']:.2f} deg; "
        f"{summary['scans_per_second']:.1f} scans/s"
    )
    if "ground_truth" in summary:
        gt = summary["ground_truth"]
        console.print(
            f"ATE RMSE odometry {gt['odometry_ate_rmse_m']:.3f} m -> optimized "
            f"{gt['optimized_ate_rmse_m']:.3f} m; false loops {gt['false_loops']}"
        )
    for warning in summary.get("warnings", []):
        console.print(f"[yellow]warning:[/] {warning}")
    console.print(f"outputs in {out_dir}")


class World(str, Enum):
    orchard = "orchard"
    indoor = "indoor"


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def simulate(
    ctx: typer.Context,
    world: Optional[str] = typer.Argument(None, help="orchard, vineyard or indoor (or use --scenario / --randomize)"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder (bag/, ground_truth.tum, world.json, scenario.yaml)"),
    scenario: Optional[Path] = typer.Option(None, "--scenario", help="replay a scenario YAML (e.g. a run's scenario.yaml)"),
    randomize: Optional[int] = typer.Option(None, "--randomize", help="draw a whole scenario from this seed"),
    season: Optional[str] = typer.Option(None, help="orchard canopy: spring, summer or autumn"),
    seed: Optional[int] = typer.Option(None, help="layout and noise seed"),
    sensor: Optional[str] = typer.Option(None, help="vlp16, hdl32, os1-64 or livox"),
    scans: Optional[int] = typer.Option(None, help="stop after this many scans"),
    cruises: Optional[int] = typer.Option(None, help="orchard: passes over the block; indoor: laps"),
    reverse: Optional[bool] = typer.Option(None, "--reverse", help="drive the route backwards"),
    route_offset: Optional[tuple[float, float]] = typer.Option(None, help="shift the route by DX DY metres"),
    topic: str = typer.Option("/points", help="PointCloud2 topic"),
    gt_topic: str = typer.Option("/ground_truth", help="nav_msgs/Odometry ground-truth topic ('' for none)"),
    force: bool = typer.Option(False, "--force", help="replace a non-empty output folder"),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Simulate a LiDAR bag with exact ground truth in an orchard, a vineyard or an office floor.

    Any other scenario key is an option too, e.g. --row-length 30 --max-speed 1.6 --rate-hz 20
    (the list is in docs/simulator.md); with --scenario or --randomize they override its values.
    """
    with _user_errors():
        from pipelines.simulate import simulate_command

        summary = simulate_command(
            world, out, randomize=randomize, scenario=scenario, extra_args=list(ctx.args), topic=topic,
            gt_topic=gt_topic or None, force=force, progress=not quiet, season=season, seed=seed, sensor=sensor,
            scans=scans, cruises=cruises, reverse=reverse, route_offset=route_offset,
        )
        if not quiet:
            typer.echo(f"simulated {summary.get('scans')} scans into {out} (scenario: {summary['scenario']})", err=True)


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), "--out", "-o", help="folder for the simulated bag and the map"),
    world: World = typer.Option(World.orchard, help="orchard or indoor"),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """The built-in default: simulate a small orchard bag, then `map build` it against its ground truth."""
    with _user_errors():
        from pipelines.build import BuildPipeline
        from pipelines.simulate import run_simulate

        sim_dir, build_dir = out / "simulated", out / "build"
        run_simulate(world.value, sim_dir, force=True, progress=not quiet, **_DEMO_LAYOUT[world.value])
        preset = world.value
        summary = BuildPipeline(
            sim_dir / "bag", _config(preset, {}), build_dir,
            ground_truth=sim_dir / "ground_truth.tum", force=True, progress=not quiet,
        ).run()
        if not quiet:
            _print_build_summary(summary, build_dir)


_DEMO_LAYOUT = {
    "orchard": {"rows": 4, "row_length": 30.0, "cruises": 2},
    "indoor": {"cruises": 2},
}


@app.command("dump-config")
def dump_config(
    config: Optional[str] = typer.Argument(None, help="preset name or YAML file (default: default)"),
) -> None:
    """Print the fully resolved configuration as YAML."""
    with _user_errors():
        sys.stdout.write(_config(config, {}).to_yaml())


@app.command()
def recognizers() -> None:
    """List the registered place recognizers."""
    from descriptors import recognizer_names

    for name in recognizer_names():
        typer.echo(name)


@app.command("eval-recognition")
def eval_recognition(
    db: Path = typer.Option(..., "--db", help="database session: bag or scan folder"),
    db_poses: Path = typer.Option(..., "--db-poses", help="TUM sensor poses of the database session"),
    query: Path = typer.Option(..., "--query", help="query session (the --db bag again: same-session protocol)"),
    query_poses: Path = typer.Option(..., "--query-poses", help="TUM sensor poses of the query session"),
    recognizer: list[str] = typer.Option(
        ..., "--recognizer", "-r",
        help="NAME[:key=value,...][,label=LABEL], repeatable (e.g. mscd:variant=effective,layers_file=layers.yaml)",
    ),
    model: Optional[Path] = typer.Option(
        None, "--model", help="trained weights for the learned recognizers given without model=... (`map train`)"
    ),
    out: Path = typer.Option(..., "--out", "-o", help="output folder (recognition.json, pr_curve.png, ...)"),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="preset or YAML: how places are sampled"),
    topic: Optional[str] = typer.Option(None, help="PointCloud2 topic, when the bags have several"),
    top_k: int = typer.Option(25, "--top-k", help="candidates retrieved by faiss and re-ranked (>= 20)"),
    radius: float = typer.Option(1.5, help="a retrieval is correct within this distance (m)"),
    exclude_window: float = typer.Option(
        30.0, "--exclude-window", help="same session: ignore database places this close in time (s)"
    ),
    force: bool = typer.Option(False, "--force", help="replace a non-empty output folder"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Recall@1/5/20, precision-recall and timings of place recognizers on a pair of sessions."""
    with _user_errors():
        from rich.console import Console

        from pipelines.eval_recognition import (
            EvaluationSettings, evaluate_recognition, parse_recognizer_spec, results_table,
        )

        specs = [parse_recognizer_spec(text) for text in recognizer]
        if model:
            from pipelines.train import is_learned

            for spec in specs:
                if is_learned(spec.name):
                    spec.options.setdefault("model", str(model.absolute()))
        settings = EvaluationSettings(top_k=top_k, radius=radius, exclude_window_s=exclude_window, topic=topic)
        results, protocol = evaluate_recognition(
            db, db_poses, query, query_poses, specs, _config(config, {}), out, settings,
            force=force, progress=not quiet,
        )
        console = Console()
        if not console.is_terminal:
            console = Console(width=120)  # a pipe would wrap the names at 80 columns
        console.print(results_table(results))
        for warning in protocol["warnings"]:
            typer.echo(f"warning: {warning}", err=True)
        if not quiet:
            typer.echo(f"results in {out}", err=True)


@app.command()
def train(
    name: str = typer.Argument(
        ..., help="learned recognizer NAME[:key=value,...] (triloc-netvlad, iscat, sci-dictionary); options are "
        "hyper-parameters or training settings, e.g. triloc-netvlad:batch_size=16"
    ),
    bag: list[Path] = typer.Option(..., "--bag", help="training session (repeatable, paired with --poses in order)"),
    poses: list[Path] = typer.Option(..., "--poses", help="TUM sensor poses of the --bag at the same position"),
    out: Path = typer.Option(..., "--out", "-o", help="weights file to write (.safetensors; a .json goes beside it)"),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="passes over the training places (default: the method's)"),
    seed: int = typer.Option(0, "--seed", help="seed of the initial weights and of every sample drawn"),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="preset or YAML: how places are sampled"),
    topic: Optional[str] = typer.Option(None, help="PointCloud2 topic, when the bags have several"),
    augment: int = typer.Option(
        1, "--augment", help="augmented copies of each place (turned, a wedge hidden, moved up to 1 m aside)"
    ),
    force: bool = typer.Option(False, "--force", help="replace an existing model file"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Train a learned place recognizer on bags with poses; use it with --model FILE."""
    with _user_errors():
        from pipelines.eval_recognition import parse_recognizer_spec
        from pipelines.train import train_recognizer
        from slam.errors import InputError

        if len(bag) != len(poses):
            raise InputError(f"{len(bag)} --bag but {len(poses)} --poses: give one pose file per bag")
        spec = parse_recognizer_spec(name)
        record = train_recognizer(
            spec.name, list(zip(bag, poses)), out, _config(config, {}), epochs=epochs, seed=seed,
            options=spec.options, topic=topic, force=force, progress=not quiet, augment=augment,
        )
        losses = record.get("epoch_losses", [])
        typer.echo(
            f"{spec.name}: {record['places']} places, {len(losses)} epochs, loss "
            f"{losses[0]:.4f} -> {losses[-1]:.4f}, {record['seconds']:.0f} s; wrote {out}" if losses
            else f"{spec.name}: {record['places']} places; wrote {out}",
            err=True,
        )


@app.command("calibrate-layers")
def calibrate_layers(
    bag: Path = typer.Argument(..., help="mapped session: bag or scan folder"),
    poses: Path = typer.Option(..., "--poses", help="TUM sensor poses of the session (ground truth or mapped)"),
    out: Path = typer.Option(..., "--out", "-o", help="layers YAML to write (read by mscd's layers_file option)"),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="preset or YAML: how places are sampled"),
    recognizer: str = typer.Option(
        "mscd", "--recognizer", "-r", help="multi-layer recognizer NAME[:key=value,...] whose layers to choose"
    ),
    layers: Optional[int] = typer.Option(None, "--layers", help="number of height layers (default: the recognizer's)"),
    triplets: int = typer.Option(3000, help="(query, positive, negative) triplets drawn"),
    seed: int = typer.Option(0, help="triplet sampling seed"),
    topic: Optional[str] = typer.Option(None, help="PointCloud2 topic, when the bag has several"),
    force: bool = typer.Option(False, "--force", help="replace an existing output file"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Choose the effective height layers of MSCD / multi-layer Scan Context (SSIM of triplets)."""
    with _user_errors():
        from rich.console import Console

        from pipelines.calibrate_layers import calibrate_layers as run_calibration, selection_table

        selection, chosen_by = run_calibration(
            bag, poses, out, _config(config, {}), recognizer=recognizer, layers=layers,
            triplets=triplets, seed=seed, topic=topic, force=force, progress=not quiet,
        )
        Console().print(selection_table(selection, chosen_by))
        if not quiet:
            typer.echo(f"layers {selection.layers} written to {out}", err=True)


@app.command()
def report(
    out_dir: Path = typer.Argument(..., help="a `map build` output folder"),
    gt: Optional[Path] = typer.Option(
        None, "--gt", help="ground-truth trajectory (TUM or KITTI; default: the one the build was given)"
    ),
) -> None:
    """Write OUT_DIR/report.html: drift, loops (and errors against ground truth) of a build."""
    with _user_errors():
        from pipelines.report import write_report

        typer.echo(str(write_report(out_dir, ground_truth=gt)))


@app.command("export")
def export(
    out_dir: Path = typer.Argument(..., help="a `map build` output folder"),
    fmt: str = typer.Option(..., "--format", "-f", help="laz, las, pcd or ply"),
    tile: Optional[float] = typer.Option(None, "--tile", help="square tiles of this size (m), listed in tiles.json"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="folder to write into (default: OUT_DIR)"),
) -> None:
    """Write the map of a build as LAS/LAZ (ground classes, CRS when georeferenced), PCD or PLY (docs/export.md)."""
    with _user_errors():
        from pipelines.export import export_map

        files = export_map(out_dir, fmt.lower(), tile=tile, dest=out)
        typer.echo(str(files[0]) if len(files) == 1 else f"{len(files) - 1} tiles in {files[-1].parent}")


class Alignment(str, Enum):
    se3 = "se3"
    sim3 = "sim3"
    none = "none"


@app.command("eval-trajectory")
def eval_trajectory(
    estimate: Path = typer.Argument(..., help="estimated trajectory (TUM, or KITTI poses)"),
    ground_truth: Path = typer.Argument(..., help="reference trajectory (TUM, or KITTI poses)"),
    align: Alignment = typer.Option(Alignment.se3, "--align", help="Umeyama alignment of the estimate first"),
    tolerance: float = typer.Option(0.02, "--tolerance", help="largest stamp difference of matched poses (s)"),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of text"),
) -> None:
    """ATE and RPE (10 m / 100 m segments, KITTI style) of a trajectory against a reference."""
    with _user_errors():
        import json

        from pipelines.eval_trajectory import evaluate_files, format_evaluation

        result = evaluate_files(estimate, ground_truth, align=align.value, tolerance_s=tolerance)
        typer.echo(json.dumps(result, indent=2) if as_json else format_evaluation(result))


@app.command()
def relocalize(
    database: Path = typer.Argument(..., help="map database (map.db written by `map build`)"),
    query: Path = typer.Argument(..., help="query bag or scan folder"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="output folder (default: <query>_relocalized beside it)"),
    recognizer: Optional[str] = typer.Option(None, help="stored recognizer to search with (default: the map's)"),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="YAML whose `relocalization` section to use (the map's config does the rest)"),
    topic: Optional[str] = typer.Option(None, help="PointCloud2 topic, when the bag has several"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="query reference (TUM or `map simulate` folder): adds errors"),
    map_gt: Optional[Path] = typer.Option(None, "--map-gt", help="the map session's reference in the same frame: aligns --gt to the map"),
    force: bool = typer.Option(False, "--force", help="replace a non-empty output folder"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar or summary"),
    no_report: bool = typer.Option(False, "--no-report", help="skip report.html"),
    start: Optional[int] = typer.Option(None, "--start", help="first query scan (index in the input)"),
    stop: Optional[int] = typer.Option(None, "--stop", help="query the scans before this index only"),
    step: Optional[int] = typer.Option(None, "--step", help="query every STEP-th scan from --start"),
) -> None:
    """Localize every scan of a query bag in a saved map: global search, ICP, tracking."""
    with _user_errors():
        from pipelines.relocalize import RelocalizePipeline, default_output_dir
        from slam.config import config_overrides

        section = config_overrides(config).get("relocalization", {}) if config else None
        out_dir = out or default_output_dir(query)
        summary = RelocalizePipeline(
            database, query, out_dir, recognizer=recognizer, relocalization=section, topic=topic,
            ground_truth=gt, map_ground_truth=map_gt, force=force, progress=not quiet, report=not no_report,
            scan_range=(start, stop, step),
        ).run()
        if not quiet:
            ms = summary["ms_per_scan"]
            line = (
                f"{summary['localized_scans']}/{summary['scans']} scans localized "
                f"({100 * summary['share_localized']:.1f} %), first fix at scan {summary['first_fix_scan']}, "
                f"{summary['locks']} locks, {summary['losses']} dropped; {ms['mean']:.1f} ms per scan"
            )
            if "ground_truth" in summary:
                truth = summary["ground_truth"]
                line += (
                    f"; within 0.5 m / 2 deg: {100 * truth['share_within_0.5m_2deg']:.1f} %, "
                    f"> 2 m wrong: {truth['wrong_over_2m']}"
                )
            typer.echo(line, err=True)
            typer.echo(f"outputs in {out_dir}", err=True)


@app.command()
def merge(
    sessions: list[Path] = typer.Argument(
        ..., help="sessions: map databases (map.db) or bags to build first; the first one's frame is kept"
    ),
    out: Path = typer.Option(..., "--out", "-o", help="output folder (map.db, map.ply, trajectories/, merge.json, "
                             "report.html), or a .db file for the merged database alone"),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="config to build bags with and verify loops by (default: the first map's)"),
    recognizer: Optional[str] = typer.Option(None, help="stored recognizer to find inter-session loops with"),
    topic: Optional[str] = typer.Option(None, help="PointCloud2 topic of the bags"),
    force: bool = typer.Option(False, "--force", help="replace an existing output"),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Merge sessions into one map: verified inter-session loops, one robust pose graph."""
    with _user_errors():
        from pipelines.merge import run_merge

        resolved = _config(config, {}) if config else None
        summary = run_merge(
            sessions, out, config=resolved, recognizer=recognizer, topic=topic, force=force, progress=not quiet,
        )
        if not quiet:
            apart = f"; apart: {', '.join(summary['apart'])}" if summary["apart"] else ""
            typer.echo(
                f"merged {', '.join(summary['merged_map_sessions'])} ({summary['keyframes']} keyframes, "
                f"{summary['inter_session_loops']} inter-session loops, {summary['inter_session_inliers']} kept "
                f"by the graph){apart}; written to {out}", err=True,
            )


@app.command()
def batch(
    inputs: list[str] = typer.Argument(..., help="bags, globs, folders of bags, or text files listing them"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder every node reaches (sessions/, merged/, batch.json)"),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="preset name or YAML file for every bag"),
    address: Optional[str] = typer.Option(None, "--address", help="join a Ray cluster: auto, HOST:PORT or ray://HOST:PORT (default: a local Ray)"),
    num_cpus: Optional[int] = typer.Option(None, "--num-cpus", help="local Ray's CPUs (default: all cores)"),
    threads: int = typer.Option(1, "--threads", help="odometry threads per bag = CPUs each bag's task declares"),
    max_retries: int = typer.Option(2, "--max-retries", help="retries of a task whose worker died"),
    full_hash: bool = typer.Option(False, "--full-hash", help="key sessions by the SHA-256 of every byte of the bag (default: sampled)"),
    merge_sessions: bool = typer.Option(True, "--merge/--no-merge", help="merge the sessions into OUT/merged"),
    report: bool = typer.Option(True, "--report/--no-report", help="each session's report.html"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress display"),
) -> None:
    """Build many bags on Ray (one task each, resumable), then merge them into one map."""
    with _user_errors():
        from pipelines.batch import run_batch

        result = run_batch(
            inputs, out, _config(config, {}), address=address, num_cpus=num_cpus, threads=threads,
            max_retries=max_retries, hash_mode="full" if full_hash else "sample", report=report,
            merge=merge_sessions, progress=not quiet,
        )
        for bag in result.bags:
            if bag["status"] == "failed":
                typer.echo(f"failed: {bag['name']} ({bag['input']}): {bag.get('error', '')}", err=True)
        if not quiet:
            built = sum(b["status"] == "built" for b in result.bags)
            reused = sum(b["status"] == "reused" for b in result.bags)
            line = f"{built} built, {reused} reused, {len(result.bags) - built - reused} failed"
            if result.merge and "error" in result.merge:
                line += f"; merge failed: {result.merge['error']}"
            elif result.merge:
                line += f"; merged {', '.join(result.merge['merged_map_sessions'])}"
                if result.merge["apart"]:
                    line += f"; apart: {', '.join(result.merge['apart'])}"
            typer.echo(f"{line}; outputs in {result.out}", err=True)
    if result.exit_code:
        raise typer.Exit(result.exit_code)


db_app = typer.Typer(help="Inspect map databases (map.db).", no_args_is_help=True)
app.add_typer(db_app, name="db")


@db_app.command("info")
def db_info(
    database: Path = typer.Argument(..., help="map database file"),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of text"),
) -> None:
    """Summary of a map database, after checking its integrity and version."""
    with _user_errors():
        import json

        from slam.database import database_summary, format_summary

        summary = database_summary(database)
        typer.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))


@app.command()
def version() -> None:
    """Print the loopmap version."""
    import slam

    typer.echo(slam.__version__)


if __name__ == "__main__":
    app(prog_name="map")
