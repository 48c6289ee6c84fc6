"""People walking the office corridors: moving obstacles the laser sees, cast analytically.

Each walker is a vertical cylinder (a person's width and height) that walks laps of the
corridor ring at a constant pace on a lane of its own, either way round.  They are not part of
the static mesh: every ray is intersected with every walker at the ray's own firing time, so a
person moves during a sweep exactly as the sensor does (a mesh per sweep would freeze them).
They are never in the ground truth; they are what a map should leave out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.simulator.world import IndoorLayout

PERSON_RADIUS_M = 0.22
PERSON_HEIGHT_M = 1.75
STREAM_PEOPLE = 10


@dataclass(frozen=True)
class Walkers:
    """Walkers on the corridor ring of ``half_length`` x ``half_width`` (centre line, about the origin)."""

    half_length: float
    half_width: float
    lanes: np.ndarray  # (P,) offset toward the ring's centre (m)
    speeds: np.ndarray  # (P,) signed: > 0 counter-clockwise (m/s)
    starts: np.ndarray  # (P,) arc length along the lane at t = 0 (m)

    @staticmethod
    def for_layout(layout: IndoorLayout, seed: int) -> Walkers | None:
        if layout.people <= 0:
            return None
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, STREAM_PEOPLE])
        n = layout.people
        room = max(layout.corridor_width / 2 - 0.15 - PERSON_RADIUS_M - 0.1, 0.0)
        lanes = rng.uniform(-room, room, n)
        speeds = rng.uniform(0.8, 1.5, n) * rng.choice([-1.0, 1.0], n)
        perimeter = 2 * (layout.ring_length + layout.ring_width)
        return Walkers(layout.ring_length / 2, layout.ring_width / 2, lanes, speeds, rng.uniform(0, perimeter, n))

    def positions(self, t: np.ndarray) -> np.ndarray:
        """(len(t), P, 2) walker positions at times ``t`` (s)."""
        t = np.asarray(t, dtype=np.float64)
        hl, hw = self.half_length - self.lanes, self.half_width - self.lanes  # (P,) lane rectangle
        perimeter = 4 * (hl + hw)
        u = np.mod(self.starts[None, :] + self.speeds[None, :] * t[:, None], perimeter[None, :])
        # Counter-clockwise from the south-west corner: south, east, north, west sides.
        sides = np.stack([2 * hl, 2 * hw, 2 * hl, 2 * hw])  # (4,P)
        ends = np.cumsum(sides, axis=0)
        x = np.where(u < ends[0], -hl + u, np.where(u < ends[1], hl, np.where(u < ends[2], hl - (u - ends[1]), -hl)))
        y = np.where(u < ends[0], -hw, np.where(u < ends[1], -hw + (u - ends[0]),
                                                np.where(u < ends[2], hw, hw - (u - ends[2]))))
        return np.stack([x, y], axis=-1)

    def intersect(self, origins: np.ndarray, directions: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each ray with the walkers placed at ``centres`` (N,P,2): (t (N,), normal (N,3)).

        A ray starting inside a walker does not see it; misses are ``inf``.
        """
        o, d = origins[:, None, :], directions[:, None, :]
        rel = o[..., :2] - centres  # (N,P,2)
        a = (d[..., :2] ** 2).sum(-1)
        b = (d[..., :2] * rel).sum(-1)
        c = (rel**2).sum(-1) - PERSON_RADIUS_M**2
        disc = b**2 - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
        z = o[..., 2] + t_side * d[..., 2]
        side_ok = (disc >= 0) & (c > 0) & (t_side > 0) & (z >= 0.0) & (z <= PERSON_HEIGHT_M)
        with np.errstate(invalid="ignore", divide="ignore"):
            t_top = np.broadcast_to((PERSON_HEIGHT_M - o[..., 2]) / d[..., 2], c.shape)
        top_xy = rel + t_top[..., None] * d[..., :2]
        top_ok = (o[..., 2] > PERSON_HEIGHT_M) & (t_top > 0) & ((top_xy**2).sum(-1) <= PERSON_RADIUS_M**2)
        t_all = np.minimum(np.where(side_ok, t_side, np.inf), np.where(top_ok, t_top, np.inf))
        who = np.argmin(t_all, axis=1)
        rows = np.arange(len(origins))
        t_hit = t_all[rows, who]
        on_top = top_ok[rows, who] & (t_top[rows, who] <= t_hit)
        hit_xy = rel[rows, who] + t_hit[:, None] * directions[:, :2]
        normal = np.column_stack([hit_xy / PERSON_RADIUS_M, np.zeros(len(origins))])
        normal[on_top] = (0.0, 0.0, 1.0)
        return t_hit, normal
