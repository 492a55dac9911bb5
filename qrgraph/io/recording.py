"""Read ROS 2 recordings: one MCAP file, one rosbag2 ``.db3`` file, or a rosbag2 folder of either.

:func:`open_recording` indexes the files once, each through the storage its first bytes name
(:mod:`qrgraph.io.storage_mcap`, :mod:`qrgraph.io.storage_sqlite3`; a folder's files come from
:mod:`qrgraph.io.bag_metadata`), and :meth:`Recording.messages` then streams messages in
log-time order across split files, decoding the CDR bytes of both storages with ``mcap_ros2``.

Damage is skipped and counted, never fatal while anything is left to read: a chunk whose CRC,
compression or records are wrong is skipped; a message that cannot be decoded is skipped; a
row of a ``.db3`` file that SQLite cannot read is skipped; a rosbag2 split file that is missing
or neither MCAP nor a rosbag2 sqlite3 database is left out. Each such place is a
:class:`~qrgraph.io.storage.Damage` in :attr:`Recording.damage` (a
:class:`~qrgraph.io.storage.DamageReport`, with counters) and a warning
:class:`~qrgraph.types.Finding` in :attr:`Recording.findings` (its kind names the damage:
``damaged_chunk``, ``truncated_file``, ``undecodable_message``, ...; see
:data:`~qrgraph.io.storage.DAMAGE_FINDINGS`). ``open_recording(path, strict=True)`` raises
:class:`RecordingError` at the first unreadable chunk, row or message instead. A chunk
compression other than '', zstd or lz4 is not damage: it raises :class:`RecordingError`
naming the file and the compression.
"""

from __future__ import annotations

import contextlib
import heapq
import io
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from mcap_ros2.decoder import DecoderFactory

from qrgraph.errors import RecordingError
from qrgraph.io.bag_metadata import bag_files, metadata_findings
from qrgraph.io.storage import (
    SQLITE_MAGIC,
    Damage,
    DamageReport,
    MessageBytes,
    RawMessage,
    TopicInfo,
    UnreadableFileError,
    damage_finding,
    not_a_recording,
    ros_type_name,
)
from qrgraph.io.storage_mcap import index_mcap
from qrgraph.io.storage_sqlite3 import index_db3
from qrgraph.types import format_stamp, warning

if TYPE_CHECKING:
    from collections.abc import Callable, Generator, Iterable, Iterator

    from mcap.records import Channel, Schema

    from qrgraph.io.storage import Item, Storage
    from qrgraph.types import Finding

_WARNED_MESSAGES: Final = 3
"""Undecodable messages warned about one by one per file and topic; the rest are counted."""


