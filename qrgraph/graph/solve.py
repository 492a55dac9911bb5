"""Levenberg-Marquardt over the whole session, marginals, and the :class:`Solution` record."""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Final, Literal

import gtsam
import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError
from qrgraph.geometry import landmark_corners, project_points
from qrgraph.graph.build import (
    UNIT_CORNERS,
    Built,
    GraphSettings,
    build_graph,
    planar_tie_sigmas,
    solved_plane,
)
from qrgraph.graph.codeless import reduce_problem
from qrgraph.graph.gauge import fit_gauge, moved, prior_error
from qrgraph.graph.growth import TIE_CHI2
from qrgraph.graph.init import Initial, datum, initialize, require_initialized
from qrgraph.graph.keys import L, P, S, X
from qrgraph.graph.observability import diagnose
from qrgraph.graph.repair import repair
from qrgraph.graph.selfcal import estimated_cameras, solved_cameras
from qrgraph.types import Finding, info, warning

if TYPE_CHECKING:
    from qrgraph.graph.codeless import Reduction
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.selfcal import CameraEstimate

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class SolveSettings:
    """Solver options.

    LM stops once an iteration lowers the error by less than ``relative_error_tol`` of it.
    ``remaining_error_tol`` > 0 also stops it once the error still to gain, extrapolated from
    the last decreases as a geometric series, is below that fraction of the error
    (:func:`converged`); it is off by default because it stops the audit's leave-one-out
    solves early (``docs/performance.md``).
    """

    graph: GraphSettings = field(default_factory=GraphSettings)
    ordering: Literal["METIS", "COLAMD"] = "METIS"
    max_iterations: int = 100
    relative_error_tol: float = 1e-5
    remaining_error_tol: float = 0.0
    marginals: bool = True
    frame_sigmas: bool = True
    """With ``marginals``, also the pose sigmas of :func:`sampled_frames`."""
    reject_px: float = 5.0
    compose_codeless: bool = True
    """Compose the frames that see no code out of the graph (:mod:`qrgraph.graph.codeless`),
    placing them from their odometry after the solve; False: every frame is a variable."""
    loose_corner_sigma_m: float | None = 0.01
    """Converge first with the corner geometry this soft (m), then tight; None: tight only.
    With the stiff geometry alone LM can stop while still crawling towards the optimum (a
    map of many weakly held tags)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Solution:
    """The refined session.

    - ``frame_stamps_ns`` (F,) and ``T_map_base`` (F, 4, 4);
    - per landmark (M,): ``landmark_ids``, ``T_map_landmark`` (M, 4, 4), ``size_m``,
      ``size_estimated``, 1-sigma ``position_sigma_m`` (largest axis, map frame),
      ``orientation_sigma_rad`` (largest axis) and ``size_sigma_m`` (NaN when not computed or
      known), ``observations`` (detections used), ``reprojection_rms_px`` and ``flags``;
    - ``anchor``: the landmark fixing a local frame, when no landmark pose was known;
    - ``cameras``: published against estimated calibrations when the graph estimated them
      (``GraphSettings.selfcal``), else empty;
    - ``sigma_frames`` and their pose sigmas: a sample of the trajectory's uncertainty.
    """

    frame_stamps_ns: npt.NDArray[np.int64]
    T_map_base: F64
    landmark_ids: tuple[str, ...]
    T_map_landmark: F64
    size_m: F64
    size_estimated: npt.NDArray[np.bool_]
    position_sigma_m: F64
    orientation_sigma_rad: F64
    size_sigma_m: F64
    observations: npt.NDArray[np.int64]
    reprojection_rms_px: F64
    flags: tuple[tuple[str, ...], ...]
    anchor: str | None
    iterations: int
    initial_error: float
    final_error: float
    rejected: tuple[str, ...]
    findings: tuple[Finding, ...]
    timings_s: dict[str, float]
    cameras: tuple[CameraEstimate, ...] = ()
    sigma_frames: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    """Frames (indices) whose marginal pose sigmas were computed (:func:`sampled_frames`)."""
    frame_position_sigma_m: F64 = field(default_factory=lambda: np.zeros(0))
    """1-sigma position (m, largest axis) of each of ``sigma_frames``."""
    frame_orientation_sigma_rad: F64 = field(default_factory=lambda: np.zeros(0))
    """1-sigma orientation (rad, largest axis) of each of ``sigma_frames``."""
    frame_variables: int = 0
    """Frames whose base pose was a variable of the graph; the others were placed from their
    odometry after the solve (:mod:`qrgraph.graph.codeless`)."""


_KEY_RE = re.compile(r"variable\s+(\d+)")


def _describe_key(problem: Problem, key: int) -> str:
    sym = gtsam.Symbol(key)
    ch, index = chr(sym.chr()), int(sym.index())
    if ch in "xv" and index < problem.n_frames:
        what = "base pose" if ch == "x" else "velocity (motion prior)"
        return f"the {what} of frame {index} (at {problem.when_frames(index)})"
    if ch in "lps" and ch != "p":
        return f"landmark {problem.landmark_ids[index]!r}"
    if ch in "pq":
        return f"corner {index % 4} of landmark {problem.landmark_ids[index // 4]!r}"
    if ch in "ce" and index < len(problem.cameras):
        what = "calibration" if ch == "c" else "T_base_cam"
        return f"the {what} of camera {sorted(problem.cameras)[index]!r}"
    if ch == "g":
        return "the level plane the base moves in (planar motion)"
    return f"variable {ch}{index}"


def is_singular(err: Exception) -> bool:
    """Whether ``err`` is GTSAM's IndeterminantLinearSystem (spelled Indeterminate in 4.3)."""
    return "ndetermina" in str(err)


