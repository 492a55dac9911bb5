"""``qrgraph refine``: one recording in, the refined trajectory, map and report out.

The stages are functions from one record to the next: open and discover the recording, read
detections, calibrations, ``T_base_cam`` and odometry (:func:`read_session`), collect priors
from payloads and the map (:func:`make_session_problem`), solve (:mod:`qrgraph.graph`) and
write the outputs atomically (:func:`write_outputs`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from qrgraph.errors import GraphError, MapError, OutputError, RecordingError, require_positive
from qrgraph.geometry import (
    BASE_FRAME,
    MAP_FRAME,
    make_T,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
)
from qrgraph.graph.observability import SPLIT_WARNING, split_landmarks
from qrgraph.graph.observations import PriorSettings
from qrgraph.pipeline import SessionInputs, check_outputs, open_session, payload_facts
from qrgraph.types import Detection, LandmarkMap, Trajectory

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from qrgraph.evaluation.health import CornerResiduals
    from qrgraph.graph.motion import MotionPrior
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.selfcal import SelfCalSettings
    from qrgraph.graph.solve import SolveSettings
    from qrgraph.graph.timeoffset import TimeOffset, TimeOffsetSettings

DetectionSource = Callable[[Any, Any], Iterable[Detection]]
"""A detection front end: ``(recording, layout) -> detections``."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RefineOptions:
    """Options of :func:`refine` (the CLI flags of ``qrgraph refine``).

    ``odom_sigma_m`` and ``odom_sigma_rad`` replace the floors of the odometry noise per
    frame step (:class:`~qrgraph.graph.observations.OdometryNoise`); the parts that grow
    with distance and angle stay. ``odom_association`` is ``interpolate`` (odometry at each
    frame's stamp) or ``paired`` (:func:`paired_odometry`). ``planar`` None holds the base
    level when the odometry is 2D and a landmark position is known
    (:func:`~qrgraph.graph.observations.planar_by_default`).
    """

    map_path: Path | None = None
    planar: bool | None = None
    loss: str = "huber"
    sigma_px: float | None = None
    odom_sigma_m: float | None = None
    odom_sigma_rad: float | None = None
    odom_association: str = "interpolate"
    force: bool = False
    write_mcap: bool = True
    write_report: bool = True
    """``report.html`` with the trajectory, residual and landmark plots (``--no-report``)."""
    selfcal: SelfCalSettings | None = None
    """``--refine-intrinsics``/``--refine-extrinsics`` and their priors; None: held."""
    time_offset: TimeOffsetSettings | None = None
    """``--estimate-time-offset`` and its search; None: image stamps taken as they are."""
    motion_prior: MotionPrior | None = None
    """The motion prior's noise (:mod:`qrgraph.graph.motion`); None: the defaults."""
    motion_prior_mode: str = "auto"
    """``--motion-prior``: ``on`` between every pair of frames no odometry links, ``off``, or
    ``auto``: on when the session has odometry, so that only frames outside its span (or a
    pair it skips) are tied by the prior; off without odometry, where the prior would tie
    every frame (it is a trade there: ``docs/accuracy.md``, "Motion prior")."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionData:
    """What :func:`read_session` gathered from a recording.

    ``rejected_views`` counts the detections refused as degenerate views, by reason
    (:func:`screen_views`), with the first few in ``rejected_view_examples``.
    """

    detections: tuple[Detection, ...]
    cameras: dict[str, Any]
    odometry: Trajectory | None
    camera_stamps_ns: dict[str, tuple[int, ...]] = field(default_factory=dict)
    detection: dict[str, Any] | None = None
    warnings: tuple[str, ...] = ()
    rejected_views: dict[str, int] = field(default_factory=dict)
    rejected_view_examples: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True, kw_only=True)
class RefineResult:
    """The solution, the graph problem and session it solved, the files and the summary."""

    solution: Any
    problem: Any
    session: SessionData
    written: tuple[Path, ...]
    summary: dict[str, Any] = field(default_factory=dict)
    stated_problem: Any = None
    """The first pass's problem, whose priors hold every payload as stated (loosely); None
    when there was no second pass (see :func:`_trusting_payloads`)."""


def detect_session(
    recording: Any,  # noqa: ANN401
    layout: Any,  # noqa: ANN401
    out_dir: Path,
) -> tuple[list[Detection], dict[str, Any]]:
    """The detections of all cameras, and the detection run's counts for ``summary.json``.

    Images go through the detection cache in ``out_dir`` (:func:`detect_cached`), so that an
    interrupted run resumes where it stopped; recorded detections are only converted.
    """
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415
    from qrgraph.detection.detector import DetectSettings, detect_cached  # noqa: PLC0415

    images = any(camera.image_topic is not None for camera in layout.cameras)
    cache_dir = out_dir / CACHE_DIR_NAME if images else None
    run = detect_cached(recording, layout, DetectSettings(), cache_dir)
    report = run.report.to_json()
    keys = ("frames", "frames_skipped", "codes_found", "detections", "cached")
    more = ("quad_rejections", "payload_rejections", "conflicts", "warnings")
    counts = {key: report[key] for key in (*keys, *more)}
    return [row.detection for row in run.rows], counts


def camera_stamps(recording: Any, layout: Any) -> dict[str, tuple[int, ...]]:  # noqa: ANN401
    """The header stamps of every frame of each camera (images or recorded detections)."""
    from qrgraph.io.ros import header_stamp_ns  # noqa: PLC0415

    topics = {c.image_topic or c.detection_topic: c.name for c in layout.cameras}
    topics.pop(None, None)
    out: dict[str, list[int]] = {name: [] for name in topics.values()}
    for message in recording.raw_messages(list(topics)) if topics else ():
        stamp = header_stamp_ns(message.data)
        if stamp is not None:
            out[topics[message.topic]].append(stamp)
    return {name: tuple(sorted(stamps)) for name, stamps in out.items()}


def read_session(
    recording: Any,  # noqa: ANN401
    layout: Any,  # noqa: ANN401
    tf: Any,  # noqa: ANN401
    detections: Iterable[Detection],
    *,
    base_frame: str = BASE_FRAME,
    camera_stamps_ns: dict[str, tuple[int, ...]] | None = None,
    detection_counts: dict[str, Any] | None = None,
) -> SessionData:
    """Detections, cameras (calibration and ``T_base_cam`` from tf) and ``T_odom_base``.

    ``camera_stamps_ns`` are the stamps of every frame of each camera (:func:`camera_stamps`;
    frames without detections get a pose too), ``detection_counts`` the front end's counts.
    """
    from qrgraph.graph.observations import CameraModel  # noqa: PLC0415
    from qrgraph.io.ros import read_pose_stream  # noqa: PLC0415
    from qrgraph.io.session import require_camera_frames  # noqa: PLC0415

    warnings: list[str] = []
    skipped = (detection_counts or {}).get("frames_skipped") or {}
    if skipped:
        listed = "; ".join(f"{reason}: {n}" for reason, n in sorted(skipped.items()))
        warnings.append(f"{sum(skipped.values())} camera frames skipped, unreadable ({listed})")
    dets = tuple(detections)
    calibrated = tuple(camera for camera in layout.cameras if camera.calibration is not None)
    require_camera_frames(replace(layout, cameras=calibrated, base_frame=base_frame), tf)
    cameras: dict[str, CameraModel] = {}
    for camera in layout.cameras:
        if camera.calibration is None:
            warnings.append(f"camera {camera.name!r} has no calibration; its detections are unused")
            continue
        stamp = (
            None if tf.is_static(base_frame, camera.frame_id) else _first_stamp(dets, camera.name)
        )
        T_base_cam = tf.lookup(base_frame, camera.frame_id, stamp)
        if stamp is not None:
            warnings.extend(
                _moving_mount(tf, base_frame, camera, dets, T_base_cam=T_base_cam, stamp_ns=stamp)
            )
        cameras[camera.name] = CameraModel(
            name=camera.name, calibration=camera.calibration, T_base_cam=T_base_cam
        )
    usable, rejected, examples = screen_views([d for d in dets if d.camera in cameras], cameras)
    odometry = None
    if layout.odom_topic:
        stream = read_pose_stream(recording, layout.odom_topic)
        odometry = odometry_of_base(stream, tf, base_frame)
    return SessionData(
        detections=usable,
        cameras=cameras,
        odometry=odometry,
        camera_stamps_ns=camera_stamps_ns or {},
        detection=detection_counts,
        warnings=tuple(warnings),
        rejected_views=rejected,
        rejected_view_examples=examples,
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
    frames = sorted(set(all_camera_stamps(session)))
    n = len(session.odometry)
    if len(frames) != n:
        msg = (
            f"paired odometry needs one odometry message per camera frame: {topic} has {n}"
            f" messages, the cameras {len(frames)} frames"
        )
        raise RecordingError(msg)
    odometry = replace(session.odometry, stamps_ns=np.array(frames, dtype=np.int64))
    return replace(session, odometry=odometry)


def _why_none(session: SessionData) -> str:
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
            if reasons:
                listed = "; ".join(f"{reason}: {n}" for reason, n in sorted(reasons.items()))
                parts.append(f"{what}: {listed}")
    if session.rejected_views:
        listed = "; ".join(f"{r}: {n}" for r, n in sorted(session.rejected_views.items()))
        parts.append(f"views rejected before the graph: {listed}")
    return "; ".join(["", *parts]) if parts else ""


MISFIT_SIGMAS: Final = 100.0
"""A solution whose residuals are this many sigmas RMS, or more, fits nothing: an error."""
MISFIT_PX: Final = 20.0
"""Most landmarks (3 or more) flagged ``high_reprojection`` at this median RMS: an error."""


def _check_fit(problem: Any, solution: Any, map_path: Path | None) -> None:  # noqa: ANN401
    """Raise :class:`GraphError` when the solution contradicts its own measurements wholesale.

    ``final_error`` is half the sum of the squared whitened residuals; over the corner and
    odometry residuals it gives an RMS in sigmas, about 1 or less for a sound session
    (0.07-2.2 on the bundled demo and TagSLAM's four sessions). Beyond :data:`MISFIT_SIGMAS`
    the map, the payloads, the calibration or the odometry contradict each other (a map in
    millimetres), and the outputs would be nonsense. A map scaled less (in feet: 29 sigmas,
    as much as one label moved by 1 m) shows instead as most landmarks reprojecting tens of
    pixels off (:data:`MISFIT_PX`), where a moved label leaves its neighbours' views sound.
    """
    used = int(np.sum(solution.observations))
    dims = 8 * used + 6 * len(problem.odometry)
    rms = math.sqrt(2.0 * max(solution.final_error, 0.0) / max(dims, 1))
    reprojection = np.asarray(solution.reprojection_rms_px, dtype=np.float64)
    flagged = sum("high_reprojection" in f for f in solution.flags)
    typical_px = float(np.nanmedian(reprojection)) if np.isfinite(reprojection).any() else 0.0
    if rms >= MISFIT_SIGMAS:
        found = (
            f"its residuals are {rms:.3g} sigmas RMS (final error {solution.final_error:.3g}"
            f" over {dims} corner and odometry residuals; {used} of {len(problem.detections)}"
            f" detections kept, after {solution.iterations} iterations)"
        )
    elif len(reprojection) >= 3 and flagged > len(reprojection) / 2 and typical_px >= MISFIT_PX:
        found = (
            f"{flagged} of its {len(reprojection)} landmarks reproject far off their views"
            f" (median RMS {typical_px:.1f} px)"
        )
    else:
        return
    where = f" the map ({map_path})," if map_path is not None else ""
    msg = (
        f"the solution does not fit the measurements: {found}, so the known landmark"
        f" positions, the views and the odometry contradict each other. Check{where} the"
        " payloads' positions and units (the map is in metres, in the session's map frame),"
        " the camera calibration and the odometry"
    )
    split = [w for w in solution.warnings if SPLIT_WARNING in w]
    raise GraphError(". ".join([msg, *split]))


def _check_map_seen(
    landmark_map: LandmarkMap | None, seen_ids: Sequence[str], map_path: Path | None
) -> list[str]:
    """Raise :class:`MapError` when the map lists landmarks and the session sees none of them.

    That is the map of another site, or ids written another way than the detections read
    them; solving on would ignore the map without a word. Returns a warning naming the
    listed landmarks the session does not see, when some are seen (a mistyped id?).
    """
    if landmark_map is None or not landmark_map.landmarks:
        return []
    listed = sorted({lm.landmark_id for lm in landmark_map.landmarks})
    unseen = sorted(set(listed) - set(seen_ids))
    if not unseen:
        return []
    if len(unseen) < len(listed):
        warning = (
            f"{map_path}: {len(unseen)} of its {len(listed)} landmarks"
            f" {'is' if len(unseen) == 1 else 'are'} not seen in the session:"
            f" {unseen[:10]}{' ...' if len(unseen) > 10 else ''} (mistyped ids, or parts of"
            " the site not visited?)"
        )
        return [warning]
    msg = (
        f"{map_path}: none of its {len(listed)} landmarks is seen in the session: it lists ids"
        f" {listed[:10]}{' ...' if len(listed) > 10 else ''}, the detections read"
        f" {list(seen_ids[:10])}{' ...' if len(seen_ids) > 10 else ''}; give the map of this"
        " site, or write its ids as the detections read them (a QR payload's id, an AprilTag's"
        " number)"
    )
    raise MapError(msg)


def _check_odometry_overlap(session: SessionData, topic: str | None, recording_path: Path) -> None:
    """Raise :class:`RecordingError` when no camera frame lies in the odometry's time span.

    Frames outside the span are bridged by the motion prior; when every frame is, the
    odometry cannot serve at all and the clocks, not the robot, are what is off.
    """
    if session.odometry is None or not len(session.odometry):
        return
    frames = np.array(
        all_camera_stamps(session) or [d.stamp_ns for d in session.detections], dtype=np.int64
    )
    start, end = int(session.odometry.stamps_ns[0]), int(session.odometry.stamps_ns[-1])
    if not frames.size or ((frames >= start) & (frames <= end)).any():
        return
    first, last = int(frames.min()), int(frames.max())
    gap_s = 1e-9 * (first - end if first > end else start - last)
    side = "ends" if first > end else "starts"
    where = "before the first" if first > end else "after the last"
    msg = (
        f"{recording_path}: none of the {frames.size} camera frames (stamps {first} to {last}"
        f" ns) lies within the time span of the odometry {topic!r} ({start} to {end} ns): it"
        f" {side} {gap_s:.3f} s {where} frame. The camera and odometry clocks disagree, or the"
        " odometry is of another run; fix the header stamps, or solve without odometry"
        " (--odom-topic '')"
    )
    raise RecordingError(msg)


def all_camera_stamps(session: SessionData) -> list[int]:
    """The stamps of every camera frame read, of the cameras with a calibration."""
    return [t for name in session.cameras for t in session.camera_stamps_ns.get(name, ())]


_MAX_EXAMPLES = 20


def screen_views(
    detections: Sequence[Detection], cameras: dict[str, Any]
) -> tuple[tuple[Detection, ...], dict[str, int], tuple[str, ...]]:
    """Detections whose view is usable; counts of the others by reason, and examples.

    Every detection passes :func:`qrgraph.detection.detector.check_views` in its camera's image
    before it reaches the graph, whatever its source (recorded, a file, the detector).
    """
    from qrgraph.detection.detector import check_views  # noqa: PLC0415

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
                f"{det.family} {det.landmark_id!r} by {det.camera!r} at {det.stamp_ns}:"
                f" {reason[0]} ({reason[1]})"
            )
    kept = tuple(det for det, reason in zip(detections, found, strict=True) if reason is None)
    return kept, counts, tuple(examples)


MOUNT_MOVE_M: Final = 1e-3
MOUNT_TURN_RAD: Final = math.radians(0.1)
"""A camera mount that tf moves by more than this over the session is warned about."""


def _moving_mount(
    tf: Any,  # noqa: ANN401
    base_frame: str,
    camera: Any,  # noqa: ANN401
    dets: Sequence[Detection],
    *,
    T_base_cam: npt.NDArray[np.float64],
    stamp_ns: int,
) -> list[str]:
    """A warning when a camera's tf mount, held at ``stamp_ns``, moves during its detections.

    The graph holds one ``T_base_cam`` per camera; a mount on a pan-tilt head, or a tf that
    drifts, is not modelled. The mount is sampled at up to 200 of the camera's stamps.
    """
    stamps = sorted({d.stamp_ns for d in dets if d.camera == camera.name})
    picked = [stamps[k] for k in np.linspace(0, len(stamps) - 1, min(200, len(stamps))).astype(int)]
    T = np.array([tf.lookup(base_frame, camera.frame_id, t) for t in picked])
    moved = float(np.max(np.linalg.norm(T[:, :3, 3] - T_base_cam[:3, 3], axis=1)))
    R = np.einsum("ji,njk->nik", T_base_cam[:3, :3], T[:, :3, :3])
    turned = float(np.max(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))))
    if moved <= MOUNT_MOVE_M and turned <= MOUNT_TURN_RAD:
        return []
    note = (
        f"camera {camera.name!r}: its mount (tf {base_frame!r} -> {camera.frame_id!r}) is not"
        f" static and moves by up to {1000 * moved:.1f} mm and {math.degrees(turned):.2f} deg"
        f" over the session; the graph holds one mount per camera, the one at stamp {stamp_ns}"
        " (a moving mount, such as a pan-tilt head, is not modelled)"
    )
    return [note]


def _first_stamp(dets: Iterable[Detection], camera: str) -> int | None:
    return next((d.stamp_ns for d in dets if d.camera == camera), None)


def odometry_of_base(stream: Trajectory, tf: Any, base_frame: str) -> Trajectory:  # noqa: ANN401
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
    odometry_noise: Any = None,  # noqa: ANN401
    prior_settings: Any = None,  # noqa: ANN401
    warnings: Iterable[str] = (),
    motion_prior: MotionPrior | None = None,
) -> tuple[Any, list[str]]:
    """The graph :class:`~qrgraph.graph.observations.Problem` and the rejected payloads."""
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
        camera_stamps_ns=all_camera_stamps(session),
        planar=planar,
        warnings=[*warnings, *session.warnings, *notes],
        motion_prior=motion_prior,
    )
    if landmark_map is not None and landmark_map.default_size_m is not None:
        problem = _with_default_sizes(problem, landmark_map.default_size_m)
    return problem, rejected


def _with_default_sizes(problem: Any, default_size_m: float) -> Any:  # noqa: ANN401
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


def refine(
    inputs: SessionInputs | Path,
    out_dir: Path,
    options: RefineOptions | None = None,
    *,
    detection_source: DetectionSource | None = None,
) -> RefineResult:
    """Run the whole refine chain on a recording and write the outputs into ``out_dir``.

    ``inputs`` is the recording with the CLI's topic and calibration overrides, or just its
    path. ``detection_source`` replaces the detection front end (tests feed truth corners).
    """
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415

    options = options or RefineOptions()
    if not isinstance(inputs, SessionInputs):
        inputs = SessionInputs(recording_path=inputs)
    t = time.perf_counter()
    landmark_map = load_run_map(options.map_path)
    check_outputs(out_dir, OUTPUTS, force=options.force)
    recording, layout, tf = open_session(inputs)
    opened_s = time.perf_counter() - t
    detections = None if detection_source is None else list(detection_source(recording, layout))
    return refine_opened(
        recording,
        layout,
        tf,
        out_dir,
        options,
        landmark_map=landmark_map,
        detections=detections,
        timings={"open_s": opened_s},
    )


def refine_opened(
    recording: Any,  # noqa: ANN401
    layout: Any,  # noqa: ANN401
    tf: Any,  # noqa: ANN401
    out_dir: Path,
    options: RefineOptions,
    *,
    landmark_map: LandmarkMap | None,
    detections: Iterable[Detection] | None = None,
    timings: dict[str, float] | None = None,
) -> RefineResult:
    """:func:`refine` on a recording already opened (the outputs are checked by the caller)."""
    from qrgraph.graph.build import GraphSettings  # noqa: PLC0415
    from qrgraph.graph.solve import SolveSettings  # noqa: PLC0415

    _check_run(options, layout)
    recording_path = recording.path
    timings = dict(timings or {})
    t = time.perf_counter()
    detection_counts = stamps = None
    if detections is None:  # the front end: every camera frame gets a pose
        detections, detection_counts = detect_session(recording, layout, out_dir)
        stamps = camera_stamps(recording, layout)
    session = read_session(
        recording,
        layout,
        tf,
        detections,
        base_frame=layout.base_frame,
        camera_stamps_ns=stamps,
        detection_counts=detection_counts,
    )
    timings["read_s"] = time.perf_counter() - t
    if options.odom_association == "paired":
        session = paired_odometry(session, layout.odom_topic)
    _check_odometry_overlap(session, layout.odom_topic, recording_path)
    if not session.detections:
        names = [c.name for c in layout.cameras]
        msg = f"{recording_path} has no usable detections (cameras: {names}){_why_none(session)}"
        raise GraphError(msg)

    def problem_of(s: SessionData) -> tuple[Any, list[str]]:
        return make_session_problem(
            s,
            landmark_map,
            planar=options.planar,
            sigma_px=options.sigma_px,
            odometry_noise=_odometry_noise(options),
            prior_settings=PAYLOAD_CHECK_PRIORS,
            warnings=[*layout.warnings, *recording.warnings],
            motion_prior=_motion_prior(options, s),
        )

    problem, rejected_payloads = problem_of(session)
    unseen = _check_map_seen(landmark_map, problem.landmark_ids, options.map_path)
    problem = replace(problem, warnings=(*problem.warnings, *unseen, *split_landmarks(problem)))
    settings = SolveSettings(
        graph=GraphSettings(loss=options.loss, selfcal=options.selfcal)  # type: ignore[arg-type]
    )
    if options.selfcal is not None:
        from qrgraph.graph.selfcal import require_supported  # noqa: PLC0415

        require_supported(problem, options.selfcal)
    offsets: tuple[TimeOffset, ...] = ()
    if options.time_offset is not None:
        t = time.perf_counter()
        offsets = estimate_time_offsets(
            session, lambda s: problem_of(s)[0], settings, options.time_offset
        )
        timings["time_offset_s"] = time.perf_counter() - t
        session = shifted_session(session, {o.camera: o.offset_ns for o in offsets})
        problem, rejected_payloads = problem_of(session)
    problem, solution, stated_problem, odometry_calibration = _solve_passes(
        problem, settings, timings
    )
    _check_fit(problem, solution, options.map_path)
    solution = _with_weak_frames(problem, solution)
    solution, odometry_misfit = _with_odometry_misfit(problem, solution, layout.odom_topic)
    solution = _with_frame_sigmas(problem, solution)
    t = time.perf_counter()
    summary = make_summary(problem, solution, rejected_payloads, timings, recording_path)
    summary["rejected_views"] = {
        "counts": session.rejected_views,
        "examples": list(session.rejected_view_examples),
    }
    summary.update(_estimated_sensors(session, solution, offsets))
    if odometry_calibration is not None:
        summary["odometry_calibration"] = odometry_calibration.to_json()
    if odometry_misfit is not None:
        summary["odometry_misfit"] = odometry_misfit.to_json()
    written = write_outputs(
        out_dir,
        problem,
        solution,
        summary,
        write_mcap=options.write_mcap,
        write_report=options.write_report,
    )
    summary["timings_s"]["write_s"] = time.perf_counter() - t
    return RefineResult(
        solution=solution,
        problem=problem,
        session=session,
        written=written,
        summary=summary,
        stated_problem=stated_problem,
    )


def _motion_prior(options: RefineOptions, session: SessionData) -> MotionPrior | None:
    """The motion prior that ``options.motion_prior_mode`` asks for in ``session``."""
    from qrgraph.graph.motion import MotionPrior  # noqa: PLC0415

    mode = options.motion_prior_mode
    if mode == "on" or (mode == "auto" and session.odometry is not None):
        return options.motion_prior or MotionPrior()
    return None


def _check_run(options: RefineOptions, layout: Any) -> None:  # noqa: ANN401
    """Refuse bad options and a session with no calibrated camera, before any detection.

    Bad options: values the CLI's choices would have refused, and impossible numbers.
    """
    from qrgraph.io.session import require_calibrations  # noqa: PLC0415

    require_calibrations(layout, one=True)
    if options.sigma_px is not None:
        require_positive("--sigma-px", options.sigma_px, GraphError, unit=" of pixels")
    if options.loss not in ("huber", "cauchy", "none"):
        msg = f"unknown loss {options.loss!r}; expected 'huber', 'cauchy' or 'none'"
        raise GraphError(msg)
    if options.motion_prior_mode not in ("auto", "on", "off"):
        msg = (
            f"unknown motion prior mode {options.motion_prior_mode!r}; expected 'auto', 'on'"
            " or 'off'"
        )
        raise GraphError(msg)
    if options.odom_association not in ("interpolate", "paired"):
        msg = (
            f"unknown odometry association {options.odom_association!r}; expected"
            " 'interpolate' or 'paired'"
        )
        raise GraphError(msg)


def _estimated_sensors(
    session: SessionData,
    solution: Any,  # noqa: ANN401
    offsets: tuple[TimeOffset, ...],
) -> dict[str, Any]:
    """The summary's ``detection``, ``calibration`` and ``time_offset`` entries, where any."""
    out: dict[str, Any] = {}
    if session.detection is not None:
        out["detection"] = session.detection
    if solution.cameras:
        from qrgraph.graph.selfcal import calibration_document  # noqa: PLC0415

        out["calibration"] = [calibration_document(e) for e in solution.cameras]
    if offsets:
        out["time_offset"] = [o.to_json() for o in offsets]
    return out


PAYLOAD_CHECK_PRIORS: Final = PriorSettings(
    payload_position_sigma_m=0.01, payload_rotation_sigma_rad=math.radians(1.0)
)
"""Loose payload priors of the first pass, which finds the labels whose payload pose the
images contradict (the ``payload_conflict`` flag); the second pass holds the others to
:class:`~qrgraph.graph.observations.PriorSettings`' printing precision."""


def _solve_passes(
    problem: Any,  # noqa: ANN401
    settings: Any,  # noqa: ANN401
    timings: dict[str, float],
) -> tuple[Any, Any, Any, Any]:
    """Solve ``problem``, then again for each of the payload and odometry checks that apply.

    1. Every payload pose held loosely (:data:`PAYLOAD_CHECK_PRIORS`) finds the labels their
       views contradict; the second pass holds the others to their printing precision
       (:func:`_trusting_payloads`).
    2. With odometry, its systematic scale and turn errors are fitted to the solution
       (:mod:`qrgraph.graph.odomcal`) and, where significant, taken out of the edges for a
       last solve (whose marginals replace the previous pass's).

    Returns the final problem and solution, the first pass's problem when there was a second
    (None otherwise) and the odometry fit (None without odometry). Adds the passes' times to
    ``timings``.
    """
    from qrgraph.graph.odomcal import (  # noqa: PLC0415
        calibrated_problem,
        estimate_odometry_calibration,
    )
    from qrgraph.graph.solve import solve  # noqa: PLC0415

    two_passes = any(prior.robust for prior in problem.priors.values())
    t = time.perf_counter()
    # the payload check's sigmas would go unused
    solution = solve(problem, replace(settings, marginals=False) if two_passes else settings)
    timings["graph_s"] = time.perf_counter() - t
    stated_problem = None
    conflicts: frozenset[str] = frozenset()
    if two_passes:
        t = time.perf_counter()
        stated_problem = problem
        problem, conflicts = _trusting_payloads(problem, solution)
        solution = solve(problem, settings, _initial_of(solution))
        timings["payload_pass_s"] = time.perf_counter() - t
    odometry_calibration = None
    if problem.odometry:
        odometry_calibration = estimate_odometry_calibration(problem, solution.T_map_base)
    if odometry_calibration is not None and odometry_calibration.applied:
        t = time.perf_counter()
        problem = calibrated_problem(problem, odometry_calibration)
        solution = solve(problem, settings, _initial_of(solution))
        timings["odometry_pass_s"] = time.perf_counter() - t
    solution = _holding_consistent_intrinsics(problem, solution, settings, timings)
    return problem, _with_conflicts(solution, conflicts), stated_problem, odometry_calibration


def _holding_consistent_intrinsics(
    problem: Any,  # noqa: ANN401
    solution: Any,  # noqa: ANN401
    settings: Any,  # noqa: ANN401
    timings: dict[str, float],
) -> Any:  # noqa: ANN401
    """``solution`` solved again with the intrinsics that the session confirms held.

    Estimating a parameter the published calibration already has right costs accuracy: on
    the 18 s calibration session (fx, fy published 2 % too large, the rest right) the
    principal point and distortion, free, put the ATE at 1.10-1.26 times that of the true
    calibration held, and held at 0.97-1.12 (docs/accuracy.md). So each group of
    :data:`~qrgraph.graph.selfcal.GROUPS` whose published values lie within the estimate's
    1-sigma region (:func:`~qrgraph.graph.selfcal.consistent_groups`) is held at them; the
    others are estimated again. The new solution's cameras keep the free estimate
    (``CameraEstimate.free``) for the report.
    """
    from qrgraph.graph.selfcal import GROUPS, consistent_groups  # noqa: PLC0415
    from qrgraph.graph.solve import solve  # noqa: PLC0415

    selfcal = settings.graph.selfcal
    if selfcal is None or not selfcal.intrinsics or not selfcal.hold_consistent:
        return solution
    held = consistent_groups(solution.cameras)
    if not held:
        return solution
    t = time.perf_counter()
    holding = replace(settings, graph=replace(settings.graph, selfcal=replace(selfcal, held=held)))
    free = {e.camera: e for e in solution.cameras}
    solution = solve(problem, holding, _initial_of(solution))
    cameras = tuple(replace(e, free=free[e.camera]) for e in solution.cameras)
    notes = []
    for e in cameras:
        if e.held:
            rest = [g for g in GROUPS if g not in e.held]
            notes.append(
                f"camera {e.camera!r}: the published {_and(e.held)}"
                f" {'lie' if len(e.held) > 1 else 'lies'} within 1 sigma of the session's"
                f" estimate; {'they are' if len(e.held) > 1 else 'it is'} held at the published"
                " values"
                + (f"; the {_and(rest)} estimated" if rest else "")
            )
    timings["intrinsics_pass_s"] = time.perf_counter() - t
    return replace(solution, cameras=cameras, warnings=(*solution.warnings, *notes))


def _and(names: Sequence[str]) -> str:
    return ", ".join(names[:-1]) + f" and {names[-1]}" if len(names) > 1 else names[0]


def _with_weak_frames(problem: Any, solution: Any) -> Any:  # noqa: ANN401
    """``solution`` with a warning naming the frames whose every view is flip-prone."""
    from qrgraph.graph.init import frames_seen_only_ambiguously  # noqa: PLC0415

    weak = frames_seen_only_ambiguously(problem, solution.size_m)
    if not weak.size:
        return solution
    stamps = ", ".join(str(int(problem.frame_stamps_ns[i])) for i in weak[:3])
    note = (
        f"{weak.size} of {problem.n_frames} frames see only codes whose two planar-pose"
        " solutions (IPPE) fit their corners about equally (far away or seen head-on): their"
        " own views hold their orientation, and so their position, weakly; odometry and the"
        f" other frames hold them, and their errors can be larger (stamps {stamps}"
        f"{', ...' if weak.size > 3 else ''})"
    )
    return replace(solution, warnings=(*solution.warnings, note))


WEAK_FRAME_SIGMA_M: Final = 0.05
"""A sampled frame whose 1-sigma position exceeds this is warned about."""


def _with_frame_sigmas(problem: Any, solution: Any) -> Any:  # noqa: ANN401
    """``solution`` with a warning when a sampled frame's pose is held weakly.

    The frames of :func:`~qrgraph.graph.solve.sampled_frames` have their marginal sigmas in
    ``solution``. Beyond :data:`WEAK_FRAME_SIGMA_M`, the views, the map and the odometry
    leave the trajectory free to move that far: far codes seen head-on (two 0.3 m codes 12 m
    ahead: 0.19-0.23 m; the frames 0.04-0.85 m off at 0.5-2 px of corner noise, since that
    ambiguity is not linear), a long stretch without codes, or one small code far away.
    """
    position = np.asarray(solution.frame_position_sigma_m, dtype=np.float64)
    if not np.isfinite(position).any() or float(np.nanmax(position)) <= WEAK_FRAME_SIGMA_M:
        return solution
    k = int(np.nanargmax(position))
    frame = int(solution.sigma_frames[k])
    degrees = math.degrees(float(solution.frame_orientation_sigma_rad[k]))
    given_px = float(np.median([d.sigma_px for d in problem.detections]))
    fit_px = np.asarray(solution.reprojection_rms_px, dtype=np.float64)
    fit = float(np.nanmedian(fit_px)) if np.isfinite(fit_px).any() else math.nan
    hint = ""
    if fit < 0.5 * given_px:  # the corners' assumed noise is far wider than their fit
        hint = (
            f" The corners reproject within {fit:.2f} px (median over the landmarks) against"
            f" the {given_px:.2f} px they are given: if that is their noise, give it with"
            " --sigma-px, and these sigmas shrink by up to that ratio."
        )
    note = (
        f"the trajectory is held weakly: of {position.size} frames sampled, the frame at stamp"
        f" {int(problem.frame_stamps_ns[frame])} has a 1-sigma position uncertainty of"
        f" {position[k]:.3f} m and orientation of {degrees:.2f} deg (the sample's median"
        f" {float(np.nanmedian(position)):.3f} m; linearized, the map's uncertainty included),"
        " so errors that large or larger are possible: the codes it and its neighbours see"
        " (far, seen head-on, or none nearby), the map and the odometry do not fix it better."
        " Add codes nearer or seen at an angle, odometry, or known landmark positions."
        f"{hint}"
    )
    return replace(solution, warnings=(*solution.warnings, note))


def _with_odometry_misfit(
    problem: Any,  # noqa: ANN401
    solution: Any,  # noqa: ANN401
    topic: str | None,
) -> tuple[Any, Any]:
    """``solution`` with a warning when the odometry contradicts its own noise model.

    The odometry's residuals against the solution, between frames the codes place
    (:func:`~qrgraph.graph.odomcal.odometry_misfit`), are about 1 sigma where its noise model
    fits. Far beyond that the model is too confident (a visual-inertial odometry given the
    wheel-odometry default: TagSLAM's test_22 is 5.3 sigmas off in rotation, 12 cm from
    TagSLAM's solution, against 1.6 sigmas and 1.7 cm with its noise given), or the images
    are stamped late, or the camera mount is wrong, and the frames between codes follow the
    odometry's path. Returns the solution and the misfit (None without enough edges).
    """
    from qrgraph.graph.odomcal import MISFIT_FACTOR, odometry_misfit  # noqa: PLC0415

    misfit = odometry_misfit(problem, solution.T_map_base) if problem.odometry else None
    if misfit is None or misfit.factor < MISFIT_FACTOR:
        return solution, misfit
    rot, trans = float(np.max(misfit.rotation)), float(np.max(misfit.translation))
    note = (
        f"the odometry ({topic}) disagrees with the codes by more than its noise model allows:"
        f" between the {misfit.edges} pairs of consecutive frames that both see a code, its"
        f" relative motions are {rot:.1f} sigmas off in rotation and {trans:.1f} in translation"
        f" (robust RMS of the whitened residuals, about 1 where the model fits), so the frames"
        " between codes follow its path more than they should. Give its noise per frame step"
        " (--odom-sigma-m, --odom-sigma-rad; the default, 2 mm and 2 mrad plus 2 % of the step,"
        " is wheel odometry's), or check the image stamps (--estimate-time-offset) and the"
        " camera mount (--refine-extrinsics)"
    )
    return replace(solution, warnings=(*solution.warnings, note)), misfit


def _trusting_payloads(problem: Any, first: Any) -> tuple[Any, frozenset[str]]:  # noqa: ANN401
    """``problem`` with payloads held to their printing precision, and the contradicted labels.

    Labels the first solve ``first`` found contradicted by their views have their payload
    pose set aside (their size is kept), so that a moved label cannot drag the solution.
    """
    conflicts = frozenset(
        lid
        for lid, flags in zip(first.landmark_ids, first.flags, strict=True)
        if "payload_conflict" in flags
    )
    priors = dict(problem.priors)
    for lid, prior in problem.priors.items():
        if prior.source != "payload":
            continue
        if lid in conflicts:
            priors[lid] = replace(
                prior,
                position_m=None,
                position_sigmas_m=None,
                R_map_landmark=None,
                rotation_sigma_rad=None,
            )
        else:
            priors[lid] = _tightened(prior)
    return replace(problem, priors=priors), conflicts


def _with_conflicts(solution: Any, conflicts: frozenset[str]) -> Any:  # noqa: ANN401
    """``solution`` with the labels whose payload pose was set aside flagged and explained."""
    if not conflicts:
        return solution
    flags = tuple(
        (*f, "payload_conflict") if lid in conflicts and "payload_conflict" not in f else f
        for lid, f in zip(solution.landmark_ids, solution.flags, strict=True)
    )
    warnings = (
        *solution.warnings,
        *(
            f"landmark {lid!r}: its payload position disagrees with its views; the payload"
            " pose was set aside and the landmark is placed by its views alone"
            for lid in sorted(conflicts)
        ),
    )
    return replace(solution, flags=flags, warnings=warnings)


def _initial_of(solution: Any) -> Any:  # noqa: ANN401
    """A solution as the initial values of the next solve."""
    from qrgraph.graph.init import Initial  # noqa: PLC0415

    return Initial(
        T_map_base=solution.T_map_base,
        T_map_landmark=solution.T_map_landmark,
        size_m=solution.size_m,
        anchor=solution.anchor,
    )


def _tightened(prior: Any) -> Any:  # noqa: ANN401
    """A payload prior with :class:`PriorSettings`' sigmas instead of the first pass's."""
    settings = PriorSettings()
    sigmas = prior.position_sigmas_m
    return replace(
        prior,
        position_sigmas_m=None
        if sigmas is None
        else np.where(np.isfinite(sigmas), settings.payload_position_sigma_m, np.inf),
        rotation_sigma_rad=None
        if prior.rotation_sigma_rad is None
        else settings.payload_rotation_sigma_rad,
    )


def _odometry_noise(options: RefineOptions) -> Any:  # noqa: ANN401
    """The odometry noise model the options set, or None when they set none.

    None lets the odometry's own covariance decide where it is sane, else the default model
    (:func:`~qrgraph.graph.observations.reported_variances`).
    """
    from qrgraph.graph.observations import OdometryNoise  # noqa: PLC0415

    if options.odom_sigma_m is None and options.odom_sigma_rad is None:
        return None
    noise = OdometryNoise()
    for name, value in (
        ("translation_floor_m", options.odom_sigma_m),
        ("rotation_floor_rad", options.odom_sigma_rad),
    ):
        if value is not None:
            require_positive(f"odometry sigma {name}", value, GraphError)
            noise = replace(noise, **{name: value})
    return noise


OUTPUTS = ("trajectory.tum", "landmarks.json", "summary.json", "refined.mcap", "report.html")


def shifted_session(session: SessionData, offsets_ns: dict[str, int]) -> SessionData:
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


def estimate_time_offsets(
    session: SessionData,
    make_problem: Callable[[SessionData], Problem],
    settings: SolveSettings,
    search: TimeOffsetSettings,
) -> tuple[TimeOffset, ...]:
    """One image-minus-odometry time offset per camera, by a search over the graph's error.

    Each trial re-stamps the camera's detections, re-interpolates odometry and solves from the
    solution at zero offset, with the same detections (no outlier rejection). Detections
    within the search range of the odometry's ends are left out of the search, so that every
    trial has the same odometry edges. Cameras are searched one after the other.
    """
    from qrgraph.graph.init import initialize  # noqa: PLC0415
    from qrgraph.graph.solve import solve  # noqa: PLC0415
    from qrgraph.graph.timeoffset import NS_PER_MS, search_offset  # noqa: PLC0415

    if session.odometry is None or len(session.odometry) < 2:
        msg = (
            "--estimate-time-offset needs odometry to compare image stamps against; the"
            " recording has no odometry topic (pass --odom-topic)"
        )
        raise GraphError(msg)
    margin = round(search.range_ms * NS_PER_MS)
    first, last = int(session.odometry.stamps_ns[0]), int(session.odometry.stamps_ns[-1])
    inner = replace(
        session,
        detections=tuple(
            d for d in session.detections if first + margin <= d.stamp_ns <= last - margin
        ),
        camera_stamps_ns={},  # the frames with detections, the same in every trial
    )
    if not inner.detections:
        msg = (
            f"--estimate-time-offset: no detection lies {search.range_ms} ms inside the"
            " odometry's time span; shorten the search range"
        )
        raise GraphError(msg)
    cheap = replace(settings, marginals=False, reject_px=math.inf)
    base_problem = make_problem(inner)
    initial = initialize(base_problem)
    start = solve(base_problem, cheap, initial)
    warm = replace(
        initial,
        T_map_base=start.T_map_base,
        T_map_landmark=start.T_map_landmark,
        size_m=start.size_m,
    )
    offsets: dict[str, int] = {}
    found = []
    for camera in sorted(base_problem.cameras):

        def cost(offset_ns: int, camera: str = camera) -> float:
            trial = make_problem(shifted_session(inner, {**offsets, camera: offset_ns}))
            same = trial.n_frames == base_problem.n_frames
            return float(solve(trial, cheap, warm if same else None).final_error)

        result = search_offset(camera, cost, search)
        offsets[camera] = result.offset_ns
        found.append(result)
    return tuple(found)


def _finite(value: float) -> float | None:
    return None if not math.isfinite(value) else float(value)


def landmark_documents(problem: Any, solution: Any) -> list[dict[str, Any]]:  # noqa: ANN401
    """The ``landmarks`` entries of ``landmarks.json``: map schema plus estimation results."""
    families: dict[str, str] = {}
    for det in problem.detections:
        families.setdefault(det.landmark_id, det.family)
    out = []
    for j, lid in enumerate(solution.landmark_ids):
        T = solution.T_map_landmark[j]
        entry: dict[str, Any] = {
            "id": lid,
            "family": families.get(lid, "qr"),
            "size_m": float(solution.size_m[j]),
            "position_m": [float(v) for v in T[:3, 3]],
            "orientation_xyzw": [float(v) for v in matrix_to_quat_xyzw(T[:3, :3])],
        }
        if math.isfinite(solution.position_sigma_m[j]):
            entry["position_sigma_m"] = float(solution.position_sigma_m[j])
        if math.isfinite(solution.orientation_sigma_rad[j]):
            entry["orientation_sigma_rad"] = float(solution.orientation_sigma_rad[j])
        entry["size_estimated"] = bool(solution.size_estimated[j])
        entry["size_sigma_m"] = _finite(float(solution.size_sigma_m[j]))
        entry["observations"] = int(solution.observations[j])
        entry["reprojection_rms_px"] = _finite(float(solution.reprojection_rms_px[j]))
        entry["flags"] = list(solution.flags[j])
        out.append(entry)
    return out


def make_summary(
    problem: Any,  # noqa: ANN401
    solution: Any,  # noqa: ANN401
    rejected_payloads: list[str],
    timings: dict[str, float],
    recording_path: Path,
) -> dict[str, Any]:
    """The content of ``summary.json``."""
    from qrgraph.graph.motion import motion_counts  # noqa: PLC0415

    return {
        "recording": str(recording_path),
        "frame": MAP_FRAME
        if solution.anchor is None
        else f"local frame of landmark {solution.anchor}",
        "anchor_landmark": solution.anchor,
        "planar": problem.planar,
        "counts": {
            "frames": problem.n_frames,
            "landmarks": problem.n_landmarks,
            "detections": len(problem.detections),
            "detections_used": int(np.sum(solution.observations)),
            "odometry_edges": len(problem.odometry),
            **motion_counts(problem),
            "cameras": sorted(problem.cameras),
        },
        "solver": {
            "iterations": solution.iterations,
            "initial_error": solution.initial_error,
            "final_error": solution.final_error,
        },
        "frame_sigmas": {
            "stamps_ns": [int(problem.frame_stamps_ns[i]) for i in solution.sigma_frames],
            "position_m": [_finite(v) for v in solution.frame_position_sigma_m],
            "orientation_deg": [
                _finite(math.degrees(v)) for v in solution.frame_orientation_sigma_rad
            ],
        },
        "timings_s": {**timings, **solution.timings_s},
        "rejected_detections": list(solution.rejected),
        "rejected_payloads": rejected_payloads,
        "warnings": list(solution.warnings),
    }


def refined_trajectory(solution: Any) -> Trajectory:  # noqa: ANN401
    """The solution's ``T_map_base`` as a ``map -> base_link`` :class:`Trajectory`."""
    return Trajectory(
        frame_id=MAP_FRAME,
        child_frame_id=BASE_FRAME,
        stamps_ns=solution.frame_stamps_ns,
        positions_xyz=solution.T_map_base[:, :3, 3].copy(),
        orientations_quat_xyzw=np.stack(
            [matrix_to_quat_xyzw(T[:3, :3]) for T in solution.T_map_base]
        ).reshape(-1, 4),
    )


def solution_residuals(problem: Any, solution: Any) -> CornerResiduals:  # noqa: ANN401
    """Corner residuals of every detection of ``problem`` at ``solution`` (outliers included)."""
    from qrgraph.evaluation.health import corner_residuals  # noqa: PLC0415

    index = {lid: j for j, lid in enumerate(solution.landmark_ids)}
    T_base_cam = np.array(
        [problem.cameras[d.camera].T_base_cam for d in problem.detections], dtype=np.float64
    ).reshape(-1, 4, 4)
    return corner_residuals(
        [(d.landmark_id, d.camera, d.corners_px) for d in problem.detections],
        solution.T_map_base[problem.det_frame] @ T_base_cam,
        {lid: solution.T_map_landmark[j] for lid, j in index.items()},
        {lid: float(solution.size_m[j]) for lid, j in index.items()},
        {name: cam.calibration for name, cam in problem.cameras.items()},
    )


def write_outputs(
    out_dir: Path,
    problem: Any,  # noqa: ANN401
    solution: Any,  # noqa: ANN401
    summary: dict[str, Any],
    *,
    write_mcap: bool = True,
    write_report: bool = True,
) -> tuple[Path, ...]:
    """Write trajectory.tum, landmarks.json, summary.json, refined.mcap and report.html.

    Each is written atomically; ``write_mcap`` and ``write_report`` false leave out the
    recording and the report.
    """
    from qrgraph.io.atomic import atomic_write_text  # noqa: PLC0415
    from qrgraph.io.tum import write_tum  # noqa: PLC0415
    from qrgraph.io.writer import RecordingWriter  # noqa: PLC0415

    trajectory = refined_trajectory(solution)
    written = [out_dir / "trajectory.tum", out_dir / "landmarks.json", out_dir / "summary.json"]
    write_tum(written[0], trajectory)
    document: dict[str, Any] = {
        "frame": MAP_FRAME,
        "landmarks": landmark_documents(problem, solution),
    }
    try:
        text = json.dumps(document, indent=1, allow_nan=False)
        summary_text = json.dumps(summary, indent=1, allow_nan=False)
    except ValueError as err:
        msg = f"cannot write results to {out_dir}: {err}"
        raise OutputError(msg) from err
    atomic_write_text(written[1], text + "\n")
    atomic_write_text(written[2], summary_text + "\n")
    if write_mcap:
        path = out_dir / "refined.mcap"
        with RecordingWriter(path, force=True) as writer:
            for stamp, T in zip(
                solution.frame_stamps_ns.tolist(), solution.T_map_base, strict=True
            ):
                writer.write_pose("/qrgraph/pose", stamp, MAP_FRAME, T)
                writer.write_tf(stamp, [(MAP_FRAME, BASE_FRAME, T)])
            writer.write_landmark_markers(
                "/qrgraph/landmarks",
                int(solution.frame_stamps_ns[0]),
                MAP_FRAME,
                [
                    (lid, solution.T_map_landmark[j], float(solution.size_m[j]))
                    for j, lid in enumerate(solution.landmark_ids)
                ],
            )
        written.append(path)
    if write_report:
        from qrgraph.evaluation.report import refine_report  # noqa: PLC0415

        html = refine_report(
            problem, solution, summary, document["landmarks"], solution_residuals(problem, solution)
        )
        atomic_write_text(out_dir / "report.html", html)
        written.append(out_dir / "report.html")
    return tuple(written)
