"""The map database (``map.db``): what relocalization and multi-session merging need of a map.

One file, a ZIP archive of ``.npy`` arrays and one ``manifest.json`` (no pickle: arrays are
read with ``allow_pickle=False``), whose archive comment carries the format version and the
SHA-256 of every byte before the digest, so a truncated or altered file is refused on open.
The layout is documented in ``docs/database.md``; ``FORMAT_VERSION`` changes whenever it does.

Per keyframe: id, session, stamp, optimized pose (map frame = sensor frame of the first scan
of the first session), odometry pose, travel, the place cloud voxelized at the verification
voxel and quantized to int16, and the descriptor of every stored recognizer. Per recognizer:
its ``state()`` (JSON values and arrays) and its faiss index. Plus the resolved config, the
sensor/input info of each session, the accepted loops and the software version.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import secrets
import time
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from slam.errors import InputError
from slam.leftovers import removed_when_done
from slam.types import Place, Recognizer, RecognizerFactory

FORMAT = "loopmap-map-db"
FORMAT_VERSION = 1
# The archive comment: this prefix, then the hex SHA-256 of all bytes before the digest.
_TRAILER = re.compile(rb"loopmap-map-db/(\d+) sha256:([0-9a-f]{64})\Z")
_DIGEST_LENGTH = 64
_INT16_LIMIT = 32767
_ARRAY_TAG = "$array"


def _software_version() -> str:
    import slam

    return slam.__version__


@dataclass
class RecognizerData:
    """One recognizer's parameters, the descriptors of every keyframe and their retrieval keys.

    The entry is data only: ``recognizer(restore)`` rebuilds the recognizer with the factory
    the caller passes (``descriptors.from_state``), so this module never imports ``descriptors``.
    """

    name: str
    state: dict[str, Any]
    descriptors: np.ndarray  # (K, ...) one per keyframe, in keyframe order
    keys: np.ndarray  # (K, D) float32 retrieval_key of each descriptor
    index: Any = None  # slam.retrieval.KeyIndex over the keys, ids = keyframe rows

    def recognizer(self, restore: RecognizerFactory) -> Recognizer:
        """The recognizer rebuilt from its stored parameters by ``restore``."""
        try:
            return restore(self.name, self.state)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"recognizer {self.name!r} cannot be rebuilt from the database: {exc}") from None

    def search_index(self):
        """The faiss ``KeyIndex`` over this recognizer's keys (built when missing)."""
        if self.index is None:
            self.index = _key_index(np.arange(len(self.keys)), self.keys)
        return self.index


@dataclass
class MapDatabase:
    """A map ready for relocalization: keyframes (rows ``0..K-1``) with places and descriptors.

    ``place_points`` holds every place, quantized, concatenated; place ``k`` is rows
    ``place_offsets[k]:place_offsets[k+1]`` times ``place_quantum`` (metres, keyframe frame).
    """

    stamps_ns: np.ndarray  # (K,) int64
    poses: np.ndarray  # (K,4,4) optimized, map frame
    odometry_poses: np.ndarray  # (K,4,4) odometry, each session's own frame
    travel: np.ndarray  # (K,) m travelled in its session when the keyframe was taken
    sessions: np.ndarray  # (K,) int32 session of each keyframe
    scan_indices: np.ndarray  # (K,) int64 scan of the session that started the keyframe
    # Read from a file: arrays. Made by a build: ``PlaceColumn``s, read a place at a time as
    # they are written (``database_from_keyframes``), which ``place`` cannot slice.
    place_points: "np.ndarray | PlaceColumn"  # (P,3) int16
    place_offsets: np.ndarray  # (K+1,) int64
    place_quantum: float
    place_voxel_size: float
    place_intensity: "np.ndarray | PlaceColumn | None"  # (P,) float16
    recognizers: dict[str, RecognizerData]
    default_recognizer: str
    config: dict[str, Any]  # the resolved LoopmapConfig of the mapping run, as a dict
    session_info: list[dict[str, Any]]  # per session: input, kind, topic, fields, scans, ...
    loops: np.ndarray = field(default_factory=lambda: np.empty((0, 2), np.int64))  # (L,2) match, query rows
    loop_transforms: np.ndarray = field(default_factory=lambda: np.empty((0, 4, 4)))  # query -> match
    loop_information: np.ndarray = field(default_factory=lambda: np.empty((0, 6, 6)))
    loop_rmse: np.ndarray = field(default_factory=lambda: np.empty(0))
    # (K,) bool: the keyframe's place holds scans of an unreliable odometry span
    # (``slam.health.reject_unsound_loops``): no loop may be closed on it. None: none known
    # (databases written before the flag existed).
    unsound_places: np.ndarray | None = None
    software_version: str = field(default_factory=_software_version)
    created_utc: str = ""
    digest: str = ""  # SHA-256 of the file it was read from (empty before writing)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def unsound(self, row: int) -> bool:
        """Whether keyframe ``row``'s place was made on unreliable odometry (``unsound_places``)."""
        return self.unsound_places is not None and bool(self.unsound_places[row])

    def place(self, row: int) -> np.ndarray:
        """(M,3) float64 place cloud of keyframe ``row`` in its own frame."""
        start, end = self.place_offsets[row], self.place_offsets[row + 1]
        return self.place_points[start:end].astype(np.float64) * self.place_quantum

    def loop_config(self):
        """The mapping run's configuration as a ``LoopmapConfig``."""
        from pydantic import ValidationError

        from slam.config import LoopmapConfig

        try:
            config = LoopmapConfig(**self.config)
        except ValidationError as exc:
            first = exc.errors()[0]
            key = ".".join(str(part) for part in first["loc"])
            raise InputError(f"the database's config does not fit this loopmap ('{key}': {first['msg']}): rebuild the map") from None
        # It was written whole (model_dump): a setting missing now would silently be a default.
        missing = _first_missing(config.model_dump(mode="json"), self.config)
        if missing is not None:
            raise InputError(f"the database's config lacks '{missing}', which every map of this loopmap stores: rebuild the map")
        return config


