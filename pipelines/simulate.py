"""``map simulate``: write a simulated LiDAR session (bag + ground truth + world description).

Output folder ``OUT``::

    OUT/bag/               rosbag2 (mcap): sensor_msgs/msg/PointCloud2 on ``topic`` (x y z
                           intensity ring time), nav_msgs/msg/Odometry ground truth on ``gt_topic``
    OUT/ground_truth.tum   sensor pose at every header stamp, map frame = first scan's sensor frame
    OUT/world.json         every parameter, the seed, and the world-frame pose of the first scan
    OUT/scenario.yaml      the scenario, every default spelt out: ``map simulate --scenario`` replays it

Everything is written into a hidden temporary folder next to ``OUT`` and renamed into place at
the end, so an interrupted run never leaves a half-written session behind.  The heavy modules
(Open3D, rosbags) are imported only when a simulation runs.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from slam.errors import LoopmapError

BAG_DIR = "bag"
GROUND_TRUTH_FILE = "ground_truth.tum"
WORLD_FILE = "world.json"
SCENARIO_FILE = "scenario.yaml"


def simulation_options(world: str) -> dict[str, dict[str, Any]]:
    """Layout, vehicle, sensor, motion, GNSS and route options ``run_simulate(**options)`` accepts for ``world``.

    ``{name: {"default": ..., "description": ..., "group": "layout" | "vehicle" | "sensor" |
    "motion" | "gnss" | "route"}}``: every scenario key below the top level, with its meaning.
    """
    from slam.simulator.scenario import SensorSetup
    from slam.simulator.session import SimulationConfig
    from slam.simulator.trajectory import MotionOptions, VehicleConfig
    from slam.simulator.world import layout_model

    options: dict[str, dict[str, Any]] = {}
    for name, info in layout_model(world).model_fields.items():
        options[name] = {"default": info.default, "description": info.description, "group": "layout"}
    vehicle = VehicleConfig.default_for(world)
    for name, info in VehicleConfig.model_fields.items():
        options[name] = {"default": getattr(vehicle, name), "description": info.description, "group": "vehicle"}
    for group, model in (("sensor", SensorSetup), ("motion", MotionOptions)):
        for name, info in model.model_fields.items():
            options[name] = {"default": info.default, "description": info.description, "group": group}
    from slam.simulator.gnss import GnssOptions

    for name, info in GnssOptions.model_fields.items():  # --gnss, --gnss-rate-hz 1, ...
        options["gnss" if name == "enabled" else f"gnss_{name}"] = {
            "default": info.default, "description": info.description, "group": "gnss"}
    config = SimulationConfig(world=world)
    options["opposite_cruise"] = {
        "default": config.resolved_opposite_cruise, "group": "route",
        "description": "drive the last cruise (orchard) / lap (indoor) the other way round"}
    options["cruise_offset"] = {
        "default": config.resolved_cruise_offset, "group": "route",
        "description": "sideways offset step between successive cruises / laps (m)"}
    return options


def _check_output(out: Path, force: bool) -> None:
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise LoopmapError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise LoopmapError(f"output folder {out} is not empty (pass --force to replace it)")


def _with_progress(scans: Iterable[Any], total: int, enabled: bool) -> Iterator[Any]:
    from pipelines.progress import progress_bar

    with progress_bar("simulating", total, enabled) as bar:
        for scan in scans:
            yield scan
            bar.advance()


def scenario_for(world: str | None = None, *, scenario: Any = None, randomize: int | None = None,
                 **options: Any) -> Any:
    """The :class:`~slam.simulator.scenario.Scenario` of a request: a world with options, a scenario
    (model or YAML path), or a randomized one; ``options`` override the scenario's values."""
    from slam.simulator.scenario import Scenario, load_scenario, random_scenario

    given = [name for name, value in (("a world", world), ("--scenario", scenario), ("--randomize", randomize))
             if value is not None]
    if len(given) > 1:
        raise LoopmapError(f"give one of a world, --scenario FILE or --randomize SEED (got {' and '.join(given)})")
    options = {key: value for key, value in options.items() if value is not None}
    if scenario is not None:
        base = scenario if isinstance(scenario, Scenario) else load_scenario(Path(scenario))
    elif randomize is not None:
        base = random_scenario(int(randomize))
    elif world is not None:
        return Scenario.from_options(world, **options)
    else:
        raise LoopmapError("give a world (orchard, vineyard, indoor), --scenario FILE or --randomize SEED")
    return base.with_options(**options) if options else base