def singular_variable(problem: Problem, err: Exception) -> str:
    """The variable a GTSAM indeterminant-system error names, in the problem's terms."""
    match = _KEY_RE.search(str(err))
    return _describe_key(problem, int(match.group(1))) if match else "an unknown variable"


def elimination_ordering(problem: Problem, built: Built, settings: SolveSettings) -> Any:  # noqa: ANN401
    """``settings.ordering`` (METIS or COLAMD) of ``built``, landmark poses and sizes last.

    Computed once and reused by every LM iteration, the outlier re-solve and the marginals,
    whose landmark covariances then come straight from the root clique. A variable that only
    unary factors hold (a camera mount held by its prior alone) goes first, outside the
    ordering's input: GTSAM's METIS ordering crashes the process on a graph with such an
    isolated variable.
    """
    graph = built.graph
    linked = gtsam.NonlinearFactorGraph()
    for n in range(graph.size()):
        factor = graph.at(n)
        if factor is not None and len(factor.keys()) > 1:
            linked.push_back(factor)
    in_links = set(linked.keyVector())
    alone = [key for key in graph.keyVector() if key not in in_links]
    if not linked.size():
        base = gtsam.Ordering()
    elif settings.ordering == "METIS":
        base = gtsam.Ordering.MetisNonlinearFactorGraph(linked)
    else:
        base = gtsam.Ordering.ColamdNonlinearFactorGraph(linked)
    last = [L(j) for j in range(problem.n_landmarks)]
    last += [S(j) for j in range(problem.n_landmarks) if problem.size_known(j) is None]
    moved = set(last)
    keys = [key for key in (base.at(n) for n in range(base.size())) if key not in moved]
    keys = [key for key in alone if key not in moved] + keys
    return gtsam.Ordering([*keys, *(key for key in last if built.values.exists(key))])


_NONE: Final = np.zeros(0, dtype=np.int64)
"""No frames."""

SHRINKING: Final = 0.5
"""Largest ratio of consecutive LM decreases taken as fast, geometric convergence."""


def converged(errors: list[float], settings: SolveSettings) -> bool:
    """Whether LM has converged after the errors ``errors`` (initial first, then per iteration).

    GTSAM's own test (a decrease below ``relative_error_tol`` of the error, or below 1e-9, or
    an increase), or: each of the last three decreases is less than :data:`SHRINKING` of the
    one before (largest ratio ``r``), and the error still to gain, ``decrease * r / (1 - r)``,
    is below ``remaining_error_tol`` of the error. Solves that converge slowly or unevenly
    (leave-one-out solves of the audit, crawling anchored sessions) fail the ratio test and
    run to GTSAM's test.
    """
    if len(errors) < 2 or not math.isfinite(errors[-1]):
        return len(errors) >= 2
    decrease = errors[-2] - errors[-1]
    if decrease <= max(1e-9, settings.relative_error_tol * errors[-2]):
        return True
    decreases = -np.diff(errors[-4:])
    if settings.remaining_error_tol <= 0 or decreases.size < 3 or np.any(decreases <= 0):
        return False
    ratio = float(np.max(decreases[1:] / decreases[:-1]))
    if ratio >= SHRINKING:
        return False
    return decrease * ratio / (1 - ratio) < settings.remaining_error_tol * errors[-1]


