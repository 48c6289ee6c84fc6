"""Reading every LiDAR input a ROS user has, and writing bags.

``open_source(path)`` picks the reader from what the path is, the way KISS-ICP's dataloader
choice does, and validates eagerly (path, format, topic) so mistakes surface before any
processing:

==========================================  ================================================
input                                       reader
==========================================  ================================================
rosbag2 folder (``metadata.yaml``; mcap or  :class:`slam.io.bags.BagSource` over rosbags'
sqlite3 storage), bare ``.mcap`` (ROS 2     ``AnyReader``
profile), lone ``.db3``, ROS 1 ``.bag``
``.mcap`` with the ROS 1 profile; a         :class:`slam.io.bags.BagSource` over
truncated ``.mcap`` or ``.bag``             :mod:`slam.io.linear_readers` (record walk +
                                            rosbags' deserialisers; warns in info.warnings)
folder of KITTI ``.bin`` scans (or a        :class:`slam.io.folders.KittiBinSource`
sequence folder with ``velodyne/``)
folder of ``.pcd`` / ``.ply`` scans         :class:`slam.io.folders.CloudFileSource`
==========================================  ================================================

Detection is by content (file magic bytes, ``metadata.yaml``), see :mod:`slam.io.detect`.

Heavy libraries (rosbags, open3d) are imported only when a reader needs them, so
``import slam.io`` stays cheap.
"""

from __future__ import annotations

from pathlib import Path

from slam.io.source import ScanSource
from slam.io.writer import write_bag

__all__ = ["ScanSource", "open_source", "write_bag"]


def open_source(path: str | Path, topic: str | None = None, scan_range: tuple | None = None) -> ScanSource:
    """A :class:`ScanSource` for ``path``, or :class:`slam.errors.InputError` saying why not.

    ``topic`` selects the PointCloud2 topic of a bag; without it the bag's only PointCloud2
    topic is used.  It is ignored for folders of scan files.  ``scan_range`` =
    ``(start, stop[, step])`` (any may be None) keeps only those scans (``ScanWindow``).
    """
    from slam.io.detect import open_detected

    source = open_detected(Path(path), topic)
    if scan_range is not None and any(v is not None for v in scan_range):
        from slam.io.source import ScanWindow

        source = ScanWindow(source, *scan_range)
    return source
