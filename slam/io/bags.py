"""Scans from ROS bags: rosbag2 folders (mcap/sqlite3), bare ``.mcap``/``.db3``, ROS 1 ``.bag``.

rosbags' :class:`~rosbags.highlevel.AnyReader` does the reading whenever it can.  Files it
refuses -- MCAP with the ROS 1 profile, truncated MCAP or ``.bag`` recordings -- are read by
:mod:`slam.io.linear_readers`, which walks the records and deserialises with rosbags'
typestores; truncation is reported in ``info.warnings`` and everything before it is used.

A bag message becomes a scan as follows: the stamp is the PointCloud2 header stamp (the
time the driver assigned to the sweep; the bag's log time only when the header stamp is 0,
as some simulators leave it), and the points go through
:func:`slam.io.pointcloud2.decode_pointcloud2`.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterator
from functools import partial
from pathlib import Path
from typing import Any, Protocol

from slam.errors import InputError
from slam.io.pointcloud2 import (
    cloud_layout,
    decode_pointcloud2_with_notes,
    header_stamp_ns,
)
from slam.io.source import ScanSource
from slam.types import Scan, SourceInfo

POINTCLOUD2_TYPES = ("sensor_msgs/msg/PointCloud2",)


class UnreadableBag(InputError):
    """rosbags could not open the bag (as opposed to a bag that opens but does not fit)."""

    def __init__(self, message: str, detail: str) -> None:
        super().__init__(message)
        self.detail = detail  # rosbags' own words, for the warning of a fallback reader


class MessageBackend(Protocol):
    """What a bag reader offers a :class:`BagSource`."""

    problems: list[str]  # damage found while reading (truncation...), for info.warnings

    def topics(self) -> dict[str, tuple[str, int]]:
        """``topic -> (normalised msgtype, message count)``."""

    def messages(self, topic: str) -> Generator[tuple[int, Callable[[], Any]], None, None]:
        """``(log time ns, deserialise)`` per message of ``topic``, in log-time order.

        Calling ``deserialise()`` gives the message; a failure there concerns that message
        only, while a failure of the generator itself ends the readable part of the bag.
        """


class AnyReaderBackend:
    """rosbags' AnyReader, opened for each pass (listing, first message, each iteration)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.problems: list[str] = []
        with self._reader() as reader:
            summary: dict[str, tuple[str, int]] = {}
            for connection in reader.connections:
                _, count = summary.get(connection.topic, (connection.msgtype, 0))
                summary[connection.topic] = (
                    connection.msgtype,
                    count + max(connection.msgcount, 0),
                )
        self._topics = summary

    def _reader(self) -> Any:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        # rosbag2 recordings before ROS 2 Iron embed no message definitions; the stock
        # Humble definitions of sensor_msgs are the same in every distro.
        return AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))

    def topics(self) -> dict[str, tuple[str, int]]:
        return self._topics

    def messages(self, topic: str) -> Generator[tuple[int, Callable[[], Any]], None, None]:
        with self._reader() as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            for connection, log_time, raw in reader.messages(connections=connections):
                yield log_time, partial(reader.deserialize, raw, connection.msgtype)


def format_topics(
    topics: dict[str, tuple[str, int]], only: Callable[[str], bool] | None = None
) -> str:
    """``/a (sensor_msgs/msg/PointCloud2, 10 msgs), ...`` for error messages."""
    listed = [
        f"{name} ({msgtype}, {count} msgs)"
        for name, (msgtype, count) in sorted(topics.items())
        if only is None or only(msgtype)
    ]
    return ", ".join(listed) or "none"


def choose_pointcloud_topic(
    label: str, topics: dict[str, tuple[str, int]], requested: str | None
) -> str:
    """The PointCloud2 topic to read: ``requested`` if valid, else the bag's only one."""

    def is_cloud(msgtype: str) -> bool:
        return msgtype in POINTCLOUD2_TYPES

    clouds = format_topics(topics, is_cloud)
    if requested is not None:
        if requested not in topics:
            raise InputError(f"{label}: no topic {requested!r}; PointCloud2 topics: {clouds}")
        if not is_cloud(topics[requested][0]):
            raise InputError(
                f"{label}: topic {requested!r} is {topics[requested][0]}, not "
                f"sensor_msgs/PointCloud2; PointCloud2 topics: {clouds}"
            )
        return requested
    if not topics:
        raise InputError(f"{label}: bag is empty (no topics, no messages)")
    candidates = [name for name, (msgtype, _) in topics.items() if is_cloud(msgtype)]
    if not candidates:
        raise InputError(
            f"{label}: no sensor_msgs/PointCloud2 topic (topics: {format_topics(topics)})"
        )
    if len(candidates) > 1:
        raise InputError(f"{label}: several PointCloud2 topics, choose one with --topic: {clouds}")
    return candidates[0]


def _one_line(error: BaseException) -> str:
    """A library's error on one line (rosbags quotes whole message definitions), at most 300
    characters of it."""
    text = " ".join(str(error).split()) or type(error).__name__
    return text if len(text) <= 300 else text[:297] + "..."


