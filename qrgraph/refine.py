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
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from qrgraph.errors import GraphError, OutputError, RecordingError
from qrgraph.geometry import (
    BASE_FRAME,
    MAP_FRAME,
    make_T,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
)
from qrgraph.pipeline import SessionInputs, check_outputs, open_session, payload_facts
from qrgraph.types import Detection, LandmarkMap, Trajectory

if TYPE_CHECKING:
    from pathlib import Path

DetectionSource = Callable[[Any, Any], Iterable[Detection]]
"""A detection front end: ``(recording, layout) -> detections``."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RefineOptions:
    """Options of :func:`refine` (the CLI flags of ``qrgraph refine``)."""

    map_path: Path | None = None
    planar: bool = False
    loss: str = "huber"
    sigma_px: float | None = None
    force: bool = False
    write_mcap: bool = True


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionData:
    """What :func:`read_session` gathered from a recording.

    ``rejected_views`` counts the detections refused as degenerate views, by reason
    (:func:`screen_views`), with the first few in ``rejected_view_examples``.
    """

    detections: tuple[Detection, ...]
    cameras: dict[str, Any]
    odometry: Trajectory | None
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


def default_detections(recording: Any, layout: Any) -> list[Detection]:  # noqa: ANN401
    """The detection front end's detections (images and recorded detections) of all cameras."""
    from qrgraph.detect.detector import detect_recording  # noqa: PLC0415

    return list(detect_recording(recording, layout))


def detect_session(
    recording: Any,  # noqa: ANN401
    layout: Any,  # noqa: ANN401
    out_dir: Path,
) -> tuple[list[Detection], dict[str, Any]]:
    """The detections of all cameras, and the detection run's counts for ``summary.json``.

    Images go through the detection cache in ``out_dir`` (:func:`detect_cached`), so that an
    interrupted run resumes where it stopped; recorded detections are only converted.
    """
    from qrgraph.detect.cache import CACHE_DIR_NAME  # noqa: PLC0415
    from qrgraph.detect.detector import DetectSettings, detect_cached  # noqa: PLC0415

    images = any(camera.image_topic is not None for camera in layout.cameras)
    cache_dir = out_dir / CACHE_DIR_NAME if images else None
    run = detect_cached(recording, layout, DetectSettings(), cache_dir)
    report = run.report.to_json()
    keys = ("frames", "frames_skipped", "codes_found", "detections", "cached")
    counts = {key: report[key] for key in (*keys, "quad_rejections", "payload_rejections")}
    return [row.detection for row in run.rows], counts


def read_session(
    recording: Any,  # noqa: ANN401
    layout: Any,  # noqa: ANN401
    tf: Any,  # noqa: ANN401
    detections: Iterable[Detection] | None = None,
    *,
    base_frame: str = BASE_FRAME,
) -> SessionData:
    """Detections, cameras (calibration and ``T_base_cam`` from tf) and ``T_odom_base``."""
    from qrgraph.graph.observations import CameraModel  # noqa: PLC0415
    from qrgraph.io.ros import read_pose_stream  # noqa: PLC0415

    warnings: list[str] = []
    dets = tuple(default_detections(recording, layout) if detections is None else detections)
    cameras: dict[str, CameraModel] = {}
    for camera in layout.cameras:
        if camera.calibration is None:
            warnings.append(f"camera {camera.name!r} has no CameraInfo; its detections are unused")
            continue
        if not tf.connected(base_frame, camera.frame_id):
            msg = (
                f"tf has no chain from {base_frame!r} to camera frame {camera.frame_id!r} of"
                f" camera {camera.name!r} in {recording.path}; frames present:"
                f" {sorted(tf.frames())}"
            )
            raise RecordingError(msg)
        stamp = (
            None if tf.is_static(base_frame, camera.frame_id) else _first_stamp(dets, camera.name)
        )
        cameras[camera.name] = CameraModel(
            name=camera.name,
            calibration=camera.calibration,
            T_base_cam=tf.lookup(base_frame, camera.frame_id, stamp),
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
        warnings=tuple(warnings),
        rejected_views=rejected,
        rejected_view_examples=examples,
    )


_MAX_EXAMPLES = 20


def screen_views(
    detections: Sequence[Detection], cameras: dict[str, Any]
) -> tuple[tuple[Detection, ...], dict[str, int], tuple[str, ...]]:
    """Detections whose view is usable; counts of the others by reason, and examples.

    Every detection passes :func:`qrgraph.detect.detector.check_views` in its camera's image
    before it reaches the graph, whatever its source (recorded, a file, the detector).
    """
    from qrgraph.detect.detector import check_views  # noqa: PLC0415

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
    planar: bool = False,
    sigma_px: float | None = None,
    warnings: Iterable[str] = (),
) -> tuple[Any, list[str]]:
    """The graph :class:`~qrgraph.graph.observations.Problem` and the rejected payloads."""
    from dataclasses import replace  # noqa: PLC0415

    from qrgraph.graph.observations import landmark_priors, make_problem  # noqa: PLC0415

    dets: Iterable[Detection] = session.detections
    if sigma_px is not None:
        dets = [replace(d, sigma_px=sigma_px) for d in session.detections]
    facts, rejected = payload_facts(session.detections)  # first parsable payload per id
    priors, notes = landmark_priors(landmark_map, facts)
    problem = make_problem(
        dets,
        session.cameras,
        odometry=session.odometry,
        priors=priors,
        default_size_m=None if landmark_map is None else landmark_map.default_size_m,
        ignore_ids=() if landmark_map is None else landmark_map.ignore_ids,
        planar=planar,
        warnings=[*warnings, *session.warnings, *notes],
    )
    if landmark_map is not None and landmark_map.default_size_m is not None:
        problem = _with_default_sizes(problem, landmark_map.default_size_m)
    return problem, rejected


