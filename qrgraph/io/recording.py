"""Read ROS 2 recordings: one MCAP file, one rosbag2 ``.db3`` file, or a rosbag2 folder of either.

:func:`open_recording` indexes the files once and :meth:`Recording.messages` then streams
messages in log-time order across split files, decoding them with ``mcap_ros2``. Nothing is
held in memory beyond the chunks that overlap in time (for a ``.db3`` file, a batch of rows).

Each file is indexed from its summary section (statistics, chunk and message indexes) when it
has one. A file without a usable summary (a recorder that crashed, a writer that wrote none) is
scanned record by record instead; a truncated tail ends the scan with a warning that names the
byte offset, and every complete message before it is kept, including those in the readable
part of a cut-off chunk.

A ``.db3`` file (rosbag2's sqlite3 storage) is read with the standard library's ``sqlite3``,
opened read-only and immutable (no lock, no ``-shm`` or ``-journal`` file; a ``-wal`` file
beside it is not read, and a warning says so). Its ``topics`` table gives the channels and one
``GROUP BY`` query the counts and first and last times; messages are queried in batches in
``(timestamp, id)`` order. The message definitions come from its ``message_definitions`` table
(schema version 4, ROS 2 Iron and later) or, when it has none (Humble and older) or an empty
one, from :mod:`qrgraph.io.msgdefs`; a type known to neither is undecodable, like an MCAP
channel without a schema. The CDR bytes are decoded exactly as MCAP's are.

The framing of MCAP records is read here rather than through ``mcap.reader``: its non-seeking
reader cannot report byte offsets or survive a cut-off record, and for files without chunk
indexes its log-time ordering loads every message into memory. Records themselves are parsed
with ``mcap.records``.

Damage is skipped and counted, never fatal while anything is left to read: a chunk whose CRC,
compression or records are wrong is skipped; a message that cannot be decoded is skipped; a
row of a ``.db3`` file that SQLite cannot read is skipped (a damaged timestamp index is read
around, a damaged or truncated table ends that file's messages; a file cut inside a page is
read from a temporary copy of its whole pages, since SQLite reads the missing bytes of a page
as zeros); a rosbag2 split file that is missing or neither MCAP nor a rosbag2 sqlite3 database
is left out. Each such place is a :class:`Damage` in :attr:`Recording.damage` (a
:class:`DamageReport`, with counters) and a line in :attr:`Recording.warnings`.
``open_recording(path, strict=True)`` raises :class:`RecordingError` at the first unreadable
chunk, row or message instead. A chunk compression other than '', zstd or lz4 is not damage:
it raises :class:`RecordingError` naming the file and the compression.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import re
import shutil
import sqlite3
import struct
import tempfile
import weakref
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Final, NamedTuple

import lz4.frame  # type: ignore[import-untyped]
import numpy as np
import yaml
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory

from qrgraph.errors import RecordingError
from qrgraph.io.msgdefs import known_types, msgdef

if TYPE_CHECKING:
    from collections.abc import Callable, Generator, Iterable, Iterator

    from mcap.records import ChunkIndex
    from mcap.summary import Summary

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
SQLITE_MAGIC: Final = b"SQLite format 3\x00"
_DB3_BATCH: Final = 256
"""Rows of a ``.db3`` file fetched per key query step; their data is fetched up to
``_LOOSE_SEGMENT_BYTES`` at a time."""
_UNREADABLE_ROW: Final = -2
_UNREADABLE_AFTER: Final = -3
"""Second parts of the keys of :attr:`_FileIndex.reported` for damage met in a ``.db3`` file."""
_FOOTER_SIZE: Final = 1 + 8 + 8 + 8 + 4
_LOOSE_SEGMENT_MESSAGES: Final = 1024
_LOOSE_SEGMENT_BYTES: Final = 8 << 20
_CORRUPT: Final = (
    McapError,
    struct.error,
    ValueError,
    RuntimeError,
    OSError,
    OverflowError,
    LookupError,
    zstandard.ZstdError,
)
"""What parsing damaged bytes raises; every length and offset is checked before reading."""
_COMPRESSIONS: Final = ("", "zstd", "lz4")
_KNOWN_OPCODES: Final = frozenset(int(op) for op in Opcode)
_MAX_DAMAGE_ITEMS: Final = 200
"""Damage places listed per recording; the counters of :class:`DamageReport` stay exact."""
_WARNED_MESSAGES: Final = 3
"""Undecodable messages warned about one by one per file and topic; the rest are counted."""

DAMAGE_KINDS: Final = (
    "truncated",
    "framing_lost",
    "chunk_skipped",
    "record_skipped",
    "message_skipped",
    "summary_unusable",
    "file_missing",
    "file_unreadable",
)
"""The kinds of :class:`Damage`.

``truncated``: the file ends inside a record, or without its summary and footer.
``framing_lost``: a record's length runs past the end of a file that is not truncated, so
nothing after it can be framed. ``chunk_skipped``: a chunk's CRC, compression or records are
wrong. ``record_skipped``: a record with an unknown opcode or unreadable contents, or a file
magic with one or two damaged bytes (the file is read anyway).
``message_skipped``: a message that refers to an undefined channel or cannot be decoded.
``summary_unusable``: the summary section is damaged and the file was scanned instead (no data
is lost). ``file_missing``: a split file that ``metadata.yaml`` lists is absent.
``file_unreadable``: a split file is neither MCAP nor a rosbag2 sqlite3 database. A chunk
compression name one character away from a known one ('zstc') is damage; any other unknown
name raises.

In a ``.db3`` file: ``truncated``, the file is shorter than its header says, and its rows
are read up to the first one SQLite cannot read; ``framing_lost``, its messages table cannot
be read past a message (the rest of the file is not read); ``record_skipped``, a message row
whose data cannot be read, rows whose timestamp is not an integer, or a damaged timestamp index
(no message is lost: the rest is read in table order); ``message_skipped``, rows whose topic
id is not in its topics table, or as for MCAP.
"""


class _UnknownCompressionError(ValueError):
    """A chunk compression qrgraph cannot read (not damage unless the file says otherwise)."""

    def __init__(self, compression: str) -> None:
        super().__init__(
            f"chunk compression {compression!r} is not supported (expected '', zstd or lz4)"
        )
        self.compression = compression


class _UnreadableFileError(RecordingError):
    """A file that is neither MCAP nor a rosbag2 sqlite3 database."""


class Damage(NamedTuple):
    """One damaged place in a recording.

    ``offset`` is the byte offset in ``file`` where the damage starts (0 for a whole file);
    ``kind`` is one of :data:`DAMAGE_KINDS`. ``bytes_unreadable`` counts the bytes of the
    records that were skipped or cut off (a cut-off chunk counts whole, although its complete
    messages are read). ``messages_lost`` is the number of messages known to be lost (from the
    message indexes), None when the file does not say. In a ``.db3`` file ``offset`` is 0 and
    ``message_id`` is the id of the message row where the damage was met, when known.
    """

    file: Path
    offset: int
    kind: str
    reason: str
    bytes_unreadable: int = 0
    messages_lost: int | None = None
    message_id: int | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class DamageReport:
    """Counts of what could not be read in a recording, and where.

    ``messages_lost`` is a lower bound: the messages of a skipped chunk count only when the
    file's message indexes give their number. ``items`` lists the first
    ``_MAX_DAMAGE_ITEMS`` places; the counters are exact.
    """

    files_missing: int = 0
    files_unreadable: int = 0
    files_truncated: int = 0
    chunks_skipped: int = 0
    records_skipped: int = 0
    messages_skipped: int = 0
    messages_lost: int = 0
    bytes_unreadable: int = 0
    summaries_unusable: int = 0
    items: tuple[Damage, ...] = ()

    @classmethod
    def of(cls, damage: Iterable[Damage]) -> DamageReport:
        """The report of a list of damaged places."""
        items = list(damage)
        counts = dict.fromkeys(DAMAGE_KINDS, 0)
        for item in items:
            counts[item.kind] += 1
        return cls(
            files_missing=counts["file_missing"],
            files_unreadable=counts["file_unreadable"],
            files_truncated=counts["truncated"],
            chunks_skipped=counts["chunk_skipped"],
            records_skipped=counts["record_skipped"] + counts["framing_lost"],
            messages_skipped=sum(
                item.messages_lost or 1 for item in items if item.kind == "message_skipped"
            ),
            messages_lost=sum(item.messages_lost or 0 for item in items),
            bytes_unreadable=sum(item.bytes_unreadable for item in items),
            summaries_unusable=counts["summary_unusable"],
            items=tuple(items[:_MAX_DAMAGE_ITEMS]),
        )

    @property
    def damaged(self) -> bool:
        """Whether anything was found damaged (an unusable summary loses no data, but counts)."""
        return bool(self.items)

    def counts(self) -> dict[str, int]:
        """The counters by name."""
        return {
            "files_missing": self.files_missing,
            "files_unreadable": self.files_unreadable,
            "files_truncated": self.files_truncated,
            "chunks_skipped": self.chunks_skipped,
            "records_skipped": self.records_skipped,
            "messages_skipped": self.messages_skipped,
            "messages_lost": self.messages_lost,
            "bytes_unreadable": self.bytes_unreadable,
            "summaries_unusable": self.summaries_unusable,
        }

    def summary(self) -> str:
        """One line: the nonzero counters, or ``no damage``."""
        parts = [f"{name.replace('_', ' ')} {n}" for name, n in self.counts().items() if n]
        return ", ".join(parts) if parts else "no damage"

    def to_json(self) -> dict[str, Any]:
        """The report as JSON-ready data."""
        return {
            **self.counts(),
            "items": [
                {
                    "file": str(item.file),
                    "offset": item.offset,
                    "kind": item.kind,
                    "reason": item.reason,
                    "bytes_unreadable": item.bytes_unreadable,
                    "messages_lost": item.messages_lost,
                    "message_id": item.message_id,
                }
                for item in self.items
            ],
        }


class TopicInfo(NamedTuple):
    """One topic of a recording; times are log times (ns), None when it has no messages."""

    name: str
    msg_type: str
    message_count: int
    first_ns: int | None
    last_ns: int | None


class RawMessage(NamedTuple):
    """One decoded message; ``message`` is the object ``mcap_ros2`` decoded."""

    topic: str
    msg_type: str
    log_time_ns: int
    message: Any


class MessageBytes(NamedTuple):
    """One message as stored: CDR bytes, not decoded."""

    topic: str
    msg_type: str
    log_time_ns: int
    data: bytes


class _Segment(NamedTuple):
    """A stretch of one file read as a unit: a chunk record, or a run of loose records.

    ``length`` is the number of bytes to read from ``offset``; for a chunk cut off by a
    truncation it is the readable part. ``channel_ids`` is empty when unknown.
    """

    start_ns: int
    end_ns: int
    offset: int
    length: int
    is_chunk: bool
    channel_ids: frozenset[int]
    message_count: int | None = None
    cut_off: bool = False


class _Item(NamedTuple):
    """One message read: ``offset`` is its segment's byte offset, or its id in a ``.db3`` file."""

    log_time_ns: int
    offset: int
    position: int
    channel_id: int
    data: bytes


