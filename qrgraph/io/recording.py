"""Read ROS 2 recordings: one MCAP file, or a rosbag2 folder of MCAP files.

:func:`open_recording` indexes the files once and :meth:`Recording.messages` then streams
messages in log-time order across split files, decoding them with ``mcap_ros2``. Nothing is
held in memory beyond the chunks that overlap in time.

Each file is indexed from its summary section (statistics, chunk and message indexes) when it
has one. A file without a usable summary (a recorder that crashed, a writer that wrote none) is
scanned record by record instead; a truncated tail ends the scan with a warning that names the
byte offset, and every complete message before it is kept, including those in the readable
part of a cut-off chunk.

The framing of MCAP records is read here rather than through ``mcap.reader``: its non-seeking
reader cannot report byte offsets or survive a cut-off record, and for files without chunk
indexes its log-time ordering loads every message into memory. Records themselves are parsed
with ``mcap.records``.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import re
import struct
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

if TYPE_CHECKING:
    from collections.abc import Callable, Generator, Iterable, Iterator

    from mcap.summary import Summary

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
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


class _Item(NamedTuple):
    log_time_ns: int
    offset: int
    position: int
    channel_id: int
    data: bytes


@dataclass(slots=True)
class _FileIndex:
    path: Path
    size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    segments: list[_Segment] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    first_ns: dict[int, int] = field(default_factory=dict)
    last_ns: dict[int, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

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


def _chunk_payload(body: memoryview) -> tuple[int, int, bytes, bool]:
    """``(start_ns, end_ns, records, complete)`` of a Chunk record body, maybe cut off."""
    start_ns, end_ns, uncompressed_size, crc, name_length = struct.unpack_from("<QQQII", body, 0)
    pos = 32 + name_length
    compression = bytes(body[32:pos]).decode()
    (records_length,) = struct.unpack_from("<Q", body, pos)
    data = bytes(body[pos + 8 : pos + 8 + records_length])
    complete = len(data) == records_length
    if compression == "":
        records = data
    elif compression == "zstd":
        # Streaming never trusts a (maybe damaged) size to allocate, and reads cut-off data.
        records = zstandard.ZstdDecompressor().decompressobj().decompress(data)
    elif compression == "lz4":
        records = lz4.frame.LZ4FrameDecompressor().decompress(data)
    else:
        msg = f"chunk compression {compression!r} is not supported (expected '', zstd or lz4)"
        raise ValueError(msg)
    if complete and len(records) != uncompressed_size:
        msg = f"chunk decompressed to {len(records)} bytes, its header says {uncompressed_size}"
        raise ValueError(msg)
    if complete and crc != 0 and zlib.crc32(records) != crc:
        msg = f"chunk CRC is {zlib.crc32(records):#010x}, its header says {crc:#010x}"
        raise ValueError(msg)
    return start_ns, end_ns, records, complete


def _read_magic(stream: IO[bytes], path: Path) -> None:
    magic = stream.read(8)
    if magic != MCAP_MAGIC:
        msg = f"{path} is not an MCAP file: it starts with {magic!r}, expected {MCAP_MAGIC!r}"
        raise RecordingError(msg)


# --------------------------------------------------------------------------- indexing


def _index_file(path: Path) -> _FileIndex:
    size = path.stat().st_size
    index = _FileIndex(path=path, size=size)
    with path.open("rb") as stream:
        _read_magic(stream, path)
        summary = _read_summary(stream, index)
        if summary is not None:
            try:
                if _index_from_summary(stream, summary, index):
                    return index
            except _CORRUPT as err:
                index.warnings.append(
                    f"{index.path}: its summary section is inconsistent ({err}); the file was"
                    " scanned"
                )
        index.schemas.clear()
        index.channels.clear()
        index.segments.clear()
        index.counts.clear()
        index.first_ns.clear()
        index.last_ns.clear()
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
    opcode, _length, summary_start = struct.unpack("<BQQ", stream.read(17))
    if opcode != Opcode.FOOTER or summary_start == 0:
        return None
    if summary_start >= index.size:
        index.warnings.append(
            f"{index.path}: its footer puts the summary at byte {summary_start}, past the end"
            " of the file; the file was scanned"
        )
        return None
    stream.seek(0)
    try:
        return SeekingReader(stream, record_size_limit=index.size).get_summary()
    except Exception as err:  # noqa: BLE001 - damaged bytes: any failure means "scan instead"
        index.warnings.append(
            f"{index.path}: its summary section is unreadable ({err}); the file was scanned"
        )
        return None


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
        end = chunk.chunk_start_offset + chunk.chunk_length
        if chunk.chunk_start_offset < 8 or end > index.size:
            msg = f"a chunk index points to bytes {chunk.chunk_start_offset} to {end}"
            raise ValueError(msg)
        index.segments.append(
            _Segment(
                start_ns=chunk.message_start_time,
                end_ns=chunk.message_end_time,
                offset=chunk.chunk_start_offset,
                length=chunk.chunk_length,
                is_chunk=True,
                channel_ids=frozenset(chunk.message_index_offsets),
            )
        )
        try:
            _read_message_indexes(stream, chunk.message_index_offsets, index)
        except _CORRUPT as err:
            index.warnings.append(
                f"{index.path}: message index of the chunk at byte {chunk.chunk_start_offset}"
                f" is unreadable ({err}); the file was scanned"
            )
            return False
    if stats is not None:
        stated = {k: v for k, v in stats.channel_message_counts.items() if v}
        indexed = {k: v for k, v in index.counts.items() if v}
        if stated != indexed:
            index.warnings.append(
                f"{index.path}: its statistics give message counts {stated} per channel id, its"
                f" message indexes {indexed}; the indexes are used"
            )
    return True


def _read_message_indexes(stream: IO[bytes], offsets: dict[int, int], index: _FileIndex) -> None:
    """Count messages and find first/last log time per channel from one chunk's indexes."""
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
        index.counts[channel_id] = index.counts.get(channel_id, 0) + int(times.size)
        lo, hi = int(times.min()), int(times.max())
        index.first_ns[channel_id] = min(index.first_ns.get(channel_id, lo), lo)
        index.last_ns[channel_id] = max(index.last_ns.get(channel_id, hi), hi)


