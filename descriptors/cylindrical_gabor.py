"""Cylindrical Gabor context (season-invariant, viewpoint-tolerant LiDAR place recognition).

A place is a cloud accumulated over a stretch of travel (``keyframes.place_length``; the
paper uses 20-40 m). Steps (paper Sec. III-IV):

0. (loopmap) The place is levelled on its ground (``level``, ``descriptors.leveling``): a
   pitched mount or a slope tilts the keyframe frame differently for each direction.
1. Origin at the cloud's centroid (viewpoint tolerance; ``origin="sensor"`` keeps the
   keyframe's sensor instead, see docs/recognizers.md). With ``pca=True`` the cloud is also
   turned so that its horizontal principal axis is +x (opposite-direction revisits then give
   the same image); the axis sign comes from the third moment of the points along it, and
   ``compare`` also tries the other sign (a half-turn of the image is an exact permutation of
   the descriptor's column blocks, see below), so a near-symmetric place cannot flip it.
2. Cylindrical coordinates: azimuth ``atan2(y, x)`` and height ``h = arctan(z / l) + pi/2``
   in ``(0, pi)`` (``l = height_scale``; paper: 10-15 m). ``columns`` x ``rows`` (M x N,
   paper 360 x 180) voxels split azimuth and ``h`` evenly; each keeps the point closest to
   the origin.
3. Pixel value from the angle ``alpha`` between the vectors ``P[n-1,m-1] -> P[n,m]`` and
   ``P[n,m] -> P[n+1,m+1]`` (diagonal neighbours; azimuth wraps round):
   ``255 * (1 - alpha / pi)``, 0 where a voxel or a neighbour is empty (Eq. 3).
4. Binarization: 255 where the pixel is non-zero (Eq. 4), ``binarize=False`` keeps the grey
   image.
5. A bank of complex Gabor filters, ``scales`` (S) wavelengths x ``orientations`` (Or),
   default 4 x 4, spatial aspect ratio 1, filter size = image size, applied by FFT
   (circular: the cylinder wraps in azimuth; in height the wrap joins the top and bottom
   rows, |z| > l, which are nearly empty). The magnitude of each response is averaged on a 4 x 4 grid
   of blocks: ``S * Or * 16`` values (256 by default).

Matching is the Euclidean distance of the descriptors, L2-normalised so that a denser
canopy (more occupied pixels) does not by itself move a place away (distances then lie in
[0, 2], true matches typically 0.1-0.3 as for Scan Context's cosine distance, so one
``loops.max_descriptor_distance`` serves both). Retrieval (faiss) uses the features folded
so that a half-turned place has the same key (``retrieval_key``).

Sequence-based temporal consistency: ``sequence_length`` (k) previous places,
``sequence_stride`` places apart, are matched with the current one
(``slam.sequences``; reversed for an opposite-direction traversal, whose database side is
taken a place's length further on: ``opposite_offset``, as `map eval-recognition` does).

The descriptor array is the feature vector followed by one value: the yaw of the image's
column 0 in the place frame (the principal axis with PCA, else 0), from which ``compare``
returns the yaw between two places.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from slam.types import Place

BLOCKS = 4  # the paper's 4 x 4 grid of blocks per filter response
# Descriptor version, stored in ``state()``: 3 = levelled on its ground (``level``) and a
# half-turn-invariant retrieval key (1, unversioned: neither). A crop to ``radius`` round the
# keyframe is an option, off by default: with opposite-direction sequences that compare a
# place's length further on (slam.sequences) the whole place is what both visits share.
VERSION = 3


def principal_yaw(points: np.ndarray) -> float:
    """Yaw of the horizontal principal axis of a (centred) cloud, its sign chosen so the
    points' third moment along it is positive."""
    xy = points[:, :2]
    covariance = xy.T @ xy / max(len(xy), 1)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    axis = eigenvectors[:, np.argmax(eigenvalues)]
    if np.mean((xy @ axis) ** 3) < 0:
        axis = -axis
    return float(np.arctan2(axis[1], axis[0]))


