"""Configuration: one pydantic model per stage under one root, loaded from YAML presets.

Presets live in ``configs/<name>.yaml`` and override the defaults below; a user file
overrides nothing implicitly (it is the whole override). Values left ``None`` are derived
at load time from the others (see ``LoopmapConfig.resolve``), and the resolved config is
written beside every output so a run can be repeated exactly.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from slam.errors import LoopmapError


class _Section(BaseModel):
    # Unknown keys are typos in a user's YAML: reject them with the key named. No setting is
    # infinite or NaN (YAML's .inf/.nan): a bound such as gt=0 lets .inf through otherwise.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class InputConfig(_Section):
    topic: str | None = None
    min_points: int = Field(50, ge=1, description="scans with fewer valid points are skipped")


class GicpConfig(_Section):
    map_voxel_size: float = Field(0.5, gt=0, description="Gaussian voxel map resolution (m)")
    map_horizon: int = Field(100, ge=1, description="scans a voxel survives without being seen")
    correspondences: Literal["voxel", "nearest"] = Field(
        "voxel",
        description="voxel: a source point matches the map voxel it falls in (VGICP); nearest: the nearest voxel "
        "mean, its covariance from its neighbours' shape (planes as planes, scatter as scatter), the map's KD-tree "
        "rebuilt every scan (docs/odometry.md)",
    )
    # With voxel correspondences a source point only ever matches the map voxel it falls in,
    # so every gate above the voxel's diagonal (0.87 m at 0.5 m) is the same gate: a stage only
    # narrows below that.
    correspondence_schedule: list[float] = Field(
        default_factory=lambda: [1.0], min_length=1, description="max correspondence (m) per stage"
    )
    max_iterations: int = Field(40, ge=1, description="per stage")
    hypothesis_inlier_ratio: float = Field(
        0.8, ge=0, le=1,
        description="below this share of the recent inlier share, try the yaw hypotheses too",
    )
    yaw_hypotheses_deg: list[float] = Field(default_factory=lambda: [-24.0, -12.0, 12.0, 24.0])
    screening_iterations: int = Field(
        10, ge=1, description="iterations that compare the yaw hypotheses before the best is registered in full"
    )
    deskew_from_continuity: bool = Field(
        True,
        description="deskew each sweep again with the motion that makes it start where the last one ended, "
        "and keep that registration where the sweep then lies closer to the map (docs/odometry.md)",
    )


class OdometryConfig(_Section):
    # GICP: what every preset runs and every benchmark measured; KISS-ICP stalls in corridors
    # and loses hand-held narrow-field sweeps (docs/odometry.md).
    backend: Literal["kiss-icp", "gicp"] = "gicp"
    max_range: float = Field(60.0, gt=0)
    min_range: float = Field(0.5, ge=0)
    voxel_size: float | None = Field(0.25, gt=0, description="registration voxel (m); null: max_range / 100")
    max_points_per_voxel: int = Field(20, ge=1)
    deskew: bool = True
    initial_threshold: float = Field(2.0, gt=0)
    min_motion_threshold: float = Field(0.1, ge=0)
    max_iterations: int = Field(500, ge=1)
    convergence_criterion: float = Field(1e-4, gt=0)
    max_threads: int | None = Field(
        None, ge=0, description="threads of the per-point steps (KD-tree, covariances); default (null or 0): all "
        "cores, os.cpu_count() at load. The registrations' sums run on one thread: outputs do not depend on it"
    )
    register_every: int = Field(
        1, ge=1,
        description="register every n-th scan while the motion is smooth (the backend's own measure), "
        "the scans between interpolated; 1: every scan",
    )
    degenerate_ratio: float = Field(
        0.05, gt=0, lt=1,
        description="a scan is degenerate when its weakest/strongest translational information is below this",
    )
    gicp: GicpConfig = Field(default_factory=GicpConfig)

    @model_validator(mode="after")
    def _derive(self) -> "OdometryConfig":
        if self.min_range >= self.max_range:
            raise ValueError("odometry.min_range must be below odometry.max_range")
        if self.voxel_size is None:
            self.voxel_size = self.max_range / 100.0
        if not self.max_threads:
            self.max_threads = os.cpu_count() or 1
        return self


class KeyframeConfig(_Section):
    distance: float = Field(1.0, gt=0, description="new keyframe after this much travel (m)")
    rotation_deg: float = Field(15.0, gt=0, description="... or this much rotation")
    place_length: float = Field(10.0, gt=0, description="travel (m) of the scans a place holds")
    place_voxel_size: float | None = Field(
        None, gt=0, description="default: the odometry voxel, within [0.2, 0.5]"
    )
    place_max_range: float | None = Field(None, gt=0, description="default: odometry max_range")


class RecognizerConfig(_Section):
    name: str = "scan-context"
    options: dict = Field(default_factory=dict, description="method-specific parameters")


class VerificationConfig(_Section):
    method: Literal["gicp", "point-to-plane"] = "point-to-plane"
    voxel_size: float | None = Field(
        None, gt=0, description="default: 2 x place voxel, at least 0.3 m"
    )
    max_range: float = Field(40.0, gt=0, description="only place points this close take part (m)")
    max_correspondence: float = Field(
        2.0, gt=0, description="first (coarsest) ICP stage (m); later stages halve it"
    )
    # 1e-4, not 1e-6: past this a stage's iterations change the fit by sub-millimetre amounts
    # (1e-6 ran most stages to their 20 iterations), and orchard-summer keeps the same loops
    # and ATE.
    convergence: float = Field(
        1e-4, gt=0, description="an ICP stage ends when fitness and RMSE change by less than this (relative)"
    )
    inlier_distance: float | None = Field(None, gt=0, description="default: the voxel size")
    min_fitness: float = Field(
        0.3, ge=0, le=1, description="share of query points within the inlier distance after ICP"
    )
    max_rmse: float | None = Field(None, gt=0, description="default: 0.6 x inlier distance")
    max_odometry_disagreement: float = Field(
        0.5, ge=0, description="allowed loop-vs-odometry offset (m) on top of the drift term"
    )
    drift_fraction: float = Field(
        0.05, ge=0, description="expected odometry drift per metre travelled between the two places"
    )
    candidates: int = Field(3, ge=1, description="feasible candidates verified per query, best first")
    max_separation: float = Field(
        2.8, gt=0, description="a loop joins keyframes at most this far apart (m), by its ICP pose"
    )
    separation_margin: float = Field(
        0.5, ge=0,
        description="ICP's first stage rejects a candidate when it confirms the initial guess (moves it less than "
        "this, m) with the places this much further apart than max_separation; 0: always every stage",
    )
    max_rotation_disagreement_deg: float = Field(30.0, gt=0)
    effective_points: int = Field(
        50, ge=1, description="independent correspondences assumed when scaling ICP information"
    )
    ambiguity_distances: list[float] | None = Field(
        None, description="a fit that passed every gate is aligned again from these offsets (m) along both "
        "horizontal principal directions of its information, both ways; a restart that ends at another pose "
        "fitting about as well makes the loop ambiguous and rejected. Default: max_correspondence / 2 and "
        "max_correspondence; [] turns the check off"
    )
    ambiguity_chi2: float = Field(
        16.81, gt=0, description="two fits are the same measurement when their poses differ by at most this "
        "squared Mahalanobis distance in the loop's information (16.81: 99 % of chi-square, 6 dof), or by less "
        "than the inlier distance"
    )


class LoopConfig(_Section):
    exclude_recent: float | None = Field(
        None, ge=0, description="travel (m) before a keyframe can be matched; default: the place length, so "
        "that a loop's two places share no scans"
    )
    top_k: int = Field(10, ge=1)
    max_descriptor_distance: float = Field(0.35, gt=0)
    descriptor_tie_margin: float = Field(
        0.03, ge=0, description="candidates this close to the best distance count as ties"
    )
    temporal_consistency: int = Field(
        3, ge=1, description="consecutive queries that must agree on a match sequence"
    )
    consistency_tolerance: int = Field(2, ge=0, description="keyframes of slack in that sequence")
    min_loop_spacing: int = Field(
        3, ge=0, description="skip a candidate this many keyframes from an accepted loop on both ends"
    )
    verification: VerificationConfig = Field(default_factory=VerificationConfig)


class GraphConfig(_Section):
    odometry_sigma_translation: float = Field(
        0.02, gt=0, description="odometry std dev per metre travelled (m/m)"
    )
    odometry_sigma_rotation_deg: float = Field(0.2, gt=0, description="deg per metre travelled")
    odometry_sigma_floor: float = Field(0.01, gt=0, description="minimum std dev (m, rad)")
    odometry_information: Literal["registration", "isotropic"] = Field(
        "registration",
        description="shape odometry covariances by the registration Hessian (gicp backend) or not",
    )
    max_odometry_inflation: float = Field(
        400.0, ge=1, description="largest variance factor along a weakly constrained direction"
    )
    robust_kernel: Literal["gnc", "cauchy", "huber", "none"] = "gnc"
    robust_kernel_width: float = Field(1.0, gt=0)
    max_iterations: int = Field(100, ge=1)
    floor: Literal["off", "flat", "terrain"] = Field(
        "off", description="flat: the keyframes that agree on one floor plane see it as a shared ground-plane "
        "landmark (a factor per keyframe, weighed by the fits' own scatter and the bag's drift, docs/gnss.md): "
        "flat floors stay flat; terrain: one landmark per patch of ground (graph.terrain_patch), for slopes"
    )
    floor_sigma: float = Field(0.02, gt=0, description="least std dev of a keyframe's height above the floor (m)")
    floor_tilt_sigma_deg: float = Field(0.5, gt=0, description="least std dev of a keyframe's tilt to the floor (deg)")
    terrain_patch: float = Field(4.0, gt=0, description="side of a patch of ground of graph.floor: terrain (m)")


class MappingConfig(_Section):
    voxel_size: float | None = Field(
        None, gt=0, description="default: odometry voxel / 2, within [0.1, 0.25]"
    )
    max_range: float | None = Field(None, gt=0, description="default: odometry max_range")
    export: list[Literal["laz", "las", "pcd", "ply"]] = Field(
        default_factory=list, description="map.ply also written as map.<format> (`map export`, docs/export.md)"
    )
    export_tile: float | None = Field(None, gt=0, description="export square tiles of this size (m) instead of one file")


class GridConfig(_Section):
    """`map build`'s navigation grid (grid.pgm + grid.yaml) and trunks.csv (docs/export.md)."""

    enabled: bool = Field(True, description="write grid.pgm + grid.yaml")
    resolution: float = Field(0.1, gt=0, description="grid cell (m)")
    ground_cell: float = Field(1.0, gt=0, description="cell of the fitted ground surface (m)")
    ground_tolerance: float = Field(0.15, ge=0, description="points this close to the fitted ground are ground (m)")
    obstacle_min_height: float = Field(0.25, gt=0, description="above the ground; lower points are traversable (m)")
    robot_height: float = Field(1.5, gt=0, description="above the ground; higher points are no obstacle (m)")
    fill_radius: float = Field(
        0.3, ge=0, description="gaps in the observed ground up to twice this wide are free (m): between a LiDAR's ground rings"
    )
    trunks: bool = Field(False, description="also write trunks.csv: trunk positions and rows (orchards)")
    trunk_band: tuple[float, float] = Field(
        (0.35, 0.65), description="height above the ground where trunks are looked for: above weeds, below the canopy (m)"
    )

    @model_validator(mode="after")
    def _ordered(self) -> "GridConfig":
        if not self.ground_tolerance < self.obstacle_min_height < self.robot_height:
            raise ValueError("grid: need ground_tolerance < obstacle_min_height < robot_height")
        if not 0 <= self.trunk_band[0] < self.trunk_band[1]:
            raise ValueError("grid.trunk_band: need 0 <= low < high")
        return self