class _Scanner:
    """Reads a file without a summary record by record, building its index."""

    def __init__(self, stream: IO[bytes], index: _FileIndex) -> None:
        self.stream = stream
        self.index = index
        self.loose: list[tuple[int, int, int, int]] = []  # (offset, end, channel, log_time)

    def scan(self) -> None:
        stream, index = self.stream, self.index
        stream.seek(8)
        pos = 8
        while True:
            header = stream.read(9)
            if len(header) < 9:
                self._truncated(
                    f"file ends after the record before byte {pos}"
                    if not header
                    else f"record header at byte {pos} is incomplete"
                )
                break
            opcode, length = struct.unpack("<BQ", header)
            if pos + 9 + length > index.size:
                what = f"record at byte {pos} is incomplete"
                if opcode == Opcode.CHUNK:
                    n = self._partial_chunk(pos, stream.read())
                    what = f"chunk at byte {pos} is incomplete ({n} messages read from it)"
                self._truncated(what)
                break
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self._check_end(pos)
                break
            body = stream.read(length)
            try:
                self._record(pos, opcode, memoryview(body))
            except _CORRUPT as err:
                index.warnings.append(
                    f"{index.path}: corrupt record (opcode {opcode:#04x}) at byte {pos}: {err};"
                    " reading stopped there"
                )
                break
            pos += 9 + length
        self._close_loose()

    def _check_end(self, pos: int) -> None:
        """Warn when the file ends without its footer although the data section is complete."""
        self.stream.seek(self.index.size - 8)
        if self.stream.read(8) != MCAP_MAGIC:
            total = sum(self.index.counts.values())
            self.index.warnings.append(
                f"{self.index.path}: truncated at byte {self.index.size}, after its data section"
                f" ended at byte {pos}; all {total} messages are complete"
            )

    def _truncated(self, what: str) -> None:
        total = sum(self.index.counts.values())
        self.index.warnings.append(
            f"{self.index.path}: truncated at byte {self.index.size} (no footer): the {what};"
            f" kept {total} complete messages"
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
            self._check_channel(channel_id, pos)
            self.index.add(channel_id, log_time)
            self.loose.append((pos, pos + 9 + len(body), channel_id, log_time))
            if len(self.loose) >= _LOOSE_SEGMENT_MESSAGES or (
                self.loose[-1][1] - self.loose[0][0] >= _LOOSE_SEGMENT_BYTES
            ):
                self._close_loose()
        elif opcode == Opcode.CHUNK:
            self._close_loose()
            self._chunk(pos, 9 + len(body), _chunk_payload(body)[2])

    def _check_channel(self, channel_id: int, pos: int) -> None:
        if channel_id not in self.index.channels:
            msg = f"message at byte {pos} refers to channel {channel_id}, which is not defined"
            raise ValueError(msg)

    def _chunk(self, pos: int, length: int, records: bytes) -> int:
        messages: list[tuple[int, int]] = []
        for _offset, opcode, body in _iter_records(records):
            self._record_in_chunk(opcode, body)
            if opcode == Opcode.MESSAGE:
                channel_id, log_time, _data = _message(body)
                self._check_channel(channel_id, pos)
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
            return self._chunk(pos, 9 + len(body), _chunk_payload(memoryview(body))[2])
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
) -> Iterator[tuple[int, int, int, bytes]]:
    """``(index, channel_id, log_time, data)`` of each message of one segment, in file order."""
    stream.seek(segment.offset)
    buffer = stream.read(segment.length)
    try:
        if segment.is_chunk:
            opcode, _length = struct.unpack_from("<BQ", buffer, 0)
            if opcode != Opcode.CHUNK:
                msg = f"expected a chunk record, found opcode {opcode:#04x}"
                raise ValueError(msg)
            records = _chunk_payload(memoryview(buffer)[9:])[2]
        else:
            records = buffer
        messages = [
            _message(body) for _, opcode, body in _iter_records(records) if opcode == Opcode.MESSAGE
        ]
    except _CORRUPT as err:
        msg = f"{path}: cannot read the records at byte {segment.offset}: {err}"
        raise RecordingError(msg) from err
    for i, (channel_id, log_time, data) in enumerate(messages):
        yield i, channel_id, log_time, data


