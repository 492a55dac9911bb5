"""What every storage of a recording shares: records, damage and the :class:`Storage` protocol.

A recording is read file by file, each through a storage: :mod:`qrgraph.io.storage_mcap` for
MCAP files, :mod:`qrgraph.io.storage_sqlite3` for rosbag2 ``.db3`` files. Both describe their
topics with ``mcap.records`` channels and schemas, count what they find in a :class:`FileIndex`,
report damage as :class:`Damage` (and its warning :class:`~qrgraph.types.Finding`, see
:func:`damage_finding`) and yield messages as :class:`Item`, so that
:class:`~qrgraph.io.recording.Recording` merges and decodes them the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, NamedTuple, Protocol

from qrgraph.errors import RecordingError
from qrgraph.types import warning

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator
    from pathlib import Path

    from mcap.records import Channel, Schema

    from qrgraph.types import Finding

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
SQLITE_MAGIC: Final = b"SQLite format 3\x00"
SEGMENT_BYTES: Final = 8 << 20
"""Message bytes read at a time: a run of loose MCAP records, or the data of ``.db3`` rows."""
_MAX_DAMAGE_ITEMS: Final = 200
"""Damage places listed per recording; the counters of :class:`DamageReport` stay exact."""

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

DAMAGE_FINDINGS: Final = {
    "truncated": "truncated_file",
    "framing_lost": "framing_lost",
    "chunk_skipped": "damaged_chunk",
    "record_skipped": "damaged_record",
    "message_skipped": "undefined_channel_messages",
    "summary_unusable": "damaged_summary",
    "file_missing": "missing_split_file",
    "file_unreadable": "unreadable_split_file",
}
"""The :class:`~qrgraph.types.Finding` kind of each :data:`DAMAGE_KINDS` kind.

A ``message_skipped`` place is one of ``undefined_channel_messages`` unless its finding says
otherwise (``undecodable_message``, from :class:`~qrgraph.io.recording.Recording`).
"""


class UnreadableFileError(RecordingError):
    """A file that is neither MCAP nor a rosbag2 sqlite3 database."""


def not_a_recording(path: Path, what: str, head: bytes, magic: bytes) -> str:
    """The message for a file that is not ``what``: empty, or without ``magic`` at its start.

    It never quotes the file's own bytes: the file may be anything, even a secret one.
    """
    if not head:
        return f"{path} is not {what}: it is empty"
    return f"{path} is not {what}: it does not start with its magic bytes {magic!r}"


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


def damage_finding(
    damage: Damage, message: str, kind: str | None = None, subject: str | None = None
) -> Finding:
    """The warning of a damaged place: ``message`` for a person, the place in its data.

    ``kind`` defaults to the :data:`DAMAGE_FINDINGS` kind of the damage and ``subject`` to its
    file; ``data`` holds the damage kind, the byte offset, the bytes unreadable, and the
    messages lost and the ``.db3`` message id when known (and the file, when ``subject`` is
    another).
    """
    data: dict[str, object] = {
        "damage": damage.kind,
        "offset": damage.offset,
        "bytes_unreadable": damage.bytes_unreadable,
    }
    if subject is not None:
        data["file"] = str(damage.file)
    if damage.messages_lost is not None:
        data["messages_lost"] = damage.messages_lost
    if damage.message_id is not None:
        data["message_id"] = damage.message_id
    return warning(
        kind or DAMAGE_FINDINGS[damage.kind],
        message,
        str(damage.file) if subject is None else subject,
        **data,
    )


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


class Item(NamedTuple):
    """One message read: ``offset`` is its segment's byte offset, or its id in a ``.db3`` file."""

    log_time_ns: int
    offset: int
    position: int
    channel_id: int
    data: bytes