def optimize(
    problem: Problem,
    built: Built,
    settings: SolveSettings,
    ordering: Any = None,  # noqa: ANN401
) -> tuple[Any, int, float, float]:
    """Run LM; translate an indeterminant system into a GraphError naming the variable."""
    params = gtsam.LevenbergMarquardtParams()
    params.setOrdering(
        ordering if ordering is not None else elimination_ordering(problem, built, settings)
    )
    initial_error = float(built.graph.error(built.values))
    optimizer = gtsam.LevenbergMarquardtOptimizer(built.graph, built.values, params)
    errors = [initial_error]
    try:
        while optimizer.iterations() < settings.max_iterations:
            optimizer.iterate()
            errors.append(float(optimizer.error()))
            if optimizer.lambda_() >= params.getlambdaUpperBound() or converged(errors, settings):
                break
        result = optimizer.values()
    except RuntimeError as err:
        if not is_singular(err):
            raise
        msg = (
            f"the factor graph is singular near {singular_variable(problem, err)}: nothing"
            " constrains it enough (seen from too few views, or no odometry or prior ties it);"
            " add views, odometry or a prior"
        )
        raise GraphError(msg) from err
    return result, int(optimizer.iterations()), initial_error, errors[-1]


def reprojection_rms(
    problem: Problem,
    T_map_base: F64,
    T_map_landmark: F64,
    size_m: F64,
    active: npt.NDArray[np.bool_],
) -> F64:
    """RMS reprojection error (D,) in pixels of each detection (NaN where inactive)."""
    out = np.full(len(problem.detections), np.nan)
    by_camera: dict[str, list[int]] = {}
    for d in np.flatnonzero(active):
        by_camera.setdefault(problem.detections[int(d)].camera, []).append(int(d))
    unit = landmark_corners(1.0)
    for name, ds in by_camera.items():
        cam = problem.cameras[name]
        frames, lms = problem.det_frame[ds], problem.det_landmark[ds]
        T_map_cam = T_map_base[frames] @ cam.T_base_cam
        R_cam_map = np.transpose(T_map_cam[:, :3, :3], (0, 2, 1))
        p_map = (
            np.einsum("dab,kb->dka", T_map_landmark[lms, :3, :3], unit) * size_m[lms, None, None]
            + T_map_landmark[lms, None, :3, 3]
        )
        p_cam = np.einsum("dab,dkb->dka", R_cam_map, p_map - T_map_cam[:, None, :3, 3])
        behind = np.any(p_cam[..., 2] <= 0, axis=1)
        p_cam[..., 2] = np.where(p_cam[..., 2] <= 0, 1.0, p_cam[..., 2])
        cal = cam.calibration
        uv = project_points(p_cam.reshape(-1, 3), cal.K, cal.distortion_model, cal.D).reshape(
            -1, 4, 2
        )
        measured = np.stack([problem.detections[d].corners_px for d in ds])
        rms = np.sqrt(np.mean(np.sum((uv - measured) ** 2, axis=2), axis=1))
        out[ds] = np.where(behind, np.inf, rms)
    return out


def _calibrated(problem: Problem, result: Any, settings: SolveSettings) -> Problem:  # noqa: ANN401
    """``problem`` with the cameras of ``result`` when the graph estimated them."""
    selfcal = settings.graph.selfcal
    if selfcal is None:
        return problem
    return replace(problem, cameras=estimated_cameras(problem, result, selfcal))


def _pose_matrices(result: Any, keys: list[int]) -> F64:  # noqa: ANN401
    """4x4 matrices (N, 4, 4) of the Pose3 values of ``result`` at ``keys``, read at once."""
    poses = gtsam.utilities.allPose3s(result)
    rows = gtsam.utilities.extractPose3(poses)  # (n, 12): R row-major, t; in key order
    index = np.searchsorted(np.asarray(poses.keys(), dtype=np.uint64), np.asarray(keys, np.uint64))
    T = np.zeros((len(keys), 4, 4))
    T[:, :3, :3] = rows[index, :9].reshape(-1, 3, 3)
    T[:, :3, 3] = rows[index, 9:]
    T[:, 3, 3] = 1.0
    return T


def _values_of(problem: Problem, result: Any, initial: Initial) -> tuple[F64, F64, F64]:  # noqa: ANN401
    """``T_map_base`` (F, 4, 4), ``T_map_landmark`` (M, 4, 4) and sizes (M,) of a result."""
    T_map_base = _pose_matrices(result, [X(i) for i in range(problem.n_frames)])
    T_map_landmark = _pose_matrices(result, [L(j) for j in range(problem.n_landmarks)])
    size = np.array(
        [
            float(initial.size_m[j]) if problem.size_known(j) is not None else result.atDouble(S(j))
            for j in range(problem.n_landmarks)
        ]
    )
    return T_map_base, T_map_landmark, size


