"""``qrgraph.survey``: several sessions of one site in, one site map out, in memory.

Each session is refined on its own (:func:`~qrgraph.api.refine.refine`), in parallel on an
executor (local processes by default, Ray with :class:`RayExecutor`), and reduced to a
Gaussian over the landmarks it saw (:func:`qrgraph.graph.fuse.reduce_session`). A label whose
estimate in a session disagrees with the previous session that saw it, beyond both their
covariances (chi-square) and by more than :attr:`SurveyOptions.moved_min_m`, was moved: it
becomes one site landmark per stretch of sessions, flagged ``moved_between_sessions``. The
site solve (:func:`qrgraph.graph.fuse.fuse`) then combines the sessions; ``mode="exact"``
solves one graph over all sessions' views instead (:func:`qrgraph.graph.fuse.solve_exact`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from qrgraph.api.records import LandmarkEstimate, RefinedTrajectory, RefineOptions, plain_json
from qrgraph.errors import QrgraphError
from qrgraph.types import Finding, info, warning

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from qrgraph.graph.fuse import SessionGaussian
    from qrgraph.graph.observations import LandmarkPrior, Problem
    from qrgraph.graph.solve import Solution
    from qrgraph.types import LandmarkMap

F64 = npt.NDArray[np.float64]
T = TypeVar("T")
R = TypeVar("R")

MOVED_CHI2: Final = 16.27
"""Chi-square (3 degrees of freedom, p = 0.001) of a position difference that means moved."""
MOVED_MIN_M: Final = 0.05
"""Least position difference (m) flagged as a moved label, whatever the sigmas."""
RAY_HINT: Final = "pip install qrgraph[ray]"


class SurveyError(QrgraphError):
    """A survey could not run: no sessions, names that clash, a missing executor."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SurveyOptions:
    """What a survey does: each session's refine, how the site is solved, what moved means.

    ``mode`` ``reduced`` fuses the sessions' Gaussians; ``exact`` solves one graph over all
    sessions' views (slower; the reference for the reduced solve). A label moved when its
    position differs between sessions by a chi-square above ``moved_chi2`` and by more than
    ``moved_min_m``.
    """

    refine: RefineOptions = field(default_factory=RefineOptions)
    mode: Literal["reduced", "exact"] = "reduced"
    moved_chi2: float = MOVED_CHI2
    moved_min_m: float = MOVED_MIN_M


class Executor(Protocol):
    """Runs one function over many inputs, in any order, and returns the results in order."""

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """``[function(item) for item in items]``, computed wherever the executor runs."""
        ...


@dataclass(frozen=True, slots=True)
class LocalExecutor:
    """A pool of ``workers`` local processes (None: one per core, at most one per item)."""

    workers: int | None = None

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """Run ``function`` over ``items`` in a ``ProcessPoolExecutor``, one core per worker.

        Each worker is pinned to a core of its own (where the platform allows), so that the
        detection inside it runs on one core instead of spawning a pool per worker.
        """
        context = multiprocessing.get_context("spawn")
        workers = min(self.workers or os.cpu_count() or 1, max(len(items), 1))
        counter = context.Value("i", 0)
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_pin, initargs=(counter,)
        ) as pool:
            return list(pool.map(function, items))


def _pin(counter: Any) -> None:  # noqa: ANN401 - a multiprocessing Value
    """Pin this worker process to one core, the next one free."""
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - platforms without affinity
        return
    with counter.get_lock():
        k = int(counter.value)
        counter.value = k + 1
    cores = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cores[k % len(cores)]})


@dataclass(frozen=True, slots=True)
class RayExecutor:
    """Ray tasks: a local Ray (``ray.init()``) or the cluster at ``address`` (or RAY_ADDRESS).

    A Ray already initialized in this process is used as it is.
    """

    address: str | None = None

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """Run ``function`` over ``items`` as Ray tasks, one per item."""
        ray = import_ray()
        if not ray.is_initialized():
            ray.init(address=self.address or os.environ.get("RAY_ADDRESS"))
        remote = ray.remote(function)
        return list(ray.get([remote.remote(item) for item in items]))


