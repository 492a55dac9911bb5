"""``qrgraph.survey``: several sessions of one site in, one site map out, in memory.

Each session is refined on its own (:func:`~qrgraph.api.refine.refine`), in parallel on an
executor (local processes by default, Ray with :class:`RayExecutor`), and reduced to a
Gaussian over the landmarks it saw (:func:`qrgraph.graph.fuse.reduce_session`). A label whose
estimate in a session disagrees with the previous session that saw it, beyond both their
covariances (chi-square) and by more than :attr:`SurveyOptions.moved_min_m`, was moved: it
becomes one site landmark per stretch of sessions, flagged ``moved_between_sessions``. The
site solve (:func:`qrgraph.graph.fuse.fuse`) then combines the sessions; ``mode="exact"``
solves one graph over all sessions' views instead (:func:`qrgraph.graph.fuse.solve_exact`).

A session that knew no landmark position (solved in a local frame) is placed in map through
the labels it shares with sessions already there (:func:`place_sessions`), and placed again
from the solved site until its frame settles. Labels ``missing`` and ``new`` are found from
where each session's cameras looked (:mod:`qrgraph.api.survey_changes`). Given ``map``
(``--map``, an earlier survey's ``landmarks.json``), each session is refined against it, a
label moved since left out of its priors, and the site is compared with it: labels
``moved_since_map``, ``missing`` and ``new`` (:mod:`qrgraph.api.survey_since`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import numpy.typing as npt

from qrgraph.api.executors import (
    RAY_HINT,
    Executor,
    LocalExecutor,
    RayExecutor,
    SurveyError,
    import_ray,
)
from qrgraph.api.records import LandmarkEstimate, RefinedTrajectory, RefineOptions, plain_json
from qrgraph.api.survey_place import place_sessions
from qrgraph.api.survey_since import MOVED_CHI2, MOVED_MIN_M, MovedTest
from qrgraph.types import Finding, info, warning

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from qrgraph.api.refine import FrontEndRun
    from qrgraph.api.survey_changes import SessionCoverage
    from qrgraph.api.survey_since import MapChanges, SetAside
    from qrgraph.graph.fuse import SessionGaussian
    from qrgraph.graph.observations import LandmarkPrior, Problem
    from qrgraph.graph.solve import Solution
    from qrgraph.types import LandmarkMap

F64 = npt.NDArray[np.float64]
__all__ = [
    "MOVED_CHI2",
    "MOVED_MIN_M",
    "RAY_HINT",
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "SessionOutcome",
    "SurveyError",
    "SurveyOptions",
    "SurveyResult",
    "import_ray",
    "place_sessions",
    "solve_site",
    "survey",
]

FIT_CHI2_MAX: Final = 9.0
"""Mean chi-square (3 dof) of a session's landmarks against the site map above which the
session fits the map badly (``session_fits_badly``)."""
SURVEY_OUTPUTS: Final = ("landmarks.json", "trajectories", "report.html", "survey.json")
"""The outputs of ``qrgraph survey``, written together; ``survey.json`` last."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SurveyOptions:
    """What a survey does: each session's refine, how the site is solved, what moved means.

    ``mode`` ``reduced`` fuses the sessions' Gaussians; ``exact`` solves one graph over all
    sessions' views (slower; the reference for the reduced solve). A label moved when its
    position differs between sessions (or from ``--map``) by a chi-square above ``moved_chi2``
    and by more than ``moved_min_m``.
    """

    refine: RefineOptions = field(default_factory=RefineOptions)
    mode: Literal["reduced", "exact"] = "reduced"
    moved_chi2: float = MOVED_CHI2
    moved_min_m: float = MOVED_MIN_M

    def moved_test(self) -> MovedTest:
        """The moved-label test, between sessions and against ``--map``."""
        return MovedTest(chi2=self.moved_chi2, min_m=self.moved_min_m)


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionTask:
    """One session to refine: what a worker process needs (picklable).

    With a ``landmark_map``, labels that ``moved`` since it are set aside (refined without
    their map position), ``set_aside`` from the start.
    """

    name: str
    recording: Path
    landmark_map: LandmarkMap | Path | None
    options: RefineOptions
    keep_problem: bool = False
    moved: MovedTest = field(default_factory=MovedTest)
    set_aside: tuple[str, ...] = ()
    detected: FrontEndRun | None = None
    """The session's detections, made by the detection tasks (None: detect in the task)."""

    @property
    def label(self) -> str:
        """What an error calls this task."""
        return f"session {self.name!r} ({self.recording}), refine and reduce"


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionOutcome:
    """A refined session reduced to plain records (what a worker returns).

    ``summary`` is the session's ``summary.json``; ``coverage`` where its cameras looked;
    ``problem`` and ``solution`` are kept only for the exact mode. ``T_map_local`` is where a
    session solved in a local frame (``gaussian.anchor`` set) was placed in map, and
    ``placed_through`` the labels that placed it; a placed session's trajectory, landmarks
    and coverage are in map. ``set_aside`` are the map labels it was refined without the
    map position of (:func:`~qrgraph.api.survey_since.refine_against_map`).
    """

    name: str
    recording: Path
    summary: dict[str, Any]
    trajectory: RefinedTrajectory
    landmarks: tuple[LandmarkEstimate, ...]
    gaussian: SessionGaussian
    priors: dict[str, LandmarkPrior]
    seconds: float
    coverage: SessionCoverage
    problem: Problem | None = None
    solution: Solution | None = None
    T_map_local: F64 | None = None
    placed_through: tuple[str, ...] = ()
    set_aside: tuple[SetAside, ...] = ()

    def placed(self, T_map_local: F64, through: Sequence[str]) -> SessionOutcome:
        """The session (of a local frame) with that frame at ``T_map_local`` (4, 4) in map."""
        T = np.asarray(T_map_local, dtype=np.float64)
        T_new_old = T if self.T_map_local is None else T @ np.linalg.inv(self.T_map_local)
        solution = self.solution
        if solution is not None:
            solution = replace(
                solution,
                T_map_base=T_new_old @ solution.T_map_base,
                T_map_landmark=T_new_old @ solution.T_map_landmark,
            )
        return replace(
            self,
            trajectory=RefinedTrajectory(
                stamps_ns=self.trajectory.stamps_ns,
                T_map_base=T_new_old @ self.trajectory.T_map_base,
            ),
            landmarks=tuple(
                replace(lm, T_map_landmark=T_new_old @ lm.T_map_landmark) for lm in self.landmarks
            ),
            gaussian=self.gaussian.placed(T),
            coverage=self.coverage.moved(T_new_old),
            solution=solution,
            T_map_local=T,
            placed_through=tuple(through),
        )


