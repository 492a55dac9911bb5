"""What qrgraph will use in a recording: cameras, odometry, online poses, tf.

:func:`discover` finds the topics by message type, pairs each image or detection topic with
its CameraInfo topic, and checks every override against the recording, so that a mistyped
topic name fails loudly instead of producing an empty run. :func:`require_observations`,
:func:`require_calibrations` and :func:`require_camera_frames` raise when a run cannot go on.
:func:`inspect_recording` and :func:`format_inspect` report it all for ``qrgraph inspect``,
with the damage counts and the time problems (:mod:`qrgraph.io.timing`), streaming the
recording without decoding any image.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import RecordingError
from qrgraph.geometry import BASE_FRAME
from qrgraph.io.recording import DamageReport, open_recording
from qrgraph.io.ros import (
    APRILTAG_DETECTIONS,
    CAMERA_INFO,
    IMAGE,
    IMAGE_TYPES,
    ODOMETRY,
    POSE_STAMPED,
    POSE_WITH_COVARIANCE_STAMPED,
    TF_MESSAGE,
    calibration_from_camera_info,
    decode_image,
    frame_name,
    header_of,
    recorded_frames,
)
from qrgraph.io.tf import TfTree
from qrgraph.io.timing import TimingReport, check_timing, format_timing
from qrgraph.types import Camera, CameraCalibration

if TYPE_CHECKING:
    from qrgraph.io.recording import Recording

F64 = npt.NDArray[np.float64]

ONLINE_TYPES: Final = (POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED)
_NAMESPACE_SUFFIXES: Final = frozenset(
    {
        "image_raw",
        "image_rect",
        "image_rect_raw",
        "image_rect_color",
        "image_color",
        "image_mono",
        "image",
        "compressed",
        "tags",
        "detections",
        "tag_detections",
        "camera_info",
    }
)
CORNER_MARGIN_PX: Final = 2.0
"""How far (px) a recorded corner may lie outside the image before ``inspect`` warns."""
_NOT_LOCALIZATION: Final = ("goal",)
"""Pose topics named like this (``/goal_pose``) are commands, not pose estimates."""
NO_CALIBRATION: Final = "; the camera has no calibration"
"""Ends the warning about a CameraInfo that gives no calibration (after what is wrong)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionLayout:
    """The topics qrgraph uses and the frames tf knows.

    ``cameras`` each have an image or a detection topic (or both) and, when one was found,
    their CameraInfo calibration. ``warnings`` explain what was guessed or left unused.
    """

    cameras: tuple[Camera, ...]
    odom_topic: str | None
    online_topics: tuple[str, ...]
    tf_frames: tuple[str, ...]
    base_frame: str = BASE_FRAME
    warnings: tuple[str, ...] = ()


def topic_namespace(topic: str) -> str:
    """``/cam0`` for ``/cam0/image_raw/compressed``, ``/cam0/tags`` or ``/cam0/camera_info``."""
    parts = [p for p in topic.split("/") if p]
    while len(parts) > 0 and parts[-1] in _NAMESPACE_SUFFIXES:
        parts.pop()
    return "/" + "/".join(parts)


def _check_override(
    recording: Recording, topics: Sequence[str], kind: str, types: Sequence[str]
) -> list[str]:
    present = recording.topics_of_type(*types)
    for topic in topics:
        info = recording.topics.get(topic)
        if info is None or info.msg_type not in types:
            found = "is not in" if info is None else f"has type {info.msg_type!r} in"
            msg = (
                f"{kind} topic {topic!r} {found} {recording.path}; {kind} topics present"
                f" ({', '.join(types)}): {present}"
            )
            raise RecordingError(msg)
    return list(topics)


def _image_preference(recording: Recording, topic: str) -> tuple[bool, bool, str]:
    """Sort key: unrectified before rectified, raw Image before compressed, then name."""
    return "rect" in topic, recording.topics[topic].msg_type != IMAGE, topic