class GnssConfig(_Section):
    """GNSS fixes (NavSatFix) in `map build`: priors in a local ENU frame and a georeferenced
    map (docs/gnss.md). Used whenever the bag has a NavSatFix topic."""

    enabled: bool = Field(True, description="use the bag's NavSatFix fixes; false: build as if it had none")
    topic: str | None = Field(None, description="NavSatFix topic (default: the bag's only one)")
    lever_arm: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="antenna position in the LiDAR frame (m)"
    )
    origin: tuple[float, float, float] | None = Field(
        None, description="WGS84 latitude, longitude (deg), ellipsoidal height (m) of the ENU frame; "
        "default: the first usable fix (config.yaml records the one used)"
    )
    max_sigma: float = Field(1.0, gt=0, description="fixes with a larger horizontal std dev (m) are dropped")
    unknown_sigma: float = Field(
        5.0, gt=0, description="std dev (m) assumed for a fix that reports no covariance (so dropped by default)"
    )
    min_interval: float = Field(0.1, ge=0, description="fixes used at most this often (s); the others are thinned")
    correlation_time: float = Field(
        10.0, ge=0, description="errors of fixes less precise than white_sigma stay alike this long (s; RTK float "
        "wanders for tens of seconds): such a fix's covariance is scaled by the used fixes within it, so a stretch "
        "weighs about one fix per this time"
    )
    white_sigma: float = Field(
        0.05, ge=0, description="fixes with a horizontal std dev up to this (m; RTK fixed) count as independent"
    )
    robust_kernel: Literal["huber", "cauchy"] = "huber"
    robust_kernel_width: float = Field(1.345, gt=0, description="in standard deviations")
    outlier_chi2: float = Field(
        16.27, gt=0, description="a fix further from the odometry-fitted trajectory than this squared Mahalanobis "
        "distance (16.27: 99.9 %, 3 dof) ..."
    )
    outlier_distance: float = Field(0.3, ge=0, description="... and than this (m) is an outlier (multipath, a jump)")
    min_fixes: int = Field(10, ge=3, description="fewer usable fixes: GNSS unused (a warning says so)")