def refine_session(task: SessionTask) -> SessionOutcome:
    """Refine one session and reduce it (:func:`~qrgraph.graph.fuse.reduce_session`)."""
    from qrgraph.api.refine import refine  # noqa: PLC0415
    from qrgraph.api.survey_changes import session_coverage  # noqa: PLC0415
    from qrgraph.api.survey_since import refine_against_map  # noqa: PLC0415
    from qrgraph.graph.fuse import reduce_session  # noqa: PLC0415

    t = time.perf_counter()
    aside: tuple[SetAside, ...] = ()
    if task.landmark_map is None:
        result = refine(task.recording, options=task.options, detected=task.detected)
    else:
        result, aside = refine_against_map(
            task.recording,
            task.landmark_map,
            task.options,
            test=task.moved,
            forced=task.set_aside,
            detected=task.detected,
        )
    problem = _at_estimated_cameras(result.problem, result.solution)
    gaussian = reduce_session(problem, result.solution, task.options.solve_settings())
    return SessionOutcome(
        name=task.name,
        recording=task.recording,
        summary=result.summary.to_json(),
        trajectory=result.trajectory,
        landmarks=result.landmarks,
        gaussian=gaussian,
        priors=dict(result.problem.priors),
        seconds=time.perf_counter() - t,
        coverage=session_coverage(problem, result.solution.T_map_base),
        problem=problem if task.keep_problem else None,
        solution=result.solution if task.keep_problem else None,
        set_aside=aside,
    )


