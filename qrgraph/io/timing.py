"""Time problems of a session, found from header stamps alone and reported as values.

:func:`check_timing` streams the camera, detection, odometry and online pose topics of a
:class:`~qrgraph.io.session.SessionLayout` once, reading only the header stamp of each message
straight from its CDR bytes (no image is decoded, no message is deserialised), and reports:

- odometry that starts late or ends early against each camera's frames: how many frames fall
  outside the odometry span, and when (the motion prior has to bridge them);
- gaps: a step between consecutive header stamps longer than ``gap_factor`` times the topic's
  median period;
- clock jumps: a step of the header clock that differs from the recorder's (log-time) step by
  more than ``jump_ns``, backwards or forwards. A dropout seen by both clocks is a gap, not a
  jump;
- non-monotonic and duplicated header stamps, in the order the messages were logged;
- the offset of log time from header stamp per topic: median and spread (5th to 95th
  percentile).

Nothing is raised for weak timing: each problem is a warning :class:`~qrgraph.types.Finding`
with its reason, in :attr:`TimingReport.findings`, about the topic it was found on (its
kinds: ``unreadable_headers``, ``stamp_gaps``, ``clock_jumps``, ``stamps_backwards``,
``stamps_repeated``, ``log_time_offset``, ``log_time_spread``, and for a camera topic against
the odometry ``odometry_starts_late``, ``odometry_ends_early``, ``frames_in_odometry_gaps``).
The findings give header stamps as seconds from the session start (``t=12.345 s``) and log
times as absolute seconds; their ``data`` holds the raw nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from qrgraph.io.ros import header_stamp_ns
from qrgraph.types import format_span, format_stamp, warning

if TYPE_CHECKING:
    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import Finding

I64 = npt.NDArray[np.int64]

DEFAULT_GAP_FACTOR: Final = 5.0
"""A step longer than this many median periods is a gap."""
DEFAULT_JUMP_NS: Final = 1_000_000_000
"""A header-clock step that differs from the log-time step by more than this is a jump."""
OFFSET_FINDING_NS: Final = 1_000_000_000
"""A median log-time offset larger than this (either sign) is reported."""
SPREAD_FINDING_NS: Final = 500_000_000
"""A 5th-to-95th percentile spread of log-time offsets larger than this is reported."""
_LISTED: Final = 5
"""Gaps, jumps and ranges listed one by one in the findings of a topic; all are counted."""


class Gap(NamedTuple):
    """A step between consecutive header stamps of one topic longer than allowed."""

    start_ns: int
    end_ns: int
    length_ns: int


class ClockJump(NamedTuple):
    """A header-clock step that disagrees with the log-time step between two messages.

    ``step_ns`` is the header stamp step, ``log_step_ns`` the log-time step.
    """

    log_time_ns: int
    from_stamp_ns: int
    to_stamp_ns: int
    step_ns: int
    log_step_ns: int


@dataclass(frozen=True, slots=True, kw_only=True)
class TopicTiming:
    """Header-stamp statistics of one topic; ``role`` says what qrgraph uses it for.

    Times are header stamps (ns) except ``log_offset_*``: log time minus header stamp.
    ``backward_steps`` and ``duplicate_stamps`` count steps in log order that go back or
    repeat a stamp; ``unreadable`` counts messages whose header could not be read.
    """

    topic: str
    role: str
    message_count: int
    unreadable: int
    first_stamp_ns: int | None
    last_stamp_ns: int | None
    median_period_ns: int | None
    gaps: tuple[Gap, ...]
    clock_jumps: tuple[ClockJump, ...]
    backward_steps: int
    duplicate_stamps: int
    log_offset_median_ns: int | None
    log_offset_spread_ns: int | None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data."""
        return {
            "topic": self.topic,
            "role": self.role,
            "message_count": self.message_count,
            "unreadable": self.unreadable,
            "first_stamp_ns": self.first_stamp_ns,
            "last_stamp_ns": self.last_stamp_ns,
            "median_period_ns": self.median_period_ns,
            "gaps": [g._asdict() for g in self.gaps],
            "clock_jumps": [j._asdict() for j in self.clock_jumps],
            "backward_steps": self.backward_steps,
            "duplicate_stamps": self.duplicate_stamps,
            "log_offset_median_ns": self.log_offset_median_ns,
            "log_offset_spread_ns": self.log_offset_spread_ns,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryCoverage:
    """How the odometry's stamps cover one camera topic's frames.

    ``before`` and ``after`` count frames stamped before the first or after the last odometry
    stamp, with the stamp range ``(first, last)`` of those frames; ``in_gaps`` counts frames
    inside an odometry gap.
    """

    camera_topic: str
    odom_topic: str
    frame_count: int
    odom_start_ns: int
    odom_end_ns: int
    before: int
    before_range_ns: tuple[int, int] | None
    after: int
    after_range_ns: tuple[int, int] | None
    in_gaps: int

    @property
    def outside(self) -> int:
        """Frames outside the odometry span."""
        return self.before + self.after

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data."""
        return {
            "camera_topic": self.camera_topic,
            "odom_topic": self.odom_topic,
            "frame_count": self.frame_count,
            "odom_start_ns": self.odom_start_ns,
            "odom_end_ns": self.odom_end_ns,
            "before": self.before,
            "before_range_ns": None if self.before_range_ns is None else list(self.before_range_ns),
            "after": self.after,
            "after_range_ns": None if self.after_range_ns is None else list(self.after_range_ns),
            "in_gaps": self.in_gaps,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class TimingReport:
    """The time problems of a session: per-topic statistics, coverage and findings.

    ``start_ns`` is the session start the findings give times from (None: no camera frame).
    """

    topics: tuple[TopicTiming, ...]
    coverage: tuple[OdometryCoverage, ...]
    findings: tuple[Finding, ...]
    gap_factor: float
    jump_ns: int
    start_ns: int | None = None

    @property
    def ok(self) -> bool:
        """Whether nothing was found."""
        return not self.findings

    def topic(self, name: str) -> TopicTiming:
        """The statistics of one topic (KeyError when it was not checked)."""
        for t in self.topics:
            if t.topic == name:
                return t
        raise KeyError(name)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data."""
        return {
            "gap_factor": self.gap_factor,
            "jump_ns": self.jump_ns,
            "start_ns": self.start_ns,
            "topics": [t.to_json() for t in self.topics],
            "coverage": [c.to_json() for c in self.coverage],
            "findings": [f.to_json() for f in self.findings],
        }


def _seconds(ns: int) -> str:
    return f"{ns * 1e-9:.3f} s"


def _topic_timing(
    topic: str,
    role: str,
    stamps: I64,
    log_times: I64,
    unreadable: int,
    *,
    gap_factor: float,
    jump_ns: int,
) -> TopicTiming:
    """Statistics of one topic from its header stamps and log times, in log order."""
    n = int(stamps.size)
    steps = np.diff(stamps)
    log_steps = np.diff(log_times)
    ordered = np.unique(stamps)
    periods = np.diff(ordered)
    median = int(np.median(periods)) if periods.size else None
    gaps: list[Gap] = []
    if median is not None and median > 0:
        for i in np.flatnonzero(periods > gap_factor * median):
            start, end = int(ordered[i]), int(ordered[i + 1])
            gaps.append(Gap(start, end, end - start))
    jumps = [
        ClockJump(
            log_time_ns=int(log_times[i + 1]),
            from_stamp_ns=int(stamps[i]),
            to_stamp_ns=int(stamps[i + 1]),
            step_ns=int(steps[i]),
            log_step_ns=int(log_steps[i]),
        )
        for i in np.flatnonzero(np.abs(steps - log_steps) > jump_ns)
    ]
    offsets = log_times - stamps
    return TopicTiming(
        topic=topic,
        role=role,
        message_count=n + unreadable,
        unreadable=unreadable,
        first_stamp_ns=int(ordered[0]) if n else None,
        last_stamp_ns=int(ordered[-1]) if n else None,
        median_period_ns=median,
        gaps=tuple(gaps),
        clock_jumps=tuple(jumps),
        backward_steps=int(np.count_nonzero(steps < 0)),
        duplicate_stamps=int(np.count_nonzero(steps == 0)),
        log_offset_median_ns=int(np.median(offsets)) if n else None,
        log_offset_spread_ns=(
            int(np.percentile(offsets, 95) - np.percentile(offsets, 5)) if n else None
        ),
    )


def _topic_findings(t: TopicTiming, gap_factor: float, start_ns: int | None) -> list[Finding]:
    out: list[Finding] = []
    name = f"{t.role} {t.topic}"

    def found(kind: str, message: str, **data: object) -> None:
        out.append(warning(kind, message, t.topic, role=t.role, **data))

    if t.unreadable:
        found(
            "unreadable_headers",
            f"{name}: {t.unreadable} of {t.message_count} messages have no readable header",
            unreadable=t.unreadable,
            messages=t.message_count,
        )
    if t.gaps and t.median_period_ns is not None:
        listed = "; ".join(
            f"{_seconds(g.length_ns)} from {format_stamp(g.start_ns, start_ns)}"
            for g in t.gaps[:_LISTED]
        )
        more = f"; and {len(t.gaps) - _LISTED} more" if len(t.gaps) > _LISTED else ""
        found(
            "stamp_gaps",
            f"{name}: {len(t.gaps)} gaps longer than {gap_factor:g} x its median period"
            f" {_seconds(t.median_period_ns)}: {listed}{more}",
            gaps=len(t.gaps),
            longest_ns=max(g.length_ns for g in t.gaps),
            median_period_ns=t.median_period_ns,
            gap_factor=gap_factor,
            listed=[g._asdict() for g in t.gaps[:_LISTED]],
        )
    if t.clock_jumps:
        listed = "; ".join(
            f"header stamp {format_stamp(j.from_stamp_ns, start_ns)} ->"
            f" {format_stamp(j.to_stamp_ns, start_ns)}"
            f" ({'+' if j.step_ns >= 0 else ''}{_seconds(j.step_ns)}) while log time moved"
            f" {_seconds(j.log_step_ns)}, at log time {format_stamp(j.log_time_ns, None)}"
            for j in t.clock_jumps[:_LISTED]
        )
        more = f"; and {len(t.clock_jumps) - _LISTED} more" if len(t.clock_jumps) > _LISTED else ""
        found(
            "clock_jumps",
            f"{name}: {len(t.clock_jumps)} clock jumps: {listed}{more}",
            jumps=len(t.clock_jumps),
            largest_ns=max((j.step_ns - j.log_step_ns for j in t.clock_jumps), key=abs),
            listed=[j._asdict() for j in t.clock_jumps[:_LISTED]],
        )
    if t.backward_steps:
        found(
            "stamps_backwards",
            f"{name}: header stamps go backwards {t.backward_steps} times in log order"
            " (non-monotonic)",
            steps=t.backward_steps,
        )
    if t.duplicate_stamps:
        found(
            "stamps_repeated",
            f"{name}: {t.duplicate_stamps} messages repeat the header stamp of the message before",
            messages=t.duplicate_stamps,
        )
    if t.log_offset_median_ns is not None and abs(t.log_offset_median_ns) > OFFSET_FINDING_NS:
        found(
            "log_time_offset",
            f"{name}: log time is {_seconds(t.log_offset_median_ns)} after the header stamps"
            " (median); the stamps may come from another clock",
            median_ns=t.log_offset_median_ns,
        )
    if t.log_offset_spread_ns is not None and t.log_offset_spread_ns > SPREAD_FINDING_NS:
        found(
            "log_time_spread",
            f"{name}: log time minus header stamp spreads over"
            f" {_seconds(t.log_offset_spread_ns)} (5th to 95th percentile)",
            spread_ns=t.log_offset_spread_ns,
        )
    return out


def _coverage(camera_topic: str, frames: I64, odom: TopicTiming) -> OdometryCoverage | None:
    if frames.size == 0 or odom.first_stamp_ns is None or odom.last_stamp_ns is None:
        return None
    start, end = odom.first_stamp_ns, odom.last_stamp_ns
    before = frames[frames < start]
    after = frames[frames > end]
    in_gaps = 0
    for gap in odom.gaps:
        in_gaps += int(np.count_nonzero((frames > gap.start_ns) & (frames < gap.end_ns)))
    return OdometryCoverage(
        camera_topic=camera_topic,
        odom_topic=odom.topic,
        frame_count=int(frames.size),
        odom_start_ns=start,
        odom_end_ns=end,
        before=int(before.size),
        before_range_ns=(int(before.min()), int(before.max())) if before.size else None,
        after=int(after.size),
        after_range_ns=(int(after.min()), int(after.max())) if after.size else None,
        in_gaps=in_gaps,
    )


def _coverage_findings(c: OdometryCoverage, start_ns: int | None) -> list[Finding]:
    out = []
    if c.before_range_ns is not None:
        first, last = c.before_range_ns
        out.append(
            warning(
                "odometry_starts_late",
                f"odometry {c.odom_topic} starts {_seconds(c.odom_start_ns - first)} after the"
                f" first frame of {c.camera_topic}: {c.before} of {c.frame_count} frames"
                f" (at {format_span(first, last, start_ns)}) are before it",
                c.camera_topic,
                odom_topic=c.odom_topic,
                frames=c.before,
                of=c.frame_count,
                late_ns=c.odom_start_ns - first,
                odom_start_ns=c.odom_start_ns,
                frames_range_ns=[first, last],
            )
        )
    if c.after_range_ns is not None:
        first, last = c.after_range_ns
        out.append(
            warning(
                "odometry_ends_early",
                f"odometry {c.odom_topic} ends {_seconds(last - c.odom_end_ns)} before the last"
                f" frame of {c.camera_topic}: {c.after} of {c.frame_count} frames"
                f" (at {format_span(first, last, start_ns)}) are after it",
                c.camera_topic,
                odom_topic=c.odom_topic,
                frames=c.after,
                of=c.frame_count,
                early_ns=last - c.odom_end_ns,
                odom_end_ns=c.odom_end_ns,
                frames_range_ns=[first, last],
            )
        )
    if c.in_gaps:
        out.append(
            warning(
                "frames_in_odometry_gaps",
                f"{c.in_gaps} of {c.frame_count} frames of {c.camera_topic} fall in gaps of"
                f" odometry {c.odom_topic}",
                c.camera_topic,
                odom_topic=c.odom_topic,
                frames=c.in_gaps,
                of=c.frame_count,
            )
        )
    return out


def _roles(layout: SessionLayout) -> dict[str, str]:
    roles: dict[str, str] = {}
    for camera in layout.cameras:
        if camera.image_topic is not None:
            roles[camera.image_topic] = "images"
        if camera.detection_topic is not None:
            roles[camera.detection_topic] = "detections"
    if layout.odom_topic is not None:
        roles[layout.odom_topic] = "odometry"
    for topic in layout.online_topics:
        roles.setdefault(topic, "online poses")
    return roles


def check_timing(
    recording: Recording,
    layout: SessionLayout,
    *,
    gap_factor: float = DEFAULT_GAP_FACTOR,
    jump_ns: int = DEFAULT_JUMP_NS,
    start_ns: int | None = None,
) -> TimingReport:
    """Find the time problems of the topics ``layout`` uses (see the module docstring).

    Reads each message's header stamp from its CDR bytes in one pass over those topics.
    Coverage is checked for each camera's image topic (or its detection topic when it has no
    images) against the odometry topic. ``start_ns`` is the session start the findings give
    times from; by default the first header stamp of the cameras' topics.
    """
    roles = {t: r for t, r in _roles(layout).items() if t in recording.topics}
    stamps: dict[str, list[int]] = {t: [] for t in roles}
    log_times: dict[str, list[int]] = {t: [] for t in roles}
    unreadable = dict.fromkeys(roles, 0)
    if roles:
        for m in recording.raw_messages(list(roles)):
            stamp = header_stamp_ns(m.data)
            if stamp is None:
                unreadable[m.topic] += 1
                continue
            stamps[m.topic].append(stamp)
            log_times[m.topic].append(m.log_time_ns)
    arrays = {t: np.array(v, dtype=np.int64) for t, v in stamps.items()}
    timings = {
        t: _topic_timing(
            t,
            role,
            arrays[t],
            np.array(log_times[t], dtype=np.int64),
            unreadable[t],
            gap_factor=gap_factor,
            jump_ns=jump_ns,
        )
        for t, role in roles.items()
    }
    cameras = [
        topic
        for camera in layout.cameras
        if (topic := camera.image_topic or camera.detection_topic) is not None and topic in timings
    ]
    if start_ns is None:
        starts = [s for t in cameras if (s := timings[t].first_stamp_ns) is not None]
        start_ns = min(starts, default=None)
    findings = [f for t in timings.values() for f in _topic_findings(t, gap_factor, start_ns)]
    coverage: list[OdometryCoverage] = []
    odom = timings.get(layout.odom_topic or "")
    if odom is not None:
        for topic in cameras:
            c = _coverage(topic, arrays[topic], odom)
            if c is not None:
                coverage.append(c)
                findings.extend(_coverage_findings(c, start_ns))
    return TimingReport(
        topics=tuple(timings.values()),
        coverage=tuple(coverage),
        findings=tuple(findings),
        gap_factor=gap_factor,
        jump_ns=jump_ns,
        start_ns=start_ns,
    )


def format_timing(report: TimingReport) -> list[str]:
    """Lines for ``qrgraph inspect``: one per topic, then the findings."""
    start = "-" if report.start_ns is None else format_stamp(report.start_ns, None)
    lines = [f"time (header stamps; t= is seconds from the first camera frame, {start}):"]
    for t in report.topics:
        period = "-" if t.median_period_ns is None else f"{t.median_period_ns * 1e-6:.1f} ms"
        offset = "-"
        if t.log_offset_median_ns is not None and t.log_offset_spread_ns is not None:
            median_ms, spread_ms = t.log_offset_median_ns * 1e-6, t.log_offset_spread_ns * 1e-6
            offset = f"{median_ms:+.1f} ms (spread {spread_ms:.1f} ms)"
        lines.append(
            f"  {t.topic} ({t.role}): {t.message_count} stamps, median period {period},"
            f" log - stamp {offset}, {len(t.gaps)} gaps, {len(t.clock_jumps)} jumps,"
            f" {t.backward_steps} backwards, {t.duplicate_stamps} repeated"
        )
    lines.extend(
        f"  {c.camera_topic} vs {c.odom_topic}: {c.before} frames before, {c.after} after,"
        f" {c.in_gaps} in gaps of {c.frame_count}"
        for c in report.coverage
    )
    if report.findings:
        lines.append("time findings:")
        lines.extend(f"  - {f.message}" for f in report.findings)
    return lines