@dataclass(slots=True, weakref_slot=True)
class _FileIndex:
    """What indexing one file found.

    ``storage`` is ``mcap`` or ``sqlite3``. ``undecodable`` gives the channels known to be
    undecodable and why. ``readable_to`` is, for a damaged ``.db3`` file, the id of the last
    message row that could be read (its rows after it are not read; -1: none), else None.
    ``copy`` is the page-aligned temporary copy SQLite reads of a ``.db3`` file cut inside a
    page (SQLite would read the missing part of that page as zeros), removed with the index.
    """

    path: Path
    size: int
    storage: str = "mcap"
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    segments: list[_Segment] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    first_ns: dict[int, int] = field(default_factory=dict)
    last_ns: dict[int, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    bad_offsets: set[int] = field(default_factory=set)
    reported: set[tuple[int, int]] = field(default_factory=set)
    scanned: bool = False
    undecodable: dict[int, str] = field(default_factory=dict)
    readable_to: int | None = None
    copy: Path | None = None

    def damaged(  # noqa: PLR0917 - one call per damaged place
        self,
        offset: int,
        kind: str,
        reason: str,
        bytes_unreadable: int = 0,
        messages_lost: int | None = None,
        warning: str | None = None,
    ) -> None:
        """Record a damaged place, and its warning (``warning``, else one made of ``reason``)."""
        self.damage.append(self.damage_at(offset, kind, reason, bytes_unreadable, messages_lost))
        self.warnings.append(warning if warning is not None else f"{self.path}: {reason}")

    def damage_at(
        self,
        offset: int,
        kind: str,
        reason: str,
        bytes_unreadable: int = 0,
        messages_lost: int | None = None,
    ) -> Damage:
        """The :class:`Damage` at ``offset``: a byte offset, or a message id in a ``.db3`` file."""
        if self.storage == "sqlite3":
            message_id = offset or None  # ids start at 1
            return Damage(self.path, 0, kind, reason, bytes_unreadable, messages_lost, message_id)
        return Damage(self.path, offset, kind, reason, bytes_unreadable, messages_lost)

    def where(self, offset: int) -> str:
        """Where the message of an :class:`_Item` ``offset`` is, in words."""
        if self.storage == "sqlite3":
            return f"message id {offset}"
        return f"the records at byte {offset}"

    def add(self, channel_id: int, log_time_ns: int) -> None:
        self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
        self.first_ns[channel_id] = min(self.first_ns.get(channel_id, log_time_ns), log_time_ns)
        self.last_ns[channel_id] = max(self.last_ns.get(channel_id, log_time_ns), log_time_ns)


def ros_type_name(name: str) -> str:
    """``pkg/msg/Type`` form of a schema name (``pkg/Type`` gains its ``msg``)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _natural_key(path: Path) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


# --------------------------------------------------------------------------- framing


def _iter_records(buffer: bytes) -> Iterator[tuple[int, int, memoryview]]:
    """``(offset, opcode, body)`` of each complete record in ``buffer``; a cut-off tail ends it."""
    view = memoryview(buffer)
    pos = 0
    while pos + 9 <= len(view):
        opcode, length = struct.unpack_from("<BQ", view, pos)
        if pos + 9 + length > len(view):
            return
        yield pos, opcode, view[pos + 9 : pos + 9 + length]
        pos += 9 + length


def _message(body: memoryview) -> tuple[int, int, bytes]:
    """``(channel_id, log_time, data)`` of a Message record body."""
    if len(body) < 22:
        msg = f"message record of {len(body)} bytes is shorter than its 22-byte header"
        raise ValueError(msg)
    channel_id, _sequence, log_time, _publish = struct.unpack_from("<HIQQ", body, 0)
    return channel_id, log_time, bytes(body[22:])


def _stream(body: memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(bytes(body)))


def _chunk_payload(body: memoryview, *, cut_off: bool = False) -> tuple[int, int, bytes, bool]:
    """``(start_ns, end_ns, records, complete)`` of a Chunk record body.

    Only a chunk ``cut_off`` by the end of its file may hold fewer bytes than its header says;
    then the records are what its readable part decompresses to, unchecked.
    """
    start_ns, end_ns, uncompressed_size, crc, name_length = struct.unpack_from("<QQQII", body, 0)
    pos = 32 + name_length
    compression = bytes(body[32:pos]).decode()
    (records_length,) = struct.unpack_from("<Q", body, pos)
    data = bytes(body[pos + 8 : pos + 8 + records_length])
    complete = len(data) == records_length
    if not cut_off and (not complete or pos + 8 + records_length != len(body)):
        msg = (
            f"chunk records length is {records_length} bytes, its record holds"
            f" {len(body) - pos - 8}"
        )
        raise ValueError(msg)
    if compression == "":
        records = data
    elif compression == "zstd":
        # Streaming never trusts a (maybe damaged) size to allocate, and reads cut-off data.
        records = zstandard.ZstdDecompressor().decompressobj().decompress(data)
    elif compression == "lz4":
        records = lz4.frame.LZ4FrameDecompressor().decompress(data)
    elif _looks_damaged(compression):
        msg = f"chunk compression {compression!r} is a damaged name"
        raise ValueError(msg)
    else:
        raise _UnknownCompressionError(compression)
    if complete and len(records) != uncompressed_size:
        msg = f"chunk decompressed to {len(records)} bytes, its header says {uncompressed_size}"
        raise ValueError(msg)
    if complete and crc != 0 and zlib.crc32(records) != crc:
        msg = f"chunk CRC is {zlib.crc32(records):#010x}, its header says {crc:#010x}"
        raise ValueError(msg)
    return start_ns, end_ns, records, complete


def _looks_damaged(compression: str) -> bool:
    """Whether a compression name is a known one with one character changed, or not text."""
    if not compression.isprintable() or not compression.isascii():
        return True
    return any(
        len(compression) == len(known)
        and sum(a != b for a, b in zip(compression, known, strict=True)) == 1
        for known in _COMPRESSIONS
    )


def _read_magic(stream: IO[bytes], index: _FileIndex) -> None:
    """Check the magic; one or two damaged bytes of it are damage, not another format."""
    path = index.path
    magic = stream.read(8)
    if magic == MCAP_MAGIC:
        return
    if len(magic) == 8 and sum(a == b for a, b in zip(magic, MCAP_MAGIC, strict=True)) >= 6:
        index.damaged(
            0,
            "record_skipped",
            f"its magic is damaged ({magic!r}, expected {MCAP_MAGIC!r}); read as MCAP",
            bytes_unreadable=8,
        )
        return
    msg = f"{path} is not an MCAP file: it starts with {magic!r}, expected {MCAP_MAGIC!r}"
    raise _UnreadableFileError(msg)


# --------------------------------------------------------------------------- indexing


def _index_file(path: Path) -> _FileIndex:
    with path.open("rb") as stream:
        head = stream.read(len(SQLITE_MAGIC))
    if head == SQLITE_MAGIC:
        return _index_db3(path)
    if path.suffix == ".db3":
        msg = (
            f"{path} is not an SQLite database: it starts with {head!r}, expected {SQLITE_MAGIC!r}"
        )
        raise _UnreadableFileError(msg)
    size = path.stat().st_size
    index = _FileIndex(path=path, size=size)
    with path.open("rb") as stream:
        _read_magic(stream, index)
        summary = _read_summary(stream, index)
        if summary is not None:
            try:
                if _index_from_summary(stream, summary, index):
                    return index
            except _CORRUPT as err:
                index.damaged(
                    0,
                    "summary_unusable",
                    f"its summary section is inconsistent ({err}); the file was scanned",
                )
        index.schemas.clear()
        index.channels.clear()
        index.segments.clear()
        index.counts.clear()
        index.first_ns.clear()
        index.last_ns.clear()
        index.bad_offsets.clear()
        _Scanner(stream, index).scan()
    return index


def _read_summary(stream: IO[bytes], index: _FileIndex) -> Summary | None:
    """The file's summary section, or None when it has none or it is unreadable."""
    if index.size < 8 + _FOOTER_SIZE + 8:
        return None
    stream.seek(index.size - 8)
    if stream.read(8) != MCAP_MAGIC:
        return None
    stream.seek(index.size - 8 - _FOOTER_SIZE)
    opcode, _length, summary_start, _offsets, summary_crc = struct.unpack(
        "<BQQQI", stream.read(_FOOTER_SIZE)
    )
    if opcode != Opcode.FOOTER or summary_start == 0:
        return None
    if not _summary_usable(stream, index, summary_start, summary_crc):
        return None
    stream.seek(0)
    try:
        return SeekingReader(stream, record_size_limit=index.size).get_summary()
    except Exception as err:  # noqa: BLE001 - damaged bytes: any failure means "scan instead"
        index.damaged(
            summary_start,
            "summary_unusable",
            f"its summary section is unreadable ({err}); the file was scanned",
        )
        return None


def _summary_usable(
    stream: IO[bytes], index: _FileIndex, summary_start: int, summary_crc: int
) -> bool:
    """Check where the footer puts the summary, and its CRC (0 means none); report damage."""
    if summary_start >= index.size - 8 - _FOOTER_SIZE:
        index.damaged(
            index.size - 8 - _FOOTER_SIZE,
            "summary_unusable",
            f"its footer puts the summary at byte {summary_start}, past the end of the file;"
            " the file was scanned",
        )
        return False
    if summary_crc == 0:
        return True
    stream.seek(summary_start)
    crc = zlib.crc32(stream.read(index.size - 8 - 4 - summary_start))
    if crc == summary_crc:
        return True
    index.damaged(
        summary_start,
        "summary_unusable",
        f"its summary section at byte {summary_start} has CRC {crc:#010x}, its footer says"
        f" {summary_crc:#010x}; the file was scanned",
    )
    return False


def _check_chunk_index(stream: IO[bytes], chunk: ChunkIndex, index: _FileIndex) -> None:
    """Raise ValueError unless a chunk index points to a whole chunk.

    A compression qrgraph cannot read raises :class:`RecordingError`.
    """
    if chunk.compression not in _COMPRESSIONS:
        if _looks_damaged(chunk.compression):
            msg = f"a chunk index gives a damaged compression name {chunk.compression!r}"
            raise ValueError(msg)
        msg = (
            f"{index.path}: the chunk at byte {chunk.chunk_start_offset} uses compression"
            f" {chunk.compression!r}, which qrgraph cannot read (expected '', 'zstd' or 'lz4')"
        )
        raise RecordingError(msg)
    end = chunk.chunk_start_offset + chunk.chunk_length
    if chunk.chunk_start_offset < 8 or end > index.size:
        msg = f"a chunk index points to bytes {chunk.chunk_start_offset} to {end}"
        raise ValueError(msg)
    stream.seek(chunk.chunk_start_offset)
    opcode, length = struct.unpack("<BQ", stream.read(9))
    if opcode != Opcode.CHUNK or 9 + length != chunk.chunk_length:
        msg = (
            f"a chunk index points to byte {chunk.chunk_start_offset}, which holds no chunk of"
            f" {chunk.chunk_length} bytes"
        )
        raise ValueError(msg)


def _index_from_summary(stream: IO[bytes], summary: Summary, index: _FileIndex) -> bool:
    """Fill ``index`` from a summary; False when the summary is not enough and a scan is needed."""
    stats = summary.statistics
    if not summary.chunk_indexes and (stats is None or stats.message_count > 0):
        return False  # loose messages (or unknown): only a scan finds where they are
    if any(not chunk.message_index_offsets for chunk in summary.chunk_indexes):
        return False
    index.schemas.update(summary.schemas)
    index.channels.update(summary.channels)
    for chunk in summary.chunk_indexes:
        _check_chunk_index(stream, chunk, index)
        try:
            count = _read_message_indexes(stream, chunk.message_index_offsets, index)
        except _CORRUPT as err:
            index.damaged(
                chunk.chunk_start_offset,
                "summary_unusable",
                f"message index of the chunk at byte {chunk.chunk_start_offset} is unreadable"
                f" ({err}); the file was scanned",
            )
            return False
        index.segments.append(
            _Segment(
                start_ns=chunk.message_start_time,
                end_ns=chunk.message_end_time,
                offset=chunk.chunk_start_offset,
                length=chunk.chunk_length,
                is_chunk=True,
                channel_ids=frozenset(chunk.message_index_offsets),
                message_count=count,
            )
        )
    if stats is not None:
        stated = {k: v for k, v in stats.channel_message_counts.items() if v}
        indexed = {k: v for k, v in index.counts.items() if v}
        if stated != indexed:
            index.warnings.append(
                f"{index.path}: its statistics give message counts {stated} per channel id, its"
                f" message indexes {indexed}; the indexes are used"
            )
    return True


def _read_message_indexes(stream: IO[bytes], offsets: dict[int, int], index: _FileIndex) -> int:
    """Count messages and find first/last log time per channel from one chunk's indexes.

    Returns the number of messages in the chunk.
    """
    total = 0
    for channel_id, offset in offsets.items():
        if offset >= index.size:
            msg = f"a message index is at byte {offset}, past the end of the file"
            raise ValueError(msg)
        stream.seek(offset)
        opcode, length = struct.unpack("<BQ", stream.read(9))
        if offset + 9 + length > index.size:
            msg = f"the message index at byte {offset} runs past the end of the file"
            raise ValueError(msg)
        body = stream.read(length)
        if opcode != Opcode.MESSAGE_INDEX or len(body) != length:
            msg = f"no message index record at byte {offset}"
            raise ValueError(msg)
        (records_length,) = struct.unpack_from("<I", body, 2)
        entries = np.frombuffer(body, dtype="<u8", count=records_length // 8, offset=6)
        times = entries[0::2]
        if times.size == 0:
            continue
        total += int(times.size)
        index.counts[channel_id] = index.counts.get(channel_id, 0) + int(times.size)
        lo, hi = int(times.min()), int(times.max())
        index.first_ns[channel_id] = min(index.first_ns.get(channel_id, lo), lo)
        index.last_ns[channel_id] = max(index.last_ns.get(channel_id, hi), hi)
    return total


class _Scanner:
    """Reads a file without a summary record by record, building its index.

    Damaged records whose length still frames them (a chunk with a wrong CRC or compressed
    data, an unreadable schema or channel) are skipped and counted; a record whose length runs
    past the end of the file ends the scan.
    """

    def __init__(self, stream: IO[bytes], index: _FileIndex) -> None:
        self.stream = stream
        self.index = index
        self.loose: list[tuple[int, int, int, int]] = []  # (offset, end, channel, log_time)
        self.known_compression = False
        self.undefined: dict[int, list[int]] = {}  # channel id -> [first offset, count, bytes]

    def scan(self) -> None:
        stream, index = self.stream, self.index
        index.scanned = True
        stream.seek(8)
        pos = 8
        while True:
            header = stream.read(9)
            if len(header) < 9:
                self._truncated(
                    pos,
                    f"file ends after the record before byte {pos}"
                    if not header
                    else f"record header at byte {pos} is incomplete",
                )
                break
            opcode, length = struct.unpack("<BQ", header)
            if pos + 9 + length > index.size:
                self._cut_off(pos, opcode, length)
                break
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self._check_end(pos)
                break
            body = stream.read(length)
            try:
                self._record(pos, opcode, memoryview(body))
            except _UnknownCompressionError as err:
                if not self.known_compression:
                    msg = (
                        f"{index.path}: the chunk at byte {pos} uses compression"
                        f" {err.compression!r}, which qrgraph cannot read (expected '', 'zstd'"
                        " or 'lz4')"
                    )
                    raise RecordingError(msg) from err
                self._skipped(pos, opcode, length, err)
            except _CORRUPT as err:
                self._skipped(pos, opcode, length, err)
            pos += 9 + length
        self._close_loose()
        self._report_undefined()

    def _skipped(self, pos: int, opcode: int, length: int, err: Exception) -> None:
        kind = "chunk_skipped" if opcode == Opcode.CHUNK else "record_skipped"
        what = "chunk" if opcode == Opcode.CHUNK else f"record (opcode {opcode:#04x})"
        self.index.damaged(
            pos,
            kind,
            f"corrupt {what} at byte {pos} ({9 + length} bytes) skipped: {err}",
            bytes_unreadable=9 + length,
        )

    def _cut_off(self, pos: int, opcode: int, length: int) -> None:
        """A record runs past the end of the file: truncated, or its length is damaged."""
        stream, index = self.stream, self.index
        n = 0
        if opcode == Opcode.CHUNK:
            n = self._partial_chunk(pos, stream.read())
        stream.seek(index.size - 8)
        if index.size >= 16 and stream.read(8) == MCAP_MAGIC:
            total = sum(index.counts.values())
            from_chunk = f" ({n} messages read from it)" if opcode == Opcode.CHUNK else ""
            index.damaged(
                pos,
                "framing_lost",
                f"the record at byte {pos} (opcode {opcode:#04x}) claims {length} bytes, past"
                f" the end of the file at byte {index.size}{from_chunk}; nothing after it can"
                f" be read; kept {total} complete messages",
                bytes_unreadable=index.size - pos,
            )
            return
        what = f"record at byte {pos} is incomplete"
        if opcode == Opcode.CHUNK:
            what = f"chunk at byte {pos} is incomplete ({n} messages read from it)"
        self._truncated(pos, what)

    def _check_end(self, pos: int) -> None:
        """Warn when the file ends without its footer although the data section is complete."""
        self.stream.seek(self.index.size - 8)
        if self.stream.read(8) != MCAP_MAGIC:
            total = sum(self.index.counts.values())
            self.index.damaged(
                self.index.size,
                "truncated",
                f"truncated at byte {self.index.size}, after its data section ended at byte"
                f" {pos}; all {total} messages are complete",
                messages_lost=0,
            )

    def _truncated(self, pos: int, what: str) -> None:
        total = sum(self.index.counts.values())
        self.index.damaged(
            pos,
            "truncated",
            f"truncated at byte {self.index.size} (no footer): the {what}; kept {total}"
            " complete messages",
            bytes_unreadable=self.index.size - pos,
        )

    def _record(self, pos: int, opcode: int, body: memoryview) -> None:
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(_stream(body))
            self.index.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(_stream(body))
            self.index.channels[channel.id] = channel
        elif opcode == Opcode.MESSAGE:
            channel_id, log_time, _data = _message(body)
            if self._undefined(channel_id, pos, 9 + len(body)):
                return
            self.index.add(channel_id, log_time)
            self.loose.append((pos, pos + 9 + len(body), channel_id, log_time))
            if len(self.loose) >= _LOOSE_SEGMENT_MESSAGES or (
                self.loose[-1][1] - self.loose[0][0] >= _LOOSE_SEGMENT_BYTES
            ):
                self._close_loose()
        elif opcode == Opcode.CHUNK:
            self._close_loose()
            records = _chunk_payload(body)[2]
            self.known_compression = True
            self._chunk(pos, 9 + len(body), records)
        elif opcode not in _KNOWN_OPCODES:
            msg = f"unknown opcode {opcode:#04x}"
            raise ValueError(msg)

    def _undefined(self, channel_id: int, pos: int, size: int) -> bool:
        """Count a message of an undefined channel (reported once per channel at the end)."""
        if channel_id in self.index.channels:
            return False
        entry = self.undefined.setdefault(channel_id, [pos, 0, 0])
        entry[1] += 1
        entry[2] += size
        return True

    def _report_undefined(self) -> None:
        for channel_id, (pos, count, size) in sorted(self.undefined.items()):
            self.index.damaged(
                pos,
                "message_skipped",
                f"{count} messages from byte {pos} refer to channel {channel_id}, which is not"
                " defined; they were skipped",
                bytes_unreadable=size,
                messages_lost=count,
            )

    def _chunk(self, pos: int, length: int, records: bytes, *, cut_off: bool = False) -> int:
        messages: list[tuple[int, int]] = []
        parsed = list(_iter_records(records))
        for _offset, opcode, body in parsed:
            self._record_in_chunk(opcode, body)
        for _offset, opcode, body in parsed:
            if opcode == Opcode.MESSAGE:
                channel_id, log_time, _data = _message(body)
                if not self._undefined(channel_id, pos, 9 + len(body)):
                    messages.append((channel_id, log_time))
        if not messages:
            return 0
        for channel_id, log_time in messages:
            self.index.add(channel_id, log_time)
        times = [log_time for _channel, log_time in messages]
        self.index.segments.append(
            _Segment(
                start_ns=min(times),
                end_ns=max(times),
                offset=pos,
                length=length,
                is_chunk=True,
                channel_ids=frozenset(channel for channel, _time in messages),
                message_count=len(messages),
                cut_off=cut_off,
            )
        )
        return len(messages)

    def _record_in_chunk(self, opcode: int, body: memoryview) -> None:
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(_stream(body))
            self.index.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(_stream(body))
            self.index.channels[channel.id] = channel

    def _partial_chunk(self, pos: int, body: bytes) -> int:
        """Keep the complete messages of a chunk cut off by the end of the file."""
        self._close_loose()
        try:
            records = _chunk_payload(memoryview(body), cut_off=True)[2]
        except _UnknownCompressionError as err:
            if self.known_compression:
                return 0
            msg = (
                f"{self.index.path}: the chunk at byte {pos} uses compression"
                f" {err.compression!r}, which qrgraph cannot read (expected '', 'zstd' or 'lz4')"
            )
            raise RecordingError(msg) from err
        except _CORRUPT:
            return 0
        try:
            return self._chunk(pos, 9 + len(body), records, cut_off=True)
        except _CORRUPT:
            return 0

    def _close_loose(self) -> None:
        if not self.loose:
            return
        times = [item[3] for item in self.loose]
        self.index.segments.append(
            _Segment(
                start_ns=min(times),
                end_ns=max(times),
                offset=self.loose[0][0],
                length=self.loose[-1][1] - self.loose[0][0],
                is_chunk=False,
                channel_ids=frozenset(item[2] for item in self.loose),
            )
        )
        self.loose = []


# --------------------------------------------------------------------------- reading


def _segment_messages(
    stream: IO[bytes], path: Path, segment: _Segment
) -> list[tuple[int, int, bytes]]:
    """``(channel_id, log_time, data)`` of each message of one segment, in file order."""
    stream.seek(segment.offset)
    buffer = stream.read(segment.length)
    try:
        if segment.is_chunk:
            opcode, _length = struct.unpack_from("<BQ", buffer, 0)
            if opcode != Opcode.CHUNK:
                msg = f"expected a chunk record, found opcode {opcode:#04x}"
                raise ValueError(msg)
            records = _chunk_payload(memoryview(buffer)[9:], cut_off=segment.cut_off)[2]
        else:
            records = buffer
        return [
            _message(body) for _, opcode, body in _iter_records(records) if opcode == Opcode.MESSAGE
        ]
    except _CORRUPT as err:
        msg = f"{path}: cannot read the records at byte {segment.offset}: {err}"
        raise RecordingError(msg) from err


def _read_segment(
    stream: IO[bytes],
    index: _FileIndex,
    segment: _Segment,
    on_damage: Callable[[Damage, str], None] | None,
) -> list[tuple[int, int, bytes]]:
    """The messages of a segment; a damaged one is reported once and yields nothing.

    With ``on_damage`` None (strict reading) damage raises :class:`RecordingError`.
    """
    if segment.offset in index.bad_offsets:
        return []
    try:
        messages = _segment_messages(stream, index.path, segment)
    except RecordingError as err:
        if on_damage is None:
            raise
        index.bad_offsets.add(segment.offset)
        kind = "chunk_skipped" if segment.is_chunk else "record_skipped"
        lost = segment.message_count
        known = "" if lost is None else f" ({lost} messages lost)"
        damage = Damage(index.path, segment.offset, kind, str(err), segment.length, lost)
        on_damage(damage, f"{err}; {segment.length} bytes skipped{known}")
        return []
    undefined = [m for m in messages if m[0] not in index.channels]
    if not undefined:
        return messages
    first = undefined[0][0]
    text = (
        f"{index.path}: {len(undefined)} messages in the records at byte {segment.offset} refer"
        f" to channels {sorted({m[0] for m in undefined})}, which are not defined"
    )
    if on_damage is None:
        msg = (
            f"{index.path}: a message in the records at byte {segment.offset} refers to channel"
            f" {first}, which is not defined"
        )
        raise RecordingError(msg)
    key = (segment.offset, -1)
    if not index.scanned and key not in index.reported:  # a scan reported them already
        index.reported.add(key)
        size = sum(len(m[2]) + 31 for m in undefined)
        damage = Damage(index.path, segment.offset, "message_skipped", text, size, len(undefined))
        on_damage(damage, f"{text}; they were skipped")
    return [m for m in messages if m[0] in index.channels]


def _iter_file(
    index: _FileIndex,
    channel_ids: frozenset[int] | None,
    start_ns: int | None,
    end_ns: int | None,
    on_damage: Callable[[Damage, str], None] | None = None,
) -> Iterator[_Item]:
    """Messages of one file in log-time order, loading segments only as the merge reaches them.

    A damaged segment is skipped and passed to ``on_damage`` (once per segment); with
    ``on_damage`` None it raises :class:`RecordingError`. A ``.db3`` file is queried instead.
    """
    if index.storage == "sqlite3":
        yield from _iter_db3(index, channel_ids, start_ns, end_ns, on_damage)
        return
    segments = sorted(
        (
            s
            for s in index.segments
            if (start_ns is None or s.end_ns >= start_ns)
            and (end_ns is None or s.start_ns < end_ns)
            and (channel_ids is None or not s.channel_ids or s.channel_ids & channel_ids)
        ),
        key=lambda s: (s.start_ns, s.offset),
    )
    heap: list[_Item] = []
    with index.path.open("rb") as stream:
        next_segment = 0
        while next_segment < len(segments) or heap:
            while next_segment < len(segments) and (
                not heap or segments[next_segment].start_ns <= heap[0].log_time_ns
            ):
                segment = segments[next_segment]
                next_segment += 1
                messages = _read_segment(stream, index, segment, on_damage)
                for i, (channel_id, log_time, data) in enumerate(messages):
                    if channel_ids is not None and channel_id not in channel_ids:
                        continue
                    if (start_ns is not None and log_time < start_ns) or (
                        end_ns is not None and log_time >= end_ns
                    ):
                        continue
                    heapq.heappush(heap, _Item(log_time, segment.offset, i, channel_id, data))
            if heap:
                yield heapq.heappop(heap)


# --------------------------------------------------------------------------- rosbag2 sqlite3


def _db3_connect(index: _FileIndex) -> sqlite3.Connection:
    """A read-only connection to a ``.db3`` file that takes no lock and creates no file.

    ``immutable=1`` skips locking, ``-shm``/``-journal`` files and any ``-wal`` file.
    ``writable_schema`` only makes SQLite read a file shorter than its header says as far as
    it goes (pages past its end are then damage) instead of refusing it; ``mode=ro`` still
    forbids any write.
    """
    path = index.path if index.copy is None else index.copy
    db = sqlite3.connect(f"{path.absolute().as_uri()}?mode=ro&immutable=1", uri=True)
    db.execute("PRAGMA writable_schema=ON")
    return db


def _db3_expected_size(path: Path) -> tuple[int, int]:
    """``(page size, file size)`` that the header of a ``.db3`` file gives."""
    with path.open("rb") as stream:
        header = stream.read(32)
    page_size = int.from_bytes(header[16:18], "big") if len(header) == 32 else 0
    page_size = 65536 if page_size == 1 else page_size
    return page_size, page_size * int.from_bytes(header[28:32], "big") if page_size else 0


def _index_db3(path: Path) -> _FileIndex:
    """Index a rosbag2 sqlite3 file from its topics, message_definitions and messages tables."""
    index = _FileIndex(path=path, size=path.stat().st_size, storage="sqlite3")
    page_size, expected = _db3_expected_size(path)
    if index.size < expected and index.size % page_size:
        folder = tempfile.mkdtemp(prefix="qrgraph-db3-")
        weakref.finalize(index, shutil.rmtree, folder, ignore_errors=True)
        index.copy = Path(folder) / path.name
        shutil.copyfile(path, index.copy)
        with index.copy.open("r+b") as stream:
            stream.truncate(index.size - index.size % page_size)
    wal = path.with_name(f"{path.name}-wal")
    if wal.is_file() and wal.stat().st_size:
        index.warnings.append(
            f"{wal} ({wal.stat().st_size} bytes) holds writes not checkpointed into {path.name};"
            " they are not read (the bag is opened read-only and immutable). To read them, copy"
            " both files and run `sqlite3 COPY.db3 'PRAGMA wal_checkpoint'` on the copy"
        )
    with contextlib.closing(_db3_connect(index)) as db:
        try:
            tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master")}
            if {"topics", "messages"} <= tables:
                _db3_topics(db, index, tables)
        except sqlite3.DatabaseError as err:
            msg = f"{path}: cannot read it as a rosbag2 sqlite3 file: {err}"
            raise _UnreadableFileError(msg) from err
        if not {"topics", "messages"} <= tables:
            names = sorted(name for name in tables if isinstance(name, str))
            msg = (
                f"{path} is an SQLite database but not a rosbag2 bag: it has tables {names},"
                " expected 'topics' and 'messages'"
            )
            raise _UnreadableFileError(msg)
        _db3_counts(db, index)
    return index


def _db3_topics(db: sqlite3.Connection, index: _FileIndex, tables: set[Any]) -> None:
    """Channels and schemas of a ``.db3`` file (one schema per type), like an MCAP file's."""
    columns = {str(row[1]) for row in db.execute("PRAGMA table_info(topics)")}
    qos = "offered_qos_profiles" if "offered_qos_profiles" in columns else "''"
    topics = db.execute(
        f"SELECT id, name, type, serialization_format, {qos} FROM topics ORDER BY id"  # noqa: S608 - a column name
    ).fetchall()
    stored: dict[str, tuple[str, str]] = {}
    if "message_definitions" in tables:
        rows = db.execute(
            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"
        )
        stored = {str(t): (str(encoding), str(text)) for t, encoding, text in rows}
    known = set(known_types())
    schema_ids: dict[str, int] = {}
    for topic_id, name, msg_type, serialization, qos_text in topics:
        schema_id = schema_ids.setdefault(str(msg_type), len(schema_ids) + 1)
        index.channels[topic_id] = Channel(
            id=topic_id,
            topic=str(name),
            message_encoding=str(serialization),
            metadata={"offered_qos_profiles": str(qos_text)} if qos_text else {},
            schema_id=schema_id,
        )
        encoding, text = stored.get(str(msg_type), ("", ""))
        if not (encoding == "ros2msg" and text.strip()) and str(msg_type) in known:
            encoding, text = "ros2msg", msgdef(str(msg_type))
        elif not text.strip():
            encoding = "ros2msg"
            index.undecodable[topic_id] = (
                f"the file holds no message definition of {msg_type!r} and qrgraph knows none"
            )
        index.schemas[schema_id] = Schema(
            id=schema_id, name=str(msg_type), encoding=encoding, data=text.encode()
        )


def _db3_counts(db: sqlite3.Connection, index: _FileIndex) -> None:
    """Counts and first and last log times per topic; a damaged table is read up to its damage."""
    try:
        rows = db.execute(
            "SELECT topic_id, typeof(timestamp) = 'integer', COUNT(*), MIN(timestamp),"
            " MAX(timestamp) FROM messages GROUP BY 1, 2"
        ).fetchall()
    except sqlite3.DatabaseError as err:
        rows = _db3_scan(db, index, err)
    for topic_id, timed, count, first, last in rows:
        if topic_id in index.channels and timed:
            index.counts[topic_id] = count
            index.first_ns[topic_id] = first
            index.last_ns[topic_id] = last
        elif topic_id in index.channels:
            topic = index.channels[topic_id].topic
            index.damaged(
                0,
                "record_skipped",
                f"{count} messages on {topic!r} have a timestamp that is not an integer; they"
                " were skipped",
                messages_lost=count,
            )
        else:
            index.damaged(
                0,
                "message_skipped",
                f"{count} messages refer to topic id {topic_id}, which is not in its topics"
                " table; they were skipped",
                messages_lost=count,
            )


def _db3_scan(
    db: sqlite3.Connection, index: _FileIndex, err: sqlite3.DatabaseError
) -> list[tuple[Any, bool, int, int, int]]:
    """Count a damaged messages table row by row in id order, up to the first unreadable row.

    Rows as the ``GROUP BY`` of :func:`_db3_counts` gives them.
    """
    stats: dict[tuple[Any, bool], list[int]] = {}  # (topic id, timed) -> [count, first, last]
    last_id: int | None = None
    try:
        for message_id, topic_id, log_time in db.execute(
            "SELECT id, topic_id, timestamp FROM messages NOT INDEXED ORDER BY id"
        ):
            last_id = message_id
            timed = isinstance(log_time, int)
            entry = stats.setdefault((topic_id, timed), [0, log_time, log_time])
            entry[0] += 1
            if timed:
                entry[1] = min(entry[1], log_time)
                entry[2] = max(entry[2], log_time)
    except sqlite3.DatabaseError as scan_err:
        err = scan_err
    else:
        return [(*key, n, first, last) for key, (n, first, last) in stats.items()]
    index.readable_to = -1 if last_id is None else last_id
    kept = sum(entry[0] for entry in stats.values())
    upto = "no message" if last_id is None else f"the {kept} messages up to message id {last_id}"
    expected = _db3_expected_size(index.path)[1]
    if index.size < expected:
        partial = "" if index.copy is None else ", its last page cut off and left out"
        index.damaged(
            last_id or 0,
            "truncated",
            f"truncated at byte {index.size} (its header gives {expected} bytes{partial});"
            f" kept {upto} ({err})",
            bytes_unreadable=expected - index.size,
        )
    else:
        index.damaged(
            last_id or 0,
            "framing_lost",
            f"its messages table cannot be read past {upto}; kept them ({err})",
        )
    return [(*key, n, first, last) for key, (n, first, last) in stats.items()]


def _iter_db3(
    index: _FileIndex,
    channel_ids: frozenset[int] | None,
    start_ns: int | None,
    end_ns: int | None,
    on_damage: Callable[[Damage, str], None] | None,
) -> Iterator[_Item]:
    """Messages of a ``.db3`` file in ``(timestamp, id)`` order, fetched in batches.

    The timestamp index orders them without a sort; when it is damaged (or the file is), the
    rest is read in table order and sorted by SQLite, which holds only the keys.
    """
    wanted = index.channels.keys() if channel_ids is None else channel_ids & index.channels.keys()
    ids = sorted(wanted)
    if not ids or index.readable_to == -1:
        return
    conditions = [f"topic_id IN ({', '.join('?' * len(ids))})"]
    params: list[int] = list(ids)
    for condition, bound in (("timestamp >= ?", start_ns), ("timestamp < ?", end_ns)):
        if bound is not None:
            conditions.append(condition)
            params.append(bound)
    if index.readable_to is not None:
        conditions.append("id <= ?")
        params.append(index.readable_to)
    indexed = index.readable_to is None
    last: tuple[int, int] | None = None  # (timestamp, id) of the last message yielded
    with contextlib.closing(_db3_connect(index)) as db:
        while True:
            where, args = list(conditions), list(params)
            if last is not None:
                where.append("(timestamp, id) > (?, ?)")
                args.extend(last)
            query = (
                "SELECT id, topic_id, timestamp, length(data) FROM"  # noqa: S608 - no input in it
                f" messages{'' if indexed else ' NOT INDEXED'} WHERE {' AND '.join(where)}"
                " ORDER BY timestamp, id"
            )
            try:
                keys = db.execute(query, args)
                while rows := keys.fetchmany(_DB3_BATCH):
                    yield from _db3_rows(db, index, rows, on_damage)
                    last = (rows[-1][2], rows[-1][0])
            except sqlite3.DatabaseError as err:
                after = "" if last is None else f" after message id {last[1]} (in log-time order)"
                if indexed:
                    reason = (
                        f"its timestamp index cannot be read{after} ({err}); the rest of the"
                        " file is read in table order, no message is lost"
                    )
                    _db3_damage(index, "record_skipped", reason, last, 0, on_damage, err)
                    indexed = False
                    continue
                reason = f"its messages table cannot be read{after} ({err}); the rest is not read"
                _db3_damage(index, "framing_lost", reason, last, None, on_damage, err)
            return


def _db3_damage(  # noqa: PLR0917 - one call per damaged place
    index: _FileIndex,
    kind: str,
    reason: str,
    last: tuple[int, int] | None,
    lost: int | None,
    on_damage: Callable[[Damage, str], None] | None,
    err: Exception,
) -> None:
    """Report damage met reading a ``.db3`` file after ``last``, once; raise when strict.

    ``lost`` is the number of messages it loses (None: unknown).
    """
    text = f"{index.path}: {reason}"
    if on_damage is None:
        raise RecordingError(text) from err
    message_id = None if last is None else last[1]
    key = (message_id or 0, _UNREADABLE_AFTER)
    if key not in index.reported:
        index.reported.add(key)
        on_damage(Damage(index.path, 0, kind, reason, 0, lost, message_id), text)


def _db3_rows(
    db: sqlite3.Connection,
    index: _FileIndex,
    rows: list[Any],
    on_damage: Callable[[Damage, str], None] | None,
) -> Iterator[_Item]:
    """The messages of key rows ``(id, topic_id, timestamp, size)``, data fetched by size."""
    start = 0
    while start < len(rows):
        end, size = start + 1, rows[start][3] or 0
        while end < len(rows) and size + (rows[end][3] or 0) <= _LOOSE_SEGMENT_BYTES:
            size += rows[end][3] or 0
            end += 1
        group = rows[start:end]
        start = end
        marks = ", ".join("?" * len(group))
        try:
            data = dict(
                db.execute(
                    f"SELECT id, data FROM messages WHERE id IN ({marks})",  # noqa: S608 - marks
                    [row[0] for row in group],
                ).fetchall()
            )
        except sqlite3.DatabaseError:
            data = {}
        for message_id, topic_id, log_time, _size in group:
            blob = data.get(message_id)
            if not isinstance(blob, bytes):
                blob = _db3_row(db, index, message_id, topic_id, on_damage)
            if blob is not None and isinstance(log_time, int):
                yield _Item(log_time, message_id, 0, topic_id, blob)


def _db3_row(
    db: sqlite3.Connection,
    index: _FileIndex,
    message_id: int,
    topic_id: int,
    on_damage: Callable[[Damage, str], None] | None,
) -> bytes | None:
    """The data of one message row, or None (reported once) when it cannot be read."""
    try:
        row = db.execute("SELECT data FROM messages WHERE id = ?", (message_id,)).fetchone()
    except sqlite3.DatabaseError as err:
        problem = f"cannot be read ({err})"
    else:
        if row is not None and isinstance(row[0], bytes):
            return row[0]
        problem = "is gone" if row is None else f"holds {type(row[0]).__name__}, not a BLOB"
    topic = index.channels[topic_id].topic
    reason = f"the data of message id {message_id} on {topic!r} {problem}; skipped"
    text = f"{index.path}: {reason}"
    if on_damage is None:
        raise RecordingError(text)
    key = (message_id, _UNREADABLE_ROW)
    if key not in index.reported:
        index.reported.add(key)
        damage = Damage(index.path, 0, "record_skipped", reason, 0, 1, message_id)
        on_damage(damage, text)
    return None


# --------------------------------------------------------------------------- rosbag2


def _read_metadata(path: Path) -> dict[str, Any]:
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        msg = f"{path}: not valid YAML: {err}"
        raise RecordingError(msg) from err
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict):
        msg = f"{path}: expected a mapping 'rosbag2_bagfile_information', found {document!r:.80}"
        raise RecordingError(msg)
    return info


def _bag_files(
    folder: Path,
) -> tuple[list[Path], dict[str, Any] | None, list[str], list[Damage]]:
    """Files of a rosbag2 folder, its metadata (if any), warnings and the files it lacks."""
    metadata_path = folder / "metadata.yaml"
    if not metadata_path.exists():
        files = sorted(folder.glob("*.mcap"), key=_natural_key) or sorted(
            folder.glob("*.db3"), key=_natural_key
        )
        if not files:
            msg = f"{folder} holds neither metadata.yaml nor any .mcap or .db3 file"
            raise RecordingError(msg)
        return files, None, [], []
    info = _read_metadata(metadata_path)
    storage = str(info.get("storage_identifier", ""))
    listed = info.get("relative_file_paths") or []
    if not isinstance(listed, list):
        msg = f"{metadata_path}: relative_file_paths must be a list, found {listed!r:.80}"
        raise RecordingError(msg)
    relative = [str(p) for p in listed]
    if storage not in ("mcap", "sqlite3", ""):
        msg = (
            f"{metadata_path}: storage_identifier is {storage!r}; qrgraph reads 'mcap' and"
            " 'sqlite3'"
        )
        raise RecordingError(msg)
    mode = str(info.get("compression_mode") or "").lower()
    if mode not in ("", "none"):
        msg = (
            f"{metadata_path}: the bag uses rosbag2 {mode} compression"
            f" ({info.get('compression_format')}); qrgraph reads uncompressed bags (MCAP's own"
            " chunk compression is fine). Convert it with `ros2 bag convert` and"
            " `compression_mode: none` in the output options"
        )
        raise RecordingError(msg)
    if not relative:
        pattern = "*.db3" if storage == "sqlite3" else "*.mcap"
        warning = f"{metadata_path} lists no relative_file_paths; using every {pattern} file"
        return sorted(folder.glob(pattern), key=_natural_key), info, [warning], []
    files, missing = _listed_files(folder, relative, metadata_path)
    return files, info, [], missing


def _listed_files(
    folder: Path, relative: list[str], metadata_path: Path
) -> tuple[list[Path], list[Damage]]:
    """The listed files that exist, and the missing ones as damage (all missing raises)."""
    resolved = {name: _resolve_bag_file(folder, name) for name in relative}
    files = [path for path in resolved.values() if path is not None]
    missing = [name for name, path in resolved.items() if path is None]
    if not missing:
        return files, []
    present = sorted(p.name for p in folder.iterdir())
    if not files:
        msg = (
            f"{metadata_path} lists {missing[0]!r}, which is not in {folder}; files present:"
            f" {present}"
        )
        raise RecordingError(msg)
    return files, [
        Damage(
            folder / name,
            0,
            "file_missing",
            f"{metadata_path} lists {name!r}, which is not in {folder}; reading the other"
            f" {len(files)} files (files present: {present})",
        )
        for name in missing
    ]


def _resolve_bag_file(folder: Path, name: str) -> Path | None:
    for candidate in (folder / name, folder.parent / name):
        if candidate.is_file():
            return candidate
    return None


def _metadata_warnings(
    metadata_path: Path, info: dict[str, Any], topics: dict[str, TopicInfo]
) -> list[str]:
    warnings: list[str] = []
    total = sum(t.message_count for t in topics.values())
    stated = info.get("message_count")
    if isinstance(stated, int) and stated != total:
        warnings.append(f"{metadata_path} says {stated} messages; the files hold {total}")
    for entry in info.get("topics_with_message_count") or []:
        meta = entry.get("topic_metadata") if isinstance(entry, dict) else None
        if not isinstance(meta, dict):
            continue
        name, count = meta.get("name"), entry.get("message_count")
        found = topics[name].message_count if name in topics else 0
        if isinstance(count, int) and count != found:
            warnings.append(
                f"{metadata_path} says {count} messages on {name!r}; the files hold {found}"
            )
    return warnings


# --------------------------------------------------------------------------- the recording


class Recording:
    """An opened recording; use :func:`open_recording`.

    ``topics`` maps topic name to :class:`TopicInfo`; ``warnings`` collects what was found
    wrong with the files (truncation, undecodable topics) and grows while messages are read.
    :attr:`damage` counts what could not be read, and grows likewise. ``strict`` recordings
    raise :class:`RecordingError` at a damaged chunk or message instead of skipping it.
    """

    def __init__(
        self,
        path: Path,
        indexes: list[_FileIndex],
        warnings: list[str],
        damage: Iterable[Damage] = (),
        *,
        strict: bool = False,
    ) -> None:
        self.path = path
        self.files: tuple[Path, ...] = tuple(index.path for index in indexes)
        self.warnings: list[str] = warnings
        self.strict = strict
        self._damage: list[Damage] = list(damage)
        self._undecodable_warned: dict[tuple[int, str], int] = {}
        self._more_undecodable: dict[tuple[int, str], list[int]] = {}
        self._indexes = indexes
        self._decoders: dict[tuple[str, str, bytes], Callable[[bytes], Any]] = {}
        self._undecodable: dict[tuple[int, int], str] = {}
        self.topics: dict[str, TopicInfo] = {}
        self._msg_types: dict[tuple[int, int], str] = {}
        for file_number, index in enumerate(indexes):
            self.warnings.extend(index.warnings)
            self._damage.extend(index.damage)
            for channel_id, channel in index.channels.items():
                self._add_channel(file_number, index, channel_id, channel)

    def _add_channel(
        self, file_number: int, index: _FileIndex, channel_id: int, channel: Channel
    ) -> None:
        schema = index.schemas.get(channel.schema_id)
        msg_type = ros_type_name(schema.name) if schema is not None else ""
        self._msg_types[file_number, channel_id] = msg_type
        count = index.counts.get(channel_id, 0)
        reason = index.undecodable.get(channel_id) or _undecodable_reason(channel, schema)
        if reason is not None:
            self._undecodable[file_number, channel_id] = reason
            if count:
                self.warnings.append(
                    f"{index.path}: {count} messages on {channel.topic!r} are skipped: {reason}"
                )
        first, last = index.first_ns.get(channel_id), index.last_ns.get(channel_id)
        old = self.topics.get(channel.topic)
        if old is None:
            self.topics[channel.topic] = TopicInfo(channel.topic, msg_type, count, first, last)
            return
        if old.msg_type != msg_type:
            self.warnings.append(
                f"{index.path}: topic {channel.topic!r} has type {msg_type!r} here and"
                f" {old.msg_type!r} elsewhere"
            )
        firsts = [t for t in (old.first_ns, first) if t is not None]
        lasts = [t for t in (old.last_ns, last) if t is not None]
        self.topics[channel.topic] = old._replace(
            message_count=old.message_count + count,
            first_ns=min(firsts) if firsts else None,
            last_ns=max(lasts) if lasts else None,
        )

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, files={len(self.files)}, topics={len(self.topics)})"

    @property
    def damage(self) -> DamageReport:
        """What could not be read so far: found when opening, and while reading messages."""
        more = [
            self._indexes[file_number].damage_at(
                offset,
                "message_skipped",
                f"{count} more messages on {topic!r} cannot be decoded (the first in"
                f" {self._indexes[file_number].where(offset)})",
                size,
                count,
            )
            for (file_number, topic), (offset, count, size) in self._more_undecodable.items()
        ]
        return DamageReport.of([*self._damage, *more])

    def _on_damage(self, damage: Damage, warning: str) -> None:
        self._damage.append(damage)
        self.warnings.append(warning)

    @property
    def start_ns(self) -> int | None:
        """Log time of the first message (None when there is none)."""
        times = [t.first_ns for t in self.topics.values() if t.first_ns is not None]
        return min(times) if times else None

    @property
    def end_ns(self) -> int | None:
        """Log time of the last message (None when there is none)."""
        times = [t.last_ns for t in self.topics.values() if t.last_ns is not None]
        return max(times) if times else None

    @property
    def duration_ns(self) -> int:
        """``end_ns - start_ns``, 0 when the recording has no messages."""
        start, end = self.start_ns, self.end_ns
        return 0 if start is None or end is None else end - start

    @property
    def message_count(self) -> int:
        """Number of messages in all files."""
        return sum(t.message_count for t in self.topics.values())

    def topics_of_type(self, *msg_types: str) -> list[str]:
        """Names of the topics whose type is one of ``msg_types`` (``pkg/msg/Type``), sorted."""
        return sorted(name for name, t in self.topics.items() if t.msg_type in msg_types)

    def _check_topics(self, topics: Iterable[str] | str | None) -> set[str] | None:
        if topics is None:
            return None
        wanted = {topics} if isinstance(topics, str) else set(topics)
        missing = sorted(wanted - set(self.topics))
        if missing:
            msg = (
                f"topic {missing[0]!r} is not in {self.path}; topics present: {sorted(self.topics)}"
            )
            raise RecordingError(msg)
        return wanted

    def _merged(
        self, wanted: set[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[tuple[int, _Item]]:
        def tagged(file_number: int, index: _FileIndex) -> Iterator[tuple[int, _Item]]:
            ids = None
            if wanted is not None:
                ids = frozenset(i for i, c in index.channels.items() if c.topic in wanted)
                if not ids:
                    return
            on_damage = None if self.strict else self._on_damage
            for item in _iter_file(index, ids, start_ns, end_ns, on_damage):
                yield file_number, item

        streams = [tagged(n, index) for n, index in enumerate(self._indexes)]
        return heapq.merge(*streams, key=lambda pair: pair[1].log_time_ns)

    def raw_messages(
        self,
        topics: Iterable[str] | str | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Generator[MessageBytes, None, None]:
        """Undecoded messages in log-time order, with log time in ``[start_ns, end_ns)``.

        Unlike :meth:`messages`, this yields messages of undecodable topics too.
        """
        wanted = self._check_topics(topics)
        for file_number, item in self._merged(wanted, start_ns, end_ns):
            channel = self._indexes[file_number].channels[item.channel_id]
            msg_type = self._msg_types[file_number, item.channel_id]
            yield MessageBytes(channel.topic, msg_type, item.log_time_ns, item.data)

    def messages(
        self,
        topics: Iterable[str] | str | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Generator[RawMessage, None, None]:
        """Decoded messages in log-time order across all files, log time in ``[start_ns, end_ns)``.

        Unknown topic names raise :class:`RecordingError`. Messages that cannot be decoded (no
        schema, not CDR) are skipped with a warning when reading everything, and raise when
        their topic was asked for by name.
        """
        wanted = self._check_topics(topics)
        for file_number, item in self._merged(wanted, start_ns, end_ns):
            key = (file_number, item.channel_id)
            channel = self._indexes[file_number].channels[item.channel_id]
            decoder = self._decoder(key, channel, explicit=wanted is not None)
            if decoder is None:
                continue
            msg_type = self._msg_types[key]
            try:
                message = decoder(item.data)
            except Exception as err:
                msg = (
                    f"{self.files[file_number]}: cannot decode the {msg_type} message on"
                    f" {channel.topic!r} logged at {item.log_time_ns} ns: {err!r}"
                )
                if self.strict:
                    raise RecordingError(msg) from err
                self._undecodable_message(file_number, channel.topic, item, msg)
                continue
            yield RawMessage(channel.topic, msg_type, item.log_time_ns, message)

    def _undecodable_message(self, file_number: int, topic: str, item: _Item, text: str) -> None:
        """Skip and count a message that does not decode; warn for the first few per topic."""
        index = self._indexes[file_number]
        key = (item.offset, item.position)
        if key in index.reported:
            return
        index.reported.add(key)
        size = len(item.data) + 31  # the record header and the message header
        warned = self._undecodable_warned.get((file_number, topic), 0)
        self._undecodable_warned[file_number, topic] = warned + 1
        if warned < _WARNED_MESSAGES:
            self._damage.append(index.damage_at(item.offset, "message_skipped", text, size, 1))
            self.warnings.append(f"{text}; skipped (in {index.where(item.offset)})")
            return
        if warned == _WARNED_MESSAGES:
            self.warnings.append(
                f"{index.path}: more messages on {topic!r} cannot be decoded; they are skipped"
                " and counted in the damage report"
            )
        more = self._more_undecodable.setdefault((file_number, topic), [item.offset, 0, 0])
        more[1] += 1
        more[2] += size

    def first_message(self, topic: str) -> RawMessage | None:
        """The first decoded message of ``topic`` (None when it has none), read lazily."""
        messages = self.messages([topic])
        try:
            return next(messages, None)
        finally:
            messages.close()

    def _decoder(
        self, key: tuple[int, int], channel: Channel, *, explicit: bool
    ) -> Callable[[bytes], Any] | None:
        index = self._indexes[key[0]]
        reason = self._undecodable.get(key)
        schema = index.schemas.get(channel.schema_id)
        if reason is None and schema is not None:
            content = (schema.name, schema.encoding, schema.data)
            decoder = self._decoders.get(content)
            if decoder is not None:
                return decoder
            try:
                # mcap_ros2 prints parse errors before raising them; the error is reported.
                with (
                    contextlib.redirect_stdout(io.StringIO()),
                    contextlib.redirect_stderr(io.StringIO()),
                ):
                    decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
            except Exception as err:  # noqa: BLE001 - any parser failure is reported
                reason = f"its schema {schema.name!r} cannot be parsed: {err!r}"
            else:
                if decoder is not None:
                    self._decoders[content] = decoder
                    return decoder
                reason = f"no decoder for schema {schema.name!r}"
            self._undecodable[key] = reason
            self.warnings.append(
                f"{index.path}: messages on {channel.topic!r} are skipped: {reason}"
            )
        if explicit:
            msg = f"{index.path}: cannot decode topic {channel.topic!r}: {reason}"
            raise RecordingError(msg)
        return None


def _undecodable_reason(channel: Channel, schema: Schema | None) -> str | None:
    if channel.schema_id == 0 or schema is None:
        return "the channel has no schema"
    if channel.message_encoding != "cdr":
        return f"message encoding is {channel.message_encoding!r}, expected 'cdr'"
    if schema.encoding != "ros2msg":
        return f"schema encoding is {schema.encoding!r}, expected 'ros2msg'"
    return None


def open_recording(path: Path, *, strict: bool = False) -> Recording:
    """Open an MCAP file, a rosbag2 ``.db3`` file or a rosbag2 folder (with or without metadata).

    A rosbag2 folder's storage is MCAP or sqlite3; a folder without ``metadata.yaml`` is read
    as its ``.mcap`` files, else its ``.db3`` files. A missing path raises
    :class:`FileNotFoundError`. Damage is skipped and counted in :attr:`Recording.damage` (see
    the module docstring); a split file of a rosbag2 folder that is missing or neither MCAP nor
    a rosbag2 sqlite3 database is left out, unless no file is left. With ``strict``, a damaged
    chunk, row or message raises :class:`RecordingError` when it is read.
    """
    path = Path(path)
    if not path.exists():
        msg = f"recording {path} does not exist"
        raise FileNotFoundError(msg)
    if path.is_file() and path.name == "metadata.yaml":
        path = path.parent
    info: dict[str, Any] | None = None
    warnings: list[str] = []
    damage: list[Damage] = []
    if path.is_dir():
        files, info, warnings, damage = _bag_files(path)
    else:
        files = [path]
    warnings.extend(d.reason for d in damage)
    indexes: list[_FileIndex] = []
    for file in files:
        try:
            indexes.append(_index_file(file))
        except _UnreadableFileError as err:
            if len(files) == 1:
                raise
            size = file.stat().st_size
            text = f"{err}; the split file was left out"
            damage.append(Damage(file, 0, "file_unreadable", text, size))
            warnings.append(text)
    if not indexes:
        msg = (
            f"none of the files of {path} is an MCAP file or a rosbag2 sqlite3 database:"
            f" {[f.name for f in files]}"
        )
        raise RecordingError(msg)
    recording = Recording(path, indexes, warnings, damage, strict=strict)
    if info is not None:
        recording.warnings.extend(
            _metadata_warnings(path / "metadata.yaml", info, recording.topics)
        )
    return recording
