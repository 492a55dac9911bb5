"""What changed since an earlier survey (``survey --map``): labels moved, missing and new.

A map's prior holds its label where the map says, and an earlier survey's sigmas are
millimetres: refined with it, a label moved since is pulled between its old place and its
new one, and drags the trajectory and its neighbours with it (docs/scaling.md). So each
session is refined against the map (:func:`refine_against_map`): with every prior first, then
without the map position of a label whose estimate contradicts the map (a chi-square above
the moved-label test's, or most of its views rejected as outliers), one label at a time, the
one whose leaving out fits the others best. It is set aside when its views alone then put it
beyond the moved-label test (:class:`MovedTest`) from the map's place; the labels set aside
stay fewer than those held, which keep the map frame anchored.

The site solve then compares each label with the map (:func:`map_changes`):
``moved_since_map`` (its first place against the map's, the test of
``moved_between_sessions``: both covariances, the map's its ``position_sigma_m`` on every
axis), ``missing`` (a map label no session saw, though one had its map place in view:
:func:`~qrgraph.api.survey_changes.frames_in_view`) and ``new`` (a label the map does not
hold); the last two with ``since_map`` true.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.types import Finding, warning

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from qrgraph.api.records import RefineOptions
    from qrgraph.api.refine import FrontEndRun, RefineResult
    from qrgraph.api.survey import Place, SessionOutcome, SurveyLandmark
    from qrgraph.types import LandmarkMap, MapLandmark

F64 = npt.NDArray[np.float64]

MOVED_CHI2: Final = 16.27
"""Chi-square (3 degrees of freedom, p = 0.001) of a position difference that means moved."""
MOVED_MIN_M: Final = 0.05
"""Least position difference (m) flagged as a moved label, whatever the sigmas."""
TRIALS: Final = 3
"""Suspect labels (the worst first) tried, each refined without its map position, per round."""


@dataclass(frozen=True, slots=True, kw_only=True)
class MovedTest:
    """When two positions of a label mean it moved.

    A chi-square (3 dof) of their difference against both covariances above ``chi2``, and a
    distance above ``min_m``.
    """

    chi2: float = MOVED_CHI2
    min_m: float = MOVED_MIN_M

    def exceeds(self, distance_m: float, chi2: float) -> bool:
        """Whether a difference of ``distance_m`` at ``chi2`` means moved."""
        return chi2 > self.chi2 and distance_m > self.min_m


def chi2_of(d: F64, covariance: F64) -> float:
    """``d' C^-1 d`` of a difference ``d`` (3,) and its covariance ``C`` (3, 3); inf if C is 0."""
    if not np.any(covariance):
        return math.inf if np.any(d) else 0.0
    return float(d @ np.linalg.solve(covariance, d))


@dataclass(frozen=True, slots=True, kw_only=True)
class LabelCheck:
    """A session's estimate of a map label against the map.

    Its offset (3,) in map, the chi-square of it (isotropic: each side's largest-axis sigma
    on every axis), and its views used and rejected.
    """

    offset_m: F64
    chi2: float
    used: int
    rejected: int

    @property
    def distance_m(self) -> float:
        """Length of the offset (m)."""
        return float(np.linalg.norm(self.offset_m))

    def suspect(self, test: MovedTest) -> bool:
        """Whether the prior may hold a moved label.

        Off beyond the test's chi-square, or held against most of its views (rejected as
        outliers, as a near-exact prior does).
        """
        return self.chi2 > test.chi2 or self.rejected >= max(3, self.used)


def label_checks(result: RefineResult, entries: Mapping[str, MapLandmark]) -> dict[str, LabelCheck]:
    """A :class:`LabelCheck` of each landmark of ``result`` that ``entries`` place."""
    totals = np.bincount(result.problem.det_landmark, minlength=result.problem.n_landmarks)
    out = {}
    for j, lm in enumerate(result.landmarks):
        entry = entries.get(lm.landmark_id)
        if entry is None or entry.position_m is None:
            continue
        d = np.asarray(lm.T_map_landmark[:3, 3] - entry.position_m, dtype=np.float64)
        variance = (entry.position_sigma_m or 0.0) ** 2 + (lm.position_sigma_m or 0.0) ** 2
        out[lm.landmark_id] = LabelCheck(
            offset_m=d,
            chi2=chi2_of(d, variance * np.eye(3)),
            used=lm.observations,
            rejected=int(totals[j]) - lm.observations,
        )
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class SetAside:
    """A map label a session was refined without the map position of.

    ``held_*``: its estimate against the map with every prior held (None when ``forced``:
    another session set it aside, so this one was refined without it from the start);
    ``free_*``: its estimate against the map without its prior.
    """

    landmark_id: str
    forced: bool
    held_distance_m: float | None
    held_chi2: float | None
    free_offset_m: F64
    free_chi2: float
    views_rejected_held: int | None = None

    def to_json(self) -> dict[str, Any]:
        """The ``survey.json`` entry (``sessions[].map_set_aside``)."""
        from qrgraph.api.records import plain_json  # noqa: PLC0415

        return {
            "id": self.landmark_id,
            "forced": self.forced,
            "held_distance_m": self.held_distance_m,
            "held_chi2": plain_json(self.held_chi2),
            "held_views_rejected": self.views_rejected_held,
            "free_displacement_m": [float(v) for v in self.free_offset_m],
            "free_distance_m": float(np.linalg.norm(self.free_offset_m)),
            "free_chi2": plain_json(self.free_chi2),
        }


