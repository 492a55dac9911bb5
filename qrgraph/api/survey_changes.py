"""What changed between sessions besides moves: labels ``missing`` and labels ``new``.

(Against an earlier map, :mod:`qrgraph.api.survey_since` finds the same kinds, with
``since_map`` true in their data.)

A label is *missing* when the sessions after the last one that saw it had it in view and did
not see it; *new* when the sessions before the first one that saw it had it in view and did
not see it. "In view" is geometry only (:func:`frames_in_view`): the code's four corners in
front of a camera and inside its image, facing it within :data:`VIEW_ANGLE_MAX_DEG`, and
spanning at least :data:`SIDE_FACTOR` times the smallest code that session decoded, in at
least :data:`FRAMES_IN_VIEW` frames. Walls and other things in between are not modelled, so a
label hidden behind something is reported missing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import landmark_corners, project_points
from qrgraph.types import Finding, info, warning

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from qrgraph.api.survey import Place, SessionOutcome, SurveyLandmark
    from qrgraph.graph.observations import CameraModel, Problem

F64 = npt.NDArray[np.float64]

VIEW_ANGLE_MAX_DEG: Final = 60.0
"""A code seen more obliquely than this (from its normal) does not count as in view."""
SIDE_FACTOR: Final = 1.5
"""A code counts as in view when its mean edge spans this many times the session's smallest."""
FRAMES_IN_VIEW: Final = 3
"""Frames a session must have had a label in view to count as passing close to it."""
MARGIN_PX: Final = 4.0
"""Corners this close to the image border do not count as inside it."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionCoverage:
    """Where a session's cameras looked.

    Its base poses ``T_map_base`` (N, 4, 4), its cameras, and ``min_side_px``, the mean edge
    (px) of the smallest code it decoded (NaN: none).
    """

    T_map_base: F64
    cameras: tuple[CameraModel, ...]
    min_side_px: float

    def moved(self, T_new_old: F64) -> SessionCoverage:
        """The same coverage with its poses moved by ``T_new_old`` (4, 4): ``T @ T_map_base``."""
        return SessionCoverage(
            T_map_base=np.asarray(T_new_old @ self.T_map_base, dtype=np.float64),
            cameras=self.cameras,
            min_side_px=self.min_side_px,
        )


def session_coverage(problem: Problem, T_map_base: F64) -> SessionCoverage:
    """The coverage of a solved session: its poses, cameras and smallest decoded code."""
    sides = [
        float(np.mean(np.linalg.norm(d.corners_px - np.roll(d.corners_px, -1, axis=0), axis=1)))
        for d in problem.detections
    ]
    return SessionCoverage(
        T_map_base=np.asarray(T_map_base, dtype=np.float64),
        cameras=tuple(problem.cameras[name] for name in sorted(problem.cameras)),
        min_side_px=min(sides, default=math.nan),
    )


def frames_in_view(coverage: SessionCoverage, T_map_landmark: F64, size_m: float) -> int:
    """How many of the session's frames had the label in view of some camera (module doc)."""
    if not math.isfinite(coverage.min_side_px) or not len(coverage.T_map_base):
        return 0
    corners = landmark_corners(size_m) @ T_map_landmark[:3, :3].T + T_map_landmark[:3, 3]
    normal_map = T_map_landmark[:3, 2]
    seen = np.zeros(len(coverage.T_map_base), dtype=bool)
    for camera in coverage.cameras:
        calibration = camera.calibration
        T_map_cam = coverage.T_map_base @ camera.T_base_cam
        R, t = T_map_cam[:, :3, :3], T_map_cam[:, :3, 3]
        p_cam = np.einsum("nji,nkj->nki", R, corners[None, :, :] - t[:, None, :])  # (N, 4, 3)
        to_camera = t - T_map_landmark[:3, 3]
        distance = np.linalg.norm(to_camera, axis=1)
        facing = to_camera @ normal_map > math.cos(math.radians(VIEW_ANGLE_MAX_DEG)) * distance
        ahead = np.all(p_cam[:, :, 2] > 0.05, axis=1) & facing
        for n in np.flatnonzero(ahead):
            uv = project_points(
                p_cam[n], calibration.K, calibration.distortion_model, calibration.D
            )
            inside = np.all(
                (uv[:, 0] >= MARGIN_PX)
                & (uv[:, 0] <= calibration.width_px - 1 - MARGIN_PX)
                & (uv[:, 1] >= MARGIN_PX)
                & (uv[:, 1] <= calibration.height_px - 1 - MARGIN_PX)
            )
            side = float(np.mean(np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1)))
            seen[n] |= bool(inside) and side >= SIDE_FACTOR * coverage.min_side_px
    return int(seen.sum())