def _at_estimated_cameras(problem: Problem, solution: Solution) -> Problem:
    """``problem`` with the calibrations and mounts ``solution`` estimated, to be held there.

    The site solve holds each session's cameras (the E and C keys of two sessions would
    clash in one graph); a session that estimated its mounts is held at its estimate.
    """
    if not solution.cameras:
        return problem
    cameras = dict(problem.cameras)
    for estimate in solution.cameras:
        cameras[estimate.camera] = dataclasses.replace(
            cameras[estimate.camera],
            calibration=estimate.estimated,
            T_base_cam=estimate.T_base_cam_estimated,
        )
    return dataclasses.replace(problem, cameras=cameras)


@dataclass(frozen=True, slots=True, kw_only=True)
class SurveyLandmark:
    """One site landmark: a label, or one place of a label moved between sessions.

    ``landmark_id`` is the label's id; ``place`` counts its places (0 first), ``current``
    marks its last one, the one ``landmarks.json`` holds. ``position_covariance`` (3, 3) is in
    map. ``agreement`` lists each session after the first against the previous one: distance
    (m) and chi-square of their positions.
    """

    landmark_id: str
    family: str
    place: int
    current: bool
    T_map_landmark: F64
    size_m: float
    size_estimated: bool
    position_covariance: F64
    orientation_sigma_rad: float
    size_sigma_m: float
    sessions: tuple[str, ...]
    observations: int
    agreement: tuple[dict[str, Any], ...] = ()
    flags: tuple[str, ...] = ()
    """``missing`` or ``new`` (:mod:`qrgraph.api.survey_changes`); a moved label's places
    also carry ``moved_between_sessions``."""
    position_given: bool = False
    """Whether a payload or the map stated the label's position (a prior), else estimated."""

    @property
    def position_sigma_m(self) -> float:
        """1-sigma position (m), largest axis."""
        return math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(self.position_covariance)))))

    def estimate(self) -> LandmarkEstimate:
        """As a refined landmark (the ``landmarks.json`` entry)."""
        return LandmarkEstimate(
            landmark_id=self.landmark_id,
            family=self.family,
            T_map_landmark=self.T_map_landmark,
            size_m=self.size_m,
            size_estimated=self.size_estimated,
            position_sigma_m=self.position_sigma_m,
            orientation_sigma_rad=self.orientation_sigma_rad,
            size_sigma_m=None if math.isnan(self.size_sigma_m) else self.size_sigma_m,
            observations=self.observations,
            reprojection_rms_px=None,
            flags=(("moved_between_sessions",) if self.place or not self.current else ())
            + self.flags,
        )

    def to_json(self) -> dict[str, Any]:
        """The ``survey.json`` entry."""
        entry = self.estimate().to_json()
        entry.update(
            place=self.place,
            current=self.current,
            position_given=self.position_given,
            sessions=list(self.sessions),
            agreement=[plain_json(a) for a in self.agreement],
        )
        return entry


