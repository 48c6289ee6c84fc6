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
import re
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
    """The file ends inside a record (or a length field claims more than is there)."""


# What parsing damaged record bytes raises: lengths past the end, short fixed-size fields
# (struct), header fields missing (KeyError) or not text (UnicodeDecodeError is a ValueError).
DAMAGED_RECORD = (TruncatedRecord, struct.error, KeyError, ValueError)


@dataclass(frozen=True)
class LinearConnection:
    """A channel (MCAP) or connection (ROS 1) with what is needed to deserialise its data."""

    topic: str
    msgtype: str  # normalised ROS 2 style: pkg/msg/Name
    definition_format: str  # "msg", "idl" or "" (no embedded definition)
    definition: str
    serialization: str  # "ros1" or "cdr"


def _decompress_zstd(data: bytes, limit: int) -> bytes:
    try:
        from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
    except ImportError:
        from backports import zstd  # rosbags' own dependency before Python 3.14
    return zstd.ZstdDecompressor().decompress(data, max_length=limit)


def _decompress_lz4(data: bytes, limit: int) -> bytes:
    # rosbags' dependency; ROS 1 "lz4" chunks are lz4 frames.
    from lz4.frame import LZ4FrameDecompressor

    return LZ4FrameDecompressor().decompress(data, max_length=limit)


def _decompress_bz2(data: bytes, limit: int) -> bytes:
    return bz2.BZ2Decompressor().decompress(data, max_length=limit)


# ``decompress(data, limit)``: at most ``limit`` bytes come out, whatever the data claim, so a
# damaged size field or a corrupt frame header cannot make a reader allocate more than the
# chunk's recorded size (a claim over the file is refused before, see ``_bounded_size``).
DECOMPRESSORS: dict[str, Callable[[bytes, int], bytes]] = {
    "": lambda data, limit: data[:limit],
    "none": lambda data, limit: data[:limit],
    "zstd": _decompress_zstd,
    "lz4": _decompress_lz4,
    "bz2": _decompress_bz2,
}
# A chunk expanding more than this many times is taken for a damaged size field: point clouds
# compress 2-4x, and even runs of zeros stay far below it with zstd/lz4 chunk sizes.
MAX_COMPRESSION_RATIO = 1000


def _bounded_size(claimed: int, compressed: int) -> int:
    """The uncompressed size a chunk may have, or TruncatedRecord for an impossible claim."""
    if claimed > max(compressed, 1) * MAX_COMPRESSION_RATIO:
        raise TruncatedRecord
    return claimed