def _with_default_sizes(problem: Any, default_size_m: float) -> Any:  # noqa: ANN401
    """Landmarks with no stated size take the map's default size as known."""
    from dataclasses import replace  # noqa: PLC0415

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
    from qrgraph.io.mapfile import load_map  # noqa: PLC0415

    options = options or RefineOptions()
    if not isinstance(inputs, SessionInputs):
        inputs = SessionInputs(recording_path=inputs)
    t = time.perf_counter()
    check_outputs(out_dir, OUTPUTS, force=options.force)
    landmark_map = load_map(options.map_path) if options.map_path is not None else None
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
    from qrgraph.graph.solve import SolveSettings, solve  # noqa: PLC0415

    recording_path = recording.path
    timings = dict(timings or {})
    t = time.perf_counter()
    detection_counts = None
    if detections is None:
        detections, detection_counts = detect_session(recording, layout, out_dir)
    session = read_session(recording, layout, tf, detections, base_frame=layout.base_frame)
    timings["read_s"] = time.perf_counter() - t
    if not session.detections:
        names = [c.name for c in layout.cameras]
        msg = f"{recording_path} has no usable detections (cameras: {names})"
        raise GraphError(msg)
    problem, rejected_payloads = make_session_problem(
        session,
        landmark_map,
        planar=options.planar,
        sigma_px=options.sigma_px,
        warnings=[*layout.warnings, *recording.warnings],
    )
    if options.loss not in ("huber", "cauchy", "none"):
        msg = f"unknown loss {options.loss!r}; expected 'huber', 'cauchy' or 'none'"
        raise GraphError(msg)
    settings = SolveSettings(graph=GraphSettings(loss=options.loss))  # type: ignore[arg-type]
    t = time.perf_counter()
    solution = solve(problem, settings)
    timings["graph_s"] = time.perf_counter() - t
    t = time.perf_counter()
    summary = make_summary(problem, solution, rejected_payloads, timings, recording_path)
    summary["rejected_views"] = {
        "counts": session.rejected_views,
        "examples": list(session.rejected_view_examples),
    }
    if detection_counts is not None:
        summary["detection"] = detection_counts
    written = write_outputs(out_dir, problem, solution, summary, write_mcap=options.write_mcap)
    summary["timings_s"]["write_s"] = time.perf_counter() - t
    return RefineResult(
        solution=solution, problem=problem, session=session, written=written, summary=summary
    )


OUTPUTS = ("trajectory.tum", "landmarks.json", "summary.json", "refined.mcap")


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
    return {
        "recording": str(recording_path),
        "frame": MAP_FRAME
        if solution.anchor is None
        else f"local frame of landmark {solution.anchor}",
        "anchor_landmark": solution.anchor,
        "counts": {
            "frames": problem.n_frames,
            "landmarks": problem.n_landmarks,
            "detections": len(problem.detections),
            "detections_used": int(np.sum(solution.observations)),
            "odometry_edges": len(problem.odometry),
            "cameras": sorted(problem.cameras),
        },
        "solver": {
            "iterations": solution.iterations,
            "initial_error": solution.initial_error,
            "final_error": solution.final_error,
        },
        "timings_s": {**timings, **solution.timings_s},
        "rejected_detections": list(solution.rejected),
        "rejected_payloads": rejected_payloads,
        "warnings": list(solution.warnings),
    }


def write_outputs(
    out_dir: Path,
    problem: Any,  # noqa: ANN401
    solution: Any,  # noqa: ANN401
    summary: dict[str, Any],
    *,
    write_mcap: bool = True,
) -> tuple[Path, ...]:
    """Write trajectory.tum, landmarks.json, summary.json and refined.mcap atomically."""
    from qrgraph.io.atomic import atomic_write_text  # noqa: PLC0415
    from qrgraph.io.tum import write_tum  # noqa: PLC0415
    from qrgraph.io.writer import RecordingWriter  # noqa: PLC0415

    trajectory = Trajectory(
        frame_id=MAP_FRAME,
        child_frame_id=BASE_FRAME,
        stamps_ns=solution.frame_stamps_ns,
        positions_xyz=solution.T_map_base[:, :3, 3].copy(),
        orientations_quat_xyzw=np.stack(
            [matrix_to_quat_xyzw(T[:3, :3]) for T in solution.T_map_base]
        ),
    )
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
    return tuple(written)