class _Discovery:
    """State of one :func:`discover` call."""

    def __init__(self, recording: Recording, base_frame: str) -> None:
        self.recording = recording
        self.base_frame = base_frame
        self.warnings: list[str] = []
        self._frames: dict[str, str] = {}

    def frame_of(self, topic: str) -> str:
        """Header frame id of the topic's first message ("" when it has none)."""
        if topic not in self._frames:
            first = self.recording.first_message(topic)
            self._frames[topic] = "" if first is None else header_of(first.message, topic)[1]
        return self._frames[topic]

    def group(self, image_topics: list[str], detection_topics: list[str]) -> dict[str, list[str]]:
        """Camera data topics by namespace; one image topic per namespace is kept."""
        groups: dict[str, list[str]] = {}
        images: dict[str, list[str]] = {}
        for topic in image_topics:
            images.setdefault(topic_namespace(topic), []).append(topic)
        for namespace, topics in images.items():
            ranked = sorted(topics, key=lambda t: _image_preference(self.recording, t))
            groups.setdefault(namespace, []).append(ranked[0])
            if len(ranked) > 1:
                self.warnings.append(
                    f"camera namespace {namespace!r} has {len(ranked)} image topics; using"
                    f" {ranked[0]!r}, not {ranked[1:]} (choose with --image-topic)"
                )
        for topic in detection_topics:
            groups.setdefault(topic_namespace(topic), []).append(topic)
        return groups

    def pair(
        self,
        groups: dict[str, list[str]],
        info_topics: list[str],
        explicit: Mapping[str, str],
    ) -> dict[str, str | None]:
        """CameraInfo topic of each namespace: explicit, by namespace, else by frame_id."""
        pairs: dict[str, str | None] = {}
        free = list(info_topics)
        for namespace, topics in groups.items():
            chosen = next((explicit[t] for t in topics if t in explicit), None)
            if chosen is None:
                chosen = next((i for i in free if topic_namespace(i) == namespace), None)
            pairs[namespace] = chosen
            if chosen in free:
                free.remove(chosen)
        for namespace, topics in groups.items():
            if pairs[namespace] is not None:
                continue
            frame = self.frame_of(topics[0])
            # A free CameraInfo first; one camera's may serve several of its topics.
            candidates = [*free, *(i for i in info_topics if i not in free)]
            match = next((i for i in candidates if frame and self.frame_of(i) == frame), None)
            pairs[namespace] = match
            if match in free:
                free.remove(match)
        self.warnings.extend(
            f"CameraInfo topic {topic!r} pairs with no image or detection topic (unused)"
            for topic in free
        )
        return pairs

    def calibration(self, info_topic: str, *, rectified: bool) -> CameraCalibration | None:
        first = self.recording.first_message(info_topic)
        if first is None:
            self.warnings.append(f"CameraInfo topic {info_topic!r} has no messages")
            return None
        try:
            return calibration_from_camera_info(first.message, info_topic, rectified=rectified)
        except RecordingError as err:
            self.warnings.append(f"{err}{NO_CALIBRATION}")
            return None

    def camera(self, name: str, topics: list[str], info_topic: str | None) -> Camera:
        recording = self.recording
        image_topic = next((t for t in topics if recording.topics[t].msg_type in IMAGE_TYPES), None)
        detection_topic = next(
            (t for t in topics if recording.topics[t].msg_type == APRILTAG_DETECTIONS), None
        )
        rectified = image_topic is not None and "rect" in image_topic
        calibration = None
        if info_topic is None:
            self.warnings.append(
                f"camera {name!r} ({', '.join(topics)}) has no CameraInfo topic (CameraInfo"
                f" topics present: {recording.topics_of_type(CAMERA_INFO)}); give its"
                " calibration with --camera-info FILE"
            )
        else:
            calibration = self.calibration(info_topic, rectified=rectified)
        frame_id = self.frame_of(topics[0])
        if calibration is not None and calibration.frame_id != frame_id:
            self.warnings.append(
                f"camera {name!r}: {topics[0]!r} is in frame {frame_id!r} but {info_topic!r}"
                f" in {calibration.frame_id!r}; using {frame_id or calibration.frame_id!r}"
            )
            frame_id = frame_id or calibration.frame_id
        return Camera(
            name=name,
            frame_id=frame_id,
            image_topic=image_topic,
            image_type=None if image_topic is None else recording.topics[image_topic].msg_type,
            detection_topic=detection_topic,
            info_topic=info_topic,
            calibration=calibration,
        )

    def odometry(self, override: str | None) -> str | None:
        recording = self.recording
        if override == "":
            return None
        if override is not None:
            return _check_override(recording, [override], "odometry", [ODOMETRY])[0]
        found = recording.topics_of_type(ODOMETRY)
        if not found:
            return None
        if "/odom" in found:
            return "/odom"
        chosen = max(found, key=lambda t: (recording.topics[t].message_count, t))
        if len(found) > 1:
            self.warnings.append(
                f"several odometry topics {found}; using {chosen!r}, which has the most"
                " messages (choose with --odom-topic)"
            )
        return chosen

    def online(self, override: Sequence[str] | None) -> list[str]:
        if override is not None:
            return _check_override(self.recording, override, "online pose", ONLINE_TYPES)
        chosen = []
        for topic in self.recording.topics_of_type(*ONLINE_TYPES):
            if any(word in topic.rsplit("/", 1)[-1] for word in _NOT_LOCALIZATION):
                self.warnings.append(f"pose topic {topic!r} looks like a command; not used")
            else:
                chosen.append(topic)
        return chosen