@dataclass(frozen=True, slots=True, kw_only=True)
class SurveyResult:
    """A survey: the sessions, the site landmarks and what was found.

    ``provenance`` is what ran, on which files and when (``survey.json`` ``provenance``),
    None for a result made by :func:`solve_site` alone. ``since_map`` compares the site
    with the ``--map`` given (None without one).
    """

    sessions: tuple[SessionOutcome, ...]
    landmarks: tuple[SurveyLandmark, ...]
    findings: tuple[Finding, ...]
    mode: str
    fit: dict[str, dict[str, Any]]
    timings_s: dict[str, float]
    provenance: dict[str, Any] | None = None
    since_map: MapChanges | None = None

    def site_map(self) -> tuple[LandmarkEstimate, ...]:
        """The current place of every label: what ``landmarks.json`` holds."""
        return tuple(lm.estimate() for lm in self.landmarks if lm.current)

    def trajectory(self, session: str) -> RefinedTrajectory:
        """The refined trajectory of the session named ``session``."""
        for outcome in self.sessions:
            if outcome.name == session:
                return outcome.trajectory
        msg = f"no session {session!r}; sessions: {[s.name for s in self.sessions]}"
        raise KeyError(msg)

    def to_json(self) -> dict[str, Any]:
        """``survey.json``."""
        sessions = []
        for outcome in self.sessions:
            counts = outcome.summary.get("counts", {})
            local = None
            if outcome.gaussian.anchor is not None:
                local = {
                    "anchor": outcome.gaussian.anchor,
                    "placed_through": list(outcome.placed_through),
                    "T_map_local": None
                    if outcome.T_map_local is None
                    else outcome.T_map_local.tolist(),
                }
            sessions.append(
                {
                    "name": outcome.name,
                    "recording": str(outcome.recording),
                    "landmarks_seen": list(outcome.gaussian.landmark_ids),
                    "summary": plain_json(
                        {
                            key: counts[key]
                            for key in ("frames", "detections", "detections_used", "landmarks")
                            if key in counts
                        }
                        | {"iterations": outcome.summary.get("solver", {}).get("iterations")}
                    ),
                    "local_frame": local,
                    "fit_to_map": plain_json(self.fit.get(outcome.name, {})),
                    "map_set_aside": [row.to_json() for row in outcome.set_aside],
                    "refine_s": outcome.seconds,
                }
            )
        return {
            "mode": self.mode,
            "sessions": sessions,
            "landmarks": [lm.to_json() for lm in self.landmarks],
            "findings": [f.to_json() for f in self.findings],
            "since_map": None if self.since_map is None else self.since_map.to_json(),
            "timings_s": self.timings_s,
            "provenance": self.provenance,
        }

    def report(self) -> str:
        """The text of ``report.html`` (:func:`qrgraph.evaluation.survey_report.survey_report`)."""
        from qrgraph.evaluation.survey_report import survey_report  # noqa: PLC0415

        positions = {o.name: o.trajectory.T_map_base[:, :3, 3] for o in self.sessions}
        text: str = survey_report(self.to_json(), positions)
        return text

    def write(
        self, out_dir: Path | str, *, force: bool = False, report: bool = True
    ) -> tuple[Path, ...]:
        """Write the survey's files (:data:`SURVEY_OUTPUTS`) as one set; ``survey.json`` last.

        ``landmarks.json``, ``trajectories/<session>.tum``, ``report.html`` (unless ``report``
        is false) and ``survey.json``; returns their paths. Every file is rendered in a
        staging folder and the set renamed into ``out_dir`` together
        (:func:`~qrgraph.io.atomic.staged_outputs`): a folder with a ``survey.json`` holds one
        survey's complete set, and no file of an earlier survey.
        """
        from qrgraph.api.outputs import check_outputs  # noqa: PLC0415
        from qrgraph.geometry import MAP_FRAME  # noqa: PLC0415
        from qrgraph.io.atomic import (  # noqa: PLC0415
            atomic_write_text,
            make_output_dir,
            staged_outputs,
        )
        from qrgraph.io.tum import write_tum  # noqa: PLC0415

        out = Path(out_dir)
        check_outputs(out, SURVEY_OUTPUTS, force=force)
        landmarks = {"frame": MAP_FRAME, "landmarks": [lm.to_json() for lm in self.site_map()]}
        texts = {
            "landmarks.json": _json_text(landmarks, out),
            "survey.json": _json_text(self.to_json(), out),
        }
        if report:
            texts["report.html"] = self.report()
        with staged_outputs(out, SURVEY_OUTPUTS, last="survey.json") as staging:
            make_output_dir(staging / "trajectories")
            for outcome in self.sessions:
                write_tum(
                    staging / "trajectories" / f"{outcome.name}.tum",
                    outcome.trajectory.to_trajectory(),
                )
            for name, text in texts.items():
                atomic_write_text(staging / name, text)
        written = [out / "landmarks.json"]
        written += [out / "trajectories" / f"{o.name}.tum" for o in self.sessions]
        written += [out / "report.html"] if report else []
        return (*written, out / "survey.json")


def _json_text(document: object, out_dir: Path) -> str:
    from qrgraph.errors import OutputError  # noqa: PLC0415

    try:
        return json.dumps(document, indent=1, allow_nan=False) + "\n"
    except ValueError as err:
        msg = f"cannot write the survey to {out_dir}: {err}"
        raise OutputError(msg) from err


def session_names(recordings: Sequence[Path]) -> list[str]:
    """A unique name per recording: its stem, else its folder's name, else numbered."""
    stems = [p.stem for p in recordings]
    names = [
        stem if stems.count(stem) == 1 else p.resolve().parent.name
        for p, stem in zip(recordings, stems, strict=True)
    ]
    return [name if names.count(name) == 1 else f"{name}_{k}" for k, name in enumerate(names)]


