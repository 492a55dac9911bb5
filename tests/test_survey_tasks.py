"""The survey's tasks: detection split by time range, workers that die, tasks that fail.

Every pool here is real: spawned processes, killed with SIGKILL where a test needs a worker
to die.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

from qrgraph.api.executors import LocalExecutor, SurveyError
from qrgraph.api.refine import refine
from qrgraph.api.session import SessionInputs, open_session
from qrgraph.api.survey import survey
from qrgraph.api.survey_tasks import (
    RangeTask,
    allot,
    camera_topics,
    detect_range,
    detect_sessions,
    merge_runs,
)
from qrgraph.detection.cache import detect_cached
from qrgraph.detection.records import DetectionRow, Quality, detection_line
from qrgraph.detection.stream import OTHER_SIZE_KIND, DetectSettings
from qrgraph.io.ranges import TimeRange, plan_ranges
from qrgraph.io.session import SessionLayout
from qrgraph.types import Detection, Finding, warning
from tests.helpers import rechunked

DEMO = Path(__file__).parents[1] / "recordings" / "demo" / "session.mcap"
NS = 1_000_000_000


def die_once(item: tuple[str, int]) -> int:
    """``value`` squared; the worker given value 1 kills itself the first time (a marker file
    says it did)."""
    marker, value = item
    if value == 1 and not Path(marker).exists():
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return value * value


@dataclass(frozen=True)
class Doomed:
    """A task whose worker always dies."""

    label: str


def always_die(_: Doomed) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def worker_pid(_: int) -> int:
    return os.getpid()


def test_a_worker_that_dies_is_retried_and_the_map_comes_out_equal(tmp_path: Path) -> None:
    marker = str(tmp_path / "died")
    items = [(marker, k) for k in range(4)]
    assert LocalExecutor(2).map(die_once, items) == [0, 1, 4, 9]
    assert Path(marker).exists()  # it did die once


def test_a_worker_that_always_dies_fails_naming_its_task() -> None:
    doomed = Doomed("session 'x' (x/session.mcap), detection of log times t=0.000\u20136.000 s")
    with pytest.raises(SurveyError, match=r"lost their worker process 2 times.*session 'x'"):
        LocalExecutor(1, retries=1).map(always_die, [doomed])


def test_one_pool_serves_every_map_of_a_block() -> None:
    with LocalExecutor(2) as executor:
        first = set(executor.map(worker_pid, list(range(8))))
        second = set(executor.map(worker_pid, list(range(8))))
    assert second <= first
    assert os.getpid() not in first


def broken_range(folder: Path) -> RangeTask:
    """A detection task of session 'a' over t=6-12 s, whose file is no recording."""
    broken = folder / "a.mcap"
    broken.write_bytes(b"not a recording at all")
    return RangeTask(
        session="a",
        recording=broken,
        layout=SessionLayout(cameras=(), odom_topic=None, online_topics=(), tf_frames=()),
        settings=DetectSettings(),
        span=TimeRange(6 * NS, 12 * NS),
        origin_ns=0,
        last_ns=18 * NS,
    )


BROKEN_RANGE_FAILED = (
    r"^session 'a' \(.*a\.mcap\), detection of log times t=6\.000\u201312\.000 s failed:"
    r" UnreadableFileError: .*a\.mcap"
)
"""The error of :func:`broken_range`: the session, the recording, the range, the error."""


def test_a_task_that_raises_names_its_session_recording_and_time_range(tmp_path: Path) -> None:
    with pytest.raises(SurveyError, match=BROKEN_RANGE_FAILED) as raised:
        LocalExecutor(1).map(detect_range, [broken_range(tmp_path)])
    assert not isinstance(raised.value.__cause__, SurveyError)


def test_a_session_that_cannot_be_opened_is_named(tmp_path: Path) -> None:
    broken = tmp_path / "site" / "b.mcap"
    broken.parent.mkdir()
    broken.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(SurveyError, match=r"^session 'b' \(.*b\.mcap\), opening failed: "):
        survey([broken], executor=LocalExecutor(1))


def test_parts_are_shared_by_length_at_least_one_each() -> None:
    assert allot([10, 30], 8) == [2, 6]
    assert allot([1, 1000], 6) == [1, 6]
    assert allot([0, 0], 6) == [1, 1]
    assert allot([], 6) == []


def test_the_frames_of_another_size_add_up_over_ranges() -> None:
    def finding(frames: int, first: str) -> Finding:
        return warning(
            OTHER_SIZE_KIND,
            f"{frames} frames are not the size of their CameraInfo and were not detected;"
            f" first: {first}",
            frames=frames,
            first=first,
        )

    from qrgraph.api.survey_tasks import RangeRun  # noqa: PLC0415
    from qrgraph.detection.report import DetectTally  # noqa: PLC0415

    runs = []
    for frames, first in ((2, "A"), (3, "B")):
        tally = DetectTally(findings=[finding(frames, first)])
        runs.append(RangeRun(rows=(), report=tally.report("r", "auto", 0.0)))
    _, report, _ = merge_runs(runs, "r", DetectSettings(), ())
    assert report.findings == (finding(5, "A"),)


@pytest.fixture(scope="module")
def chunked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo recording in chunks of 256 KiB (17 chunks over its 18 s, 90 frames)."""
    return rechunked(DEMO, tmp_path_factory.mktemp("tasks") / "session.mcap", 256 << 10)