def _camera_names(groups: dict[str, list[str]]) -> dict[str, str]:
    short = {ns: ns.rsplit("/", 1)[-1] or "camera" for ns in groups}
    counts = {name: list(short.values()).count(name) for name in short.values()}
    return {
        ns: name if counts[name] == 1 else (ns.strip("/").replace("/", "_") or "camera")
        for ns, name in short.items()
    }


def discover(
    recording: Recording,
    *,
    image_topics: Sequence[str] | None = None,
    info_topics: Sequence[str] | Mapping[str, str] | None = None,
    detection_topics: Sequence[str] | None = None,
    odom_topic: str | None = None,
    online_topics: Sequence[str] | None = None,
    base_frame: str = BASE_FRAME,
    tf: TfTree | None = None,
    calibrations: Mapping[str, CameraCalibration] | None = None,
) -> SessionLayout:
    """Find the cameras, odometry and online pose topics of a recording.

    Each ``*_topics`` argument, when given, replaces what would be found by message type;
    every topic named must exist with the right type. ``info_topics`` is either the CameraInfo
    topics to pair from, or a mapping from image/detection topic to its CameraInfo topic.
    ``odom_topic=""`` means no odometry. ``tf`` saves reading the tf topics again.
    ``calibrations`` replaces the recorded calibration of the cameras it names (a
    ``--camera-info FILE``); the key ``""`` names the only camera.
    """
    state = _Discovery(recording, frame_name(base_frame))
    images = (
        recording.topics_of_type(*IMAGE_TYPES)
        if image_topics is None
        else _check_override(recording, image_topics, "image", IMAGE_TYPES)
    )
    detections = (
        recording.topics_of_type(APRILTAG_DETECTIONS)
        if detection_topics is None
        else _check_override(recording, detection_topics, "detection", [APRILTAG_DETECTIONS])
    )
    explicit: Mapping[str, str] = info_topics if isinstance(info_topics, Mapping) else {}
    infos = recording.topics_of_type(CAMERA_INFO)
    if isinstance(info_topics, Mapping):
        _check_override(recording, list(info_topics.values()), "CameraInfo", [CAMERA_INFO])
        _check_override(recording, list(info_topics), "image or detection", _DATA_TYPES)
    elif info_topics is not None:
        infos = _check_override(recording, info_topics, "CameraInfo", [CAMERA_INFO])
    groups = state.group(images, detections)
    pairs = state.pair(groups, infos, explicit)
    names = _camera_names(groups)
    cameras = tuple(
        state.camera(names[ns], topics, pairs[ns]) for ns, topics in sorted(groups.items())
    )
    if calibrations:
        cameras = _override_calibrations(cameras, calibrations, state.warnings)
    if not cameras:
        state.warnings.append(
            f"{recording.path} has no image ({', '.join(IMAGE_TYPES)}) or detection"
            f" ({APRILTAG_DETECTIONS}) topic"
        )
    tf = TfTree.from_recording(recording) if tf is None else tf
    if not tf.has_frame(state.base_frame):
        state.warnings.append(
            f"tf has no frame {state.base_frame!r}; frames present: {sorted(tf.frames())}"
        )
    return SessionLayout(
        cameras=cameras,
        odom_topic=state.odometry(odom_topic),
        online_topics=tuple(state.online(online_topics)),
        tf_frames=tuple(sorted(tf.frames())),
        base_frame=state.base_frame,
        warnings=(*tf.warnings, *state.warnings),
    )