@dataclass(slots=True)
class Place:
    """One place of a label: the sessions (and their landmark index) that saw it there."""

    key: tuple[str, str]
    seen: list[tuple[int, int]]
    agreement: list[dict[str, Any]]


def _places(outcomes: Sequence[SessionOutcome], options: SurveyOptions) -> list[Place]:
    """Each label's places: a new one where a session disagrees with the one before."""
    by_key: dict[tuple[str, str], list[tuple[int, int]]] = {}
    for s, outcome in enumerate(outcomes):
        g = outcome.gaussian
        for j, lid in enumerate(g.landmark_ids):
            by_key.setdefault((g.families[j], lid), []).append((s, j))
    places: list[Place] = []
    for key, seen in by_key.items():
        place = Place(key=key, seen=[seen[0]], agreement=[])
        for s, j in seen[1:]:
            r, i = place.seen[-1]
            a, b = outcomes[r].gaussian, outcomes[s].gaussian
            d = b.T_map_landmark[j][:3, 3] - a.T_map_landmark[i][:3, 3]
            cov = a.position_covariance(i) + b.position_covariance(j)
            chi2 = float(d @ np.linalg.solve(cov, d))
            distance = float(np.linalg.norm(d))
            row = {
                "session": outcomes[s].name,
                "against": outcomes[r].name,
                "distance_m": distance,
                "chi2": chi2,
            }
            if options.moved_test().exceeds(distance, chi2):
                places.append(place)
                place = Place(key=key, seen=[], agreement=[])
                row["moved"] = True
            place.agreement.append(row)
            place.seen.append((s, j))
        places.append(place)
    return places


def survey(
    recordings: Sequence[Path | str],
    *,
    map: Path | str | LandmarkMap | None = None,  # noqa: A002 - the library's word for it
    options: SurveyOptions | None = None,
    executor: Executor | None = None,
    cache_dir: Path | None = None,
    command_line: Sequence[str] | None = None,
) -> SurveyResult:
    """Refine ``recordings`` (sessions of one site) and solve the site map, in memory.

    ``map`` (a file or a :class:`~qrgraph.types.LandmarkMap`, an earlier survey's
    ``landmarks.json``) is given to every session, and what changed since is found
    (:mod:`qrgraph.api.survey_since`): a session that saw a label another set aside is
    refined again without it. ``executor`` runs the tasks (default: :class:`LocalExecutor`):
    each session's opening and the detection of its time ranges
    (:mod:`qrgraph.api.survey_tasks`), then each session's refine and reduction; the site
    solve runs here, in the calling process. ``cache_dir`` keeps each session's detections
    there, as refine does; ``command_line`` is the CLI's argv, for the provenance.
    """
    from datetime import UTC, datetime  # noqa: PLC0415

    from qrgraph.api.survey_since import forced_set_aside, keep_own  # noqa: PLC0415
    from qrgraph.api.survey_tasks import detect_sessions  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map, map_name  # noqa: PLC0415

    started = datetime.now(UTC)
    options = options or SurveyOptions()
    paths = [Path(r) for r in recordings]
    if not paths:
        msg = "survey needs at least one recording"
        raise SurveyError(msg)
    for path in paths:
        if not path.exists():
            raise FileNotFoundError(path)
    source = Path(map) if isinstance(map, str) else map
    since = load_run_map(source)  # refused here, before any session is refined
    names = session_names(paths)
    executor = executor or LocalExecutor()
    t = time.perf_counter()
    with executor if isinstance(executor, AbstractContextManager) else nullcontext():
        detected = detect_sessions(paths, names, executor, cache_dir=cache_dir)
        timings = {"detect_s": time.perf_counter() - t}
        tasks = [
            SessionTask(
                name=name,
                recording=path,
                landmark_map=source,
                options=options.refine,
                keep_problem=options.mode == "exact",
                moved=options.moved_test(),
                detected=found,
            )
            for name, path, found in zip(names, paths, detected, strict=True)
        ]
        outcomes = executor.map(refine_session, tasks)
        for _ in tasks:  # until no session holds a label another one set aside
            again = forced_set_aside(outcomes)
            if not again:
                break
            redo = [replace(tasks[s], set_aside=labels) for s, labels in again.items()]
            for s, outcome in zip(again, executor.map(refine_session, redo), strict=True):
                outcomes[s] = keep_own(outcomes[s], outcome)
    timings["sessions_s"] = time.perf_counter() - t - timings["detect_s"]
    result = solve_site(outcomes, options, timings, since=since, since_name=map_name(source))
    provenance = _provenance(result.sessions, source, options, command_line, started)
    return replace(result, provenance=provenance)