def _iter_file(
    index: _FileIndex,
    channel_ids: frozenset[int] | None,
    start_ns: int | None,
    end_ns: int | None,
) -> Iterator[_Item]:
    """Messages of one file in log-time order, loading segments only as the merge reaches them."""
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
                for i, channel_id, log_time, data in _segment_messages(stream, index.path, segment):
                    if channel_id not in index.channels:
                        msg = (
                            f"{index.path}: a message in the records at byte {segment.offset}"
                            f" refers to channel {channel_id}, which is not defined"
                        )
                        raise RecordingError(msg)
                    if channel_ids is not None and channel_id not in channel_ids:
                        continue
                    if (start_ns is not None and log_time < start_ns) or (
                        end_ns is not None and log_time >= end_ns
                    ):
                        continue
                    heapq.heappush(heap, _Item(log_time, segment.offset, i, channel_id, data))
            if heap:
                yield heapq.heappop(heap)


# --------------------------------------------------------------------------- rosbag2


def _sqlite_error(path: Path, files: Iterable[str]) -> RecordingError:
    msg = (
        f"{path} is a rosbag2 bag with sqlite3 storage ({', '.join(files)}); qrgraph reads only"
        " MCAP storage. Convert it with `ros2 bag convert -i BAG -o out.yaml`, where out.yaml"
        " holds `output_bags: [{uri: BAG_mcap, storage_id: mcap}]`"
    )
    return RecordingError(msg)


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