_DATA_TYPES: Final = (*IMAGE_TYPES, APRILTAG_DETECTIONS)


# --------------------------------------------------------------------------- requirements


def require_observations(layout: SessionLayout, recording: Recording) -> None:
    """Raise :class:`RecordingError` unless some camera has images or detections to read.

    The message names the types looked for and every topic present, with its type and count.
    """
    topics = [t for c in layout.cameras for t in (c.image_topic, c.detection_topic) if t]
    counts = {t: recording.topics[t].message_count for t in topics if t in recording.topics}
    if any(counts.values()):
        return
    present = [
        f"{name} ({info.msg_type}, {info.message_count} msgs)"
        for name, info in sorted(recording.topics.items())
    ]
    wanted = f"images ({', '.join(IMAGE_TYPES)}) or detections ({APRILTAG_DETECTIONS})"
    if topics:
        msg = (
            f"{recording.path} has no {wanted}: its camera topics {sorted(counts)} have no"
            f" messages; topics present: {present}"
        )
    else:
        msg = f"{recording.path} has no topic of {wanted}; topics present: {present}"
    raise RecordingError(msg)


def require_calibrations(layout: SessionLayout, *, one: bool = False) -> None:
    """Raise :class:`RecordingError` naming the cameras that have no calibration, and why.

    A camera is calibrated by its CameraInfo topic or by ``--camera-info FILE`` (a ROS
    camera_info YAML, see :func:`discover`'s ``calibrations``). With ``one``, raise only when
    no camera has a calibration (refine leaves the others out, with a warning).
    """
    lacking = [c for c in layout.cameras if c.calibration is None]
    if not lacking or (one and len(lacking) < len(layout.cameras)):
        return
    described = [
        f"{c.name!r} ({c.image_topic or c.detection_topic}; CameraInfo {c.info_topic or 'none'}"
        + "".join(
            f": {w.removeprefix(f'{c.info_topic}: ').removesuffix(NO_CALIBRATION)}"
            for w in layout.warnings
            if c.info_topic and w.startswith(f"{c.info_topic}: ")
        )
        + ")"
        for c in lacking
    ]
    msg = (
        f"cameras without a calibration: {', '.join(described)}; give each a calibration with"
        " --camera-info FILE (a ROS camera_info YAML; CAMERA=FILE when there are several"
        " cameras)"
    )
    raise RecordingError(msg)


