"""Spinning-LiDAR model: beam pattern, per-column motion, ray casting, noise and intensity.

A sweep is produced the way a driver delivers it: every firing column is cast from the
sensor's pose at that column's time, and each point is reported in the sensor frame *of its
own column* (range times the beam direction), so a moving sensor gives the usual motion
distortion.  ``time`` is the column time since the sweep start (the header stamp).  All
columns of a sweep are cast in one ``RaycastingScene.cast_rays`` call; beams that hit glass may
pass through (a second, small call for those).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from slam.errors import LoopmapError
from slam.simulator.world import MATERIAL_IDS, World, material_table

# Moving things cast besides the mesh: (ray origins, ray directions) -> (t_hit, normals), inf = miss.
DynamicCaster = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
CLOTHING = MATERIAL_IDS["clothing"]


@dataclass(frozen=True)
class SensorPreset:
    """A spinning LiDAR's published characteristics."""

    name: str
    elevations_deg: tuple[float, ...]  # per laser, in the order the ring index counts
    columns: int  # firing columns per revolution
    rate_hz: float = 10.0
    max_range: float = 100.0  # for an 80 % reflective target at normal incidence
    min_range: float = 0.5
    range_noise: float = 0.015  # 1-sigma range noise (m)
    range_resolution: float = 0.002  # range quantisation (m)
    dropout: float = 0.003  # probability that a valid return is lost anyway
    intensity_scale: float = 100.0  # intensity of a 100 % diffuse target at close range
    intensity_max: float = 255.0
    start_azimuth_deg: float = 180.0  # azimuth of column 0 (sensor frame, x forward): the rear
    clockwise: bool = True  # rotation seen from above
    ring_major: bool = False  # point order: Ouster-style rows of one ring instead of columns
    # Velodynes fire on a clock, not on the encoder: a revolution holds a non-integer number of
    # firings, so every sweep's columns sit at a different sub-column azimuth phase.  Ouster
    # fires on encoder ticks (the same azimuths every sweep).
    clock_fired: bool = True
    # "spinning": columns at fixed azimuth steps, one elevation per laser.  "rosette": a
    # Livox-like non-repetitive pattern (two counter-rotating prisms): the beam wanders over a
    # narrow forward cone and never retraces itself, so every frame covers other directions;
    # ``elevations_deg`` are then the lasers' elevation offsets from the pattern's centre.
    pattern: str = "spinning"
    field_of_view_deg: float = 360.0  # rosette: full cone angle
    rosette_hz: tuple[float, float] = (0.0, 0.0)  # rosette: prism rotation rates (rev/s)

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def column_dt(self) -> float:
        return self.period / self.columns

    def column_times(self, phase: float = 0.0) -> np.ndarray:
        """Firing time of every column since the sweep start (s); ``phase`` in [0, 1) columns."""
        return (np.arange(self.columns) + phase) * self.column_dt

    def directions_at(self, sweep_start_s: float, phase: float = 0.0) -> np.ndarray:
        """(columns, beams, 3) beam directions of the sweep that starts at route time ``sweep_start_s``."""
        if self.pattern == "rosette":
            return self.rosette_directions(sweep_start_s + self.column_times(phase))
        return self.beam_directions(phase)

    def rosette_directions(self, t: np.ndarray) -> np.ndarray:
        """(len(t), beams, 3) directions of the rosette pattern at absolute times ``t`` (s).

        The pattern point is the sum of two unit phasors turning the other way round at
        incommensurate rates (the Risley-prism rosette), scaled to the half cone angle.
        """
        w1, w2 = (2 * np.pi * f for f in self.rosette_hz)
        t = np.asarray(t, dtype=np.float64)
        half = np.deg2rad(self.field_of_view_deg) / 2
        u = half / 2 * (np.cos(w1 * t) + np.cos(w2 * t))  # azimuth-like offset (rad)
        v = half / 2 * (np.sin(w1 * t) - np.sin(w2 * t))  # elevation-like offset (rad)
        offsets = np.deg2rad(np.asarray(self.elevations_deg))
        azimuth = np.broadcast_to(u[:, None], (len(t), self.beams))
        elevation = v[:, None] + offsets[None, :]
        ca, sa, ce, se = np.cos(azimuth), np.sin(azimuth), np.cos(elevation), np.sin(elevation)
        return np.stack([ca * ce, sa * ce, se], axis=-1)

    def beam_directions(self, phase: float = 0.0) -> np.ndarray:
        """(columns, beams, 3) unit beam directions in the sensor frame; ``phase`` in columns."""
        step = 2 * np.pi / self.columns * (-1.0 if self.clockwise else 1.0)
        azimuth = np.deg2rad(self.start_azimuth_deg) + (np.arange(self.columns) + phase) * step
        elevation = np.deg2rad(np.asarray(self.elevations_deg))
        ca, sa = np.cos(azimuth)[:, None], np.sin(azimuth)[:, None]
        ce, se = np.cos(elevation)[None, :], np.sin(elevation)[None, :]
        return np.stack([ca * ce, sa * ce, np.broadcast_to(se, (self.columns, self.beams))], axis=-1)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name, "beams": self.beams, "elevations_deg": list(self.elevations_deg),
            "columns": self.columns, "rate_hz": self.rate_hz, "max_range": self.max_range,
            "min_range": self.min_range, "range_noise": self.range_noise,
            "range_resolution": self.range_resolution, "dropout": self.dropout,
            "intensity_scale": self.intensity_scale, "intensity_max": self.intensity_max,
            "start_azimuth_deg": self.start_azimuth_deg, "clockwise": self.clockwise,
            "point_order": "ring-major" if self.ring_major else "column-major",
            "firing": "clock (sweep azimuth phase varies)" if self.clock_fired else "encoder (fixed azimuths)",
            **({"pattern": "rosette (non-repetitive)", "field_of_view_deg": self.field_of_view_deg,
                "rosette_hz": list(self.rosette_hz)} if self.pattern == "rosette" else {}),
        }