def _outliers(
    problem: Problem, built: Built, rms: F64, settings: SolveSettings
) -> npt.NDArray[np.int64]:
    """Detections the robust solution cannot explain, never every view of a landmark."""
    sigma = np.array([det.sigma_px for det in problem.detections])
    bad = built.active & (rms > settings.reject_px + 10.0 * sigma)
    kept = set(problem.det_landmark[built.active & ~bad].tolist())
    return np.array(
        [d for d in np.flatnonzero(bad) if int(problem.det_landmark[d]) in kept], dtype=np.int64
    )


def _drop_detections(built: Built, bad: npt.NDArray[np.int64], values: Any) -> Built:  # noqa: ANN401
    """``built`` without the corner factors of detections ``bad``, started at ``values``.

    The factors are removed from ``built.graph`` in place: no rebuild.
    """
    for d in bad:
        for k in range(4):
            built.graph.remove(int(built.corner_factors[d]) + k)
    active = built.active.copy()
    active[bad] = False
    corner_factors = built.corner_factors.copy()
    corner_factors[bad] = -1
    return replace(built, values=values, corner_factors=corner_factors, active=active)


GAUGE_MIN_GAIN: Final = 1e-9
"""The prior error (as a fraction of the total) that moving the whole solution rigidly must
gain for :func:`_in_gauge` to re-solve from there."""


def _in_gauge(  # noqa: PLR0917 - a private step of _solve_robustly
    problem: Problem,
    built: Built,
    result: Any,  # noqa: ANN401
    settings: SolveSettings,
    ordering: Any,  # noqa: ANN401
    error: float,
) -> tuple[Any, int, float]:
    """``result`` moved rigidly to where the priors want it, and solved again from there.

    LM barely moves along a rigid motion of the whole solution that only weak priors hold
    (:mod:`qrgraph.graph.gauge`). Planar problems are left alone (their level plane is not
    moved with the rest). Returns (result, iterations, error).
    """
    if problem.planar or not built.prior_factors:
        return result, 0, error
    G = fit_gauge(built.graph, result, built.prior_factors)
    start = moved(result, G)
    gain = prior_error(built.graph, result, built.prior_factors) - prior_error(
        built.graph, start, built.prior_factors
    )
    if gain <= GAUGE_MIN_GAIN * error:
        return result, 0, error
    again, iterations, _, e1 = optimize(problem, replace(built, values=start), settings, ordering)
    if e1 >= error:
        return result, iterations, error
    return again, iterations, e1


def _limit_px(problem: Problem, settings: SolveSettings) -> F64:
    """Reprojection RMS (D,) beyond which a view is an outlier (:func:`_outliers`)."""
    sigma = np.array([det.sigma_px for det in problem.detections])
    return np.asarray(settings.reject_px + 10.0 * sigma, dtype=np.float64)


REPAIR_SHIFT_M: Final = 0.5
"""A repair whose re-solve moves a frame it did not place by more than this is not kept."""


