"""WGS84 <-> a local ENU frame and UTM (pyproj): the frame GNSS fixes are used in.

An :class:`EnuFrame` is anchored at a WGS84 origin (latitude, longitude, ellipsoidal height):
x east, y north, z up, in metres, exact through PROJ's geocentric ``cart`` and ``topocentric``
operations (no flat-earth approximation). Its UTM zone is the one of the origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class EnuFrame:
    latitude: float  # deg
    longitude: float  # deg
    height: float  # m, WGS84 ellipsoidal

    @cached_property
    def _pipeline(self):
        import pyproj

        return pyproj.Transformer.from_pipeline(
            "+proj=pipeline +step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={self.latitude!r} +lon_0={self.longitude!r} "
            f"+h_0={self.height!r}"
        )

    def to_enu(self, latitude, longitude, height) -> np.ndarray:
        """(N,3) east, north, up (m) of WGS84 positions (deg, deg, m)."""
        e, n, u = self._pipeline.transform(
            np.asarray(longitude, dtype=np.float64), np.asarray(latitude, dtype=np.float64),
            np.asarray(height, dtype=np.float64),
        )
        return np.column_stack([np.atleast_1d(e), np.atleast_1d(n), np.atleast_1d(u)])

    def to_geodetic(self, enu: np.ndarray) -> np.ndarray:
        """(N,3) latitude, longitude (deg), ellipsoidal height (m) of ENU positions."""
        from pyproj.enums import TransformDirection

        enu = np.atleast_2d(np.asarray(enu, dtype=np.float64))
        lon, lat, h = self._pipeline.transform(enu[:, 0], enu[:, 1], enu[:, 2], direction=TransformDirection.INVERSE)
        return np.column_stack([np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(h)])

    @cached_property
    def utm_epsg(self) -> int:
        """EPSG code of the WGS84 UTM zone (standard 6 degree zones) holding the origin."""
        zone = int((self.longitude + 180.0) // 6.0) % 60 + 1
        return (32600 if self.latitude >= 0 else 32700) + zone

    @property
    def utm_zone(self) -> str:
        """e.g. ``32N``."""
        code = self.utm_epsg
        return f"{code % 100}{'N' if code < 32700 else 'S'}"

    def enu_to_utm(self, bounds: np.ndarray) -> tuple[np.ndarray, float]:
        """The 4x4 affine map from ENU to UTM (easting, northing, ellipsoidal height) fitted
        over the box ``bounds`` ((2,3): min, max corner, m), and its largest residual (m).

        UTM is conformal, not rigid: its scale (0.9996 on the central meridian, up to about
        1.001 at a zone's edge) and grid convergence are in the fit, which over a field's
        extent leaves residuals of millimetres (the earth's curvature in height).
        """
        import pyproj

        low, high = np.asarray(bounds, dtype=np.float64) - [[10.0] * 3, [-10.0] * 3]
        axes = [np.linspace(low[i], high[i], 5) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        geodetic = self.to_geodetic(grid)
        to_utm = pyproj.Transformer.from_crs("EPSG:4979", f"EPSG:{self.utm_epsg}", always_xy=True)
        easting, northing = to_utm.transform(geodetic[:, 1], geodetic[:, 0])
        target = np.column_stack([easting, northing, geodetic[:, 2]])
        design = np.column_stack([grid, np.ones(len(grid))])
        solution, *_ = np.linalg.lstsq(design, target, rcond=None)
        affine = np.eye(4)
        affine[:3, :4] = solution.T
        residual = float(np.max(np.linalg.norm(design @ solution - target, axis=1)))
        return affine, residual

    def to_json(self) -> dict:
        return {
            "latitude_deg": self.latitude,
            "longitude_deg": self.longitude,
            "height_m": self.height,
            "datum": "WGS84 (EPSG:4979), ellipsoidal height",
            "axes": "x east, y north, z up (m), tangent plane at the origin",
        }