@dataclass(frozen=True, slots=True, kw_only=True)
class LabelSightings:
    """One label over the sessions.

    The sessions that saw it (indices, in order), and its first and last place
    (``T_map_landmark`` (4, 4) and size).
    """

    family: str
    landmark_id: str
    sessions: tuple[int, ...]
    T_first: F64
    size_first_m: float
    T_last: F64
    size_last_m: float


def label_findings(
    labels: Sequence[LabelSightings],
    coverages: Sequence[SessionCoverage],
    names: Sequence[str],
) -> list[Finding]:
    """A ``missing`` and a ``new`` warning per label that those sessions had in view."""
    found: list[Finding] = []
    for label in labels:
        first, last = min(label.sessions), max(label.sessions)
        after = {
            names[s]: frames_in_view(coverages[s], label.T_last, label.size_last_m)
            for s in range(last + 1, len(coverages))
        }
        after = {name: n for name, n in after.items() if n >= FRAMES_IN_VIEW}
        if after:
            found.append(
                warning(
                    "missing",
                    f"{label.family} landmark {label.landmark_id!r} was not seen by session(s)"
                    f" {', '.join(repr(n) for n in after)}, which had its place in view"
                    f" ({', '.join(f'{n} frames' for n in after.values())}), though session"
                    f" {names[last]!r} saw it there: taken down, covered or hidden?",
                    label.landmark_id,
                    family=label.family,
                    since_map=False,
                    last_seen_session=names[last],
                    not_seen_by=list(after),
                    frames_in_view=after,
                    position_m=[float(v) for v in label.T_last[:3, 3]],
                )
            )
        before = {
            names[s]: frames_in_view(coverages[s], label.T_first, label.size_first_m)
            for s in range(first)
        }
        before = {name: n for name, n in before.items() if n >= FRAMES_IN_VIEW}
        if before:
            found.append(
                warning(
                    "new",
                    f"{label.family} landmark {label.landmark_id!r} is new: first seen by"
                    f" session {names[first]!r}, though session(s)"
                    f" {', '.join(repr(n) for n in before)} had its place in view"
                    f" ({', '.join(f'{n} frames' for n in before.values())}) and did not see it",
                    label.landmark_id,
                    family=label.family,
                    since_map=False,
                    first_session=names[first],
                    not_seen_by=list(before),
                    frames_in_view=before,
                    position_m=[float(v) for v in label.T_first[:3, 3]],
                )
            )
    return found


def change_findings(
    outcomes: Sequence[SessionOutcome],
    places: Sequence[Place],
    landmarks: Sequence[SurveyLandmark],
) -> list[Finding]:
    """``missing`` and ``new`` labels of a survey's sessions, places and site landmarks."""
    by_key: dict[tuple[str, str], list[tuple[Place, SurveyLandmark]]] = {}
    for place, lm in zip(places, landmarks, strict=True):
        by_key.setdefault(place.key, []).append((place, lm))
    labels = [
        LabelSightings(
            family=key[0],
            landmark_id=key[1],
            sessions=tuple(sorted({s for place, _ in pairs for s, _ in place.seen})),
            T_first=pairs[0][1].T_map_landmark,
            size_first_m=pairs[0][1].size_m,
            T_last=pairs[-1][1].T_map_landmark,
            size_last_m=pairs[-1][1].size_m,
        )
        for key, pairs in by_key.items()
    ]
    return label_findings(labels, [o.coverage for o in outcomes], [o.name for o in outcomes])


def session_findings(
    outcomes: Sequence[SessionOutcome], fit: Mapping[str, Mapping[str, Any]], chi2_max: float
) -> list[Finding]:
    """A session placed from a local frame (information); one that fits the map badly."""
    found = []
    for outcome in outcomes:
        if outcome.gaussian.anchor is not None:
            found.append(
                info(
                    "session_placed",
                    f"session {outcome.name!r} knew no landmark position (a local frame anchored"
                    f" on {outcome.gaussian.anchor!r}); it was placed in map through the labels"
                    f" it shares with other sessions: {', '.join(outcome.placed_through)}",
                    outcome.name,
                    anchor=outcome.gaussian.anchor,
                    placed_through=list(outcome.placed_through),
                )
            )
        chi2 = fit.get(outcome.name, {}).get("chi2_mean")
        if chi2 is not None and chi2 > chi2_max:
            rms = fit[outcome.name]["position_rms_m"]
            found.append(
                warning(
                    "session_fits_badly",
                    f"session {outcome.name!r} fits the site map badly: its landmarks are"
                    f" {100 * rms:.1f} cm RMS from the map's, a mean chi-square of {chi2:.1f}"
                    f" (3 dof; above {chi2_max:g}): its sigmas are too small, or labels"
                    " moved by less than the moved-label threshold",
                    outcome.name,
                    chi2_mean=chi2,
                    position_rms_m=rms,
                )
            )
    return found
