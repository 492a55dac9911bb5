"""The estimator: a session's problem in, the solution and what the checks found out.

:func:`estimate` solves the problem in passes, each checking something the previous one
cannot (:func:`_solve_passes`): payload poses the views contradict, the odometry's scale and
turn errors, intrinsics the session confirms. It then checks the solution against its own
measurements (:func:`check_fit`) and adds findings on weak frames, an overconfident odometry
and frames held loosely. :func:`estimate_time_offsets` searches each camera's image-stamp
delay by the graph's error.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Final

import numpy as np

from qrgraph.errors import GraphError
from qrgraph.graph.growth import frames_seen_only_ambiguously
from qrgraph.graph.init import Initial, initialize
from qrgraph.graph.observability import LANDMARK_IN_TWO_PLACES
from qrgraph.graph.observations import LandmarkPrior, PriorSettings
from qrgraph.graph.odomcal import (
    MISFIT_FACTOR,
    SIGNIFICANCE,
    calibrated_problem,
    estimate_odometry_calibration,
    odometry_misfit,
)
from qrgraph.graph.odomnoise import with_session_noise
from qrgraph.graph.selfcal import GROUPS, consistent_groups
from qrgraph.graph.solve import Solution, SolveSettings, solve
from qrgraph.graph.timeoffset import search_offset
from qrgraph.types import info, of_kind, warning

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from qrgraph.graph.association import AssociationChoice
    from qrgraph.graph.observations import Problem
    from qrgraph.graph.odomcal import OdometryCalibration, OdometryMisfit
    from qrgraph.graph.odomnoise import OdometryNoiseEstimate
    from qrgraph.graph.timeoffset import TimeOffset, TimeOffsetSettings


@dataclass(frozen=True, slots=True, kw_only=True)
class Estimate:
    """What :func:`estimate` found.

    ``problem`` is the problem ``solution`` solves: payload priors held to their printing
    precision (or set aside where contradicted) and the odometry's systematic errors taken
    out. ``stated_problem`` is the first pass's, holding every payload pose as stated
    (loosely); None when there was no payload pass. ``odometry_calibration`` is the fit of
    the odometry's scale and turn errors, ``odometry_misfit`` its residuals between frames
    that see codes, ``odometry_noise`` its noise as the session shows it (None without
    odometry).
    """

    problem: Problem
    solution: Solution
    stated_problem: Problem | None = None
    odometry_calibration: OdometryCalibration | None = None
    odometry_misfit: OdometryMisfit | None = None
    odometry_noise: OdometryNoiseEstimate | None = None
    timings_s: dict[str, float] = field(default_factory=dict)


def estimate(
    problem: Problem,
    settings: SolveSettings,
    *,
    odometry_name: str = "odometry",
    map_name: str | None = None,
    noise_given: bool = False,
    association: AssociationChoice | None = None,
) -> Estimate:
    """Solve ``problem`` in passes, check the fit, and add the solution's findings.

    ``odometry_name`` and ``map_name`` (the odometry topic and the map file) name the inputs
    in messages. ``noise_given``: the user set the odometry's noise, so it is measured, not
    estimated; ``association`` is how the odometry was associated with the frames. Raises
    :class:`GraphError` when the solution contradicts its measurements wholesale
    (:func:`check_fit`).
    """
    timings: dict[str, float] = {}
    problem, solution, stated_problem, odometry_calibration, noise = _solve_passes(
        problem, settings, timings, noise_given=noise_given
    )
    check_fit(problem, solution, map_name)
    check_odometry_scale(solution, odometry_calibration, odometry_name, map_name)
    solution = _with_weak_frames(problem, solution)
    solution, misfit = _with_odometry_misfit(problem, solution, odometry_name, association)
    solution = _with_frame_sigmas(problem, solution)
    return Estimate(
        problem=problem,
        solution=solution,
        stated_problem=stated_problem,
        odometry_calibration=odometry_calibration,
        odometry_misfit=misfit,
        odometry_noise=noise,
        timings_s=timings,
    )


MISFIT_SIGMAS: Final = 100.0
"""A solution whose residuals are this many sigmas RMS, or more, fits nothing: an error."""
MISFIT_PX: Final = 20.0
"""Most landmarks (3 or more) flagged ``high_reprojection`` at this median RMS: an error."""


def check_fit(problem: Problem, solution: Solution, map_name: str | None = None) -> None:
    """Raise :class:`GraphError` when the solution contradicts its own measurements wholesale.

    ``final_error`` is half the sum of the squared whitened residuals; over the corner and
    odometry residuals it gives an RMS in sigmas, about 1 or less for a sound session.
    Beyond :data:`MISFIT_SIGMAS` the map, the payloads, the calibration or the odometry
    contradict each other (a map in millimetres), and the outputs would be nonsense. A map
    scaled less (in feet) shows instead as most landmarks reprojecting tens of pixels off
    (:data:`MISFIT_PX`), where a moved label leaves its neighbours' views sound.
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
    where = f" the map ({map_name})," if map_name is not None else ""
    msg = (
        f"the solution does not fit the measurements: {found}, so the known landmark"
        f" positions, the views and the odometry contradict each other. Check{where} the"
        " payloads' positions and units (the map is in metres, in the session's map frame),"
        " the camera calibration and the odometry"
    )
    split = [f.message for f in of_kind(solution.findings, LANDMARK_IN_TWO_PLACES)]
    raise GraphError(". ".join([msg, *split]))


