"""The deployment audit's checks: each label against the images alone, the online poses.

Each landmark's graph problem is re-solved without its payload/map prior (leave-one-out),
so that the images' own view of the landmark can be compared with what its label says
(:func:`landmark_evidence`); the online pose streams are compared with the refined
trajectory (:func:`online_comparisons`); :func:`verdict` sums the audit document up.

Why leave-one-out: refine's priors pull every landmark toward its printed position (with a
robust loss), so the refined landmark of a moved label sits between the two; the
leave-one-out estimate is placed by the other landmarks and odometry alone.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError, QrgraphError
from qrgraph.evaluation.health import (
    AuditSettings,
    LandmarkEvidence,
    calibration_suspicion,
    compare_online,
    moved_test,
)
from qrgraph.geometry import MAP_FRAME
from qrgraph.types import format_stamp

if TYPE_CHECKING:
    from collections.abc import Iterable

    from qrgraph.evaluation.health import CornerResiduals, OnlineComparison
    from qrgraph.graph.observations import LandmarkPrior, Problem
    from qrgraph.graph.solve import Solution, SolveSettings
    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import LandmarkMap, Trajectory

F64 = npt.NDArray[np.float64]

HEALTHY_ONLINE_RMSE_M: Final = 0.10
"""Online RMSE above which the verdict asks for attention."""


def _stated(prior: LandmarkPrior | None) -> tuple[F64 | None, F64 | None]:
    """Stated position (3,) and 1-sigma (3,) of a prior, or (None, None)."""
    if prior is None:
        return None, None
    if prior.T_map_landmark is not None:
        sig = prior.pose_sigmas
        s = np.full(3, 0.0 if sig is None else float(np.max(sig[3:])))
        return np.asarray(prior.T_map_landmark[:3, 3], dtype=np.float64), s
    if (
        prior.position_m is not None
        and prior.position_sigmas_m is not None
        and np.any(np.isfinite(prior.position_sigmas_m))
    ):
        axes = np.isfinite(prior.position_sigmas_m)
        p = np.where(axes, prior.position_m, np.nan)
        return p, np.asarray(prior.position_sigmas_m, dtype=np.float64)
    return None, None


def _without(problem: Problem, ids: Iterable[str], *, drop: str) -> Problem:
    """``problem`` without the position priors (or the sizes) of landmarks ``ids``."""
    from qrgraph.graph.observations import LandmarkPrior  # noqa: PLC0415

    priors = dict(problem.priors)
    for lid in ids:
        prior = priors[lid]
        if drop == "position":
            # Keep the stated orientation: a moved label is usually still upright and facing
            # the same way, and the orientation prior decouples the position from the yaw.
            R, sigma = prior.R_map_landmark, prior.rotation_sigma_rad
            if prior.T_map_landmark is not None:
                R = prior.T_map_landmark[:3, :3]
                sigma = None if prior.pose_sigmas is None else float(np.max(prior.pose_sigmas[:3]))
            priors[lid] = LandmarkPrior(
                landmark_id=lid,
                source=prior.source,
                size_m=prior.size_m,
                R_map_landmark=R,
                rotation_sigma_rad=sigma if R is not None else None,
                robust=prior.robust,
            )
        else:
            priors[lid] = replace(prior, size_m=None)
    return replace(problem, priors=priors)


def _leave_one_out(
    problem: Problem,
    j: int,
    settings: SolveSettings,
    *,
    drop: str,
    moved: Iterable[str] = (),
) -> tuple[Solution | None, str | None]:
    """Re-solve without landmark ``j``'s position prior (``drop='position'``) or size.

    The position priors of the labels already found ``moved`` are left out too.
    """
    from qrgraph.graph.solve import solve  # noqa: PLC0415

    lid = problem.landmark_ids[j]
    reduced = _without(problem, [m for m in moved if m != lid], drop="position")
    try:
        solution = solve(_without(reduced, [lid], drop=drop), settings)
    except GraphError as err:
        return None, f"without its {drop} prior the images cannot place it: {err}"
    if solution.anchor is not None:
        return None, f"without its {drop} prior no landmark fixes the map frame"
    return solution, None


class _Free(NamedTuple):
    position_m: F64
    sigma_m: float | None


def _free_positions(
    problem: Problem,
    candidates: list[int],
    solve_settings: SolveSettings,
    settings: AuditSettings,
    notes: dict[str, list[str]],
    *,
    suspects: Iterable[str] = (),
) -> tuple[dict[str, _Free], list[str]]:
    """Leave-one-out positions of ``candidates``, finding moved labels one at a time.

    A moved label's prior also biases the others' leave-one-out estimates, so the most
    significant offender is set aside (its prior dropped) and the rest re-solved, until none
    exceeds the thresholds (at most a third of the candidates). ``suspects`` (the labels
    refine found contradicted) are set aside from the start.
    """
    moved: list[str] = []
    found: dict[str, _Free] = {}
    for _ in range(max(1, len(candidates) // 3 + 1)):
        results: dict[str, _Free] = {}
        worst: tuple[float, str] | None = None
        for j in candidates:
            lid = problem.landmark_ids[j]
            if lid in moved:
                continue
            aside = [*moved, *suspects]
            loo, why = _leave_one_out(problem, j, solve_settings, drop="position", moved=aside)
            if loo is None:
                notes.setdefault(lid, []).append(str(why))
                continue
            sig = float(loo.position_sigma_m[j])
            free = _Free(loo.T_map_landmark[j][:3, 3].copy(), sig if math.isfinite(sig) else None)
            results[lid] = free
            stated, stated_sig = _stated(problem.priors[lid])
            assert stated is not None  # candidates state a position
            assert stated_sig is not None
            test = moved_test(stated, stated_sig, free.position_m, free.sigma_m)
            if test.exceeds(settings) and (worst is None or test.nsigma > worst[0]):
                worst = (test.nsigma, lid)
        found.update(results)
        if worst is None or len(moved) >= len(candidates) // 3:
            break
        moved.append(worst[1])
    for lid, text in list(notes.items()):
        notes[lid] = list(dict.fromkeys(text))
    return found, moved


def _view_dirs(problem: Problem, solution: Solution, j: int) -> F64:
    """Unit vectors (V, 3), landmark frame, from landmark ``j`` to each camera that saw it."""
    T_l = solution.T_map_landmark[j]
    out = []
    for d in np.flatnonzero(problem.det_landmark == j):
        det = problem.detections[int(d)]
        T_map_cam = (
            solution.T_map_base[problem.det_frame[d]] @ problem.cameras[det.camera].T_base_cam
        )
        v = T_l[:3, :3].T @ (T_map_cam[:3, 3] - T_l[:3, 3])
        out.append(v / max(float(np.linalg.norm(v)), 1e-12))
    return np.array(out).reshape(-1, 3)


def _suspicious(problem: Problem, solution: Solution, j: int, settings: AuditSettings) -> bool:
    stated, _ = _stated(problem.priors.get(problem.landmark_ids[j]))
    if stated is None:
        return False
    axes = np.isfinite(stated)
    off = float(np.linalg.norm((solution.T_map_landmark[j][:3, 3] - np.nan_to_num(stated))[axes]))
    return off > settings.moved_min_m / 2 or "payload_conflict" in solution.flags[j]


def landmark_evidence(
    problem: Problem,
    solution: Solution,
    solve_settings: SolveSettings,
    settings: AuditSettings,
    landmark_map: LandmarkMap | None,
    *,
    leave_one_out_max: int,
) -> tuple[list[LandmarkEvidence], list[str]]:
    """:class:`LandmarkEvidence` of every landmark (leave-one-out re-solves), moved labels.

    Landmarks are re-solved without their prior when there are at most ``leave_one_out_max``
    of them; beyond that only those whose refined position is off their prior by more than
    half of ``settings.moved_min_m`` (or flagged by the solver) are.
    """
    out: list[LandmarkEvidence] = []
    every = problem.n_landmarks <= leave_one_out_max
    candidates = [
        j
        for j, lid in enumerate(problem.landmark_ids)
        if _stated(problem.priors.get(lid))[0] is not None
        and (every or _suspicious(problem, solution, j, settings))
    ]
    all_notes: dict[str, list[str]] = {}
    suspects = [
        lid
        for lid, flags in zip(solution.landmark_ids, solution.flags, strict=True)
        if "payload_conflict" in flags
    ]
    free, moved = _free_positions(
        problem, candidates, solve_settings, settings, all_notes, suspects=suspects
    )
    for j, lid in enumerate(problem.landmark_ids):
        prior = problem.priors.get(lid)
        stated, stated_sig = _stated(prior)
        notes = all_notes.get(lid, [])
        free_size = free_size_sig = None
        if prior is not None and prior.size_m is not None and (every or lid in free):
            loo, why = _leave_one_out(problem, j, solve_settings, drop="size", moved=moved)
            if loo is None:
                notes.append(str(why))
            else:
                free_size = float(loo.size_m[j])
                s = float(loo.size_sigma_m[j])
                free_size_sig = s if math.isfinite(s) else None
        free_p = free[lid].position_m if lid in free else None
        free_sig = free[lid].sigma_m if lid in free else None
        out.append(
            LandmarkEvidence(
                landmark_id=lid,
                source=None if prior is None else prior.source,
                stated_position_m=stated,
                stated_sigma_m=stated_sig,
                stated_size_m=None if prior is None else prior.size_m,
                refined_position_m=solution.T_map_landmark[j][:3, 3].copy(),
                refined_sigma_m=float(solution.position_sigma_m[j]),
                refined_size_m=float(solution.size_m[j]),
                observations=int(solution.observations[j]),
                reprojection_rms_px=float(solution.reprojection_rms_px[j]),
                free_position_m=free_p,
                free_sigma_m=free_sig,
                free_size_m=free_size,
                free_size_sigma_m=free_size_sig,
                view_dirs_landmark=_view_dirs(problem, solution, j),
                solver_flags=tuple(solution.flags[j]),
                notes=tuple(notes),
            )
        )
    if landmark_map is not None:
        seen = set(problem.landmark_ids)
        for lm in landmark_map.landmarks:
            if lm.landmark_id in seen or lm.landmark_id in landmark_map.ignore_ids:
                continue
            out.append(
                LandmarkEvidence(
                    landmark_id=lm.landmark_id,
                    source="map",
                    stated_position_m=lm.position_m,
                    stated_sigma_m=None,
                    stated_size_m=lm.size_m,
                    refined_position_m=None,
                    refined_sigma_m=None,
                    refined_size_m=None,
                    observations=0,
                    reprojection_rms_px=None,
                )
            )
    return out, moved


def online_comparisons(
    recording: Recording,
    layout: SessionLayout,
    refined: Trajectory,
    odometry: Trajectory | None,
    settings: AuditSettings,
    *,
    start_ns: int | None = None,
) -> tuple[list[OnlineComparison], list[str], dict[str, str]]:
    """Every online pose topic of ``layout`` against the refined trajectory.

    Returns the comparisons, notes, and why each topic that could not be read was not (with
    times from the session start ``start_ns``).
    """
    from qrgraph.io.ros import read_pose_stream  # noqa: PLC0415

    online, notes, unreadable = [], [], {}
    for topic in layout.online_topics:
        try:
            stream = read_pose_stream(
                recording, topic, child_frame_id=layout.base_frame, start_ns=start_ns
            )
        except QrgraphError as err:
            unreadable[topic] = str(err)
            continue
        if stream.frame_id != MAP_FRAME:
            notes.append(
                f"{topic} is in frame {stream.frame_id!r}, not {MAP_FRAME!r}; compared as if"
                " it were"
            )
        online.append(compare_online(topic, stream, refined, odometry=odometry, settings=settings))
    return online, notes, unreadable


def calibration_by_camera(residuals: CornerResiduals, cameras: list[str]) -> dict[str, Any]:
    """:func:`calibration_suspicion` of each camera's corner residuals."""
    out = {}
    names = np.array(residuals.cameras)
    for cam in cameras:
        mask = names == cam
        sub = replace(
            residuals,
            landmark_ids=tuple(np.array(residuals.landmark_ids)[mask].tolist()),
            cameras=tuple(names[mask].tolist()),
            measured_px=residuals.measured_px[mask],
            residual_px=residuals.residual_px[mask],
            radius_norm=residuals.radius_norm[mask],
        )
        out[cam] = calibration_suspicion(sub)
    return out