class BagSource(ScanSource):
    """PointCloud2 messages of one topic of a bag, as scans."""

    def __init__(self, path: Path, kind: str, backend: MessageBackend, topic: str | None) -> None:
        """Choose the topic and read its first message, so bad input fails here."""
        label = str(path)
        topics = backend.topics()
        chosen = choose_pointcloud_topic(label, topics, topic)
        message_count = topics[chosen][1]
        # The count is a claim of the bag's index or metadata.yaml: one that no file of this
        # size can hold is not used (len() is then 0, unknown, until an iteration counts).
        capacity = _stored_bytes(path)
        trusted = isinstance(message_count, int) and 0 <= message_count <= capacity
        super().__init__(
            SourceInfo(path=label, kind=kind, topic=chosen, message_count=message_count if trusted else None)
        )
        if not trusted:
            self.warn(
                f"the bag lists {message_count} messages on {chosen}, more than its {capacity} "
                "bytes can hold: the count is not used"
            )
        self._backend = backend
        for problem in backend.problems:
            self.warn(problem)
        first = self._first_message()
        if first is None:
            # A damaged bag's index may list messages that its skipped chunks held.
            why = f" ({'; '.join(self.info.warnings)})" if self.info.warnings else ""
            raise InputError(f"{label}: topic {chosen} has no messages{why}")
        try:
            self.info.fields = list(cloud_layout(first).all_fields)
        except InputError as error:
            raise InputError(f"{label}: topic {chosen}: {error}") from None

    def _first_message(self) -> Any | None:
        messages = self._backend.messages(self.info.topic)
        try:
            return next(messages)[1]()
        except StopIteration:
            return None
        except Exception as error:  # rosbags raises several unrelated types for damage
            raise InputError(
                f"{self.info.path}: cannot read topic {self.info.topic}: {_one_line(error)}"
            ) from None
        finally:
            messages.close()

    def __len__(self) -> int:
        return int(self.info.message_count or 0)

    def _raw_scans(self) -> Iterator[tuple[str, Scan]]:
        messages = self._backend.messages(self.info.topic)
        try:
            yield from self._decoded(messages)
        finally:
            messages.close()  # an abandoned iteration must not keep the bag open
        for problem in self._backend.problems:
            self.warn(problem)

    def _decoded(
        self, messages: Iterator[tuple[int, Callable[[], Any]]]
    ) -> Iterator[tuple[str, Scan]]:
        position = -1
        while True:
            try:
                log_time, deserialise = next(messages)
            except StopIteration:
                break
            except InputError:
                raise
            except Exception as error:  # damage past the index: keep what was read
                self.warn(
                    f"stopped reading {self.info.topic} after {position + 1} messages: {_one_line(error)}"
                )
                break
            position += 1
            label = f"message {position} on {self.info.topic}"
            try:
                message = deserialise()
            except Exception as error:  # rosbags' serde errors vary by format and version
                self._warn_skipped(label, f"cannot deserialise it ({_one_line(error)})")
                continue
            stamp_ns = header_stamp_ns(message)
            if stamp_ns == 0:
                self.warn("PointCloud2 header stamps are 0; using the bag's log times instead")
                stamp_ns = int(log_time)
            try:
                scan, time_reading = decode_pointcloud2_with_notes(message, position, stamp_ns)
            except InputError as error:
                self._warn_skipped(label, str(error))
                continue
            if time_reading:
                self.warn(time_reading)
            yield label, scan
        if self.info.message_count is None or position + 1 > self.info.message_count:
            self.info.message_count = position + 1  # no count, or one the bag's index undercounts
        listed = len(self)
        if position + 1 < listed:
            # rosbags may end a damaged bag's iteration early without an error.
            self.warn(
                f"only {position + 1} of the {listed} messages the bag lists on "
                f"{self.info.topic} could be read (the bag is damaged)"
            )


def _stored_bytes(path: Path) -> int:
    """Bytes of a bag file, or of the files in a bag folder."""
    try:
        if path.is_dir():
            return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
        return path.stat().st_size
    except OSError:
        return 0


def open_bag(path: Path, kind: str, topic: str | None) -> BagSource:
    """A BagSource reading ``path`` with rosbags' AnyReader; :class:`UnreadableBag` if it cannot."""
    problem = _framing_problem(path, kind)
    if problem is not None:
        raise UnreadableBag(f"{path}: cannot read the {kind} bag: {problem}", detail=problem)
    try:
        backend = AnyReaderBackend(path)
    except Exception as error:  # rosbags' readers fail on damage with asserts, struct errors...
        detail = " ".join(str(error).split()) or type(error).__name__  # on one line
        raise UnreadableBag(f"{path}: cannot read the {kind} bag: {detail}", detail=detail) from None
    return BagSource(path, kind, backend, topic)


def _framing_problem(path: Path, kind: str) -> str | None:
    """What in an MCAP or ROS 1 file's framing rosbags would trust and should not (see
    :func:`slam.io.linear_readers.mcap_framing_problem`), or None."""
    from slam.io.linear_readers import mcap_framing_problem, ros1_framing_problem

    if kind == "ros1-bag":
        return ros1_framing_problem(path)
    if kind in ("mcap-ros2", "rosbag2-mcap"):
        files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
        for file in files:
            problem = mcap_framing_problem(file)
            if problem is not None:
                return f"{file.name}: {problem}"
    return None


def open_linear_bag(
    path: Path,
    kind: str,
    topic: str | None,
    reason: str | None = None,
    shown_path: Path | None = None,
) -> BagSource:
    """A BagSource walking the records of an MCAP or ROS 1 file (see linear_readers).

    ``reason`` (why rosbags was not used) heads ``info.warnings``; ``shown_path`` is the
    path the user gave when it is not the file itself (a rosbag2 folder).
    """
    from slam.io.linear_readers import LinearMcapReader, LinearRos1BagReader

    reader_type = LinearRos1BagReader if kind == "ros1-bag" else LinearMcapReader
    try:
        backend = reader_type(path)
    except OSError as error:
        raise InputError(f"{path}: cannot read: {error.strerror}") from None
    if not backend.connections and backend.problems:
        raise InputError(f"{path}: no readable data ({'; '.join(backend.problems)})")
    source = BagSource(shown_path or path, kind, backend, topic)
    if reason:
        source.info.warnings.insert(0, reason)
    return source