def _repaired(  # noqa: PLR0917 - a private step of _solve_robustly
    problem: Problem,
    initial: Initial,
    built: Built,
    result: Any,  # noqa: ANN401
    settings: SolveSettings,
    ordering: Any,  # noqa: ANN401
    error: float,
) -> tuple[Any, F64, int, float, Finding | None]:
    """``result`` with its wrongly placed landmarks and frames placed again and re-solved.

    Before views are dropped as outliers, the landmarks and frames with views the solution
    does not explain are re-initialized from their views' planar poses
    (:func:`~qrgraph.graph.repair.repair`); the new solution is kept when it explains more
    views. Returns (result, reprojection RMS (D,), iterations, error, a finding saying so).
    """
    limit = _limit_px(problem, settings)
    calibrated = _calibrated(problem, result, settings)
    T_b, T_l, sz = _values_of(problem, result, initial)
    rms = reprojection_rms(calibrated, T_b, T_l, sz, built.active)
    new_b, new_l, landmarks, misfits, jumps = repair(calibrated, T_b, T_l, sz, built.active, limit)
    frames = sorted({*misfits, *jumps})
    if not frames and not landmarks:
        return result, rms, 0, error, None
    start = gtsam.Values(result)
    for i in frames:
        start.update(X(i), gtsam.Pose3(new_b[i]))
    for j in landmarks:
        start.update(L(j), gtsam.Pose3(new_l[j]))
        for k in range(4):
            start.update(P(j, k), new_l[j][:3, :3] @ (UNIT_CORNERS[k] * sz[j]) + new_l[j][:3, 3])
    again, iterations, _, e1 = optimize(problem, replace(built, values=start), settings, ordering)
    before = T_b
    T_b, T_l, sz = _values_of(problem, again, initial)
    shifted = np.linalg.norm(T_b[:, :3, 3] - before[:, :3, 3], axis=1) > REPAIR_SHIFT_M
    shifted[frames] = False
    if shifted.any():  # the re-solve flipped frames the repair did not place: not a repair
        return result, rms, iterations, error, None
    rms_again = reprojection_rms(_calibrated(problem, again, settings), T_b, T_l, sz, built.active)
    explained = int(np.count_nonzero(built.active & (rms <= limit)))
    explained_again = int(np.count_nonzero(built.active & (rms_again <= limit)))
    # Landmarks and frames moved for views they did not explain must explain more; frames
    # moved out of a mirrored pose only explain as many, at about the same error.
    if landmarks or misfits:
        kept = explained_again > explained
    else:
        kept = explained_again >= explained and e1 <= error + TIE_CHI2 * len(jumps)
    if not kept:
        return result, rms, iterations, error, None
    names = [problem.landmark_ids[j] for j in landmarks]
    note = info(
        "poses_repaired",
        f"{len(landmarks)} landmarks {names} and {len(frames)} frames were left by the solve in"
        f" a pose their views contradict, or far from their neighbours in time (a mirrored"
        f" planar pose, or placed before the landmarks they see); re-initialized from their"
        f" views, they explain {explained_again - explained} more views",
        landmarks=names,
        frames=len(frames),
    )
    return again, rms_again, iterations, e1, note


def _scale_free(problem: Problem) -> bool:
    """Whether a landmark of unknown size is seen from one frame only (its size is free).

    Its size and distance are then one unobservable direction, along which the loose start
    of :func:`_solve_robustly` lets LM shrink it to nothing, where its marginals no longer
    show that it is unobservable.
    """
    pairs = np.unique(np.stack([problem.det_landmark, problem.det_frame], axis=1), axis=0)
    frames_per_landmark = np.bincount(pairs[:, 0], minlength=problem.n_landmarks)
    return any(
        problem.size_known(j) is None and frames_per_landmark[j] <= 1
        for j in range(problem.n_landmarks)
    )


def _connected(problem: Problem, rejected: tuple[int, ...]) -> bool:
    """Whether ``problem`` without the detections ``rejected`` is still one solvable session."""
    try:
        diagnose(problem, rejected)
    except GraphError:
        return False
    return True


def _solve_robustly(
    problem: Problem, initial: Initial, built: Built, settings: SolveSettings
) -> tuple[Any, Built, Initial, list[str], tuple[int, float, float], Any]:
    """Optimize, drop gross outliers and re-optimize.

    Returns (result, built, initial, reasons, (iterations, e0, e1), ordering).
    """
    iterations = 0
    e0 = math.nan
    ordering = elimination_ordering(problem, built, settings)
    if settings.loose_corner_sigma_m is not None and not _scale_free(problem):
        # Continuation: converge with soft corner geometry first, where LM can take long
        # steps, then tighten it (a stiff ReferenceFrameFactor makes LM crawl from far away).
        loose = replace(settings.graph, corner_sigma_m=settings.loose_corner_sigma_m)
        result, iterations, e0, _ = optimize(
            problem, build_graph(problem, initial, loose), settings, ordering
        )
        built.values.update(result)
    result, more, e_first, e1 = optimize(problem, built, settings, ordering)
    e0 = e_first if math.isnan(e0) else e0
    iterations += more
    result, more, e1 = _in_gauge(problem, built, result, settings, ordering, e1)
    iterations += more
    reasons = list(initial.reasons)
    unrepaired = result, e1
    result, rms, more, e1, note = _repaired(problem, initial, built, result, settings, ordering, e1)
    iterations += more
    bad = _outliers(problem, built, rms, settings)
    if note and bad.size and not _connected(problem, (*initial.rejected, *bad.tolist())):
        # the repaired solution's outliers would cut the session apart: keep the solve's own
        result, e1 = unrepaired
        note = None
        T_b, T_l, sz = _values_of(problem, result, initial)
        rms = reprojection_rms(_calibrated(problem, result, settings), T_b, T_l, sz, built.active)
        bad = _outliers(problem, built, rms, settings)
    if note:
        initial = replace(initial, findings=(*initial.findings, note))
    if bad.size:
        reasons.extend(
            f"detection of {problem.detections[d].landmark_id!r} by"
            f" {problem.detections[d].camera!r} at {problem.when(problem.detections[d].stamp_ns)}:"
            " reprojection"
            f" {rms[d]:.1f} px after the robust solve (outlier, dropped)"
            for d in bad
        )
        initial = replace(initial, rejected=(*initial.rejected, *(int(d) for d in bad)))
        diagnose(problem, initial.rejected)
        built = _drop_detections(built, bad, result)
        result, more, _, e1 = optimize(problem, built, settings, ordering)
        iterations += more
    return result, built, initial, reasons, (iterations, e0, e1), ordering