def _read_exact(stream: BinaryIO, size: int, file_size: int) -> bytes:
    """``size`` bytes, or TruncatedRecord: a length beyond the file's end is never allocated."""
    if size > file_size - stream.tell():
        raise TruncatedRecord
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
        self._prepare()
        # First pass: learn connections and count messages, note where the file breaks.
        for connection_id, _, _ in self._walk(wanted=frozenset()):
            self.message_counts[connection_id] += 1

    # -- format specific -------------------------------------------------------------------
    def _prepare(self) -> None:
        """What a format reads before the first pass (nothing by default)."""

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

    def _prepare(self) -> None:
        """Schemas and channels of the summary section, when the footer is intact: the data
        section may have lost its own (inside a damaged first chunk) while later chunks read."""
        path = self.path
        file_size = path.stat().st_size
        footer_size = 9 + 20 + len(MCAP_MAGIC)
        if file_size < len(MCAP_MAGIC) + footer_size:
            return
        with path.open("rb") as stream:
            stream.seek(file_size - footer_size)
            footer = stream.read(footer_size)
            if footer[:9] != b"\x02" + _U64.pack(20) or footer[-len(MCAP_MAGIC):] != MCAP_MAGIC:
                return
            end = file_size - footer_size
            # Where the footer says the summary starts, and, for a file whose blocks moved (a
            # block repeated or cut out before it), right after the data section's end record.
            starts = [_U64.unpack_from(footer, 9)[0]]
            tail_start = max(end - (16 << 20), 0)
            stream.seek(tail_start)
            data_end = stream.read(end - tail_start).rfind(b"\x0f" + _U64.pack(4))
            if data_end >= 0:
                starts.append(tail_start + data_end + 13)
            for position in starts:
                try:
                    while len(MCAP_MAGIC) <= position < end:
                        stream.seek(position)
                        prefix = stream.read(9)
                        opcode, length = prefix[0], _U64.unpack_from(prefix, 1)[0]
                        if opcode in (0x03, 0x04):
                            body = _read_exact(stream, length, end)
                            (self._register_schema if opcode == 0x03 else self._register_channel)(body)
                        position += 9 + length
                except DAMAGED_RECORD + (IndexError,):
                    continue  # damaged too: the data section's own records decide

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
            while True:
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
                            if opcode == 0x02 and offset + 9 + length + len(MCAP_MAGIC) != file_size:
                                raise TruncatedRecord  # a footer before the end is damage
                            return
                        if opcode == 0x05 and wanted:
                            body = _read_exact(stream, length, file_size)
                            yield from self._messages_in(iter([(opcode, memoryview(body))]), wanted)
                        elif opcode == 0x05:
                            # Counting pass: only the channel id matters; skip the payload.
                            head = _read_exact(stream, min(length, 2), file_size)
                            if length - len(head) > file_size - stream.tell():
                                raise TruncatedRecord
                            stream.seek(length - len(head), 1)
                            yield _U16.unpack(head)[0], 0, None
                        elif opcode in (0x03, 0x04, 0x06):
                            body = _read_exact(stream, length, file_size)
                            if opcode == 0x03:
                                self._register_schema(body)
                            elif opcode == 0x04:
                                self._register_channel(body)
                            else:
                                yield from self._chunk_messages(body, offset, wanted)
                        else:
                            if length > file_size - stream.tell():
                                raise TruncatedRecord
                            stream.seek(length, 1)
                except DAMAGED_RECORD:
                    resume = self._next_chunk(stream, offset + 1, file_size)
                    if resume is None:
                        self._problem(
                            f"file truncated or damaged at byte {offset}: the records from there on are not read"
                        )
                        return
                    self._problem(f"file damaged at byte {offset}: skipped to the next intact chunk at byte {resume}")
                    stream.seek(resume)

    def _next_chunk(self, stream: BinaryIO, start: int, file_size: int) -> int | None:
        """Offset of the next record after ``start`` that frames as an MCAP chunk (opcode,
        length within the file, a known compression, the sizes adding up) or as a message of
        a known channel followed by another record, or None: where a block was repeated or
        overwritten, the records after the damage are still readable."""
        window = 1 << 20
        position = start
        while position < file_size:
            stream.seek(position)
            data = stream.read(window)
            for match in re.finditer(b"[\x05\x06]", data):
                at = match.start()
                if at + 9 <= len(data) and _U64.unpack_from(data, at + 1)[0] > file_size - position - at - 9:
                    continue  # the usual case: a "length" of random bytes, past the file's end
                if self._frames_as_chunk(stream, position + at, file_size) if data[at] == 0x06 else (
                    self._frames_as_message(stream, position + at, file_size)
                ):
                    return position + at
            position += window
        return None

    def _frames_as_message(self, stream: BinaryIO, offset: int, file_size: int) -> bool:
        stream.seek(offset)
        head = stream.read(9 + 2)
        if len(head) < 11:
            return False
        length = _U64.unpack_from(head, 1)[0]
        if not _MCAP_MESSAGE_PREFIX.size <= length <= file_size - offset - 9:
            return False
        if _U16.unpack_from(head, 9)[0] not in self.connections:
            return False
        following = offset + 9 + length
        stream.seek(following)
        after = stream.read(9)
        if following == file_size:
            return True
        return len(after) == 9 and 0x01 <= after[0] <= 0x10 and _U64.unpack_from(after, 1)[0] <= file_size - following - 9

    @staticmethod
    def _frames_as_chunk(stream: BinaryIO, offset: int, file_size: int) -> bool:
        stream.seek(offset)
        head = stream.read(9 + _MCAP_CHUNK_PREFIX.size + 4)
        if len(head) < 9 + _MCAP_CHUNK_PREFIX.size + 4:
            return False
        length = _U64.unpack_from(head, 1)[0]
        name_length = _U32.unpack_from(head, 9 + _MCAP_CHUNK_PREFIX.size)[0]
        if name_length > 8 or length > file_size - offset - 9:
            return False
        rest = stream.read(name_length + 8)
        if len(rest) < name_length + 8 or bytes(rest[:name_length]).decode("ascii", "replace") not in DECOMPRESSORS:
            return False
        compressed = _U64.unpack_from(rest, name_length)[0]
        return _MCAP_CHUNK_PREFIX.size + 4 + name_length + 8 + compressed == length

    def _chunk_messages(
        self, body: bytes, offset: int, wanted: frozenset[int]
    ) -> Iterator[tuple[int, int, bytes | None]]:
        try:
            records = mcap_chunk_records(body)
        except ChunkDamage as damage:
            self._problem(f"skipped {damage.chunk} at byte {offset}{damage.reason}")
            return iter(())
        try:
            return self._messages_in(self._records(records), wanted)
        except DAMAGED_RECORD:
            self._problem(f"skipped a malformed chunk at byte {offset}")
            return iter(())