def _provenance(
    outcomes: Sequence[SessionOutcome],
    source: Path | LandmarkMap | None,
    options: SurveyOptions,
    command_line: Sequence[str] | None,
    started: Any,  # noqa: ANN401 - a datetime
) -> dict[str, Any]:
    """``survey.json``'s provenance, in the form of refine's.

    The input files are every session's (from its own provenance, named by recording) and
    the ``--map`` file.
    """
    from qrgraph import __version__  # noqa: PLC0415
    from qrgraph.io.digest import sha256_file  # noqa: PLC0415

    files: list[dict[str, Any]] = []
    for outcome in outcomes:
        given = (outcome.summary.get("provenance") or {}).get("input", {})
        folder = outcome.recording if outcome.recording.is_dir() else outcome.recording.parent
        files.extend({**f, "name": str(folder / f["name"])} for f in given.get("files", []))
    if isinstance(source, Path):
        files.append(
            {
                "name": str(source),
                "size_bytes": source.stat().st_size,
                "sha256": sha256_file(source),
            }
        )
    return {
        "qrgraph_version": __version__,
        "command_line": None if command_line is None else list(command_line),
        "options": {
            "mode": options.mode,
            "moved_chi2": options.moved_chi2,
            "moved_min_m": options.moved_min_m,
            "refine": options.refine.to_json(),
        },
        "input": {
            "recording": ", ".join(str(o.recording) for o in outcomes),
            "map": None
            if source is None
            else str(source)
            if isinstance(source, Path)
            else "(given)",
            "files": files,
        },
        "run_utc": started.isoformat(timespec="seconds").replace("+00:00", "Z"),
    }


def solve_site(
    outcomes: Sequence[SessionOutcome],
    options: SurveyOptions | None = None,
    timings: dict[str, float] | None = None,
    *,
    since: LandmarkMap | None = None,
    since_name: str | None = None,
) -> SurveyResult:
    """The site map of sessions already refined and reduced (:func:`refine_session`).

    Sessions in a local frame are placed first (:func:`place_sessions`); the site solve then
    estimates their frames, and their trajectories and landmarks are returned in map. With
    ``since`` (the earlier map the sessions were refined against, named ``since_name``),
    the site is compared with it (:func:`~qrgraph.api.survey_since.map_changes`).
    """
    from qrgraph.api.survey_changes import change_findings, session_findings  # noqa: PLC0415
    from qrgraph.api.survey_since import map_changes  # noqa: PLC0415
    from qrgraph.graph.fuse import fuse, solve_exact  # noqa: PLC0415

    options = options or SurveyOptions()
    timings = dict(timings or {})
    t = time.perf_counter()
    outcomes = place_sessions(outcomes)
    places = _places(outcomes, options)
    site_of = [[-1] * len(o.gaussian.landmark_ids) for o in outcomes]
    for k, place in enumerate(places):
        for s, j in place.seen:
            site_of[s][j] = k
    priors = []
    for place in places:  # a session that set the label's map position aside says its prior
        aside = [(s, j) for s, j in place.seen if place.key[1] in _aside(outcomes[s])]
        s, j = (aside or place.seen)[0]
        priors.append(outcomes[s].priors.get(outcomes[s].gaussian.landmark_ids[j]))
    if options.mode == "exact":
        site, frames = _exact(outcomes, places, solve_exact, options)
    else:
        graph = options.refine.solve_settings().graph
        fused = fuse([o.gaussian for o in outcomes], site_of, priors, graph)
        site = [
            (
                lm.T_map_landmark,
                lm.size_m,
                lm.position_covariance,
                _largest_sigma(lm.covariance[:3, :3]),
                lm.size_sigma_m,
            )
            for lm in fused.landmarks
        ]
        frames = list(fused.T_map_local)
    outcomes = [
        o if T is None else o.placed(T, o.placed_through)
        for o, T in zip(outcomes, frames, strict=True)
    ]
    timings["site_s"] = time.perf_counter() - t
    landmarks = _site_landmarks(outcomes, places, site)
    changes = change_findings(outcomes, places, landmarks)
    since_map = None
    if since is not None:
        since_map, found = map_changes(
            since, outcomes, places, landmarks, test=options.moved_test(), map_name=since_name
        )
        changes += found
    flagged: dict[tuple[str, str], list[str]] = {}
    for finding in changes:
        key = (str(finding.data["family"]), str(finding.subject))
        flagged.setdefault(key, []).append(finding.kind)
    landmarks = [
        replace(
            lm,
            flags=tuple(
                dict.fromkeys(
                    kind
                    for kind in flagged.get((lm.family, lm.landmark_id), ())
                    if (kind == "missing" and lm.current) or (kind != "missing" and lm.place == 0)
                )
            ),
        )
        for lm in landmarks
    ]
    fit = _fit(outcomes, site_of, landmarks)
    findings = _moved_findings(landmarks, outcomes, places) + changes
    findings += session_findings(outcomes, fit, FIT_CHI2_MAX)
    return SurveyResult(
        sessions=tuple(outcomes),
        landmarks=tuple(landmarks),
        findings=tuple(sorted(findings, key=lambda f: f.severity == "info")),
        mode=options.mode,
        fit=fit,
        timings_s=timings,
        since_map=since_map,
    )


