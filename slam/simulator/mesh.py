"""Batched triangle-mesh primitives for the simulated worlds.

Every primitive takes arrays of N instances and returns ``(vertices (N, V, 3), triangles
(T, 3))``: one triangle template shared by all instances, so thousands of trunks, leaf
clusters or grass tufts are built with a handful of numpy operations instead of a Python
loop per object.  :class:`MeshBuilder` stacks such batches into one mesh with a material id
per triangle (a single ``RaycastingScene`` geometry: the hit's ``primitive_id`` then gives the
material directly).
"""

from __future__ import annotations

import numpy as np

# Regular octahedron: the cheapest closed blob (6 vertices, 8 faces); randomly rotated and
# anisotropically scaled it makes an irregular leaf cluster or stone.
OCTAHEDRON_VERTICES = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
)
OCTAHEDRON_TRIANGLES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
    dtype=np.int64,
)


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    phi = (1.0 + 5.0**0.5) / 2.0
    vertices = np.array(
        [
            [-1, phi, 0], [1, phi, 0], [-1, -phi, 0], [1, -phi, 0],
            [0, -1, phi], [0, 1, phi], [0, -1, -phi], [0, 1, -phi],
            [phi, 0, -1], [phi, 0, 1], [-phi, 0, -1], [-phi, 0, 1],
        ],
        dtype=np.float64,
    )
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    triangles = np.array(
        [
            [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
            [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
            [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
            [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
        ],
        dtype=np.int64,
    )
    return vertices, triangles


# Icosahedron: a round-looking sphere for fruit (20 faces).
ICOSAHEDRON_VERTICES, ICOSAHEDRON_TRIANGLES = _icosahedron()

# Unit cube centred at the origin, outward-facing triangles.
_CUBE_VERTICES = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float64
)
_CUBE_TRIANGLES = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # -x
        [4, 6, 7], [4, 7, 5],  # +x
        [0, 4, 5], [0, 5, 1],  # -y
        [2, 3, 7], [2, 7, 6],  # +y
        [0, 2, 6], [0, 6, 4],  # -z
        [1, 5, 7], [1, 7, 3],  # +z
    ],
    dtype=np.int64,
)


def boxes(centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned (then yawed about z) boxes: centres (N,3), full sizes (N,3)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    sizes = np.broadcast_to(np.asarray(sizes, dtype=np.float64), centers.shape)
    yaws = np.broadcast_to(np.asarray(yaws, dtype=np.float64), (len(centers),))
    local = _CUBE_VERTICES[None, :, :] * sizes[:, None, :]
    cos, sin = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    rotated = np.stack(
        [cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1], local[..., 2]],
        axis=-1,
    )
    return rotated + centers[:, None, :], _CUBE_TRIANGLES


def _frames_along(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to each (N,3) unit axis (any consistent choice)."""
    helper = np.where(np.abs(axes[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    first = np.cross(axes, helper)
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    second = np.cross(axes, first)
    return first, second


def cylinders(
    starts: np.ndarray,
    ends: np.ndarray,
    start_radii: np.ndarray | float,
    end_radii: np.ndarray | float | None = None,
    sides: int = 8,
    caps: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Tapered prisms with ``sides`` faces from ``starts`` (N,3) to ``ends`` (N,3)."""
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
    n = len(starts)
    r0 = np.broadcast_to(np.asarray(start_radii, dtype=np.float64), (n,))
    r1 = r0 if end_radii is None else np.broadcast_to(np.asarray(end_radii, dtype=np.float64), (n,))
    axes = ends - starts
    axes = axes / np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-12)
    u, v = _frames_along(axes)
    angles = np.arange(sides) * (2.0 * np.pi / sides)
    ring = np.cos(angles)[None, :, None] * u[:, None, :] + np.sin(angles)[None, :, None] * v[:, None, :]
    bottom = starts[:, None, :] + r0[:, None, None] * ring
    top = ends[:, None, :] + r1[:, None, None] * ring
    parts = [bottom, top]
    k = np.arange(sides)
    k_next = (k + 1) % sides
    triangles = [
        np.stack([k, k_next, sides + k_next], axis=1),
        np.stack([k, sides + k_next, sides + k], axis=1),
    ]
    if caps:
        parts += [starts[:, None, :], ends[:, None, :]]
        bottom_center, top_center = 2 * sides, 2 * sides + 1
        triangles += [
            np.stack([np.full(sides, bottom_center), k_next, k], axis=1),
            np.stack([np.full(sides, top_center), sides + k, sides + k_next], axis=1),
        ]
    return np.concatenate(parts, axis=1), np.concatenate(triangles, axis=0)


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,3,3) uniformly random rotation matrices (from normalised quaternions)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=1,
    )