def without_positions(landmark_map: LandmarkMap, ids: Sequence[str]) -> LandmarkMap:
    """``landmark_map`` with the position and orientation of ``ids`` left out (sizes kept)."""
    left = set(ids)
    return replace(
        landmark_map,
        landmarks=tuple(
            replace(
                lm,
                position_m=None,
                orientation_xyzw=None,
                position_sigma_m=None,
                orientation_sigma_rad=None,
            )
            if lm.landmark_id in left
            else lm
            for lm in landmark_map.landmarks
        ),
    )


def refine_against_map(
    recording: Path,
    source: Path | LandmarkMap,
    options: RefineOptions,
    *,
    test: MovedTest,
    forced: Sequence[str] = (),
    detected: FrontEndRun | None = None,
) -> tuple[RefineResult, tuple[SetAside, ...]]:
    """Refine ``recording`` with the map ``source``, its moved labels' positions set aside.

    Labels in ``forced`` are set aside from the start. Then, while some held label is
    :meth:`LabelCheck.suspect`, the :data:`TRIALS` worst (chi-square, then views rejected)
    are each refined without their map position; the one whose trial leaves the other labels
    fitting best (fewest views rejected, then least chi-square) is set aside if its views
    alone put it beyond ``test`` from the map, else the search stops. The detections are
    ``detected`` (made by the survey's detection tasks), else cached in a temporary folder
    for the refines after the first.
    """
    from qrgraph.api.refine import refine  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415

    landmark_map = load_run_map(source)
    if landmark_map is None:
        msg = "refine_against_map needs a map"
        raise ValueError(msg)
    entries = {lm.landmark_id: lm for lm in landmark_map.landmarks if lm.position_m is not None}
    with tempfile.TemporaryDirectory(prefix="qrgraph-survey-") as folder:
        cache = Path(folder)

        def run(aside: Sequence[str]) -> RefineResult:
            given = without_positions(landmark_map, aside) if aside else source
            return refine(recording, map=given, options=options, detected=detected, cache_dir=cache)

        aside = [lid for lid in dict.fromkeys(forced) if lid in entries]
        result = run(aside)
        first = label_checks(result, entries)
        while True:
            held = {lid: c for lid, c in label_checks(result, entries).items() if lid not in aside}
            suspects = sorted(
                (lid for lid, c in held.items() if c.suspect(test)),
                key=lambda lid: (-held[lid].chi2, -held[lid].rejected),
            )
            if not suspects or len(held) - 1 <= len(aside) + 1:
                break
            trials = [(lid, run([*aside, lid])) for lid in suspects[:TRIALS]]
            lid, trial = min(trials, key=lambda t: _misfit(t[1], entries, [*aside, t[0]]))
            free = label_checks(trial, entries)[lid]
            if not test.exceeds(free.distance_m, free.chi2):
                break
            aside.append(lid)
            result = trial
    final = label_checks(result, entries)
    rows = []
    for lid in (lid for lid in aside if lid in final):
        was = None if lid in forced else first.get(lid)
        rows.append(
            SetAside(
                landmark_id=lid,
                forced=lid in forced,
                held_distance_m=None if was is None else was.distance_m,
                held_chi2=None if was is None else was.chi2,
                views_rejected_held=None if was is None else was.rejected,
                free_offset_m=final[lid].offset_m,
                free_chi2=final[lid].chi2,
            )
        )
    return result, tuple(rows)


def _misfit(
    result: RefineResult, entries: Mapping[str, MapLandmark], aside: Sequence[str]
) -> tuple[int, float]:
    """How badly the labels held fit the map: views rejected, then the sum of chi-squares."""
    held = [c for lid, c in label_checks(result, entries).items() if lid not in aside]
    return sum(c.rejected for c in held), sum(min(c.chi2, 1e12) for c in held)


