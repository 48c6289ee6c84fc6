"""Robot routes: planar paths of lines, arcs and clothoids, a speed profile, 6-DoF poses on terrain.

A :class:`Path` is a start pose plus a program of segments whose curvature varies linearly
(lines, circular arcs, and clothoid transitions between them, so the yaw rate eases in and out
of every turn as with real steering).  Headings are exact at any arc length and positions are
integrated to micrometres, so the pose of every firing column is exact.  :class:`Route` adds
time: a speed profile limited by top speed, turn rate, lateral and longitudinal acceleration
(starting and ending at rest), and :class:`VehicleModel` puts the vehicle on the terrain
(height, roll and pitch from the analytic ground slope) with the sensor on a mast.

Route builders: :func:`orchard_route` (serpentine through the aisles with headland U-turns,
several cruises with small lateral offsets, optionally the last one in the opposite direction)
and :func:`indoor_route` (laps of the corridor ring, optionally the last one reversed).
Turn geometry (U-turns between aisles, bulb turns, lane changes) is solved numerically so
every turn lands exactly on the line it aims for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from slam.errors import LoopmapError
from slam.simulator.world import IndoorLayout, OrchardLayout, Terrain


# A path segment: (length m, curvature at its start 1/m, curvature at its end 1/m).  Curvature
# varies linearly along a segment: lines, circular arcs and clothoid transitions between them,
# so the yaw rate of the vehicle changes smoothly, as with a real steering system.
Segment = tuple[float, float, float]

INTEGRATION_STEP_M = 0.01  # position grid along the path (headings are exact in between)
_GAUSS_NODES = np.array([-np.sqrt(3 / 5), 0.0, np.sqrt(3 / 5)])
_GAUSS_WEIGHTS = np.array([5 / 9, 8 / 9, 5 / 9])


def _segment_heading(h0: np.ndarray, k0: np.ndarray, k1: np.ndarray, length: np.ndarray, u: np.ndarray) -> np.ndarray:
    return h0 + k0 * u + (k1 - k0) * u**2 / (2 * np.maximum(length, 1e-12))


def _integrate_segment(x: float, y: float, h: float, segment: Segment) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions along one segment at the integration step: (u, x, y, heading) at its nodes."""
    length, k0, k1 = segment
    n = max(int(np.ceil(length / INTEGRATION_STEP_M)), 1)
    u = np.linspace(0.0, length, n + 1)
    step = length / n
    # Three-point Gauss-Legendre on every sub-interval of the exact (quadratic) heading.
    mid = (u[:-1] + u[1:]) / 2
    q = mid[:, None] + _GAUSS_NODES[None, :] * step / 2
    heading_q = _segment_heading(h, k0, k1, length, q)
    dx = (np.cos(heading_q) @ _GAUSS_WEIGHTS) * step / 2
    dy = (np.sin(heading_q) @ _GAUSS_WEIGHTS) * step / 2
    xs = x + np.concatenate([[0.0], np.cumsum(dx)])
    ys = y + np.concatenate([[0.0], np.cumsum(dy)])
    return u, xs, ys, _segment_heading(h, k0, k1, length, u)


def _run(start: tuple[float, float, float], segments: list[Segment]) -> tuple[float, float, float]:
    x, y, h = start
    for segment in segments:
        _, xs, ys, hs = _integrate_segment(x, y, h, segment)
        x, y, h = float(xs[-1]), float(ys[-1]), float(hs[-1])
    return x, y, h


def _turn(angle: float, radius: float, transition: float) -> list[Segment]:
    """A symmetric turn by ``angle`` (left > 0): clothoid in, arc of ``radius``, clothoid out.

    The transitions are shortened where the turn is too small for them.
    """
    if abs(angle) < 1e-12:
        return []
    kappa = np.sign(angle) / radius
    transition = min(transition, abs(angle) * radius)  # the heading change of both clothoids <= angle
    arc = abs(angle) * radius - transition
    return [(transition, 0.0, kappa), (arc, kappa, kappa), (transition, kappa, 0.0)]


def _bisect(function, low: float, high: float, iterations: int = 60) -> float:
    f_low = function(low)
    for _ in range(iterations):
        mid = 0.5 * (low + high)
        f_mid = function(mid)
        if (f_mid > 0) == (f_low > 0):
            low, f_low = mid, f_mid
        else:
            high = mid
    return 0.5 * (low + high)


def _local_end(segments: list[Segment]) -> tuple[float, float, float]:
    """End pose of ``segments`` driven from the origin heading +x (along, left, heading)."""
    return _run((0.0, 0.0, 0.0), segments)


