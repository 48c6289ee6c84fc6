"""The `map` command line: the only module that knows about flags.

Heavy modules (open3d, gtsam, kiss-icp, torch) are imported inside the commands so that
``map --help`` answers at once.
"""

from __future__ import annotations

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


@contextmanager
def _user_errors():
    """One line on stderr and exit 2 for problems with the user's input, no traceback."""
    from slam.errors import LoopmapError

    try:
        yield
    except LoopmapError as exc:
        typer.echo(f"error: {exc}", err=True)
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
    recognizer: Optional[str] = typer.Option(None, help="place recognizer (see `map recognizers`)"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground-truth TUM trajectory: adds ATE and false-loop counts"),
    force: bool = typer.Option(False, "--force", help="replace a non-empty output folder"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar or summary"),
) -> None:
    """Build a corrected map from a LiDAR bag: odometry, loop closure, pose graph."""
    with _user_errors():
        from pipelines.build import BuildPipeline, default_output_dir

        overrides: dict = {}
        if topic:
            overrides["input"] = {"topic": topic}
        if recognizer:
            overrides["recognizer"] = {"name": recognizer}
        resolved = _config(config, overrides)
        out_dir = out or default_output_dir(path)
        summary = BuildPipeline(path, resolved, out_dir, ground_truth=gt, force=force, progress=not quiet).run()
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


@app.command()
def simulate(
    world: World = typer.Argument(..., help="orchard or indoor"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder (bag/, ground_truth.tum, world.json)"),
    season: str = typer.Option("summer", help="orchard canopy: spring, summer or autumn"),
    seed: int = typer.Option(7, help="layout and noise seed"),
    sensor: str = typer.Option("vlp16", help="vlp16, hdl32 or os1-64"),
    scans: Optional[int] = typer.Option(None, help="stop after this many scans"),
    cruises: int = typer.Option(2, help="orchard: passes over the block; indoor: laps"),
    reverse: bool = typer.Option(False, "--reverse", help="drive the route backwards"),
    route_offset: tuple[float, float] = typer.Option((0.0, 0.0), help="shift the route by DX DY metres"),
    rows: Optional[int] = typer.Option(None, help="orchard: number of tree rows"),
    row_length: Optional[float] = typer.Option(None, help="orchard: row length (m)"),
    row_spacing: Optional[float] = typer.Option(None, help="orchard: distance between rows (m)"),
    tree_spacing: Optional[float] = typer.Option(None, help="orchard: distance between trees (m)"),
    headland: Optional[float] = typer.Option(None, help="orchard: headland depth (m)"),
    terrain_relief: Optional[float] = typer.Option(None, help="orchard: terrain relief scale"),
    grass_density: Optional[float] = typer.Option(None, help="orchard: grass tufts per m^2"),
    ring_length: Optional[float] = typer.Option(None, help="indoor: corridor ring length (m)"),
    ring_width: Optional[float] = typer.Option(None, help="indoor: corridor ring width (m)"),
    corridor_width: Optional[float] = typer.Option(None, help="indoor: corridor width (m)"),
    max_speed: Optional[float] = typer.Option(None, help="vehicle cruise speed (m/s)"),
    mount_height: Optional[float] = typer.Option(None, help="sensor height above ground (m)"),
    opposite_cruise: Optional[bool] = typer.Option(
        None, "--opposite-cruise/--no-opposite-cruise", help="drive the last cruise/lap the other way"
    ),
    cruise_offset: Optional[float] = typer.Option(None, help="lateral offset between cruises (m)"),
    topic: str = typer.Option("/points", help="PointCloud2 topic"),
    gt_topic: str = typer.Option("/ground_truth", help="nav_msgs/Odometry ground-truth topic ('' for none)"),
    force: bool = typer.Option(False, "--force", help="replace a non-empty output folder"),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Simulate a LiDAR bag with exact ground truth in an orchard or an office floor."""
    with _user_errors():
        from pipelines.simulate import run_simulate

        options = {
            "rows": rows, "row_length": row_length, "row_spacing": row_spacing,
            "tree_spacing": tree_spacing, "headland": headland, "terrain_relief": terrain_relief,
            "grass_density": grass_density, "ring_length": ring_length, "ring_width": ring_width,
            "corridor_width": corridor_width, "max_speed": max_speed, "mount_height": mount_height,
            "opposite_cruise": opposite_cruise, "cruise_offset": cruise_offset,
        }
        layout = {key: value for key, value in options.items() if value is not None}
        summary = run_simulate(
            world.value, out, season=season, seed=seed, sensor=sensor, scans=scans, cruises=cruises,
            reverse=reverse, route_offset=route_offset, topic=topic, gt_topic=gt_topic or None,
            force=force, progress=not quiet, **layout,
        )
        if not quiet:
            typer.echo(f"simulated {summary.get('scans')} scans into {out}", err=True)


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


@app.command()
def version() -> None:
    """Print the loopmap version."""
    import slam

    typer.echo(slam.__version__)




if __name__ == "__main__":
    app()
