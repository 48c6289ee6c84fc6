"""Simulated worlds: an apple orchard block and an office floor, as one triangle mesh each.

A :class:`World` is a triangle soup with a material id per triangle, the analytic terrain the
vehicle drives on, the obstacles a route must keep clear of, and the geometry the route
builders need (aisle positions, corridor ring).  The layout comes from a seed through
separate random streams (layout, canopy, season, clutter), so the orchard's trunks, posts,
wires and landmarks are identical in every season and only the canopy changes.

Open3D is imported only when a ray-casting scene is built (:meth:`World.raycasting_scene`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam.errors import LoopmapError
from slam.simulator import mesh

# ---------------------------------------------------------------------------------------------
# Materials


@dataclass(frozen=True)
class Material:
    """How a surface answers a 905 nm laser.

    ``reflectivity``: diffuse reflectance (Velodyne-style calibrated intensity / 100; > 1 for
    retro-reflectors); ``specular``: exponent of the incidence-angle falloff (1 = Lambertian,
    larger = shiny, returns mostly at normal incidence); ``transmittance``: probability that the
    beam passes through (glass) and the next surface behind answers instead.
    """

    name: str
    reflectivity: float
    specular: float = 1.0
    transmittance: float = 0.0


MATERIALS: tuple[Material, ...] = (
    Material("soil", 0.22),
    Material("grass", 0.45),
    Material("trunk", 0.32),
    Material("branch", 0.35),
    Material("leaf", 0.50),
    Material("fruit", 0.62),
    Material("post", 0.40),
    Material("wire", 0.60, specular=3.0),
    Material("sheet_metal", 0.70, specular=4.0),
    Material("plastic", 0.42),
    Material("wood", 0.38),
    Material("stone", 0.30),
    Material("retroreflector", 2.2, specular=0.5),
    Material("floor", 0.28, specular=1.5),
    Material("ceiling", 0.85),
    Material("painted_wall", 0.80),
    Material("glass", 0.06, specular=6.0, transmittance=0.85),
    Material("metal", 0.60, specular=4.0),
    Material("concrete", 0.50),
    Material("cabinet", 0.55, specular=2.0),
    Material("furniture", 0.45),
    Material("lamp", 0.90),
    Material("clothing", 0.35),  # people walking (not in any mesh: cast per sweep)
)
MATERIAL_IDS: dict[str, int] = {m.name: i for i, m in enumerate(MATERIALS)}
SOIL, GRASS, TRUNK, BRANCH, LEAF, FRUIT, POST, WIRE = (MATERIAL_IDS[n] for n in
    ("soil", "grass", "trunk", "branch", "leaf", "fruit", "post", "wire"))
SHEET_METAL, PLASTIC, WOOD, STONE, RETRO = (MATERIAL_IDS[n] for n in
    ("sheet_metal", "plastic", "wood", "stone", "retroreflector"))
FLOOR, CEILING, PAINTED_WALL, GLASS, METAL, CONCRETE, CABINET, FURNITURE, LAMP = (MATERIAL_IDS[n] for n in
    ("floor", "ceiling", "painted_wall", "glass", "metal", "concrete", "cabinet", "furniture", "lamp"))

# What a season may change; everything else in an orchard is the same in every season.
CANOPY_MATERIALS = (BRANCH, LEAF, FRUIT)

WORLDS = ("orchard", "vineyard", "indoor")
WALL_THICKNESS = 0.15  # indoor partition and corridor walls (m)
PILLAR_PROTRUSION = 0.275  # how far an indoor pillar stands out of the corridor wall face (m)
SEASONS = ("spring", "summer", "autumn")

# Independent random streams per purpose: adding a season's fruit must not move a trunk.
STREAM_LAYOUT, STREAM_CANOPY, STREAM_SEASON, STREAM_CLUTTER, STREAM_GROUND = 1, 2, 3, 4, 5
STREAM_MISSING, STREAM_HALL, STREAM_GLASS = 6, 7, 8
TURN_STYLES = ("u", "bulb", "three-point")


def material_table() -> dict[str, np.ndarray]:
    """Per-material arrays indexed by material id (what the sensor model vectorises over)."""
    return {
        "reflectivity": np.array([m.reflectivity for m in MATERIALS], dtype=np.float64),
        "specular": np.array([m.specular for m in MATERIALS], dtype=np.float64),
        "transmittance": np.array([m.transmittance for m in MATERIALS], dtype=np.float64),
    }


# ---------------------------------------------------------------------------------------------
# Terrain


@dataclass(frozen=True)
class Terrain:
    """Smooth analytic ground ``z = h(x, y)``: a gentle plane plus a few sinusoid undulations.

    The vehicle's height, roll and pitch come from ``height``/``gradient``; the ground mesh is
    this function sampled on a fine grid, so wheels and mesh agree to millimetres.
    """

    slope: tuple[float, float] = (0.0, 0.0)
    amplitudes: tuple[float, ...] = ()
    wavevectors: tuple[tuple[float, float], ...] = ()
    phases: tuple[float, ...] = ()

    @staticmethod
    def random(rng: np.random.Generator, relief: float, bumps: float = 1.0) -> Terrain:
        """Gentle field slope (~1 %) plus long swells and short bumps, scaled by ``relief``
        (the short bumps, which pitch and roll the vehicle, once more by ``bumps``)."""
        if relief <= 0:
            return Terrain()
        # (amplitude m, wavelength m) pairs: long swells and short tractor-rut bumps.
        components = [(0.35, 45.0), (0.2, 28.0), (0.06, 9.0), (0.03, 5.5), (0.02, 3.8)]
        amplitudes, wavevectors, phases = [], [], []
        for index, (amplitude, wavelength) in enumerate(components):
            direction = rng.uniform(0, np.pi)
            k = 2 * np.pi / (wavelength * rng.uniform(0.85, 1.15))
            scale = bumps if index >= 2 else 1.0
            amplitudes.append(relief * amplitude * rng.uniform(0.7, 1.3) * scale)
            wavevectors.append((k * np.cos(direction), k * np.sin(direction)))
            phases.append(rng.uniform(0, 2 * np.pi))
        slope = tuple(relief * rng.normal(0.0, 0.008, size=2))
        return Terrain((float(slope[0]), float(slope[1])), tuple(amplitudes), tuple(wavevectors), tuple(phases))

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        z = self.slope[0] * x + self.slope[1] * y
        for a, (kx, ky), phi in zip(self.amplitudes, self.wavevectors, self.phases):
            z = z + a * np.sin(kx * x + ky * y + phi)
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        gx = np.full_like(x + y, self.slope[0])
        gy = np.full_like(x + y, self.slope[1])
        for a, (kx, ky), phi in zip(self.amplitudes, self.wavevectors, self.phases):
            c = a * np.cos(kx * x + ky * y + phi)
            gx = gx + c * kx
            gy = gy + c * ky
        return gx, gy

    def to_json(self) -> dict[str, Any]:
        return {"slope": list(self.slope), "amplitudes": list(self.amplitudes),
                "wavevectors": [list(k) for k in self.wavevectors], "phases": list(self.phases)}


# ---------------------------------------------------------------------------------------------
# Layout configuration


class OrchardLayout(BaseModel):
    """A dwarf high-density apple block: tree rows along +y, aisles between them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rows: int = Field(6, ge=1, le=80, description="tree rows")
    row_length: float = Field(40.0, ge=6.0, le=1000.0, description="length of a row (m)")
    row_spacing: float = Field(3.5, ge=2.2, le=8.0, description="distance between rows (m)")
    tree_spacing: float = Field(1.0, ge=0.4, le=5.0, description="distance between trees in a row (m)")
    post_spacing: float = Field(10.0, ge=3.0, le=50.0, description="trellis post interval (m)")
    tree_height: float = Field(3.2, ge=1.5, le=6.0, description="mean tree height (m)")
    headland: float | None = Field(None, ge=6.0, le=60.0,
                                   description="headland depth at each row end (m; default: room for the turns and landmarks)")
    side_margin: float = Field(3.0, ge=1.5, le=30.0, description="space beside the outer aisles (m)")
    terrain_relief: float = Field(1.0, ge=0.0, le=3.0, description="scale of ground undulation")
    grass_density: float = Field(3.0, ge=0.0, le=30.0, description="grass tufts per m^2")
    ground_roughness: float = Field(0.03, ge=0.0, le=0.2, description="clods and ruts on the ground, std (m)")
    turn_radius: float | None = Field(None, ge=0.8, description="headland turn radius (default: row_spacing / 2)")
    aisle_overshoot: float = Field(1.5, ge=0.5, le=10.0, description="drive past the row ends before turning (m)")
    turn_transition: float = Field(1.0, ge=0.0, le=5.0, description="clothoid length easing into and out of turns (m)")
    turn_style: str = Field("u", description="headland turns: u (U-turn), bulb (omega) or three-point (with reversing)")
    landmarks: bool = Field(True, description="sheds, bins, trailer, tank in the headlands, a fence round the block")
    crop: str = Field("apple", description="apple (tall spindle trees) or vine (trellised hedge)")
    missing_trees: float = Field(0.0, ge=0.0, le=0.5, description="share of tree positions left empty")
    canopy_density: float = Field(1.0, ge=0.2, le=1.5, description="scale of the season's leaf share")
    grass_height: float = Field(1.0, ge=0.1, le=4.0, description="scale of grass and weed heights (1: 5-20 cm tufts)")
    slope: float | None = Field(None, ge=0.0, le=15.0, description="field slope (deg; default: a gentle random one)")
    slope_azimuth: float = Field(0.0, ge=-180.0, le=360.0, description="downhill direction of the slope (deg from +x)")
    bumps: float = Field(1.0, ge=0.0, le=5.0, description="scale of the short bumps that pitch and roll the vehicle")

    @model_validator(mode="after")
    def _check_turns(self) -> OrchardLayout:
        if self.turn_style not in TURN_STYLES:
            raise ValueError(f"turn_style must be one of {', '.join(TURN_STYLES)}")
        if self.crop not in CROPS:
            raise ValueError(f"crop must be one of {', '.join(CROPS)}")
        if self.turn_style == "u" and self.turn_radius is not None and self.turn_radius > self.row_spacing / 2 + 1e-9:
            raise ValueError("turn_radius must be at most row_spacing / 2 for U-turns into the next aisle "
                             "(bulb and three-point turns take larger radii)")
        if self.headland is not None and self.headland < self.min_headland - 1e-9:
            raise ValueError(f"headland must be at least {self.min_headland:.1f} m for these turns"
                             f"{' and the landmarks' if self.landmarks else ''}")
        return self

    @property
    def turn_clearance(self) -> float:
        """How far past the row ends the turns reach (vehicle half width included): an omega
        loop for U- and bulb turns (the opposite cruise turns round with one), a quarter turn
        for three-point turns."""
        radius = self.resolved_turn_radius
        if self.turn_style == "three-point":
            return self.aisle_overshoot + radius + self.turn_transition / 2 + 1.0
        return self.aisle_overshoot + (1 + np.sqrt(3.0)) * radius + self.turn_transition / 2 + 0.8

    @property
    def landmark_depth(self) -> float:
        """Distance of the headland landmarks' centres from the row ends."""
        return self.turn_clearance + 2.8

    @property
    def min_headland(self) -> float:
        return self.landmark_depth + 2.1 if self.landmarks else self.turn_clearance + 0.3

    @property
    def resolved_headland(self) -> float:
        return self.headland if self.headland is not None else float(np.ceil(self.min_headland))

    @property
    def resolved_side_margin(self) -> float:
        """Bulb and three-point turns swing out (or back up) up to a turn radius beside the
        outer aisles: the block is widened for them where ``side_margin`` is narrower."""
        if self.turn_style == "u":
            return self.side_margin
        return max(self.side_margin, self.resolved_turn_radius + self.turn_transition / 2 + 0.8)

    @property
    def resolved_turn_radius(self) -> float:
        return self.turn_radius if self.turn_radius is not None else self.row_spacing / 2

    @property
    def aisle_x(self) -> np.ndarray:
        """x of every aisle centre: one outside each outer row and one between each pair."""
        return (np.arange(self.rows + 1) - 0.5) * self.row_spacing

    @property
    def driven_aisles(self) -> np.ndarray:
        """The aisles a cruise drives: an even count, so each cruise ends at its start headland."""
        aisles = self.aisle_x
        return aisles if len(aisles) % 2 == 0 else aisles[:-1]