def require_image_sizes(recording: Recording, layout: SessionLayout) -> None:
    """Raise :class:`RecordingError` when a camera's images are not its calibration's size.

    The first image of each calibrated camera is decoded and compared with the calibration's
    width and height (a calibration of another resolution puts every ray wrong; CameraInfo
    binning and ROI are not applied). A first image that cannot be decoded is left to the
    detector, which skips and counts such frames.
    """
    for camera in layout.cameras:
        cal = camera.calibration
        if camera.image_topic is None or cal is None:
            continue
        first = recording.first_message(camera.image_topic)
        if first is None:
            continue
        try:
            height, width = decode_image(first.message, first.msg_type, camera.image_topic).shape
        except RecordingError:
            continue
        if (width, height) == (cal.width_px, cal.height_px):
            continue
        msg = (
            f"camera {camera.name!r}: the images on {camera.image_topic!r} are {width}x{height}"
            f" (width x height), but its calibration is for {cal.width_px}x{cal.height_px};"
            " give the calibration of this resolution with --camera-info [CAMERA=]FILE"
            " (CameraInfo binning and ROI are not applied)"
        )
        raise RecordingError(msg)


def require_camera_frames(layout: SessionLayout, tf: TfTree) -> None:
    """Raise :class:`RecordingError` unless tf links every camera's frame to the base frame.

    The message names the camera, its frame, the base frame and the frames tf has.
    """
    base = layout.base_frame
    frames = sorted(tf.frames())
    for camera in layout.cameras:
        frame = camera.frame_id
        if frame == base:
            continue
        if not frame:
            problem = "has no frame_id in its messages"
        elif not tf.has_frame(frame):
            problem = f"is in frame {frame!r}, which is not in tf"
        elif not tf.has_frame(base):
            problem = f"is in frame {frame!r}, but tf has no base frame {base!r}"
        elif not tf.connected(base, frame):
            problem = f"is in frame {frame!r}, which tf does not link to {base!r}"
        else:
            continue
        msg = (
            f"camera {camera.name!r} {problem}; the camera mounting T_{base}_{frame or 'cam'}"
            f" is needed (base frame {base!r}); tf frames present: {frames}"
        )
        raise RecordingError(msg)


def _override_calibrations(
    cameras: tuple[Camera, ...],
    calibrations: Mapping[str, CameraCalibration],
    warnings: list[str],
) -> tuple[Camera, ...]:
    names = [c.name for c in cameras]
    wanted = dict(calibrations)
    if "" in wanted:
        if len(cameras) != 1:
            msg = f"--camera-info without a camera name needs one camera; cameras: {names}"
            raise RecordingError(msg)
        wanted[names[0]] = wanted.pop("")
    unknown = sorted(set(wanted) - set(names))
    if unknown:
        msg = f"--camera-info names cameras {unknown} that are not in the recording;"
        msg += f" cameras: {names}"
        raise RecordingError(msg)
    out = []
    for camera in cameras:
        calibration = wanted.get(camera.name)
        if calibration is None:
            out.append(camera)
            continue
        if camera.info_topic is not None:
            warnings.append(
                f"camera {camera.name!r}: the given calibration replaces {camera.info_topic!r}"
            )
        warnings[:] = [w for w in warnings if not w.startswith(f"camera {camera.name!r} (")]
        calibration = replace(calibration, frame_id=camera.frame_id or calibration.frame_id)
        out.append(replace(camera, calibration=calibration))
    return tuple(out)


# --------------------------------------------------------------------------- inspect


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

    ``damage`` counts what could not be read; ``timing`` holds the time problems (None when
    they were not checked).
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
    warnings: tuple[str, ...]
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
            "warnings": list(self.warnings),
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