class PathBuilder:
    """Turtle-style construction of a path: each call appends segments at the current pose."""

    def __init__(self, x: float, y: float, heading: float, transition: float = 1.0) -> None:
        self.start = (float(x), float(y), float(heading))
        self.segments: list[Segment] = []
        self.gears: list[int] = []  # +1 forward, -1 reversing, per segment
        self.gear = 1
        self.x, self.y, self.heading = self.start
        self.transition = float(transition)  # clothoid length between straights and arcs (m)
        # Index of the first segment of each labelled part (cruise / lap) for summaries.
        self.parts: list[tuple[str, int]] = []

    def mark(self, label: str) -> None:
        self.parts.append((label, len(self.segments)))

    def extend(self, segments: list[Segment], gears: list[int] | None = None) -> PathBuilder:
        """Append segments (driven in ``gears``, default the current gear; a change is a cusp)."""
        for i, segment in enumerate(segments):
            if segment[0] > 1e-9:
                if gears is not None and gears[i] != self.gear:
                    self.cusp()
                self.segments.append((float(segment[0]), float(segment[1]), float(segment[2])))
                self.gears.append(self.gear)
                self.x, self.y, self.heading = _run((self.x, self.y, self.heading), [self.segments[-1]])
        return self

    def cusp(self) -> PathBuilder:
        """Change gear (forward <-> reverse) on the spot: the direction of travel turns round,
        the vehicle does not.  ``heading`` is always the direction of travel."""
        self.gear = -self.gear
        self.heading += np.pi
        return self

    def straight(self, length: float) -> PathBuilder:
        if length < -1e-6:
            raise ValueError(f"negative straight length {length:.3f} m: the layout is too tight for the turns")
        return self.extend([(max(length, 0.0), 0.0, 0.0)])

    def straight_to(self, coordinate: float, axis: int) -> PathBuilder:
        """Drive straight until x (axis 0) or y (axis 1) reaches ``coordinate`` (heading along that axis)."""
        current = self.x if axis == 0 else self.y
        direction = np.cos(self.heading) if axis == 0 else np.sin(self.heading)
        return self.straight((coordinate - current) / direction)

    def turn(self, angle: float, radius: float) -> PathBuilder:
        """Turn by ``angle`` (rad, left > 0) with ``radius`` at the apex and clothoid transitions."""
        return self.extend(_turn(angle, radius, self.transition))

    def quarter_turn_reach(self, radius: float) -> float:
        """How far a 90-degree turn moves the vehicle, both forward and sideways (it is symmetric)."""
        along, _, _ = _local_end(_turn(np.pi / 2, radius, self.transition))
        return along

    def u_turn(self, lateral: float, radius: float) -> PathBuilder:
        """Reverse direction onto the parallel line ``lateral`` metres to the left (>0) or right (<0).

        Two quarter turns with a straight between them; where the lines are too close for that,
        one 180-degree turn tightened until it lands on the line.  Either way the vehicle comes
        back to the along-track position where it started turning (the turn is symmetric).
        """
        side = float(np.sign(lateral))
        reach = self.quarter_turn_reach(radius)
        if 2 * reach <= abs(lateral):
            self.turn(side * np.pi / 2, radius)
            self.straight(abs(lateral) - 2 * reach)
            return self.turn(side * np.pi / 2, radius)

        def miss(r: float) -> float:
            return abs(_local_end(_turn(np.pi, r, self.transition))[1]) - abs(lateral)

        tight = _bisect(miss, 0.05 * radius, radius)
        return self.turn(side * np.pi, tight)

    def three_point_turn(self, lateral: float, radius: float) -> PathBuilder:
        """Reverse direction onto the parallel line ``lateral`` metres to the left (>0) or right (<0)
        with turns of ``radius`` however close the lines are: a quarter turn toward the line,
        backing up where the lines are closer than the two turns reach (a three-point turn;
        otherwise a straight forward, a U-turn), a second quarter turn.  Ends at the along-track
        position where it started turning, and never reaches further ahead than one quarter turn.
        """
        side = float(np.sign(lateral)) or 1.0
        reach = self.quarter_turn_reach(radius)
        gap = abs(lateral) - 2 * reach
        self.turn(side * np.pi / 2, radius)
        if gap >= 0:
            self.straight(gap)
        else:
            self.cusp().straight(-gap).cusp()
        return self.turn(side * np.pi / 2, radius)

    def headland_turn(self, lateral: float, radius: float, style: str) -> PathBuilder:
        """Turn round onto the parallel line ``lateral`` to the left in a turn ``style``
        ("u", "bulb" or "three-point"); a bulb turn needs ``|lateral| < 2 radius`` (else a U-turn)."""
        if style == "three-point":
            return self.three_point_turn(lateral, radius)
        if style == "bulb" and abs(lateral) < 2 * radius:
            return self.omega_turn(lateral, radius)
        return self.u_turn(lateral, radius)

    def omega_turn(self, lateral: float, radius: float, transition: float | None = None) -> PathBuilder:
        """Turn around onto (almost) the same line: right, big left loop, right (a bulb turn).

        Ends heading the opposite way, ``lateral`` metres to the left of the start point, at the
        same along-track position; the loop lies ahead of the start.  Needs ``|lateral| < 2 r``.
        """
        if abs(lateral) >= 2 * radius:
            raise ValueError("omega_turn needs |lateral| < 2 * radius; use u_turn")
        kappa = 1.0 / radius

        def program(first: float, ramp: float) -> list[Segment]:
            # Curvature profile symmetric about the middle: the loop is mirror-symmetric, so it
            # ends at the along-track position where it began; ``first`` sets where it ends sideways.
            loop = np.pi * radius + 2 * first + ramp
            return [(ramp, 0.0, -kappa), (first, -kappa, -kappa), (2 * ramp, -kappa, kappa),
                    (loop, kappa, kappa), (2 * ramp, kappa, -kappa), (first, -kappa, -kappa), (ramp, -kappa, 0.0)]

        def miss(first: float, ramp: float) -> float:
            return _local_end(program(first, ramp))[1] - lateral

        # The sideways landing falls monotonically with the first right turn up to ~60 degrees
        # (1.05 r without transitions); long transitions turn too much already, so shorten them.
        longest_first = 1.5 * radius
        ramp = self.transition if transition is None else transition
        while ramp > 1e-3 and not (miss(0.0, ramp) > 0 > miss(longest_first, ramp)):
            ramp *= 0.5
        if not ramp > 1e-3:
            ramp = 0.0
        first = _bisect(lambda f: miss(f, ramp), 0.0, longest_first)
        return self.extend(program(first, ramp))

    def lane_change(self, lateral: float, radius: float) -> PathBuilder:
        """Shift ``lateral`` metres sideways with an S of two opposite turns (same heading after)."""
        if abs(lateral) < 1e-9:
            return self
        side = float(np.sign(lateral))

        def program(angle: float) -> list[Segment]:
            return _turn(side * angle, radius, self.transition) + _turn(-side * angle, radius, self.transition)

        angle = _bisect(lambda a: abs(_local_end(program(a))[1]) - abs(lateral), 1e-4, np.pi / 2)
        return self.extend(program(angle))

    def build(self) -> Path:
        if not self.segments:
            raise ValueError("empty path")
        return Path(self.start, self.segments, self.parts, self.gears)


