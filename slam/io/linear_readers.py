"""Bag readers that walk the records front to back, for files rosbags' readers refuse.

rosbags 0.11 reads MCAP only with the ``ros2`` profile and needs an intact summary/footer
(MCAP) or index (ROS 1 ``.bag``).  Two kinds of real files miss that:

* MCAP recorded with the **ROS 1 profile** (``mcap`` CLI conversions, Foxglove, ROS 1
  ``rosbag record`` via mcap plugins): rosbags' ``McapReader`` stops at "Profile is not ros2";
* **truncated recordings** (a recorder killed mid-write, a copy cut short): an MCAP without
  footer, a ``.bag`` whose index was never written.

Both formats are a flat sequence of self-describing records, and the message *data* are the
ordinary ROS 1 / CDR serialisations rosbags' typestores (de)serialise.  So these readers parse
the record framing only (MCAP spec: https://mcap.dev/spec; ROS bag 2.0 format:
http://wiki.ros.org/Bags/Format/2.0), keep the schemas/connections they meet, and hand message
bytes to ``Typestore.deserialize_ros1`` / ``deserialize_cdr`` with types registered from the
embedded definitions by ``rosbags.typesys.get_types_from_msg``/``get_types_from_idl``.
Reading stops at the first incomplete record; what came before is delivered and the problem
is reported in :attr:`LinearBagReader.problems`.

Cost: listing topics is one pass over the file (chunks are decompressed to count messages),
reading a topic is a second pass.  The ``mcap`` PyPI package would also read ROS 1 profile
files, but it is one more dependency for what is ~200 lines of framing on top of rosbags.
"""

from __future__ import annotations

import bz2
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, BinaryIO

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MCAP_MESSAGE_PREFIX = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MCAP_CHUNK_PREFIX = struct.Struct("<QQQI")  # start time, end time, uncompressed size, crc


class TruncatedRecord(Exception):
    """The file ends inside a record."""


@dataclass(frozen=True)
class LinearConnection:
    """A channel (MCAP) or connection (ROS 1) with what is needed to deserialise its data."""

    topic: str
    msgtype: str  # normalised ROS 2 style: pkg/msg/Name
    definition_format: str  # "msg", "idl" or "" (no embedded definition)
    definition: str
    serialization: str  # "ros1" or "cdr"


def _decompress_zstd(data: bytes) -> bytes:
    try:
        from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
    except ImportError:
        from backports import zstd  # rosbags' own dependency before Python 3.14
    return zstd.decompress(data)


def _decompress_lz4(data: bytes) -> bytes:
    from lz4.frame import decompress  # rosbags' dependency; ROS 1 "lz4" chunks are lz4 frames

    return decompress(data)


DECOMPRESSORS = {
    "": lambda data: data,
    "none": lambda data: data,
    "zstd": _decompress_zstd,
    "lz4": _decompress_lz4,
    "bz2": bz2.decompress,
}


def _read_exact(stream: BinaryIO, size: int) -> bytes:
    data = stream.read(size)
    if len(data) != size:
        raise TruncatedRecord
    return data