def _aside(outcome: SessionOutcome) -> set[str]:
    """The labels a session was refined without the map position of."""
    return {row.landmark_id for row in outcome.set_aside}


SiteRow = tuple[F64, float, F64, float, float]
"""A site landmark: T_map_landmark (4, 4), size, position covariance (3, 3) in map,
orientation sigma (rad), size sigma (m, NaN where known)."""


def _largest_sigma(cov: F64) -> float:
    return math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(cov)))))


def _site_id(place: Place, k: int) -> str:
    return f"{place.key[1]}#place{k}"


def _exact(
    outcomes: Sequence[SessionOutcome],
    places: Sequence[Place],
    solve_exact: Callable[..., tuple[Problem, Solution]],
    options: SurveyOptions,
) -> tuple[list[SiteRow], list[F64 | None]]:
    """The site landmarks of one graph over every session's views, and the local frames.

    A session in a local frame is started where :func:`place_sessions` put it; its frame is
    then the one laying its own landmark estimates onto the joint solution's.
    """
    from qrgraph.graph.fuse import frame_from_shared  # noqa: PLC0415

    site_ids: list[dict[str, str]] = [{} for _ in outcomes]
    for k, place in enumerate(places):
        for s, j in place.seen:
            site_ids[s][outcomes[s].gaussian.landmark_ids[j]] = _site_id(place, k)
    problems = [o.problem for o in outcomes]
    solutions = [o.solution for o in outcomes]
    if any(p is None for p in problems) or any(s is None for s in solutions):
        msg = "the exact mode needs each session's problem and solution"
        raise SurveyError(msg)
    joint, solution = solve_exact(problems, solutions, site_ids, options.refine.solve_settings())
    from qrgraph.graph.fuse import landmark_covariances  # noqa: PLC0415

    covs = landmark_covariances(joint, solution, options.refine.solve_settings())
    index = {lid: j for j, lid in enumerate(joint.landmark_ids)}
    frames: list[F64 | None] = []
    for s, outcome in enumerate(outcomes):
        if outcome.gaussian.anchor is None:
            frames.append(None)
            continue
        joint_T = [
            solution.T_map_landmark[index[site_ids[s][lid]]]
            for lid in outcome.gaussian.landmark_ids
        ]
        frames.append(frame_from_shared(list(outcome.gaussian.T_local_landmark), joint_T)[0])
    rows: list[SiteRow] = []
    for k, place in enumerate(places):
        j = index[_site_id(place, k)]
        T_map = solution.T_map_landmark[j]
        R_map = T_map[:3, :3]
        rows.append(
            (
                T_map,
                float(solution.size_m[j]),
                R_map @ covs[j][3:, 3:] @ R_map.T,
                _largest_sigma(covs[j][:3, :3]),
                float(solution.size_sigma_m[j]),
            )
        )
    return rows, frames