def run_simulate(
    world: str | None = None,
    out: Path | None = None,
    *,
    scenario: Any = None,
    topic: str = "/points",
    gt_topic: str | None = "/ground_truth",
    force: bool = False,
    progress: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Simulate a session and write ``out/{bag,ground_truth.tum,world.json,scenario.yaml}``.

    The session is ``scenario`` (a :class:`~slam.simulator.scenario.Scenario`, or the path of a
    scenario YAML) or ``world`` ("orchard" | "vineyard" | "indoor") with keyword ``options``: season, seed,
    sensor, scans, cruises, reverse, route_offset, the world's layout options (orchard: rows,
    row_length, row_spacing, ...; indoor: ring_length, corridor_width, ...), vehicle options
    (max_speed, mount_height, ...), sensor options (rate_hz, range_noise, ...) and route options
    (opposite_cruise, cruise_offset); see :func:`simulation_options`.  With a scenario, options
    override its values.  Same scenario -> byte-identical bag and ground truth.
    Returns a summary: scans, duration_s, path_length_m, points, paths, elapsed time.
    """
    from slam.simulator.session import Simulation

    started = time.perf_counter()
    if out is None:
        raise LoopmapError("run_simulate needs an output folder (out=...)")
    out = Path(out)
    if not topic.startswith("/"):
        raise LoopmapError(f"topic {topic!r} must start with '/'")
    if gt_topic is not None and (not gt_topic.startswith("/") or gt_topic == topic):
        raise LoopmapError(f"ground-truth topic {gt_topic!r} must start with '/' and differ from {topic!r}")
    config = scenario_for(world, scenario=scenario, **options).resolved()
    _check_output(out, force)
    simulation = Simulation(config)
    stamps_ns, poses = simulation.ground_truth()

    from slam.io.writer import write_bag
    from slam.trajectory import write_tum

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    staging.chmod(0o777 & ~umask)  # mkdtemp makes it private; the result is an ordinary folder
    points = 0

    def counted(stream: Iterable[Any]) -> Iterator[Any]:
        nonlocal points
        for scan in stream:
            points += len(scan.points)
            yield scan

    try:
        odometry = list(zip(stamps_ns.tolist(), poses)) if gt_topic else None
        gnss, extra = _gnss_messages(simulation)
        write_bag(
            staging / BAG_DIR,
            _with_progress(counted(simulation.scans()), simulation.n_scans, progress),
            storage="mcap",
            topic=topic,
            frame_id="lidar",
            odometry=odometry,
            odometry_topic=gt_topic or "/ground_truth",
            extra=extra,
        )
        write_tum(staging / GROUND_TRUTH_FILE, stamps_ns, poses)
        topics = {"points": topic, "ground_truth": gt_topic}
        if gnss is not None:
            topics["gnss"] = config.gnss.topic
        metadata = simulation.metadata(topics=topics)
        if gnss is not None:
            metadata["gnss"] = _gnss_metadata(config.gnss, gnss)
        (staging / WORLD_FILE).write_text(json.dumps(metadata, indent=2) + "\n")
        config.write(staging / SCENARIO_FILE)
        _replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    elapsed = time.perf_counter() - started
    summary = {
        "out": str(out),
        "world": config.world,
        "season": config.season if config.world != "indoor" else None,
        "sensor": config.sensor,
        "scans": simulation.n_scans,
        "duration_s": round(simulation.duration, 3),
        "path_length_m": round(simulation.driven_length(), 3),
        "points": points,
        "bag": str(out / BAG_DIR),
        "ground_truth": str(out / GROUND_TRUTH_FILE),
        "world_json": str(out / WORLD_FILE),
        "scenario": str(out / SCENARIO_FILE),
        "elapsed_s": round(elapsed, 3),
        "scans_per_s": round(simulation.n_scans / elapsed, 2) if elapsed > 0 else None,
    }
    return summary


def _gnss_messages(simulation: Any) -> tuple[Any, list]:
    """The scenario's simulated fixes and their NavSatFix messages for ``write_bag`` (none
    when its ``gnss`` section is off)."""
    options = simulation.config.gnss
    if not options.enabled:
        return None, []
    from slam.simulator.gnss import encode_navsatfix, simulate_gnss

    track = simulate_gnss(simulation, options)
    messages = [
        (int(stamp), lambda typestore, seq, s=int(stamp), g=track.geodetic[k], c=track.covariance[k],
         fixed=bool(track.state[k] != 2): encode_navsatfix(typestore, s, g, c, fixed, seq=seq))
        for k, stamp in enumerate(track.stamps_ns)
    ]
    return track, [(options.topic, "sensor_msgs/msg/NavSatFix", messages)]


def _gnss_metadata(options: Any, track: Any) -> dict[str, Any]:
    """world.json's ``gnss``: the WGS84 origin of the world frame and what the receiver did."""
    from slam.geodesy import EnuFrame

    frame = EnuFrame(*options.origin)
    return {
        "origin": frame.to_json(),
        "world_frame": "local ENU at the origin: x east, y north, z up",
        "utm_epsg": frame.utm_epsg,
        "topic": options.topic,
        "rate_hz": options.rate_hz,
        "lever_arm_m": list(options.lever_arm),
        "messages": len(track.stamps_ns),
        "epochs": track.counts(),
        "multipath_stamps_ns": [int(s) for s in track.stamps_ns[track.multipath]],
    }