@dataclass(slots=True)
class FileIndex:
    """What indexing one file found, in the terms every storage shares.

    Channels are keyed by id (an MCAP channel id, a ``.db3`` topic id). ``undecodable`` gives
    the channels known to be undecodable and why. ``findings`` are what indexing found wrong
    (one warning per damaged place, and others). ``reported`` holds the keys of the damaged
    places already reported while reading, so that each is reported once.
    """

    path: Path
    size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    first_ns: dict[int, int] = field(default_factory=dict)
    last_ns: dict[int, int] = field(default_factory=dict)
    findings: list[Finding] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    reported: set[tuple[int, int]] = field(default_factory=set)
    undecodable: dict[int, str] = field(default_factory=dict)

    def damaged(  # noqa: PLR0917 - one call per damaged place
        self,
        offset: int,
        kind: str,
        reason: str,
        bytes_unreadable: int = 0,
        messages_lost: int | None = None,
        message: str | None = None,
    ) -> None:
        """Record a damaged place, and its warning (``message``, else one made of ``reason``)."""
        damage = self.damage_at(offset, kind, reason, bytes_unreadable, messages_lost)
        self.damage.append(damage)
        text = message if message is not None else f"{self.path}: {reason}"
        self.findings.append(damage_finding(damage, text))

    def damage_at(
        self,
        offset: int,
        kind: str,
        reason: str,
        bytes_unreadable: int = 0,
        messages_lost: int | None = None,
    ) -> Damage:
        """The :class:`Damage` at byte ``offset``."""
        return Damage(self.path, offset, kind, reason, bytes_unreadable, messages_lost)

    def where(self, offset: int) -> str:
        """Where the message of an :class:`Item` ``offset`` is, in words."""
        return f"the records at byte {offset}"

    def add(self, channel_id: int, log_time_ns: int) -> None:
        """Count one message of ``channel_id`` logged at ``log_time_ns``."""
        self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
        self.first_ns[channel_id] = min(self.first_ns.get(channel_id, log_time_ns), log_time_ns)
        self.last_ns[channel_id] = max(self.last_ns.get(channel_id, log_time_ns), log_time_ns)


class Storage(Protocol):
    """One indexed file of a recording, as :class:`~qrgraph.io.recording.Recording` reads it.

    The mappings are keyed by channel id. :meth:`messages` yields the messages of the channels
    ``channel_ids`` (None: all) with log time in ``[start_ns, end_ns)``, in log-time order; a
    damaged place is passed to ``on_damage`` once, with its warning (:func:`damage_finding`),
    or raises :class:`RecordingError` when ``on_damage`` is None (strict reading).
    """

    @property
    def path(self) -> Path:
        """The file."""

    @property
    def schemas(self) -> dict[int, Schema]:
        """Schemas by id."""

    @property
    def channels(self) -> dict[int, Channel]:
        """Channels by id."""

    @property
    def counts(self) -> dict[int, int]:
        """Messages per channel."""

    @property
    def first_ns(self) -> dict[int, int]:
        """Log time of the first message per channel."""

    @property
    def last_ns(self) -> dict[int, int]:
        """Log time of the last message per channel."""

    @property
    def findings(self) -> list[Finding]:
        """What indexing found wrong."""

    @property
    def damage(self) -> list[Damage]:
        """The damaged places indexing found."""

    @property
    def reported(self) -> set[tuple[int, int]]:
        """Keys of the damaged places reported while reading."""

    @property
    def undecodable(self) -> dict[int, str]:
        """Channels known to be undecodable, and why."""

    def damage_at(
        self,
        offset: int,
        kind: str,
        reason: str,
        bytes_unreadable: int = 0,
        messages_lost: int | None = None,
    ) -> Damage:
        """The :class:`Damage` at ``offset``, an :attr:`Item.offset`."""

    def where(self, offset: int) -> str:
        """Where the message of an :class:`Item` ``offset`` is, in words."""

    def messages(
        self,
        channel_ids: frozenset[int] | None,
        start_ns: int | None,
        end_ns: int | None,
        on_damage: Callable[[Damage, Finding], None] | None = None,
    ) -> Iterator[Item]:
        """Messages in log-time order."""


def ros_type_name(name: str) -> str:
    """``pkg/msg/Type`` form of a schema name (``pkg/Type`` gains its ``msg``)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name