FRAME_SIGMA_SAMPLES: Final = 5
"""Frames spread evenly over the session whose pose marginals are computed (about 40 ms
each at 10k frames), besides the frame farthest from any detection."""


def sampled_frames(problem: Problem) -> npt.NDArray[np.int64]:
    """Frames whose pose sigmas sample the trajectory's uncertainty (sorted indices).

    :data:`FRAME_SIGMA_SAMPLES` frames spread evenly, and the frame that is the most frames
    away from one with a detection (the middle of the longest stretch placed by odometry or
    the motion prior alone), where the uncertainty is likely large.
    """
    n = problem.n_frames
    picks = set(np.linspace(0, n - 1, min(n, FRAME_SIGMA_SAMPLES)).astype(np.int64).tolist())
    seen = np.unique(problem.det_frame)
    if 0 < seen.size < n:
        frames = np.arange(n)
        k = np.searchsorted(seen, frames)
        left, right = seen[np.maximum(k - 1, 0)], seen[np.minimum(k, seen.size - 1)]
        gap = np.minimum(np.abs(frames - left), np.abs(right - frames))
        picks.add(int(np.argmax(gap)))
    return np.array(sorted(picks), dtype=np.int64)


def _root_last(ordering: Any, frames: npt.NDArray[np.int64]) -> Any:  # noqa: ANN401
    """``ordering`` with the base poses of ``frames`` and the cameras' variables moved last.

    Last but before the landmarks, which :func:`elimination_ordering` put last: so all of them
    are in the root clique, whose marginals need no Bayes-tree shortcut (at 10k frames a
    frame's took 30-130 ms, from the root 2 ms).
    """
    keys = [ordering.at(n) for n in range(ordering.size())]
    frame_keys = [X(int(i)) for i in frames]
    kinds = [chr(key >> 56) for key in keys]  # gtsam.symbol(c, n) is ord(c) << 56 | n
    cameras = [key for key, kind in zip(keys, kinds, strict=True) if kind in "ce"]
    landmarks = [key for key, kind in zip(keys, kinds, strict=True) if kind in "ls"]
    last = {*frame_keys, *cameras, *landmarks}
    rest = [key for key in keys if key not in last]
    return gtsam.Ordering([*rest, *frame_keys, *cameras, *landmarks])


def _marginal_sigmas(  # noqa: PLR0917 - a private step of solve
    problem: Problem,
    built: Built,
    result: Any,  # noqa: ANN401 - gtsam has no stubs
    ordering: Any,  # noqa: ANN401
    T_map_landmark: F64,
    warnings: list[Finding],
    frames: npt.NDArray[np.int64],
) -> tuple[tuple[F64, F64, F64, F64, F64], Any]:
    """1-sigma landmark position, orientation and size; position and orientation of frames.

    Per landmark: position (m, largest axis in map), orientation (rad) and size (m); then per
    frame of ``frames``, position (m) and orientation (rad), largest axes. One
    elimination at the solution with ``ordering``, whose root clique holds the landmarks,
    ``frames`` and the cameras' variables (:func:`_root_last`); a singular system is
    eliminated again by ``gtsam.Marginals`` to name the weak variable. Also returns what
    gives the marginals (None when the system is singular), for the cameras'.
    """
    M = problem.n_landmarks
    pos_sig, rot_sig, size_sig = np.full(M, np.nan), np.full(M, np.nan), np.full(M, np.nan)
    frame_pos, frame_rot = np.full(frames.size, np.nan), np.full(frames.size, np.nan)
    try:
        linear = built.graph.linearize(result)
        marginals = linear.eliminateMultifrontal(_root_last(ordering, frames))
    except RuntimeError as err:
        if not is_singular(err):
            raise
        marginals = None
    try:
        if marginals is None:  # singular: GTSAM's own ordering names the weak variable best
            marginals = gtsam.Marginals(built.graph, result)
        for j in range(M):
            cov = marginals.marginalCovariance(L(j))  # tangent order: rotation, translation
            R = T_map_landmark[j][:3, :3]
            cov_t = R @ cov[3:, 3:] @ R.T  # body-frame translation -> map
            pos_sig[j] = math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(cov_t)))))
            rot_sig[j] = math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(cov[:3, :3])))))
            if problem.size_known(j) is None:
                size_sig[j] = math.sqrt(max(0.0, float(marginals.marginalCovariance(S(j))[0, 0])))
        for k, i in enumerate(frames):
            cov = marginals.marginalCovariance(X(int(i)))  # largest axes: frame-free
            frame_rot[k] = math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(cov[:3, :3])))))
            frame_pos[k] = math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(cov[3:, 3:])))))
    except RuntimeError as err:
        if not is_singular(err):
            raise
        weak = singular_variable(problem, err)
        warnings.append(
            warning(
                "marginals_singular",
                f"marginals (sigmas) could not be computed: the system is singular near"
                f" {weak}; add views, odometry or a prior for it",
                weak,
            )
        )
        marginals = None
    return (pos_sig, rot_sig, size_sig, frame_pos, frame_rot), marginals


