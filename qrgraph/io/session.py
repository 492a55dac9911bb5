"""What qrgraph will use in a recording: cameras, odometry, online poses, tf.

:func:`discover` finds the topics by message type, pairs each image or detection topic with
its CameraInfo topic, and checks every override against the recording, so that a mistyped
topic name fails loudly instead of producing an empty run. :func:`require_observations`,
:func:`require_calibrations` and :func:`require_camera_frames` raise when a run cannot go on.
What it guessed, chose or found wrong is a :class:`~qrgraph.types.Finding` each
(:attr:`SessionLayout.findings`); :mod:`qrgraph.io.inspect` reports it all.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import RecordingError
from qrgraph.geometry import BASE_FRAME
from qrgraph.io.ros import (
    APRILTAG_DETECTIONS,
    CAMERA_INFO,
    IMAGE,
    IMAGE_TYPES,
    ODOMETRY,
    POSE_STAMPED,
    POSE_WITH_COVARIANCE_STAMPED,
    calibration_from_camera_info,
    decode_image,
    frame_name,
    header_of,
)
from qrgraph.io.tf import TfTree
from qrgraph.types import Camera, CameraCalibration, info, of_kind, warning

if TYPE_CHECKING:
    from qrgraph.io.recording import Recording
    from qrgraph.types import Finding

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
_NOT_LOCALIZATION: Final = ("goal",)
"""Pose topics named like this (``/goal_pose``) are commands, not pose estimates."""
NO_CALIBRATION: Final = "; the camera has no calibration"
"""Ends the warning about a CameraInfo that gives no calibration (after what is wrong)."""
CAMERA_INFO_UNUSABLE: Final = "camera_info_unusable"
"""Kind of the warning about a CameraInfo topic (its subject) that gives no calibration."""
CAMERA_WITHOUT_CAMERA_INFO: Final = "camera_without_camera_info"
"""Kind of the warning about a camera (its subject) that has no CameraInfo topic."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionLayout:
    """The topics qrgraph uses and the frames tf knows.

    ``cameras`` each have an image or a detection topic (or both) and, when one was found,
    their CameraInfo calibration. ``findings`` explain what was guessed, chosen or left
    unused (information) and what is missing or inconsistent (warnings).
    """

    cameras: tuple[Camera, ...]
    odom_topic: str | None
    online_topics: tuple[str, ...]
    tf_frames: tuple[str, ...]
    base_frame: str = BASE_FRAME
    findings: tuple[Finding, ...] = ()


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
        row = recording.topics.get(topic)
        if row is None or row.msg_type not in types:
            found = "is not in" if row is None else f"has type {row.msg_type!r} in"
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
        self.findings: list[Finding] = []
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
                self.findings.append(
                    info(
                        "image_topic_chosen",
                        f"camera namespace {namespace!r} has {len(ranked)} image topics; using"
                        f" {ranked[0]!r}, not {ranked[1:]} (choose with --image-topic)",
                        namespace,
                        chosen=ranked[0],
                        others=ranked[1:],
                    )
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
        self.findings.extend(
            info(
                "camera_info_unpaired",
                f"CameraInfo topic {topic!r} pairs with no image or detection topic (unused)",
                topic,
            )
            for topic in free
        )
        return pairs

    def calibration(self, info_topic: str, *, rectified: bool) -> CameraCalibration | None:
        first = self.recording.first_message(info_topic)
        if first is None:
            self.findings.append(
                warning(
                    "camera_info_empty",
                    f"CameraInfo topic {info_topic!r} has no messages",
                    info_topic,
                )
            )
            return None
        try:
            return calibration_from_camera_info(first.message, info_topic, rectified=rectified)
        except RecordingError as err:
            self.findings.append(
                warning(CAMERA_INFO_UNUSABLE, f"{err}{NO_CALIBRATION}", info_topic)
            )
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
            present = recording.topics_of_type(CAMERA_INFO)
            self.findings.append(
                warning(
                    CAMERA_WITHOUT_CAMERA_INFO,
                    f"camera {name!r} ({', '.join(topics)}) has no CameraInfo topic (CameraInfo"
                    f" topics present: {present}); give its calibration with --camera-info FILE",
                    name,
                    topics=list(topics),
                    camera_info_topics=present,
                )
            )
        else:
            calibration = self.calibration(info_topic, rectified=rectified)
        frame_id = self.frame_of(topics[0])
        if calibration is not None and calibration.frame_id != frame_id:
            self.findings.append(
                warning(
                    "camera_frame_mismatch",
                    f"camera {name!r}: {topics[0]!r} is in frame {frame_id!r} but {info_topic!r}"
                    f" in {calibration.frame_id!r}; using {frame_id or calibration.frame_id!r}",
                    name,
                    topic_frame=frame_id,
                    camera_info_frame=calibration.frame_id,
                )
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
            self.findings.append(
                info(
                    "odometry_topic_chosen",
                    f"several odometry topics {found}; using {chosen!r}, which has the most"
                    " messages (choose with --odom-topic)",
                    chosen,
                    candidates=found,
                )
            )
        return chosen

    def online(self, override: Sequence[str] | None) -> list[str]:
        if override is not None:
            return _check_override(self.recording, override, "online pose", ONLINE_TYPES)
        chosen = []
        for topic in self.recording.topics_of_type(*ONLINE_TYPES):
            if any(word in topic.rsplit("/", 1)[-1] for word in _NOT_LOCALIZATION):
                self.findings.append(
                    info(
                        "pose_topic_ignored",
                        f"pose topic {topic!r} looks like a command; not used",
                        topic,
                    )
                )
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


@dataclass(frozen=True, slots=True, kw_only=True)
class TopicChoice:
    """What the user chose over what :func:`discover` finds by message type.

    Each ``*_topics``, when given, replaces what would be found; every topic named must exist
    with the right type. ``info_topics`` is either the CameraInfo topics to pair from, or a
    mapping from image/detection topic to its CameraInfo topic. ``odom_topic=""`` means no
    odometry. ``calibrations`` replaces the recorded calibration of the cameras it names (a
    ``--camera-info FILE``); the key ``""`` names the only camera.
    """

    image_topics: Sequence[str] | None = None
    info_topics: Sequence[str] | Mapping[str, str] | None = None
    detection_topics: Sequence[str] | None = None
    odom_topic: str | None = None
    online_topics: Sequence[str] | None = None
    base_frame: str = BASE_FRAME
    calibrations: Mapping[str, CameraCalibration] | None = None


def discover(
    recording: Recording, choice: TopicChoice | None = None, *, tf: TfTree | None = None
) -> SessionLayout:
    """Find the cameras, odometry and online pose topics of a recording.

    ``choice`` overrides what is found by type (:class:`TopicChoice`); ``tf`` saves reading
    the tf topics again.
    """
    choice = choice or TopicChoice()
    image_topics, info_topics = choice.image_topics, choice.info_topics
    detection_topics, calibrations = choice.detection_topics, choice.calibrations
    base_frame = choice.base_frame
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
        cameras = _override_calibrations(cameras, calibrations, state.findings)
    if not cameras:
        state.findings.append(
            warning(
                "no_camera_topics",
                f"{recording.path} has no image ({', '.join(IMAGE_TYPES)}) or detection"
                f" ({APRILTAG_DETECTIONS}) topic",
                str(recording.path),
            )
        )
    tf = TfTree.from_recording(recording) if tf is None else tf
    if not tf.has_frame(state.base_frame):
        state.findings.append(
            warning(
                "base_frame_not_in_tf",
                f"tf has no frame {state.base_frame!r}; frames present: {sorted(tf.frames())}",
                state.base_frame,
                frames=sorted(tf.frames()),
            )
        )
    return SessionLayout(
        cameras=cameras,
        odom_topic=state.odometry(choice.odom_topic),
        online_topics=tuple(state.online(choice.online_topics)),
        tf_frames=tuple(sorted(tf.frames())),
        base_frame=state.base_frame,
        findings=(*tf.findings, *state.findings),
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
        f"{name} ({row.msg_type}, {row.message_count} msgs)"
        for name, row in sorted(recording.topics.items())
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
    unusable = of_kind(layout.findings, CAMERA_INFO_UNUSABLE)
    described = [
        f"{c.name!r} ({c.image_topic or c.detection_topic}; CameraInfo {c.info_topic or 'none'}"
        + "".join(
            f": {f.message.removeprefix(f'{c.info_topic}: ').removesuffix(NO_CALIBRATION)}"
            for f in unusable
            if c.info_topic and f.subject == c.info_topic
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
    findings: list[Finding],
) -> tuple[Camera, ...]:
    """The cameras with the ``calibrations`` given; ``findings`` learns what was replaced."""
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
            findings.append(
                info(
                    "calibration_replaced",
                    f"camera {camera.name!r}: the given calibration replaces {camera.info_topic!r}",
                    camera.name,
                    camera_info_topic=camera.info_topic,
                )
            )
        findings[:] = [
            f
            for f in findings
            if not (f.kind == CAMERA_WITHOUT_CAMERA_INFO and f.subject == camera.name)
        ]
        calibration = replace(calibration, frame_id=camera.frame_id or calibration.frame_id)
        out.append(replace(camera, calibration=calibration))
    return tuple(out)


# --------------------------------------------------------------------------- inspect
