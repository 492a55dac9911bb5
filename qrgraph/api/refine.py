"""``qrgraph.refine``: a recording in, the refined trajectory, map and findings out, in memory.

The stages are functions from one record to the next: open the recording and find its topics
(:func:`~qrgraph.api.session.open_session`), detect, gather the session
(:func:`~qrgraph.api.session.read_session`), make the graph problem with the payloads' and the
map's priors, and estimate (:func:`qrgraph.graph.estimate.estimate`). Nothing is written until
:meth:`RefineResult.write`.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Concatenate, ParamSpec, TypeVar

from qrgraph.api.records import (
    LandmarkEstimate,
    OutputOptions,
    Provenance,
    RefinedTrajectory,
    RefineOptions,
    RefineSummary,
    landmark_estimates,
)
from qrgraph.api.session import (
    SessionData,
    SessionInputs,
    associated_odometry,
    check_map_seen,
    check_odometry_overlap,
    make_session_problem,
    offset_search_session,
    open_session,
    read_session,
    shifted_session,
    why_none,
)
from qrgraph.errors import GraphError, QrgraphError
from qrgraph.geometry import BASE_FRAME
from qrgraph.graph.timeoffset import widening_findings
from qrgraph.types import info

if TYPE_CHECKING:
    from qrgraph.detection.report import DetectReport
    from qrgraph.graph.estimate import Estimate
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import Solution, SolveSettings
    from qrgraph.graph.timeoffset import TimeOffset, TimeOffsetSettings
    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.io.tf import TfTree
    from qrgraph.types import Detection, Finding, LandmarkMap

P = ParamSpec("P")
R = TypeVar("R")

DetectionSource = Callable[["Recording", "SessionLayout"], "Iterable[Detection]"]
"""A detection front end: ``(recording, layout) -> detections``."""


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontEndRun:
    """What the detection front end found in a recording, detected elsewhere (in tasks).

    ``detections`` are those of one pass over the whole recording, in its order; ``report``
    that pass's counts; ``findings`` what reading the recording found meanwhile (damage),
    added to the recording's own.
    """

    detections: tuple[Detection, ...]
    report: DetectReport
    findings: tuple[Finding, ...] = ()


@dataclass(frozen=True, slots=True, kw_only=True)
class RefineResult:
    """A refined session: the estimate, the session it solved, and its summary.

    ``base_frame`` is the robot body frame the session's odometry and camera mounts
    (``T_base_cam``) refer to (``--base-frame``).
    """

    estimate: Estimate
    session: SessionData
    summary: RefineSummary
    base_frame: str = BASE_FRAME

    @property
    def problem(self) -> Problem:
        """The graph problem the solution solves."""
        return self.estimate.problem

    @property
    def solution(self) -> Solution:
        """The graph's solution."""
        return self.estimate.solution

    @property
    def trajectory(self) -> RefinedTrajectory:
        """``T_map_base`` at every frame's stamp."""
        return RefinedTrajectory(
            stamps_ns=self.solution.frame_stamps_ns, T_map_base=self.solution.T_map_base
        )

    @property
    def landmarks(self) -> tuple[LandmarkEstimate, ...]:
        """Each landmark's pose, size, sigmas, fit and flags."""
        return landmark_estimates(self.problem, self.solution)

    @property
    def findings(self) -> tuple[Finding, ...]:
        """What the run found, information and warnings (as in ``summary.json``)."""
        return self.summary.findings

    def write(self, out_dir: Path | str, outputs: OutputOptions | None = None) -> tuple[Path, ...]:
        """Write exactly the files ``qrgraph refine --out OUT_DIR`` writes; returns their paths."""
        from qrgraph.api.outputs import write_refine  # noqa: PLC0415

        return write_refine(self, Path(out_dir), outputs or OutputOptions())


