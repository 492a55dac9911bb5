"""The rosbag2 sqlite3 storage: read a ``.db3`` file with the standard library's ``sqlite3``.

The file is opened read-only and immutable (no lock, no ``-shm`` or ``-journal`` file; a
``-wal`` file beside it is not read, and a warning says so). Its ``topics`` table gives the
channels and one ``GROUP BY`` query the counts and first and last times; messages are queried
in batches in ``(timestamp, id)`` order. The message definitions come from its
``message_definitions`` table (schema version 4, ROS 2 Iron and later) or, when it has none
(Humble and older) or an empty one, from :mod:`qrgraph.io.msgdefs`; a type known to neither is
undecodable, like an MCAP channel without a schema. A row SQLite cannot read is skipped: a
damaged timestamp index is read around, a damaged or truncated table ends the file's messages,
and a file cut inside a page is read from a temporary copy of its whole pages, since SQLite
reads the missing bytes of a page as zeros.
"""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from mcap.records import Channel, Schema

from qrgraph.errors import RecordingError
from qrgraph.io.msgdefs import known_types, msgdef
from qrgraph.io.storage import (
    SEGMENT_BYTES,
    Damage,
    FileIndex,
    Item,
    UnreadableFileError,
    damage_finding,
)
from qrgraph.types import warning

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from qrgraph.types import Finding

_DB3_BATCH: Final = 256
"""Rows of a ``.db3`` file fetched per key query step; their data is fetched up to
``SEGMENT_BYTES`` at a time."""
_UNREADABLE_ROW: Final = -2
_UNREADABLE_AFTER: Final = -3
"""Second parts of the keys of :attr:`Db3File.reported` for damage met in a ``.db3`` file."""


@dataclass(slots=True, weakref_slot=True)
class Db3File(FileIndex):
    """What indexing one ``.db3`` file found; its damage is placed by message id.

    ``readable_to`` is, for a damaged file, the id of the last message row that could be read
    (its rows after it are not read; -1: none), else None. ``copy`` is the page-aligned
    temporary copy SQLite reads of a file cut inside a page (SQLite would read the missing part
    of that page as zeros), removed with the index.
    """

    readable_to: int | None = None
    copy: Path | None = None

    def damage_at(
        self,
        offset: int,
        kind: str,
        reason: str,
        bytes_unreadable: int = 0,
        messages_lost: int | None = None,
    ) -> Damage:
        """The :class:`Damage` at the message id ``offset``."""
        message_id = offset or None  # ids start at 1
        return Damage(self.path, 0, kind, reason, bytes_unreadable, messages_lost, message_id)

    def where(self, offset: int) -> str:
        """Where the message of an :class:`Item` ``offset`` is, in words."""
        return f"message id {offset}"

    def messages(
        self,
        channel_ids: frozenset[int] | None,
        start_ns: int | None,
        end_ns: int | None,
        on_damage: Callable[[Damage, Finding], None] | None = None,
    ) -> Iterator[Item]:
        """Messages in log-time order; see :func:`_iter_db3`."""
        return _iter_db3(self, channel_ids, start_ns, end_ns, on_damage)


def _db3_connect(index: Db3File) -> sqlite3.Connection:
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


def index_db3(path: Path) -> Db3File:
    """Index a rosbag2 sqlite3 file from its topics, message_definitions and messages tables."""
    index = Db3File(path=path, size=path.stat().st_size)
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
        wal_bytes = wal.stat().st_size
        index.findings.append(
            warning(
                "unread_wal_file",
                f"{wal} ({wal_bytes} bytes) holds writes not checkpointed into {path.name};"
                " they are not read (the bag is opened read-only and immutable). To read them,"
                " copy both files and run `sqlite3 COPY.db3 'PRAGMA wal_checkpoint'` on the copy",
                str(wal),
                bytes=wal_bytes,
            )
        )
    with contextlib.closing(_db3_connect(index)) as db:
        try:
            tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master")}
            if {"topics", "messages"} <= tables:
                _db3_topics(db, index, tables)
        except sqlite3.DatabaseError as err:
            msg = f"{path}: cannot read it as a rosbag2 sqlite3 file: {err}"
            raise UnreadableFileError(msg) from err
        if not {"topics", "messages"} <= tables:
            names = sorted(name for name in tables if isinstance(name, str))
            msg = (
                f"{path} is an SQLite database but not a rosbag2 bag: it has tables {names},"
                " expected 'topics' and 'messages'"
            )
            raise UnreadableFileError(msg)
        _db3_counts(db, index)
    return index


def _db3_topics(db: sqlite3.Connection, index: Db3File, tables: set[Any]) -> None:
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


def _db3_counts(db: sqlite3.Connection, index: Db3File) -> None:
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
    db: sqlite3.Connection, index: Db3File, err: sqlite3.DatabaseError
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
    index: Db3File,
    channel_ids: frozenset[int] | None,
    start_ns: int | None,
    end_ns: int | None,
    on_damage: Callable[[Damage, Finding], None] | None,
) -> Iterator[Item]:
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
    index: Db3File,
    kind: str,
    reason: str,
    last: tuple[int, int] | None,
    lost: int | None,
    on_damage: Callable[[Damage, Finding], None] | None,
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
        damage = Damage(index.path, 0, kind, reason, 0, lost, message_id)
        on_damage(damage, damage_finding(damage, text))


def _db3_rows(
    db: sqlite3.Connection,
    index: Db3File,
    rows: list[Any],
    on_damage: Callable[[Damage, Finding], None] | None,
) -> Iterator[Item]:
    """The messages of key rows ``(id, topic_id, timestamp, size)``, data fetched by size."""
    start = 0
    while start < len(rows):
        end, size = start + 1, rows[start][3] or 0
        while end < len(rows) and size + (rows[end][3] or 0) <= SEGMENT_BYTES:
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
                yield Item(log_time, message_id, 0, topic_id, blob)


def _db3_row(
    db: sqlite3.Connection,
    index: Db3File,
    message_id: int,
    topic_id: int,
    on_damage: Callable[[Damage, Finding], None] | None,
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
        on_damage(damage, damage_finding(damage, text))
    return None