SENSORS: dict[str, SensorPreset] = {
    # Velodyne VLP-16 (Puck): 16 lasers, -15..+15 deg every 2 deg, 0.2 deg at 600 rpm; ring 0 = lowest.
    "vlp16": SensorPreset(
        name="vlp16", elevations_deg=tuple(float(e) for e in range(-15, 16, 2)), columns=1800,
        max_range=100.0, min_range=0.5, range_noise=0.015, range_resolution=0.002,
    ),
    # Velodyne HDL-32E: 32 lasers, -30.67..+10.67 deg every 4/3 deg, 2170 columns at 10 Hz.
    "hdl32": SensorPreset(
        name="hdl32", elevations_deg=tuple(float(np.round(-30.67 + i * (41.34 / 31), 3)) for i in range(32)),
        columns=2170, max_range=100.0, min_range=1.0, range_noise=0.01, range_resolution=0.002,
    ),
    # Ouster OS1-64 (rev 6/7): 64 beams over +-22.5 deg, 1024 columns at 10 Hz; ring 0 = top beam,
    # points row by row (organised-cloud order); intensity is a 16-bit signal count.
    "os1-64": SensorPreset(
        name="os1-64", elevations_deg=tuple(float(np.round(22.5 - i * 45.0 / 63, 4)) for i in range(64)),
        columns=1024, max_range=120.0, min_range=0.3, range_noise=0.012, range_resolution=0.001,
        intensity_scale=1200.0, intensity_max=65535.0, ring_major=True, clock_fired=False,
    ),
    # Livox-like (Avia / Mid-70 class): 6 lasers sweeping a non-repetitive rosette over a ~70 deg
    # forward cone, 240 k points/s; ring = laser ("line"); points in firing order.
    "livox": SensorPreset(
        name="livox", elevations_deg=(-2.5, -1.5, -0.5, 0.5, 1.5, 2.5), columns=4000,
        max_range=190.0, min_range=1.0, range_noise=0.02, range_resolution=0.001,
        start_azimuth_deg=0.0, clock_fired=False, pattern="rosette", field_of_view_deg=70.4,
        rosette_hz=(77.13, 53.41),
    ),
}
# Rotation / frame rates a preset may run at: spinning sensors keep their firing rate (fewer
# columns per revolution at 20 Hz), the Ouster keeps 1024 columns (its 1024x20 mode).
RATES_HZ = (10.0, 20.0)


