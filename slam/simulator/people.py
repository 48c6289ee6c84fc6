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

    def intersect(self, origins: np.ndarray, directions: np.ndarray, centres: np.ndarray, beams: int) -> tuple[np.ndarray, np.ndarray]:
        """First hit of a sweep's rays with the walkers: (t (N,), normal (N,3)), misses ``inf``.

        Rays are column-major, ``beams`` per firing column; ``centres`` (columns, P, 2) are the
        walkers' positions at each column's time.  A ray starting inside a walker does not see it.
        Only the rays whose azimuth passes near a walker are intersected with it: within a sweep
        the sensor and a walker each move well under ``SWEEP_MARGIN_M``.
        """
        n = len(origins)
        t_best = np.full(n, np.inf)
        normal = np.zeros((n, 3))
        azimuth = np.arctan2(directions[:, 1], directions[:, 0])
        middle = origins[n // 2, :2]
        for p in range(centres.shape[1]):
            offset = centres[len(centres) // 2, p] - middle
            distance = float(np.hypot(*offset))
            reach = PERSON_RADIUS_M + SWEEP_MARGIN_M
            if distance > reach:
                gap = np.mod(azimuth - np.arctan2(offset[1], offset[0]) + np.pi, 2 * np.pi) - np.pi
                rays = np.flatnonzero(np.abs(gap) < np.arcsin(reach / distance))
            else:
                rays = np.arange(n)
            if len(rays) == 0:
                continue
            t, n_hit = _cylinder_hits(origins[rays], directions[rays], centres[rays // beams, p])
            closer = t < t_best[rays]
            t_best[rays[closer]] = t[closer]
            normal[rays[closer]] = n_hit[closer]
        return t_best, normal


SWEEP_MARGIN_M = 0.6  # how far a walker and the sensor may move apart within one sweep, together


def _cylinder_hits(o: np.ndarray, d: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry of rays (o, d) into upright person cylinders standing at ``centre`` (one per ray)."""
    rel = o[:, :2] - centre
    a = (d[:, :2] ** 2).sum(-1)
    b = (d[:, :2] * rel).sum(-1)
    c = (rel**2).sum(-1) - PERSON_RADIUS_M**2
    disc = b**2 - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
        t_top = (PERSON_HEIGHT_M - o[:, 2]) / d[:, 2]
    z = o[:, 2] + t_side * d[:, 2]
    side_ok = (disc >= 0) & (c > 0) & (t_side > 0) & (z >= 0.0) & (z <= PERSON_HEIGHT_M)
    top_xy = rel + t_top[:, None] * d[:, :2]
    top_ok = (o[:, 2] > PERSON_HEIGHT_M) & (t_top > 0) & ((top_xy**2).sum(-1) <= PERSON_RADIUS_M**2)
    t_side = np.where(side_ok, t_side, np.inf)
    t_top = np.where(top_ok, t_top, np.inf)
    t = np.minimum(t_side, t_top)
    hit_xy = rel + np.where(np.isfinite(t), t, 0.0)[:, None] * d[:, :2]
    normal = np.column_stack([hit_xy / PERSON_RADIUS_M, np.zeros(len(o))])
    normal[t_top < t_side] = (0.0, 0.0, 1.0)
    return t, normal