def residual_stats(residuals: CornerResiduals) -> dict[str, float | None]:
    """RMS and median of every corner residual (px), None when there is none."""
    mag = residuals.magnitude_px
    if not mag.size:
        return {"corner_rms_px": None, "corner_median_px": None}
    return {
        "corner_rms_px": float(np.sqrt(np.mean(mag**2))),
        "corner_median_px": float(np.median(mag)),
    }


def verdict(document: dict[str, Any]) -> dict[str, Any]:
    """``healthy``, and the ``reasons`` it is not, from the audit document's sections."""
    reasons: list[str] = []
    for lm in document["landmarks"]:
        bad = [f for f in lm["flags"] if f in ("moved", "size_mismatch", "high_reprojection")]
        if bad:
            reasons.append(f"landmark {lm['id']}: {', '.join(bad)}")
    for entry in document["online"]:
        rmse = entry["position_rmse_m"]
        if not entry["compared_count"]:
            reasons.append(
                f"online localization {entry['topic']}: none of its {entry['pose_count']} poses"
                " lies within the refined trajectory's time span, so it was not audited (its"
                " clock, or the topic?)"
            )
        elif rmse is not None and rmse > HEALTHY_ONLINE_RMSE_M:
            reasons.append(
                f"online localization {entry['topic']}: position RMSE {rmse:.3f} m over"
                f" {HEALTHY_ONLINE_RMSE_M} m"
            )
    reasons.extend(
        f"online localization {topic}: not audited, unreadable ({why})"
        for topic, why in document["online_unreadable"].items()
    )
    reasons.extend(document["labels_in_two_places"])
    data = document["data_problems"]
    if data["damage"]["items"]:
        reasons.append(f"recording damaged: {data['damage_summary']}")
    for cam, calib in data["calibration"].items():
        if calib["suspect"]:
            reasons.append(f"camera {cam}: residuals grow toward the image border (calibration?)")
    reasons.extend(
        f"camera {entry['camera']}: {flag}"
        for entry in document["calibration"]
        for flag in entry["flags"]
    )
    reasons.extend(f["message"] for f in data["timing"]["findings"])
    start = document.get("session_start_ns")
    reasons.extend(
        f"odometry jump at {format_stamp(j['stamp_ns'], start)}" for j in data["odometry_jumps"]
    )
    misfit = data["odometry_misfit"]
    if misfit and misfit["flagged"]:
        worst = max(*misfit["rotation_rms_sigmas"], *misfit["translation_rms_sigmas"])
        reasons.append(
            f"odometry: its residuals against the refined trajectory are {worst:.1f} sigmas"
            " (robust RMS) where about 1 is expected: its noise model is too confident, or the"
            " image stamps or the camera mount are off"
        )
    return {"healthy": not reasons, "reasons": reasons}
