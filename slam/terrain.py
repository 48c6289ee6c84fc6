"""Terrain-following for sloping, bumpy ground (``graph.floor: terrain``, docs/gnss.md): the
keyframes that pass over the same patch of ground share a ground-plane landmark.

A flat-floor factor (``slam.floor``) would bend a hillside flat. Here the ground is only
locally a plane: the map is cut into square patches (``graph.terrain_patch``, along the
ground as the first keyframe sees it), and each keyframe's fit of the ground under it
(``slam.floor.fit_floor``, a smaller radius and a looser inlier band for bumps) is a factor
on its patch's landmark. A patch seen once in a row repeats what the odometry registered from
the same ground points; a patch driven over again later (the next cruise, the headland) ties
the two passes' heights and tilts together where the odometry drifted between them.

The same checks as the flat floor's: a plane with points below it is not ground; within a
patch, a keyframe whose ground disagrees with the one most of the patch's keyframes see (by
more than the fits and the odometry's drift between them allow) gets no factor; the fits'
noise and the odometry's real drift rate come from the pairs of keyframes over the same patch
(``slam.floor``'s fit of squared differences against travel apart), and the factors are
inflated by the graph's drift rate over the measured one (no measurable drift: factors that
change nothing); a factor out of line after the optimization is dropped (``slam.graph``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from slam.config import GraphConfig
from slam.floor import (
    MAX_INFLATION,
    MAX_PAIRS,
    REFERENCE_M,
    _agreeing,
    _angle,
    _keyframe_step,
    _noise_and_drift,
    fit_floor,
)
from slam.graph import FloorPlane
from slam.keyframes import Segment
from slam.types import Keyframe

TERRAIN_RADIUS_M = 4.0  # the ground near the sensor, where a slope with bumps is still nearly a plane
TERRAIN_INLIER_M = 0.08  # bumps and grass roots: a looser band than an office floor's
MIN_PATCH_PAIRS = 5  # passes over a common patch, in pairs: fewer show neither noise nor drift
PASS_GAP = 2.0  # patches of travel elsewhere: the keyframe is on another pass over the patch
SAME_GROUND_M = 1.5  # two passes this close (along the ground) see the same ground


def _basis(up: np.ndarray) -> np.ndarray:
    """(2,3) two unit vectors across ``up``: the axes of the patch grid."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(up, helper)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(up, u)])