class ChunkDamage(Exception):
    """Why an MCAP chunk's records cannot be had: ``chunk`` names it ("a corrupt chunk"...),
    ``reason`` follows its byte offset in a warning."""

    def __init__(self, chunk: str, reason: str = "") -> None:
        super().__init__(f"{chunk}{reason}")
        self.chunk, self.reason = chunk, reason


def mcap_chunk_records(body: bytes | memoryview) -> bytes:
    """The records of an MCAP chunk record's body: decompressed (never past its recorded
    size) and checked against that size and its CRC; :class:`ChunkDamage` otherwise."""
    cursor = _Cursor(body)
    try:
        _, _, uncompressed_size, crc = _MCAP_CHUNK_PREFIX.unpack(cursor.take(_MCAP_CHUNK_PREFIX.size))
        compression = cursor.string()
        compressed = cursor.take(cursor.u64())
    except DAMAGED_RECORD:
        raise ChunkDamage("a chunk with a malformed header") from None
    try:
        decompress = DECOMPRESSORS[compression]
    except KeyError:
        raise ChunkDamage(f"a chunk with unsupported compression {compression!r}") from None
    try:
        records = decompress(bytes(compressed), _bounded_size(uncompressed_size, len(compressed)) + 1)
    except TruncatedRecord:
        raise ChunkDamage("a corrupt chunk", f" (it claims {uncompressed_size} bytes)") from None
    except Exception as error:  # any codec failure means this chunk is lost, not the file
        raise ChunkDamage("a corrupt chunk", f": {error}") from None
    if len(records) != uncompressed_size or (crc and zlib.crc32(records) != crc):
        raise ChunkDamage("a corrupt chunk", " (size or CRC mismatch)")
    return records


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
            while True:
                try:
                    records = self._records(
                        lambda size: _read_exact(stream, size, file_size), lambda: stream.tell() >= file_size
                    )
                    for header, data in records:
                        yield from self._record_messages(header, data, offset, wanted)
                        offset = stream.tell()
                    return
                except DAMAGED_RECORD:
                    resume = self._next_chunk(stream, offset + 1, file_size)
                    if resume is None:
                        self._problem(
                            f"file truncated or damaged at byte {offset}: the records from there on are not read"
                        )
                        return
                    self._problem(f"file damaged at byte {offset}: skipped to the next intact chunk at byte {resume}")
                    stream.seek(resume)
                    offset = resume

    # A chunk record's header holds the field "op" = 0x05, stored as its length (4) and text.
    _CHUNK_OP_FIELD = _U32.pack(4) + b"op=\x05"

    def _next_chunk(self, stream: BinaryIO, start: int, file_size: int) -> int | None:
        """Offset of the next record after ``start`` that frames as a ROS 1 chunk (its header
        parses, holds op=0x05 and a compression, and its data fit the file), or None."""
        window = 1 << 20
        position = start
        while position < file_size:
            stream.seek(position)
            data = stream.read(window + 512)
            at = data.find(self._CHUNK_OP_FIELD)
            while 0 <= at < window:
                found = self._chunk_start(stream, position + at, max(start, position + at - 512), file_size)
                if found is not None:
                    return found
                at = data.find(self._CHUNK_OP_FIELD, at + 1)
            position += window
        return None

    def _chunk_start(self, stream: BinaryIO, field: int, earliest: int, file_size: int) -> int | None:
        """The start of the record whose header holds the op field at ``field``, if any."""
        stream.seek(earliest)
        before = stream.read(field - earliest + 1024)
        for begin in range(field - 4, earliest - 1, -1):
            relative = begin - earliest
            if relative + 4 > len(before):
                continue
            header_length = _U32.unpack_from(before, relative)[0]
            if not begin + 4 <= field < begin + 4 + header_length <= min(file_size - 4, earliest + len(before) - 4):
                continue
            try:
                header = self._header_fields(before[relative + 4 : relative + 4 + header_length])
            except DAMAGED_RECORD:
                continue
            data_length = _U32.unpack_from(before, relative + 4 + header_length)[0]
            if header.get("op") == b"\x05" and "compression" in header and data_length <= file_size - (begin + 8 + header_length):
                return begin
        return None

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
                size = _U32.unpack(header["size"])[0] if "size" in header else len(data)
                records = DECOMPRESSORS[compression](bytes(data), _bounded_size(size, len(data)))
            except KeyError:
                self._problem(f"skipped chunks with unsupported compression {compression!r}")
                return
            except Exception as error:  # a damaged chunk loses its messages, not the file
                self._problem(f"skipped a corrupt chunk at byte {offset}: {error or type(error).__name__}")
                return
            found = []
            try:
                for inner_header, inner_data in self._chunk_records(records):
                    inner_op = inner_header.get("op", b"\x00")[0]
                    if inner_op == 0x07:
                        self._register_connection(inner_header, inner_data)
                    elif inner_op == 0x02:
                        found.append(self._message(inner_header, inner_data, wanted))
            except DAMAGED_RECORD:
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


