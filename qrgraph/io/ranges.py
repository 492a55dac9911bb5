"""Divide the reading of a recording into time ranges whose edges are MCAP chunk boundaries.

A long recording is detected by several tasks, each reading the messages whose log time is in
its :class:`TimeRange` (``Recording.messages(start_ns=, end_ns=)``). Cutting where a chunk (or
a run of loose records, in a file scanned without its summary) starts means each task loads
only its own chunks: the reader loads the segments that overlap its range in time
(:mod:`qrgraph.io.storage_mcap`). A rosbag2 sqlite3 file is queried by time, so it can be cut
anywhere. The first range starts and the last one ends open (None), so that the ranges
together read exactly what one pass over the whole recording reads, whatever the indexes say.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Final, NamedTuple

from qrgraph.io.storage_mcap import McapFile
from qrgraph.io.storage_sqlite3 import Db3File
from qrgraph.types import format_span, format_stamp

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from qrgraph.io.recording import Recording

MIN_RANGE_S: Final = 2.0
"""Shortest range planned (s of log time): shorter ones cost more to start than they save."""
_NS_PER_S: Final = 1_000_000_000


class TimeRange(NamedTuple):
    """Log times ``[start_ns, end_ns)`` of a recording; None is open on that side."""

    start_ns: int | None
    end_ns: int | None

    def describe(self, origin_ns: int | None, last_ns: int | None) -> str:
        """The range as messages give times: ``log times t=6.000-12.000 s`` from ``origin_ns``.

        An open start is ``origin_ns`` (the first message read), an open end is ``last_ns``
        (the last one).
        """
        start = self.start_ns if self.start_ns is not None else origin_ns
        end = self.end_ns if self.end_ns is not None else last_ns
        if start is None or end is None:
            return "log times of the whole recording"
        if end <= start:
            return f"log time {format_stamp(start, origin_ns)}"
        return f"log times {format_span(start, end, origin_ns)}"


WHOLE: Final = TimeRange(None, None)
"""Every message of the recording."""


def topics_extent(recording: Recording, topics: Iterable[str]) -> tuple[int, int] | None:
    """The first and last log time (ns) of ``topics`` by the recording's index, None if empty."""
    infos = [recording.topics[t] for t in topics if t in recording.topics]
    firsts = [i.first_ns for i in infos if i.first_ns is not None]
    lasts = [i.last_ns for i in infos if i.last_ns is not None]
    if not firsts or not lasts:
        return None
    return min(firsts), max(lasts)


def cut_points(recording: Recording, topics: Iterable[str]) -> list[int] | None:
    """Log times where reading ``topics`` can be cut without splitting a chunk, sorted.

    In an MCAP file, the start of every segment (chunk, or run of loose records) that holds
    one of the topics, unless it falls inside another such segment (chunks that overlap in
    time): a range ending there loads none of the segments after it (a segment that ends at
    that very log time, sharing it with the next, is loaded by both ranges). None when every
    file can be cut anywhere (rosbag2 sqlite3 files, queried by time); a storage of another
    kind allows no cut.
    """
    wanted = set(topics)
    starts: set[int] = set()
    spans: list[tuple[int, int]] = []
    free = True
    for storage in recording.storages:
        if isinstance(storage, Db3File):
            continue
        free = False
        if not isinstance(storage, McapFile):
            return []
        ids = frozenset(i for i, c in storage.channels.items() if c.topic in wanted)
        for segment in storage.segments:
            if segment.channel_ids and not segment.channel_ids & ids:
                continue
            starts.add(segment.start_ns)
            spans.append((segment.start_ns, segment.end_ns))
    if free:
        return None
    return sorted(c for c in starts if not any(lo < c < hi for lo, hi in spans))


def plan_ranges(
    recording: Recording, topics: Iterable[str], parts: int, *, min_s: float = MIN_RANGE_S
) -> tuple[TimeRange, ...]:
    """At most ``parts`` ranges over the log times of ``topics``, each at least ``min_s`` long.

    :func:`choose_ranges` over the topics' extent and :func:`cut_points`.
    """
    wanted = list(topics)
    extent = topics_extent(recording, wanted)
    if parts <= 1 or extent is None:
        return (WHOLE,)
    return choose_ranges(extent, cut_points(recording, wanted), parts, min_s=min_s)


def choose_ranges(
    extent: tuple[int, int] | None,
    cuts: Sequence[int] | None,
    parts: int,
    *,
    min_s: float = MIN_RANGE_S,
) -> tuple[TimeRange, ...]:
    """At most ``parts`` ranges over the log times ``extent`` (first, last), none under ``min_s``.

    The edges are the ``cuts`` (:func:`cut_points`; None: anywhere) nearest to equal
    divisions of the extent (a camera records at a steady rate, so equal times are about
    equal frames); where the cuts are too few or too far apart there are fewer ranges, at
    least one. The first range starts and the last ends open (None); the ranges cover the
    recording exactly once.
    """
    if parts <= 1 or extent is None:
        return (WHOLE,)
    first, last = extent
    span = last + 1 - first
    min_ns = max(1, round(min_s * _NS_PER_S))
    parts = min(parts, span // min_ns)
    if parts <= 1:
        return (WHOLE,)
    chosen_cuts: list[int] = []
    previous = first
    for k in range(1, parts):
        ideal = first + span * k // parts
        if cuts is None:
            chosen: int | None = ideal
        else:
            fits = [c for c in cuts if c - previous >= min_ns and last + 1 - c >= min_ns]
            chosen = min(fits, key=lambda c: (abs(c - ideal), c), default=None)
        if chosen is None or chosen - previous < min_ns or last + 1 - chosen < min_ns:
            continue
        chosen_cuts.append(chosen)
        previous = chosen
    edges: list[int | None] = [None, *chosen_cuts, None]
    return tuple(TimeRange(a, b) for a, b in itertools.pairwise(edges))
