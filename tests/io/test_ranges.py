"""Time ranges of a recording on MCAP chunk boundaries: planned, and read as one pass reads."""

from __future__ import annotations

from pathlib import Path

import pytest

from qrgraph.io.ranges import (
    MIN_RANGE_S,
    WHOLE,
    TimeRange,
    cut_points,
    plan_ranges,
    topics_extent,
)
from qrgraph.io.recording import Recording, open_recording
from qrgraph.io.storage_mcap import McapFile
from tests.helpers import rechunked
from tests.io.test_sqlite_bags import write_humble_bag

DEMO = Path(__file__).parents[2] / "recordings" / "demo" / "session.mcap"
IMAGES = "/camera/image_raw/compressed"


@pytest.fixture(scope="module")
def chunked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo recording in chunks of 256 KiB: 17 chunks over its 18 s."""
    return rechunked(DEMO, tmp_path_factory.mktemp("ranges") / "session.mcap", 256 << 10)


def _chunk_starts(recording: Recording) -> set[int]:
    starts: set[int] = set()
    for storage in recording.storages:
        assert isinstance(storage, McapFile)
        starts.update(s.start_ns for s in storage.segments if s.is_chunk)
    return starts


def _read(recording: Recording, span: TimeRange) -> list[tuple[str, int]]:
    return [
        (m.topic, m.log_time_ns)
        for m in recording.raw_messages(start_ns=span.start_ns, end_ns=span.end_ns)
    ]


@pytest.mark.parametrize("parts", [2, 3, 6])
def test_the_ranges_are_cut_at_chunk_starts_and_read_what_one_pass_reads(
    chunked: Path, parts: int
) -> None:
    recording = open_recording(chunked)
    ranges = plan_ranges(recording, [IMAGES], parts)
    assert len(ranges) == parts
    assert ranges[0].start_ns is None
    assert ranges[-1].end_ns is None
    inner = [r.end_ns for r in ranges[:-1]]
    assert inner == [r.start_ns for r in ranges[1:]]
    assert set(inner) <= _chunk_starts(recording)
    edges = [t for t in inner if t is not None]
    first, last = topics_extent(recording, [IMAGES]) or (0, 0)
    lengths = [b - a for a, b in zip([first, *edges], [*edges, last + 1], strict=True)]
    assert min(lengths) >= MIN_RANGE_S * 1e9
    assert max(lengths) < 2.5 * (last + 1 - first) / parts  # near equal, chunks of ~1 s
    whole = _read(recording, WHOLE)
    assert [m for span in ranges for m in _read(recording, span)] == whole


def test_a_file_without_chunk_indexes_is_cut_at_the_chunks_its_scan_finds(
    chunked: Path, tmp_path: Path
) -> None:
    bare = open_recording(rechunked(DEMO, tmp_path / "bare.mcap", 256 << 10, indexed=False))
    storage = bare.storages[0]
    assert isinstance(storage, McapFile)
    assert storage.scanned
    indexed = open_recording(chunked)
    assert cut_points(bare, [IMAGES]) == cut_points(indexed, [IMAGES])
    assert plan_ranges(bare, [IMAGES], 4) == plan_ranges(indexed, [IMAGES], 4)


def test_no_range_is_shorter_than_the_minimum(chunked: Path) -> None:
    recording = open_recording(chunked)
    first, last = topics_extent(recording, [IMAGES]) or (0, 0)
    most = int((last + 1 - first) // (MIN_RANGE_S * 1e9))
    assert len(plan_ranges(recording, [IMAGES], 100)) <= most
    assert plan_ranges(recording, [IMAGES], 100, min_s=10.0) == (WHOLE,)
    assert plan_ranges(recording, [IMAGES], 1) == (WHOLE,)


def test_a_recording_of_few_chunks_is_few_ranges() -> None:
    recording = open_recording(DEMO)
    starts = sorted(_chunk_starts(recording))
    assert len(starts) == 2  # the 4 MiB chunks of qrgraph simulate: the second 1.6 s long
    assert (recording.end_ns or 0) - starts[1] < MIN_RANGE_S * 1e9
    assert plan_ranges(recording, [IMAGES], 6) == (WHOLE,)


def test_a_sqlite3_bag_is_cut_anywhere_into_equal_times(tmp_path: Path) -> None:
    bag = write_humble_bag(DEMO, tmp_path / "bag")
    recording = open_recording(bag)
    assert cut_points(recording, [IMAGES]) is None
    ranges = plan_ranges(recording, [IMAGES], 4)
    first, last = topics_extent(recording, [IMAGES]) or (0, 0)
    span = last + 1 - first
    assert [r.end_ns for r in ranges[:-1]] == [first + span * k // 4 for k in (1, 2, 3)]
    whole = _read(recording, WHOLE)
    assert [m for r in ranges for m in _read(recording, r)] == whole


def test_a_range_says_its_times_from_the_first_message() -> None:
    s = 1_000_000_000
    assert TimeRange(None, 6 * s).describe(0, 18 * s) == "log times t=0.000\u20136.000 s"
    assert TimeRange(6 * s, None).describe(0, 18 * s) == "log times t=6.000\u201318.000 s"
    assert WHOLE.describe(None, None) == "log times of the whole recording"