class CylindricalGabor:
    name: ClassVar[str] = "cylindrical-gabor"

    def __init__(
        self,
        columns: int = 360,
        rows: int = 180,
        height_scale: float = 10.0,
        scales: int = 4,
        orientations: int = 4,
        min_wavelength: float = 4.0,
        binarize: bool = True,
        pca: bool = True,
        origin: str = "centroid",
        radius: float | None = None,
        level: bool = True,
        sequence_length: int = 2,
        sequence_stride: int = 4,
        version: int = VERSION,
    ) -> None:
        if columns < 2 * BLOCKS or rows < BLOCKS or columns % BLOCKS or rows % BLOCKS:
            raise ValueError(f"cylindrical-gabor: columns and rows must be multiples of {BLOCKS}")
        if height_scale <= 0 or scales < 1 or orientations < 1 or min_wavelength < 2:
            raise ValueError(
                "cylindrical-gabor needs height_scale > 0, scales >= 1, orientations >= 1, min_wavelength >= 2"
            )
        if origin not in ("centroid", "sensor"):
            raise ValueError(f"cylindrical-gabor: origin must be 'centroid' or 'sensor', not '{origin}'")
        if sequence_length < 0 or sequence_stride < 1:
            raise ValueError("cylindrical-gabor needs sequence_length >= 0 and sequence_stride >= 1")
        if radius is not None and radius <= 0:
            raise ValueError("cylindrical-gabor: radius must be > 0 (or null for the whole place)")
        if version != VERSION:
            raise ValueError(
                f"cylindrical-gabor descriptors of version {version} (this loopmap makes version {VERSION}): "
                "rebuild the map with `map build`"
            )
        self.columns = int(columns)
        self.rows = int(rows)
        self.height_scale = float(height_scale)
        self.scales = int(scales)
        self.orientations = int(orientations)
        self.min_wavelength = float(min_wavelength)
        self.binarize = bool(binarize)
        self.pca = bool(pca)
        self.origin = origin
        self.radius = None if radius is None else float(radius)
        self.level = bool(level)
        self.sequence_length = int(sequence_length)
        self.sequence_stride = int(sequence_stride)

    # -- the image ---------------------------------------------------------------------
    def canonical_frame(self, points: np.ndarray) -> tuple[np.ndarray, float]:
        """The cloud moved to the image origin (its centroid, or the sensor with
        ``origin="sensor"``) and, with ``pca``, turned onto its principal axis; and the yaw of
        the new +x axis in the place frame."""
        centroid = points.mean(axis=0)
        centred = points - centroid if self.origin == "centroid" else points
        if not self.pca:
            return centred, 0.0
        # The axis is a property of the cloud's shape: always from its second and third moments
        # about the centroid, whichever origin the image is taken from.
        yaw = principal_yaw(points - centroid)
        c, s = np.cos(yaw), np.sin(yaw)
        turned = centred.copy()
        turned[:, 0] = c * centred[:, 0] + s * centred[:, 1]
        turned[:, 1] = -s * centred[:, 0] + c * centred[:, 1]
        return turned, yaw

    def nearest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, columns, 3) closest point to the origin in each cylindrical voxel and the
        (rows, columns) mask of non-empty voxels; row 0 is the bottom (h near 0)."""
        azimuth = np.arctan2(points[:, 1], points[:, 0])
        height = np.arctan(points[:, 2] / self.height_scale) + np.pi / 2
        column = np.minimum(((azimuth + np.pi) / (2 * np.pi) * self.columns).astype(np.int64), self.columns - 1)
        row = np.minimum((height / np.pi * self.rows).astype(np.int64), self.rows - 1)
        voxel = row * self.columns + column
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        distance = x * x + y * y + z * z  # squared range, summed as slam.geometry.squared_norms does
        # Sort by voxel, then by distance: the first point of each voxel run is its closest.
        order = np.lexsort((distance, voxel))
        first = order[np.r_[True, voxel[order][1:] != voxel[order][:-1]]]
        image = np.zeros((self.rows * self.columns, 3))
        image[voxel[first]] = points[first]
        mask = np.zeros(self.rows * self.columns, dtype=bool)
        mask[voxel[first]] = True
        return image.reshape(self.rows, self.columns, 3), mask.reshape(self.rows, self.columns)

    def image(self, points: np.ndarray) -> np.ndarray:
        """(rows, columns) cylindrical image in [0, 255] of a cloud already in its canonical
        frame (binary with ``binarize``)."""
        nearest, mask = self.nearest_points(points)
        # Diagonal neighbours: (n-1, m-1) and (n+1, m+1); azimuth wraps, height does not.
        before = np.roll(nearest[:-2], 1, axis=1)
        after = np.roll(nearest[2:], -1, axis=1)
        valid = mask[1:-1] & np.roll(mask[:-2], 1, axis=1) & np.roll(mask[2:], -1, axis=1)
        incoming = nearest[1:-1] - before
        outgoing = after - nearest[1:-1]
        norms = np.linalg.norm(incoming, axis=-1) * np.linalg.norm(outgoing, axis=-1)
        valid &= norms > 0
        cosine = np.einsum("ijk,ijk->ij", incoming, outgoing) / np.where(valid, norms, 1.0)
        alpha = np.arccos(np.clip(cosine, -1.0, 1.0))
        value = np.zeros((self.rows, self.columns))
        value[1:-1] = np.where(valid, 255.0 * (1.0 - alpha / np.pi), 0.0)
        if self.binarize:
            value = np.where(value > 0, 255.0, 0.0)
        return value

    # -- the filter bank -----------------------------------------------------------------
    @property
    def wavelengths(self) -> list[float]:
        """Octave-spaced wavelengths (pixels), one per scale."""
        return [self.min_wavelength * 2.0**s for s in range(self.scales)]

    @cached_property
    def _bank_spectra(self) -> np.ndarray:
        """(filters, rows, columns) FFTs of the Gabor kernels, each centred on pixel (0, 0)
        of an image-sized array (so a filter's footprint is the whole image)."""
        from skimage.filters import gabor_kernel

        spectra = []
        for wavelength in self.wavelengths:
            for k in range(self.orientations):
                # bandwidth 1 octave, sigma_x == sigma_y: spatial aspect ratio 1 as in the paper.
                kernel = gabor_kernel(1.0 / wavelength, theta=k * np.pi / self.orientations)
                padded = np.zeros((self.rows, self.columns), dtype=np.complex128)
                kr, kc = kernel.shape
                kernel = kernel[max(0, (kr - self.rows) // 2): kr - max(0, (kr - self.rows + 1) // 2),
                                max(0, (kc - self.columns) // 2): kc - max(0, (kc - self.columns + 1) // 2)]
                kr, kc = kernel.shape
                padded[:kr, :kc] = kernel
                padded = np.roll(padded, (-(kr // 2), -(kc // 2)), axis=(0, 1))
                spectra.append(np.fft.fft2(padded))
        return np.stack(spectra).astype(np.complex64)

    def block_energies(self, image: np.ndarray) -> np.ndarray:
        """(filters, 4, 4) mean Gabor magnitude per block of the image."""
        from scipy import fft

        spectrum = fft.fft2(image.astype(np.float32))
        responses = fft.ifft2(self._bank_spectra * spectrum[None], axes=(-2, -1), workers=-1)
        magnitude = np.abs(responses)
        b = len(magnitude)
        return magnitude.reshape(b, BLOCKS, self.rows // BLOCKS, BLOCKS, self.columns // BLOCKS).mean(axis=(2, 4))

    # -- the recognizer interface --------------------------------------------------------
    def place_points(self, place: Place) -> np.ndarray:
        """The place's points, levelled on their ground with ``level``
        (``descriptors.leveling``), within ``radius`` (horizontally) of the keyframe when one
        is given (default: the whole place, as the paper's place is)."""
        points = np.asarray(place.points, dtype=np.float64)
        if self.level:
            from descriptors.leveling import level

            points = level(points)
        if self.radius is None:
            return points
        return points[points[:, 0] ** 2 + points[:, 1] ** 2 < self.radius**2]

    def describe(self, place: Place) -> np.ndarray:
        points = self.place_points(place)
        if len(points) == 0:
            return np.zeros(self.feature_size + 1)
        canonical, yaw = self.canonical_frame(points)
        features = self.block_energies(self.image(canonical)).reshape(-1)
        norm = np.linalg.norm(features)
        if norm > 0:
            features = features / norm
        return np.append(features, yaw)

    @property
    def feature_size(self) -> int:
        return self.scales * self.orientations * BLOCKS * BLOCKS

    def retrieval_key(self, descriptor: np.ndarray) -> np.ndarray:
        """The features; under PCA folded so that a half-turned place has the same key
        (``f + h(f)`` and ``|f - h(f)|``, ``h`` the half turn; each part is at most twice the
        features' distance away, so over sqrt(8) the key distance of two places is at most
        their ``compare`` distance, whichever way round they lie)."""
        features = np.asarray(descriptor[:-1], dtype=np.float64)
        if not self.pca:
            return features.astype(np.float32)
        turned = self._half_turn(features)
        return (np.concatenate([features + turned, np.abs(features - turned)]) / np.sqrt(8.0)).astype(np.float32)

    def _half_turn(self, features: np.ndarray) -> np.ndarray:
        """The features of the same cloud turned by pi about z: the image's columns shift by
        half a turn, so (the FFT being circular in azimuth) each response's column blocks
        roll by two."""
        blocks = features.reshape(-1, BLOCKS, BLOCKS)
        return np.roll(blocks, BLOCKS // 2, axis=-1).reshape(-1)

    def compare(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
        """Euclidean distance of the L2-normalised features, under PCA the better of the
        candidate as it is and half-turned, with the yaw between the places."""
        q, c = np.asarray(query, dtype=np.float64), np.asarray(candidate, dtype=np.float64)
        straight = float(np.linalg.norm(q[:-1] - c[:-1]))
        if not self.pca:
            return straight, None
        turned = float(np.linalg.norm(q[:-1] - self._half_turn(c[:-1])))
        flip = np.pi if turned < straight else 0.0
        return min(straight, turned), float(np.angle(np.exp(1j * (c[-1] - q[-1] + flip))))

    def state(self) -> dict[str, Any]:
        return {
            "columns": self.columns,
            "rows": self.rows,
            "height_scale": self.height_scale,
            "scales": self.scales,
            "orientations": self.orientations,
            "min_wavelength": self.min_wavelength,
            "binarize": self.binarize,
            "pca": self.pca,
            "origin": self.origin,
            "radius": self.radius,
            "level": self.level,
            "sequence_length": self.sequence_length,
            "sequence_stride": self.sequence_stride,
            "version": VERSION,
        }