class Recording:
    """An opened recording; use :func:`open_recording`.

    ``topics`` maps topic name to :class:`TopicInfo`; ``findings`` collects what was found
    wrong with the files (truncation, undecodable topics), as warning
    :class:`~qrgraph.types.Finding`, and grows while messages are read.
    :attr:`damage` counts what could not be read, and grows likewise. ``strict`` recordings
    raise :class:`RecordingError` at a damaged chunk or message instead of skipping it.
    """

    def __init__(
        self,
        path: Path,
        indexes: list[Storage],
        findings: list[Finding],
        damage: Iterable[Damage] = (),
        *,
        strict: bool = False,
    ) -> None:
        self.path = path
        self.files: tuple[Path, ...] = tuple(index.path for index in indexes)
        self.findings: list[Finding] = findings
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
            self.findings.extend(index.findings)
            self._damage.extend(index.damage)
            for channel_id, channel in index.channels.items():
                self._add_channel(file_number, index, channel_id, channel)

    def _add_channel(
        self, file_number: int, index: Storage, channel_id: int, channel: Channel
    ) -> None:
        schema = index.schemas.get(channel.schema_id)
        msg_type = ros_type_name(schema.name) if schema is not None else ""
        self._msg_types[file_number, channel_id] = msg_type
        count = index.counts.get(channel_id, 0)
        reason = index.undecodable.get(channel_id) or _undecodable_reason(channel, schema)
        if reason is not None:
            self._undecodable[file_number, channel_id] = reason
            if count:
                self.findings.append(
                    warning(
                        "undecodable_topic",
                        f"{index.path}: {count} messages on {channel.topic!r} are skipped:"
                        f" {reason}",
                        channel.topic,
                        file=str(index.path),
                        messages=count,
                    )
                )
        first, last = index.first_ns.get(channel_id), index.last_ns.get(channel_id)
        old = self.topics.get(channel.topic)
        if old is None:
            self.topics[channel.topic] = TopicInfo(channel.topic, msg_type, count, first, last)
            return
        if old.msg_type != msg_type:
            self.findings.append(
                warning(
                    "topic_type_mismatch",
                    f"{index.path}: topic {channel.topic!r} has type {msg_type!r} here and"
                    f" {old.msg_type!r} elsewhere",
                    channel.topic,
                    file=str(index.path),
                    msg_type=msg_type,
                    other_type=old.msg_type,
                )
            )
        firsts = [t for t in (old.first_ns, first) if t is not None]
        lasts = [t for t in (old.last_ns, last) if t is not None]
        self.topics[channel.topic] = old._replace(
            message_count=old.message_count + count,
            first_ns=min(firsts) if firsts else None,
            last_ns=max(lasts) if lasts else None,
        )

    @property
    def storages(self) -> tuple[Storage, ...]:
        """The indexed files, in the order of :attr:`files` (how each divides, to plan reads)."""
        return tuple(self._indexes)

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

    def _on_damage(self, damage: Damage, finding: Finding) -> None:
        self._damage.append(damage)
        self.findings.append(finding)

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
    ) -> Iterator[tuple[int, Item]]:
        def tagged(file_number: int, index: Storage) -> Iterator[tuple[int, Item]]:
            ids = None
            if wanted is not None:
                ids = frozenset(i for i, c in index.channels.items() if c.topic in wanted)
                if not ids:
                    return
            on_damage = None if self.strict else self._on_damage
            for item in index.messages(ids, start_ns, end_ns, on_damage):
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
                    f" {channel.topic!r} logged at {format_stamp(item.log_time_ns, None)}: {err!r}"
                )
                if self.strict:
                    raise RecordingError(msg) from err
                self._undecodable_message(file_number, channel.topic, item, msg)
                continue
            yield RawMessage(channel.topic, msg_type, item.log_time_ns, message)

    def _undecodable_message(self, file_number: int, topic: str, item: Item, text: str) -> None:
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
            damage = index.damage_at(item.offset, "message_skipped", text, size, 1)
            self._damage.append(damage)
            message = f"{text}; skipped (in {index.where(item.offset)})"
            found = damage_finding(damage, message, "undecodable_message", topic)
            self.findings.append(
                replace(found, data={**found.data, "log_time_ns": item.log_time_ns})
            )
            return
        if warned == _WARNED_MESSAGES:
            self.findings.append(
                warning(
                    "more_undecodable_messages",
                    f"{index.path}: more messages on {topic!r} cannot be decoded; they are"
                    " skipped and counted in the damage report",
                    topic,
                    file=str(index.path),
                    warned=_WARNED_MESSAGES,
                )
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
            self.findings.append(
                warning(
                    "undecodable_topic",
                    f"{index.path}: messages on {channel.topic!r} are skipped: {reason}",
                    channel.topic,
                    file=str(index.path),
                    messages=index.counts.get(channel.id, 0),
                )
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


def _open_file(path: Path) -> Storage:
    """Index one file with the storage its first bytes name (a ``.db3`` file must be SQLite)."""
    with path.open("rb") as stream:
        head = stream.read(len(SQLITE_MAGIC))
    if head == SQLITE_MAGIC:
        return index_db3(path)
    if path.suffix == ".db3":
        msg = not_a_recording(path, "an SQLite database", head, SQLITE_MAGIC)
        raise UnreadableFileError(msg)
    return index_mcap(path)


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
    findings: list[Finding] = []
    damage: list[Damage] = []
    if path.is_dir():
        files, info, findings, damage = bag_files(path)
    else:
        files = [path]
    findings.extend(damage_finding(d, d.reason) for d in damage)
    indexes: list[Storage] = []
    for file in files:
        try:
            indexes.append(_open_file(file))
        except UnreadableFileError as err:
            if len(files) == 1:
                raise
            size = file.stat().st_size
            text = f"{err}; the split file was left out"
            left_out = Damage(file, 0, "file_unreadable", text, size)
            damage.append(left_out)
            findings.append(damage_finding(left_out, text))
    if not indexes:
        msg = (
            f"none of the files of {path} is an MCAP file or a rosbag2 sqlite3 database:"
            f" {[f.name for f in files]}"
        )
        raise RecordingError(msg)
    recording = Recording(path, indexes, findings, damage, strict=strict)
    if info is not None:
        recording.findings.extend(metadata_findings(path / "metadata.yaml", info, recording.topics))
    return recording