def solve(
    problem: Problem, settings: SolveSettings | None = None, initial: Initial | None = None
) -> Solution:
    """Diagnose, initialize, build, optimize and summarize ``problem``.

    With ``settings.compose_codeless``, the frames that see no code and that odometry alone
    places are composed out of the graph and placed again after the solve
    (:mod:`qrgraph.graph.codeless`); the solution has a pose at every frame either way.
    """
    settings = settings or SolveSettings()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    diagnosis = diagnose(problem)
    if initial is None:
        initial = initialize(problem)
    require_initialized(problem, initial)
    diagnose(problem, initial.rejected)
    frames = sampled_frames(problem) if settings.marginals and settings.frame_sigmas else _NONE
    t1 = time.perf_counter()
    timings["initialize_s"] = t1 - t0
    solved, start, reduction = _composed_out(problem, initial, settings, frames)
    t2 = time.perf_counter()
    timings["compose_s"] = t2 - t1
    built = build_graph(solved, start, settings.graph)
    t3 = time.perf_counter()
    timings["build_s"] = t3 - t2
    result, built, start, rejected, (iterations, e0, e1), ordering = _solve_robustly(
        solved, start, built, settings
    )
    t4 = time.perf_counter()
    timings["solve_s"] = t4 - t3

    M = problem.n_landmarks
    T_map_base, T_map_landmark, size = _values_of(solved, result, start)
    warnings = [*problem.findings, *start.findings, *diagnosis.findings]
    sigmas: tuple[F64, ...] = (np.full(M, np.nan),) * 3 + (np.zeros(0),) * 2
    marginals = None
    if settings.marginals:
        at = frames if reduction is None else reduction.index(frames)
        sigmas, marginals = _marginal_sigmas(
            solved, built, result, ordering, T_map_landmark, warnings, at
        )
    cameras: tuple[CameraEstimate, ...] = ()
    if settings.graph.selfcal is not None:
        cameras = solved_cameras(problem, result, settings.graph.selfcal, marginals)
    timings["marginals_s"] = time.perf_counter() - t4
    if reduction is not None:
        T_map_base = _placed_again(reduction, result, T_map_base, settings, timings)
        warnings.append(_composed_note(problem, reduction))

    rms = reprojection_rms(
        _calibrated(problem, result, settings), T_map_base, T_map_landmark, size, built.active
    )
    observations = np.bincount(problem.det_landmark[built.active], minlength=M).astype(np.int64)
    sq = np.bincount(
        problem.det_landmark[built.active], weights=rms[built.active] ** 2, minlength=M
    )
    lm_rms = np.where(observations > 0, np.sqrt(sq / np.maximum(observations, 1)), np.nan)
    flags = _flags(problem, T_map_landmark, lm_rms, diagnosis.seen_once, start.anchor)
    if start.anchor is not None:
        warnings.append(
            warning(
                "local_frame",
                f"no landmark position is known: the solution is in a local frame anchored on"
                f" landmark {start.anchor!r} (its position is the origin)",
                start.anchor,
            )
        )
    held = datum(problem)
    if held is not None:
        names = ", ".join("xyz"[a] for a in held[1])
        warnings.append(
            warning(
                "map_axis_from_base",
                f"no landmark states its {names} position: the map's {names} is that of the"
                f" base at frame {held[0]} (at {problem.when_frames(held[0])}), held at 0",
                axes=names,
                frame=held[0],
                stamp_ns=int(problem.frame_stamps_ns[held[0]]),
            )
        )
    if iterations >= settings.max_iterations:
        warnings.append(
            warning(
                "iteration_limit",
                f"the solver stopped at its iteration limit ({iterations})",
                iterations=iterations,
            )
        )
    warnings.extend(
        warning(
            "payload_conflict",
            f"landmark {lid!r}: its payload position disagrees with its views",
            lid,
        )
        for j, lid in enumerate(problem.landmark_ids)
        if "payload_conflict" in flags[j]
    )
    return Solution(
        frame_stamps_ns=problem.frame_stamps_ns,
        T_map_base=T_map_base,
        landmark_ids=problem.landmark_ids,
        T_map_landmark=T_map_landmark,
        size_m=size,
        size_estimated=np.array([problem.size_known(j) is None for j in range(M)]),
        position_sigma_m=sigmas[0],
        orientation_sigma_rad=sigmas[1],
        size_sigma_m=sigmas[2],
        observations=observations,
        reprojection_rms_px=lm_rms,
        flags=flags,
        anchor=start.anchor,
        iterations=iterations,
        initial_error=e0,
        final_error=e1,
        rejected=tuple(rejected),
        findings=tuple(warnings),
        timings_s=timings,
        cameras=cameras,
        sigma_frames=frames,
        frame_position_sigma_m=sigmas[3],
        frame_orientation_sigma_rad=sigmas[4],
        frame_variables=solved.n_frames,
    )