def import_ray() -> Any:  # noqa: ANN401 - ray is an optional dependency without stubs here
    """The ``ray`` module, or a :class:`SurveyError` saying how to install it."""
    try:
        import ray  # noqa: PLC0415
    except ImportError as err:
        msg = f"the Ray executor needs ray, which is not installed: {RAY_HINT}"
        raise SurveyError(msg) from err
    return ray


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionTask:
    """One session to refine: what a worker process needs (picklable)."""

    name: str
    recording: Path
    landmark_map: LandmarkMap | Path | None
    options: RefineOptions
    keep_problem: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionOutcome:
    """A refined session reduced to plain records (what a worker returns).

    ``summary`` is the session's ``summary.json``; ``problem`` and ``solution`` are kept only
    for the exact mode.
    """

    name: str
    recording: Path
    summary: dict[str, Any]
    trajectory: RefinedTrajectory
    landmarks: tuple[LandmarkEstimate, ...]
    gaussian: SessionGaussian
    priors: dict[str, LandmarkPrior]
    seconds: float
    problem: Problem | None = None
    solution: Solution | None = None


def refine_session(task: SessionTask) -> SessionOutcome:
    """Refine one session and reduce it (:func:`~qrgraph.graph.fuse.reduce_session`)."""
    from qrgraph.api.refine import refine  # noqa: PLC0415
    from qrgraph.graph.fuse import reduce_session  # noqa: PLC0415

    t = time.perf_counter()
    result = refine(task.recording, map=task.landmark_map, options=task.options)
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
        problem=problem if task.keep_problem else None,
        solution=result.solution if task.keep_problem else None,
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
            flags=("moved_between_sessions",) if self.place or not self.current else (),
        )

    def to_json(self) -> dict[str, Any]:
        """The ``survey.json`` entry."""
        entry = self.estimate().to_json()
        entry.update(
            place=self.place, current=self.current, sessions=list(self.sessions), agreement=[]
        )
        entry["agreement"] = [plain_json(a) for a in self.agreement]
        return entry


@dataclass(frozen=True, slots=True, kw_only=True)
class SurveyResult:
    """A survey: the sessions, the site landmarks and what was found."""

    sessions: tuple[SessionOutcome, ...]
    landmarks: tuple[SurveyLandmark, ...]
    findings: tuple[Finding, ...]
    mode: str
    fit: dict[str, dict[str, Any]]
    timings_s: dict[str, float]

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
            counts = {
                key: outcome.summary[key]
                for key in ("frames", "detections", "landmarks", "iterations")
                if key in outcome.summary
            }
            sessions.append(
                {
                    "name": outcome.name,
                    "recording": str(outcome.recording),
                    "landmarks_seen": list(outcome.gaussian.landmark_ids),
                    "summary": plain_json(counts),
                    "fit_to_map": plain_json(self.fit.get(outcome.name, {})),
                    "refine_s": outcome.seconds,
                }
            )
        return {
            "mode": self.mode,
            "sessions": sessions,
            "landmarks": [lm.to_json() for lm in self.landmarks],
            "findings": [f.to_json() for f in self.findings],
            "timings_s": self.timings_s,
        }

    def write(self, out_dir: Path | str, *, force: bool = False) -> tuple[Path, ...]:
        """Write ``landmarks.json``, ``trajectories/<session>.tum`` and ``survey.json`` (last)."""
        from qrgraph.api.outputs import check_outputs  # noqa: PLC0415
        from qrgraph.geometry import MAP_FRAME  # noqa: PLC0415
        from qrgraph.io.atomic import atomic_write_text, make_output_dir  # noqa: PLC0415
        from qrgraph.io.tum import write_tum  # noqa: PLC0415

        out = Path(out_dir)
        check_outputs(out, ("landmarks.json", "survey.json", "trajectories"), force=force)
        landmarks = {"frame": MAP_FRAME, "landmarks": [lm.to_json() for lm in self.site_map()]}
        texts = {
            "landmarks.json": _json_text(landmarks, out),
            "survey.json": _json_text(self.to_json(), out),
        }
        (out / "survey.json").unlink(missing_ok=True)
        make_output_dir(out / "trajectories")
        written = []
        for outcome in self.sessions:
            path = out / "trajectories" / f"{outcome.name}.tum"
            write_tum(path, outcome.trajectory.to_trajectory())
            written.append(path)
        for name in ("landmarks.json", "survey.json"):
            atomic_write_text(out / name, texts[name])
            written.append(out / name)
        return tuple(written)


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
class _Place:
    """One place of a label: the sessions (and their landmark index) that saw it there."""

    key: tuple[str, str]
    seen: list[tuple[int, int]]
    agreement: list[dict[str, Any]]


