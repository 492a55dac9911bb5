"""A recording assembled into what the graph needs: detections, cameras, odometry, a Problem.

:func:`open_session` opens the recording, reads tf and finds the topics (:class:`SessionInputs`
carries the CLI's overrides); :func:`read_session` gathers the screened detections, each
camera's calibration and ``T_base_cam``, and ``T_odom_base``; :func:`make_session_problem`
adds the payloads' and the map's priors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Final

import numpy as np

from qrgraph.errors import GraphError, MapError, QrgraphError, RecordingError, shorten
from qrgraph.geometry import make_T, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from qrgraph.io.session import TopicChoice
from qrgraph.types import Finding, Trajectory, format_span, format_stamp, warning

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Mapping, Sequence
    from pathlib import Path

    import numpy.typing as npt

    from qrgraph.graph.association import AssociationChoice
    from qrgraph.graph.motion import MotionPrior
    from qrgraph.graph.observations import CameraModel, OdometryNoise, PriorSettings, Problem
    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.io.tf import TfTree
    from qrgraph.types import Camera, Detection, LandmarkMap


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionInputs(TopicChoice):
    """Where a run reads from: the recording, and the topics and calibrations chosen over it."""

    recording_path: Path


def open_session(inputs: SessionInputs) -> tuple[Recording, SessionLayout, TfTree]:
    """Open a recording, read its tf, and find what qrgraph will use in it.

    An error carries the recording's findings so far (:attr:`QrgraphError.findings`).
    """
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.session import discover, require_image_sizes, require_observations  # noqa: PLC0415
    from qrgraph.io.tf import TfTree  # noqa: PLC0415

    recording = open_recording(inputs.recording_path)
    layout = None
    try:
        tf = TfTree.from_recording(recording)
        layout = discover(recording, inputs, tf=tf)
        require_observations(layout, recording)
        require_image_sizes(recording, layout)
    except QrgraphError as err:  # the damage found so far may be the cause: keep it
        more = () if layout is None else layout.findings
        err.findings = (*recording.findings, *more, *err.findings)
        raise
    return recording, layout, tf


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionData:
    """What :func:`read_session` gathered from a recording.

    ``camera_stamps_ns`` holds the stamps of every frame of each camera, so that frames
    without detections get a pose too. ``detection`` is the detection run's counts
    (``summary.json``'s ``detection``; None for detections given by the caller).
    ``rejected_views`` counts the detections refused as degenerate views, by reason
    (:func:`screen_views`), with the first few in ``rejected_view_examples``.
    ``start_ns`` is the session start (:func:`session_start_ns`), the origin of the times
    that messages and the reports' plots give; None for a session without frames.
    """

    detections: tuple[Detection, ...]
    cameras: dict[str, CameraModel]
    odometry: Trajectory | None
    camera_stamps_ns: dict[str, tuple[int, ...]] = field(default_factory=dict)
    detection: dict[str, object] | None = None
    findings: tuple[Finding, ...] = ()
    rejected_views: dict[str, int] = field(default_factory=dict)
    rejected_view_examples: tuple[str, ...] = ()
    start_ns: int | None = None

    def all_camera_stamps(self) -> list[int]:
        """The stamps of every camera frame read, of the cameras with a calibration."""
        return [t for name in self.cameras for t in self.camera_stamps_ns.get(name, ())]


def camera_stamps(recording: Recording, layout: SessionLayout) -> dict[str, tuple[int, ...]]:
    """The header stamps of every frame of each camera (images or recorded detections)."""
    return {name: tuple(sorted(s)) for name, s in _logged_camera_stamps(recording, layout).items()}


BACKWARDS_REFUSED_FRACTION: Final = 0.5
"""A camera more than this fraction of whose frames step back in stamp is refused."""


def ordered_camera_stamps(
    recording: Recording, layout: SessionLayout
) -> tuple[dict[str, tuple[int, ...]], dict[str, frozenset[int]]]:
    """:func:`camera_stamps` without the frames whose header stamps step back in log order.

    A stamp that goes back is a frame labelled with another's time: solving on it places
    the frame where the odometry was at the wrong time. Both frames of each backward step
    are dropped (a swapped pair is both wrong), and counted in an ``image_stamps_backwards``
    warning on ``recording.findings``; returns the stamps kept and those dropped, per camera.
    A camera that would lose more than half of its frames this way is a
    :class:`RecordingError`: its stamps are not capture times.
    """
    kept: dict[str, tuple[int, ...]] = {}
    dropped: dict[str, frozenset[int]] = {}
    topics = {c.name: c.image_topic or c.detection_topic for c in layout.cameras}
    for name, logged in _logged_camera_stamps(recording, layout).items():
        stamps = np.asarray(logged, dtype=np.int64)
        back = np.flatnonzero(np.diff(stamps) < 0) + 1
        bad = frozenset(stamps[np.union1d(back - 1, back)].tolist())
        kept[name] = tuple(sorted(t for t in logged if t not in bad))
        dropped[name] = bad
        if not back.size:
            continue
        what = f"camera {name!r} ({topics.get(name)}): header stamps go backwards {back.size}"
        if len(bad) > BACKWARDS_REFUSED_FRACTION * len(logged):
            msg = (
                f"{what} times in log order over {len(logged)} frames, so they are not the"
                " frames' capture times and refine would solve on wrong times; fix the"
                " header stamps (qrgraph inspect lists them)"
            )
            raise RecordingError(msg)
        recording.findings.append(
            warning(
                "image_stamps_backwards",
                f"{what} times in log order; the {len(bad)} frames on either side of those"
                f" steps (of {len(logged)}) were dropped, their times being wrong",
                name,
                steps=int(back.size),
                dropped=len(bad),
                frames=len(logged),
            )
        )
    return kept, dropped


def _logged_camera_stamps(recording: Recording, layout: SessionLayout) -> dict[str, list[int]]:
    """The header stamps of every frame of each camera, in log order."""
    from qrgraph.io.ros import header_stamp_ns  # noqa: PLC0415

    topics: dict[str, str] = {}
    for camera in layout.cameras:
        topic = camera.image_topic or camera.detection_topic
        if topic is not None:
            topics[topic] = camera.name
    out: dict[str, list[int]] = {name: [] for name in topics.values()}
    for message in recording.raw_messages(list(topics)) if topics else ():
        stamp = header_stamp_ns(message.data)
        if stamp is not None:
            out[topics[message.topic]].append(stamp)
    return out


def session_start_ns(
    camera_stamps_ns: Mapping[str, Sequence[int]],
    detections: Sequence[Detection],
    cameras: Iterable[str],
) -> int | None:
    """The session start: the stamp of the first frame of the calibrated ``cameras``.

    From their frames' stamps when read, else from their detections (or any detection's);
    None when there are neither. It is the origin of the times that messages give
    (``t=12.345 s``, :func:`~qrgraph.types.format_stamp`) and of the reports' time axes.
    """
    names = set(cameras)
    frames = [t for name in names for t in camera_stamps_ns.get(name, ())]
    if not frames:
        frames = [d.stamp_ns for d in detections if d.camera in names]
    if not frames:
        frames = [d.stamp_ns for d in detections]
    return min(frames) if frames else None


def read_session(
    recording: Recording,
    layout: SessionLayout,
    tf: TfTree,
    detections: Iterable[Detection],
    *,
    camera_stamps_ns: dict[str, tuple[int, ...]] | None = None,
    detection_counts: dict[str, object] | None = None,
) -> SessionData:
    """Detections, cameras (calibration and ``T_base_cam`` from tf) and ``T_odom_base``.

    ``camera_stamps_ns`` are the stamps of every frame of each camera (:func:`camera_stamps`),
    ``detection_counts`` the front end's counts.
    """
    from qrgraph.graph.observations import CameraModel  # noqa: PLC0415
    from qrgraph.io.ros import read_pose_stream  # noqa: PLC0415
    from qrgraph.io.session import require_camera_frames  # noqa: PLC0415

    base_frame = layout.base_frame
    findings: list[Finding] = []
    skipped = (detection_counts or {}).get("frames_skipped") or {}
    if isinstance(skipped, dict) and skipped:
        listed = "; ".join(f"{reason}: {n}" for reason, n in sorted(skipped.items()))
        findings.append(
            warning(
                "frames_unreadable",
                f"{sum(skipped.values())} camera frames skipped, unreadable ({listed})",
                by_reason=dict(skipped),
            )
        )
    dets = tuple(detections)
    calibrated = tuple(camera for camera in layout.cameras if camera.calibration is not None)
    start_ns = session_start_ns(camera_stamps_ns or {}, dets, (c.name for c in calibrated))
    require_camera_frames(replace(layout, cameras=calibrated), tf)
    cameras: dict[str, CameraModel] = {}
    for camera in layout.cameras:
        if camera.calibration is None:
            findings.append(
                warning(
                    "camera_without_calibration",
                    f"camera {camera.name!r} has no calibration; its detections are unused",
                    camera.name,
                )
            )
            continue
        stamp = (
            None if tf.is_static(base_frame, camera.frame_id) else _first_stamp(dets, camera.name)
        )
        T_base_cam = tf.lookup(base_frame, camera.frame_id, stamp, start_ns=start_ns)
        if stamp is not None:
            findings.extend(
                _moving_mount(
                    tf,
                    base_frame,
                    camera,
                    dets,
                    T_base_cam=T_base_cam,
                    stamp_ns=stamp,
                    start_ns=start_ns,
                )
            )
        cameras[camera.name] = CameraModel(
            name=camera.name, calibration=camera.calibration, T_base_cam=T_base_cam
        )
    usable, rejected, examples = screen_views(
        [d for d in dets if d.camera in cameras], cameras, start_ns=start_ns
    )
    odometry = None
    if layout.odom_topic:
        stream = read_pose_stream(recording, layout.odom_topic, start_ns=start_ns)
        stream = without_glitches(stream, layout.odom_topic, recording.findings, start_ns=start_ns)
        odometry = odometry_of_base(stream, tf, base_frame)
    return SessionData(
        detections=usable,
        cameras=cameras,
        odometry=odometry,
        camera_stamps_ns=camera_stamps_ns or {},
        detection=detection_counts,
        findings=tuple(findings),
        rejected_views=rejected,
        rejected_view_examples=examples,
        start_ns=start_ns,
    )


MAX_ODOMETRY_SPEED_M_S: Final = 50.0
"""Faster than this between an odometry pose and its neighbours is a glitch, not motion."""
GLITCH_WINDOW: Final = 5
"""An odometry pose is compared with the median of this many neighbours on each side."""


def without_glitches(
    stream: Trajectory, topic: str, findings: list[Finding], *, start_ns: int | None = None
) -> Trajectory:
    """``stream`` without the poses no motion could reach (a glitch such as x = 1e9).

    A pose farther from the median position of its :data:`GLITCH_WINDOW` neighbours on each
    side than :data:`MAX_ODOMETRY_SPEED_M_S` over the window's time span, plus 1 m, is
    dropped, and counted in an ``odometry_messages_dropped`` warning appended to
    ``findings``. A jump that stays (a reset) is kept: the neighbours past it follow it. Only
    poses next to a step that fast are examined, so a sound stream costs one pass.
    ``start_ns`` is the session start its message gives times from.
    """
    p, t_ns, n = stream.positions_xyz, stream.stamps_ns, len(stream)
    fast = np.flatnonzero(
        np.linalg.norm(np.diff(p, axis=0), axis=1)
        > MAX_ODOMETRY_SPEED_M_S * np.diff(t_ns) * 1e-9 + 1.0
    )
    glitches = []
    for i in np.union1d(fast, fast + 1).tolist():
        lo, hi = max(i - GLITCH_WINDOW, 0), min(i + GLITCH_WINDOW, n - 1)
        reach_m = MAX_ODOMETRY_SPEED_M_S * int(t_ns[hi] - t_ns[lo]) * 1e-9 + 1.0
        if np.linalg.norm(p[i] - np.median(p[lo : hi + 1], axis=0)) > reach_m:
            glitches.append(i)
    if not glitches or len(glitches) * 2 > n:
        return stream
    first = glitches[0]
    findings.append(
        warning(
            "odometry_messages_dropped",
            f"{topic}: {len(glitches)} of {n} messages dropped as outliers, their positions"
            f" beyond any motion (over {MAX_ODOMETRY_SPEED_M_S:g} m/s from their neighbours;"
            f" the first at {format_stamp(int(t_ns[first]), start_ns)}, position"
            f" {p[first].tolist()})",
            topic,
            dropped=len(glitches),
            messages=n,
            first_stamp_ns=int(t_ns[first]),
        )
    )
    keep = np.ones(n, dtype=bool)
    keep[glitches] = False
    return replace(
        stream,
        stamps_ns=t_ns[keep],
        positions_xyz=p[keep],
        orientations_quat_xyzw=stream.orientations_quat_xyzw[keep],
        covariances=None if stream.covariances is None else stream.covariances[keep],
    )


def paired_odometry(session: SessionData, topic: str | None) -> SessionData:
    """The session with odometry message k re-stamped to camera frame k.

    For odometry synchronized with the camera upstream (one message per frame, as an
    approximate-time synchronizer pairs them) whose own stamps are wrong: TagSLAM's
    ``use_approximate_sync`` pairs them this way.
    """
    if session.odometry is None:
        msg = "paired odometry needs an odometry topic; the session has none"
        raise RecordingError(msg)
    frames = sorted(set(session.all_camera_stamps()))
    n = len(session.odometry)
    if len(frames) != n:
        msg = (
            f"paired odometry needs one odometry message per camera frame: {topic} has {n}"
            f" messages, the cameras {len(frames)} frames"
        )
        raise RecordingError(msg)
    odometry = replace(session.odometry, stamps_ns=np.array(frames, dtype=np.int64))
    return replace(session, odometry=odometry)


def associated_odometry(
    session: SessionData,
    association: str,
    topic: str | None,
    problem_of: Callable[[SessionData], Problem],
) -> tuple[SessionData, AssociationChoice | None]:
    """The session with its odometry associated as ``association`` says, and how it was.

    ``auto`` tries paired where it is possible (one message per camera frame) and keeps what
    :func:`~qrgraph.graph.association.choose_association` picks, with an information finding
    saying which. Returns None for the choice without odometry.
    """
    from qrgraph.graph.association import (  # noqa: PLC0415
        AssociationChoice,
        choose_association,
        interval_correlation,
    )
    from qrgraph.graph.solve import SolveSettings  # noqa: PLC0415

    if session.odometry is None and association != "paired":
        return session, None  # paired_odometry refuses paired without odometry
    frames = sorted(set(session.all_camera_stamps()))
    possible = len(frames) == len(session.odometry or ())
    if association != "auto":
        given = paired_odometry(session, topic) if association == "paired" else session
        return given, AssociationChoice(chosen=association, by="flag", paired_possible=possible)
    odometry = session.odometry
    assert odometry is not None  # without it, returned or refused above
    if not possible:
        reason = f"{len(odometry)} messages for {len(frames)} camera frames"
        return session, AssociationChoice(chosen="interpolate", by="auto", reason=reason)
    paired = paired_odometry(session, topic)
    correlation = interval_correlation(odometry.stamps_ns, frames)
    choice = replace(
        choose_association(problem_of(session), problem_of(paired), SolveSettings(), correlation),
        paired_possible=True,
    )
    kept = paired if choice.chosen == "paired" else session
    return replace(kept, findings=(*kept.findings, choice.finding(topic))), choice


def why_none(session: SessionData) -> str:
    """What the detection run and the view screening counted, for a session left with none."""
    parts = []
    counts = session.detection or {}
    if counts:
        parts.append(
            f"{counts.get('frames', 0)} frames detected in, {counts.get('codes_found', 0)} codes"
            f" decoded, {counts.get('detections', 0)} detections"
        )
        for key, what in (
            ("frames_skipped", "frames skipped"),
            ("quad_rejections", "codes rejected"),
            ("payload_rejections", "payloads rejected"),
        ):
            reasons = counts.get(key) or {}
            if isinstance(reasons, dict) and reasons:
                listed = "; ".join(f"{reason}: {n}" for reason, n in sorted(reasons.items()))
                parts.append(f"{what}: {listed}")
    if session.rejected_views:
        listed = "; ".join(f"{r}: {n}" for r, n in sorted(session.rejected_views.items()))
        parts.append(f"views rejected before the graph: {listed}")
    return "; ".join(["", *parts]) if parts else ""


def check_map_seen(
    landmark_map: LandmarkMap | None, seen_ids: Sequence[str], map_name: str | None
) -> list[Finding]:
    """Raise :class:`MapError` when the map lists landmarks and the session sees none of them.

    That is the map of another site, or ids written another way than the detections read
    them; solving on would ignore the map without a word. Returns a finding naming the
    listed landmarks the session does not see, when some are seen (a mistyped id?).
    """
    if landmark_map is None or not landmark_map.landmarks:
        return []
    listed = sorted({lm.landmark_id for lm in landmark_map.landmarks})
    unseen = sorted(set(listed) - set(seen_ids))
    if not unseen:
        return []
    if len(unseen) < len(listed):
        found = warning(
            "map_landmarks_unseen",
            f"{map_name}: {len(unseen)} of its {len(listed)} landmarks"
            f" {'is' if len(unseen) == 1 else 'are'} not seen in the session:"
            f" {_short_ids(unseen)}{' ...' if len(unseen) > 10 else ''} (mistyped ids, or parts of"
            " the site not visited?)",
            str(map_name),
            unseen=unseen,
            listed=len(listed),
        )
        return [found]
    msg = (
        f"{map_name}: none of its {len(listed)} landmarks is seen in the session: it lists ids"
        f" {_short_ids(listed)}{' ...' if len(listed) > 10 else ''}, the detections read"
        f" {_short_ids(seen_ids)}{' ...' if len(seen_ids) > 10 else ''}; give the map of this"
        " site, or write its ids as the detections read them (a QR payload's id, an AprilTag's"
        " number)"
    )
    raise MapError(msg)


def _short_ids(ids: Sequence[str]) -> list[str]:
    """The first 10 of ``ids``, each shortened for a message."""
    return [shorten(i) for i in ids[:10]]


def check_odometry_overlap(session: SessionData, topic: str | None, recording_path: Path) -> None:
    """Raise :class:`RecordingError` when no camera frame lies in the odometry's time span.

    Frames outside the span are bridged by the motion prior; when every frame is, the
    odometry cannot serve at all and the clocks, not the robot, are what is off.
    """
    if session.odometry is None or not len(session.odometry):
        return
    frames = np.array(
        session.all_camera_stamps() or [d.stamp_ns for d in session.detections], dtype=np.int64
    )
    start, end = int(session.odometry.stamps_ns[0]), int(session.odometry.stamps_ns[-1])
    if not frames.size or ((frames >= start) & (frames <= end)).any():
        return
    first, last = int(frames.min()), int(frames.max())
    gap_s = 1e-9 * (first - end if first > end else start - last)
    side = "ends" if first > end else "starts"
    where = "before the first" if first > end else "after the last"
    at = session.start_ns
    msg = (
        f"{recording_path}: none of the {frames.size} camera frames (at"
        f" {format_span(first, last, at)}) lies within the time span of the odometry"
        f" {topic!r} ({format_span(start, end, at)}): it"
        f" {side} {gap_s:.3f} s {where} frame. The camera and odometry clocks disagree, or the"
        " odometry is of another run; fix the header stamps, or solve without odometry"
        " (--odom-topic '')"
    )
    raise RecordingError(msg)


_MAX_EXAMPLES = 20


def screen_views(
    detections: Sequence[Detection],
    cameras: Mapping[str, CameraModel],
    *,
    start_ns: int | None = None,
) -> tuple[tuple[Detection, ...], dict[str, int], tuple[str, ...]]:
    """Detections whose view is usable; counts of the others by reason, and examples.

    Every detection passes :func:`qrgraph.detection.frame.check_views` in its camera's image
    before it reaches the graph, whatever its source (recorded, a file, the detector). The
    examples give times from the session start ``start_ns``.
    """
    from qrgraph.detection.frame import check_views  # noqa: PLC0415

    found: list[tuple[str, str] | None] = [None] * len(detections)
    by_camera: dict[str, list[int]] = {}
    for k, det in enumerate(detections):
        by_camera.setdefault(det.camera, []).append(k)
    for name, ks in by_camera.items():
        cal = cameras[name].calibration
        corners = np.stack([detections[k].corners_px for k in ks])
        for k, reason in zip(ks, check_views(corners, (cal.height_px, cal.width_px)), strict=True):
            found[k] = reason
    counts: dict[str, int] = {}
    examples: list[str] = []
    for det, reason in zip(detections, found, strict=True):
        if reason is None:
            continue
        counts[reason[0]] = counts.get(reason[0], 0) + 1
        if len(examples) < _MAX_EXAMPLES:
            examples.append(
                f"{det.family} {det.landmark_id!r} by {det.camera!r} at"
                f" {format_stamp(det.stamp_ns, start_ns)}:"
                f" {reason[0]} ({reason[1]})"
            )
    kept = tuple(det for det, reason in zip(detections, found, strict=True) if reason is None)
    return kept, counts, tuple(examples)


MOUNT_MOVE_M: Final = 1e-3
MOUNT_TURN_RAD: Final = math.radians(0.1)
"""A camera mount that tf moves by more than this over the session is warned about."""


def _moving_mount(
    tf: TfTree,
    base_frame: str,
    camera: Camera,
    dets: Sequence[Detection],
    *,
    T_base_cam: npt.NDArray[np.float64],
    stamp_ns: int,
    start_ns: int | None,
) -> list[Finding]:
    """A finding when a camera's tf mount, held at ``stamp_ns``, moves during its detections.

    The graph holds one ``T_base_cam`` per camera; a mount on a pan-tilt head, or a tf that
    drifts, is not modelled. The mount is sampled at up to 200 of the camera's stamps. The
    message gives times from the session start ``start_ns``.
    """
    stamps = sorted({d.stamp_ns for d in dets if d.camera == camera.name})
    picked = [stamps[k] for k in np.linspace(0, len(stamps) - 1, min(200, len(stamps))).astype(int)]
    T = np.array([tf.lookup(base_frame, camera.frame_id, t, start_ns=start_ns) for t in picked])
    moved = float(np.max(np.linalg.norm(T[:, :3, 3] - T_base_cam[:3, 3], axis=1)))
    R = np.einsum("ji,njk->nik", T_base_cam[:3, :3], T[:, :3, :3])
    turned = float(np.max(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))))
    if moved <= MOUNT_MOVE_M and turned <= MOUNT_TURN_RAD:
        return []
    note = warning(
        "moving_camera_mount",
        f"camera {camera.name!r}: its mount (tf {base_frame!r} -> {camera.frame_id!r}) is not"
        f" static and moves by up to {1000 * moved:.1f} mm and {math.degrees(turned):.2f} deg"
        f" over the session; the graph holds one mount per camera, the one at"
        f" {format_stamp(stamp_ns, start_ns)} (a moving mount, such as a pan-tilt head, is not"
        " modelled)",
        camera.name,
        moved_m=moved,
        turned_deg=math.degrees(turned),
        stamp_ns=stamp_ns,
    )
    return [note]


def _first_stamp(dets: Iterable[Detection], camera: str) -> int | None:
    return next((d.stamp_ns for d in dets if d.camera == camera), None)


def odometry_of_base(stream: Trajectory, tf: TfTree, base_frame: str) -> Trajectory:
    """``T_odom_base`` from ``T_odom_child``, through tf when the child is not ``base_frame``."""
    child = stream.child_frame_id or base_frame
    if child == base_frame:
        return stream
    if not tf.connected(child, base_frame):
        msg = (
            f"odometry child frame {child!r} has no tf chain to {base_frame!r}; frames present:"
            f" {sorted(tf.frames())}"
        )
        raise RecordingError(msg)
    T_child_base = tf.lookup(child, base_frame)
    positions = np.empty_like(stream.positions_xyz)
    quats = np.empty_like(stream.orientations_quat_xyzw)
    for n in range(len(stream)):
        T = make_T(quat_xyzw_to_matrix(stream.orientations_quat_xyzw[n]), stream.positions_xyz[n])
        T = T @ T_child_base
        positions[n] = T[:3, 3]
        quats[n] = matrix_to_quat_xyzw(T[:3, :3])
    return Trajectory(
        frame_id=stream.frame_id,
        child_frame_id=base_frame,
        stamps_ns=stream.stamps_ns,
        positions_xyz=positions,
        orientations_quat_xyzw=quats,
    )


def make_session_problem(
    session: SessionData,
    landmark_map: LandmarkMap | None,
    *,
    planar: bool | None = None,
    sigma_px: float | None = None,
    odometry_noise: OdometryNoise | None = None,
    prior_settings: PriorSettings | None = None,
    findings: Iterable[Finding] = (),
    motion_prior: MotionPrior | None = None,
) -> tuple[Problem, list[str]]:
    """The graph :class:`~qrgraph.graph.observations.Problem` and the rejected payloads."""
    from qrgraph.detection.payload import payload_facts  # noqa: PLC0415
    from qrgraph.graph.observability import without_unanchored  # noqa: PLC0415
    from qrgraph.graph.observations import landmark_priors, make_problem  # noqa: PLC0415

    dets: Iterable[Detection] = session.detections
    if sigma_px is not None:
        dets = [replace(d, sigma_px=sigma_px) for d in session.detections]
    facts, rejected = payload_facts(session.detections)  # first parsable payload per id
    priors, notes = landmark_priors(landmark_map, facts, prior_settings)
    problem = make_problem(
        dets,
        session.cameras,
        odometry=session.odometry,
        odometry_noise=odometry_noise,
        priors=priors,
        default_size_m=None if landmark_map is None else landmark_map.default_size_m,
        ignore_ids=() if landmark_map is None else landmark_map.ignore_ids,
        camera_stamps_ns=session.all_camera_stamps(),
        planar=planar,
        findings=[*findings, *session.findings, *notes],
        motion_prior=motion_prior,
        start_ns=session.start_ns,
    )
    if landmark_map is not None and landmark_map.default_size_m is not None:
        problem = _with_default_sizes(problem, landmark_map.default_size_m)
    return without_unanchored(problem), rejected


def _with_default_sizes(problem: Problem, default_size_m: float) -> Problem:
    """Landmarks with no stated size take the map's default size as known."""
    from qrgraph.graph.observations import LandmarkPrior  # noqa: PLC0415

    priors = dict(problem.priors)
    for lid in problem.landmark_ids:
        prior = priors.get(lid)
        if prior is None:
            priors[lid] = LandmarkPrior(landmark_id=lid, source="map", size_m=default_size_m)
        elif prior.size_m is None:
            priors[lid] = replace(prior, size_m=default_size_m)
    return replace(problem, priors=priors)


