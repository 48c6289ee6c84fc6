"""The small shared types every stage speaks, and the recognizer interface.

Conventions, stated once for the whole project:

* coordinates are metres, in the frame the variable's name says. A ``Scan``'s points are
  ``(N, 3) float64`` in the sensor frame at the header stamp. A ``Place``'s points are
  ``(M, 3) float64`` as the keyframe tracker cuts it and ``float32`` once ``Place.thinned``
  (what a build keeps after describing it); recognizers and ICP accept either, and map.db
  hands places back as float64. Map segments are float32 (``slam.keyframes.Segment``);
* a pose is a ``(4, 4) float64`` homogeneous transform *sensor -> map* (it maps points of
  the sensor frame into the map frame); the map frame is the sensor frame of the first scan,
  as in KISS-ICP's odometry frame;
* a trajectory is a pair ``(stamps_ns (K,) int64, poses (K, 4, 4) float64)``;
* stamps are integer nanoseconds (ROS header stamps); per-point times are seconds relative
  to the header stamp, float64 from every reader (``slam.io``) and float32 in the
  simulator's own ``Simulation.scan`` (what it writes to a bag).

``descriptors`` depends on this module only (``InputError`` is re-exported here from
``slam.errors``, a module that imports nothing). ``slam`` never imports
``descriptors``: loop detection, map.db and relocalization take recognizers through the
``Recognizer`` protocol below, and ``pipelines`` builds them (``descriptors.make_recognizer``,
``descriptors.from_state``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Protocol, runtime_checkable

import numpy as np

# Re-exported so that ``descriptors`` needs this module only; slam.errors stays the errors' home.
from slam.errors import InputError as InputError


@dataclass
class Scan:
    """One LiDAR sweep as a reader delivers it; nothing else in loopmap decodes bags."""

    index: int
    stamp_ns: int
    points: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    time: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        n = len(self.points)
        for name in ("intensity", "ring", "time"):
            values = getattr(self, name)
            if values is not None and len(values) != n:
                raise ValueError(f"Scan.{name} has {len(values)} values for {n} points")

    @property
    def stamp(self) -> float:
        """Header stamp in seconds."""
        return self.stamp_ns * 1e-9


@dataclass
class Place:
    """A keyframe's local cloud: scans accumulated around it, expressed in its own frame."""

    keyframe_id: int
    stamp_ns: int
    points: np.ndarray
    intensity: np.ndarray | None = None
    scan_indices: list[int] = field(default_factory=list)

    def thinned(self, voxel_size: float) -> "Place":
        """The same place with one point per ``voxel_size`` voxel, stored as float32: what a
        build keeps of each place once it is described (ICP verification and map.db read it
        back as float64; a few micrometres of rounding are far below their voxels), half the
        memory of the longest builds' largest holding after the map segments."""
        from slam.geometry import voxel_downsample

        points, intensity = voxel_downsample(self.points, voxel_size, self.intensity)
        return Place(
            self.keyframe_id, self.stamp_ns, points.astype(np.float32),
            None if intensity is None else intensity.astype(np.float32), list(self.scan_indices),
        )


@dataclass
class SourceInfo:
    """What a reader found in the input: shown in summaries and reports."""

    path: str
    kind: str
    topic: str | None = None
    fields: list[str] = field(default_factory=list)
    message_count: int | None = None
    warnings: list[str] = field(default_factory=list)


@dataclass
class Keyframe:
    """A keyframe: its scan, odometry pose, travelled distance and place cloud."""

    id: int
    scan_index: int
    stamp_ns: int
    pose: np.ndarray
    travel: float
    place: Place
    descriptor: np.ndarray | None = None
    # Descriptors of the other recognizers map.db stores (``database.recognizers``), by name.
    stored_descriptors: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class LoopEdge:
    """A loop candidate between a query keyframe and an earlier match keyframe.

    ``transform`` maps the query place frame into the match place frame (the measured
    ``inv(pose_match) @ pose_query``); ``information`` is in GTSAM's Pose3 tangent order.
    """

    query_id: int
    match_id: int
    query_stamp_ns: int
    match_stamp_ns: int
    distance: float
    yaw: float | None
    accepted: bool = False
    reason: str = ""
    fitness: float = float("nan")
    rmse: float = float("nan")
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    information: np.ndarray = field(default_factory=lambda: np.eye(6))


@runtime_checkable
class Recognizer(Protocol):
    """What every place recognizer of ``descriptors`` provides (docs/recognizers.md).

    Optional, found by duck typing: ``sequence_length`` / ``sequence_stride`` (``int``, 0 / 1
    when absent) for methods that match a place with its previous places
    (``slam.sequences``), and ``fit`` (``descriptors.base.Calibratable``).
    """

    name: ClassVar[str]

    def describe(self, place: Place) -> np.ndarray:
        """Descriptor of a place (fixed shape for a given configuration)."""

    def retrieval_key(self, descriptor: np.ndarray) -> np.ndarray:
        """(D,) float32 vector for nearest-neighbour search (L2)."""

    def compare(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
        """Distance (lower = more alike) and the yaw (rad) that turns the query place's frame
        into the candidate's, or ``None`` when the method gives none."""

    def state(self) -> dict[str, Any]:
        """Constructor keyword arguments that rebuild this recognizer (JSON values and numpy
        arrays)."""


# (registry name, state()) -> the recognizer rebuilt: ``descriptors.from_state``, which the
# pipelines hand to the slam code that reads recognizers back from map.db.
RecognizerFactory = Callable[[str, dict[str, Any]], Recognizer]