# -- checks before rosbags reads a file -----------------------------------------------------
#
# rosbags' readers trust the files' length fields and summary offsets: a record length read
# from damaged bytes is handed to ``read()`` as it is, and a block repeated inside an MCAP
# shifts every chunk the summary points at, so rosbags then reads a "length" of terabytes out
# of message data (MemoryError).  These walks check the framing those readers rely on, cheaply
# (the 9- or 8-byte record prefixes only, plus the summary records), so a file that does not
# fit goes to the record-walking readers above, which bound every length by the file's size.

_MCAP_CHUNK_INDEX_HEAD = struct.Struct("<QQQQ")  # start/end time, chunk offset, chunk length


def mcap_framing_problem(path: Path) -> str | None:
    """Why rosbags' MCAP reader must not read ``path`` (lengths or summary offsets that do
    not fit the file, a chunk whose records do not match its CRC), or None when its framing is
    consistent.

    rosbags trusts chunks: a flipped bit in an uncompressed (or stored-raw zstd) chunk would
    come out as a changed point. Checking the CRC of every chunk that has one costs a
    decompression more (~4 ms of CPU per MB of zstd chunks); the record walker then skips the
    damaged chunks and says so.
    """
    file_size = Path(path).stat().st_size
    records: dict[int, tuple[int, int]] = {}  # offset -> (opcode, body length)
    with Path(path).open("rb") as stream:
        position = len(MCAP_MAGIC)
        footer: int | None = None
        while position < file_size:
            stream.seek(position)
            prefix = stream.read(9)
            if len(prefix) < 9:
                return f"the file ends inside a record at byte {position}"
            opcode, length = prefix[0], _U64.unpack_from(prefix, 1)[0]
            if length > file_size - position - 9:
                return f"the record at byte {position} claims {length} bytes, more than the file holds"
            records[position] = (opcode, length)
            if opcode == 0x02:
                footer = position
                break
            if opcode == 0x06 and length >= _MCAP_CHUNK_PREFIX.size:
                crc = _MCAP_CHUNK_PREFIX.unpack(stream.read(_MCAP_CHUNK_PREFIX.size))[3]
                stream.seek(position + 9)
                try:
                    if crc:  # 0: no CRC was written (rosbags' writer, some converters)
                        mcap_chunk_records(stream.read(length))
                except ChunkDamage as damage:
                    return f"{damage.chunk} at byte {position}{damage.reason}"
            position += 9 + length
        if footer is None:
            return "no MCAP footer"
        if footer + 9 + records[footer][1] + len(MCAP_MAGIC) != file_size:
            return f"the footer at byte {footer} is not followed by the closing magic"
        stream.seek(footer + 9)
        body = stream.read(records[footer][1])
        if len(body) < 8:
            return "the footer is too short"
        summary_start = _U64.unpack_from(body)[0]
        if summary_start and summary_start not in records:
            return f"the footer's summary offset {summary_start} is not a record"
        for offset, (opcode, length) in records.items():
            if opcode != 0x08 or offset < summary_start or not summary_start:
                continue
            stream.seek(offset + 9)
            problem = _chunk_index_problem(stream.read(length), records)
            if problem:
                return f"the chunk index at byte {offset}: {problem}"
    return None