def _site_landmarks(
    outcomes: Sequence[SessionOutcome], places: Sequence[Place], site: Sequence[SiteRow]
) -> list[SurveyLandmark]:
    count: dict[tuple[str, str], int] = {}
    for place in places:
        count[place.key] = count.get(place.key, 0) + 1
    out = []
    seen_places: dict[tuple[str, str], int] = {}
    for place, (T_map, size, cov, rot_sigma, size_sigma) in zip(places, site, strict=True):
        n = seen_places.get(place.key, 0)
        seen_places[place.key] = n + 1
        observations = 0
        estimated = given = False
        for s, j in place.seen:
            lm = outcomes[s].landmarks[j]
            observations += lm.observations
            estimated = estimated or lm.size_estimated
            prior = outcomes[s].priors.get(lm.landmark_id)
            given = given or (prior is not None and prior.has_position)
        out.append(
            SurveyLandmark(
                landmark_id=place.key[1],
                family=place.key[0],
                place=n,
                current=n == count[place.key] - 1,
                T_map_landmark=np.asarray(T_map, dtype=np.float64),
                size_m=size,
                size_estimated=estimated,
                position_covariance=np.asarray(cov, dtype=np.float64),
                orientation_sigma_rad=rot_sigma,
                size_sigma_m=size_sigma,
                sessions=tuple(outcomes[s].name for s, _ in place.seen),
                observations=observations,
                agreement=tuple(place.agreement),
                position_given=given,
            )
        )
    return out


def _moved_findings(
    landmarks: Sequence[SurveyLandmark],
    outcomes: Sequence[SessionOutcome],
    places: Sequence[Place],
) -> list[Finding]:
    """A ``moved_between_sessions`` warning per move, with the displacement of the site solve."""
    found: list[Finding] = []
    previous: dict[tuple[str, str], SurveyLandmark] = {}
    for lm, place in zip(landmarks, places, strict=True):
        before = previous.get(place.key)
        previous[place.key] = lm
        if before is None:
            continue
        d = lm.T_map_landmark[:3, 3] - before.T_map_landmark[:3, 3]
        first = lm.sessions[0]
        found.append(
            warning(
                "moved_between_sessions",
                f"{lm.family} landmark {lm.landmark_id!r} moved by {100 * np.linalg.norm(d):.1f}"
                f" cm ({', '.join(f'{v:+.3f}' for v in d)} m in map) between session"
                f" {before.sessions[-1]!r} and session {first!r}; it is kept as one landmark"
                " per place, and landmarks.json holds its last place",
                lm.landmark_id,
                family=lm.family,
                displacement_m=[float(v) for v in d],
                distance_m=float(np.linalg.norm(d)),
                first_session=first,
                previous_session=before.sessions[-1],
            )
        )
    labels = len({p.key for p in places})
    found.append(
        info(
            "survey_solved",
            f"{len(outcomes)} sessions, {labels} labels in {len(landmarks)} places",
            sessions=len(outcomes),
            labels=labels,
            places=len(landmarks),
        )
    )
    return found


def _fit(
    outcomes: Sequence[SessionOutcome],
    site_of: Sequence[Sequence[int]],
    landmarks: Sequence[SurveyLandmark],
) -> dict[str, dict[str, Any]]:
    """Each session's landmarks against the site map: position RMS and mean chi-square."""
    fit: dict[str, dict[str, Any]] = {}
    for outcome, sites in zip(outcomes, site_of, strict=True):
        g = outcome.gaussian
        off, chi2 = [], []
        for j, k in enumerate(sites):
            d = g.T_map_landmark[j][:3, 3] - landmarks[k].T_map_landmark[:3, 3]
            off.append(float(np.linalg.norm(d)))
            chi2.append(float(d @ np.linalg.solve(g.position_covariance(j), d)))
        fit[outcome.name] = {
            "landmarks": len(sites),
            "position_rms_m": math.sqrt(float(np.mean(np.square(off)))) if off else None,
            "position_max_m": max(off) if off else None,
            "chi2_mean": float(np.mean(chi2)) if chi2 else None,
        }
    return fit