class _Cursor:
    """Sequential little-endian reader over one record's bytes."""

    def __init__(self, data: bytes | memoryview, position: int = 0) -> None:
        self.data = data
        self.position = position

    def take(self, size: int) -> bytes | memoryview:
        end = self.position + size
        if end > len(self.data):
            raise TruncatedRecord
        chunk = self.data[self.position : end]
        self.position = end
        return chunk

    def u16(self) -> int:
        return _U16.unpack(self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack(self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack(self.take(8))[0]

    def string(self) -> str:
        return bytes(self.take(self.u32())).decode("utf-8", errors="replace")


class LinearBagReader:
    """Common part: topic listing and deserialisation; subclasses parse one file format."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.connections: dict[int, LinearConnection] = {}
        self.message_counts: Counter[int] = Counter()
        self.problems: list[str] = []
        self._typestores: dict[int, Any] = {}
        # First pass: learn connections and count messages, note where the file breaks.
        for connection_id, _, _ in self._walk(wanted=frozenset()):
            self.message_counts[connection_id] += 1

    # -- format specific -------------------------------------------------------------------
    def _walk(self, wanted: frozenset[int]) -> Iterator[tuple[int, int, bytes | None]]:
        """``(connection id, log time ns, data)`` for every message, in file order.

        ``data`` is only extracted for connections in ``wanted`` (``None`` otherwise).
        Connections are registered in :attr:`connections` as they are met; problems
        (truncation, corrupt chunks) are appended to :attr:`problems`.
        """
        raise NotImplementedError

    # -- shared ----------------------------------------------------------------------------
    def _problem(self, message: str) -> None:
        if message not in self.problems:
            self.problems.append(message)

    def topics(self) -> dict[str, tuple[str, int]]:
        """``topic -> (msgtype, message count)`` over all its connections."""
        summary: dict[str, tuple[str, int]] = {}
        for connection_id, connection in self.connections.items():
            _, count = summary.get(connection.topic, (connection.msgtype, 0))
            summary[connection.topic] = (
                connection.msgtype,
                count + self.message_counts[connection_id],
            )
        return summary

    def _typestore_for(self, connection_id: int) -> Any:
        """A typestore knowing the connection's type, from its embedded definition if any."""
        if connection_id in self._typestores:
            return self._typestores[connection_id]
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

        connection = self.connections[connection_id]
        if connection.definition_format == "msg":
            typestore = get_typestore(Stores.EMPTY)
            typestore.register(get_types_from_msg(connection.definition, connection.msgtype))
        elif connection.definition_format == "idl":
            typestore = get_typestore(Stores.EMPTY)
            separator = "=" * 80 + "\n"
            # rosbag2 concatenates one IDL per type, each section headed by "IDL: pkg/msg/T".
            sections = connection.definition.split(separator)[1:] or [connection.definition]
            for section in sections:
                body = section.split("\n", 1)[1] if section.startswith("IDL: ") else section
                typestore.register(get_types_from_idl(body))
        else:
            # No definition embedded: standard messages (PointCloud2 included) are the same
            # in every distro, so the stock store of the right ROS generation serves.
            stock = Stores.ROS1_NOETIC if connection.serialization == "ros1" else Stores.ROS2_HUMBLE
            typestore = get_typestore(stock)
        self._typestores[connection_id] = typestore
        return typestore

    def deserialize(self, connection_id: int, data: bytes) -> Any:
        """One message of the connection, deserialised with a typestore of its definition."""
        connection = self.connections[connection_id]
        typestore = self._typestore_for(connection_id)
        if connection.serialization == "ros1":
            return typestore.deserialize_ros1(data, connection.msgtype)
        return typestore.deserialize_cdr(data, connection.msgtype)

    def messages(self, topic: str) -> Generator[tuple[int, Callable[[], Any]], None, None]:
        """``(log time ns, deserialise)`` for each message of ``topic``, in file order.

        ``deserialise()`` returns the message; it is separate so that a caller can skip one
        undecodable message and go on with the next.
        """
        wanted = frozenset(cid for cid, c in self.connections.items() if c.topic == topic)
        for connection_id, log_time, data in self._walk(wanted):
            if connection_id in wanted and data is not None:
                yield log_time, partial(self.deserialize, connection_id, data)


class LinearMcapReader(LinearBagReader):
    """MCAP of either profile (``ros1``: ros1msg schemas; ``ros2``: ros2msg/ros2idl, CDR)."""

    def __init__(self, path: Path) -> None:
        self.profile = read_mcap_profile(path)
        self._schemas: dict[int, tuple[str, str, str]] = {}
        super().__init__(path)

    def _register_channel(self, body: bytes | memoryview) -> None:
        cursor = _Cursor(body)
        channel_id, schema_id = cursor.u16(), cursor.u16()
        topic, encoding = cursor.string(), cursor.string()
        if channel_id in self.connections:
            return
        from rosbags.typesys.msg import normalize_msgtype

        name, schema_encoding, definition = self._schemas.get(schema_id, ("", "", ""))
        definition_format = {"ros1msg": "msg", "ros2msg": "msg", "ros2idl": "idl", "omgidl": "idl"}
        self.connections[channel_id] = LinearConnection(
            topic=topic,
            msgtype=normalize_msgtype(name) if name else "",
            definition_format=definition_format.get(schema_encoding, ""),
            definition=definition,
            serialization="ros1" if encoding == "ros1" else "cdr",
        )

    def _register_schema(self, body: bytes | memoryview) -> None:
        cursor = _Cursor(body)
        schema_id = cursor.u16()
        name, encoding = cursor.string(), cursor.string()
        self._schemas.setdefault(schema_id, (name, encoding, cursor.string()))

    def _records(self, data: bytes | memoryview) -> Iterator[tuple[int, memoryview]]:
        """Records of a decompressed chunk (complete by construction, checked anyway)."""
        view = memoryview(data)
        position = 0
        while position + 9 <= len(view):
            opcode = view[position]
            length = _U64.unpack_from(view, position + 1)[0]
            start = position + 9
            if start + length > len(view):
                raise TruncatedRecord
            yield opcode, view[start : start + length]
            position = start + length

    def _messages_in(
        self, records: Iterator[tuple[int, memoryview]], wanted: frozenset[int]
    ) -> Iterator[tuple[int, int, bytes | None]]:
        """Messages of a chunk sorted by log time (writers may interleave channels)."""
        found: list[tuple[int, int, bytes | None]] = []
        for opcode, body in records:
            if opcode == 0x03:
                self._register_schema(body)
            elif opcode == 0x04:
                self._register_channel(body)
            elif opcode == 0x05:
                channel_id, _, log_time, _ = _MCAP_MESSAGE_PREFIX.unpack_from(body)
                data = bytes(body[_MCAP_MESSAGE_PREFIX.size :]) if channel_id in wanted else None
                found.append((channel_id, log_time, data))
        found.sort(key=lambda item: item[1])
        return iter(found)

    def _walk(self, wanted: frozenset[int]) -> Iterator[tuple[int, int, bytes | None]]:
        file_size = self.path.stat().st_size
        with self.path.open("rb") as stream:
            stream.seek(len(MCAP_MAGIC))
            offset = stream.tell()
            try:
                while True:
                    offset = stream.tell()
                    prefix = stream.read(9)
                    if not prefix:
                        self._problem("file ends without MCAP footer (truncated recording?)")
                        return
                    if len(prefix) < 9:
                        raise TruncatedRecord
                    opcode, length = prefix[0], _U64.unpack_from(prefix, 1)[0]
                    if opcode in (0x02, 0x0F):  # Footer, DataEnd: the data section is over
                        return
                    if opcode == 0x05 and wanted:
                        body = _read_exact(stream, length)
                        yield from self._messages_in(iter([(opcode, memoryview(body))]), wanted)
                    elif opcode == 0x05:
                        # Counting pass: only the channel id matters; skip the payload.
                        head = _read_exact(stream, min(length, 2))
                        if stream.seek(length - len(head), 1) > file_size:
                            raise TruncatedRecord
                        yield _U16.unpack(head)[0], 0, None
                    elif opcode in (0x03, 0x04, 0x06):
                        body = _read_exact(stream, length)
                        if opcode == 0x03:
                            self._register_schema(body)
                        elif opcode == 0x04:
                            self._register_channel(body)
                        else:
                            yield from self._chunk_messages(body, offset, wanted)
                    else:
                        if stream.seek(length, 1) > file_size:
                            raise TruncatedRecord
            except TruncatedRecord:
                self._problem(f"file ends inside a record at byte {offset} (truncated recording?)")

    def _chunk_messages(
        self, body: bytes, offset: int, wanted: frozenset[int]
    ) -> Iterator[tuple[int, int, bytes | None]]:
        cursor = _Cursor(body)
        _, _, uncompressed_size, crc = _MCAP_CHUNK_PREFIX.unpack(
            cursor.take(_MCAP_CHUNK_PREFIX.size)
        )
        compression = cursor.string()
        compressed = cursor.take(cursor.u64())
        try:
            decompress = DECOMPRESSORS[compression]
        except KeyError:
            self._problem(f"skipped chunks with unsupported compression {compression!r}")
            return iter(())
        try:
            records = decompress(bytes(compressed))
        except Exception as error:  # any codec failure means this chunk is lost, not the file
            self._problem(f"skipped a corrupt chunk at byte {offset}: {error}")
            return iter(())
        if len(records) != uncompressed_size or (crc and zlib.crc32(records) != crc):
            self._problem(f"skipped a corrupt chunk at byte {offset} (size or CRC mismatch)")
            return iter(())
        try:
            return self._messages_in(self._records(records), wanted)
        except TruncatedRecord:
            self._problem(f"skipped a malformed chunk at byte {offset}")
            return iter(())


class LinearRos1BagReader(LinearBagReader):
    """ROS 1 bag (format 2.0) read by its records, ignoring the (possibly missing) index."""

    @staticmethod
    def _header_fields(data: bytes | memoryview) -> dict[str, bytes]:
        fields: dict[str, bytes] = {}
        cursor = _Cursor(data)
        while cursor.position < len(data):
            entry = bytes(cursor.take(cursor.u32()))
            name, _, value = entry.partition(b"=")
            fields[name.decode("ascii", errors="replace")] = value
        return fields

    def _register_connection(self, header: dict[str, bytes], data: bytes | memoryview) -> None:
        connection_id = _U32.unpack(header["conn"])[0]
        if connection_id in self.connections:
            return
        from rosbags.typesys.msg import normalize_msgtype

        details = self._header_fields(data)
        definition = details.get("message_definition", b"").decode("utf-8", errors="replace")
        self.connections[connection_id] = LinearConnection(
            topic=header.get("topic", details.get("topic", b"")).decode(),
            msgtype=normalize_msgtype(details.get("type", b"").decode()),
            definition_format="msg" if definition else "",
            definition=definition,
            serialization="ros1",
        )

    def _records(
        self, read: Callable[[int], bytes | memoryview], at_end: Callable[[], bool]
    ) -> Iterator[tuple[dict[str, bytes], bytes | memoryview]]:
        """``(header fields, data)`` records until ``at_end()``.

        ``read(n)`` returns exactly n bytes or raises :class:`TruncatedRecord`.
        """
        while not at_end():
            header = self._header_fields(read(_U32.unpack(read(4))[0]))
            data = read(_U32.unpack(read(4))[0])
            yield header, data

    def _chunk_records(self, data: bytes) -> Iterator[tuple[dict[str, bytes], memoryview]]:
        cursor = _Cursor(memoryview(data))
        yield from self._records(cursor.take, lambda: cursor.position >= len(data))

    def _walk(self, wanted: frozenset[int]) -> Iterator[tuple[int, int, bytes | None]]:
        file_size = self.path.stat().st_size
        with self.path.open("rb") as stream:
            if stream.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
                raise TruncatedRecord  # callers check the magic first; this is a guard
            offset = stream.tell()
            try:
                records = self._records(
                    lambda size: _read_exact(stream, size), lambda: stream.tell() >= file_size
                )
                for header, data in records:
                    yield from self._record_messages(header, data, offset, wanted)
                    offset = stream.tell()
            except TruncatedRecord:
                self._problem(f"file ends inside a record at byte {offset} (truncated recording?)")

    def _record_messages(
        self,
        header: dict[str, bytes],
        data: bytes | memoryview,
        offset: int,
        wanted: frozenset[int],
    ) -> Iterator[tuple[int, int, bytes | None]]:
        opcode = header.get("op", b"\x00")[0]
        if opcode == 0x07:
            self._register_connection(header, data)
        elif opcode == 0x02:
            yield self._message(header, data, wanted)
        elif opcode == 0x05:
            compression = header.get("compression", b"none").decode()
            try:
                records = DECOMPRESSORS[compression](bytes(data))
            except KeyError:
                self._problem(f"skipped chunks with unsupported compression {compression!r}")
                return
            except Exception as error:  # a damaged chunk loses its messages, not the file
                self._problem(f"skipped a corrupt chunk at byte {offset}: {error}")
                return
            found = []
            try:
                for inner_header, inner_data in self._chunk_records(records):
                    inner_op = inner_header.get("op", b"\x00")[0]
                    if inner_op == 0x07:
                        self._register_connection(inner_header, inner_data)
                    elif inner_op == 0x02:
                        found.append(self._message(inner_header, inner_data, wanted))
            except TruncatedRecord:
                self._problem(f"skipped the malformed end of the chunk at byte {offset}")
            found.sort(key=lambda item: item[1])
            yield from found

    @staticmethod
    def _message(
        header: dict[str, bytes], data: bytes | memoryview, wanted: frozenset[int]
    ) -> tuple[int, int, bytes | None]:
        connection_id = _U32.unpack(header["conn"])[0]
        seconds, nanoseconds = struct.unpack("<II", header["time"])
        log_time = seconds * 1_000_000_000 + nanoseconds
        return connection_id, log_time, bytes(data) if connection_id in wanted else None


def read_mcap_profile(path: Path) -> str:
    """The profile string of an MCAP file's header record ("ros1", "ros2", "" ...)."""
    with Path(path).open("rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return ""
        prefix = stream.read(9)
        if len(prefix) < 9 or prefix[0] != 0x01:
            return ""
        body = stream.read(min(_U64.unpack_from(prefix, 1)[0], 1 << 16))
    try:
        return _Cursor(body).string()
    except TruncatedRecord:
        return ""