def configure_sensor(preset: SensorPreset, rate_hz: float | None = None, range_noise: float | None = None,
                     dropout: float | None = None) -> SensorPreset:
    """``preset`` at another frame rate and with other noise / dropout (None: the preset's own)."""
    from dataclasses import replace

    changes: dict[str, Any] = {}
    if rate_hz is not None and rate_hz != preset.rate_hz:
        if rate_hz not in RATES_HZ:
            raise LoopmapError(f"sensor rate {rate_hz:g} Hz not supported; expected one of {', '.join(f'{r:g}' for r in RATES_HZ)}")
        changes["rate_hz"] = float(rate_hz)
        if preset.clock_fired or preset.pattern == "rosette":
            changes["columns"] = int(round(preset.columns * preset.rate_hz / rate_hz))
    if range_noise is not None:
        changes["range_noise"] = float(range_noise)
    if dropout is not None:
        changes["dropout"] = float(dropout)
    return replace(preset, **changes) if changes else preset


def get_sensor(name: str) -> SensorPreset:
    try:
        return SENSORS[name]
    except KeyError:
        raise LoopmapError(f"unknown sensor {name!r}; expected one of {', '.join(SENSORS)}") from None


# Reference target for the range budget: the preset's max range is for this reflectivity.
REFERENCE_REFLECTIVITY = 0.8
# Raw intensity falls with range beyond what the driver's calibration compensates.
INTENSITY_FALLOFF_RANGE = 45.0
MAX_GLASS_LAYERS = 2


@dataclass
class SweepMeasurement:
    """One sweep's returns, in the order the driver publishes them."""

    points: np.ndarray  # (N,3) float64, sensor frame of each point's column
    intensity: np.ndarray  # (N,) float32
    ring: np.ndarray  # (N,) uint16
    time: np.ndarray  # (N,) float32, seconds since the sweep start
    material: np.ndarray  # (N,) uint8: ground truth of what was hit (not written to bags)
    column: np.ndarray  # (N,) int32