def _camera_warnings(report: CameraReport, base_frame: str) -> list[str]:
    camera, cal = report.camera, report.camera.calibration
    out = []
    if not report.connected_to_base:
        out.append(
            f"camera {camera.name!r}: tf does not link its frame {camera.frame_id!r} to"
            f" {base_frame!r}"
        )
    if cal is None:
        return out
    name = f"camera {camera.name!r}"
    size = f"{cal.width_px}x{cal.height_px} (width x height) of {camera.info_topic!r}"
    if report.corners_outside and report.corner_span_uv is not None:
        u_min, u_max, v_min, v_max = report.corner_span_uv
        out.append(
            f"{name}: {report.corners_outside} of {report.detection_count} detections have"
            f" corners outside the CameraInfo image size {size}; corners span u {u_min:.1f}"
            f" to {u_max:.1f}, v {v_min:.1f} to {v_max:.1f}"
        )
    if not (-0.5 <= cal.cx <= cal.width_px - 0.5 and -0.5 <= cal.cy <= cal.height_px - 0.5):
        out.append(
            f"{name}: the principal point ({cal.cx:.1f}, {cal.cy:.1f}) lies outside the"
            f" CameraInfo image size {size}"
        )
    if _size_looks_swapped(cal):
        out.append(
            f"{name}: the principal point ({cal.cx:.1f}, {cal.cy:.1f}) is near the centre of a"
            f" {cal.height_px}x{cal.width_px} image, not of the CameraInfo image size {size};"
            " width and height look swapped"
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


def _unused_topics(recording: Recording, layout: SessionLayout, tf_topics: list[str]) -> list[str]:
    used = set(tf_topics) | set(layout.online_topics)
    if layout.odom_topic is not None:
        used.add(layout.odom_topic)
    for c in layout.cameras:
        used.update(t for t in (c.image_topic, c.detection_topic, c.info_topic) if t is not None)
    return [
        f"topic {name!r} ({info.msg_type}) is not used"
        for name, info in sorted(recording.topics.items())
        if name not in used
    ]


def inspect_recording(
    path: Path,
    *,
    image_topics: Sequence[str] | None = None,
    info_topics: Sequence[str] | Mapping[str, str] | None = None,
    detection_topics: Sequence[str] | None = None,
    odom_topic: str | None = None,
    online_topics: Sequence[str] | None = None,
    base_frame: str = BASE_FRAME,
    calibrations: Mapping[str, CameraCalibration] | None = None,
    timing: bool = True,
) -> InspectReport:
    """Open a recording and describe what qrgraph finds and would use in it.

    The topic overrides are those of :func:`discover`. Reads the tf topics, one message of
    each camera and CameraInfo topic, and the recorded detections; images are counted from
    the file indexes, never decoded. With ``timing``, the header stamps of the camera,
    odometry and online pose topics are read too (from the CDR bytes, see
    :func:`~qrgraph.io.timing.check_timing`).
    """
    recording = open_recording(Path(path))
    tf = TfTree.from_recording(recording)
    layout = discover(
        recording,
        image_topics=image_topics,
        info_topics=info_topics,
        detection_topics=detection_topics,
        odom_topic=odom_topic,
        online_topics=online_topics,
        base_frame=base_frame,
        tf=tf,
        calibrations=calibrations,
    )
    stats = _detection_stats(recording, layout.cameras)
    cameras = tuple(
        _camera_report(
            c, tf, layout.base_frame, recording, stats.get(c.detection_topic or "", None)
        )
        for c in layout.cameras
    )
    odometry = _odometry_report(recording, layout.odom_topic, tf, layout.base_frame)
    timing_report = check_timing(recording, layout) if timing else None
    warnings = [*recording.warnings, *layout.warnings]
    for report in cameras:
        warnings.extend(_camera_warnings(report, layout.base_frame))
    if odometry is not None and not (odometry.child_is_base or odometry.child_connected_to_base):
        warnings.append(
            f"odometry {odometry.topic!r}: its child frame {odometry.child_frame_id!r} is not"
            f" {layout.base_frame!r} and tf does not link them"
        )
    warnings.extend(_unused_topics(recording, layout, recording.topics_of_type(TF_MESSAGE)))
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
        warnings=tuple(warnings),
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
    start = "-" if report.start_ns is None else f"{report.start_ns} ns"
    lines.append(f"start: {start}, duration: {_format_duration(report.duration_ns)}")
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
    if report.warnings:
        lines.append("warnings:")
        lines.extend(f"  - {w}" for w in report.warnings)
    return "\n".join(lines) + "\n"
