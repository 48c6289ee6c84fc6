"""GNSS fixes (``sensor_msgs/msg/NavSatFix``) from the bag a build reads its scans from.

A bag with one NavSatFix topic has it used without asking; with several, ``topic``
(``map build --gnss-topic``, config ``gnss.topic``) names one. Scan folders have none.
Every message is kept with its status and covariance as the bag says them; which fixes a
build uses is :mod:`slam.gnss`'s decision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.errors import InputError
from slam.io.pointcloud2 import header_stamp_ns
from slam.io.source import ScanSource

NAVSATFIX = "sensor_msgs/msg/NavSatFix"
STATUS_NO_FIX = -1
COVARIANCE_TYPE_UNKNOWN = 0


@dataclass
class GnssFixes:
    topic: str
    stamps_ns: np.ndarray  # (N,) header stamps (log time where a header stamp is 0)
    geodetic: np.ndarray  # (N,3) latitude, longitude (deg), altitude (m, WGS84 ellipsoid)
    status: np.ndarray  # (N,) NavSatStatus.status: -1 no fix, 0 fix, 1 SBAS, 2 GBAS (RTK)
    covariance: np.ndarray  # (N,3,3) ENU position covariance (m^2)
    covariance_type: np.ndarray  # (N,) 0 unknown, 1 approximated, 2 diagonal known, 3 known
    unreadable: int = 0  # messages that could not be deserialised

    def __len__(self) -> int:
        return len(self.stamps_ns)


def _bag_backend(source: ScanSource):
    """The message backend behind ``source`` (through a scan window), or None for folders."""
    inner = getattr(source, "source", source)  # ScanWindow wraps the reader
    return getattr(inner, "_backend", None)


def choose_gnss_topic(label: str, topics: dict[str, tuple[str, int]], requested: str | None) -> str | None:
    """The NavSatFix topic to read: ``requested`` (an error when the bag has no such
    NavSatFix topic), the bag's only one, or None when it has none."""
    fixes = sorted(name for name, (msgtype, _) in topics.items() if msgtype == NAVSATFIX)
    if requested is not None:
        if requested not in topics or topics[requested][0] != NAVSATFIX:
            listed = ", ".join(fixes) or "none"
            raise InputError(f"{label}: no NavSatFix topic {requested!r} (NavSatFix topics: {listed})")
        return requested
    if len(fixes) > 1:
        raise InputError(f"{label}: several NavSatFix topics, choose one with --gnss-topic: {', '.join(fixes)}")
    return fixes[0] if fixes else None


def read_gnss(source: ScanSource, topic: str | None = None) -> GnssFixes | None:
    """The fixes of ``source``'s bag (``topic`` or its only NavSatFix topic), None without any."""
    backend = _bag_backend(source)
    if backend is None:
        if topic is not None:
            raise InputError(f"{source.info.path}: --gnss-topic {topic}: {source.info.kind} scans have no topics")
        return None
    chosen = choose_gnss_topic(source.info.path, backend.topics(), topic)
    if chosen is None:
        return None
    stamps, geodetic, status, covariance, kinds = [], [], [], [], []
    unreadable = 0
    messages = backend.messages(chosen)
    try:
        for log_time, deserialise in messages:
            try:
                message = deserialise()
            except Exception:  # noqa: BLE001 - rosbags' serde errors vary by format; counted
                unreadable += 1
                continue
            stamp = header_stamp_ns(message)
            stamps.append(stamp if stamp else int(log_time))
            geodetic.append((message.latitude, message.longitude, message.altitude))
            status.append(int(message.status.status))
            covariance.append(np.asarray(message.position_covariance, dtype=np.float64).reshape(3, 3))
            kinds.append(int(message.position_covariance_type))
    except InputError:
        raise
    except Exception:  # noqa: BLE001 - damage past the index: keep the fixes read so far
        unreadable += 1
    finally:
        messages.close()
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
    return GnssFixes(
        topic=chosen,
        stamps_ns=np.asarray(stamps, dtype=np.int64)[order],
        geodetic=np.asarray(geodetic, dtype=np.float64).reshape(-1, 3)[order],
        status=np.asarray(status, dtype=np.int64)[order],
        covariance=np.asarray(covariance, dtype=np.float64).reshape(-1, 3, 3)[order],
        covariance_type=np.asarray(kinds, dtype=np.int64)[order],
        unreadable=unreadable,
    )