@dataclass
class Path:
    """A planar path: start pose and curvature-linear segments.

    Headings and curvatures are exact at any arc length; positions are integrated on a 1 cm grid
    (Gauss-Legendre) and interpolated with cubic Hermite polynomials using the exact headings,
    which keeps them within micrometres of the true curve.
    """

    start: tuple[float, float, float]
    segments: list[Segment]
    parts: list[tuple[str, int]]
    gears: list[int] | None = None  # per segment: +1 forward, -1 reversing (default: all forward)

    def __post_init__(self) -> None:
        table = np.array(self.segments, dtype=np.float64).reshape(-1, 3)
        if self.gears is None:
            self.gears = [1] * len(self.segments)
        if len(self.gears) != len(self.segments):
            raise ValueError("one gear per segment")
        self.gear = np.array(self.gears, dtype=np.int8)
        self.lengths, self.k0, self.k1 = table[:, 0], table[:, 1], table[:, 2]
        self.cumulative = np.concatenate([[0.0], np.cumsum(self.lengths)])
        nodes_s, nodes_x, nodes_y, nodes_h = [], [], [], []
        starts = np.zeros((len(table), 3))
        x, y, h = self.start
        for i, segment in enumerate(self.segments):
            if i > 0 and self.gear[i] != self.gear[i - 1]:
                h += np.pi  # a cusp: the direction of travel turns round on the spot
            starts[i] = (x, y, h)
            u, xs, ys, hs = _integrate_segment(x, y, h, segment)
            keep = slice(0, None) if i == len(self.segments) - 1 else slice(0, -1)
            nodes_s.append(self.cumulative[i] + u[keep])
            nodes_x.append(xs[keep])
            nodes_y.append(ys[keep])
            nodes_h.append(hs[keep])
            x, y, h = float(xs[-1]), float(ys[-1]), float(hs[-1])
        self.segment_starts = starts
        self.end = (x, y, h)
        self._s = np.concatenate(nodes_s)
        self._x = np.concatenate(nodes_x)
        self._y = np.concatenate(nodes_y)
        self._h = np.concatenate(nodes_h)

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    @property
    def cusps(self) -> np.ndarray:
        """Arc lengths where the gear changes (the vehicle stops there and drives off the other way)."""
        change = np.flatnonzero(np.diff(self.gear) != 0) + 1
        return self.cumulative[change]

    def evaluate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """x, y, vehicle heading, curvature at arc lengths ``s`` (clipped to the path).

        The heading is the vehicle's: the direction of travel, turned round while reversing."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        seg = np.clip(np.searchsorted(self.cumulative, s, side="right") - 1, 0, len(self.lengths) - 1)
        u = s - self.cumulative[seg]
        length = self.lengths[seg]
        heading = _segment_heading(self.segment_starts[seg, 2], self.k0[seg], self.k1[seg], length, u)
        curvature = self.k0[seg] + (self.k1[seg] - self.k0[seg]) * u / np.maximum(length, 1e-12)
        node = np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, len(self._s) - 2)
        s0, s1 = self._s[node], self._s[node + 1]
        step = s1 - s0
        t = (s - s0) / step
        h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
        h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
        x = h00 * self._x[node] + h10 * step * np.cos(self._h[node]) + h01 * self._x[node + 1] + h11 * step * np.cos(self._h[node + 1])
        y = h00 * self._y[node] + h10 * step * np.sin(self._h[node]) + h01 * self._y[node + 1] + h11 * step * np.sin(self._h[node + 1])
        if (self.gear < 0).any():
            heading = heading + np.where(self.gear[seg] < 0, np.pi, 0.0)
        return x, y, heading, curvature

    def reversed(self) -> Path:
        """The same curve driven from its end to its start (facing forward)."""
        x, y, h = self.end
        segments = [(length, -k1, -k0) for length, k0, k1 in reversed(self.segments)]
        n = len(self.segments)
        # Part i covers segments [first_i, first_{i+1}); reversed it starts at n - first_{i+1}.
        firsts = [first for _, first in self.parts] + [n]
        parts = [(f"{label} (driven backwards)", n - firsts[i + 1]) for i, (label, _) in enumerate(self.parts)]
        return Path((x, y, h + np.pi), segments, sorted(parts, key=lambda part: part[1]), list(reversed(self.gears)))

    def shifted(self, dx: float, dy: float) -> Path:
        x, y, h = self.start
        return Path((x + dx, y + dy, h), list(self.segments), list(self.parts), list(self.gears))

    def straight_room(self, s: float, length: float) -> bool:
        """Whether arc length ``s`` lies on a straight with at least ``length`` of it behind."""
        i = int(np.clip(np.searchsorted(self.cumulative, s, side="right") - 1, 0, len(self.segments) - 1))
        u = s - self.cumulative[i]
        return self.k0[i] == 0.0 and self.k1[i] == 0.0 and length <= u <= self.lengths[i] - 1e-3

    def with_reversals(self, at: list[float], length: float) -> Path:
        """The path with a short back-up of ``length`` metres inserted at each arc length ``at``
        that lies on a straight stretch at least ``length`` long before it (others are skipped)."""
        segments, gears, parts = list(self.segments), list(self.gears), list(self.parts)
        for s in sorted(at, reverse=True):  # from the end, so earlier indices stay valid
            i = int(np.clip(np.searchsorted(self.cumulative, s, side="right") - 1, 0, len(self.segments) - 1))
            seg_length, k0, k1 = segments[i]
            u = s - self.cumulative[i]
            if k0 != 0.0 or k1 != 0.0 or u < length or u > seg_length - 1e-3:
                continue
            g = gears[i]
            segments[i:i + 1] = [(u, 0.0, 0.0), (length, 0.0, 0.0), (length, 0.0, 0.0), (seg_length - u, 0.0, 0.0)]
            gears[i:i + 1] = [g, -g, g, g]
            parts = [(label, first + 3 if first > i else first) for label, first in parts]
        return Path(self.start, segments, parts, gears)

    def part_boundaries(self) -> list[tuple[str, float]]:
        """(label, arc length where it starts) for every labelled part."""
        return [(label, float(self.cumulative[first])) for label, first in self.parts]


# ---------------------------------------------------------------------------------------------
# Vehicle and timing


class VehicleConfig(BaseModel):
    """The ground robot: limits of its motion and where the sensor sits on it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_speed: float = Field(1.2, gt=0.05, le=10.0, description="cruise speed (m/s)")
    max_turn_rate: float = Field(0.6, gt=0.05, le=3.0, description="yaw-rate limit (rad/s)")
    max_accel: float = Field(0.5, gt=0.05, le=5.0, description="longitudinal acceleration (m/s^2)")
    max_lateral_accel: float = Field(0.8, gt=0.05, le=5.0, description="lateral acceleration (m/s^2)")
    mount_height: float = Field(1.0, ge=0.1, le=5.0, description="sensor height above the ground (m)")
    mount_forward: float = Field(0.25, ge=-2.0, le=2.0, description="sensor ahead of the axle centre (m)")
    half_width: float = Field(0.45, ge=0.1, le=2.0, description="half of the vehicle width (m), for clearance")
    mount_pitch: float = Field(0.0, ge=-45.0, le=45.0, description="sensor tilt about its y axis (deg, > 0 looks down)")
    mount_roll: float = Field(0.0, ge=-30.0, le=30.0, description="sensor tilt about its x axis (deg)")

    @staticmethod
    def default_for(world: str, **overrides: float) -> VehicleConfig:
        """Derived defaults: an orchard robot with a 1 m mast, a slower indoor platform."""
        base: dict[str, float] = {}
        if world == "indoor":
            base = {"max_speed": 1.0, "max_turn_rate": 0.8, "mount_height": 0.7, "mount_forward": 0.15,
                    "half_width": 0.35}
        base.update(overrides)
        return VehicleConfig(**base)