MAX_ODOMETRY_SCALE_ERROR: Final = 0.1
"""Odometry whose distances are off the codes' by more than this share (significantly) is
not odometry with a worn wheel: the map, the payloads or the odometry are in other units."""


def check_odometry_scale(
    solution: Solution,
    calibration: OdometryCalibration | None,
    odometry_name: str,
    map_name: str | None,
) -> None:
    """Raise :class:`GraphError` when the odometry's scale contradicts the map's.

    A wheel radius a few percent off is fitted and taken out (:mod:`qrgraph.graph.odomcal`);
    a scale error beyond :data:`MAX_ODOMETRY_SCALE_ERROR` and its significance means the two
    measure distance in different units (a map in feet), which no solution reconciles.
    """
    if calibration is None:
        return
    error, sigma = calibration.scale_error, calibration.scale_error_sigma
    if not (abs(error) > MAX_ODOMETRY_SCALE_ERROR and abs(error) > SIGNIFICANCE * sigma):
        return
    where = f" the map ({map_name})," if map_name is not None else ""
    msg = (
        f"the solution does not fit the measurements: the odometry's ({odometry_name})"
        f" distances are {100 * error:+.0f} % off those the codes and the known landmark"
        f" positions give ({abs(error) / sigma:.0f} sigmas), far beyond a wheel's error. Check"
        f"{where} the payloads' positions and units (the map is in metres, in the session's"
        " map frame), the camera calibration and the odometry"
    )
    split = [f.message for f in of_kind(solution.findings, LANDMARK_IN_TWO_PLACES)]
    raise GraphError(". ".join([msg, *split]))


PAYLOAD_CHECK_PRIORS: Final = PriorSettings(
    payload_position_sigma_m=0.01, payload_rotation_sigma_rad=math.radians(1.0)
)
"""Loose payload priors of the first pass, which finds the labels whose payload pose the
images contradict (the ``payload_conflict`` flag); the second pass holds the others to
:class:`~qrgraph.graph.observations.PriorSettings`' printing precision."""


def _solve_passes(
    problem: Problem, settings: SolveSettings, timings: dict[str, float], *, noise_given: bool
) -> tuple[
    Problem, Solution, Problem | None, OdometryCalibration | None, OdometryNoiseEstimate | None
]:
    """Solve ``problem``, then again for each of the payload and odometry checks that apply.

    1. Every payload pose held loosely (:data:`PAYLOAD_CHECK_PRIORS`) finds the labels their
       views contradict; the second pass holds the others to their printing precision
       (:func:`_trusting_payloads`).
    2. With odometry, its systematic scale and turn errors are fitted to the solution
       (:mod:`qrgraph.graph.odomcal`) and, where significant, taken out of the edges for a
       last solve (whose marginals replace the previous pass's).
    3. Where the odometry disagrees with the codes more than its noise model allows, its
       noise per step is estimated from the session and the problem solved again
       (:mod:`qrgraph.graph.odomnoise`); not with ``noise_given`` (the ``--odom-sigma-*``
       flags), which only measures it.

    Returns the final problem and solution, the first pass's problem when there was a second
    (None otherwise), the odometry fit and the noise estimate (None without odometry). Adds
    the passes' times to ``timings``.
    """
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
        solution = solve(problem, settings, initial_of(solution))
        timings["payload_pass_s"] = time.perf_counter() - t
    odometry_calibration = None
    if problem.odometry:
        odometry_calibration = estimate_odometry_calibration(problem, solution.T_map_base)
    if odometry_calibration is not None and odometry_calibration.applied:
        t = time.perf_counter()
        problem = calibrated_problem(problem, odometry_calibration)
        solution = solve(problem, settings, initial_of(solution))
        timings["odometry_pass_s"] = time.perf_counter() - t
    t = time.perf_counter()
    problem, solution, noise = with_session_noise(
        problem, solution, lambda p, s: solve(p, settings, initial_of(s)), estimate=not noise_given
    )
    note = None if noise is None else noise.finding()
    if note is not None:
        timings["odometry_noise_s"] = time.perf_counter() - t
        solution = replace(solution, findings=(*solution.findings, note))
    solution = _holding_consistent_calibration(problem, solution, settings, timings)
    solution = _with_conflicts(solution, conflicts)
    return problem, solution, stated_problem, odometry_calibration, noise


