"""The survey's detection tasks: each session's frames detected in time ranges, in parallel.

Each session is opened by a task (:func:`open_task`: its cameras, topics and chunks), and its
camera messages are divided into time ranges on MCAP chunk boundaries (:mod:`qrgraph.io.ranges`):
about :data:`RANGES_PER_WORKER` ranges per worker of the executor over all sessions, shared
by their lengths, none shorter than :data:`~qrgraph.io.ranges.MIN_RANGE_S`, so that every
worker is busy and a long recording is not left to one. Each range is a task
(:func:`detect_range`) that opens the recording and detects the frames whose log time is in
it. A session's ranges, concatenated in order, are its detections: frames are detected one by
one, so they are those of one pass over the whole recording; their counts are merged into
that pass's report (:func:`merge_runs`). The session's solve then takes them
(:class:`~qrgraph.api.refine.FrontEndRun`).

With a cache folder, a session's detections are one entry of the detection cache, under the
key :func:`~qrgraph.detection.cache.detect_cached` gives them (the recording's files, the
cameras, the settings, the detection code): the ranges are how the work was divided, not
part of what was detected, so a survey and a refine of the same recording share the entry.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from qrgraph.errors import QrgraphError, RecordingError
from qrgraph.io.ranges import TimeRange, choose_ranges, topics_extent

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

    from qrgraph.api.executors import Executor
    from qrgraph.api.refine import FrontEndRun
    from qrgraph.detection.records import DetectionRow
    from qrgraph.detection.report import DetectReport
    from qrgraph.detection.stream import DetectSettings
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import Finding

RANGES_PER_WORKER: Final = 3
"""Detection ranges planned per worker, over all sessions: enough that no worker waits for
long at the end while another finishes a long range."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RangeTask:
    """One time range of one session to detect: what a worker needs (picklable).

    ``origin_ns`` and ``last_ns`` are the first and last log time of the session's camera
    messages, from which :attr:`label` gives the range's times.
    """

    session: str
    recording: Path
    layout: SessionLayout
    settings: DetectSettings
    span: TimeRange
    origin_ns: int | None
    last_ns: int | None

    @property
    def label(self) -> str:
        """``session 'a' (a/session.mcap), detection of log times t=6.000-12.000 s``."""
        where = self.span.describe(self.origin_ns, self.last_ns)
        return f"session {self.session!r} ({self.recording}), detection of {where}"


@dataclass(frozen=True, slots=True, kw_only=True)
class RangeRun:
    """A range's detections in log-time order, its counts, and what reading it found."""

    rows: tuple[DetectionRow, ...]
    report: DetectReport
    findings: tuple[Finding, ...] = ()


def detect_range(task: RangeTask) -> RangeRun:
    """Detect the frames of ``task``'s range, on one core (the task runs on a worker)."""
    from qrgraph.detection.report import DetectTally  # noqa: PLC0415
    from qrgraph.detection.stream import detect_recording_rows  # noqa: PLC0415
    from qrgraph.io.recording import open_recording  # noqa: PLC0415

    started = time.perf_counter()
    recording = open_recording(task.recording)
    known = len(recording.findings)
    tally = DetectTally()
    rows = detect_recording_rows(
        recording,
        task.layout,
        decoder=task.settings.decoder,
        tally=tally,
        workers=1,
        tags=task.settings.tags,
        start_ns=task.span.start_ns,
        end_ns=task.span.end_ns,
    )
    found = tuple(rows)
    elapsed = time.perf_counter() - started
    report = tally.report(
        str(task.recording), task.settings.decoder, elapsed, tags=task.settings.tags
    )
    return RangeRun(rows=found, report=report, findings=tuple(recording.findings[known:]))


def merge_runs(
    runs: Sequence[RangeRun], recording: str, settings: DetectSettings, given: Sequence[Finding]
) -> tuple[tuple[DetectionRow, ...], DetectReport, tuple[Finding, ...]]:
    """The rows, report and reading findings of one pass, from its ranges' ``runs`` in order.

    Frame counts add up; the payload of each id is checked against its first over all the
    rows, in order, as one pass does; the skipped frames' examples are the first ones; the
    findings are ``given`` (what the pass starts with: the recording's, the layout's, the
    tag dictionaries'), then each range's, once.
    """
    from qrgraph.detection.report import DetectTally  # noqa: PLC0415
    from qrgraph.detection.stream import OTHER_SIZE_KIND  # noqa: PLC0415

    rows = tuple(row for run in runs for row in run.rows)
    tally = DetectTally(findings=list(given))
    for row in rows:
        tally.add_detection(row.detection)
    tally.recorded_detections = 0
    for run in runs:
        report = run.report
        tally.frames += report.frames
        tally.codes_found += report.codes_found
        tally.unrefined += report.unrefined
        tally.recorded_detections += report.recorded_detections
        tally.payload_rejections.update(report.payload_rejections)
        tally.quad_rejections.update(report.quad_rejections)
        for example in report.skipped_examples:  # the first ones, as many as one pass keeps
            tally.skip(RecordingError(example))
        for finding in report.findings:
            _add_finding(tally.findings, finding, OTHER_SIZE_KIND)
    tally.frames_skipped = Counter()
    for run in runs:
        tally.frames_skipped.update(run.report.frames_skipped)
    elapsed = sum(run.report.elapsed_s for run in runs)
    merged = tally.report(recording, settings.decoder, elapsed, tags=settings.tags)
    read: list[Finding] = []
    for run in runs:
        read.extend(f for f in run.findings if f not in read)
    return rows, merged, tuple(read)