def instances(
    template_vertices: np.ndarray,
    template_triangles: np.ndarray,
    centers: np.ndarray,
    scales: np.ndarray,
    rotations: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Copies of a template mesh: scaled per axis (N,3), rotated (N,3,3), moved to centres (N,3)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    scales = np.broadcast_to(np.asarray(scales, dtype=np.float64), centers.shape)
    local = template_vertices[None, :, :] * scales[:, None, :]
    if rotations is not None:
        local = np.einsum("nij,nvj->nvi", rotations, local)
    return local + centers[:, None, :], template_triangles


def tufts(bases: np.ndarray, heights: np.ndarray, widths: np.ndarray, leans: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Open three-sided pyramids standing on ``bases`` (N,3): grass and weed tufts."""
    bases = np.asarray(bases, dtype=np.float64).reshape(-1, 3)
    angles = yaws[:, None] + np.array([0.0, 2.0943951, 4.1887902])[None, :]
    foot = bases[:, None, :] + np.stack(
        [widths[:, None] * np.cos(angles), widths[:, None] * np.sin(angles), np.zeros_like(angles)], axis=-1
    )
    tip = bases + np.stack([leans[:, 0], leans[:, 1], heights], axis=-1)
    vertices = np.concatenate([foot, tip[:, None, :]], axis=1)
    triangles = np.array([[0, 1, 3], [1, 2, 3], [2, 0, 3]], dtype=np.int64)
    return vertices, triangles


def height_grid(xs: np.ndarray, ys: np.ndarray, heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A regular-grid surface: ``heights`` (len(ys), len(xs)); returns one "instance"."""
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.stack([gx, gy, heights], axis=-1).reshape(1, -1, 3)
    nx, ny = len(xs), len(ys)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    v00 = (j * nx + i).ravel()
    v10, v01, v11 = v00 + 1, v00 + nx, v00 + nx + 1
    triangles = np.concatenate([np.stack([v00, v10, v11], axis=1), np.stack([v00, v11, v01], axis=1)])
    return vertices, triangles


class MeshBuilder:
    """Collects primitive batches into one triangle soup with a material id per triangle."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._materials: list[np.ndarray] = []
        self._vertex_count = 0

    def add(self, batch: tuple[np.ndarray, np.ndarray], material: int) -> None:
        """Add ``(vertices (N,V,3), triangles (T,3))`` made of ``material``."""
        vertices, template = batch
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.ndim == 2:
            vertices = vertices[None]
        n, per_instance = vertices.shape[:2]
        if n == 0:
            return
        offsets = self._vertex_count + np.arange(n, dtype=np.int64)[:, None, None] * per_instance
        self._triangles.append((template[None, :, :] + offsets).reshape(-1, 3))
        self._vertices.append(vertices.reshape(-1, 3))
        self._materials.append(np.full(n * len(template), material, dtype=np.uint8))
        self._vertex_count += n * per_instance

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> vertices (V,3) float32, triangles (T,3) uint32, triangle_material (T,) uint8."""
        if not self._vertices:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.uint8)
        return (
            np.concatenate(self._vertices).astype(np.float32),
            np.concatenate(self._triangles).astype(np.uint32),
            np.concatenate(self._materials),
        )