def refine(
    recording: Path | str | SessionInputs,
    *,
    map: Path | str | LandmarkMap | None = None,  # noqa: A002 - the library's word for it
    options: RefineOptions | None = None,
    detections: DetectionSource | None = None,
    detected: FrontEndRun | None = None,
    cache_dir: Path | None = None,
    workers: int = 1,
    command_line: Sequence[str] | None = None,
) -> RefineResult:
    """Refine a recording in memory: the trajectory, the landmark map and what was found.

    ``recording`` is an MCAP file or a rosbag2 folder, or :class:`SessionInputs` with the
    CLI's topic and calibration overrides. ``map`` is a map file or a
    :class:`~qrgraph.types.LandmarkMap`. ``detections`` replaces the detection front end
    (tests feed truth corners); ``detected`` is the front end's run made elsewhere, used as
    if made here (the survey's detection tasks); ``cache_dir`` keeps the detections there for
    a re-run.
    ``workers`` > 1 detects in that many spawned processes (then a script must guard its entry
    point with ``if __name__ == "__main__":``; the CLI uses one per core).
    ``command_line`` is the CLI's argv, for the summary's
    :class:`~qrgraph.api.records.Provenance` (None from the library).
    """
    from qrgraph.io.mapfile import load_run_map, map_name  # noqa: PLC0415

    options = options or RefineOptions()
    if isinstance(recording, SessionInputs):
        inputs = recording
    else:
        inputs = SessionInputs(recording_path=Path(recording))
    source = Path(map) if isinstance(map, str) else map
    t = time.perf_counter()
    landmark_map = load_run_map(source)
    opened = open_session(inputs)
    timings = {"open_s": time.perf_counter() - t}
    found = None if detections is None else list(detections(opened[0], opened[1]))
    return refine_opened(
        *opened,
        options,
        landmark_map=landmark_map,
        map_name=map_name(source),
        detections=found,
        detected=detected,
        cache_dir=cache_dir,
        workers=workers,
        timings=timings,
        command_line=command_line,
    )


def _keeping_findings(
    run: Callable[Concatenate[Recording, SessionLayout, P], R],
) -> Callable[Concatenate[Recording, SessionLayout, P], R]:
    """``run``, whose :class:`QrgraphError` carries the recording's and layout's findings.

    A damaged recording's warnings are often the cause of the error, so the commands print
    them before it (:attr:`QrgraphError.findings`).
    """

    @functools.wraps(run)
    def wrapped(recording: Recording, layout: SessionLayout, /, *args: P.args, **kw: P.kwargs) -> R:
        try:
            return run(recording, layout, *args, **kw)
        except QrgraphError as err:
            err.findings = (*recording.findings, *layout.findings, *err.findings)
            raise

    return wrapped


@_keeping_findings
def refine_opened(
    recording: Recording,
    layout: SessionLayout,
    tf: TfTree,
    options: RefineOptions,
    *,
    landmark_map: LandmarkMap | None,
    map_name: str | None = None,
    detections: Iterable[Detection] | None = None,
    detected: FrontEndRun | None = None,
    cache_dir: Path | None = None,
    workers: int = 1,
    timings: dict[str, float] | None = None,
    command_line: Sequence[str] | None = None,
) -> RefineResult:
    """:func:`refine` on a recording already opened, with its map already loaded.

    The run's :class:`~qrgraph.api.records.Provenance` is made here, once, before any work:
    what ran (version, ``command_line``, ``options``), on which files (their SHA-256), when.
    """
    from qrgraph.graph.estimate import estimate  # noqa: PLC0415
    from qrgraph.graph.observability import split_landmarks  # noqa: PLC0415

    options.check(layout)
    timings = dict(timings or {})
    t = time.perf_counter()
    provenance = Provenance.of(recording.path, recording.files, options, command_line=command_line)
    timings["input_hash_s"] = time.perf_counter() - t
    t = time.perf_counter()
    detection_counts = stamps = None
    if detections is None:  # the front end: every camera frame gets a pose
        if detected is None:
            found_now, detection_counts = _detect(recording, layout, cache_dir, workers)
        else:
            found_now, detection_counts = list(detected.detections), _counts(detected.report)
        from qrgraph.api.session import ordered_camera_stamps  # noqa: PLC0415

        stamps, backwards = ordered_camera_stamps(recording, layout)
        if detected is not None:  # after the stamps' pass, which finds damaged chunks again
            recording.findings.extend(f for f in detected.findings if f not in recording.findings)
        detections = [d for d in found_now if d.stamp_ns not in backwards.get(d.camera, ())]
    session = read_session(
        recording,
        layout,
        tf,
        detections,
        camera_stamps_ns=stamps,
        detection_counts=detection_counts,
    )
    timings["read_s"] = time.perf_counter() - t
    check_odometry_overlap(session, layout.odom_topic, recording.path)
    if not session.detections:
        names = [c.name for c in layout.cameras]
        msg = f"{recording.path} has no usable detections (cameras: {names}){why_none(session)}"
        raise GraphError(msg)
    given = (*layout.findings, *recording.findings)

    def problem_of(s: SessionData) -> tuple[Problem, list[str]]:
        return make_session_problem(
            s,
            landmark_map,
            planar=options.planar,
            sigma_px=options.sigma_px,
            odometry_noise=options.odometry_noise(),
            prior_settings=options.first_pass_priors(),
            findings=given,
            motion_prior=options.motion_prior_of(has_odometry=s.odometry is not None),
        )

    session, association = associated_odometry(
        session, options.odom_association, layout.odom_topic, lambda s: problem_of(s)[0]
    )
    problem, rejected_payloads = problem_of(session)
    unseen = check_map_seen(landmark_map, problem.landmark_ids, map_name)
    problem = replace(problem, findings=(*problem.findings, *unseen, *split_landmarks(problem)))
    settings = options.solve_settings(problem)
    selfcal = settings.graph.selfcal
    if selfcal is not None:
        from qrgraph.graph.selfcal import require_supported  # noqa: PLC0415

        require_supported(problem, selfcal)
    offsets: tuple[TimeOffset, ...] = ()
    if options.time_offset is not None:
        t = time.perf_counter()
        offsets = _time_offsets(session, lambda s: problem_of(s)[0], settings, options)
        timings["time_offset_s"] = time.perf_counter() - t
        session = replace(
            shifted_session(session, {o.camera: o.offset_ns for o in offsets}),
            findings=(*session.findings, *widening_findings(offsets, options.time_offset)),
        )
        problem, rejected_payloads = problem_of(session)
    if selfcal is not None and selfcal.extrinsics and options.extrinsics == "auto":
        mounts = _mounts_refined(problem, selfcal.reference_camera)
        problem = replace(problem, findings=(*problem.findings, mounts))
    found = estimate(
        problem,
        settings,
        odometry_name=str(layout.odom_topic),
        map_name=map_name,
        noise_given=options.odometry_noise() is not None,
        association=association,
    )
    summary = RefineSummary.of(
        found,
        session,
        recording=str(recording.path),
        rejected_payloads=tuple(rejected_payloads),
        offsets=offsets,
        timings_s={**timings, **found.timings_s, **found.solution.timings_s},
        landmark_map=landmark_map,
        map_name=map_name,
        association=association,
        provenance=provenance,
    )
    return RefineResult(
        estimate=found, session=session, summary=summary, base_frame=layout.base_frame
    )


