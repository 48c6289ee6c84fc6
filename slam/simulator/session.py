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
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from slam.errors import LoopmapError
from slam.simulator.sensor import Lidar, SensorPreset, SweepMeasurement, get_sensor
from slam.simulator.trajectory import (
    Path,
    Route,
    VehicleConfig,
    VehicleModel,
    indoor_route,
    orchard_route,
)
from slam.simulator.world import SEASONS, WORLDS, World, build_world, layout_model, make_layout
from slam.types import Scan

FORMAT = "loopmap-simulation/1"
# Header stamp of the first scan: a fixed instant (2023-11-14T22:13:20Z), so runs are reproducible.
DEFAULT_START_STAMP_NS = 1_700_000_000_000_000_000
STREAM_SENSOR_NOISE, STREAM_SENSOR_PHASE = 5, 6

# Route options that are neither layout nor vehicle options.
ROUTE_OPTIONS = ("opposite_cruise", "cruise_offset")


class SimulationConfig(BaseModel):
    """Everything that determines a simulated session (and nothing else: same config, same bytes)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    world: str = "orchard"
    season: str = "summer"
    seed: int = 7
    sensor: str = "vlp16"
    cruises: int = Field(2, ge=1, le=50)
    opposite_cruise: bool | None = Field(None, description="default: no for the orchard, yes indoors")
    cruise_offset: float | None = Field(None, ge=0.0, le=1.5, description="lateral offset step between cruises")
    reverse: bool = False
    route_offset: tuple[float, float] = (0.0, 0.0)
    scans: int | None = Field(None, ge=1)
    layout: dict[str, Any] = Field(default_factory=dict)
    vehicle: dict[str, float] = Field(default_factory=dict)
    start_stamp_ns: int = DEFAULT_START_STAMP_NS

    @field_validator("world")
    @classmethod
    def _known_world(cls, value: str) -> str:
        if value not in WORLDS:
            raise ValueError(f"unknown world {value!r}; expected one of {', '.join(WORLDS)}")
        return value

    @field_validator("season")
    @classmethod
    def _known_season(cls, value: str) -> str:
        if value not in SEASONS:
            raise ValueError(f"unknown season {value!r}; expected one of {', '.join(SEASONS)}")
        return value

    @field_validator("sensor")
    @classmethod
    def _known_sensor(cls, value: str) -> str:
        get_sensor(value)
        return value

    @property
    def resolved_opposite_cruise(self) -> bool:
        return self.opposite_cruise if self.opposite_cruise is not None else self.world == "indoor"

    @property
    def resolved_cruise_offset(self) -> float:
        if self.cruise_offset is not None:
            return self.cruise_offset
        return 0.2 if self.world == "indoor" else 0.3

    @staticmethod
    def from_options(world: str, **options: Any) -> SimulationConfig:
        """Build from flat keyword options: layout and vehicle keys are sorted into their groups."""
        if world not in WORLDS:
            raise LoopmapError(f"unknown world {world!r}; expected one of {', '.join(WORLDS)}")
        own = set(SimulationConfig.model_fields) - {"layout", "vehicle"}
        layout_keys = set(layout_model(world).model_fields)
        vehicle_keys = set(VehicleConfig.model_fields)
        grouped: dict[str, Any] = {"world": world, "layout": {}, "vehicle": {}}
        for key, value in options.items():
            if value is None and key not in ("scans", "opposite_cruise", "cruise_offset"):
                continue
            if key in own:
                grouped[key] = value
            elif key in layout_keys:
                grouped["layout"][key] = value
            elif key in vehicle_keys:
                grouped["vehicle"][key] = value
            else:
                known = ", ".join(sorted(layout_keys | vehicle_keys | set(ROUTE_OPTIONS)))
                raise LoopmapError(f"unknown {world} simulation option {key!r}; layout/vehicle options are: {known}")
        try:
            return SimulationConfig(**grouped)
        except ValidationError as exc:
            problem = exc.errors()[0]
            where = ".".join(str(p) for p in problem["loc"]) or "option"
            message = str(problem["msg"]).removeprefix("Value error, ")
            raise LoopmapError(f"bad simulation option {where}: {message}") from None


class Simulation:
    """Builds the world, route and sensor for a config and produces scans and ground truth."""

    def __init__(self, config: SimulationConfig) -> None:
        self.config = config
        self.preset: SensorPreset = get_sensor(config.sensor)
        self.layout = make_layout(config.world, config.layout)
        try:
            self.vehicle_config = VehicleConfig.default_for(config.world, **config.vehicle)
        except ValidationError as exc:
            problem = exc.errors()[0]
            raise LoopmapError(f"bad vehicle option {'.'.join(map(str, problem['loc']))}: {problem['msg']}") from None
        self.world: World = build_world(config.world, season=config.season, seed=config.seed, layout=self.layout)
        self.path: Path = self._build_path()
        self.route = Route(self.path, VehicleModel(self.world.terrain, self.vehicle_config))
        self.route.check_clearance(self.world.obstacles, self.vehicle_config.half_width)
        available = int(np.floor(self.route.duration / self.preset.period + 1e-9))
        if available < 1:
            raise LoopmapError("the route is shorter than one sweep")
        self.n_scans = min(available, config.scans) if config.scans else available
        self.route_scans = available

    def _build_path(self) -> Path:
        config = self.config
        try:
            if config.world == "orchard":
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
        return self.lidar.measure(self.column_poses(index), self._scan_rng(index), self.firing_phase(index))

    def scan(self, index: int) -> Scan:
        m = self.measure(index)
        return Scan(index=index, stamp_ns=self.stamp_ns(index), points=m.points, intensity=m.intensity,
                    ring=m.ring, time=m.time)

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
            "season": config.season if config.world == "orchard" else None,
            "seed": config.seed,
            "sensor": self.preset.to_json(),
            "layout": self.layout.model_dump(),
            "vehicle": self.vehicle_config.model_dump(),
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
