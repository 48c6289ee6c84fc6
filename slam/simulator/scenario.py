"""A scenario: everything that makes a simulated session, as one validated model and a YAML file.

:class:`Scenario` holds the world (kind, season, layout), the sensor (preset, frame rate,
noise, per-point time), the vehicle and its motion, the route and the seed.  The same scenario
gives byte-identical output.  ``Scenario.to_yaml`` / :func:`load_scenario` write and read the
file ``map simulate --scenario FILE`` replays; :func:`random_scenario` draws a whole scenario
from one integer (``map simulate --randomize SEED``), over the ranges listed in
docs/simulator.md ("Randomized scenarios").
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from slam.errors import InputError, LoopmapError
from slam.simulator.gnss import GnssOptions
from slam.simulator.sensor import RATES_HZ, get_sensor
from slam.simulator.trajectory import MotionOptions, VehicleConfig
from slam.simulator.world import SEASONS, WORLDS, layout_model, make_layout

SCENARIO_FORMAT = "loopmap-scenario/1"
# Header stamp of the first scan: a fixed instant (2023-11-14T22:13:20Z), so runs are reproducible.
DEFAULT_START_STAMP_NS = 1_700_000_000_000_000_000
# Route options that are neither layout nor vehicle options.
ROUTE_OPTIONS = ("opposite_cruise", "cruise_offset")


class SensorSetup(BaseModel):
    """How the sensor preset is run: frame rate, noise, dropouts, per-point time."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rate_hz: float | None = Field(None, description="frame rate, 10 or 20 Hz (default: the preset's 10 Hz)")
    range_noise: float | None = Field(None, ge=0.0, le=0.2, description="1-sigma range noise (m; default: the preset's)")
    dropout: float | None = Field(None, ge=0.0, le=0.9, description="share of valid returns lost anyway (default: the preset's)")
    per_point_time: bool = Field(True, description="write the per-point `time` field (some drivers leave it out)")

    @field_validator("rate_hz")
    @classmethod
    def _known_rate(cls, value: float | None) -> float | None:
        if value is not None and value not in RATES_HZ:
            raise ValueError(f"rate_hz must be one of {', '.join(f'{r:g}' for r in RATES_HZ)}")
        return value


class Scenario(BaseModel):
    """Everything that determines a simulated session (and nothing else: same scenario, same bytes)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: Literal["loopmap-scenario/1"] = SCENARIO_FORMAT
    world: str = "orchard"
    season: str = "summer"
    seed: int = 7
    sensor: str = "vlp16"
    sensor_setup: SensorSetup = Field(default_factory=SensorSetup)
    cruises: int = Field(2, ge=1, le=50)
    opposite_cruise: bool | None = Field(None, description="default: no for the orchard, yes indoors")
    cruise_offset: float | None = Field(None, ge=0.0, le=1.5, description="lateral offset step between cruises")
    reverse: bool = False
    route_offset: tuple[float, float] = (0.0, 0.0)
    scans: int | None = Field(None, ge=1)
    layout: dict[str, Any] = Field(default_factory=dict)
    vehicle: dict[str, float] = Field(default_factory=dict)
    motion: MotionOptions = Field(default_factory=MotionOptions)
    gnss: GnssOptions = Field(default_factory=GnssOptions)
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

    def check(self) -> Scenario:
        """Validate the layout and vehicle sections too (one-line error); returns self."""
        make_layout(self.world, self.layout)
        try:
            VehicleConfig.default_for(self.world, **self.vehicle)
        except ValidationError as exc:
            raise LoopmapError(f"bad vehicle option {_problem(exc)}") from None
        if self.gnss.enabled and self.world == "indoor":
            raise LoopmapError("gnss: an office floor has no sky; GNSS is simulated in orchards and vineyards")
        return self

    @staticmethod
    def from_options(world: str, **options: Any) -> Scenario:
        """Build from flat keyword options: layout, vehicle and sensor keys are sorted into their groups."""
        if world not in WORLDS:
            raise LoopmapError(f"unknown world {world!r}; expected one of {', '.join(WORLDS)}")
        own = set(Scenario.model_fields) - {"layout", "vehicle", "sensor_setup", "motion", "gnss", "format"}
        layout_keys = set(layout_model(world).model_fields)
        vehicle_keys = set(VehicleConfig.model_fields)
        sensor_keys = set(SensorSetup.model_fields)
        motion_keys = set(MotionOptions.model_fields)
        gnss_keys = {f"gnss_{name}" for name in GnssOptions.model_fields if name != "enabled"}
        grouped: dict[str, Any] = {"world": world, "layout": {}, "vehicle": {}, "sensor_setup": {}, "motion": {},
                                   "gnss": {}}
        for key, value in options.items():
            if value is None and key not in ("scans", "opposite_cruise", "cruise_offset"):
                continue
            if key == "gnss":  # --gnss / --no-gnss
                grouped["gnss"]["enabled"] = value
            elif key in gnss_keys:  # --gnss-rate-hz 1, --gnss-multipath 0.05, ...
                grouped["gnss"][key.removeprefix("gnss_")] = value
            elif key in own:
                grouped[key] = value
            elif key in layout_keys:
                grouped["layout"][key] = value
            elif key in vehicle_keys:
                grouped["vehicle"][key] = value
            elif key in sensor_keys:
                grouped["sensor_setup"][key] = value
            elif key in motion_keys:
                grouped["motion"][key] = value
            else:
                known = ", ".join(sorted(layout_keys | vehicle_keys | sensor_keys | motion_keys | set(ROUTE_OPTIONS)
                                         | gnss_keys | {"gnss"}))
                raise LoopmapError(f"unknown {world} simulation option {key!r}; layout/vehicle/sensor/motion options are: {known}")
        try:
            return Scenario(**grouped)
        except ValidationError as exc:
            raise LoopmapError(f"bad simulation option {_problem(exc)}") from None

    def options(self) -> dict[str, Any]:
        """The scenario as flat keyword options (:meth:`from_options` gives it back)."""
        flat: dict[str, Any] = {k: v for k, v in self if k not in ("layout", "vehicle", "sensor_setup", "motion", "gnss",
                                                                  "format", "world")}
        flat.update(self.sensor_setup.model_dump(exclude_defaults=True))
        flat.update(self.motion.model_dump(exclude_defaults=True))
        for key, value in self.gnss.model_dump(exclude_defaults=True).items():
            flat["gnss" if key == "enabled" else f"gnss_{key}"] = value
        flat.update(self.layout)
        flat.update(self.vehicle)
        return flat

    def with_options(self, **options: Any) -> Scenario:
        """A copy with flat keyword options changed (``world`` may not change)."""
        if "world" in options and options.pop("world") not in (None, self.world):
            raise LoopmapError("a scenario's world cannot be changed by an option")
        return Scenario.from_options(self.world, **{**self.options(), **options})

    def resolved(self) -> Scenario:
        """The same session with every default spelt out (the form ``scenario.yaml`` holds)."""
        self.check()
        return self.model_copy(update={
            "layout": make_layout(self.world, self.layout).model_dump(),
            "vehicle": VehicleConfig.default_for(self.world, **self.vehicle).model_dump(),
            "opposite_cruise": self.resolved_opposite_cruise,
            "cruise_offset": self.resolved_cruise_offset,
        })

    # --- file form ---

    def to_yaml(self) -> str:
        import yaml

        data = self.model_dump(mode="json")
        data["route_offset"] = [float(v) for v in self.route_offset]
        if not self.gnss.enabled:
            del data["gnss"]  # scenarios without GNSS read as they did before it existed
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)

    def write(self, path: Path) -> None:
        Path(path).write_text(self.to_yaml())


def _problem(exc: ValidationError) -> str:
    problem = exc.errors()[0]
    where = ".".join(str(p) for p in problem["loc"]) or "scenario"
    return f"{where}: {str(problem['msg']).removeprefix('Value error, ')}"


def load_scenario(path: Path) -> Scenario:
    """Read and fully validate a scenario YAML (one-line :class:`InputError` otherwise)."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise InputError(f"cannot read scenario {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise InputError(f"scenario {path} is not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise InputError(f"scenario {path} must be a mapping of scenario keys (see docs/simulator.md)")
    try:
        return Scenario(**data).check()
    except ValidationError as exc:
        raise InputError(f"bad scenario {path}: {_problem(exc)}") from None
    except LoopmapError as exc:
        raise InputError(f"bad scenario {path}: {exc}") from None


# ---------------------------------------------------------------------------------------------
# Randomized scenarios

# Every range drawn, by group (docs/simulator.md, "Randomized scenarios", lists the same
# table; the tests check every drawn value against it).  Integers are inclusive.
RANDOM_RANGES: dict[str, tuple[float, float]] = {
    "route.scans": (150, 600),
    "route.cruises": (1, 3),
    "route.cruise_offset": (0.0, 0.4),
    "sensor.range_noise": (0.005, 0.04),
    "sensor.dropout": (0.0, 0.1),
    # Ground robot.
    "robot.max_speed": (0.3, 2.5),
    "robot.max_turn_rate": (0.3, float(np.deg2rad(60.0))),
    "robot.max_accel": (0.3, 1.5),
    "robot.max_lateral_accel": (0.5, 2.0),
    "robot.mount_height": (0.5, 2.0),
    "robot.mount_pitch": (-10.0, 20.0),
    "robot.mount_roll": (-5.0, 5.0),
    "robot.vibration": (0.0, 1.0),
    "robot.reversals": (0, 2),
    # A person walking with the sensor.
    "handheld.max_speed": (0.5, 1.6),
    "handheld.max_turn_rate": (0.5, float(np.deg2rad(60.0))),
    "handheld.max_accel": (0.3, 0.8),
    "handheld.max_lateral_accel": (0.5, 1.5),
    "handheld.mount_height": (1.1, 1.6),
    "handheld.mount_pitch": (-10.0, 20.0),
    "handheld.mount_roll": (-5.0, 5.0),
    "handheld.swing": (2.0, 10.0),
    "handheld.swing_hz": (0.8, 1.0),
    "handheld.bob": (0.01, 0.04),
    "handheld.reversals": (0, 1),
    "motion.stops": (0, 3),
    "motion.stop_duration": (1.0, 5.0),
    "motion.reversal_length": (0.5, 3.0),
    # Orchards and vineyards.
    "orchard.row_spacing": (2.5, 6.0),
    "vineyard.row_spacing": (2.5, 4.0),
    "orchard.tree_spacing": (0.8, 5.0),
    "vineyard.tree_spacing": (0.8, 2.0),
    "orchard.tree_height": (2.5, 4.5),
    "vineyard.tree_height": (1.5, 2.5),
    "block.row_length": (20.0, 150.0),
    "block.rows": (2, 8),
    "block.post_spacing": (5.0, 15.0),
    "block.canopy_density": (0.5, 1.3),
    "block.missing_trees": (0.0, 0.3),
    "block.grass_density": (0.0, 10.0),
    "block.grass_height": (0.3, 3.0),
    "block.ground_roughness": (0.01, 0.06),
    "block.terrain_relief": (0.0, 2.0),
    "block.bumps": (0.0, 3.0),
    "block.slope": (0.0, 10.0),
    "block.slope_azimuth": (0.0, 360.0),
    "block.headland": (3.0, 15.0),
    "block.turn_radius": (2.0, 10.0),
    "block.aisle_overshoot": (0.5, 3.0),
    "block.turn_transition": (0.3, 1.5),
    # Office floors.
    "indoor.corridor_width": (1.5, 4.0),
    "indoor.ring_length": (20.0, 120.0),
    "indoor.ring_width": (10.0, 30.0),
    "indoor.ceiling_height": (2.4, 4.0),
    "indoor.bay": (3.6, 15.0),
    "indoor.cabinets_per_10m": (0.0, 3.0),
    "indoor.wall_item_spacing": (2.0, 40.0),
    "indoor.glass_share": (0.0, 0.8),
    "indoor.hall_length": (0.0, 30.0),
    "indoor.people": (0, 8),
}
RANDOM_CHOICES: dict[str, dict[str, float]] = {  # value: probability
    "world": {"orchard": 0.4, "vineyard": 0.25, "indoor": 0.35},
    "platform": {"robot": 0.7, "handheld": 0.3},
    "sensor": {"vlp16": 0.28, "hdl32": 0.24, "os1-64": 0.24, "livox": 0.24},
    "rate_hz": {"10": 0.65, "20": 0.35},
    "season": {"spring": 1 / 3, "summer": 1 / 3, "autumn": 1 / 3},
    "turn_style": {"u": 1 / 3, "bulb": 1 / 3, "three-point": 1 / 3},
}
STREAM_SCENARIO = 0x5CE0
MAX_HEADLAND_M = RANDOM_RANGES["block.headland"][1]


def _uniform(rng: np.random.Generator, key: str, low: float | None = None, high: float | None = None) -> float:
    """A value of range ``key`` (optionally narrowed to [low, high]), rounded to 0.1 mm."""
    lo, hi = RANDOM_RANGES[key]
    lo, hi = max(lo, low if low is not None else lo), min(hi, high if high is not None else hi)
    return float(np.clip(np.round(rng.uniform(lo, max(lo, hi)), 4), lo, max(lo, hi)))


def _integer(rng: np.random.Generator, key: str) -> int:
    low, high = RANDOM_RANGES[key]
    return int(rng.integers(int(low), int(high) + 1))


def _choice(rng: np.random.Generator, key: str, allowed: tuple[str, ...] | None = None) -> str:
    weights = {k: v for k, v in RANDOM_CHOICES[key].items() if allowed is None or k in allowed}
    names = list(weights)
    p = np.array([weights[n] for n in names], dtype=np.float64)
    return str(names[int(rng.choice(len(names), p=p / p.sum()))])


def _maybe(rng: np.random.Generator, probability: float, value: float, otherwise: float = 0.0) -> float:
    """``value`` with ``probability``, else ``otherwise`` (the random draw happens either way)."""
    return value if rng.random() < probability else otherwise


def _turn_speed(vehicle: dict[str, float], radius: float) -> float:
    return min(vehicle["max_speed"], vehicle["max_turn_rate"] * radius, float(np.sqrt(vehicle["max_lateral_accel"] * radius)))


def estimated_duration(world: str, layout: dict[str, Any], vehicle: dict[str, float], cruises: int) -> float:
    """Rough duration of the full route (s, within ~25 %): what sizes a random scenario.

    Building the route itself is exact, but its turns are solved numerically, too costly to
    size layouts by trial.
    """
    speed = vehicle["max_speed"]
    start_stop = speed / vehicle["max_accel"]  # time lost accelerating from and braking to rest
    if world == "indoor":
        lap = 2 * (layout["ring_length"] + layout["ring_width"])
        corners = 4 * cruises * (np.pi / 2 * 0.9) / _turn_speed(vehicle, 0.9)
        return float(cruises * lap / speed + corners + start_stop + (cruises - 1) * 4.0)
    spacing, length = layout["row_spacing"], layout["row_length"]
    radius = layout.get("turn_radius") or spacing / 2
    aisles = layout["rows"] + 1 - (layout["rows"] + 1) % 2
    overshoot = layout.get("aisle_overshoot", 1.5)
    straight = cruises * aisles * (length + 2 * overshoot) + 4.0 + (cruises - 1) * layout["rows"] * spacing
    turn_length = np.pi * radius + abs(spacing - 2 * radius)
    turns = cruises * (aisles - 1) + 2 * (cruises - 1)
    return float(straight / speed + turns * turn_length / _turn_speed(vehicle, radius) + start_stop)


def _headland_turns(rng: np.random.Generator, spacing: float) -> dict[str, Any]:
    """Turn style, radius (2-10 m), overshoot, landmarks and a headland (<= 15 m) that holds them."""
    overshoot = _uniform(rng, "block.aisle_overshoot")
    transition = _uniform(rng, "block.turn_transition")
    landmarks = bool(rng.random() < 0.7)
    band = 4.9 if landmarks else 0.3  # what the landmarks (or the fence) need beyond the turns
    room = MAX_HEADLAND_M - band - overshoot - transition / 2
    omega_max = (room - 0.8) / (1 + np.sqrt(3.0))  # U- and bulb turns leave room for an omega loop
    styles = []
    if spacing / 2 >= 2.0 and omega_max >= 2.0:
        styles.append("u")
    if omega_max >= max(2.0, spacing / 2 + 0.05):
        styles.append("bulb")
    styles.append("three-point")  # fits any headland of the range with a 2 m radius
    style = _choice(rng, "turn_style", tuple(styles))
    if style == "u":
        radius = _uniform(rng, "block.turn_radius", high=min(spacing / 2, omega_max))
    elif style == "bulb":
        radius = _uniform(rng, "block.turn_radius", low=spacing / 2 + 0.05, high=omega_max)
    else:
        radius = _uniform(rng, "block.turn_radius", high=room - 1.0)
    layout = {"turn_style": style, "turn_radius": radius, "aisle_overshoot": overshoot, "turn_transition": transition,
              "landmarks": landmarks}
    from slam.simulator.world import OrchardLayout

    need = OrchardLayout(row_spacing=spacing, **layout).min_headland
    layout["headland"] = float(np.ceil(rng.uniform(need, max(need, MAX_HEADLAND_M)) * 100) / 100)
    return layout


def random_scenario(seed: int) -> Scenario:
    """A whole scenario drawn from ``seed``: world kind, layout, season, sensor, platform, motion, route.

    Deterministic: the same seed gives the same scenario (and so the same bag).  The layout is
    sized so that the route takes about the drawn number of scans (150-600): small enough to map
    in well under a minute, and where it fits, long enough to come back to where it started.
    Every range is in :data:`RANDOM_RANGES` / :data:`RANDOM_CHOICES`.
    """
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, STREAM_SCENARIO])
    world = _choice(rng, "world")
    platform = _choice(rng, "platform")
    sensor = _choice(rng, "sensor")
    rate = float(_choice(rng, "rate_hz"))
    setup = SensorSetup(rate_hz=rate, range_noise=_uniform(rng, "sensor.range_noise"),
                        dropout=_uniform(rng, "sensor.dropout"), per_point_time=bool(rng.random() < 0.8))
    vehicle: dict[str, float] = {key: _uniform(rng, f"{platform}.{key}") for key in (
        "max_speed", "max_turn_rate", "max_accel", "max_lateral_accel", "mount_height", "mount_pitch", "mount_roll")}
    motion: dict[str, Any] = {
        "stops": _integer(rng, "motion.stops"), "stop_duration": _uniform(rng, "motion.stop_duration"),
        "reversals": _integer(rng, f"{platform}.reversals"), "reversal_length": _uniform(rng, "motion.reversal_length"),
    }
    if platform == "handheld":
        vehicle["half_width"] = 0.3
        vehicle["mount_forward"] = 0.3  # held in front of the walker
        motion.update(swing=_uniform(rng, "handheld.swing"), swing_hz=_uniform(rng, "handheld.swing_hz"),
                      bob=_uniform(rng, "handheld.bob"))
    else:
        motion["vibration"] = _uniform(rng, "robot.vibration")
    budget = _integer(rng, "route.scans")
    cruises = _integer(rng, "route.cruises")
    season = _choice(rng, "season")
    if world == "indoor":
        corridor = _uniform(rng, "indoor.corridor_width")
        featureless = bool(rng.random() < 0.3)
        layout: dict[str, Any] = {
            "corridor_width": corridor,
            "ring_width": _uniform(rng, "indoor.ring_width", low=corridor + 5.5),
            "ceiling_height": _uniform(rng, "indoor.ceiling_height"),
            "bay": _uniform(rng, "indoor.bay", low=10.0 if featureless else None, high=None if featureless else 10.0),
            "cabinets_per_10m": _uniform(rng, "indoor.cabinets_per_10m", high=0.3 if featureless else None),
            "wall_item_spacing": _uniform(rng, "indoor.wall_item_spacing", low=15.0 if featureless else None,
                                          high=None if featureless else 8.0),
            "glass_share": _maybe(rng, 0.5, _uniform(rng, "indoor.glass_share")),
            "people": int(_maybe(rng, 0.6, _integer(rng, "indoor.people"))),
        }
        # One lap within the scan budget where the range allows it; long featureless rings otherwise.
        lap_fit = vehicle["max_speed"] * budget / rate / 2 - layout["ring_width"]
        ring = rng.uniform(0.7, 1.0) * lap_fit if not featureless else rng.uniform(60.0, 120.0)
        layout["ring_length"] = float(np.round(np.clip(ring, *RANDOM_RANGES["indoor.ring_length"]), 4))
        layout["hall_length"] = _maybe(rng, 0.4, _uniform(rng, "indoor.hall_length", low=8.0,
                                                          high=max(8.0, layout["ring_length"] - 8.0)))
        vehicle["mount_height"] = float(np.round(min(vehicle["mount_height"], layout["ceiling_height"] - 0.6), 4))
        cruise_offset = _uniform(rng, "route.cruise_offset", high=0.3)
    else:
        block = "orchard" if world == "orchard" else "vineyard"
        layout = {
            "row_spacing": _uniform(rng, f"{block}.row_spacing"),
            "tree_spacing": _uniform(rng, f"{block}.tree_spacing"),
            "tree_height": _uniform(rng, f"{block}.tree_height"),
            "row_length": _uniform(rng, "block.row_length"),
        }
        for key in ("post_spacing", "canopy_density", "grass_density", "grass_height", "ground_roughness",
                    "terrain_relief", "bumps", "slope", "slope_azimuth"):
            layout[key] = _uniform(rng, f"block.{key}")
        layout["missing_trees"] = _maybe(rng, 0.6, _uniform(rng, "block.missing_trees"))
        layout.update(_headland_turns(rng, layout["row_spacing"]))
        if rng.random() < 0.6:
            # Most blocks short enough for the whole route to fit the scan budget (two rows), so
            # the later cruises revisit the first; the rest as long as drawn (the route is cut).
            low, high = RANDOM_RANGES["block.row_length"]
            at_low, at_high = (estimated_duration(world, {**layout, "rows": 2, "row_length": length}, vehicle, cruises)
                               * rate for length in (low, high))
            fit = low + (budget - at_low) / (at_high - at_low) * (high - low)
            layout["row_length"] = float(np.round(np.clip(layout["row_length"], low, max(fit, low)), 4))
        # As many rows as the scan budget allows for the cruises (at least two rows).
        low, high = RANDOM_RANGES["block.rows"]
        layout["rows"] = int(low)
        for candidate in range(int(low) + 1, int(high) + 1):
            if estimated_duration(world, {**layout, "rows": candidate}, vehicle, cruises) * rate <= budget:
                layout["rows"] = candidate
        cruise_offset = _uniform(rng, "route.cruise_offset", low=0.1)
    # Fewer scans than drawn where the whole route is shorter (never under the range's floor).
    full = estimated_duration(world, layout, vehicle, cruises) * rate
    scans = int(min(budget, max(full * 0.95, RANDOM_RANGES["route.scans"][0])))
    return Scenario(
        world=world, season=season, seed=int(seed), sensor=sensor, sensor_setup=setup, cruises=cruises,
        opposite_cruise=bool(rng.random() < 0.5), cruise_offset=cruise_offset, scans=scans, layout=layout,
        vehicle=vehicle, motion=MotionOptions(**motion),
    )