def _lines(detections: Iterable[Detection]) -> list[str]:
    return [detection_line(DetectionRow(d, Quality(decoder="auto"))) for d in detections]


def _plain(summary: object) -> object:
    """A summary without what differs between runs: times, provenance."""
    if isinstance(summary, dict):
        skip = {"timings_s", "provenance", "elapsed_s"}
        return {k: _plain(v) for k, v in summary.items() if k not in skip}
    if isinstance(summary, list):
        return [_plain(v) for v in summary]
    return summary


@pytest.mark.slow
def test_the_ranges_detect_what_one_pass_detects_and_the_session_solves_alike(
    chunked: Path,
) -> None:
    recording, layout, _ = open_session(SessionInputs(recording_path=chunked))
    topics, _ = camera_topics(layout)
    assert len(plan_ranges(recording, topics, 6)) == 6  # 3 per worker, as the survey plans
    with LocalExecutor(2) as executor:
        [found] = detect_sessions([chunked], ["a"], executor)
    one = detect_cached(recording, layout, DetectSettings(), None, workers=1)
    assert _lines(found.detections) == _lines([row.detection for row in one.rows])
    assert len(found.detections) > 100
    plain = {**one.report.to_json(), "elapsed_s": None}
    assert {**found.report.to_json(), "elapsed_s": None} == plain
    alone, split = refine(chunked), refine(chunked, detected=found)
    assert _plain(split.summary.to_json()) == _plain(alone.summary.to_json())
    assert (split.solution.T_map_base == alone.solution.T_map_base).all()


@pytest.mark.slow
def test_a_session_detected_in_ranges_is_the_cache_entry_refine_reads(
    chunked: Path, tmp_path: Path
) -> None:
    cache = tmp_path / "cache"
    with LocalExecutor(2) as executor:
        [found] = detect_sessions([chunked], ["a"], executor, cache_dir=cache)
        assert not found.report.cached
        [again] = detect_sessions([chunked], ["a"], executor, cache_dir=cache)
    assert again.report.cached
    assert _lines(again.detections) == _lines(found.detections)
    recording, layout, _ = open_session(SessionInputs(recording_path=chunked))
    run = detect_cached(recording, layout, DetectSettings(), cache)
    assert run.report.cached
    assert _lines([row.detection for row in run.rows]) == _lines(found.detections)
    assert sorted(p.suffix for p in cache.iterdir()) == [".json", ".jsonl"]