class DatabaseConfig(_Section):
    """What `map build` stores in ``map.db`` (format: docs/database.md)."""

    recognizers: list[str] = Field(
        default_factory=list,
        description="recognizers stored besides recognizer.name, with their registry defaults",
    )
    place_voxel_size: float | None = Field(
        None, gt=0, description="stored place clouds' voxel (m); default: loops.verification.voxel_size"
    )


class RelocalizationConfig(_Section):
    """`map relocalize`: global search, ICP verification, tracking, re-verification."""

    recognizer: str | None = Field(None, description="default: the database's mapping recognizer")
    top_k: int = Field(
        64, ge=1,
        description="descriptor neighbours retrieved per global search and re-ranked by the recognizer "
        "(retrieval keys rank the partial places of a session's first metres last)",
    )
    max_descriptor_distance: float | None = Field(
        None, gt=0, description="default: loops.max_descriptor_distance"
    )
    candidates: int = Field(3, ge=1, description="retrieved places ICP-verified per global search")
    min_fitness: float | None = Field(None, ge=0, le=1, description="default: loops.verification.min_fitness")
    max_rmse: float | None = Field(None, gt=0, description="default: loops.verification.max_rmse")
    min_structure_fitness: float = Field(
        0.85, ge=0, le=1,
        description="share of the query's non-horizontal points (trunks, walls) within the inlier "
        "distance of the local map after ICP",
    )
    min_fix_structure_fitness: float = Field(
        0.95, ge=0, le=1, description="the same for a global fix (no tracked pose to agree with)"
    )
    min_fine_fitness: float = Field(
        0.65, ge=0, le=1,
        description="global fixes only: share of structure points within half the inlier distance",
    )
    horizontal_normal_z: float = Field(
        0.7, gt=0, le=1, description="points whose normal has |z| at least this are ground/ceiling, not structure"
    )
    min_structure_points: int = Field(100, ge=1, description="places with fewer structure points are not matched")
    ambiguity_margin: float = Field(
        0.1, ge=0,
        description="a global fix is refused when a candidate this close in fine fitness (and fitting "
        "the structure) puts the query elsewhere",
    )
    alias_distance: float = Field(2.0, gt=0, description="'elsewhere' for the ambiguity test (m)")
    confirmations: int = Field(
        1, ge=1,
        description="global fixes that must agree by odometry before a lock (a lock is checked at the next place anyway)",
    )
    confirmation_tolerance: float = Field(0.5, gt=0, description="their allowed disagreement (m)")
    reverify_distance: float | None = Field(
        None, ge=0, description="travel (m) between ICP checks while tracking; default: 2 x keyframe distance"
    )
    search_radius: float | None = Field(
        None, gt=0,
        description="map keyframes this close to the tracked pose are checked (m); default: loops.verification.max_separation",
    )
    max_jump: float = Field(1.0, gt=0, description="a check may move the tracked pose at most this much (m)")
    local_map_radius: float | None = Field(
        None, gt=0,
        description="a query place is verified against the map places this close (m); default: keyframes.place_length",
    )
    local_map_places: int = Field(40, ge=1, description="at most this many (the nearest) map places")
    max_failures: int = Field(3, ge=1, description="consecutive failed checks before the lock is dropped")