def _bag_files(folder: Path) -> tuple[list[Path], dict[str, Any] | None, list[str]]:
    """Files of a rosbag2 folder, its metadata (if any) and warnings."""
    metadata_path = folder / "metadata.yaml"
    warnings: list[str] = []
    if not metadata_path.exists():
        files = sorted(folder.glob("*.mcap"), key=_natural_key)
        if not files:
            db3 = sorted(p.name for p in folder.glob("*.db3"))
            if db3:
                raise _sqlite_error(folder, db3)
            msg = f"{folder} holds neither metadata.yaml nor any .mcap file"
            raise RecordingError(msg)
        return files, None, warnings
    info = _read_metadata(metadata_path)
    storage = str(info.get("storage_identifier", ""))
    listed = info.get("relative_file_paths") or []
    if not isinstance(listed, list):
        msg = f"{metadata_path}: relative_file_paths must be a list, found {listed!r:.80}"
        raise RecordingError(msg)
    relative = [str(p) for p in listed]
    if storage == "sqlite3" or any(p.endswith(".db3") for p in relative):
        raise _sqlite_error(folder, relative or ["?"])
    if storage not in ("mcap", ""):
        msg = f"{metadata_path}: storage_identifier is {storage!r}; qrgraph reads only 'mcap'"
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
        warnings.append(f"{metadata_path} lists no relative_file_paths; using every *.mcap file")
        return sorted(folder.glob("*.mcap"), key=_natural_key), info, warnings
    files = [_resolve_bag_file(folder, name, metadata_path) for name in relative]
    return files, info, warnings


def _resolve_bag_file(folder: Path, name: str, metadata_path: Path) -> Path:
    for candidate in (folder / name, folder.parent / name):
        if candidate.is_file():
            return candidate
    present = sorted(p.name for p in folder.iterdir())
    msg = f"{metadata_path} lists {name!r}, which is not in {folder}; files present: {present}"
    raise RecordingError(msg)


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
    """

    def __init__(self, path: Path, indexes: list[_FileIndex], warnings: list[str]) -> None:
        self.path = path
        self.files: tuple[Path, ...] = tuple(index.path for index in indexes)
        self.warnings: list[str] = warnings
        self._indexes = indexes
        self._decoders: dict[tuple[str, str, bytes], Callable[[bytes], Any]] = {}
        self._undecodable: dict[tuple[int, int], str] = {}
        self.topics: dict[str, TopicInfo] = {}
        self._msg_types: dict[tuple[int, int], str] = {}
        for file_number, index in enumerate(indexes):
            self.warnings.extend(index.warnings)
            for channel_id, channel in index.channels.items():
                self._add_channel(file_number, index, channel_id, channel)

    def _add_channel(
        self, file_number: int, index: _FileIndex, channel_id: int, channel: Channel
    ) -> None:
        schema = index.schemas.get(channel.schema_id)
        msg_type = ros_type_name(schema.name) if schema is not None else ""
        self._msg_types[file_number, channel_id] = msg_type
        count = index.counts.get(channel_id, 0)
        reason = _undecodable_reason(channel, schema)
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
            for item in _iter_file(index, ids, start_ns, end_ns):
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
                raise RecordingError(msg) from err
            yield RawMessage(channel.topic, msg_type, item.log_time_ns, message)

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


def open_recording(path: Path) -> Recording:
    """Open an MCAP file or a rosbag2 folder (with or without ``metadata.yaml``).

    Only MCAP storage is read; an sqlite3 bag raises :class:`RecordingError` saying how to
    convert it. A missing path raises :class:`FileNotFoundError`.
    """
    path = Path(path)
    if not path.exists():
        msg = f"recording {path} does not exist"
        raise FileNotFoundError(msg)
    if path.is_file() and path.name == "metadata.yaml":
        path = path.parent
    info: dict[str, Any] | None = None
    warnings: list[str] = []
    if path.is_dir():
        files, info, warnings = _bag_files(path)
    elif path.suffix == ".db3":
        raise _sqlite_error(path, [path.name])
    else:
        files = [path]
    indexes = [_index_file(file) for file in files]
    recording = Recording(path, indexes, warnings)
    if info is not None:
        recording.warnings.extend(
            _metadata_warnings(path / "metadata.yaml", info, recording.topics)
        )
    return recording
