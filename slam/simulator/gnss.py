"""Simulated RTK GNSS: ``sensor_msgs/msg/NavSatFix`` from the route, with canopy and multipath.

The simulator's world frame is the local ENU frame of ``GnssOptions.origin`` (x east, y north,
z up; world z = 0 is the origin's ellipsoidal height). Every epoch (10 or 1 Hz, stamped
``start_stamp_ns + k / rate``) the antenna (``lever_arm`` in the LiDAR frame) is measured
with the error of the receiver's state, which follows a Markov chain driven by the sky the
canopy hides:

* ``fixed``: RTK fixed, white error of ``fixed_sigma`` (horizontal; twice that vertical);
* ``float``: RTK float, a slowly wandering error of ``float_sigma`` (first order, 20 s);
* ``none``: no fix (status -1, NaN position): outages under tall canopy;
* ``multipath``: bursts (0.3-1.5 s) of a 1-5 m offset while the receiver still reports its
  state's covariance: the outliers a build must find;
* ``dropout``: a share of epochs with no message at all (a lossy link, a logging gap).

Canopy: inside the block (along a row, between the outer rows) the canopy top rises
``tree_height - antenna height`` above the antenna at half an aisle to each side; the
elevation angle it hides (0 below 15 deg, 1 from 60 deg, times ``canopy``) drives the chain.
Indoors there is no sky: GNSS is not simulated there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

if TYPE_CHECKING:
    from slam.simulator.session import Simulation

STREAM_GNSS = 11
STATUS_NO_FIX, STATUS_GBAS_FIX = -1, 2
SERVICE_GPS_GLONASS_GALILEO = 1 | 2 | 8
STATES = ("fixed", "float", "none")
FLOAT_TIME_CONSTANT_S = 20.0


class GnssOptions(BaseModel):
    """The scenario's ``gnss`` section (off unless ``enabled``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(False, description="write NavSatFix messages (orchard and vineyard worlds)")
    topic: str = Field("/gnss", description="NavSatFix topic")
    rate_hz: int = Field(10, description="fix rate, 10 or 1 Hz")
    origin: tuple[float, float, float] = Field(
        (46.2300, 7.3600, 480.0), description="WGS84 latitude, longitude (deg), ellipsoidal height (m) of the world origin"
    )
    lever_arm: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.5), description="antenna position in the LiDAR frame (m)"
    )
    fixed_sigma: float = Field(0.02, gt=0, le=0.2, description="RTK fixed horizontal error, 1 sigma (m)")
    float_sigma: float = Field(0.3, gt=0, le=3.0, description="RTK float horizontal error, 1 sigma (m)")
    canopy: float = Field(1.0, ge=0, le=3.0, description="scale of the canopy's effect (0: open sky everywhere)")
    multipath: float = Field(0.02, ge=0, le=0.5, description="share of epochs in a multipath burst")
    dropout: float = Field(0.0, ge=0, le=0.9, description="share of epochs with no message")

    @field_validator("rate_hz")
    @classmethod
    def _known_rate(cls, value: int) -> int:
        if value not in (1, 10):
            raise ValueError("gnss rate_hz must be 1 or 10")
        return value

    @field_validator("origin", "lever_arm", mode="before")
    @classmethod
    def _from_text(cls, value):
        # `map simulate --gnss-origin 46.2,7.36,480` gives text.
        return [float(v) for v in value.split(",")] if isinstance(value, str) else value


@dataclass
class GnssTrack:
    """The epochs of one session (message-less dropouts excluded)."""

    stamps_ns: np.ndarray  # (N,)
    geodetic: np.ndarray  # (N,3) lat, lon, h as reported (NaN without a fix)
    covariance: np.ndarray  # (N,3) reported ENU variances (m^2)
    state: np.ndarray  # (N,) index into STATES
    multipath: np.ndarray  # (N,) bool
    truth_enu: np.ndarray  # (N,3) true antenna position, world (ENU) frame

    def counts(self) -> dict[str, int]:
        counts = {name: int(np.sum(self.state == i)) for i, name in enumerate(STATES)}
        counts["multipath"] = int(self.multipath.sum())
        return counts


def _occlusion(simulation: Simulation, antenna: np.ndarray, scale: float) -> np.ndarray:
    """(N,) 0 (open sky) .. 1 (deep canopy) at world antenna positions."""
    layout = simulation.layout
    if scale == 0 or not hasattr(layout, "row_spacing"):
        return np.zeros(len(antenna))
    x, y = antenna[:, 0], antenna[:, 1]
    ground = simulation.world.terrain.height(x, y)
    rise = layout.tree_height - (antenna[:, 2] - ground)
    half = layout.row_spacing / 2
    elevation = np.degrees(np.arctan2(np.maximum(rise, 0.0), half))
    hidden = np.clip((elevation - 15.0) / 45.0, 0.0, 1.0)
    inside_rows = (y >= 0) & (y <= layout.row_length)
    last = (layout.rows - 1) * layout.row_spacing
    between = (x > 0) & (x < last)  # rows on both sides
    beside = ((x > -half * 2) & (x <= 0)) | ((x >= last) & (x < last + half * 2))  # one side only
    return np.clip(scale * hidden * np.where(inside_rows & between, 1.0, np.where(inside_rows & beside, 0.5, 0.0)), 0, 1)