class VehicleModel:
    """Vehicle on the terrain: planar path pose -> 4x4 world poses of the sensor."""

    def __init__(self, terrain: Terrain, config: VehicleConfig) -> None:
        self.terrain = terrain
        self.config = config

    def sensor_poses(self, x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """(N,4,4) sensor->world poses: body z along the ground normal, x along the heading."""
        gx, gy = self.terrain.gradient(x, y)
        normal = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        c, s = np.cos(heading), np.sin(heading)
        forward = np.stack([c, s, gx * c + gy * s], axis=-1)  # heading projected onto the tangent plane
        forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
        left = np.cross(normal, forward)
        poses = np.zeros((len(x), 4, 4))
        poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = forward, left, normal
        ground = np.stack([x, y, self.terrain.height(x, y)], axis=-1)
        poses[:, :3, 3] = ground + forward * self.config.mount_forward + normal * self.config.mount_height
        poses[:, 3, 3] = 1.0
        if self.config.mount_pitch or self.config.mount_roll:
            poses[:, :3, :3] = poses[:, :3, :3] @ self.mount_rotation
        return poses

    @property
    def mount_rotation(self) -> np.ndarray:
        """Sensor frame in the body frame: roll about x, then pitch about y (> 0 looks down)."""
        from slam.geometry import rotation_matrix

        roll = rotation_matrix(np.array([np.deg2rad(self.config.mount_roll), 0.0, 0.0]))
        pitch = rotation_matrix(np.array([0.0, np.deg2rad(self.config.mount_pitch), 0.0]))
        return pitch @ roll


class MotionOptions(BaseModel):
    """What the platform does beyond following its route: stops, backing up, sway and jolts."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    stops: int = Field(0, ge=0, le=50, description="stops along the driven part of the route")
    stop_duration: float = Field(2.0, ge=0.1, le=30.0, description="how long each stop lasts (s)")
    reversals: int = Field(0, ge=0, le=20, description="short back-ups on straight stretches")
    reversal_length: float = Field(1.5, ge=0.3, le=10.0, description="how far each back-up goes (m)")
    swing: float = Field(0.0, ge=0.0, le=30.0, description="hand-held sway: roll amplitude (deg; yaw 0.7x, pitch 0.5x)")
    swing_hz: float = Field(0.9, gt=0.1, le=3.0, description="sway frequency (half the step rate, Hz)")
    bob: float = Field(0.0, ge=0.0, le=0.1, description="hand-held vertical bob at the step rate (m)")
    vibration: float = Field(0.0, ge=0.0, le=5.0, description="roll and pitch jolts at 3-8 Hz (deg, amplitude)")

    @property
    def sways(self) -> bool:
        return self.swing > 0 or self.bob > 0 or self.vibration > 0


CUSP_DWELL_S = 0.6  # a gear change: the vehicle stands still this long


@dataclass(frozen=True)
class Sway:
    """Periodic motion of the sensor on top of the route: a walker's sway and bob, a rough ride's jolts.

    Rotations are small-angle roll/pitch/yaw about the sensor's own axes; phases come from the seed.
    """

    motion: MotionOptions
    phases: tuple[float, ...]
    jolt_hz: tuple[float, ...]

    @staticmethod
    def from_seed(motion: MotionOptions, seed: int) -> Sway:
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5A7])
        phases = tuple(float(p) for p in rng.uniform(0, 2 * np.pi, 12))
        jolt_hz = tuple(float(f) for f in np.array([3.1, 4.3, 5.9, 7.7, 3.7, 5.3, 6.7, 8.0]) * rng.uniform(0.9, 1.1, 8))
        return Sway(motion, phases, jolt_hz)

    def angles_and_lift(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) roll, pitch, yaw (rad) and (N,) vertical lift (m) at times ``t``."""
        m, p = self.motion, self.phases
        w = 2 * np.pi * m.swing_hz
        swing = np.deg2rad(m.swing)
        roll = swing * np.sin(w * t + p[0])
        pitch = 0.5 * swing * np.sin(2 * w * t + p[1])
        yaw = 0.7 * swing * np.sin(w * t + p[2])
        if m.vibration > 0:
            # Four incommensurate tones per axis, scaled so that each axis peaks near the amplitude.
            jolt = np.deg2rad(m.vibration) / 2.5
            roll = roll + jolt * sum(np.sin(2 * np.pi * f * t + p[4 + k]) for k, f in enumerate(self.jolt_hz[:4]))
            pitch = pitch + jolt * sum(np.sin(2 * np.pi * f * t + p[8 + k % 4]) for k, f in enumerate(self.jolt_hz[4:]))
        lift = m.bob * np.sin(2 * w * t + p[3])
        return np.stack([roll, pitch, yaw], axis=-1), lift

    def apply(self, poses: np.ndarray, t: np.ndarray) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        angles, lift = self.angles_and_lift(t)
        out = poses.copy()
        out[:, :3, :3] = poses[:, :3, :3] @ Rotation.from_euler("xyz", angles).as_matrix()
        out[:, 2, 3] += lift
        return out


class Route:
    """A path with a speed profile: pose of the sensor at any time since the start.

    The vehicle comes to rest at every cusp of the path (gear change, for ``CUSP_DWELL_S``) and
    at every ``stops`` entry ``(arc length, seconds)``; ``sway`` moves the sensor on top.
    """

    SPEED_GRID_M = 0.02  # resolution of the speed profile along the path

    def __init__(self, path: Path, vehicle: VehicleModel, stops: list[tuple[float, float]] | None = None,
                 sway: Sway | None = None) -> None:
        self.path = path
        self.vehicle = vehicle
        self.sway = sway
        config = vehicle.config
        n = max(int(np.ceil(path.length / self.SPEED_GRID_M)), 2)
        s = np.linspace(0.0, path.length, n + 1)
        halts = sorted([(float(c), CUSP_DWELL_S) for c in path.cusps] + list(stops or []))
        halts = [(min(max(at, 0.0), path.length), dwell) for at, dwell in halts]
        if halts:
            s = np.union1d(s, [at for at, _ in halts])
        kappa = np.abs(path.evaluate(s)[3])
        # Take the tighter side of every grid node: where a transition had to be left out the
        # curvature steps, and the vehicle must have slowed down before it.
        kappa = np.maximum(kappa, np.abs(path.evaluate(np.maximum(s - 1e-6, 0))[3]))
        with np.errstate(divide="ignore"):
            limit = np.minimum.reduce([
                np.full_like(s, config.max_speed),
                np.where(kappa > 0, config.max_turn_rate / kappa, np.inf),
                np.where(kappa > 0, np.sqrt(config.max_lateral_accel / np.maximum(kappa, 1e-12)), np.inf),
            ])
        limit[0] = limit[-1] = 0.0  # start and stop at rest
        if halts:
            limit[np.isin(s, [at for at, _ in halts])] = 0.0
        # v^2 <= v_prev^2 + 2 a ds, both ways, in closed form: v^2 = min_j(limit_j^2 + 2a|s - s_j|).
        two_a = 2 * config.max_accel
        forward = np.minimum.accumulate(limit**2 - two_a * s) + two_a * s
        backward = (np.minimum.accumulate((limit**2 + two_a * s)[::-1]))[::-1] - two_a * s
        speed = np.sqrt(np.maximum(np.minimum(forward, backward), 0.0))
        mean = 0.5 * (speed[1:] + speed[:-1])
        dt = np.diff(s) / np.maximum(mean, 1e-9)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        for at, dwell in sorted(halts, reverse=True):
            # Standing still: the node twice, ``dwell`` seconds apart (inserted from the end).
            j = int(np.searchsorted(s, at))
            s, speed = np.insert(s, j + 1, s[j]), np.insert(speed, j + 1, 0.0)
            t = np.insert(t, j + 1, t[j]) + np.where(np.arange(len(t) + 1) > j, dwell, 0.0)
        self.grid_s = s
        self.grid_t = t
        self.grid_speed = speed

    @property
    def duration(self) -> float:
        return float(self.grid_t[-1])

    @property
    def length(self) -> float:
        return self.path.length

    def arc_length_at(self, t: np.ndarray) -> np.ndarray:
        """Arc length at times ``t``: constant acceleration between speed-grid nodes (speed is continuous)."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration)
        i = np.clip(np.searchsorted(self.grid_t, t, side="right") - 1, 0, len(self.grid_t) - 2)
        tau = t - self.grid_t[i]
        dt = self.grid_t[i + 1] - self.grid_t[i]
        accel = (self.grid_speed[i + 1] - self.grid_speed[i]) / dt
        s = self.grid_s[i] + self.grid_speed[i] * tau + 0.5 * accel * tau**2
        return np.minimum(s, self.grid_s[i + 1])

    def planar_pose_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y, heading, _ = self.path.evaluate(self.arc_length_at(np.asarray(t, dtype=np.float64)))
        return x, y, heading

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) world poses of the sensor at times ``t`` (seconds since the route start)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        poses = self.vehicle.sensor_poses(*self.planar_pose_at(t))
        return self.sway.apply(poses, t) if self.sway is not None else poses

    def check_clearance(self, obstacles: np.ndarray, half_width: float) -> None:
        """Refuse a route that drives the vehicle into trees, posts, landmarks or walls."""
        if len(obstacles) == 0:
            return
        from scipy.spatial import cKDTree

        s = np.arange(0.0, self.path.length, 0.05)
        x, y, _, _ = self.path.evaluate(s)
        reach = half_width + float(obstacles[:, 2].max())
        pairs = cKDTree(obstacles[:, :2]).sparse_distance_matrix(
            cKDTree(np.column_stack([x, y])), reach, output_type="ndarray")
        if len(pairs) == 0:
            return
        gaps = pairs["v"] - obstacles[pairs["i"], 2]
        hits = gaps < half_width
        if hits.any():
            first = np.argmin(np.where(hits, pairs["j"], np.iinfo(np.int64).max))
            obstacle, sample = int(pairs["i"][first]), int(pairs["j"][first])
            raise LoopmapError(
                f"the route hits an obstacle at ({obstacles[obstacle, 0]:.1f}, {obstacles[obstacle, 1]:.1f}) after "
                f"{s[sample]:.1f} m: reduce --route-offset or change the layout"
            )


# ---------------------------------------------------------------------------------------------
# Route builders


LEAD_IN_M = 4.0  # orchard: straight drive-off in the headland before the first aisle
PIVOT_RADIUS_M = 0.08  # indoor turn-around: a bulb turn this tight is practically a pivot


def cruise_offsets(cruises: int, step: float) -> list[float]:
    """Lateral offsets of successive cruises: 0, +step, -step, +2 step, ..."""
    return [((c + 1) // 2) * step * (1 if c % 2 else -1) for c in range(cruises)]


def _orchard_cruise(layout: OrchardLayout, offset: float) -> tuple[list[Segment], list[int]]:
    """Segments and gears of one serpentine cruise (aisle 0 up, headland turn, aisle 1 down, ...)."""
    aisles = layout.driven_aisles + offset
    radius = layout.resolved_turn_radius
    overshoot = layout.aisle_overshoot
    builder = PathBuilder(aisles[0], -overshoot, np.pi / 2, transition=layout.turn_transition)
    for i in range(len(aisles)):
        builder.straight(layout.row_length + 2 * overshoot)
        if i + 1 < len(aisles):
            # Heading +y the next aisle (+x) is to the right; heading -y it is to the left.
            going_up = i % 2 == 0
            lateral = (aisles[i + 1] - aisles[i]) * (-1 if going_up else 1)
            builder.headland_turn(lateral, radius, layout.turn_style)
    return builder.segments, builder.gears


def orchard_route(layout: OrchardLayout, cruises: int, opposite_cruise: bool, cruise_offset: float = 0.3) -> Path:
    """Serpentine cruises through the aisles; between cruises a transit along the start headland.

    With ``opposite_cruise`` the last cruise drives the serpentine backwards (each aisle the
    other way), entered through an omega turn in the headland.
    """
    if cruises < 1:
        raise LoopmapError("cruises must be at least 1")
    offsets = cruise_offsets(cruises, cruise_offset)
    radius = layout.resolved_turn_radius
    overshoot = layout.aisle_overshoot
    aisles = layout.driven_aisles
    # Start in the headland, a few metres before the first aisle: the drive-off happens among
    # distinct structure (row ends, landmarks) rather than amid the periodic trees of an aisle.
    lead_in = LEAD_IN_M
    builder = PathBuilder(aisles[0] + offsets[0], -overshoot - lead_in, np.pi / 2, transition=layout.turn_transition)
    builder.mark("cruise 1")
    builder.straight(lead_in)
    for c, offset in enumerate(offsets):
        opposite = opposite_cruise and cruises > 1 and c == cruises - 1
        cruise, gears = _orchard_cruise(layout, offset)
        if c > 0:
            if opposite:
                # Turn around in the headland onto the last aisle, shifted by the new offset;
                # heading -y, +x is to the left.
                lateral = (aisles[-1] + offset) - builder.x
                if layout.turn_style == "three-point":
                    builder.three_point_turn(lateral, radius)
                else:
                    builder.omega_turn(lateral, radius)
            else:
                # Back along the start headland to aisle 0: a wide turn to the right (heading -y).
                lateral = -(builder.x - (aisles[0] + offset))
                if layout.turn_style == "three-point":
                    builder.three_point_turn(lateral, radius)
                else:
                    builder.u_turn(lateral, radius)
                builder.straight_to(-overshoot, axis=1)
            builder.mark(f"cruise {c + 1}{' (opposite direction)' if opposite else ''}")
        if opposite:
            builder.extend([(length, -k1, -k0) for length, k0, k1 in reversed(cruise)], list(reversed(gears)))
        else:
            builder.extend(cruise, gears)
    return builder.build()


def _ring_lap(builder: PathBuilder, layout: IndoorLayout, offset: float, clockwise: bool, end_x: float) -> None:
    """One lap of the corridor ring starting and ending in the south corridor at ``end_x``.

    ``offset`` moves the lap toward the ring's centre (a smaller rounded rectangle).
    """
    half_l = layout.ring_length / 2 - offset
    half_w = layout.ring_width / 2 - offset
    radius = layout.corner_radius - offset
    reach = builder.quarter_turn_reach(radius)
    turn = -np.pi / 2 if clockwise else np.pi / 2
    sign = -1.0 if clockwise else 1.0
    builder.straight_to(sign * (half_l - reach), axis=0)
    builder.turn(turn, radius)
    builder.straight(2 * (half_w - reach))
    builder.turn(turn, radius)
    builder.straight(2 * (half_l - reach))
    builder.turn(turn, radius)
    builder.straight(2 * (half_w - reach))
    builder.turn(turn, radius)
    builder.straight_to(end_x, axis=0)


def indoor_route(layout: IndoorLayout, laps: int, opposite_cruise: bool, lap_offset: float = 0.2,
                 half_width: float = 0.35) -> Path:
    """Laps of the corridor ring (counter-clockwise), the last one reversed if ``opposite_cruise``.

    The reversed lap follows the corridor centre line after turning on the spot; the others are
    offset sideways by multiples of ``lap_offset``, clipped so that a vehicle of ``half_width`` passes the deepest wall items.
    """
    if laps < 1:
        raise LoopmapError("cruises (laps) must be at least 1")
    max_offset = max(min(layout.corner_radius - 0.3, layout.clear_width / 2 - half_width - 0.05), 0.0)
    offsets = [float(np.clip(o, -max_offset, max_offset)) for o in cruise_offsets(laps, lap_offset)]
    if opposite_cruise and laps > 1:
        offsets[-1] = 0.0  # the reversed lap drives the centre line: room to turn on the spot
    # Start (and turn around) just past a pillar line near a quarter of the south corridor, clear of
    # the pillars and doors of the structural grid (same bay rule as the world builder).
    bay = layout.ring_length / max(int(layout.ring_length // layout.bay), 2)
    start_x = -bay * round(layout.ring_length / 4 / bay) + 1.0
    builder = PathBuilder(start_x, -layout.ring_width / 2 + offsets[0], 0.0, transition=layout.turn_transition)
    for lap, offset in enumerate(offsets):
        reverse = opposite_cruise and laps > 1 and lap == laps - 1
        if lap > 0:
            lateral = offset - offsets[lap - 1]  # heading +x: +y (toward the centre) is left
            builder.lane_change(lateral, 4.0)
            if reverse:
                # Turn around on the spot, as an indoor robot does in a corridor: a bulb turn
                # so tight that it is nearly a pivot (the turn-rate limit sets its pace).
                builder.omega_turn(0.0, PIVOT_RADIUS_M, transition=PIVOT_RADIUS_M)
        builder.mark(f"lap {lap + 1}{' (reversed)' if reverse else ''}")
        _ring_lap(builder, layout, offset, clockwise=reverse, end_x=builder.x)
    return builder.build()