def _add_finding(findings: list[Finding], finding: Finding, counted_kind: str) -> None:
    """Add a range's finding once; the frames of ``counted_kind`` (one warning) add up."""
    if finding.kind != counted_kind:
        if finding not in findings:
            findings.append(finding)
        return
    at = next((k for k, f in enumerate(findings) if f.kind == counted_kind), None)
    if at is None:
        findings.append(finding)
        return
    old = findings[at]
    before, more = int(str(old.data["frames"])), int(str(finding.data["frames"]))
    message = f"{before + more}{old.message.removeprefix(str(before))}"
    findings[at] = dataclasses.replace(
        old, message=message, data={**old.data, "frames": before + more}
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class OpenTask:
    """One session to open and plan: what a worker needs (picklable).

    ``hash_files`` asks for the SHA-256 of the recording's files (the cache key's inputs).
    """

    session: str
    recording: Path
    settings: DetectSettings
    hash_files: bool = False

    @property
    def label(self) -> str:
        """``session 'a' (a/session.mcap), opening``."""
        return f"session {self.session!r} ({self.recording}), opening"


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionPlan:
    """What opening a session found: its cameras, what detection reads, where it may cut.

    ``read_as`` is the recording as opened (a rosbag2 folder for its ``metadata.yaml``);
    ``given`` are the findings a detection pass starts with (the recording's, the layout's,
    the tag dictionaries'); ``extent`` the first and last log time of ``topics`` (None
    without messages); ``cuts`` the recording's :func:`~qrgraph.io.ranges.cut_points`;
    ``files`` the cache key's inputs (:func:`~qrgraph.detection.cache.files_fingerprint`),
    None unless asked for.
    """

    session: str
    recording: Path
    read_as: str
    layout: SessionLayout
    given: tuple[Finding, ...]
    topics: tuple[str, ...]
    images: bool
    extent: tuple[int, int] | None
    cuts: tuple[int, ...] | None
    files: list[list[object]] | None = None

    @property
    def length_ns(self) -> int:
        """The log-time length of its camera images, 0 without any (nothing to divide)."""
        return 0 if self.extent is None or not self.images else self.extent[1] - self.extent[0]


def open_task(task: OpenTask) -> SessionPlan:
    """Open a session's recording and find its cameras, topics and chunk boundaries."""
    from qrgraph.api.session import SessionInputs, open_session  # noqa: PLC0415
    from qrgraph.detection.cache import files_fingerprint  # noqa: PLC0415
    from qrgraph.detection.tags import tag_warnings  # noqa: PLC0415
    from qrgraph.io.ranges import cut_points  # noqa: PLC0415

    recording, layout, _ = open_session(SessionInputs(recording_path=task.recording))
    given = (*recording.findings, *layout.findings, *tag_warnings(task.settings.tags))
    topics, images = camera_topics(layout)
    cuts = cut_points(recording, topics)
    return SessionPlan(
        session=task.session,
        recording=task.recording,
        read_as=str(recording.path),
        layout=layout,
        given=given,
        topics=tuple(topics),
        images=images,
        extent=topics_extent(recording, topics),
        cuts=None if cuts is None else tuple(cuts),
        files=files_fingerprint(recording.files) if task.hash_files else None,
    )


def camera_topics(layout: SessionLayout) -> tuple[list[str], bool]:
    """The topics the detection reads, and whether any holds images.

    Each camera's image topic is read, else its recorded detection topic.
    """
    topics = [
        topic
        for camera in layout.cameras
        if (topic := camera.image_topic or camera.detection_topic) is not None
    ]
    return topics, any(camera.image_topic is not None for camera in layout.cameras)


def allot(sizes: Sequence[int], total: int) -> list[int]:
    """``total`` parts shared in proportion to ``sizes``, at least one each."""
    whole = sum(max(size, 0) for size in sizes)
    if whole <= 0:
        return [1] * len(sizes)
    return [max(1, round(total * max(size, 0) / whole)) for size in sizes]


def range_tasks(
    plans: Sequence[SessionPlan], workers: int, settings: DetectSettings
) -> list[list[RangeTask]]:
    """Each session's detection tasks: :data:`RANGES_PER_WORKER` per worker over them all.

    The ranges are shared by the sessions' lengths; a session without images (recorded
    detections only, cheap to read) is one range.
    """
    shares = allot([plan.length_ns for plan in plans], RANGES_PER_WORKER * workers)
    out = []
    for plan, parts in zip(plans, shares, strict=True):
        ranges = choose_ranges(plan.extent, plan.cuts, parts if plan.images else 1)
        out.append(
            [
                RangeTask(
                    session=plan.session,
                    recording=plan.recording,
                    layout=plan.layout,
                    settings=settings,
                    span=span,
                    origin_ns=None if plan.extent is None else plan.extent[0],
                    last_ns=None if plan.extent is None else plan.extent[1],
                )
                for span in ranges
            ]
        )
    return out


def detect_sessions(
    recordings: Sequence[Path],
    names: Sequence[str],
    executor: Executor,
    *,
    settings: DetectSettings | None = None,
    cache_dir: Path | None = None,
) -> list[FrontEndRun]:
    """Each session's detections, detected in time ranges on ``executor`` (module docstring).

    Opening each session is a task too (:func:`open_task`). With ``cache_dir``, a session
    found in the detection cache is not detected again, and one detected is stored there,
    as :func:`~qrgraph.detection.cache.detect_cached` stores it.
    """
    from qrgraph.detection.stream import DetectSettings  # noqa: PLC0415

    settings = DetectSettings() if settings is None else settings
    opening = [
        OpenTask(session=n, recording=p, settings=settings, hash_files=cache_dir is not None)
        for n, p in zip(names, recordings, strict=True)
    ]
    plans = executor.map(open_task, opening)
    found: list[FrontEndRun | None] = [_cached(plan, settings, cache_dir) for plan in plans]
    todo = [k for k, run in enumerate(found) if run is None]
    tasks = range_tasks([plans[k] for k in todo], executor.capacity(), settings)
    runs = iter(executor.map(detect_range, [t for mine in tasks for t in mine]))
    for k, mine in zip(todo, tasks, strict=True):
        ranges = [next(runs) for _ in mine]
        found[k] = _finished(plans[k], ranges, settings, cache_dir)
    return [run for run in found if run is not None]


def _key(plan: SessionPlan, settings: DetectSettings) -> str | None:
    """The session's cache key, as :func:`~qrgraph.detection.cache.detect_cached` makes it."""
    from qrgraph.detection.cache import cache_key, cameras_json  # noqa: PLC0415

    if plan.files is None:
        return None
    material = {
        "inputs": plan.files,
        "cameras": cameras_json(plan.layout.cameras),
        "settings": settings.to_json(),
    }
    return cache_key(material)


def _cached(
    plan: SessionPlan, settings: DetectSettings, cache_dir: Path | None
) -> FrontEndRun | None:
    """The session's detections from the cache, None when it does not hold them."""
    from qrgraph.api.refine import FrontEndRun  # noqa: PLC0415
    from qrgraph.detection.cache import load_entry  # noqa: PLC0415
    from qrgraph.detection.report import DetectReport  # noqa: PLC0415

    key = _key(plan, settings)
    entry = None if cache_dir is None or key is None else load_entry(cache_dir, key)
    if entry is None:
        return None
    try:
        report = DetectReport.from_json(entry.report)
    except (KeyError, TypeError, ValueError, QrgraphError):
        return None
    return FrontEndRun(
        detections=tuple(row.detection for row in entry.rows),
        report=dataclasses.replace(report, cached=True),
    )


def _finished(
    plan: SessionPlan, runs: Sequence[RangeRun], settings: DetectSettings, cache_dir: Path | None
) -> FrontEndRun:
    """A session's detections from its ranges' runs, stored in the cache when there is one."""
    from qrgraph.api.refine import FrontEndRun  # noqa: PLC0415
    from qrgraph.detection.cache import journal_path, store_entry  # noqa: PLC0415
    from qrgraph.detection.records import detection_line  # noqa: PLC0415

    rows, report, read = merge_runs(runs, plan.read_as, settings, plan.given)
    key = _key(plan, settings)
    if cache_dir is not None and key is not None:
        jsonl = "".join(detection_line(row) for row in rows)
        store_entry(cache_dir, key, jsonl, report.to_json())
        journal_path(cache_dir, key).unlink(missing_ok=True)  # an interrupted refine's
    return FrontEndRun(
        detections=tuple(row.detection for row in rows), report=report, findings=read
    )