def _chunk_index_problem(body: bytes, records: dict[int, tuple[int, int]]) -> str | None:
    """What in an MCAP chunk index record does not match the records it points at."""
    try:
        cursor = _Cursor(body)
        _, _, chunk_offset, chunk_length = _MCAP_CHUNK_INDEX_HEAD.unpack(cursor.take(32))
        index_offsets = cursor.take(cursor.u32())
        cursor.u64()  # message index length
        cursor.string()  # compression
        compressed_size = cursor.u64()
    except (TruncatedRecord, struct.error):
        return "malformed"
    if records.get(chunk_offset, (None, -1)) != (0x06, chunk_length - 9):
        return f"no chunk of {chunk_length} bytes at byte {chunk_offset}"
    if compressed_size > chunk_length:
        return f"a compressed size of {compressed_size} bytes in a chunk of {chunk_length}"
    for _, offset in struct.iter_unpack("<HQ", bytes(index_offsets)[: len(index_offsets) // 10 * 10]):
        if records.get(offset, (None,))[0] != 0x07:
            return f"no message index at byte {offset}"
    return None


def ros1_framing_problem(path: Path) -> str | None:
    """Why rosbags' ROS 1 reader must not read ``path`` (record lengths, the index position or
    chunk positions that do not fit the file), or None when its framing is consistent."""
    file_size = Path(path).stat().st_size
    records: dict[int, int] = {}  # offset -> op
    pointers: list[tuple[str, int, int]] = []  # (what, offset it must be a record of, op)
    with Path(path).open("rb") as stream:
        position = len(ROS1_MAGIC)
        while position < file_size:
            stream.seek(position)
            start = position
            try:
                header_length = _U32.unpack(_read_exact(stream, 4, file_size))[0]
                header = LinearRos1BagReader._header_fields(_read_exact(stream, header_length, file_size))
                data_length = _U32.unpack(_read_exact(stream, 4, file_size))[0]
                if data_length > file_size - stream.tell():
                    raise TruncatedRecord
                op = header["op"][0]
            except DAMAGED_RECORD:
                return f"the record at byte {start} is damaged or claims more bytes than the file holds"
            except IndexError:
                return f"the record at byte {start} has an empty op field"
            records[start] = op
            position = stream.tell() + data_length
            try:
                if op == 0x03 and _U64.unpack(header["index_pos"])[0]:
                    pointers.append(("index position", _U64.unpack(header["index_pos"])[0], -1))
                elif op == 0x06:
                    pointers.append(("chunk position", _U64.unpack(header["chunk_pos"])[0], 0x05))
            except DAMAGED_RECORD:
                return f"the record at byte {start} has malformed fields"
    for what, offset, op in pointers:
        if offset not in records or (op >= 0 and records[offset] != op):
            return f"its {what} {offset} is not a record of the file"
    return None