def _holding_consistent_calibration(
    problem: Problem, solution: Solution, settings: SolveSettings, timings: dict[str, float]
) -> Solution:
    """``solution`` solved again with the intrinsics and mounts that the session confirms held.

    Estimating a parameter the published calibration already has right costs accuracy
    (``docs/accuracy.md``, "Self-calibration"). So each group of
    :data:`~qrgraph.graph.selfcal.GROUPS`, and each camera's mount, whose published values
    lie within the estimate's 1-sigma region (:func:`~qrgraph.graph.selfcal.consistent_groups`)
    is held at them; the others are estimated again. The new solution's cameras keep the free
    estimate (``CameraEstimate.free``) for the report.
    """
    selfcal = settings.graph.selfcal
    if selfcal is None or not (selfcal.intrinsics or selfcal.extrinsics):
        return solution
    if not selfcal.hold_consistent:
        return solution
    held = consistent_groups(solution.cameras)
    if not held:
        return solution
    t = time.perf_counter()
    holding = replace(settings, graph=replace(settings.graph, selfcal=replace(selfcal, held=held)))
    free = {e.camera: e for e in solution.cameras}
    solution = solve(problem, holding, initial_of(solution))
    cameras = tuple(replace(e, free=free[e.camera]) for e in solution.cameras)
    notes = [
        info(
            "mount_held",
            f"camera {e.camera!r}: its mount (T_base_cam) from tf lies within 3 sigmas of the"
            " session's estimate; it is held at the tf",
            e.camera,
        )
        for e in cameras
        if e.mount_held
    ]
    for e in cameras:
        if e.held:
            rest = [g for g in GROUPS if g not in e.held]
            notes.append(
                info(
                    "intrinsics_held",
                    f"camera {e.camera!r}: the published {_and(e.held)}"
                    f" {'lie' if len(e.held) > 1 else 'lies'} within 1 sigma of the session's"
                    f" estimate; {'they are' if len(e.held) > 1 else 'it is'} held at the"
                    " published values" + (f"; the {_and(rest)} estimated" if rest else ""),
                    e.camera,
                    held=list(e.held),
                )
            )
    timings["calibration_pass_s"] = time.perf_counter() - t
    return replace(solution, cameras=cameras, findings=(*solution.findings, *notes))


def _and(names: Sequence[str]) -> str:
    return ", ".join(names[:-1]) + f" and {names[-1]}" if len(names) > 1 else names[0]


def _with_weak_frames(problem: Problem, solution: Solution) -> Solution:
    """``solution`` with a finding naming the frames whose every view is flip-prone."""
    weak = frames_seen_only_ambiguously(problem, solution.size_m)
    if not weak.size:
        return solution
    stamps = ", ".join(problem.when_frames(int(i)) for i in weak[:3])
    note = info(
        "frames_seen_ambiguously",
        f"{weak.size} of {problem.n_frames} frames see only codes whose two planar-pose"
        " solutions (IPPE) fit their corners about equally (far away or seen head-on): their"
        " own views hold their orientation, and so their position, weakly; odometry and the"
        f" other frames hold them, and their errors can be larger (at {stamps}"
        f"{', ...' if weak.size > 3 else ''})",
        frames=int(weak.size),
        stamps_ns=[int(problem.frame_stamps_ns[i]) for i in weak[:20]],
    )
    return replace(solution, findings=(*solution.findings, note))


WEAK_FRAME_SIGMA_M: Final = 0.05
"""A sampled frame whose 1-sigma position exceeds this is warned about."""