class Lidar:
    """Casts a preset's beam pattern into a world from per-column sensor poses."""

    def __init__(self, preset: SensorPreset, world: World) -> None:
        self.preset = preset
        self.world = world
        self.directions = preset.beam_directions()  # (C,B,3) at phase 0
        self.materials = material_table()
        self._triangle_material = world.triangle_material
        self._scene = world.raycasting_scene()
        columns, beams = preset.columns, preset.beams
        self._ring = np.broadcast_to(np.arange(beams, dtype=np.uint16)[None, :], (columns, beams)).ravel()
        self._column = np.broadcast_to(np.arange(columns, dtype=np.int32)[:, None], (columns, beams)).ravel()
        # Publish order: column-major (Velodyne) or ring-major (Ouster); index into column-major.
        order = np.arange(columns * beams).reshape(columns, beams)
        self._publish_order = order.T.ravel() if preset.ring_major else order.ravel()
        present = np.unique(world.triangle_material)
        self._has_glass = bool((self.materials["transmittance"][present] > 0).any())

    def _cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        import open3d as o3d

        rays = np.empty((len(origins), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        answer = self._scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = answer["t_hit"].numpy().astype(np.float64)
        primitive = answer["primitive_ids"].numpy()
        normals = answer["primitive_normals"].numpy()
        return t_hit, primitive, normals

    def measure(self, column_poses: np.ndarray, rng: np.random.Generator, phase: float = 0.0,
                directions: np.ndarray | None = None, dynamic: DynamicCaster | None = None) -> SweepMeasurement:
        """Cast a sweep: ``column_poses`` (C,4,4) sensor->world poses at each column's time.

        ``phase`` (in columns, [0, 1)) shifts every column's azimuth and time, see
        :attr:`SensorPreset.clock_fired`; the column poses must be those at the shifted times.
        ``directions`` (C,B,3) replaces the preset's fixed pattern (the rosette's, per sweep);
        ``dynamic`` casts the rays (column-major) against moving things too (people).
        """
        preset = self.preset
        if column_poses.shape != (preset.columns, 4, 4):
            raise ValueError(f"expected ({preset.columns}, 4, 4) column poses, got {column_poses.shape}")
        if directions is None:
            directions = self.directions
        if phase:
            angle = phase * 2 * np.pi / preset.columns * (-1.0 if preset.clockwise else 1.0)
            c, s = np.cos(angle), np.sin(angle)
            directions = np.stack([c * directions[..., 0] - s * directions[..., 1],
                                   s * directions[..., 0] + c * directions[..., 1], directions[..., 2]], axis=-1)
        local = directions.reshape(-1, 3)
        rotations = column_poses[:, :3, :3]
        world_dirs = np.matmul(directions, rotations.transpose(0, 2, 1)).reshape(-1, 3)
        origins = np.repeat(column_poses[:, :3, 3], preset.beams, axis=0)
        t_hit, primitive, normals = self._cast(origins, world_dirs)
        person = None
        if dynamic is not None:
            t_dynamic, normal_dynamic = dynamic(origins, world_dirs)
            person = t_dynamic < t_hit
            t_hit = np.where(person, t_dynamic, t_hit)
            normals = np.where(person[:, None], normal_dynamic, normals)
            primitive = np.where(person, 0, primitive)
        # Work on the rays that hit something, already in publish order.
        order = self._publish_order
        rays = order[t_hit[order] <= preset.max_range * 1.5]  # misses are inf
        ranges = t_hit[rays]
        material = self._triangle_material[primitive[rays]]
        if person is not None:
            material = np.where(person[rays], CLOTHING, material).astype(material.dtype)
        normal = normals[rays].astype(np.float64)
        direction = world_dirs[rays]
        alive = np.ones(len(rays), dtype=bool)

        if self._has_glass:
            # The beam may pass glass and the surface behind answer (through at most two panes).
            travelled = np.zeros(len(rays))
            pending = alive.copy()
            for _ in range(MAX_GLASS_LAYERS):
                through = pending & (rng.random(len(rays)) < self.materials["transmittance"][material])
                if not through.any():
                    break
                j = np.flatnonzero(through)
                travelled[j] += ranges[j] + 1e-3
                t2, p2, n2 = self._cast(origins[rays[j]] + direction[j] * travelled[j, None], direction[j])
                ok = np.isfinite(t2)
                ranges[j] = t2
                alive[j[~ok]] = False
                material[j[ok]] = self._triangle_material[p2[ok]]
                normal[j[ok]] = n2[ok]
                pending[:] = False
                pending[j[ok]] = True
            ranges = np.where(alive, ranges + travelled, np.inf)

        cos_incidence = np.clip(np.abs((normal * direction).sum(axis=1)), 1e-3, 1.0)
        response = self.materials["reflectivity"][material] * cos_incidence ** self.materials["specular"][material]
        # Range budget: a return is detected when it is at least as strong as the reference target
        # at max range (1/r^2 loss); weak, grazing or dark returns are lost first.
        budget = response * (preset.max_range / np.maximum(ranges, 1e-3)) ** 2 / REFERENCE_REFLECTIVITY
        valid = alive & (ranges >= preset.min_range) & (budget >= 1.0)
        valid &= rng.random(len(valid)) >= preset.dropout
        keep, ranges, response, material = rays[valid], ranges[valid], response[valid], material[valid]

        measured = ranges + rng.normal(0.0, preset.range_noise, len(keep))
        if preset.range_resolution > 0:
            measured = np.round(measured / preset.range_resolution) * preset.range_resolution
        points = local[keep] * measured[:, None]
        falloff = 1.0 / (1.0 + (ranges / INTENSITY_FALLOFF_RANGE) ** 2)
        intensity = preset.intensity_scale * response * falloff * (1.0 + 0.05 * rng.standard_normal(len(keep)))
        intensity = np.clip(np.round(intensity), 0.0, preset.intensity_max).astype(np.float32)
        column = self._column[keep]
        return SweepMeasurement(
            points=points,
            intensity=intensity,
            ring=self._ring[keep].copy(),
            time=preset.column_times(phase)[column].astype(np.float32),
            material=material,
            column=column,
        )