def _composed_out(
    problem: Problem, initial: Initial, settings: SolveSettings, frames: npt.NDArray[np.int64]
) -> tuple[Problem, Initial, Reduction | None]:
    """The problem to solve, its start and the reduction (None when there is none).

    ``problem`` with the frames that need not be variables composed out, keeping ``frames``
    (:func:`~qrgraph.graph.codeless.reduce_problem`), when ``settings`` ask for it.
    """
    reduction = None
    if settings.compose_codeless:
        reduction = reduce_problem(problem, frames.tolist(), planar_tie_sigmas(settings.graph))
    if reduction is None:
        return problem, initial, None
    return reduction.problem, reduction.initial(initial), reduction


def _placed_again(
    reduction: Reduction,
    result: Any,  # noqa: ANN401
    T_map_base: F64,
    settings: SolveSettings,
    timings: dict[str, float],
) -> F64:
    """``T_map_base`` (F, 4, 4) of every frame from the solved ``T_map_base`` (K, 4, 4).

    The time it takes is added to ``timings["compose_s"]``.
    """
    t = time.perf_counter()
    plane = solved_plane(reduction.problem, result)
    out = reduction.recover(T_map_base, plane, planar_tie_sigmas(settings.graph))
    timings["compose_s"] += time.perf_counter() - t
    return out


def _composed_note(problem: Problem, reduction: Reduction) -> Finding:
    """The information that frames were composed out of the graph, and how many."""
    dropped = problem.n_frames - reduction.problem.n_frames
    return info(
        "frames_composed",
        f"{dropped} of {problem.n_frames} frames see no code and are placed by odometry alone:"
        f" the graph holds their odometry as {reduction.composed_edges} composed edges, and"
        " they are placed from the solved frames around them",
        frames=dropped,
        composed_edges=reduction.composed_edges,
    )


def _flags(
    problem: Problem,
    T_map_landmark: F64,
    rms_px: F64,
    seen_once: tuple[str, ...],
    anchor: str | None,
) -> tuple[tuple[str, ...], ...]:
    out: list[tuple[str, ...]] = []
    for j, lid in enumerate(problem.landmark_ids):
        flags: list[str] = []
        if lid in seen_once:
            flags.append("seen_once")
        if lid == anchor:
            flags.append("anchor")
        prior = problem.priors.get(lid)
        if prior is not None and prior.robust and prior.position_m is not None:
            sig = prior.position_sigmas_m
            assert sig is not None
            axes = np.isfinite(sig)
            off = np.abs(T_map_landmark[j][:3, 3] - prior.position_m)[axes]
            if off.size and float(np.max(off)) > max(0.05, 5 * float(np.max(sig[axes]))):
                flags.append("payload_conflict")
        if np.isfinite(rms_px[j]) and rms_px[j] > 3.0:
            flags.append("high_reprojection")
        out.append(tuple(flags))
    return tuple(out)