def _with_frame_sigmas(problem: Problem, solution: Solution) -> Solution:
    """``solution`` with a finding when a sampled frame's pose is held weakly.

    The frames of :func:`~qrgraph.graph.solve.sampled_frames` have their marginal sigmas in
    ``solution``. Beyond :data:`WEAK_FRAME_SIGMA_M`, the views, the map and the odometry
    leave the trajectory free to move that far: far codes seen head-on, a long stretch
    without codes, or one small code far away.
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
    note = warning(
        "trajectory_held_weakly",
        f"the trajectory is held weakly: of {position.size} frames sampled, the frame at"
        f" {problem.when_frames(frame)} has a 1-sigma position uncertainty of"
        f" {position[k]:.3f} m and orientation of {degrees:.2f} deg (the sample's median"
        f" {float(np.nanmedian(position)):.3f} m; linearized, the map's uncertainty included),"
        " so errors that large or larger are possible: the codes it and its neighbours see"
        " (far, seen head-on, or none nearby), the map and the odometry do not fix it better."
        " Add codes nearer or seen at an angle, odometry, or known landmark positions."
        f"{hint}",
        stamp_ns=int(problem.frame_stamps_ns[frame]),
        position_sigma_m=float(position[k]),
        orientation_sigma_deg=degrees,
    )
    return replace(solution, findings=(*solution.findings, note))


def _with_odometry_misfit(
    problem: Problem,
    solution: Solution,
    odometry_name: str,
    association: AssociationChoice | None = None,
) -> tuple[Solution, OdometryMisfit | None]:
    """``solution`` with a finding when the odometry contradicts its own noise model.

    The odometry's residuals against the solution, between frames the codes place
    (:func:`~qrgraph.graph.odomcal.odometry_misfit`), are about 1 sigma where its noise model
    fits. Far beyond that the model is too confident (a visual-inertial odometry given the
    wheel-odometry default), or the images are stamped late, or the camera mount is wrong,
    and the frames between codes follow the odometry's path. Returns the solution and the
    misfit (None without enough edges).
    """
    misfit = odometry_misfit(problem, solution.T_map_base) if problem.odometry else None
    if misfit is None or misfit.factor < MISFIT_FACTOR:
        return solution, misfit
    rot, trans = float(np.max(misfit.rotation)), float(np.max(misfit.translation))
    note = warning(
        "odometry_misfit",
        f"the odometry ({odometry_name}) disagrees with the codes by more than its noise model"
        f" allows: between the {misfit.edges} pairs of consecutive frames that both see a"
        f" code, its relative motions are {rot:.1f} sigmas off in rotation and {trans:.1f} in"
        " translation (robust RMS of the whitened residuals, about 1 where the model fits),"
        " so the frames between codes follow its path more than they should. Give its noise"
        " per frame step (--odom-sigma-m, --odom-sigma-rad; the default, 2 mm and 2 mrad plus"
        " 2 % of the step, is wheel odometry's), or check the image stamps"
        " (--estimate-time-offset) and the camera mount (--refine-extrinsics)"
        + _pairing_hint(association),
        odometry_name,
        rotation_sigmas=rot,
        translation_sigmas=trans,
    )
    return replace(solution, findings=(*solution.findings, note)), misfit


def _pairing_hint(association: AssociationChoice | None) -> str:
    """The misfit warning's advice on the association, where another one was possible."""
    if association is None or not association.paired_possible:
        return ""
    other = "interpolate" if association.chosen == "paired" else "paired"
    return (
        f"; the odometry has one message per camera frame and is associated"
        f" {association.chosen} ({association.by}): try --odom-association {other}"
    )


def _trusting_payloads(problem: Problem, first: Solution) -> tuple[Problem, frozenset[str]]:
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


def _with_conflicts(solution: Solution, conflicts: frozenset[str]) -> Solution:
    """``solution`` with the labels whose payload pose was set aside flagged and explained."""
    if not conflicts:
        return solution
    flags = tuple(
        (*f, "payload_conflict") if lid in conflicts and "payload_conflict" not in f else f
        for lid, f in zip(solution.landmark_ids, solution.flags, strict=True)
    )
    findings = (
        *solution.findings,
        *(
            warning(
                "payload_set_aside",
                f"landmark {lid!r}: its payload position disagrees with its views; the payload"
                " pose was set aside and the landmark is placed by its views alone",
                lid,
            )
            for lid in sorted(conflicts)
        ),
    )
    return replace(solution, flags=flags, findings=findings)


def initial_of(solution: Solution) -> Initial:
    """A solution as the initial values of the next solve."""
    return Initial(
        T_map_base=solution.T_map_base,
        T_map_landmark=solution.T_map_landmark,
        size_m=solution.size_m,
        anchor=solution.anchor,
    )


def _tightened(prior: LandmarkPrior) -> LandmarkPrior:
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


def estimate_time_offsets(
    problem_at: Callable[[dict[str, int]], Problem],
    settings: SolveSettings,
    search: TimeOffsetSettings,
) -> tuple[TimeOffset, ...]:
    """One image-minus-odometry time offset per camera, by a search over the graph's error.

    ``problem_at(offsets_ns)`` is the problem with each camera's detections re-stamped by its
    offset (and the odometry re-interpolated there); every trial must see the same detections
    and odometry edges. Each trial solves from the solution at zero offset, with no outlier
    rejection. Cameras are searched one after the other.
    """
    cheap = replace(settings, marginals=False, reject_px=math.inf)
    base_problem = problem_at({})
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
            trial = problem_at({**offsets, camera: offset_ns})
            same = trial.n_frames == base_problem.n_frames
            return float(solve(trial, cheap, warm if same else None).final_error)

        result = search_offset(camera, cost, search)
        offsets[camera] = result.offset_ns
        found.append(result)
    return tuple(found)