def forced_set_aside(outcomes: Sequence[SessionOutcome]) -> dict[int, tuple[str, ...]]:
    """Sessions that saw a label another one set aside but held its map position.

    Returns, by session index, every label it must be refined without: its own and those.
    """
    aside = {row.landmark_id for o in outcomes for row in o.set_aside}
    out = {}
    for s, outcome in enumerate(outcomes):
        own = {row.landmark_id for row in outcome.set_aside}
        need = (aside & set(outcome.gaussian.landmark_ids)) - own
        if need:
            out[s] = tuple(sorted(own | need))
    return out


def keep_own(before: SessionOutcome, after: SessionOutcome) -> SessionOutcome:
    """``after`` (refined again, labels forced aside) with ``before``'s own rows kept.

    A label ``before`` set aside itself stays unforced, with the numbers of its prior held;
    its numbers without the prior are ``after``'s.
    """
    own = {row.landmark_id: row for row in before.set_aside}
    rows = tuple(
        replace(
            row,
            forced=was.forced,
            held_distance_m=was.held_distance_m,
            held_chi2=was.held_chi2,
            views_rejected_held=was.views_rejected_held,
        )
        if (was := own.get(row.landmark_id)) is not None
        else row
        for row in after.set_aside
    )
    return replace(after, set_aside=rows)


@dataclass(frozen=True, slots=True, kw_only=True)
class MapLabel:
    """One label against the map: a map entry, or a label the map does not hold (``new``).

    ``status``: ``agrees`` (seen at the map's place), ``moved_since_map``, ``missing`` (not
    seen, in view of a session), ``not_in_view``, ``not_checked`` (a map entry without a
    position, or without the orientation and size that say whether it was in view) or
    ``new``. ``position_m`` (3,) is the map's, ``site_position_m`` (3,) the label's first
    place in the site; ``displacement_m`` the second less the first.
    """

    landmark_id: str
    family: str
    status: str
    position_m: F64 | None = None
    position_sigma_m: float | None = None
    site_position_m: F64 | None = None
    displacement_m: F64 | None = None
    chi2: float | None = None
    first_session: str | None = None
    held: bool = False
    frames_in_view: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The ``survey.json`` entry (``since_map.labels``)."""
        from qrgraph.api.records import plain_json  # noqa: PLC0415

        def vec(v: F64 | None) -> list[float] | None:
            return None if v is None else [float(x) for x in v]

        return {
            "id": self.landmark_id,
            "family": self.family,
            "status": self.status,
            "position_m": vec(self.position_m),
            "position_sigma_m": self.position_sigma_m,
            "site_position_m": vec(self.site_position_m),
            "displacement_m": vec(self.displacement_m),
            "distance_m": None
            if self.displacement_m is None
            else float(np.linalg.norm(self.displacement_m)),
            "chi2": plain_json(self.chi2),
            "first_session": self.first_session,
            "map_prior_held": self.held,
            "frames_in_view": dict(self.frames_in_view),
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class MapChanges:
    """The site against the earlier map ``map`` (its path, or 'the map given')."""

    map: str | None
    labels: tuple[MapLabel, ...]

    def to_json(self) -> dict[str, Any]:
        """``survey.json``'s ``since_map``."""
        counts: dict[str, int] = {}
        for label in self.labels:
            counts[label.status] = counts.get(label.status, 0) + 1
        return {
            "map": self.map,
            "counts": counts,
            "labels": [label.to_json() for label in self.labels],
        }


