"""A simulation session: world + route + sensor -> a stream of :class:`~slam.types.Scan` and GT.

Scan ``k`` starts at route time ``k / rate``; its header stamp is ``start_stamp_ns + k * period``
and its ground-truth pose is the sensor pose at that instant.  Every scan has its own noise
stream (seeded by ``seed`` and ``k``), so scans can be produced in any order and ``--scans N``
gives exactly the first N scans of the full run.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import cached_property
from typing import Any

import numpy as np
from pydantic import ValidationError

from slam.errors import LoopmapError
from slam.simulator.scenario import Scenario
from slam.simulator.people import Walkers
from slam.simulator.sensor import Lidar, SensorPreset, SweepMeasurement, configure_sensor, get_sensor
from slam.simulator.trajectory import (
    CUSP_DWELL_S,
    Path,
    Route,
    Sway,
    VehicleConfig,
    VehicleModel,
    indoor_route,
    orchard_route,
)
from slam.simulator.world import World, build_world, make_layout
from slam.types import Scan

FORMAT = "loopmap-simulation/1"
STREAM_SENSOR_NOISE, STREAM_SENSOR_PHASE, STREAM_MOTION = 5, 6, 9

# The former name of the scenario model (what tests and benchmarks build sessions from).
SimulationConfig = Scenario


class Simulation:
    """Builds the world, route and sensor for a config and produces scans and ground truth."""

    def __init__(self, config: Scenario) -> None:
        self.config = config
        setup = config.sensor_setup
        self.preset: SensorPreset = configure_sensor(get_sensor(config.sensor), setup.rate_hz, setup.range_noise,
                                                     setup.dropout)
        self.layout = make_layout(config.world, config.layout)
        try:
            self.vehicle_config = VehicleConfig.default_for(config.world, **config.vehicle)
        except ValidationError as exc:
            problem = exc.errors()[0]
            raise LoopmapError(f"bad vehicle option {'.'.join(map(str, problem['loc']))}: {problem['msg']}") from None
        self.world: World = build_world(config.world, season=config.season, seed=config.seed, layout=self.layout)
        self.walkers = Walkers.for_layout(self.layout, config.seed) if config.world == "indoor" else None  # type: ignore[arg-type]
        self.path: Path = self._build_path()
        vehicle = VehicleModel(self.world.terrain, self.vehicle_config)
        self.route = Route(self.path, vehicle)
        motion = config.motion
        if motion.stops or motion.reversals or motion.sways:
            self.path, stops = self._motion_events(self.route)
            sway = Sway.from_seed(motion, config.seed) if motion.sways else None
            self.route = Route(self.path, vehicle, stops, sway)
        self.route.check_clearance(self.world.obstacles, self.vehicle_config.half_width)
        available = int(np.floor(self.route.duration / self.preset.period + 1e-9))
        if available < 1:
            raise LoopmapError("the route is shorter than one sweep")
        self.n_scans = min(available, config.scans) if config.scans else available
        self.route_scans = available

    def _build_path(self) -> Path:
        config = self.config
        try:
            if config.world in ("orchard", "vineyard"):
                path = orchard_route(self.layout, config.cruises, config.resolved_opposite_cruise,  # type: ignore[arg-type]
                                     config.resolved_cruise_offset)
            else:
                path = indoor_route(self.layout, config.cruises, config.resolved_opposite_cruise,  # type: ignore[arg-type]
                                    config.resolved_cruise_offset, self.vehicle_config.half_width)
        except ValueError as exc:
            raise LoopmapError(f"cannot lay out the {config.world} route: {exc}") from None
        if config.reverse:
            path = path.reversed()
        dx, dy = config.route_offset
        if dx or dy:
            path = path.shifted(float(dx), float(dy))
        return path

    def _motion_events(self, route: Route) -> tuple[Path, list[tuple[float, float]]]:
        """Back-ups and stops at random places along the part of the route the scans cover."""
        motion = self.config.motion
        rng = np.random.default_rng([int(self.config.seed) & 0xFFFFFFFF, STREAM_MOTION])
        covered = route.length
        if self.config.scans:
            # The scans' share of the route, less the time the stops and back-ups will take.
            lost = motion.stops * motion.stop_duration + motion.reversals * (2 * CUSP_DWELL_S + 4.0)
            duration = self.config.scans * self.preset.period
            covered = float(route.arc_length_at(np.array([max(duration - lost, duration / 2)]))[0])
        path = route.path
        backups: list[float] = []
        for _ in range(motion.reversals):
            for _attempt in range(40):  # on a straight, with room to back up
                at = float(rng.uniform(0.1, 0.9) * covered)
                if path.straight_room(at, motion.reversal_length) and all(abs(at - b) > 3 * motion.reversal_length for b in backups):
                    backups.append(at)
                    break
        path = path.with_reversals(backups, motion.reversal_length)
        # The back-ups lengthen the path before each later point: stops on the new path's share.
        covered += 2 * motion.reversal_length * len(backups)
        stops = [(float(at), motion.stop_duration) for at in np.sort(rng.uniform(0.05, 0.95, motion.stops) * covered)]
        return path, stops

    # --- timing and poses ---

    @property
    def duration(self) -> float:
        """Seconds covered by the produced scans."""
        return self.n_scans * self.preset.period

    @cached_property
    def lidar(self) -> Lidar:
        return Lidar(self.preset, self.world)

    @property
    def period_ns(self) -> int:
        return int(round(self.preset.period * 1e9))

    def stamp_ns(self, index: int) -> int:
        """Header stamp of scan ``index`` (its sweep start)."""
        return self.config.start_stamp_ns + index * self.period_ns

    @property
    def stamps_ns(self) -> np.ndarray:
        return self.config.start_stamp_ns + np.arange(self.n_scans, dtype=np.int64) * self.period_ns

    def sweep_start(self, index: int) -> float:
        """Route time (s) of scan ``index``'s header stamp."""
        return index * self.preset.period

    def world_pose_at(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) sensor->world poses at route times ``t``."""
        return self.route.pose_at(t)

    @cached_property
    def world_poses(self) -> np.ndarray:
        """(K,4,4) sensor->world poses at every header stamp."""
        return self.world_pose_at(np.arange(self.n_scans) * self.preset.period)

    @cached_property
    def first_pose_world(self) -> np.ndarray:
        return self.world_pose_at(np.array([0.0]))[0]

    def to_map(self, world_poses: np.ndarray) -> np.ndarray:
        """World poses -> map frame (the first scan's sensor frame)."""
        return np.linalg.inv(self.first_pose_world)[None] @ world_poses

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(stamps_ns, poses (K,4,4) sensor->map) at the header stamps; poses[0] = identity."""
        poses = self.to_map(self.world_poses)
        poses[0] = np.eye(4)
        return self.stamps_ns, poses

    def _scan_rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([int(self.config.seed) & 0xFFFFFFFF, STREAM_SENSOR_NOISE, index])

    def firing_phase(self, index: int) -> float:
        """Sub-column azimuth phase of scan ``index`` (0 for encoder-fired sensors)."""
        if not self.preset.clock_fired:
            return 0.0
        return float(np.random.default_rng([int(self.config.seed) & 0xFFFFFFFF, STREAM_SENSOR_PHASE, index]).random())

    def column_times(self, index: int) -> np.ndarray:
        """Firing time of scan ``index``'s columns since its header stamp (s)."""
        return self.preset.column_times(self.firing_phase(index))

    def column_poses(self, index: int) -> np.ndarray:
        """(columns,4,4) world poses of scan ``index``'s firing columns."""
        return self.world_pose_at(self.sweep_start(index) + self.column_times(index))

    # --- scans ---

    def measure(self, index: int) -> SweepMeasurement:
        if not 0 <= index < self.n_scans:
            raise IndexError(f"scan {index} outside 0..{self.n_scans - 1}")
        phase = self.firing_phase(index)
        directions = self.preset.directions_at(self.sweep_start(index), phase) if self.preset.pattern != "spinning" else None
        dynamic = None
        if self.walkers is not None:
            # Each ray meets the walkers where they are at its column's firing time.
            centres = self.walkers.positions(self.sweep_start(index) + self.column_times(index))
            walkers, beams = self.walkers, self.preset.beams

            def dynamic(origins: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                return walkers.intersect(origins, rays, centres, beams)
        return self.lidar.measure(self.column_poses(index), self._scan_rng(index), phase, directions, dynamic)

    def scan(self, index: int) -> Scan:
        m = self.measure(index)
        return Scan(index=index, stamp_ns=self.stamp_ns(index), points=m.points, intensity=m.intensity,
                    ring=m.ring, time=m.time if self.config.sensor_setup.per_point_time else None)

    def scans(self) -> Iterator[Scan]:
        for index in range(self.n_scans):
            yield self.scan(index)

    # --- summaries ---

    def driven_length(self) -> float:
        """Path length covered by the produced scans (m)."""
        return float(self.route.arc_length_at(np.array([self.duration]))[0])

    def parts(self) -> list[dict[str, Any]]:
        """Cruises / laps with the scan index where each starts (within the produced scans)."""
        out = []
        for label, s in self.path.part_boundaries():
            t = float(np.interp(s, self.route.grid_s, self.route.grid_t))
            first = int(np.ceil(t / self.preset.period - 1e-9))
            if first < self.n_scans:
                out.append({"label": label, "first_scan": first, "arc_length_m": round(s, 3)})
        return out

    def metadata(self, topics: dict[str, str | None] | None = None, frame_id: str = "lidar") -> dict[str, Any]:
        """Everything that made this session, plus the world-frame pose of the first scan."""
        config = self.config
        return {
            "format": FORMAT,
            "world": config.world,
            "season": config.season if config.world != "indoor" else None,
            "seed": config.seed,
            "sensor": {**self.preset.to_json(), "per_point_time": config.sensor_setup.per_point_time},
            "layout": self.layout.model_dump(),
            "vehicle": self.vehicle_config.model_dump(),
            "motion": {**config.motion.model_dump(), "cusps_m": [round(float(c), 4) for c in self.path.cusps],
                       "halts_m": [round(float(s), 4) for s in self.route.grid_s[:-1][np.diff(self.route.grid_s) == 0]]},
            "route": {
                "cruises": config.cruises,
                "opposite_cruise": config.resolved_opposite_cruise,
                "cruise_offset": config.resolved_cruise_offset,
                "reverse": config.reverse,
                "route_offset": [float(v) for v in config.route_offset],
                "length_m": round(self.path.length, 4),
                "duration_s": round(self.route.duration, 4),
                "parts": self.parts(),
            },
            "scans": self.n_scans,
            "scans_in_full_route": self.route_scans,
            "requested_scans": config.scans,
            "rate_hz": self.preset.rate_hz,
            "start_stamp_ns": config.start_stamp_ns,
            "duration_s": round(self.duration, 6),
            "driven_length_m": round(self.driven_length(), 4),
            "frame_id": frame_id,
            "topics": topics or {},
            "map_frame": "sensor frame of the first scan (ground_truth.tum is relative to it)",
            "first_scan_world_pose": np.round(self.first_pose_world, 12).tolist(),
            "terrain": self.world.terrain.to_json(),
            "world_bounds": list(self.world.bounds),
            "triangles": self.world.triangle_count,
            "materials": self.world.material_counts(),
        }
