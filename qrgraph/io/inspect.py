"""``qrgraph inspect``'s report: what a recording holds and what qrgraph will use from it.

:func:`inspect_recording` reports the topics, cameras, odometry and online poses that
:func:`~qrgraph.io.session.discover` finds, with the damage counts and the time problems
(:mod:`qrgraph.io.timing`), streaming the recording without decoding any image;
:func:`format_inspect` writes it for the terminal. What it found wrong is a
:class:`~qrgraph.types.Finding` each (:attr:`InspectReport.findings`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import RecordingError
from qrgraph.io.recording import open_recording
from qrgraph.io.ros import (
    TF_MESSAGE,
    frame_name,
    header_of,
    recorded_frames,
)
from qrgraph.io.session import SessionLayout, TopicChoice, discover
from qrgraph.io.storage import DamageReport
from qrgraph.io.tf import TfTree
from qrgraph.io.timing import TimingReport, check_timing, format_timing
from qrgraph.types import Camera, CameraCalibration, format_stamp, info, warning

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.io.recording import Recording
    from qrgraph.types import Finding

F64 = npt.NDArray[np.float64]

CORNER_MARGIN_PX: Final = 2.0
"""How far (px) a recorded corner may lie outside the image before ``inspect`` warns."""


@dataclass(frozen=True, slots=True, kw_only=True)
class TopicRow:
    """One topic: type, message count and mean rate (None with fewer than two messages)."""

    name: str
    msg_type: str
    message_count: int
    rate_hz: float | None


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraReport:
    """A camera, how tf links it to the base frame, and its recorded detections.

    ``t_base_camera`` (3,) is the camera origin in the base frame (metres), when a static
    chain of tf edges links them. Detection counts are None for image-only cameras;
    ``corners_outside`` counts detections with a corner more than ``CORNER_MARGIN_PX``
    outside the CameraInfo image, and ``corner_span_uv`` is (u_min, u_max, v_min, v_max).
    """

    camera: Camera
    connected_to_base: bool
    t_base_camera: F64 | None
    message_count: int
    detection_count: int | None
    distinct_ids: tuple[str, ...] | None
    corners_outside: int | None
    corner_span_uv: tuple[float, float, float, float] | None


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryReport:
    """The odometry topic and how its child frame relates to the base frame."""

    topic: str
    frame_id: str
    child_frame_id: str
    child_is_base: bool
    child_connected_to_base: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class InspectReport:
    """Everything ``qrgraph inspect`` prints.

    ``findings`` are the recording's, the layout's and what inspecting found (information and
    warnings); ``damage`` counts what could not be read; ``timing`` holds the time problems
    (None when they were not checked).
    """

    path: Path
    files: tuple[Path, ...]
    start_ns: int | None
    duration_ns: int
    topics: tuple[TopicRow, ...]
    layout: SessionLayout
    cameras: tuple[CameraReport, ...]
    odometry: OdometryReport | None
    uses: tuple[str, ...]
    findings: tuple[Finding, ...]
    damage: DamageReport = field(default_factory=DamageReport)
    timing: TimingReport | None = None

    def to_json(self) -> dict[str, Any]:
        """The report as JSON-ready data (lists, numbers, strings)."""
        odometry = self.odometry
        return {
            "path": str(self.path),
            "files": [str(f) for f in self.files],
            "start_ns": self.start_ns,
            "duration_ns": self.duration_ns,
            "topics": [
                {
                    "name": t.name,
                    "type": t.msg_type,
                    "message_count": t.message_count,
                    "rate_hz": t.rate_hz,
                }
                for t in self.topics
            ],
            "cameras": [_camera_json(c) for c in self.cameras],
            "odometry": None
            if odometry is None
            else {
                "topic": odometry.topic,
                "frame_id": odometry.frame_id,
                "child_frame_id": odometry.child_frame_id,
                "child_is_base": odometry.child_is_base,
                "child_connected_to_base": odometry.child_connected_to_base,
            },
            "online_topics": list(self.layout.online_topics),
            "base_frame": self.layout.base_frame,
            "tf_frames": list(self.layout.tf_frames),
            "uses": list(self.uses),
            "findings": [f.to_json() for f in self.findings],
            "damage": self.damage.to_json(),
            "timing": None if self.timing is None else self.timing.to_json(),
        }


def _camera_json(report: CameraReport) -> dict[str, Any]:
    camera, cal = report.camera, report.camera.calibration
    return {
        "name": camera.name,
        "frame_id": camera.frame_id,
        "image_topic": camera.image_topic,
        "image_type": camera.image_type,
        "detection_topic": camera.detection_topic,
        "info_topic": camera.info_topic,
        "calibration": None
        if cal is None
        else {
            "width_px": cal.width_px,
            "height_px": cal.height_px,
            "distortion_model": cal.distortion_model,
            "K": cal.K.tolist(),
            "D": cal.D.tolist(),
        },
        "connected_to_base": report.connected_to_base,
        "t_base_camera": None if report.t_base_camera is None else report.t_base_camera.tolist(),
        "message_count": report.message_count,
        "detection_count": report.detection_count,
        "distinct_ids": None if report.distinct_ids is None else list(report.distinct_ids),
        "corners_outside": report.corners_outside,
    }


def _rate(count: int, first_ns: int | None, last_ns: int | None) -> float | None:
    if count < 2 or first_ns is None or last_ns is None or last_ns <= first_ns:
        return None
    return (count - 1) / ((last_ns - first_ns) * 1e-9)


class _DetectionStats:
    def __init__(self) -> None:
        self.count = 0
        self.ids: set[str] = set()
        self.outside = 0
        self.min_uv = np.array([np.inf, np.inf])
        self.max_uv = np.array([-np.inf, -np.inf])


def _detection_stats(recording: Recording, cameras: Sequence[Camera]) -> dict[str, _DetectionStats]:
    """One pass over the detection topics: counts, ids and corners outside the image."""
    by_topic = {c.detection_topic: c for c in cameras if c.detection_topic is not None}
    stats = {topic: _DetectionStats() for topic in by_topic}
    if not by_topic:
        return stats
    for frame in recorded_frames(recording, {t: c.name for t, c in by_topic.items()}):
        if isinstance(frame.detections, RecordingError):
            continue  # the detector skips, counts and reports it
        camera = by_topic[frame.topic]
        s = stats[frame.topic]
        for det in frame.detections:
            s.count += 1
            s.ids.add(det.landmark_id)
            s.min_uv = np.minimum(s.min_uv, det.corners_px.min(axis=0))
            s.max_uv = np.maximum(s.max_uv, det.corners_px.max(axis=0))
            cal = camera.calibration
            if cal is None:
                continue
            u, v = det.corners_px[:, 0], det.corners_px[:, 1]
            margin = CORNER_MARGIN_PX + 0.5
            inside_u = (u >= -margin) & (u <= cal.width_px - 1 + margin)
            inside_v = (v >= -margin) & (v <= cal.height_px - 1 + margin)
            s.outside += int(not np.all(inside_u & inside_v))
    return stats


def _camera_report(
    camera: Camera, tf: TfTree, base_frame: str, recording: Recording, stats: _DetectionStats | None
) -> CameraReport:
    connected = tf.connected(base_frame, camera.frame_id)
    t_base_camera = None
    if connected and tf.is_static(base_frame, camera.frame_id):
        t_base_camera = tf.lookup(base_frame, camera.frame_id)[:3, 3]
    topic = camera.image_topic or camera.detection_topic or ""
    return CameraReport(
        camera=camera,
        connected_to_base=connected,
        t_base_camera=t_base_camera,
        message_count=recording.topics[topic].message_count if topic else 0,
        detection_count=None if stats is None else stats.count,
        distinct_ids=None if stats is None else tuple(sorted(stats.ids, key=_id_key)),
        corners_outside=None if stats is None or camera.calibration is None else stats.outside,
        corner_span_uv=(
            None
            if stats is None or stats.count == 0
            else (
                float(stats.min_uv[0]),
                float(stats.max_uv[0]),
                float(stats.min_uv[1]),
                float(stats.max_uv[1]),
            )
        ),
    )


def _id_key(landmark_id: str) -> tuple[int, str]:
    return (int(landmark_id), "") if landmark_id.isdigit() else (1 << 62, landmark_id)


def _camera_findings(report: CameraReport, base_frame: str) -> list[Finding]:
    camera, cal = report.camera, report.camera.calibration
    out = []
    if not report.connected_to_base:
        out.append(
            warning(
                "camera_not_linked_to_base",
                f"camera {camera.name!r}: tf does not link its frame {camera.frame_id!r} to"
                f" {base_frame!r}",
                camera.name,
                frame=camera.frame_id,
                base_frame=base_frame,
            )
        )
    if cal is None:
        return out
    name = f"camera {camera.name!r}"
    size = f"{cal.width_px}x{cal.height_px} (width x height) of {camera.info_topic!r}"
    image = {"width_px": cal.width_px, "height_px": cal.height_px}
    if report.corners_outside and report.corner_span_uv is not None:
        u_min, u_max, v_min, v_max = report.corner_span_uv
        out.append(
            warning(
                "corners_outside_image",
                f"{name}: {report.corners_outside} of {report.detection_count} detections have"
                f" corners outside the CameraInfo image size {size}; corners span u {u_min:.1f}"
                f" to {u_max:.1f}, v {v_min:.1f} to {v_max:.1f}",
                camera.name,
                detections_outside=report.corners_outside,
                detections=report.detection_count,
                corner_span_uv=list(report.corner_span_uv),
                **image,
            )
        )
    principal = {"cx": cal.cx, "cy": cal.cy}
    if not (-0.5 <= cal.cx <= cal.width_px - 0.5 and -0.5 <= cal.cy <= cal.height_px - 0.5):
        out.append(
            warning(
                "principal_point_outside_image",
                f"{name}: the principal point ({cal.cx:.1f}, {cal.cy:.1f}) lies outside the"
                f" CameraInfo image size {size}",
                camera.name,
                **principal,
                **image,
            )
        )
    if _size_looks_swapped(cal):
        out.append(
            warning(
                "image_size_swapped",
                f"{name}: the principal point ({cal.cx:.1f}, {cal.cy:.1f}) is near the centre"
                f" of a {cal.height_px}x{cal.width_px} image, not of the CameraInfo image size"
                f" {size}; width and height look swapped",
                camera.name,
                **principal,
                **image,
            )
        )
    return out


def _size_looks_swapped(cal: CameraCalibration) -> bool:
    """Whether the principal point fits the image size with width and height swapped."""
    if cal.width_px == cal.height_px:
        return False
    direct = np.hypot(cal.cx - (cal.width_px - 1) / 2, cal.cy - (cal.height_px - 1) / 2)
    swapped = np.hypot(cal.cx - (cal.height_px - 1) / 2, cal.cy - (cal.width_px - 1) / 2)
    return bool(direct > 10.0 and swapped < direct / 3)


def _odometry_report(
    recording: Recording, topic: str | None, tf: TfTree, base_frame: str
) -> OdometryReport | None:
    if topic is None:
        return None
    first = recording.first_message(topic)
    frame_id, child = "", ""
    if first is not None:
        frame_id = header_of(first.message, topic)[1]
        child = frame_name(str(getattr(first.message, "child_frame_id", "")))
    return OdometryReport(
        topic=topic,
        frame_id=frame_id,
        child_frame_id=child,
        child_is_base=child == base_frame,
        child_connected_to_base=bool(child) and tf.connected(base_frame, child),
    )


def _uses(layout: SessionLayout, odometry: OdometryReport | None) -> list[str]:
    lines = []
    for camera in layout.cameras:
        if camera.detection_topic is not None:
            lines.append(
                f"landmark observations of {camera.name!r}: {camera.detection_topic}"
                " (recorded AprilTag detections)"
            )
        elif camera.image_topic is not None:
            lines.append(f"images of {camera.name!r} to detect codes in: {camera.image_topic}")
        source = camera.info_topic if camera.calibration is not None else "none (--camera-info)"
        lines.append(f"calibration of {camera.name!r}: {source}")
    if odometry is not None:
        lines.append(
            f"odometry between poses: {odometry.topic} ({odometry.frame_id} ->"
            f" {odometry.child_frame_id})"
        )
    else:
        lines.append("odometry: none (poses are linked only through landmarks)")
    lines.append(
        "online poses to compare with: "
        + (", ".join(layout.online_topics) if layout.online_topics else "none")
    )
    lines.append(f"camera mounting: tf from {layout.base_frame!r}")
    return lines


def _unused_topics(
    recording: Recording, layout: SessionLayout, tf_topics: list[str]
) -> list[Finding]:
    used = set(tf_topics) | set(layout.online_topics)
    if layout.odom_topic is not None:
        used.add(layout.odom_topic)
    for c in layout.cameras:
        used.update(t for t in (c.image_topic, c.detection_topic, c.info_topic) if t is not None)
    return [
        info(
            "unused_topic",
            f"topic {name!r} ({row.msg_type}) is not used",
            name,
            msg_type=row.msg_type,
        )
        for name, row in sorted(recording.topics.items())
        if name not in used
    ]


def inspect_recording(
    path: Path, choice: TopicChoice | None = None, *, timing: bool = True
) -> InspectReport:
    """Open a recording and describe what qrgraph finds and would use in it.

    ``choice`` overrides what :func:`~qrgraph.io.session.discover` finds. Reads the tf
    topics, one message of each camera and CameraInfo topic, and the recorded detections;
    images are counted from the file indexes, never decoded. With ``timing``, the header
    stamps of the camera, odometry and online pose topics are read too (from the CDR bytes,
    see :func:`~qrgraph.io.timing.check_timing`).
    """
    recording = open_recording(Path(path))
    tf = TfTree.from_recording(recording)
    layout = discover(recording, choice, tf=tf)
    stats = _detection_stats(recording, layout.cameras)
    cameras = tuple(
        _camera_report(
            c, tf, layout.base_frame, recording, stats.get(c.detection_topic or "", None)
        )
        for c in layout.cameras
    )
    odometry = _odometry_report(recording, layout.odom_topic, tf, layout.base_frame)
    timing_report = check_timing(recording, layout) if timing else None
    findings = [*recording.findings, *layout.findings]
    for report in cameras:
        findings.extend(_camera_findings(report, layout.base_frame))
    if odometry is not None and not (odometry.child_is_base or odometry.child_connected_to_base):
        findings.append(
            warning(
                "odometry_child_not_linked",
                f"odometry {odometry.topic!r}: its child frame {odometry.child_frame_id!r} is not"
                f" {layout.base_frame!r} and tf does not link them",
                odometry.topic,
                child_frame=odometry.child_frame_id,
                base_frame=layout.base_frame,
            )
        )
    findings.extend(_unused_topics(recording, layout, recording.topics_of_type(TF_MESSAGE)))
    topics = tuple(
        TopicRow(
            name=t.name,
            msg_type=t.msg_type,
            message_count=t.message_count,
            rate_hz=_rate(t.message_count, t.first_ns, t.last_ns),
        )
        for t in sorted(recording.topics.values())
    )
    return InspectReport(
        path=recording.path,
        files=recording.files,
        start_ns=recording.start_ns,
        duration_ns=recording.duration_ns,
        topics=topics,
        layout=layout,
        cameras=cameras,
        odometry=odometry,
        uses=tuple(_uses(layout, odometry)),
        findings=tuple(findings),
        damage=recording.damage,
        timing=timing_report,
    )


# --------------------------------------------------------------------------- formatting


def _format_calibration(cal: CameraCalibration | None) -> list[str]:
    if cal is None:
        return ["    calibration: none"]
    D = " ".join(f"{v:.6g}" for v in cal.D)
    return [
        f"    calibration: {cal.width_px}x{cal.height_px} px, {cal.distortion_model}",
        f"      fx {cal.fx:.3f}  fy {cal.fy:.3f}  cx {cal.cx:.3f}  cy {cal.cy:.3f}",
        f"      D [{D}]",
    ]


def _format_camera(report: CameraReport, base_frame: str) -> list[str]:
    camera = report.camera
    lines = [f"  {camera.name}:"]
    if camera.image_topic is not None:
        lines.append(
            f"    images: {camera.image_topic} ({camera.image_type}, {report.message_count}"
            " messages)"
        )
    if camera.detection_topic is not None:
        ids = ", ".join(report.distinct_ids or ())
        lines.append(
            f"    detections: {camera.detection_topic}: {report.detection_count} detections of"
            f" {len(report.distinct_ids or ())} ids [{ids}]"
        )
    lines.append(f"    CameraInfo: {camera.info_topic or 'none'}")
    lines.extend(_format_calibration(camera.calibration))
    if report.t_base_camera is not None:
        x, y, z = (float(v) for v in report.t_base_camera)
        link = f"static, {base_frame}->{camera.frame_id} translation [{x:.4f}, {y:.4f}, {z:.4f}] m"
    elif report.connected_to_base:
        link = "linked through dynamic tf"
    else:
        link = f"NOT linked to {base_frame}"
    lines.append(f"    frame: {camera.frame_id or '?'} ({link})")
    return lines


def _format_duration(duration_ns: int) -> str:
    return f"{duration_ns * 1e-9:.3f} s"


def format_inspect(report: InspectReport) -> str:
    """The text ``qrgraph inspect`` prints."""
    lines = [f"recording: {report.path}"]
    if len(report.files) > 1 or report.files[0] != report.path:
        lines.extend(f"  file: {f}" for f in report.files)
    start = "-" if report.start_ns is None else format_stamp(report.start_ns, None)
    lines.append(f"start (log time): {start}, duration: {_format_duration(report.duration_ns)}")
    if report.damage.damaged:
        lines.append(f"damage: {report.damage.summary()} (details under warnings)")
    lines.append("topics:")
    width = max((len(t.name) for t in report.topics), default=0)
    for t in report.topics:
        rate = "" if t.rate_hz is None else f"  {t.rate_hz:.2f} Hz"
        lines.append(f"  {t.name:<{width}}  {t.msg_type}  {t.message_count} msgs{rate}")
    lines.append("cameras:" if report.cameras else "cameras: none")
    for camera in report.cameras:
        lines.extend(_format_camera(camera, report.layout.base_frame))
    odo = report.odometry
    if odo is None:
        lines.append("odometry: none")
    else:
        relation = (
            "is the base frame"
            if odo.child_is_base
            else "linked to the base frame by tf"
            if odo.child_connected_to_base
            else "NOT linked to the base frame"
        )
        lines.append(
            f"odometry: {odo.topic} ({odo.frame_id} -> {odo.child_frame_id}; child {relation})"
        )
    online = ", ".join(report.layout.online_topics) or "none"
    lines.append(f"online poses: {online}")
    lines.append(f"tf frames: {', '.join(report.layout.tf_frames) or 'none'}")
    if report.timing is not None:
        lines.extend(format_timing(report.timing))
    lines.append("qrgraph will use:")
    lines.extend(f"  {line}" for line in report.uses)
    notes = [f.message for f in report.findings if f.severity == "info"]
    warnings = [f.message for f in report.findings if f.severity != "info"]
    if notes:
        lines.append("notes:")
        lines.extend(f"  - {note}" for note in notes)
    if warnings:
        lines.append("warnings:")
        lines.extend(f"  - {w}" for w in warnings)
    return "\n".join(lines) + "\n"