def map_changes(
    landmark_map: LandmarkMap,
    outcomes: Sequence[SessionOutcome],
    places: Sequence[Place],
    landmarks: Sequence[SurveyLandmark],
    *,
    test: MovedTest,
    map_name: str | None = None,
) -> tuple[MapChanges, list[Finding]]:
    """Each map label against the site, each site label against the map (module doc)."""
    first: dict[tuple[str, str], tuple[Place, SurveyLandmark]] = {}
    for place, lm in zip(places, landmarks, strict=True):
        first.setdefault(place.key, (place, lm))
    aside = {row.landmark_id for o in outcomes for row in o.set_aside}
    name = map_name or "the map given"
    rows: list[MapLabel] = []
    found: list[Finding] = []
    for entry in landmark_map.landmarks:
        key = (entry.family, entry.landmark_id)
        p_map = None if entry.position_m is None else np.asarray(entry.position_m, np.float64)
        row = MapLabel(
            landmark_id=entry.landmark_id,
            family=entry.family,
            status="not_checked",
            position_m=p_map,
            position_sigma_m=entry.position_sigma_m,
        )
        if key in first and p_map is not None:
            lm = first[key][1]
            row = _against_map(row, lm, p_map, test, held=entry.landmark_id not in aside)
            if row.status == "moved_since_map":
                found.append(_moved_finding(row, p_map, lm.T_map_landmark[:3, 3], name))
        elif key not in first and p_map is not None:
            row = _unseen(row, entry, landmark_map.default_size_m, outcomes)
            if row.status == "missing":
                found.append(_missing_finding(row, p_map, name))
        rows.append(row)
    held = {(e.family, e.landmark_id) for e in landmark_map.landmarks}
    for key, (_, lm) in first.items():
        if key in held:
            continue
        rows.append(
            MapLabel(
                landmark_id=key[1],
                family=key[0],
                status="new",
                site_position_m=lm.T_map_landmark[:3, 3].copy(),
                first_session=lm.sessions[0],
            )
        )
        found.append(
            warning(
                "new",
                f"{key[0]} landmark {key[1]!r} is new since the map ({name}): first seen by"
                f" session {lm.sessions[0]!r}, and the map does not hold it",
                key[1],
                family=key[0],
                since_map=True,
                first_session=lm.sessions[0],
                not_seen_by=[],
                frames_in_view={},
                position_m=[float(v) for v in lm.T_map_landmark[:3, 3]],
            )
        )
    order = ("moved_since_map", "missing", "new")
    return MapChanges(map=map_name, labels=tuple(rows)), sorted(
        found, key=lambda f: order.index(f.kind)
    )


def _against_map(
    row: MapLabel, lm: SurveyLandmark, p_map: F64, test: MovedTest, *, held: bool
) -> MapLabel:
    """A map label the sessions saw: its first place against the map's, both covariances."""
    p_site = lm.T_map_landmark[:3, 3].copy()
    d = p_site - p_map
    cov = lm.position_covariance + (row.position_sigma_m or 0.0) ** 2 * np.eye(3)
    chi2 = chi2_of(d, cov)
    moved = test.exceeds(float(np.linalg.norm(d)), chi2)
    return replace(
        row,
        status="moved_since_map" if moved else "agrees",
        site_position_m=p_site,
        displacement_m=d,
        chi2=chi2,
        first_session=lm.sessions[0],
        held=held,
    )


def _unseen(
    row: MapLabel,
    entry: MapLandmark,
    default_size_m: float | None,
    outcomes: Sequence[SessionOutcome],
) -> MapLabel:
    """A map label no session saw: ``missing`` where one had its map place in view."""
    from qrgraph.api.survey_changes import FRAMES_IN_VIEW, frames_in_view  # noqa: PLC0415
    from qrgraph.geometry import make_T, quat_xyzw_to_matrix  # noqa: PLC0415

    size = entry.size_m or default_size_m
    if entry.position_m is None or entry.orientation_xyzw is None or size is None:
        return row
    T_map = make_T(quat_xyzw_to_matrix(entry.orientation_xyzw), entry.position_m)
    frames = {o.name: frames_in_view(o.coverage, T_map, size) for o in outcomes}
    in_view = {name: n for name, n in frames.items() if n >= FRAMES_IN_VIEW}
    return replace(row, status="missing" if in_view else "not_in_view", frames_in_view=in_view)


def _moved_finding(row: MapLabel, p_map: F64, p_site: F64, name: str) -> Finding:
    d = p_site - p_map
    distance = float(np.linalg.norm(d))
    return warning(
        "moved_since_map",
        f"{row.family} landmark {row.landmark_id!r} moved by {100 * distance:.1f} cm"
        f" ({', '.join(f'{v:+.3f}' for v in d)} m in map) since the map ({name}): session"
        f" {row.first_session!r} sees it there (chi-square {row.chi2:.0f}); its map position"
        " was left out of the sessions' refines, and landmarks.json holds its new place",
        row.landmark_id,
        family=row.family,
        displacement_m=[float(v) for v in d],
        distance_m=distance,
        chi2=row.chi2,
        map_position_m=[float(v) for v in p_map],
        first_session=row.first_session,
    )


def _missing_finding(row: MapLabel, p_map: F64, name: str) -> Finding:
    seen = row.frames_in_view
    return warning(
        "missing",
        f"{row.family} landmark {row.landmark_id!r} of the map ({name}) was not seen by"
        f" session(s) {', '.join(repr(n) for n in seen)}, which had its map place in view"
        f" ({', '.join(f'{n} frames' for n in seen.values())}): taken down, covered or hidden?",
        row.landmark_id,
        family=row.family,
        since_map=True,
        not_seen_by=list(seen),
        frames_in_view=dict(seen),
        position_m=[float(v) for v in p_map],
    )
