"""The damage-tolerant MCAP storage: index an MCAP file once, then read its messages lazily.

A file is indexed from its summary section (statistics, chunk and message indexes) when it has
a usable one, else scanned record by record (:mod:`qrgraph.io.mcap_scan`). The index divides
the file into segments (chunks, runs of loose records); messages are read in log-time order by
loading only the segments that overlap in time, where ``mcap.reader`` would load every message
of a file without chunk indexes into memory. A damaged segment is skipped and reported once.

"""

from __future__ import annotations

import heapq
import struct
import zlib
from dataclasses import dataclass, field
from typing import IO, TYPE_CHECKING, Final

import numpy as np
from mcap.opcode import Opcode
from mcap.reader import SeekingReader

from qrgraph.errors import RecordingError
from qrgraph.io.mcap_scan import (
    COMPRESSIONS,
    CORRUPT,
    Scanner,
    Segment,
    chunk_payload,
    iter_records,
    looks_damaged,
    message_record,
)
from qrgraph.io.storage import (
    MCAP_MAGIC,
    Damage,
    FileIndex,
    Item,
    UnreadableFileError,
    damage_finding,
    not_a_recording,
)
from qrgraph.types import warning

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from pathlib import Path

    from mcap.records import ChunkIndex
    from mcap.summary import Summary

    from qrgraph.types import Finding

_FOOTER_SIZE: Final = 1 + 8 + 8 + 8 + 4


@dataclass(slots=True)
class McapFile(FileIndex):
    """What indexing one MCAP file found: its segments, and the damage met reading them.

    ``bad_offsets`` are the offsets of the segments found damaged while reading (skipped from
    then on). ``scanned`` says the file was scanned record by record, which reported the
    messages of undefined channels already.
    """

    segments: list[Segment] = field(default_factory=list)
    bad_offsets: set[int] = field(default_factory=set)
    scanned: bool = False

    def messages(
        self,
        channel_ids: frozenset[int] | None,
        start_ns: int | None,
        end_ns: int | None,
        on_damage: Callable[[Damage, Finding], None] | None = None,
    ) -> Iterator[Item]:
        """Messages in log-time order; see :func:`_iter_file`."""
        return _iter_file(self, channel_ids, start_ns, end_ns, on_damage)


def index_mcap(path: Path) -> McapFile:
    """Index an MCAP file; a file that is not MCAP raises :class:`UnreadableFileError`."""
    size = path.stat().st_size
    index = McapFile(path=path, size=size)
    with path.open("rb") as stream:
        _read_magic(stream, index)
        summary = _read_summary(stream, index)
        if summary is not None:
            try:
                if _index_from_summary(stream, summary, index):
                    return index
            except CORRUPT as err:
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
        Scanner(stream, index).scan()
    return index


def _read_magic(stream: IO[bytes], index: McapFile) -> None:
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
    raise UnreadableFileError(not_a_recording(path, "an MCAP file", magic, MCAP_MAGIC))


def _read_summary(stream: IO[bytes], index: McapFile) -> Summary | None:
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
    stream: IO[bytes], index: McapFile, summary_start: int, summary_crc: int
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


def _check_chunk_index(stream: IO[bytes], chunk: ChunkIndex, index: McapFile) -> None:
    """Raise ValueError unless a chunk index points to a whole chunk.

    A compression qrgraph cannot read raises :class:`RecordingError`.
    """
    if chunk.compression not in COMPRESSIONS:
        if looks_damaged(chunk.compression):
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


def _index_from_summary(stream: IO[bytes], summary: Summary, index: McapFile) -> bool:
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
        except CORRUPT as err:
            index.damaged(
                chunk.chunk_start_offset,
                "summary_unusable",
                f"message index of the chunk at byte {chunk.chunk_start_offset} is unreadable"
                f" ({err}); the file was scanned",
            )
            return False
        index.segments.append(
            Segment(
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
            index.findings.append(
                warning(
                    "statistics_mismatch",
                    f"{index.path}: its statistics give message counts {stated} per channel id,"
                    f" its message indexes {indexed}; the indexes are used",
                    str(index.path),
                    stated={str(k): v for k, v in stated.items()},
                    indexed={str(k): v for k, v in indexed.items()},
                )
            )
    return True


def _read_message_indexes(stream: IO[bytes], offsets: dict[int, int], index: McapFile) -> int:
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


def _segment_messages(
    stream: IO[bytes], path: Path, segment: Segment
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
            records = chunk_payload(memoryview(buffer)[9:], cut_off=segment.cut_off)[2]
        else:
            records = buffer
        return [
            message_record(body)
            for _, opcode, body in iter_records(records)
            if opcode == Opcode.MESSAGE
        ]
    except CORRUPT as err:
        msg = f"{path}: cannot read the records at byte {segment.offset}: {err}"
        raise RecordingError(msg) from err


def _read_segment(
    stream: IO[bytes],
    index: McapFile,
    segment: Segment,
    on_damage: Callable[[Damage, Finding], None] | None,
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
        on_damage(damage, damage_finding(damage, f"{err}; {segment.length} bytes skipped{known}"))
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
        on_damage(damage, damage_finding(damage, f"{text}; they were skipped"))
    return [m for m in messages if m[0] in index.channels]


def _iter_file(
    index: McapFile,
    channel_ids: frozenset[int] | None,
    start_ns: int | None,
    end_ns: int | None,
    on_damage: Callable[[Damage, Finding], None] | None = None,
) -> Iterator[Item]:
    """Messages of one file in log-time order, loading segments only as the merge reaches them.

    A damaged segment is skipped and passed to ``on_damage`` (once per segment); with
    ``on_damage`` None it raises :class:`RecordingError`.
    """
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
    heap: list[Item] = []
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
                    heapq.heappush(heap, Item(log_time, segment.offset, i, channel_id, data))
            if heap:
                yield heapq.heappop(heap)