class VineyardLayout(OrchardLayout):
    """A trellised vineyard block: the orchard's layout with vine rows (narrower, lower, denser)."""

    rows: int = Field(6, ge=1, le=80, description="vine rows")
    row_spacing: float = Field(2.8, ge=2.2, le=8.0, description="distance between rows (m)")
    tree_spacing: float = Field(1.2, ge=0.4, le=5.0, description="distance between vines in a row (m)")
    post_spacing: float = Field(6.0, ge=3.0, le=50.0, description="trellis post interval (m)")
    tree_height: float = Field(1.9, ge=1.2, le=3.0, description="top of the canopy (m)")
    crop: str = Field("vine", description="apple (tall spindle trees) or vine (trellised hedge)")


class IndoorLayout(BaseModel):
    """An office floor: a rectangular ring of corridors around a core, offices outside."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ring_length: float = Field(60.0, ge=16.0, le=400.0, description="long corridors, centreline (m)")
    ring_width: float = Field(24.0, ge=10.0, le=200.0, description="short corridors, centreline (m)")
    corridor_width: float = Field(2.4, ge=1.5, le=6.0, description="corridor width wall to wall (m)")
    ceiling_height: float = Field(2.8, ge=2.2, le=6.0, description="ceiling height (m)")
    bay: float = Field(7.2, ge=3.0, le=15.0, description="structural grid: pillars and doors (m)")
    room_depth: float = Field(5.0, ge=2.5, le=15.0, description="depth of offices and core rooms (m)")
    cabinets_per_10m: float = Field(1.0, ge=0.0, le=6.0, description="cabinets along corridor walls")
    turn_transition: float = Field(0.6, ge=0.0, le=3.0, description="clothoid length easing into and out of turns (m)")
    wall_item_spacing: float = Field(4.0, ge=1.0, le=100.0,
                                     description="mean distance between small wall items (m; large: featureless walls)")
    glass_share: float = Field(0.0, ge=0.0, le=1.0, description="share of office-front bays walled in glass")
    hall_length: float = Field(0.0, ge=0.0, le=200.0,
                               description="an open hall instead of offices along the north corridor (m, 0: none)")
    people: int = Field(0, ge=0, le=40, description="people walking the corridors (moving, cast per sweep)")

    @model_validator(mode="after")
    def _check_core(self) -> IndoorLayout:
        if self.ring_width - self.corridor_width < 2 * 2.5:
            raise ValueError("ring_width too small for the core rooms (need >= corridor_width + 5 m)")
        return self

    @property
    def corner_radius(self) -> float:
        return min(0.9, self.corridor_width / 2 - 0.3)

    @property
    def max_item_depth(self) -> float:
        """Deepest cabinet or wall item allowed: keeps 1.2 m of a corridor free in the middle."""
        return min(0.46, (self.corridor_width - WALL_THICKNESS) / 2 - 0.6)

    @property
    def clear_width(self) -> float:
        """Free corridor width between the deepest wall items on both sides (m)."""
        return self.corridor_width - WALL_THICKNESS - 2 * max(self.max_item_depth, PILLAR_PROTRUSION)


@dataclass
class World:
    """One simulated environment, ready to be ray-cast."""

    name: str
    season: str | None
    seed: int
    layout: BaseModel
    vertices: np.ndarray  # (V,3) float32
    triangles: np.ndarray  # (T,3) uint32
    triangle_material: np.ndarray  # (T,) uint8
    terrain: Terrain
    obstacles: np.ndarray  # (M,3): x, y, radius: what a route must keep clear of
    bounds: tuple[float, float, float, float]  # fenced / walled area: xmin, ymin, xmax, ymax
    _scene: Any = field(default=None, repr=False)

    @property
    def triangle_count(self) -> int:
        return len(self.triangles)

    def raycasting_scene(self) -> Any:
        """The Open3D ``RaycastingScene`` (built once, one geometry: primitive id = triangle)."""
        if self._scene is None:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(self.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(self.triangles, dtype=np.uint32)),
            )
            self._scene = scene
        return self._scene

    def submesh(self, materials: tuple[int, ...] | list[int], exclude: bool = False) -> np.ndarray:
        """Triangle corner coordinates (K,3,3) of the triangles made of (or not of) ``materials``."""
        selected = np.isin(self.triangle_material, materials)
        if exclude:
            selected = ~selected
        return self.vertices[self.triangles[selected]]

    def material_counts(self) -> dict[str, int]:
        counts = np.bincount(self.triangle_material, minlength=len(MATERIALS))
        return {MATERIALS[i].name: int(c) for i, c in enumerate(counts) if c}


def footprint(center: np.ndarray, size_xy: tuple[float, float], yaw: float = 0.0, spacing: float = 0.1) -> np.ndarray:
    """Obstacle samples (K,3: x, y, radius) along the outline of a yawed rectangle."""
    half_x, half_y = size_xy[0] / 2, size_xy[1] / 2
    nx, ny = max(int(np.ceil(2 * half_x / spacing)), 1), max(int(np.ceil(2 * half_y / spacing)), 1)
    edge_x = np.linspace(-half_x, half_x, nx + 1)
    edge_y = np.linspace(-half_y, half_y, ny + 1)
    local = np.concatenate([
        np.column_stack([edge_x, np.full_like(edge_x, -half_y)]),
        np.column_stack([edge_x, np.full_like(edge_x, half_y)]),
        np.column_stack([np.full_like(edge_y, -half_x), edge_y]),
        np.column_stack([np.full_like(edge_y, half_x), edge_y]),
    ])
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(center, dtype=np.float64)[None, :2]
    return np.column_stack([xy, np.zeros(len(xy))])


def _rng(seed: int, stream: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, stream, *extra])


# ---------------------------------------------------------------------------------------------
# Orchard


@dataclass(frozen=True)
class SeasonCanopy:
    """What a season does to the canopy (layout untouched)."""

    leaf_fraction: float  # share of the tree's potential leaf clusters that are out
    leaf_size: float  # mean leaf-cluster radius (m)
    fruit_per_tree: tuple[int, int] = (0, 0)
    removed_fraction: float = 0.0  # trees cut back to the trunk stub (replanting gaps)
    pruned_fraction: float = 0.0  # trees with the top cut off and a thinned canopy


SEASON_CANOPY: dict[str, SeasonCanopy] = {
    "spring": SeasonCanopy(leaf_fraction=0.3, leaf_size=0.05),
    "summer": SeasonCanopy(leaf_fraction=0.8, leaf_size=0.09),
    "autumn": SeasonCanopy(leaf_fraction=0.55, leaf_size=0.08, fruit_per_tree=(20, 45),
                           removed_fraction=0.05, pruned_fraction=0.12),
}
MAX_LEAF_CLUSTERS_PER_TREE = 260


@dataclass(frozen=True)
class CropShape:
    """Per-crop ranges of the plant geometry (each drawn per plant from the layout stream)."""

    stub_height: tuple[float, float]  # trunk height where the canopy starts (m)
    canopy_radius: tuple[float, float]  # across the row at the bottom of the canopy (m)
    elongation: tuple[float, float]  # along the row / across
    profile: tuple[float, float]  # canopy profile exponent: 1 cone, larger = straighter hedge
    post_height: tuple[float, float]  # line post, anchor post (m above ground)
    wire_heights: tuple[float, ...]  # the lowest one carries the drip hose


CROPS: dict[str, CropShape] = {
    "apple": CropShape((0.55, 0.8), (0.38, 0.58), (1.0, 1.35), (1.2, 2.8), (3.3, 3.6), (0.55, 1.2, 1.8, 2.4, 3.0)),
    # Vertical shoot positioning: a cordon at ~0.9 m, the shoots tied up between catch wires.
    "vine": CropShape((0.8, 1.0), (0.22, 0.32), (2.0, 3.0), (4.0, 7.0), (2.0, 2.2), (0.5, 0.9, 1.3, 1.7)),
}


def _orchard_bounds(layout: OrchardLayout) -> tuple[float, float, float, float]:
    aisles = layout.aisle_x
    return (float(aisles[0] - layout.resolved_side_margin), -layout.resolved_headland,
            float(aisles[-1] + layout.resolved_side_margin), layout.row_length + layout.resolved_headland)


def _ground(builder: mesh.MeshBuilder, terrain: Terrain, bounds: tuple[float, float, float, float],
            margin: float, step: float, roughness: float = 0.0, rng: np.random.Generator | None = None) -> None:
    """The ground mesh: the terrain on a grid, plus ``roughness`` (m, std) of clods and ruts.

    The vehicle rides on the smooth terrain (its tyres and suspension swallow clods); the
    roughness is what the laser sees.  It matters: on a perfectly smooth surface the rings a
    spinning LiDAR draws on the ground look the same from every position, and pull
    scan-matching toward standing still.
    """
    xs = np.arange(bounds[0] - margin, bounds[2] + margin + step / 2, step)
    ys = np.arange(bounds[1] - margin, bounds[3] + margin + step / 2, step)
    gx, gy = np.meshgrid(xs, ys)
    heights = terrain.height(gx, gy)
    if roughness > 0 and rng is not None:
        heights = heights + rng.normal(0.0, roughness, heights.shape)  # independent per grid node
    builder.add(mesh.height_grid(xs, ys, heights), SOIL)


def _on_ground(terrain: Terrain, xy: np.ndarray, z: np.ndarray | float = 0.0) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([xy, terrain.height(xy[:, 0], xy[:, 1]) + z])


def _ground_clutter(builder: mesh.MeshBuilder, terrain: Terrain, rng: np.random.Generator,
                    area: tuple[float, float, float, float], density: float,
                    height_range: tuple[float, float], material: int = GRASS, scale: float = 1.0) -> None:
    """Grass/weed tufts scattered uniformly over a rectangle (heights drawn from ``height_range`` x ``scale``)."""
    x0, y0, x1, y1 = area
    n = int(rng.poisson(max(density, 0.0) * max(x1 - x0, 0) * max(y1 - y0, 0)))
    if n == 0:
        return
    xy = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
    bases = _on_ground(terrain, xy, -0.02)
    heights = rng.uniform(*height_range, n) * scale
    widths = rng.uniform(0.04, 0.12, n)
    leans = rng.normal(0.0, 0.04, (n, 2))
    builder.add(mesh.tufts(bases, heights, widths, leans, rng.uniform(0, 2 * np.pi, n)), material)


def _fence(builder: mesh.MeshBuilder, terrain: Terrain, corners: np.ndarray, rng: np.random.Generator,
           post_interval: float = 2.5) -> np.ndarray:
    """Wooden post-and-rail fence along a closed polygon; returns the post positions (for obstacles)."""
    posts = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        length = float(np.linalg.norm(b - a))
        n = max(int(np.ceil(length / post_interval)), 1)
        t = np.arange(n) / n
        posts.append(a[None, :] + t[:, None] * (b - a)[None, :])
    posts_xy = np.concatenate(posts)
    posts_xy = posts_xy + rng.normal(0.0, 0.03, posts_xy.shape)
    base = _on_ground(terrain, posts_xy, -0.2)
    heights = rng.uniform(1.5, 1.7, len(base))
    top = base + np.column_stack([np.zeros((len(base), 2)), heights + 0.2])
    builder.add(mesh.cylinders(base, top, 0.06, 0.055, sides=6), WOOD)
    following = np.roll(base, -1, axis=0)
    for rail_height in (0.45, 1.05, 1.45):
        offset = np.array([0.0, 0.0, 0.2 + rail_height])
        builder.add(mesh.cylinders(base + offset, following + offset, 0.025, sides=4, caps=False), WOOD)
    return posts_xy


def _shed(builder: mesh.MeshBuilder, terrain: Terrain, center: np.ndarray, yaw: float) -> None:
    """Sheet-metal machinery shed with an open front and a pitched roof."""
    width, depth, wall_height = 4.2, 3.0, 2.5
    z0 = float(terrain.height(center[0], center[1])) - 0.3
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])

    def at(local_xy: np.ndarray) -> np.ndarray:
        return center[None, :] + (rot @ np.asarray(local_xy, dtype=np.float64).reshape(-1, 2).T).T

    thick = 0.08
    h = wall_height + 0.3
    walls = [  # (local centre, size) : back wall, two side walls, half-open front
        ((0.0, depth / 2), (width, thick, h)),
        ((-width / 2, 0.0), (thick, depth, h)),
        ((width / 2, 0.0), (thick, depth, h)),
        ((-width / 2 + 0.6, -depth / 2), (1.2, thick, h)),
    ]
    centers = np.array([[*at(lc)[0], z0 + h / 2] for lc, _ in walls])
    sizes = np.array([size for _, size in walls])
    builder.add(mesh.boxes(centers, sizes, yaw), SHEET_METAL)
    # Pitched roof: two slanted panels meeting over the centre line (along local x).
    ridge = 0.7
    roof = np.array([
        [[-width / 2 - 0.2, -depth / 2 - 0.2, 0], [width / 2 + 0.2, -depth / 2 - 0.2, 0], [width / 2 + 0.2, 0, ridge], [-width / 2 - 0.2, 0, ridge]],
        [[-width / 2 - 0.2, depth / 2 + 0.2, 0], [width / 2 + 0.2, depth / 2 + 0.2, 0], [width / 2 + 0.2, 0, ridge], [-width / 2 - 0.2, 0, ridge]],
    ])
    roof_xy = at(roof[..., :2].reshape(-1, 2)).reshape(2, 4, 2)
    roof_vertices = np.concatenate([roof_xy, z0 + h + roof[..., 2:3]], axis=-1)
    builder.add((roof_vertices, np.array([[0, 1, 2], [0, 2, 3]])), SHEET_METAL)
    # A reflective safety sign on the side wall: a bright intensity landmark.
    sign = at(np.array([[width / 2 + 0.06, -0.5]]))[0]
    builder.add(mesh.boxes(np.array([[*sign, z0 + 1.8]]), np.array([[0.02, 0.5, 0.35]]), yaw), RETRO)


def _bins(builder: mesh.MeshBuilder, terrain: Terrain, center: np.ndarray, rng: np.random.Generator) -> None:
    """A stack of wooden fruit bins (1.2 m cubes), two to three high."""
    columns = rng.integers(2, 4)
    depth_count = rng.integers(1, 3)
    yaw = rng.normal(0.0, 0.05)
    z0 = float(terrain.height(center[0], center[1])) - 0.1
    cubes = []
    for i in range(columns):
        for j in range(depth_count):
            levels = rng.integers(1, 4)
            for k in range(levels):
                cubes.append([center[0] + (i - (columns - 1) / 2) * 1.25 + rng.normal(0, 0.03),
                              center[1] + (j - (depth_count - 1) / 2) * 1.25 + rng.normal(0, 0.03),
                              z0 + 0.6 + k * 1.2])
    builder.add(mesh.boxes(np.array(cubes), np.array([1.2, 1.2, 1.15]), yaw), WOOD)


def _tank(builder: mesh.MeshBuilder, terrain: Terrain, center: np.ndarray) -> None:
    """Irrigation water tank on a concrete pad, with a ladder."""
    z0 = float(terrain.height(center[0], center[1]))
    builder.add(mesh.cylinders(np.array([[*center, z0 - 0.3]]), np.array([[*center, z0 + 0.25]]), 1.5, sides=16), STONE)
    builder.add(mesh.cylinders(np.array([[*center, z0 + 0.2]]), np.array([[*center, z0 + 2.6]]), 1.2, sides=20), PLASTIC)
    rails = np.array([[center[0] + 1.25, center[1] + dy, z0 + 0.2] for dy in (-0.2, 0.2)])
    builder.add(mesh.cylinders(rails, rails + [0.0, 0.0, 2.6], 0.02, sides=4), METAL)


def _trailer(builder: mesh.MeshBuilder, terrain: Terrain, center: np.ndarray, yaw: float) -> None:
    """A flat-bed bin trailer on four wheels with a drawbar."""
    z0 = float(terrain.height(center[0], center[1]))
    builder.add(mesh.boxes(np.array([[*center, z0 + 0.75]]), np.array([3.0, 1.6, 0.12]), yaw), METAL)
    c, s = np.cos(yaw), np.sin(yaw)
    wheels = []
    for lx in (-0.9, 0.9):
        for ly in (-0.85, 0.85):
            wheels.append([center[0] + c * lx - s * ly, center[1] + s * lx + c * ly])
    wheels = np.array(wheels)
    axis = np.array([-s, c, 0.0]) * 0.12
    hub = np.column_stack([wheels, np.full(4, z0 + 0.33)])
    builder.add(mesh.cylinders(hub - axis, hub + axis, 0.33, sides=10), PLASTIC)
    bar_start = np.array([[center[0] + c * 1.5, center[1] + s * 1.5, z0 + 0.6]])
    builder.add(mesh.cylinders(bar_start, bar_start + [c * 1.2, s * 1.2, -0.15], 0.04, sides=4), METAL)


def _portable_toilet(builder: mesh.MeshBuilder, terrain: Terrain, center: np.ndarray, yaw: float) -> None:
    z0 = float(terrain.height(center[0], center[1])) - 0.05
    builder.add(mesh.boxes(np.array([[*center, z0 + 1.15]]), np.array([1.1, 1.15, 2.3]), yaw), PLASTIC)


def _canopy_profile(zeta: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Canopy radius (fraction of the bottom radius) at relative height ``zeta`` in [0, 1]:
    ``1 - zeta**shape`` -- a cone for shape 1, a full spindle with a rounded top for larger."""
    return 1.0 - np.clip(zeta, 0.0, 1.0) ** shape