def _mounts_refined(problem: Problem, reference: str | None) -> Finding:
    """What ``--refine-extrinsics auto`` chose on a rig of several cameras."""
    return info(
        "camera_mounts_refined",
        f"the camera mounts (T_base_cam) of this rig of {len(problem.cameras)} cameras are"
        f" estimated against camera {reference!r}'s, which defines the base frame, each with"
        " its tf as a prior: the codes that several cameras see fix where each camera sits."
        " A mount whose tf lies within 3 sigmas of its estimate is held at the tf; give"
        " --refine-extrinsics off to hold them all",
        cameras=sorted(problem.cameras),
        reference_camera=reference,
    )


def _detect(
    recording: Recording, layout: SessionLayout, cache_dir: Path | None, workers: int
) -> tuple[list[Detection], dict[str, object]]:
    """The detections of all cameras, and the detection run's counts for ``summary.json``.

    Images go through the detection cache in ``cache_dir`` when one is given, so that an
    interrupted run resumes where it stopped; recorded detections are only converted.
    """
    from qrgraph.detection.cache import detect_cached  # noqa: PLC0415
    from qrgraph.detection.stream import DetectSettings  # noqa: PLC0415

    images = any(camera.image_topic is not None for camera in layout.cameras)
    cache = cache_dir if images else None
    run = detect_cached(recording, layout, DetectSettings(), cache, workers=workers)
    return [row.detection for row in run.rows], _counts(run.report)


def _counts(run: DetectReport) -> dict[str, object]:
    """A detection run's counts, as ``summary.json``'s ``detection`` gives them."""
    report = run.to_json()
    keys = ("frames", "frames_skipped", "codes_found", "detections", "cached")
    more = ("quad_rejections", "payload_rejections", "conflicts", "findings")
    return {key: report[key] for key in (*keys, *more) if key in report}


def _time_offsets(
    session: SessionData,
    problem_of: Callable[[SessionData], Problem],
    settings: SolveSettings,
    options: RefineOptions,
) -> tuple[TimeOffset, ...]:
    """Each camera's image-stamp delay, searched on the part of the session every trial sees.

    A search that ends on its range's edge is repeated over a wider range, and refused when
    it still does (:func:`~qrgraph.graph.timeoffset.widened_search`).
    """
    from qrgraph.graph.estimate import estimate_time_offsets  # noqa: PLC0415
    from qrgraph.graph.timeoffset import widened_search  # noqa: PLC0415

    given = options.time_offset
    assert given is not None
    search: TimeOffsetSettings | None = given
    found: tuple[TimeOffset, ...] = ()
    while search is not None:
        inner = offset_search_session(session, search.range_ms)

        def problem_at(offsets_ns: dict[str, int], inner: SessionData = inner) -> Problem:
            return problem_of(shifted_session(inner, offsets_ns))

        found = estimate_time_offsets(problem_at, settings, search)
        search = widened_search(search, found, given)
    return found
