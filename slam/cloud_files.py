"""Clouds a build keeps on disk until it needs them: keyframes' map segments and places.

A build needs a keyframe's map segment when it is made and when the corrected map is
assembled at the end, and its place when it is made, when a later keyframe's loop candidate
is verified against it and when map.db is written. Held in memory in between, they were most
of a long build's memory and grew with the bag (docs/benchmarks.md, hour-long bags).
``CloudFiles`` writes each cloud to a folder as it is made (``.npy``, the arrays' own dtype,
so what is read back is bit for bit what was made) and reads it back at each use, so only
the clouds being used are in memory. The folder is the caller's to place: `map build` puts
it in its staging folder, which is removed however the build ends (``pipelines.output``).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from slam.keyframes import Segment
from slam.types import Place


class CloudFiles:
    """Clouds by number in ``folder``: cloud i is ``{i}.points.npy`` and, when it has
    intensity, ``{i}.intensity.npy``."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir()

    def write(self, i: int, points: np.ndarray, intensity: np.ndarray | None) -> None:
        np.save(self.folder / f"{i}.points.npy", points, allow_pickle=False)
        if intensity is not None:
            np.save(self.folder / f"{i}.intensity.npy", intensity, allow_pickle=False)

    def points(self, i: int) -> np.ndarray:
        return np.load(self.folder / f"{i}.points.npy", allow_pickle=False)

    def intensity(self, i: int) -> np.ndarray:
        return np.load(self.folder / f"{i}.intensity.npy", allow_pickle=False)

    def remove(self) -> None:
        """Remove the folder and every cloud in it."""
        shutil.rmtree(self.folder, ignore_errors=True)


class SegmentFiles(Sequence[Segment]):
    """A list of segments (``append``, ``len``, index, iterate, ``clear``) whose clouds are
    ``CloudFiles`` in ``folder``; only the keyframe ids and which segments have intensity are
    in memory."""

    def __init__(self, folder: Path) -> None:
        self.files = CloudFiles(folder)
        self._keyframe_ids: list[int] = []
        self._has_intensity: list[bool] = []

    @property
    def folder(self) -> Path:
        return self.files.folder

    def append(self, segment: Segment) -> None:
        self.files.write(len(self), segment.points, segment.intensity)
        self._keyframe_ids.append(segment.keyframe_id)
        self._has_intensity.append(segment.intensity is not None)

    def __len__(self) -> int:
        return len(self._keyframe_ids)

    def __getitem__(self, i: int) -> Segment:  # type: ignore[override]  # no slices
        i = range(len(self))[i]  # negative indices; IndexError past the end
        intensity = self.files.intensity(i) if self._has_intensity[i] else None
        return Segment(self._keyframe_ids[i], self.files.points(i), intensity)

    def __iter__(self) -> Iterator[Segment]:
        return (self[i] for i in range(len(self)))

    def clear(self) -> None:
        """Forget every segment and remove the folder."""
        self.files.remove()
        self._keyframe_ids.clear()
        self._has_intensity.clear()


class StoredPlace(Place):
    """A place whose clouds are in ``CloudFiles``: ``points`` and ``intensity`` are read
    from disk at each use (what reads them keeps them only while it uses them)."""

    def __init__(self, place: Place, files: CloudFiles, number: int) -> None:
        files.write(number, place.points, place.intensity)
        self.keyframe_id, self.stamp_ns, self.scan_indices = place.keyframe_id, place.stamp_ns, place.scan_indices
        self._files, self._number, self._has_intensity = files, number, place.intensity is not None

    @property
    def points(self) -> np.ndarray:  # type: ignore[override]
        return self._files.points(self._number)

    @property
    def intensity(self) -> np.ndarray | None:  # type: ignore[override]
        return self._files.intensity(self._number) if self._has_intensity else None