def _sample_canopy_heights(u: np.ndarray, shape: np.ndarray, grid: int = 64) -> np.ndarray:
    """Relative heights (trees, n) with density ~ canopy cross-section, from uniforms ``u``."""
    levels = np.linspace(0.0, 1.0, grid)
    density = _canopy_profile(levels[None, :], shape[:, None]) ** 2
    cdf = np.cumsum(density, axis=1)
    cdf /= cdf[:, -1:]
    # Inverse CDF on the grid (per tree), then linear interpolation inside the cell.
    cell = np.clip((cdf[:, None, :] < u[..., None]).sum(axis=-1), 1, grid - 1)
    lower = np.take_along_axis(cdf, cell - 1, axis=1)
    upper = np.take_along_axis(cdf, cell, axis=1)
    fraction = np.clip((u - lower) / np.maximum(upper - lower, 1e-12), 0.0, 1.0)
    return (cell - 1 + fraction) / (grid - 1)


def build_orchard(layout: OrchardLayout, season: str, seed: int, name: str = "orchard") -> World:
    """The orchard (or vineyard) block: terrain, trees (trunk, leader, scaffolds, canopy), trellis, headlands."""
    if season not in SEASON_CANOPY:
        raise LoopmapError(f"unknown season {season!r}; expected one of {', '.join(SEASONS)}")
    crop = CROPS[layout.crop]
    layout_rng = _rng(seed, STREAM_LAYOUT)
    canopy_rng = _rng(seed, STREAM_CANOPY)
    season_rng = _rng(seed, STREAM_SEASON, SEASONS.index(season))
    clutter_rng = _rng(seed, STREAM_CLUTTER)
    terrain = Terrain.random(layout_rng, layout.terrain_relief, layout.bumps)
    if layout.slope is not None:
        # A field on a hillside: the plane replaces the gentle random slope (swells stay).
        gradient = np.tan(np.deg2rad(layout.slope))
        azimuth = np.deg2rad(layout.slope_azimuth)
        terrain = replace(terrain, slope=(float(-gradient * np.cos(azimuth)), float(-gradient * np.sin(azimuth))))
    bounds = _orchard_bounds(layout)
    builder = mesh.MeshBuilder()
    _ground(builder, terrain, bounds, margin=25.0, step=0.5, roughness=layout.ground_roughness,
            rng=_rng(seed, STREAM_GROUND))
    obstacles: list[np.ndarray] = []

    # --- trees (layout stream: identical in every season) ---
    row_x = np.arange(layout.rows) * layout.row_spacing
    trees_per_row = max(int(round(layout.row_length / layout.tree_spacing)), 1)
    tree_y = (np.arange(trees_per_row) + 0.5) * (layout.row_length / trees_per_row)
    tx, ty = np.meshgrid(row_x, tree_y, indexing="ij")
    n_trees = tx.size
    tree_xy = np.column_stack([tx.ravel() + layout_rng.normal(0, 0.03, n_trees),
                               ty.ravel() + layout_rng.uniform(-0.12, 0.12, n_trees)])
    trunk_radius = layout_rng.uniform(0.045, 0.075, n_trees)
    stub_height = layout_rng.uniform(*crop.stub_height, n_trees)
    tree_height = layout.tree_height * layout_rng.uniform(0.85, 1.1, n_trees)
    lean = layout_rng.normal(0.0, 0.03, (n_trees, 2))  # metres of lean per metre of height
    # Across the row, at the bottom; growers keep narrow plantings narrow (pruned to the aisle).
    canopy_radius = layout_rng.uniform(*crop.canopy_radius, n_trees) * min(1.0, (layout.row_spacing - 1.0) / 2.5)
    canopy_elongation = layout_rng.uniform(*crop.elongation, n_trees)  # along the row (fruit wall)
    canopy_shape = layout_rng.uniform(*crop.profile, n_trees)  # profile exponent: 1 cone, larger = fuller spindle
    vigor = layout_rng.uniform(0.7, 1.3, n_trees)
    n_branches = layout_rng.integers(4, 9, n_trees)

    # Gaps in the rows (dead or never planted): nothing stands there, in every season.
    absent = (_rng(seed, STREAM_MISSING).random(n_trees) < layout.missing_trees) if layout.missing_trees > 0 \
        else np.zeros(n_trees, dtype=bool)
    ground_z = terrain.height(tree_xy[:, 0], tree_xy[:, 1])
    trunk_base = np.column_stack([tree_xy, ground_z - 0.1])
    stub_top = np.column_stack([tree_xy + lean * stub_height[:, None], ground_z + stub_height])
    standing = ~absent
    builder.add(mesh.cylinders(trunk_base[standing], stub_top[standing], trunk_radius[standing],
                               trunk_radius[standing] * 0.85, sides=8), TRUNK)
    obstacles.append(np.column_stack([tree_xy, canopy_radius * 0.8])[standing])

    # Scaffold branches (layout stream), trained mostly along the row.
    branch_tree = np.repeat(np.arange(n_trees), n_branches)
    nb = len(branch_tree)
    branch_zeta = layout_rng.uniform(0.05, 0.8, nb)
    along_row = layout_rng.random(nb) < 0.75
    branch_azimuth = np.where(along_row, np.pi / 2 + np.pi * layout_rng.integers(0, 2, nb), layout_rng.uniform(0, 2 * np.pi, nb))
    branch_azimuth = branch_azimuth + layout_rng.normal(0, 0.35, nb)
    branch_length_factor = layout_rng.uniform(0.7, 1.1, nb)
    branch_rise = layout_rng.uniform(0.05, 0.35, nb)
    branch_radius = layout_rng.uniform(0.012, 0.022, nb)

    # Potential leaf clusters (canopy stream, season-independent): a season shows a prefix.
    n_leaf = MAX_LEAF_CLUSTERS_PER_TREE
    leaf_u = canopy_rng.random((n_trees, n_leaf))
    leaf_radial = canopy_rng.random((n_trees, n_leaf)) ** 0.35  # biased to the outer shell
    leaf_azimuth = canopy_rng.uniform(0, 2 * np.pi, (n_trees, n_leaf))
    leaf_scale = canopy_rng.uniform(0.7, 1.3, (n_trees, n_leaf, 3)) * np.array([1.0, 1.0, 0.6])
    leaf_rotation_seed = int(canopy_rng.integers(0, 2**31))

    # --- season ---
    canopy = SEASON_CANOPY[season]
    removed = (season_rng.random(n_trees) < canopy.removed_fraction) | absent
    pruned = (~removed) & (season_rng.random(n_trees) < canopy.pruned_fraction)
    cut_fraction = np.where(pruned, season_rng.uniform(0.6, 0.8, n_trees), 1.0)
    top_height = stub_height + (tree_height - stub_height) * cut_fraction

    leader_keep = ~removed
    leader_top = np.column_stack([tree_xy + lean * top_height[:, None], ground_z + top_height])
    builder.add(mesh.cylinders(stub_top[leader_keep], leader_top[leader_keep],
                               trunk_radius[leader_keep] * 0.75, 0.012, sides=6), BRANCH)

    span = tree_height - stub_height
    branch_z = stub_height[branch_tree] + branch_zeta * span[branch_tree]
    branch_keep = (~removed[branch_tree]) & (branch_z < top_height[branch_tree] - 0.1)
    local_radius = canopy_radius[branch_tree] * _canopy_profile(branch_zeta, canopy_shape[branch_tree])
    length = branch_length_factor * local_radius * np.where(along_row, canopy_elongation[branch_tree], 1.0)
    origin = np.column_stack([tree_xy[branch_tree] + lean[branch_tree] * branch_z[:, None], ground_z[branch_tree] + branch_z])
    tip = origin + np.column_stack([length * np.cos(branch_azimuth), length * np.sin(branch_azimuth), branch_rise])
    builder.add(mesh.cylinders(origin[branch_keep], tip[branch_keep], branch_radius[branch_keep],
                               branch_radius[branch_keep] * 0.4, sides=5, caps=False), BRANCH)

    # Leaf clusters: the first k potential clusters of each tree, size set by the season.
    leaf_fraction = min(canopy.leaf_fraction * layout.canopy_density, 1.0)
    leaf_count = np.where(removed, 0, np.round(n_leaf * leaf_fraction * np.minimum(vigor, 1.0 / leaf_fraction)))
    leaf_count = np.where(pruned, np.round(leaf_count * 0.6), leaf_count).astype(np.int64)
    # Relative height in the canopy, denser where the canopy is wider (inverse CDF per tree).
    zeta = _sample_canopy_heights(leaf_u, canopy_shape)
    leaf_z = stub_height[:, None] + 0.1 + zeta * (span[:, None] - 0.1)
    radius_at = canopy_radius[:, None] * _canopy_profile(zeta, canopy_shape[:, None]) * leaf_radial
    leaf_local = np.stack([radius_at * np.cos(leaf_azimuth),
                           radius_at * np.sin(leaf_azimuth) * canopy_elongation[:, None]], axis=-1)
    leaf_xy = tree_xy[:, None, :] + lean[:, None, :] * leaf_z[..., None] + leaf_local
    shown = (np.arange(n_leaf)[None, :] < leaf_count[:, None]) & (leaf_z < top_height[:, None] + 0.1)
    leaf_centers = np.concatenate([leaf_xy, (ground_z[:, None] + leaf_z)[..., None]], axis=-1)[shown]
    leaf_sizes = leaf_scale[shown] * canopy.leaf_size
    rotations = mesh.random_rotations(np.random.default_rng(leaf_rotation_seed), int(shown.size))
    rotations = rotations.reshape(n_trees, n_leaf, 3, 3)[shown]
    builder.add(mesh.instances(mesh.OCTAHEDRON_VERTICES, mesh.OCTAHEDRON_TRIANGLES, leaf_centers, leaf_sizes, rotations), LEAF)

    if canopy.fruit_per_tree[1] > 0:
        fruit_count = np.where(removed, 0, season_rng.integers(*canopy.fruit_per_tree, n_trees))
        fruit_tree = np.repeat(np.arange(n_trees), fruit_count)
        nf = len(fruit_tree)
        fz = 0.8 * season_rng.random(nf) ** 1.5  # fruit hangs mostly low in the canopy
        fruit_height = stub_height[fruit_tree] + 0.15 + fz * (np.minimum(top_height, tree_height)[fruit_tree] - stub_height[fruit_tree] - 0.15)
        fr = canopy_radius[fruit_tree] * _canopy_profile(fz, canopy_shape[fruit_tree]) * season_rng.random(nf) ** 0.2
        fa = season_rng.uniform(0, 2 * np.pi, nf)
        fruit_xy = tree_xy[fruit_tree] + lean[fruit_tree] * fruit_height[:, None] + np.column_stack(
            [fr * np.cos(fa), fr * np.sin(fa) * canopy_elongation[fruit_tree]])
        fruit_centers = np.column_stack([fruit_xy, ground_z[fruit_tree] + fruit_height])
        builder.add(mesh.instances(mesh.ICOSAHEDRON_VERTICES, mesh.ICOSAHEDRON_TRIANGLES, fruit_centers,
                                   season_rng.uniform(0.035, 0.045, nf)[:, None]), FRUIT)
        # Windfalls on the ground under the trees.
        fallen_tree = season_rng.integers(0, n_trees, n_trees)
        fallen_xy = tree_xy[fallen_tree] + season_rng.normal(0, 0.4, (n_trees, 2))
        builder.add(mesh.instances(mesh.ICOSAHEDRON_VERTICES, mesh.ICOSAHEDRON_TRIANGLES,
                                   _on_ground(terrain, fallen_xy, 0.02), 0.04), FRUIT)

    # --- trellis: posts every post_spacing, anchor posts at the row ends, wires between ---
    interior = np.arange(layout.post_spacing, layout.row_length - 1.0, layout.post_spacing)
    post_y = np.concatenate([[-0.4], interior, [layout.row_length + 0.4]])
    px, py = np.meshgrid(row_x, post_y, indexing="ij")
    post_xy = np.column_stack([px.ravel() + layout_rng.normal(0, 0.02, px.size), py.ravel()])
    is_end = np.zeros(px.shape, dtype=bool)
    is_end[:, [0, -1]] = True
    is_end = is_end.ravel()
    post_height = np.where(is_end, crop.post_height[1], crop.post_height[0]) + layout_rng.normal(0, 0.03, len(post_xy))
    post_base = _on_ground(terrain, post_xy, -0.5)
    post_centers = post_base + np.column_stack([np.zeros((len(post_xy), 2)), (post_height + 0.5) / 2])
    post_size = np.where(is_end[:, None], [0.14, 0.14, 1.0], [0.1, 0.1, 1.0]) * np.column_stack(
        [np.ones(len(post_xy)), np.ones(len(post_xy)), post_height + 0.5])
    builder.add(mesh.boxes(post_centers, post_size, layout_rng.normal(0, 0.05, len(post_xy))), POST)
    obstacles.append(np.column_stack([post_xy, np.full(len(post_xy), 0.12)]))
    # Row-number plates (retro-reflective) on the end posts, facing the headland.
    end_xy = post_xy[is_end]
    facing = np.where(end_xy[:, 1] < 0, -0.08, 0.08)
    plates = _on_ground(terrain, end_xy + np.column_stack([np.zeros(len(end_xy)), facing]), 1.3)
    builder.add(mesh.boxes(plates, np.array([0.2, 0.02, 0.15])), RETRO)

    grid_xy = post_xy.reshape(layout.rows, len(post_y), 2)
    grid_z = terrain.height(grid_xy[..., 0], grid_xy[..., 1])
    for h in crop.wire_heights:
        starts = np.concatenate([grid_xy[:, :-1], (grid_z[:, :-1] + h)[..., None]], axis=-1).reshape(-1, 3)
        ends = np.concatenate([grid_xy[:, 1:], (grid_z[:, 1:] + h)[..., None]], axis=-1).reshape(-1, 3)
        radius = 0.01 if h < 0.6 else 0.006  # the lowest one carries the drip-irrigation hose
        builder.add(mesh.cylinders(starts, ends, radius, sides=3, caps=False), WIRE if h > 0.6 else PLASTIC)

    # --- ground clutter (clutter stream) ---
    x0, y0, x1, y1 = bounds
    _ground_clutter(builder, terrain, clutter_rng, (x0, y0, x1, y1), layout.grass_density, (0.05, 0.2),
                    scale=layout.grass_height)
    for x in row_x:  # weed strip under each tree row: taller, denser
        _ground_clutter(builder, terrain, clutter_rng, (x - 0.4, -0.3, x + 0.4, layout.row_length + 0.3),
                        layout.grass_density * 3, (0.15, 0.4), scale=layout.grass_height)
    n_stones = int(clutter_rng.poisson(0.05 * (x1 - x0) * (y1 - y0)))
    stone_xy = np.column_stack([clutter_rng.uniform(x0, x1, n_stones), clutter_rng.uniform(y0, y1, n_stones)])
    stone_size = clutter_rng.uniform(0.04, 0.15, n_stones)[:, None] * clutter_rng.uniform(0.6, 1.2, (n_stones, 3))
    builder.add(mesh.instances(mesh.OCTAHEDRON_VERTICES, mesh.OCTAHEDRON_TRIANGLES,
                               _on_ground(terrain, stone_xy, 0.0), stone_size, mesh.random_rotations(clutter_rng, n_stones)), STONE)
    # Prunings lying under the rows.
    n_cut = int(clutter_rng.poisson(0.25 * layout.row_length * layout.rows))
    cut_row = clutter_rng.integers(0, layout.rows, n_cut)
    cut_xy = np.column_stack([row_x[cut_row] + clutter_rng.normal(0, 0.5, n_cut), clutter_rng.uniform(0, layout.row_length, n_cut)])
    cut_dir = clutter_rng.uniform(0, 2 * np.pi, n_cut)
    cut_len = clutter_rng.uniform(0.3, 1.0, n_cut)
    cut_start = _on_ground(terrain, cut_xy, 0.01)
    cut_end = _on_ground(terrain, cut_xy + np.column_stack([np.cos(cut_dir), np.sin(cut_dir)]) * cut_len[:, None], 0.01)
    builder.add(mesh.cylinders(cut_start, cut_end, clutter_rng.uniform(0.01, 0.025, n_cut), sides=4, caps=False), WOOD)

    # --- headlands: landmarks beyond the turning area, fence around the block ---
    band_mid = layout.landmark_depth + 0.5 * (layout.resolved_headland - layout.min_headland)
    landmarks = {
        "near": ["shed", "bins", "trailer"],
        "far": ["tank", "bins", "toilet"],
    } if layout.landmarks else {}
    # x-extent of each landmark (m): they are set side by side with random gaps, never overlapping.
    extent = {"shed": 4.8, "bins": 3.9, "trailer": 5.9, "tank": 3.2, "toilet": 1.4}
    available = (x1 - x0) - 2.0
    for end, items in landmarks.items():
        primary = items[0]  # the shed / the tank: kept even where the block is narrow
        items = [items[i] for i in layout_rng.permutation(len(items))]
        while len(items) > 1 and sum(extent[i] for i in items) > available:
            items.remove(max((i for i in items if i != primary), key=lambda i: extent[i]))
        widths = np.array([extent[i] for i in items])
        gaps = layout_rng.dirichlet(np.ones(len(items) + 1)) * (available - widths.sum())
        lefts = x0 + 1.0 + np.cumsum(gaps[:-1]) + np.concatenate([[0.0], np.cumsum(widths)[:-1]])
        for item, left, item_width in zip(items, lefts, widths):
            cx = float(left + item_width / 2)
            depth = band_mid + layout_rng.uniform(-0.3, 0.3)
            cy = -depth if end == "near" else layout.row_length + depth
            center = np.array([cx, cy])
            yaw = layout_rng.normal(0.0, 0.08)
            if item == "shed":
                _shed(builder, terrain, center, yaw if end == "far" else yaw + np.pi)
                obstacles.append(footprint(center, (4.6, 3.4), yaw))
            elif item == "bins":
                _bins(builder, terrain, center, layout_rng)
                obstacles.append(np.array([[cx, cy, 2.4]]))
            elif item == "trailer":
                _trailer(builder, terrain, center, yaw)
                obstacles.append(footprint(center, (5.7, 1.9), yaw))
            elif item == "tank":
                _tank(builder, terrain, center)
                obstacles.append(np.array([[cx, cy, 1.55]]))
            else:
                _portable_toilet(builder, terrain, center, yaw)
                obstacles.append(footprint(center, (1.1, 1.15), yaw))
    if layout.landmarks:  # an open field has neither landmarks nor a fence round the block
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        fence_posts = _fence(builder, terrain, corners, layout_rng)
        obstacles.append(np.column_stack([fence_posts, np.full(len(fence_posts), 0.1)]))

    vertices, triangles, materials = builder.build()
    return World(name, season, seed, layout, vertices, triangles, materials, terrain,
                 np.concatenate(obstacles), bounds)