def shifted_session(session: SessionData, offsets_ns: Mapping[str, int]) -> SessionData:
    """``session`` with each camera's detections re-stamped to ``stamp - offset``.

    The stamps are then capture times in the odometry's clock, so the graph interpolates
    odometry there and the trajectory is written at those times.
    """
    dets = tuple(
        replace(d, stamp_ns=d.stamp_ns - offsets_ns.get(d.camera, 0)) for d in session.detections
    )
    stamps = {
        name: tuple(t - offsets_ns.get(name, 0) for t in seen)
        for name, seen in session.camera_stamps_ns.items()
    }
    return replace(session, detections=dets, camera_stamps_ns=stamps)


def offset_search_session(session: SessionData, range_ms: float) -> SessionData:
    """The part of ``session`` a time-offset search over ``±range_ms`` solves in every trial.

    Detections within the range of the odometry's ends are left out, so that every trial has
    the same odometry edges, and only the frames with detections are kept.
    """
    if session.odometry is None or len(session.odometry) < 2:
        msg = (
            "--estimate-time-offset needs odometry to compare image stamps against; the"
            " recording has no odometry topic (pass --odom-topic)"
        )
        raise GraphError(msg)
    margin = round(range_ms * 1e6)
    first, last = int(session.odometry.stamps_ns[0]), int(session.odometry.stamps_ns[-1])
    inner = replace(
        session,
        detections=tuple(
            d for d in session.detections if first + margin <= d.stamp_ns <= last - margin
        ),
        camera_stamps_ns={},
    )
    if not inner.detections:
        msg = (
            f"--estimate-time-offset: no detection lies {range_ms} ms inside the"
            " odometry's time span; shorten the search range"
        )
        raise GraphError(msg)
    return inner