def simulate_gnss(simulation: Simulation, options: GnssOptions) -> GnssTrack:
    """The fixes of ``simulation``'s produced scans' time span (seeded by the scenario's seed)."""
    from slam.geodesy import EnuFrame

    rng = np.random.default_rng([int(simulation.config.seed) & 0xFFFFFFFF, STREAM_GNSS])
    period = 1.0 / options.rate_hz
    times = np.arange(0.0, simulation.duration, period)
    poses = simulation.world_pose_at(times)
    lever = np.array(options.lever_arm, dtype=np.float64)
    truth = poses[:, :3, :3] @ lever + poses[:, :3, 3]
    occlusion = _occlusion(simulation, truth, options.canopy)
    n = len(times)
    state = np.zeros(n, dtype=np.int64)
    current = 0
    for k in range(n):
        o = occlusion[k]
        rates = {  # per second, from the current state
            0: {1: 0.02 + 0.3 * o},
            1: {0: 0.05 + 0.5 * (1 - o), 2: 0.2 * o},
            2: {1: 0.5},
        }[current]
        for target, rate in rates.items():
            if rng.random() < 1.0 - np.exp(-rate * period):
                current = target
                break
        state[k] = current
    # Errors: white when fixed, first-order Gauss-Markov when float.
    sigma_v = np.array([1.0, 1.0, 2.0])
    error = rng.normal(0.0, options.fixed_sigma, (n, 3)) * sigma_v
    phi = np.exp(-period / FLOAT_TIME_CONSTANT_S)
    wander = np.zeros((n, 3))
    drift = rng.normal(0.0, options.float_sigma, 3) * sigma_v
    for k in range(n):
        drift = phi * drift + np.sqrt(1 - phi**2) * rng.normal(0.0, options.float_sigma, 3) * sigma_v
        wander[k] = drift
    error = np.where((state == 1)[:, None], wander, error)
    multipath = np.zeros(n, dtype=bool)
    mean_burst = 0.9  # s
    k = 0
    while k < n:
        if state[k] != 2 and rng.random() < options.multipath * period / mean_burst:
            length = max(1, int(round(rng.uniform(0.3, 1.5) / period)))
            angle = rng.uniform(0, 2 * np.pi)
            offset = rng.uniform(1.0, 5.0) * np.array([np.cos(angle), np.sin(angle), rng.uniform(-0.5, 0.5)])
            span = slice(k, min(n, k + length))
            multipath[span] = state[span] != 2
            error[span] += np.where(multipath[span, None], offset, 0.0)
            k += length
        else:
            k += 1
    sent = rng.random(n) >= options.dropout
    frame = EnuFrame(*options.origin)
    geodetic = frame.to_geodetic(truth + error)
    geodetic[state == 2] = np.nan
    sigma = np.where(state == 1, options.float_sigma, np.where(state == 0, options.fixed_sigma, np.nan))
    covariance = (sigma[:, None] * sigma_v) ** 2
    stamps = simulation.config.start_stamp_ns + np.round(times * 1e9).astype(np.int64)
    return GnssTrack(stamps[sent], geodetic[sent], covariance[sent], state[sent], multipath[sent], truth[sent])


def encode_navsatfix(typestore, stamp_ns: int, geodetic: np.ndarray, variances: np.ndarray, fixed: bool,
                     frame_id: str = "gnss", seq: int = 0):
    """A ``sensor_msgs/msg/NavSatFix``; covariance diagonal (ENU, m^2), or unknown without a fix."""
    from slam.io.pointcloud2 import make_header

    types = typestore.types
    status = types["sensor_msgs/msg/NavSatStatus"](
        status=STATUS_GBAS_FIX if fixed else STATUS_NO_FIX, service=SERVICE_GPS_GLONASS_GALILEO
    )
    covariance = np.zeros(9)
    if fixed:
        covariance[[0, 4, 8]] = variances
    return types["sensor_msgs/msg/NavSatFix"](
        header=make_header(typestore, int(stamp_ns), frame_id, seq=seq),
        status=status,
        latitude=float(geodetic[0]),
        longitude=float(geodetic[1]),
        altitude=float(geodetic[2]),
        position_covariance=covariance,
        position_covariance_type=2 if fixed else 0,  # COVARIANCE_TYPE_DIAGONAL_KNOWN / UNKNOWN
    )