# ---------------------------------------------------------------------------------------------
# Indoor


def _wall(builder: mesh.MeshBuilder, a: np.ndarray, b: np.ndarray, height: float, thickness: float,
          openings: list[tuple[float, float, float]], material: int, lintel_material: int | None = None) -> None:
    """A straight wall from ``a`` to ``b`` (2D) with openings ``(distance from a, width, top)``.

    Solid pieces run floor to ceiling; above each opening a lintel closes the wall to the ceiling.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    length = float(np.linalg.norm(b - a))
    direction = (b - a) / length
    yaw = float(np.arctan2(direction[1], direction[0]))
    spans, lintels = [], []
    cursor = 0.0
    for center, width, top in sorted(openings):
        start, end = max(center - width / 2, 0.0), min(center + width / 2, length)
        if start > cursor:
            spans.append((cursor, start))
        if top < height:
            lintels.append((start, end, top))
        cursor = max(cursor, end)
    if cursor < length:
        spans.append((cursor, length))
    centers, sizes = [], []
    for s0, s1 in spans:
        mid = a + direction * (s0 + s1) / 2
        centers.append([mid[0], mid[1], height / 2])
        sizes.append([s1 - s0, thickness, height])
    lintel_centers, lintel_sizes = [], []
    for s0, s1, top in lintels:
        mid = a + direction * (s0 + s1) / 2
        lintel_centers.append([mid[0], mid[1], (top + height) / 2])
        lintel_sizes.append([s1 - s0, thickness, height - top])
    if centers:
        builder.add(mesh.boxes(np.array(centers), np.array(sizes), yaw), material)
    if lintel_centers:
        builder.add(mesh.boxes(np.array(lintel_centers), np.array(lintel_sizes), yaw),
                    material if lintel_material is None else lintel_material)


def _door_leaf(builder: mesh.MeshBuilder, hinge: np.ndarray, along: np.ndarray, into: np.ndarray,
               width: float, opening_angle: float, material: int = WOOD) -> None:
    """A door leaf hinged at ``hinge``; ``opening_angle`` 0 = closed (in the wall plane)."""
    direction = np.cos(opening_angle) * along + np.sin(opening_angle) * into
    center = hinge + direction * width / 2
    yaw = float(np.arctan2(direction[1], direction[0]))
    builder.add(mesh.boxes(np.array([[center[0], center[1], 1.05]]), np.array([[width - 0.02, 0.04, 2.08]]), yaw), material)


def build_indoor(layout: IndoorLayout, seed: int) -> World:
    """The office floor: corridor ring, offices with doors, core rooms, atrium, elevators."""
    rng = _rng(seed, STREAM_LAYOUT)
    builder = mesh.MeshBuilder()
    L, W, w, H = layout.ring_length, layout.ring_width, layout.corridor_width, layout.ceiling_height
    depth = layout.room_depth
    wall_t = WALL_THICKNESS
    # Outer and inner wall rectangles of the corridor ring (wall centre lines).
    ox, oy = L / 2 + w / 2, W / 2 + w / 2
    ix, iy = L / 2 - w / 2, W / 2 - w / 2
    fx, fy = ox + depth, oy + depth  # exterior facade
    bounds = (-fx, -fy, fx, fy)

    # Floor and ceiling slabs over the whole floor plate.
    slab = np.array([[-fx - 0.5, -fy - 0.5], [fx + 0.5, -fy - 0.5], [fx + 0.5, fy + 0.5], [-fx - 0.5, fy + 0.5]])
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    builder.add((np.column_stack([slab, np.zeros(4)])[None], tri), FLOOR)
    # The ceiling covers the building only: beyond the glazed corridor ends lies open ground.
    for x_lo, y_lo, x_hi, y_hi in ((-ox, -oy, ox, oy), (-fx, oy, fx, fy), (-fx, -fy, fx, -oy)):
        roof = np.array([[x_lo, y_lo, H], [x_hi, y_lo, H], [x_hi, y_hi, H], [x_lo, y_hi, H]])
        builder.add((roof[None], tri), CEILING)

    door_width, door_top = 1.0, 2.1
    n_bays_long = max(int(L // layout.bay), 2)
    bay_long = L / n_bays_long  # bays fit the corridor exactly: symmetric wings
    door_x = (np.arange(n_bays_long) - (n_bays_long - 1) / 2) * bay_long
    pillar_x = (np.arange(n_bays_long + 1) - n_bays_long / 2) * bay_long
    obstacles: list[list[float]] = []
    # Windows of the short corridors' end facades sit between the pillars (which are on the bays).
    n_windows = max(int(W // layout.bay), 1) + 1
    atrium_half = bay_long  # the central two bays of the core are the atrium / elevator lobby

    def doors_along(wall_from: np.ndarray, wall_to: np.ndarray, positions: np.ndarray, into: np.ndarray,
                    kinds: list[str]) -> list[tuple[float, float, float]]:
        """Openings for the wall plus the door leaves (closed, ajar, or none) on the room side."""
        along = (wall_to - wall_from) / np.linalg.norm(wall_to - wall_from)
        openings = []
        for position, kind in zip(positions, kinds):
            distance = float(np.dot(np.array([position[0], position[1]]) - wall_from, along))
            openings.append((distance, door_width, door_top))
            hinge = wall_from + along * (distance - door_width / 2) + into * 0.05
            if kind == "closed":
                _door_leaf(builder, hinge, along, into, door_width, 0.0)
            elif kind == "ajar":
                _door_leaf(builder, hinge, along, into, door_width, rng.uniform(0.5, 1.4))
            elif kind == "fire":
                _door_leaf(builder, hinge, along, into, door_width, 0.0, METAL)
        return openings

    def random_door_kinds(n: int) -> list[str]:
        return list(rng.choice(["open", "closed", "ajar"], size=n, p=[0.45, 0.35, 0.2]))

    # An open hall on the north side (whole bays), and glass office fronts (a stream of their own).
    hall_bay = (np.abs(door_x) < layout.hall_length / 2) if layout.hall_length > 0 else np.zeros(n_bays_long, dtype=bool)
    glass_rng = _rng(seed, STREAM_GLASS)
    for side in (-1.0, 1.0):
        # Long corridors: offices beyond the outer wall, one door per bay.
        y_wall = side * oy
        a, b = np.array([-ox, y_wall]), np.array([ox, y_wall])
        in_hall = hall_bay if side > 0 else np.zeros(n_bays_long, dtype=bool)
        kinds = random_door_kinds(n_bays_long)
        positions = np.column_stack([door_x, np.full(n_bays_long, y_wall)])[~in_hall]
        openings = doors_along(a, b, positions, np.array([0.0, side]), [k for k, h in zip(kinds, in_hall) if not h])
        if not in_hall.any() and layout.glass_share <= 0:
            _wall(builder, a, b, H, wall_t, openings, PAINTED_WALL)
        else:
            # Bay by bay: glass fronts where drawn, nothing where the hall opens.
            edges = np.concatenate([[0.0], pillar_x[1:-1] + ox, [2 * ox]])
            for k in range(n_bays_long):
                glazed = glass_rng.random() < layout.glass_share
                if in_hall[k]:
                    continue
                piece = [(c - edges[k], width, top) for c, width, top in openings if edges[k] <= c < edges[k + 1]]
                _wall(builder, a + np.array([edges[k], 0.0]), a + np.array([edges[k + 1], 0.0]), H, wall_t, piece,
                      GLASS if glazed else PAINTED_WALL, lintel_material=PAINTED_WALL)
        # Office partitions at the pillar lines and desks inside.
        for j, px in enumerate(pillar_x):
            if 0 < j < n_bays_long and in_hall[j - 1] and in_hall[j]:
                continue  # inside the hall
            _wall(builder, np.array([px, y_wall]), np.array([px, side * fy]), H, 0.1, [], PAINTED_WALL)
        for dx, hall_here in zip(door_x, in_hall):
            if hall_here:
                continue
            for _ in range(rng.integers(1, 3)):
                cx = dx + rng.uniform(-bay_long / 3, bay_long / 3)
                cy = side * (oy + rng.uniform(1.5, depth - 1.0))
                builder.add(mesh.boxes(np.array([[cx, cy, 0.375]]), np.array([1.6, 0.8, 0.75]), rng.uniform(0, np.pi)), FURNITURE)
            shelf_x = dx + rng.choice([-1, 1]) * (bay_long / 2 - 0.4)
            builder.add(mesh.boxes(np.array([[shelf_x, side * (oy + depth / 2), 1.0]]), np.array([0.4, 1.8, 2.0])), CABINET)
        # Exterior facade: parapet, glass band, head wall.
        _wall(builder, np.array([-fx, side * fy]), np.array([fx, side * fy]), 0.9, 0.25, [], CONCRETE)
        glass_band = [(float(d + fx), bay_long - 0.6, 2.5) for d in door_x]
        _wall(builder, np.array([-fx, side * fy]), np.array([fx, side * fy]), H, 0.25,
              [(g[0], g[1], 2.5) for g in glass_band], CONCRETE)
        for d in door_x:
            builder.add(mesh.boxes(np.array([[d, side * fy, 1.7]]), np.array([bay_long - 0.6, 0.02, 1.6])), GLASS)

        # Short corridors: glazed end facades (the ring's corners open to the windows).
        x_wall = side * ox
        _wall(builder, np.array([x_wall, -oy]), np.array([x_wall, oy]), 0.9, wall_t, [], PAINTED_WALL)
        window_y = [t for t in (np.arange(n_windows) - (n_windows - 1) / 2) * layout.bay]
        window_spans = [(oy + t, 3.0, 2.6) for t in window_y]
        _wall(builder, np.array([x_wall, -oy]), np.array([x_wall, oy]), H, wall_t, window_spans, PAINTED_WALL)
        for t in window_y:
            builder.add(mesh.boxes(np.array([[x_wall, t, 1.75]]), np.array([0.02, 3.0, 1.7])), GLASS)
        # Closing the office wings' ends beyond the corner (facade returns).
        for ys in (-1.0, 1.0):
            _wall(builder, np.array([side * ox, ys * oy]), np.array([side * fx, ys * oy]), H, wall_t, [], PAINTED_WALL)
            _wall(builder, np.array([side * fx, ys * oy]), np.array([side * fx, ys * fy]), H, 0.25, [], CONCRETE)

    hall_half = float(np.abs(door_x[hall_bay]).max() + bay_long / 2) if hall_bay.any() else 0.0

    def open_to_hall(position: np.ndarray) -> bool:
        """Whether a point of the north outer wall line lies where the hall opens (no wall)."""
        return abs(position[1] - oy) < 1e-6 and abs(position[0]) < hall_half

    if hall_bay.any():
        # The hall: a reception desk, armchairs and planters on an open floor up to the facade.
        hall_rng = _rng(seed, STREAM_HALL)
        half = hall_half
        builder.add(mesh.boxes(np.array([[hall_rng.uniform(-half / 2, half / 2), oy + depth * 0.6, 0.55]]),
                               np.array([3.0, 0.8, 1.1]), hall_rng.normal(0, 0.1)), FURNITURE)
        for _ in range(int(hall_rng.integers(4, 10))):
            centre = np.array([hall_rng.uniform(-half + 0.8, half - 0.8), oy + hall_rng.uniform(1.5, max(depth - 0.8, 1.6))])
            if hall_rng.random() < 0.5:
                builder.add(mesh.cylinders(np.array([[*centre, 0.0]]), np.array([[*centre, 0.6]]), 0.3, sides=10), PLASTIC)
                leaves = np.array([*centre, 1.1]) + hall_rng.normal(0, [0.2, 0.2, 0.25], (20, 3))
                builder.add(mesh.instances(mesh.OCTAHEDRON_VERTICES, mesh.OCTAHEDRON_TRIANGLES, leaves, 0.12,
                                           mesh.random_rotations(hall_rng, 20)), GRASS)
            else:
                builder.add(mesh.boxes(np.array([[*centre, 0.4]]), np.array([0.8, 0.8, 0.8]), hall_rng.uniform(0, np.pi)),
                            FURNITURE)

    # Inner side of the ring: core rooms, atrium glass (north), elevators (south), stairs (ends).
    core_depth = min(depth, iy - 2.0)
    core_back = iy - core_depth  # |y| of the core rooms' back walls; solid service core between
    for side in (-1.0, 1.0):
        y_wall = side * iy
        rooms = [x for x in door_x if abs(x) > atrium_half]
        a, b = np.array([-ix, y_wall]), np.array([ix, y_wall])
        positions = np.column_stack([rooms, np.full(len(rooms), y_wall)])
        openings = doors_along(a, b, positions, np.array([0.0, -side]), random_door_kinds(len(rooms)))
        openings.append((ix, 2 * atrium_half, H))  # the central part is glass or the elevator wall
        _wall(builder, a, b, H, wall_t, openings, PAINTED_WALL)
        for px in pillar_x:
            if atrium_half <= abs(px) <= ix - 0.5 and not (side > 0 and abs(px) <= atrium_half):
                _wall(builder, np.array([px, y_wall]), np.array([px, side * core_back]), H, 0.1, [], PAINTED_WALL)
        if side > 0:
            # Atrium: glass wall with mullions; beyond it a planted courtyard.
            builder.add(mesh.boxes(np.array([[0.0, y_wall, H / 2]]), np.array([2 * atrium_half, 0.03, H])), GLASS)
            mullions = np.arange(-atrium_half + 0.6, atrium_half - 0.3, 1.2)
            builder.add(mesh.boxes(np.column_stack([mullions, np.full(len(mullions), y_wall), np.full(len(mullions), H / 2)]),
                                   np.array([0.06, 0.08, H])), METAL)
            # Planters in the courtyard, where it has room for one (a small ring's has none).
            room = core_depth > 2.0 and atrium_half > 1.5
            for _ in range(4 if room else 0):
                c = np.array([rng.uniform(-atrium_half + 1.5, atrium_half - 1.5), rng.uniform(core_back + 1.0, iy - 1.0)])
                builder.add(mesh.cylinders(np.array([[*c, 0.0]]), np.array([[*c, 0.5]]), 0.35, sides=10), CONCRETE)
                builder.add(mesh.cylinders(np.array([[*c, 0.5]]), np.array([[*c, rng.uniform(1.8, 2.4)]]), 0.05, sides=6), WOOD)
                canopy_centres = np.array([*c, 2.0]) + rng.normal(0, 0.35, (25, 3))
                builder.add(mesh.instances(mesh.OCTAHEDRON_VERTICES, mesh.OCTAHEDRON_TRIANGLES, canopy_centres,
                                           0.12, mesh.random_rotations(rng, 25)), GRASS)
            for sx in (-1.0, 1.0):
                _wall(builder, np.array([sx * atrium_half, y_wall]), np.array([sx * atrium_half, core_back]), H, wall_t, [], GLASS)
        else:
            # Elevator wall: three stainless doors (recessed) in a stone-clad wall, a bench before it.
            _wall(builder, np.array([-atrium_half, y_wall]), np.array([atrium_half, y_wall]), H, 0.3,
                  [(atrium_half + dx, 1.1, 2.2) for dx in (-2.4, 0.0, 2.4)], CONCRETE)
            for dx in (-2.4, 0.0, 2.4):
                builder.add(mesh.boxes(np.array([[dx, y_wall - 0.12, 1.1]]), np.array([1.1, 0.04, 2.2])), METAL)
            if layout.max_item_depth >= 0.4:  # a narrow corridor has no room for the bench
                bench_y = y_wall - wall_t / 2 - 0.2  # in the corridor, against the elevator wall
                builder.add(mesh.boxes(np.array([[3.6, bench_y, 0.25]]), np.array([1.4, 0.4, 0.5])), STONE)
                obstacles.extend(footprint(np.array([3.6, bench_y]), (1.4, 0.4)).tolist())
        _wall(builder, np.array([-ix, side * core_back]), np.array([ix, side * core_back]), H, 0.3, [], CONCRETE)
    # Core ends (short corridors' inner side): stairwell fire door and a service room.
    end_room = 4.0
    for side in (-1.0, 1.0):
        x_wall = side * ix
        positions = np.array([[x_wall, -core_back / 2], [x_wall, core_back / 2]])
        openings = doors_along(np.array([x_wall, -iy]), np.array([x_wall, iy]), positions,
                               np.array([-side, 0.0]), ["fire", str(rng.choice(["open", "closed"]))])
        _wall(builder, np.array([x_wall, -iy]), np.array([x_wall, iy]), H, wall_t, openings, PAINTED_WALL)
        _wall(builder, np.array([side * (ix - end_room), -core_back]), np.array([side * (ix - end_room), core_back]),
              H, 0.3, [], CONCRETE)
        builder.add(mesh.boxes(np.array([[side * (ix - end_room / 2), 0.0, 1.0]]), np.array([1.0, 2.0, 2.0])), CABINET)
    # The solid service core between the room rows.
    builder.add(mesh.boxes(np.array([[0.0, 0.0, H / 2]]), np.array([[2 * (ix - end_room), 2 * core_back, H]])), CONCRETE)

    # Pillars on the structural grid, each shifted toward the corridor centreline so it protrudes.
    n_bays_short = max(int(W // layout.bay), 1)
    pillar_y = (np.arange(n_bays_short) - (n_bays_short - 1) / 2) * layout.bay
    pillars = []
    for px in pillar_x:
        for wall_y in (oy, -oy, iy, -iy):
            if abs(wall_y) < W / 2 and abs(px) > ix - 0.3:
                continue  # the inner walls end before the ring's corners
            pillars.append([px, wall_y + 0.1 * np.sign(np.sign(wall_y) * W / 2 - wall_y), H / 2])
    for py in pillar_y:
        for wall_x in (ox, -ox, ix, -ix):
            pillars.append([wall_x + 0.1 * np.sign(np.sign(wall_x) * L / 2 - wall_x), py, H / 2])
    pillars = np.array(pillars)
    builder.add(mesh.boxes(pillars, np.array([0.5, 0.5, H])), CONCRETE)
    for p in pillars:
        obstacles.extend(footprint(p, (0.5, 0.5)).tolist())

    # Downstand beams across the corridors on the structural grid (what the upper beams see).
    beam_depth = 0.4
    beams = [[px, side * W / 2, H - beam_depth / 2, 0.3, w + 0.3] for px in pillar_x for side in (-1.0, 1.0)]
    beams += [[side * L / 2, py, H - beam_depth / 2, w + 0.3, 0.3] for py in pillar_y for side in (-1.0, 1.0)]
    beams = np.array(beams)
    builder.add(mesh.boxes(beams[:, :3], np.column_stack([beams[:, 3:5], np.full(len(beams), beam_depth)])), CONCRETE)

    # Ceiling lamps along the corridor centreline.
    lamps = []
    for x in np.arange(-L / 2, L / 2 + 0.1, 3.6):
        lamps += [[x, -W / 2], [x, W / 2]]
    for y in np.arange(-W / 2 + 3.6, W / 2 - 0.1, 3.6):
        lamps += [[-L / 2, y], [L / 2, y]]
    lamps = np.array(lamps)
    builder.add(mesh.boxes(np.column_stack([lamps, np.full(len(lamps), H - 0.04)]), np.array([1.2, 0.3, 0.06])), LAMP)

    # Cabinets against the corridor walls (not in front of doors or pillars): break the symmetry.
    corridor_segments = [  # (wall line start, end, normal into the corridor)
        (np.array([-ix, oy]), np.array([ix, oy]), np.array([0.0, -1.0])),
        (np.array([-ix, -oy]), np.array([ix, -oy]), np.array([0.0, 1.0])),
        (np.array([-ix, iy]), np.array([ix, iy]), np.array([0.0, 1.0])),
        (np.array([-ix, -iy]), np.array([ix, -iy]), np.array([0.0, -1.0])),
        (np.array([ox, -iy]), np.array([ox, iy]), np.array([-1.0, 0.0])),
        (np.array([-ox, -iy]), np.array([-ox, iy]), np.array([1.0, 0.0])),
        (np.array([ix, -iy]), np.array([ix, iy]), np.array([1.0, 0.0])),
        (np.array([-ix, -iy]), np.array([-ix, iy]), np.array([-1.0, 0.0])),
    ]
    blocked = np.concatenate([pillars[:, :2], np.column_stack([door_x, np.full(n_bays_long, oy)]),
                              np.column_stack([door_x, np.full(n_bays_long, -oy)]),
                              np.column_stack([door_x, np.full(n_bays_long, iy)]),
                              np.column_stack([door_x, np.full(n_bays_long, -iy)])])
    for a, b, normal in corridor_segments:
        length = float(np.linalg.norm(b - a))
        count = int(rng.poisson(layout.cabinets_per_10m * length / 10.0))
        along = (b - a) / length
        for t in rng.uniform(0.5, length - 0.5, count):
            position = a + along * t
            if np.min(np.linalg.norm(blocked - position, axis=1)) < 1.6 or open_to_hall(position):
                continue
            cab_width, cab_height = rng.uniform(0.8, 1.8), rng.uniform(1.0, 2.0)
            if layout.max_item_depth < 0.45:
                continue  # no room for cabinets in a narrow corridor
            centre = position + normal * (wall_t / 2 + 0.23)
            yaw = float(np.arctan2(along[1], along[0]))
            builder.add(mesh.boxes(np.array([[centre[0], centre[1], cab_height / 2]]),
                                   np.array([cab_width, 0.45, cab_height]), yaw), CABINET)
            obstacles.extend(footprint(centre, (cab_width, 0.45), yaw).tolist())
    # Smaller things on the corridor walls and floor: extinguisher boxes, notice boards,
    # radiators, waste bins and potted plants, about one every few metres.
    wall_items = {  # name: (width, depth, height, bottom, material, on the floor)
        "extinguisher": (0.35, 0.22, 0.7, 1.0, CABINET, False),
        "notice_board": (1.2, 0.04, 0.9, 1.1, FURNITURE, False),
        "radiator": (1.0, 0.12, 0.6, 0.15, METAL, False),
        "bin": (0.35, 0.35, 0.65, 0.0, PLASTIC, True),
        "plant": (0.4, 0.4, 1.3, 0.0, GRASS, True),
    }
    names = list(wall_items)
    for a, b, normal in corridor_segments:
        length = float(np.linalg.norm(b - a))
        along = (b - a) / length
        yaw = float(np.arctan2(along[1], along[0]))
        for t in np.sort(rng.uniform(0.5, length - 0.5, int(rng.poisson(length / layout.wall_item_spacing)))):
            position = a + along * t
            if np.min(np.linalg.norm(blocked - position, axis=1)) < 1.0 or open_to_hall(position):
                continue
            width, item_depth, height, bottom, material, on_floor = wall_items[names[int(rng.integers(len(names)))]]
            if item_depth > layout.max_item_depth:
                continue
            centre = position + normal * (wall_t / 2 + item_depth / 2)
            if on_floor and material == GRASS:  # a pot with a leafy top
                builder.add(mesh.cylinders(np.array([[*centre, 0.0]]), np.array([[*centre, 0.45]]), 0.2, 0.17, sides=10), PLASTIC)
                leaves = np.array([*centre, 0.9]) + rng.normal(0, [0.12, 0.12, 0.2], (14, 3))
                builder.add(mesh.instances(mesh.OCTAHEDRON_VERTICES, mesh.OCTAHEDRON_TRIANGLES, leaves, 0.1,
                                           mesh.random_rotations(rng, 14)), GRASS)
            else:
                builder.add(mesh.boxes(np.array([[centre[0], centre[1], bottom + height / 2]]),
                                       np.array([width, item_depth, height]), yaw), material)
            obstacles.extend(footprint(centre, (width, item_depth), yaw).tolist())
            blocked = np.vstack([blocked, position])

    vertices, triangles, materials = builder.build()
    return World("indoor", None, seed, layout, vertices, triangles, materials, Terrain(),
                 np.array(obstacles, dtype=np.float64).reshape(-1, 3), bounds)


# ---------------------------------------------------------------------------------------------


def layout_model(world: str) -> type[BaseModel]:
    """The layout options model of a world."""
    if world == "orchard":
        return OrchardLayout
    if world == "vineyard":
        return VineyardLayout
    if world == "indoor":
        return IndoorLayout
    raise LoopmapError(f"unknown world {world!r}; expected one of {', '.join(WORLDS)}")


def make_layout(world: str, options: dict[str, Any]) -> BaseModel:
    """Validate layout options for ``world`` -> its layout model (one-line error otherwise)."""
    from pydantic import ValidationError

    model = layout_model(world)
    try:
        return model(**options)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or 'layout'}: {str(err['msg']).removeprefix('Value error, ')}"
            for err in exc.errors()
        )
        known = ", ".join(model.model_fields)
        raise LoopmapError(f"bad {world} layout option ({problems}); options are: {known}") from None


def build_world(world: str, *, season: str | None = "summer", seed: int = 7,
                layout: BaseModel | dict[str, Any] | None = None) -> World:
    """Build ``world`` ("orchard", "vineyard" or "indoor") from a seed and layout options."""
    if not isinstance(layout, BaseModel):
        layout = make_layout(world, dict(layout or {}))
    if world in ("orchard", "vineyard"):
        return build_orchard(layout, season or "summer", seed, world)  # type: ignore[arg-type]
    if world == "indoor":
        return build_indoor(layout, seed)  # type: ignore[arg-type]
    raise LoopmapError(f"unknown world {world!r}; expected one of {', '.join(WORLDS)}")