def _first_missing(full: dict, stored: dict, prefix: str = "") -> str | None:
    """The first key of ``full`` (nested) that ``stored`` does not have, or None."""
    for key, value in full.items():
        if key not in stored:
            return prefix + key
        if isinstance(value, dict) and isinstance(stored[key], dict):
            missing = _first_missing(value, stored[key], f"{prefix}{key}.")
            if missing is not None:
                return missing
    return None


# -- building one from a mapping run ----------------------------------------------------------

class QuantizedPlaces:
    """Places voxelized at ``voxel_size`` and quantized to int16 with one quantum, made a place
    at a time whenever they are read (``columns``), so that a build's places, on disk
    (``slam.cloud_files.StoredPlace``), are written to map.db without all of them, or the
    quantized whole, being in memory at once.

    The quantum is the finest multiple of 1 mm that fits the largest coordinate; ICP
    verification voxelizes at ``voxel_size`` anyway, so this loses nothing it uses. Made here
    in a first pass over the places: the largest coordinate, the sizes (``offsets``) and
    whether every place has intensity.
    """

    def __init__(self, places: Sequence[Place], voxel_size: float) -> None:
        self.places, self.voxel_size = places, float(voxel_size)
        # Places this pass finds at one point per voxel are read as they are later (a build's
        # places all are): voxelized once, not at every read.
        sizes, largest, has_intensity, self._already = [], 0.0, bool(places), []
        for place in places:
            points, intensity, as_they_are = self._thinned(place)
            self._already.append(as_they_are)
            sizes.append(len(points))
            if len(points):
                largest = max(largest, float(np.abs(points).max()))
            has_intensity = has_intensity and intensity is not None
        self.has_intensity = has_intensity
        self.quantum = float(max(np.ceil((largest or 1.0) / _INT16_LIMIT * 1000.0) / 1000.0, 0.001))
        self.offsets = np.zeros(len(sizes) + 1, dtype=np.int64)
        self.offsets[1:] = np.cumsum(sizes)

    def _thinned(self, place: Place) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """The place's points and intensity at the voxel, and whether they were already."""
        from slam.geometry import voxel_downsample

        points, intensity = np.asarray(place.points), place.intensity
        kept, kept_intensity = voxel_downsample(np.asarray(points, dtype=np.float64), self.voxel_size, intensity)
        if len(kept) == len(points):
            return points, intensity, True  # already one point per voxel: the place's own points
        return kept, kept_intensity, False

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def rows(self, index: int, part: int) -> np.ndarray:
        """Place ``index``'s (n,3) int16 points (``part`` 0) or (n,) float16 intensity (1)."""
        place = self.places[index]
        if not self._already[index]:
            points, intensity = self._thinned(place)[:2]
        else:  # read from disk only the member asked for
            points, intensity = (place.points, None) if part == 0 else (None, place.intensity)
        if part == 0:
            return np.round(np.asarray(points, dtype=np.float64) / self.quantum).astype(np.int16).reshape(-1, 3)
        return np.asarray(intensity).astype(np.float16)

    def columns(self) -> tuple["PlaceColumn", "PlaceColumn | None"]:
        """The points and the intensity (None where a place has none), each read a place at a time."""
        return PlaceColumn(self, 0), (PlaceColumn(self, 1) if self.has_intensity else None)

    def arrays(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The points and the intensity, whole, in memory."""
        points, intensity = self.columns()
        return points.array(), (None if intensity is None else intensity.array())


class PlaceColumn:
    """The points (``part`` 0: (P,3) int16) or the intensity (1: (P,) float16) of
    ``QuantizedPlaces`` as ``write_database`` writes them: ``shape``, ``dtype`` and the rows a
    place at a time (``chunks``); ``len`` is P."""

    def __init__(self, places: QuantizedPlaces, part: int) -> None:
        self.places, self.part = places, part
        self.dtype = np.dtype(np.int16 if part == 0 else np.float16)
        self.shape = (len(places), 3) if part == 0 else (len(places),)

    def __len__(self) -> int:
        return len(self.places)

    def chunks(self) -> Iterator[np.ndarray]:
        for index in range(len(self.places.places)):
            yield self.places.rows(index, self.part)

    def array(self) -> np.ndarray:
        whole = np.empty(self.shape, dtype=self.dtype)
        start = 0
        for chunk in self.chunks():
            whole[start:start + len(chunk)] = chunk
            start += len(chunk)
        return whole


def quantize_places(places: Sequence[Place], voxel_size: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray | None]:
    """(points, offsets, quantum, intensity) of ``QuantizedPlaces``, in memory."""
    quantized = QuantizedPlaces(places, voxel_size)
    points, intensity = quantized.arrays()
    return points, quantized.offsets, quantized.quantum, intensity


def database_from_keyframes(
    keyframes: Sequence,
    poses: np.ndarray,
    loops: Sequence,
    config,
    source_info,
    recognizers: Sequence[tuple[str, Recognizer]],
    scans: int,
    unsound_places: Sequence[bool] | None = None,
) -> MapDatabase:
    """A one-session database from a mapping run's keyframes (``slam.types.Keyframe``).

    ``recognizers`` are (registry name, recognizer) pairs; the first is the one the run used
    (its descriptors are on the keyframes), the others' descriptors are taken from the
    keyframes' ``stored_descriptors`` or, where missing, made here from the places with the
    parameters they come with (a calibrated MSCD is configured with its ``layers_file``).
    """
    places = [kf.place for kf in keyframes]
    entries: dict[str, RecognizerData] = {}
    for position, (name, recognizer) in enumerate(recognizers):
        if position == 0 and all(kf.descriptor is not None for kf in keyframes):
            descriptors = np.stack([kf.descriptor for kf in keyframes])
        elif position > 0 and all(name in kf.stored_descriptors for kf in keyframes):
            descriptors = np.stack([kf.stored_descriptors[name] for kf in keyframes])
        else:
            descriptors = np.stack([recognizer.describe(place) for place in places])
        entries[name] = RecognizerData(name, recognizer.state(), descriptors, retrieval_keys(recognizer, descriptors))
    voxel = float(config.database.place_voxel_size)
    # Read a place at a time when written (a build's places are on disk).
    quantized = QuantizedPlaces(places, voxel)
    points, intensity = quantized.columns()
    accepted = [edge for edge in loops if edge.accepted]
    info = {
        "input": source_info.path, "input_kind": source_info.kind, "topic": source_info.topic,
        "fields": list(source_info.fields), "scans": int(scans), "keyframes": len(keyframes),
        "travel_m": round(float(keyframes[-1].travel), 3) if keyframes else 0.0,
    }
    return MapDatabase(
        stamps_ns=np.array([kf.stamp_ns for kf in keyframes], dtype=np.int64),
        poses=np.asarray(poses, dtype=np.float64),
        odometry_poses=np.stack([kf.pose for kf in keyframes]).astype(np.float64),
        travel=np.array([kf.travel for kf in keyframes], dtype=np.float64),
        sessions=np.zeros(len(keyframes), dtype=np.int32),
        scan_indices=np.array([kf.scan_index for kf in keyframes], dtype=np.int64),
        place_points=points, place_offsets=quantized.offsets, place_quantum=quantized.quantum, place_voxel_size=voxel,
        place_intensity=intensity, recognizers=entries, default_recognizer=recognizers[0][0],
        config=config.model_dump(mode="json"), session_info=[info],
        loops=np.array([[e.match_id, e.query_id] for e in accepted], dtype=np.int64).reshape(-1, 2),
        loop_transforms=np.array([e.transform for e in accepted], dtype=np.float64).reshape(-1, 4, 4),
        loop_information=np.array([e.information for e in accepted], dtype=np.float64).reshape(-1, 6, 6),
        loop_rmse=np.array([e.rmse for e in accepted], dtype=np.float64),
        unsound_places=None if unsound_places is None else np.asarray(unsound_places, dtype=bool),
    )


def retrieval_keys(recognizer: Recognizer, descriptors: np.ndarray) -> np.ndarray:
    """(K, D) float32 retrieval keys of ``descriptors``, one row per keyframe."""
    return np.stack([recognizer.retrieval_key(d) for d in descriptors]).astype(np.float32)


def _key_index(ids: np.ndarray, keys: np.ndarray):
    from slam.retrieval import KeyIndex

    index = KeyIndex(keys.shape[1])
    for item_id, key in zip(ids, keys):
        index.add(int(item_id), key)
    return index


def _faiss_bytes(keys: np.ndarray) -> np.ndarray:
    """The retrieval keys as a serialized exact faiss index (``IndexIDMap2`` over
    ``IndexFlatL2``, ids = keyframe rows): readable by ``faiss.deserialize_index`` alone."""
    import faiss

    index = faiss.IndexIDMap2(faiss.IndexFlatL2(keys.shape[1]))
    index.add_with_ids(np.ascontiguousarray(keys, dtype=np.float32), np.arange(len(keys), dtype=np.int64))
    return faiss.serialize_index(index)


def _faiss_keys(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids, keys) held by a serialized ``_faiss_bytes`` index."""
    import faiss

    index = faiss.deserialize_index(np.ascontiguousarray(data, dtype=np.uint8))
    if not isinstance(index, faiss.IndexIDMap2):
        raise ValueError(f"unexpected faiss index type {type(index).__name__}")
    ids = faiss.vector_to_array(index.id_map).astype(np.int64)
    keys = faiss.downcast_index(index.index).reconstruct_n(0, index.ntotal)
    return ids, keys


# -- writing ----------------------------------------------------------------------------------

def _split_state(value: Any, prefix: str, arrays: dict[str, np.ndarray]) -> Any:
    """JSON-able copy of a recognizer state; numpy arrays go to ``arrays`` under a member name."""
    if isinstance(value, np.ndarray):
        name = f"{prefix}.npy"
        arrays[name] = value
        return {_ARRAY_TAG: name}
    if isinstance(value, dict):
        return {str(k): _split_state(v, f"{prefix}/{k}", arrays) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_split_state(v, f"{prefix}/{i}", arrays) for i, v in enumerate(value)]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _join_state(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(value, dict):
        if set(value) == {_ARRAY_TAG}:
            return arrays[value[_ARRAY_TAG]]
        return {k: _join_state(v, arrays) for k, v in value.items()}
    if isinstance(value, list):
        return [_join_state(v, arrays) for v in value]
    return value


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def write_database(path: str | Path, database: MapDatabase) -> str:
    """Write ``database`` to ``path`` atomically (temp file beside it, then rename); returns
    the SHA-256 recorded in the file."""
    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "keyframes/stamps_ns.npy": database.stamps_ns.astype(np.int64),
        "keyframes/poses.npy": database.poses.astype(np.float64),
        "keyframes/odometry_poses.npy": database.odometry_poses.astype(np.float64),
        "keyframes/travel.npy": database.travel.astype(np.float64),
        "keyframes/sessions.npy": database.sessions.astype(np.int32),
        "keyframes/scan_indices.npy": database.scan_indices.astype(np.int64),
        # The places are most of a long map's bytes: written as they are (or as they are read,
        # ``PlaceColumn``), not copied first.
        "places/points.npy": _as_dtype(database.place_points, np.int16),
        "places/offsets.npy": database.place_offsets.astype(np.int64),
        "loops/pairs.npy": database.loops.astype(np.int64),
        "loops/transforms.npy": database.loop_transforms.astype(np.float64),
        "loops/information.npy": database.loop_information.astype(np.float64),
        "loops/rmse.npy": database.loop_rmse.astype(np.float64),
    }
    if database.unsound_places is not None:
        arrays["keyframes/unsound_places.npy"] = np.asarray(database.unsound_places, dtype=bool)
    if database.place_intensity is not None:
        arrays["places/intensity.npy"] = _as_dtype(database.place_intensity, np.float16)
    recognizers = []
    for name, entry in database.recognizers.items():
        if len(entry.descriptors) != len(database):
            raise ValueError(f"recognizer {name}: {len(entry.descriptors)} descriptors for {len(database)} keyframes")
        state = _split_state(entry.state, f"recognizers/{name}/state", arrays)
        arrays[f"recognizers/{name}/descriptors.npy"] = np.asarray(entry.descriptors)
        if len(entry.keys) != len(database):
            raise ValueError(f"recognizer {name}: {len(entry.keys)} retrieval keys for {len(database)} keyframes")
        arrays[f"recognizers/{name}/faiss.npy"] = _faiss_bytes(entry.keys)
        recognizers.append({
            "name": name, "state": state,
            "descriptor_shape": list(np.asarray(entry.descriptors).shape[1:]),
            "descriptor_dtype": str(np.asarray(entry.descriptors).dtype),
            "faiss": f"recognizers/{name}/faiss.npy",
        })
    created = database.created_utc or _creation_time()
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software": "loopmap",
        "software_version": database.software_version,
        "created_utc": created,
        "map_frame": "sensor frame of the first scan of session 0",
        "keyframes": len(database),
        "sessions": database.session_info,
        "place": {
            "voxel_size": database.place_voxel_size,
            "quantum_m": database.place_quantum,
            "points": int(len(database.place_points)),
            "intensity": database.place_intensity is not None,
        },
        "default_recognizer": database.default_recognizer,
        "recognizers": recognizers,
        "loops": int(len(database.loops)),
        "config": database.config,
        "members": sorted(arrays),
    }
    temp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    # The temporary goes with the process, however it ends (``slam.leftovers``).
    with removed_when_done([temp]):
        _write_archive(temp, manifest, arrays)
        with open(temp, "r+b") as f:
            size = f.seek(0, os.SEEK_END)
            digest = _sha256(f, size - _DIGEST_LENGTH)
            f.seek(size - _DIGEST_LENGTH)
            f.write(digest.encode())
            f.flush()
            os.fsync(f.fileno())
        os.replace(temp, path)
    database.digest = digest
    database.created_utc = created
    return digest


