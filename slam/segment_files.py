"""Map segments kept on disk until the map is assembled.

A build needs a keyframe's map segment twice: when it is made and when the corrected map is
assembled from all of them at the end. Held in memory in between, the segments were most of a
long build's memory and grew with the bag (docs/benchmarks.md, hour-long bags).
``SegmentFiles`` writes each segment to a folder as it is made (``.npy``, the arrays' own dtype,
so what is read back is bit for bit what was made) and reads them back one at a time, so only
the segments being used are in memory. The folder is the caller's to place: `map build` puts it
in its staging folder, which is removed however the build ends (``pipelines.output``).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from slam.keyframes import Segment


class SegmentFiles(Sequence[Segment]):
    """A list of segments (``append``, ``len``, index, iterate, ``clear``) whose arrays live in
    ``folder``: segment i is ``{i}.points.npy`` and, when it has intensity,
    ``{i}.intensity.npy``. Only the keyframe ids and which segments have intensity are in
    memory."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir()
        self._keyframe_ids: list[int] = []
        self._has_intensity: list[bool] = []

    def append(self, segment: Segment) -> None:
        i = len(self._keyframe_ids)
        np.save(self.folder / f"{i}.points.npy", segment.points, allow_pickle=False)
        if segment.intensity is not None:
            np.save(self.folder / f"{i}.intensity.npy", segment.intensity, allow_pickle=False)
        self._keyframe_ids.append(segment.keyframe_id)
        self._has_intensity.append(segment.intensity is not None)

    def __len__(self) -> int:
        return len(self._keyframe_ids)

    def __getitem__(self, i: int) -> Segment:  # type: ignore[override]  # no slices
        i = range(len(self))[i]  # negative indices; IndexError past the end
        intensity = np.load(self.folder / f"{i}.intensity.npy", allow_pickle=False) if self._has_intensity[i] else None
        return Segment(self._keyframe_ids[i], np.load(self.folder / f"{i}.points.npy", allow_pickle=False), intensity)

    def __iter__(self) -> Iterator[Segment]:
        return (self[i] for i in range(len(self)))

    def clear(self) -> None:
        """Forget every segment and remove the folder."""
        shutil.rmtree(self.folder, ignore_errors=True)
        self._keyframe_ids.clear()
        self._has_intensity.clear()