def _replace(staging: Path, out: Path) -> None:
    """Move the finished ``staging`` folder to ``out``, replacing an empty or forced ``out``."""
    if out.exists():
        retired = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        retired.rmdir()
        out.rename(retired)
        try:
            staging.rename(out)
        except BaseException:
            retired.rename(out)
            raise
        shutil.rmtree(retired, ignore_errors=True)
    else:
        staging.rename(out)


def parse_option_flags(args: list[str]) -> dict[str, Any]:
    """``--key value`` / ``--key=value`` / ``--flag`` / ``--no-flag`` -> {key: value} (values as text).

    Any scenario key (layout, vehicle, sensor and route options, docs/simulator.md) can be given
    this way; the scenario model validates and converts the values.
    """
    options: dict[str, Any] = {}
    i = 0
    while i < len(args):
        token = args[i]
        if not token.startswith("--") or len(token) == 2:
            raise LoopmapError(f"unexpected argument {token!r}; scenario options look like --row-length 30")
        name, value = token[2:], None
        if "=" in name:
            name, value = name.split("=", 1)
        elif i + 1 < len(args) and not args[i + 1].startswith("--"):
            value = args[i + 1]
            i += 1
        key = name.replace("-", "_")
        if value is None:
            value = not key.startswith("no_")
            key = key.removeprefix("no_")
        if key in options:
            raise LoopmapError(f"option --{name} given twice")
        options[key] = value
        i += 1
    return options


def simulate_command(world: str | None, out: Path, *, randomize: int | None, scenario: Path | None,
                     extra_args: list[str], topic: str, gt_topic: str | None, force: bool, progress: bool,
                     **options: Any) -> dict[str, Any]:
    """`map simulate`: a world with options, ``--scenario FILE`` or ``--randomize SEED`` -> ``out``."""
    merged = {**{k: v for k, v in options.items() if v is not None}, **parse_option_flags(extra_args)}
    chosen = scenario_for(world, scenario=scenario, randomize=randomize, **merged)
    return run_simulate(out=out, scenario=chosen, topic=topic, gt_topic=gt_topic, force=force, progress=progress)