def _as_dtype(array: "np.ndarray | PlaceColumn", dtype) -> "np.ndarray | PlaceColumn":
    if isinstance(array, PlaceColumn):
        if array.dtype != np.dtype(dtype):
            raise ValueError(f"a place column of {array.dtype}, not {np.dtype(dtype)}")
        return array
    return array.astype(dtype, copy=False)


def _write_archive(temp: Path, manifest: dict[str, Any], arrays: "dict[str, np.ndarray | PlaceColumn]") -> None:
    """The archive at ``temp``, the digest in its comment still a placeholder; created anew
    (mode ``x``), so with the usual permissions of new files."""
    with zipfile.ZipFile(temp, "x", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        _write_member(archive, "manifest.json", json.dumps(manifest, indent=1))
        for name, array in arrays.items():
            if name == "places/points.npy":
                # Quantized coordinates are close to random bytes, which deflate barely: stored.
                # Both place members are written a slice at a time (most of a long map's bytes).
                _write_array_in_slices(archive, name, array, zipfile.ZIP_STORED)
            elif name == "places/intensity.npy":
                _write_array_in_slices(archive, name, array, zipfile.ZIP_DEFLATED)
            else:
                _write_member(archive, name, _npy_bytes(array))
        # The digest covers every byte before it (archive and comment prefix) and is
        # written over this placeholder at the very end of the file.
        archive.comment = f"{FORMAT}/{FORMAT_VERSION} sha256:".encode() + b"0" * _DIGEST_LENGTH


def _creation_time() -> str:
    """``created_utc`` of a new database: now, or ``SOURCE_DATE_EPOCH`` (seconds) where it is
    set, the reproducible-builds convention, so that two builds of one input and config are
    byte-identical (docs/database.md). It is the only field that tells two such builds apart."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is None:
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    try:
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(int(epoch)))
    except (ValueError, OverflowError, OSError):
        raise InputError(f"SOURCE_DATE_EPOCH must be whole seconds since 1970, not {epoch[:40]!r}") from None


def _member_info(name: str) -> zipfile.ZipInfo:
    """A member dated the ZIP epoch instead of by the clock, so that its header, like the
    array in it, is the same bytes whenever it is written."""
    info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
    info.external_attr = 0o644 << 16
    return info


def _write_member(archive: zipfile.ZipFile, name: str, data: bytes | str) -> None:
    archive.writestr(_member_info(name), data, compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)


_SLICE_BYTES = 16 << 20


def _write_array_in_slices(archive: zipfile.ZipFile, name: str, array: "np.ndarray | PlaceColumn", compression: int) -> None:
    """``array`` as a .npy member, written a slice at a time (an array's 16 MiB slices, a
    ``PlaceColumn``'s places) instead of as one bytes copy of the whole: the same bytes as
    ``_write_member`` (deflated) or ``writestr`` (stored) of ``_npy_bytes(array)``, deflate's
    output not depending on how its input is cut."""
    if isinstance(array, PlaceColumn):
        shape, dtype, chunks = array.shape, array.dtype, array.chunks()
    else:
        array = np.ascontiguousarray(array)
        shape, dtype = array.shape, array.dtype
        flat = array.reshape(-1)
        step = max(1, _SLICE_BYTES // array.itemsize)
        chunks = (flat[start:start + step] for start in range(0, len(flat), step))
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": tuple(shape)}
    )
    size = int(np.prod(shape)) * dtype.itemsize
    info = _member_info(name)
    info.compress_type = compression
    info._compresslevel = 1 if compression == zipfile.ZIP_DEFLATED else None  # as _write_member's
    info.file_size = header.tell() + size  # as writestr sets it: it decides on ZIP64
    written = 0
    with archive.open(info, "w") as member:
        member.write(header.getvalue())
        for chunk in chunks:
            data = np.ascontiguousarray(chunk, dtype=dtype).reshape(-1).view(np.uint8)
            member.write(memoryview(data))
            written += len(data)
    if written != size:  # a column whose places changed since it was sized
        raise ValueError(f"{name}: {written} bytes written for {size}")


def _sha256(f, length: int) -> str:
    f.seek(0)
    hasher = hashlib.sha256()
    remaining = length
    while remaining > 0:
        chunk = f.read(min(remaining, 1 << 22))
        if not chunk:
            break
        hasher.update(chunk)
        remaining -= len(chunk)
    return hasher.hexdigest()


# -- reading ----------------------------------------------------------------------------------

def check_integrity(path: str | Path) -> tuple[int, str]:
    """(format version, digest) of a database file, or ``InputError`` saying what is wrong."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"map database not found: {path}")
    if not path.is_file():
        raise InputError(f"{path} is not a map database file")
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        f.seek(max(size - 128, 0))
        tail = f.read()
        f.seek(0)
        magic = f.read(4)
        match = _TRAILER.search(tail)
        if match is None:
            if magic == b"PK\x03\x04":
                raise InputError(f"{path} is damaged or truncated: its integrity trailer is missing")
            raise InputError(f"{path} is not a loopmap map database")
        version = int(match.group(1))
        if version != FORMAT_VERSION:
            raise InputError(
                f"{path} uses map database format {version}; this loopmap ({_software_version()}) "
                f"reads format {FORMAT_VERSION}: rebuild it with `map build`"
            )
        digest = _sha256(f, size - _DIGEST_LENGTH)
    if digest != match.group(2).decode():
        raise InputError(f"{path} is damaged or was modified: its content hash does not match")
    return version, digest


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of a database whose integrity has been checked."""
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("manifest.json"))


def open_database(path: str | Path, check_version: bool = True) -> MapDatabase:
    """Read and verify a database: integrity trailer, content hash, format and software version.

    Every problem is an ``InputError`` with one line saying what is wrong.
    """
    path = Path(path)
    _, digest = check_integrity(path)
    try:
        with zipfile.ZipFile(path) as archive:
            manifest = json.loads(archive.read("manifest.json"))
            if manifest.get("format") != FORMAT:
                raise InputError(f"{path} is not a loopmap map database (format {manifest.get('format')!r})")
            made_by = manifest.get("software_version")
            if check_version and made_by != _software_version():
                raise InputError(
                    f"{path} was made by loopmap {made_by}; this is loopmap {_software_version()}: "
                    "rebuild the map with `map build` (descriptors may differ between versions)"
                )
            # Every member is listed: one the manifest does not name was put there afterwards.
            unlisted = sorted(set(archive.namelist()) - set(manifest["members"]) - {"manifest.json"})
            if unlisted:
                raise ValueError(f"it holds members its manifest does not list ({', '.join(unlisted[:3])})")
            arrays = {name: _member_array(archive, name) for name in manifest["members"]}
        try:
            check_consistency(manifest, arrays)
        except InputError as exc:
            raise InputError(f"{path} is inconsistent: {exc}") from None
        return _from_arrays(manifest, arrays, digest)
    # The content hash has passed: these come only from a file rewritten with a new hash, whose
    # manifest and arrays do not fit (check_consistency catches most of them by name).
    except (zipfile.BadZipFile, KeyError, ValueError, RuntimeError, TypeError, AttributeError,
            IndexError, EOFError, zlib.error) as exc:
        raise InputError(f"{path} is not a readable map database: {exc}".replace("\n", " ")) from None


# Deflate expands at most ~1032 times: a member claiming more than that of its stored bytes lies.
_MAX_DEFLATE_RATIO = 1032


def _member_array(archive: zipfile.ZipFile, name: str) -> np.ndarray:
    """An ``.npy`` member, its sizes checked before anything of their size is allocated: the
    member's uncompressed size against its stored bytes, and the shape and type its header
    claims against the bytes it holds (numpy allocates the claimed shape, terabytes or not)."""
    info = archive.getinfo(name)
    if info.file_size > max(info.compress_size * _MAX_DEFLATE_RATIO, 1 << 20):
        raise ValueError(f"member {name} claims {info.file_size} bytes, more than its {info.compress_size} stored bytes expand to")
    data = archive.read(name)
    stream = io.BytesIO(data)
    version = np.lib.format.read_magic(stream)
    if version not in ((1, 0), (2, 0)):
        raise ValueError(f"member {name} is .npy version {version[0]}.{version[1]}, not one this format writes")
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, _, dtype = read_header(stream)
    claimed = dtype.itemsize
    for extent in shape:
        claimed *= int(extent)  # Python integers: a claim of 2**62 rows does not wrap around
    if dtype.hasobject or claimed != len(data) - stream.tell():
        raise ValueError(
            f"member {name} claims a {dtype.str}{list(shape)} array ({claimed} bytes) but holds {len(data) - stream.tell()} bytes"
        )
    return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)


_KEYFRAME_SHAPES = {  # member -> (shape after the K rows, dtype kind)
    "keyframes/stamps_ns.npy": ((), "i"), "keyframes/poses.npy": ((4, 4), "f"),
    "keyframes/odometry_poses.npy": ((4, 4), "f"), "keyframes/travel.npy": ((), "f"),
    "keyframes/sessions.npy": ((), "i"), "keyframes/scan_indices.npy": ((), "i"),
}
_LOOP_SHAPES = {
    "loops/pairs.npy": ((2,), "i"), "loops/transforms.npy": ((4, 4), "f"),
    "loops/information.npy": ((6, 6), "f"), "loops/rmse.npy": ((), "f"),
}


def check_consistency(manifest: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """``InputError`` unless the arrays have the shapes, types and ranges the manifest implies.

    The content hash proves a file is as written; this proves what is written fits together,
    so that a file rewritten from parts of others (with a new hash) fails here, on one line,
    and not inside relocalization or merging.
    """
    if not isinstance(manifest, dict) or not isinstance(manifest.get("recognizers"), list):
        raise InputError("the database's manifest is malformed")
    keyframes = manifest.get("keyframes")
    if not isinstance(keyframes, int) or keyframes < 0:
        raise InputError(f"the database's manifest gives {keyframes!r} keyframes")

    def expect(name: str, rows: int, tail: tuple, kind: str) -> np.ndarray:
        if name not in arrays:
            raise InputError(f"the database lacks {name}")
        array = arrays[name]
        if array.shape != (rows, *tail) or array.dtype.kind not in kind:
            raise InputError(
                f"the database's {name} is {array.dtype}{list(array.shape)}, expected {[rows, *tail]} ({kind})"
            )
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            raise InputError(f"the database's {name} holds non-finite values")
        return array

    for name, (tail, kind) in _KEYFRAME_SHAPES.items():
        expect(name, keyframes, tail, kind)
    offsets = expect("places/offsets.npy", keyframes + 1, (), "i")
    points = arrays.get("places/points.npy")
    if points is None or points.ndim != 2 or points.shape[1:] != (3,):
        raise InputError("the database's places/points.npy is not an (N,3) array")
    if offsets[0] != 0 or offsets[-1] != len(points) or (np.diff(offsets) < 0).any():
        raise InputError("the database's place offsets do not index its place points")
    if "places/intensity.npy" in arrays:
        expect("places/intensity.npy", len(points), (), "f")
    if "keyframes/unsound_places.npy" in arrays:
        expect("keyframes/unsound_places.npy", keyframes, (), "b")
    loops = len(arrays.get("loops/pairs.npy", ()))
    for name, (tail, kind) in _LOOP_SHAPES.items():
        expect(name, loops, tail, kind)
    pairs = arrays["loops/pairs.npy"]
    if loops and (pairs.min() < 0 or pairs.max() >= keyframes):
        raise InputError("the database's loops name keyframes it does not hold")
    for entry in manifest["recognizers"]:
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise InputError("the database's manifest lists a malformed recognizer")
        descriptors = arrays.get(f"recognizers/{entry['name']}/descriptors.npy")
        if descriptors is None or descriptors.ndim < 1 or len(descriptors) != keyframes:
            raise InputError(f"the database's descriptors of {entry['name']} are not one per keyframe")
        if descriptors.dtype.kind == "f" and not np.isfinite(descriptors).all():
            raise InputError(f"the database's descriptors of {entry['name']} hold non-finite values")


def _from_arrays(manifest: dict[str, Any], arrays: dict[str, np.ndarray], digest: str) -> MapDatabase:
    recognizers = {}
    for entry in manifest["recognizers"]:
        name = entry["name"]
        descriptors = arrays[f"recognizers/{name}/descriptors.npy"]
        ids, keys = _faiss_keys(arrays[entry["faiss"]])
        if len(ids) != len(descriptors):
            raise InputError(f"recognizer {name}: faiss index holds {len(ids)} keys for {len(descriptors)} keyframes")
        recognizers[name] = RecognizerData(
            name, _join_state(entry["state"], arrays), descriptors, keys, _key_index(ids, keys)
        )
    place = manifest["place"]
    return MapDatabase(
        stamps_ns=arrays["keyframes/stamps_ns.npy"],
        poses=arrays["keyframes/poses.npy"],
        odometry_poses=arrays["keyframes/odometry_poses.npy"],
        travel=arrays["keyframes/travel.npy"],
        sessions=arrays["keyframes/sessions.npy"],
        scan_indices=arrays["keyframes/scan_indices.npy"],
        place_points=arrays["places/points.npy"],
        place_offsets=arrays["places/offsets.npy"],
        place_quantum=float(place["quantum_m"]),
        place_voxel_size=float(place["voxel_size"]),
        place_intensity=arrays.get("places/intensity.npy"),
        recognizers=recognizers,
        default_recognizer=manifest["default_recognizer"],
        config=manifest["config"],
        session_info=manifest["sessions"],
        loops=arrays["loops/pairs.npy"],
        loop_transforms=arrays["loops/transforms.npy"],
        loop_information=arrays["loops/information.npy"],
        loop_rmse=arrays["loops/rmse.npy"],
        unsound_places=arrays.get("keyframes/unsound_places.npy"),
        software_version=manifest["software_version"],
        created_utc=manifest["created_utc"],
        digest=digest,
    )


def database_summary(path: str | Path) -> dict[str, Any]:
    """What ``map db info`` prints: read and verified like ``open_database``."""
    path = Path(path)
    database = open_database(path)
    positions = database.poses[:, :3, 3]
    return {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "format": f"{FORMAT}/{FORMAT_VERSION}",
        "software_version": database.software_version,
        "created_utc": database.created_utc,
        "sha256": database.digest,
        "keyframes": len(database),
        "sessions": database.session_info,
        "loops": int(len(database.loops)),
        "place_points": int(len(database.place_points)),
        "place_voxel_size": database.place_voxel_size,
        "place_quantum_m": database.place_quantum,
        "extent_m": (positions.max(axis=0) - positions.min(axis=0)).round(2).tolist() if len(database) else [0, 0, 0],
        "default_recognizer": database.default_recognizer,
        "recognizers": {
            name: {"descriptor_shape": list(entry.descriptors.shape[1:]), "state": _brief_state(entry.state)}
            for name, entry in database.recognizers.items()
        },
        "config_digest": database.loop_config().digest(),
    }


def _brief_state(state: Any) -> Any:
    if isinstance(state, np.ndarray):
        return f"array{list(state.shape)} {state.dtype}"
    if isinstance(state, dict) and len(state) > 8 and all(isinstance(v, np.ndarray) for v in state.values()):
        # A network's weights: their count says what matters, a line per tensor would not.
        parameters = sum(int(v.size) for v in state.values())
        return f"{len(state)} arrays, {parameters:,} values"
    if isinstance(state, dict):
        return {k: _brief_state(v) for k, v in state.items()}
    if isinstance(state, list):
        return [_brief_state(v) for v in state]
    return state


def format_summary(summary: dict[str, Any]) -> str:
    """``database_summary`` as the lines `map db info` prints."""
    lines = [
        f"{summary['path']}: {summary['format']}, made by loopmap {summary['software_version']} "
        f"on {summary['created_utc']}, {summary['size_bytes'] / 1e6:.1f} MB",
        f"sha256 {summary['sha256']}",
        f"{summary['keyframes']} keyframes in {len(summary['sessions'])} session(s), "
        f"{summary['loops']} loops, map extent {' x '.join(f'{v:.1f}' for v in summary['extent_m'])} m",
        f"places: {summary['place_points']:,} points at {summary['place_voxel_size']:.2f} m voxels, "
        f"quantum {summary['place_quantum_m'] * 1000:.0f} mm",
    ]
    for number, session in enumerate(summary["sessions"]):
        lines.append(
            f"session {number}: {session.get('input')} ({session.get('input_kind')}, topic {session.get('topic')}, "
            f"fields {' '.join(session.get('fields') or [])}), {session.get('scans')} scans, "
            f"{session.get('keyframes')} keyframes, {session.get('travel_m')} m"
        )
    for name, entry in summary["recognizers"].items():
        default = " (default)" if name == summary["default_recognizer"] else ""
        shape = "x".join(str(v) for v in entry["descriptor_shape"])
        lines.append(f"recognizer {name}{default}: descriptor {shape}, parameters {json.dumps(entry['state'])}")
    lines.append(f"config digest {summary['config_digest']}")
    return "\n".join(lines)