def _places(outcomes: Sequence[SessionOutcome], options: SurveyOptions) -> list[_Place]:
    """Each label's places: a new one where a session disagrees with the one before."""
    by_key: dict[tuple[str, str], list[tuple[int, int]]] = {}
    for s, outcome in enumerate(outcomes):
        g = outcome.gaussian
        for j, lid in enumerate(g.landmark_ids):
            by_key.setdefault((g.families[j], lid), []).append((s, j))
    places: list[_Place] = []
    for key, seen in by_key.items():
        place = _Place(key=key, seen=[seen[0]], agreement=[])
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
            if chi2 > options.moved_chi2 and distance > options.moved_min_m:
                places.append(place)
                place = _Place(key=key, seen=[], agreement=[])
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
) -> SurveyResult:
    """Refine ``recordings`` (sessions of one site) and solve the site map, in memory.

    ``map`` (a file or a :class:`~qrgraph.types.LandmarkMap`) is given to every session;
    ``executor`` runs the per-session refines (default: :class:`LocalExecutor`).
    """
    options = options or SurveyOptions()
    paths = [Path(r) for r in recordings]
    if not paths:
        msg = "survey needs at least one recording"
        raise SurveyError(msg)
    for path in paths:
        if not path.exists():
            raise FileNotFoundError(path)
    source = Path(map) if isinstance(map, str) else map
    tasks = [
        SessionTask(
            name=name,
            recording=path,
            landmark_map=source,
            options=options.refine,
            keep_problem=options.mode == "exact",
        )
        for name, path in zip(session_names(paths), paths, strict=True)
    ]
    t = time.perf_counter()
    outcomes = (executor or LocalExecutor()).map(refine_session, tasks)
    return solve_site(outcomes, options, {"sessions_s": time.perf_counter() - t})


def solve_site(
    outcomes: Sequence[SessionOutcome],
    options: SurveyOptions | None = None,
    timings: dict[str, float] | None = None,
) -> SurveyResult:
    """The site map of sessions already refined and reduced (:func:`refine_session`)."""
    from qrgraph.graph.fuse import fuse, solve_exact  # noqa: PLC0415

    options = options or SurveyOptions()
    timings = dict(timings or {})
    t = time.perf_counter()
    places = _places(outcomes, options)
    site_of = [[-1] * len(o.gaussian.landmark_ids) for o in outcomes]
    for k, place in enumerate(places):
        for s, j in place.seen:
            site_of[s][j] = k
    priors = []
    for place in places:
        s, j = place.seen[0]
        priors.append(outcomes[s].priors.get(outcomes[s].gaussian.landmark_ids[j]))
    if options.mode == "exact":
        site = _exact(outcomes, places, solve_exact, options)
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
    timings["site_s"] = time.perf_counter() - t
    landmarks = _site_landmarks(outcomes, places, site)
    findings = _moved_findings(landmarks, outcomes, places)
    fit = _fit(outcomes, site_of, landmarks)
    return SurveyResult(
        sessions=tuple(outcomes),
        landmarks=tuple(landmarks),
        findings=tuple(findings),
        mode=options.mode,
        fit=fit,
        timings_s=timings,
    )


SiteRow = tuple[F64, float, F64, float, float]
"""A site landmark: T_map_landmark (4, 4), size, position covariance (3, 3) in map,
orientation sigma (rad), size sigma (m, NaN where known)."""


def _largest_sigma(cov: F64) -> float:
    return math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(cov)))))


def _site_id(place: _Place, k: int) -> str:
    return f"{place.key[1]}#place{k}"


def _exact(
    outcomes: Sequence[SessionOutcome],
    places: Sequence[_Place],
    solve_exact: Callable[..., tuple[Problem, Solution]],
    options: SurveyOptions,
) -> list[SiteRow]:
    """The site landmarks of one graph over every session's views."""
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
    return rows


def _site_landmarks(
    outcomes: Sequence[SessionOutcome], places: Sequence[_Place], site: Sequence[SiteRow]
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
        estimated = False
        for s, j in place.seen:
            lm = outcomes[s].landmarks[j]
            observations += lm.observations
            estimated = estimated or lm.size_estimated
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
            )
        )
    return out


def _moved_findings(
    landmarks: Sequence[SurveyLandmark],
    outcomes: Sequence[SessionOutcome],
    places: Sequence[_Place],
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