class LoopmapConfig(_Section):
    input: InputConfig = Field(default_factory=InputConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    keyframes: KeyframeConfig = Field(default_factory=KeyframeConfig)
    recognizer: RecognizerConfig = Field(default_factory=RecognizerConfig)
    loops: LoopConfig = Field(default_factory=LoopConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    grid: GridConfig = Field(default_factory=GridConfig)
    database: DatabaseConfig = Field(default_factory=DatabaseConfig)
    gnss: GnssConfig = Field(default_factory=GnssConfig)
    relocalization: RelocalizationConfig = Field(default_factory=RelocalizationConfig)

    @model_validator(mode="after")
    def _resolve_derived(self) -> "LoopmapConfig":
        odo = self.odometry
        kf = self.keyframes
        if kf.place_voxel_size is None:
            kf.place_voxel_size = float(min(max(odo.voxel_size, 0.2), 0.5))
        if kf.place_max_range is None:
            kf.place_max_range = odo.max_range
        if self.loops.exclude_recent is None:
            # A place holds the last place_length of travel: two places closer than that share
            # scans, and ICP between them locks onto the shared ones and measures the
            # odometry's own relative pose, drift included. Such a "loop" is no independent
            # evidence, yet as a stiff factor it holds the drift in place against real loops.
            self.loops.exclude_recent = kf.place_length
        ver = self.loops.verification
        if ver.voxel_size is None:
            ver.voxel_size = max(2.0 * kf.place_voxel_size, 0.3)
        if ver.inlier_distance is None:
            ver.inlier_distance = ver.voxel_size
        if ver.max_rmse is None:
            ver.max_rmse = 0.6 * ver.inlier_distance
        if ver.ambiguity_distances is None:
            ver.ambiguity_distances = [ver.max_correspondence / 2, ver.max_correspondence]
        if self.mapping.voxel_size is None:
            self.mapping.voxel_size = float(min(max(odo.voxel_size / 2.0, 0.1), 0.25))
        if self.mapping.max_range is None:
            self.mapping.max_range = odo.max_range
        if self.database.place_voxel_size is None:
            self.database.place_voxel_size = ver.voxel_size
        reloc = self.relocalization
        if reloc.max_descriptor_distance is None:
            reloc.max_descriptor_distance = self.loops.max_descriptor_distance
        if reloc.min_fitness is None:
            reloc.min_fitness = ver.min_fitness
        if reloc.max_rmse is None:
            reloc.max_rmse = ver.max_rmse
        if reloc.reverify_distance is None:
            reloc.reverify_distance = 2.0 * kf.distance
        if reloc.search_radius is None:
            reloc.search_radius = ver.max_separation
        if reloc.local_map_radius is None:
            reloc.local_map_radius = kf.place_length
        return self

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)

    def digest(self) -> str:
        """Short hash of the resolved config, to tell runs apart in reports."""
        return hashlib.sha256(self.to_yaml().encode()).hexdigest()[:12]


PRESET_DIR = Path(__file__).resolve().parent.parent / "configs"


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _deep_merge(base: dict, override: dict) -> dict:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (it keeps the last one
    silently, so a second ``odometry:`` section would drop the first without a word)."""


def _unique_key_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if isinstance(key, (str, int, float, bool)):  # keys YAML allows that are not hashable: left to PyYAML
            if key in seen:
                raise yaml.constructor.ConstructorError(None, None, f"key {key!r} given twice", key_node.start_mark)
            seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_key_mapping)


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader) or {}
    except (yaml.YAMLError, ValueError, OSError) as exc:  # ValueError: not UTF-8 text
        raise LoopmapError(f"config {path} is not valid YAML: {exc}".replace("\n", " ")) from None
    if not isinstance(data, dict):
        raise LoopmapError(f"config {path} must be a mapping of sections")
    return data


def _config_data(name_or_path: str | Path) -> dict:
    """The raw override mapping of a preset name or YAML file (derived values not filled)."""
    candidate = Path(name_or_path)
    if str(name_or_path) in preset_names() and not candidate.exists():
        return _read_yaml(PRESET_DIR / f"{name_or_path}.yaml")
    if candidate.suffix not in (".yaml", ".yml") and not candidate.exists():
        raise LoopmapError(
            f"unknown config '{name_or_path}': give a YAML file or one of {', '.join(preset_names())}"
        )
    if not candidate.is_file():
        raise LoopmapError(f"config file not found: {candidate}")
    data = _read_yaml(candidate)
    preset = data.pop("preset", None)
    if preset is not None:
        if Path(str(preset)).resolve() in _reading:
            raise LoopmapError(f"config {candidate}: its preset chain comes back to {preset}")
        _reading.add(candidate.resolve())
        try:
            data = _deep_merge(_config_data(str(preset)), data)
        finally:
            _reading.discard(candidate.resolve())
    return data


_reading: set[Path] = set()  # the YAML files of the preset chain being read (a loop is an error)


def config_overrides(name_or_path: str | Path) -> dict:
    """The raw mapping a preset or YAML file sets (derived values not filled), e.g. to take
    one section of it on top of another configuration."""
    return _config_data(name_or_path)


def _validated(data: dict) -> LoopmapConfig:
    """The config for ``data``; a validation error names its key in one line."""
    try:
        return LoopmapConfig(**data)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(part) for part in first["loc"]) or "config"
        raise LoopmapError(f"invalid config value for '{key}': {first['msg']}") from None


def with_section(config: LoopmapConfig | dict, section: str, values: dict) -> LoopmapConfig:
    """``config`` with one section replaced by ``values`` (defaults and derived values filled
    again from the rest of ``config``)."""
    data = config.model_dump(mode="json") if isinstance(config, LoopmapConfig) else dict(config)
    data[section] = dict(values)
    return _validated(data)


def load_config(name_or_path: str | Path | None = None, overrides: dict | None = None) -> LoopmapConfig:
    """Resolve a preset name (``default``, ``orchard``, ``indoor``) or a YAML file into a config.

    A user file may start from a preset with a top-level ``preset: NAME`` key; ``overrides``
    (nested dict, e.g. from CLI flags) apply last.
    """
    data = _config_data(name_or_path) if name_or_path is not None else {}
    if overrides:
        data = _deep_merge(data, overrides)
    return _validated(data)