def terrain_planes(keyframes: Sequence[Keyframe], poses: np.ndarray, segments: Sequence[Segment],
                   config: GraphConfig | None = None) -> list[FloorPlane]:
    """The terrain factors (``FloorPlane`` with one landmark per patch seen by two keyframes
    or more; see the module's docstring); [] when too few keyframes share a patch."""
    config = config or GraphConfig()
    own: dict[int, list[np.ndarray]] = {}
    for segment in segments:
        own.setdefault(segment.keyframe_id, []).append(np.asarray(segment.points, dtype=np.float64))
    fits = []
    reference_up = None
    for i, keyframe in enumerate(keyframes):
        expected = np.array([0.0, 0.0, 1.0]) if reference_up is None else poses[i, :3, :3].T @ reference_up
        points = own.get(keyframe.id)
        fit = (fit_floor(np.concatenate(points), expected, seed=i, radius=TERRAIN_RADIUS_M, inlier=TERRAIN_INLIER_M)
               if points else None)
        if fit is None:
            continue
        if reference_up is None:
            reference_up = poses[i, :3, :3] @ fit.normal
        fits.append((i, fit))
    if len(fits) < 3:
        return []
    index = np.array([i for i, _ in fits])
    normals = np.einsum("kab,kb->ka", poses[index, :3, :3], np.stack([f.normal for _, f in fits]))
    positions = poses[index, :3, 3]
    heights = np.array([f.height for _, f in fits])
    travel = np.array([float(keyframes[i].travel) for i in index])
    ground = positions @ _basis(reference_up).T  # along the ground, as the first keyframe sees it
    cells = np.floor(ground / config.terrain_patch).astype(np.int64)
    patches: dict[tuple[int, int], list[int]] = {}
    for k, cell in enumerate(map(tuple, cells)):
        patches.setdefault(cell, []).append(k)
    members: dict[tuple[int, int], np.ndarray] = {}
    for cell, rows in patches.items():
        chosen = _one_per_pass(np.array(rows), travel, ground, (np.array(cell) + 0.5) * config.terrain_patch,
                               PASS_GAP * config.terrain_patch)
        # The same ground: passes within SAME_GROUND_M of the first one (a neighbouring aisle
        # falls in the same patch, across a tree row, and sees other ground).
        chosen = chosen[np.linalg.norm(ground[chosen] - ground[chosen[0]], axis=1) <= SAME_GROUND_M]
        if len(chosen) >= 2:
            agreeing = chosen[_agreeing(normals[chosen], positions[chosen], heights[chosen], travel[chosen],
                                        config, height_margin=TERRAIN_INLIER_M)]
            if len(agreeing) >= 2:
                members[cell] = agreeing
    pairs = [(a, b) for rows in members.values() for j, a in enumerate(rows) for b in rows[j + 1:]]
    if len(pairs) < MIN_PATCH_PAIRS:
        return []
    pairs = np.array(pairs)
    if len(pairs) > MAX_PAIRS:
        pairs = pairs[np.random.default_rng(0).choice(len(pairs), MAX_PAIRS, replace=False)]
    a, b = pairs.T
    apart = np.abs(travel[b] - travel[a])
    used = len(np.unique(pairs))
    tilt_noise, tilt_slope = _noise_and_drift(_angle(normals[a], normals[b]) ** 2, apart, used)
    # b's height above a's plane against the height b sees
    misfit = np.sum(normals[a] * (positions[b] - positions[a]), axis=1) + heights[a] - heights[b]
    height_noise, height_slope = _noise_and_drift(misfit**2, apart, used)
    step = _keyframe_step(keyframes)
    tilt_inflation = min(MAX_INFLATION, max(1.0, np.radians(config.odometry_sigma_rotation_deg) ** 2 * step
                                            / max(tilt_slope / 2.0, 1e-18)))
    height_inflation = min(MAX_INFLATION, max(1.0, config.odometry_sigma_translation**2 * step / max(height_slope, 1e-18)))
    own_tilt = np.sqrt(max(np.radians(config.floor_tilt_sigma_deg) ** 2, tilt_noise / 4.0))
    own_height = np.sqrt(max(config.floor_sigma**2, height_noise / 2.0))
    tilt_sigma, height_sigma = own_tilt * np.sqrt(tilt_inflation), own_height * np.sqrt(height_inflation)
    first_travel = float(travel.min())
    planes = []
    for landmark, rows in enumerate(members.values()):
        for k in rows:
            i, fit = fits[k]
            tilt_fit, height_fit = fit.statistical_sigmas()
            near_start = travel[k] - first_travel <= REFERENCE_M
            planes.append(FloorPlane(int(i), fit.normal, fit.height, landmark=landmark,
                                     sigma_tilt=float(np.hypot(tilt_sigma, tilt_fit)),
                                     sigma_height=float(np.hypot(height_sigma, height_fit)),
                                     reference=(float(own_tilt), float(own_height)) if near_start else None))
    return planes


def _one_per_pass(rows: np.ndarray, travel: np.ndarray, ground: np.ndarray, centre: np.ndarray,
                  gap: float) -> np.ndarray:
    """Of one patch's keyframes (``rows``, in travel order), one per pass over it (a new pass
    after ``gap`` metres of travel elsewhere): in the first pass the one nearest the patch's
    centre, in the others the one nearest that one, so that the passes see the same ground
    from about the same place. The other keyframes of a pass see neighbouring ground, which
    bumps make another plane, and add nothing the odometry did not."""
    passes, current = [], [rows[0]]
    for k in rows[1:]:
        if travel[k] - travel[current[-1]] > gap:
            passes.append(current)
            current = []
        current.append(k)
    passes.append(current)
    first = min(passes[0], key=lambda j: float(np.linalg.norm(ground[j] - centre)))
    return np.array([first] + [min(keyframes, key=lambda j: float(np.linalg.norm(ground[j] - ground[first])))
                               for keyframes in passes[1:]])
