"""Frame MCAP records, and scan an MCAP file record by record when its summary cannot be used.

The framing is read here rather than through ``mcap.reader``: its non-seeking reader cannot
report byte offsets or survive a cut-off record. A file without a usable summary (a recorder
that crashed, a writer that wrote none) is scanned into its index instead; a truncated tail ends
the scan with a warning that names the byte offset, and every complete message before it is
kept, including those in the readable part of a cut-off chunk. Records themselves are parsed
with ``mcap.records``.
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import IO, TYPE_CHECKING, Final, NamedTuple

import lz4.frame  # type: ignore[import-untyped]
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Schema

from qrgraph.errors import RecordingError
from qrgraph.io.storage import MCAP_MAGIC, SEGMENT_BYTES

if TYPE_CHECKING:
    from collections.abc import Iterator

    from qrgraph.io.storage_mcap import McapFile

_LOOSE_SEGMENT_MESSAGES: Final = 1024
CORRUPT: Final = (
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
COMPRESSIONS: Final = ("", "zstd", "lz4")
_KNOWN_OPCODES: Final = frozenset(int(op) for op in Opcode)


class UnknownCompressionError(ValueError):
    """A chunk compression qrgraph cannot read (not damage unless the file says otherwise)."""

    def __init__(self, compression: str) -> None:
        super().__init__(
            f"chunk compression {compression!r} is not supported (expected '', zstd or lz4)"
        )
        self.compression = compression


class Segment(NamedTuple):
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


def iter_records(buffer: bytes) -> Iterator[tuple[int, int, memoryview]]:
    """``(offset, opcode, body)`` of each complete record in ``buffer``; a cut-off tail ends it."""
    view = memoryview(buffer)
    pos = 0
    while pos + 9 <= len(view):
        opcode, length = struct.unpack_from("<BQ", view, pos)
        if pos + 9 + length > len(view):
            return
        yield pos, opcode, view[pos + 9 : pos + 9 + length]
        pos += 9 + length


def message_record(body: memoryview) -> tuple[int, int, bytes]:
    """``(channel_id, log_time, data)`` of a Message record body."""
    if len(body) < 22:
        msg = f"message record of {len(body)} bytes is shorter than its 22-byte header"
        raise ValueError(msg)
    channel_id, _sequence, log_time, _publish = struct.unpack_from("<HIQQ", body, 0)
    return channel_id, log_time, bytes(body[22:])


def _stream(body: memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(bytes(body)))


def chunk_payload(body: memoryview, *, cut_off: bool = False) -> tuple[int, int, bytes, bool]:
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
    elif looks_damaged(compression):
        msg = f"chunk compression {compression!r} is a damaged name"
        raise ValueError(msg)
    else:
        raise UnknownCompressionError(compression)
    if complete and len(records) != uncompressed_size:
        msg = f"chunk decompressed to {len(records)} bytes, its header says {uncompressed_size}"
        raise ValueError(msg)
    if complete and crc != 0 and zlib.crc32(records) != crc:
        msg = f"chunk CRC is {zlib.crc32(records):#010x}, its header says {crc:#010x}"
        raise ValueError(msg)
    return start_ns, end_ns, records, complete


def looks_damaged(compression: str) -> bool:
    """Whether a compression name is a known one with one character changed, or not text."""
    if not compression.isprintable() or not compression.isascii():
        return True
    return any(
        len(compression) == len(known)
        and sum(a != b for a, b in zip(compression, known, strict=True)) == 1
        for known in COMPRESSIONS
    )


class Scanner:
    """Reads a file without a summary record by record, building its index.

    Damaged records whose length still frames them (a chunk with a wrong CRC or compressed
    data, an unreadable schema or channel) are skipped and counted; a record whose length runs
    past the end of the file ends the scan.
    """

    def __init__(self, stream: IO[bytes], index: McapFile) -> None:
        self.stream = stream
        self.index = index
        self.loose: list[tuple[int, int, int, int]] = []  # (offset, end, channel, log_time)
        self.known_compression = False
        self.undefined: dict[int, list[int]] = {}  # channel id -> [first offset, count, bytes]

    def scan(self) -> None:
        """Scan the file from its magic to its data end, or as far as it can be framed."""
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
            except UnknownCompressionError as err:
                if not self.known_compression:
                    msg = (
                        f"{index.path}: the chunk at byte {pos} uses compression"
                        f" {err.compression!r}, which qrgraph cannot read (expected '', 'zstd'"
                        " or 'lz4')"
                    )
                    raise RecordingError(msg) from err
                self._skipped(pos, opcode, length, err)
            except CORRUPT as err:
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
            channel_id, log_time, _data = message_record(body)
            if self._undefined(channel_id, pos, 9 + len(body)):
                return
            self.index.add(channel_id, log_time)
            self.loose.append((pos, pos + 9 + len(body), channel_id, log_time))
            if len(self.loose) >= _LOOSE_SEGMENT_MESSAGES or (
                self.loose[-1][1] - self.loose[0][0] >= SEGMENT_BYTES
            ):
                self._close_loose()
        elif opcode == Opcode.CHUNK:
            self._close_loose()
            records = chunk_payload(body)[2]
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
        parsed = list(iter_records(records))
        for _offset, opcode, body in parsed:
            self._record_in_chunk(opcode, body)
        for _offset, opcode, body in parsed:
            if opcode == Opcode.MESSAGE:
                channel_id, log_time, _data = message_record(body)
                if not self._undefined(channel_id, pos, 9 + len(body)):
                    messages.append((channel_id, log_time))
        if not messages:
            return 0
        for channel_id, log_time in messages:
            self.index.add(channel_id, log_time)
        times = [log_time for _channel, log_time in messages]
        self.index.segments.append(
            Segment(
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
            records = chunk_payload(memoryview(body), cut_off=True)[2]
        except UnknownCompressionError as err:
            if self.known_compression:
                return 0
            msg = (
                f"{self.index.path}: the chunk at byte {pos} uses compression"
                f" {err.compression!r}, which qrgraph cannot read (expected '', 'zstd' or 'lz4')"
            )
            raise RecordingError(msg) from err
        except CORRUPT:
            return 0
        try:
            return self._chunk(pos, 9 + len(body), records, cut_off=True)
        except CORRUPT:
            return 0

    def _close_loose(self) -> None:
        if not self.loose:
            return
        times = [item[3] for item in self.loose]
        self.index.segments.append(
            Segment(
                start_ns=min(times),
                end_ns=max(times),
                offset=self.loose[0][0],
                length=self.loose[-1][1] - self.loose[0][0],
                is_chunk=False,
                channel_ids=frozenset(item[2] for item in self.loose),
            )
        )
        self.loose = []
