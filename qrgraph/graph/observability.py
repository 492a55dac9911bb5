"""Diagnosis before solving: connectivity, scale and gauge (numpy only).

Raises :class:`~qrgraph.errors.GraphError` saying exactly what to add when the problem
cannot be solved, and returns findings (warnings) for weak but solvable parts.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError
from qrgraph.graph.camera import normalized_points
from qrgraph.graph.motion import motion_pairs
from qrgraph.types import Finding, format_span, warning

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem


@dataclass(frozen=True, slots=True, kw_only=True)
class Diagnosis:
    """Findings of :func:`diagnose`.

    ``seen_once`` lists landmarks seen from one frame only; ``anchor_needed`` is True when
    no landmark pose or position is known, so the solution is in a local frame.
    """

    components: int
    seen_once: tuple[str, ...]
    anchor_needed: bool
    findings: tuple[Finding, ...]


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb] = ra


def _components(problem: Problem, active: npt.NDArray[np.bool_]) -> list[list[int]]:
    """The groups of nodes (frames ``0..F-1``, then landmarks ``F + j``), largest first.

    Frames and landmarks are linked by the ``active`` detections, the odometry edges and the
    motion prior's pairs.
    """
    n_f, n_l = problem.n_frames, problem.n_landmarks
    uf = _UnionFind(n_f + n_l)
    for d in np.flatnonzero(active):
        uf.union(int(problem.det_frame[d]), n_f + int(problem.det_landmark[d]))
    for edge in problem.odometry:
        uf.union(edge.i, edge.j)
    for i in motion_pairs(problem).tolist():
        uf.union(i, i + 1)
    roots: dict[int, list[int]] = {}
    for node in range(n_f + n_l):
        roots.setdefault(uf.find(node), []).append(node)
    return sorted(roots.values(), key=len, reverse=True)


def _positioned(problem: Problem) -> set[int]:
    """The landmarks whose position (a component of it, or the pose) a prior states."""
    return {
        j
        for j, lid in enumerate(problem.landmark_ids)
        if (prior := problem.priors.get(lid)) is not None and prior.has_position
    }


def diagnose(problem: Problem, rejected: tuple[int, ...] = ()) -> Diagnosis:
    """Check that ``problem`` (minus ``rejected`` detections) can be solved, before solving."""
    n_f, n_l = problem.n_frames, problem.n_landmarks
    active = np.ones(len(problem.detections), dtype=bool)
    active[list(rejected)] = False
    findings: list[Finding] = []
    positioned = _positioned(problem)
    comps = _components(problem, active)
    absolute = [c for c in comps if any(n - n_f in positioned for n in c if n >= n_f)]
    anchor_needed = not absolute
    floating = [c for c in comps if c not in absolute] if absolute else comps[1:]
    if floating:
        c = floating[0]
        frames = [n for n in c if n < n_f]
        lms = [problem.landmark_ids[n - n_f] for n in c if n >= n_f]
        first = problem.when_frames(min(frames)) if frames else "-"
        msg = (
            f"the session is disconnected: {len(comps)} groups of frames and landmarks share no"
            f" detection or odometry; a group of {len(frames)} frames (the first at {first}) and"
            f" landmarks {lms} has no known landmark position. Add odometry across the gap, a"
            f" detection linking it to the rest, or a map entry (--map) with the position of"
            f" one of {lms}"
        )
        raise GraphError(msg)
    frames_of: list[set[int]] = [set() for _ in range(n_l)]
    for d in np.flatnonzero(active):
        frames_of[int(problem.det_landmark[d])].add(int(problem.det_frame[d]))
    seen_once = tuple(lid for j, lid in enumerate(problem.landmark_ids) if len(frames_of[j]) == 1)
    findings.extend(
        warning(
            "seen_once",
            f"landmark {lid!r} is seen from one frame only; its pose rests on that single view",
            lid,
        )
        for lid in seen_once
    )
    known_size = [j for j in range(n_l) if problem.size_known(j) is not None]
    if not known_size and not problem.odometry and len(positioned) < 2:
        msg = (
            f"scale cannot be observed: the sizes of all {n_l} landmarks are unknown, there is"
            f" no odometry and {len(positioned)} landmark positions are known; add the size of"
            f" one landmark (payload 'size' or map 'size_m'), odometry, or the positions of two"
            " landmarks in the map file"
        )
        raise GraphError(msg)
    _require_scale_per_group(problem, comps, positioned)
    return Diagnosis(
        components=len(comps),
        seen_once=seen_once,
        anchor_needed=anchor_needed,
        findings=tuple(findings),
    )


def _require_scale_per_group(
    problem: Problem, comps: list[list[int]], positioned: set[int]
) -> None:
    """Raise :class:`GraphError` for a group whose scale nothing fixes.

    A group (frames and landmarks linked by detections, odometry or the motion prior) needs a
    landmark of known size, an odometry edge or two landmark positions: otherwise the
    distance from its frames to its codes trades against the codes' unknown sizes. Without
    odometry a group of codes that no frame sees beside a code of known size is such a group.
    """
    n_f = problem.n_frames
    odometry_frames = {edge.i for edge in problem.odometry}
    for comp in comps:
        lms = [n - n_f for n in comp if n >= n_f]
        frames = [n for n in comp if n < n_f]
        if (
            not lms
            or any(problem.size_known(j) is not None for j in lms)
            or odometry_frames.intersection(frames)
            or len(positioned.intersection(lms)) >= 2
        ):
            continue
        ids = [problem.landmark_ids[j] for j in lms]
        known = len(positioned.intersection(lms))
        msg = (
            f"scale cannot be observed for landmarks {ids} and the {len(frames)} frames that see"
            f" them (the first at {problem.when_frames(min(frames))}): no frame sees"
            " them beside a landmark of known size, no odometry links those frames to the"
            f" rest, and {known} of their positions {'is' if known == 1 else 'are'} known, so"
            " their sizes trade against the frames' distance to them; add the size of one of"
            f" {ids} (payload 'size' or map 'size_m'), odometry (or --motion-prior on, to tie"
            " consecutive frames), or the positions of two of them in the map file"
        )
        raise GraphError(msg)


SPLIT_MIN_M: Final = 0.5
"""Two places closer than this (m), by the odometry, are one label."""
SPLIT_DRIFT: Final = 0.1
"""Odometry drift allowed between two views of one label, per metre driven between them."""
LANDMARK_IN_TWO_PLACES: Final = "landmark_in_two_places"
"""The kind of the finding of :func:`split_landmarks`: one id printed on two labels."""


def split_landmarks(problem: Problem) -> list[Finding]:
    """Findings for landmarks whose views the odometry puts in two places: one id, two labels.

    Each view is placed in the odometry frame by its code's centre, from the corners
    undistorted through the camera model (:func:`~qrgraph.graph.camera.normalized_points`;
    through the pinhole alone, a fisheye's views of one code at the edge of the image fall far
    from those at its centre) at the range its size gives. A landmark's views split in
    two groups (the two views farthest apart seed them) whose centres lie more than
    :data:`SPLIT_MIN_M` plus :data:`SPLIT_DRIFT` times the distance driven between the groups
    apart, and farther than five times either group's spread, were seen in two places, if
    at least :data:`SPLIT_MIN_M` was driven between the groups: groups seen from about one
    place (such as a run of views that an unsynchronized odometry spreads apart, as in
    TagSLAM's test_22) are one label placed badly, and two labels seen without moving are not
    told from it. Its two labels then pull the solution apart, as two printings of one id do.
    """
    if problem.T_odom_base is None or not problem.detections:
        return []
    steps = np.linalg.norm(np.diff(problem.T_odom_base[:, :3, 3], axis=0), axis=1)
    driven = np.concatenate([[0.0], np.cumsum(np.nan_to_num(steps))])
    centres = _view_centres_odom(problem)
    placed = np.flatnonzero(np.isfinite(centres[:, 0]))
    placed = placed[np.argsort(problem.det_landmark[placed], kind="stable")]
    starts = np.searchsorted(problem.det_landmark[placed], np.arange(problem.n_landmarks + 1))
    findings = []
    for j, lid in enumerate(problem.landmark_ids):
        views = placed[starts[j] : starts[j + 1]]
        if views.size < 4:
            continue
        p = centres[views]
        a = p[np.argmax(np.linalg.norm(p - np.median(p, axis=0), axis=1))]
        b = p[np.argmax(np.linalg.norm(p - a, axis=1))]
        near_a = np.linalg.norm(p - a, axis=1) <= np.linalg.norm(p - b, axis=1)
        if min(near_a.sum(), (~near_a).sum()) < 2:
            continue
        ca, cb = p[near_a].mean(axis=0), p[~near_a].mean(axis=0)
        apart = float(np.linalg.norm(ca - cb))
        spread = max(
            float(np.median(np.linalg.norm(p[near_a] - ca, axis=1))),
            float(np.median(np.linalg.norm(p[~near_a] - cb, axis=1))),
        )
        frames_a, frames_b = problem.det_frame[views[near_a]], problem.det_frame[views[~near_a]]
        between = float(np.min(np.abs(driven[frames_a][:, None] - driven[frames_b][None, :])))
        if between < SPLIT_MIN_M or apart <= max(SPLIT_MIN_M + SPLIT_DRIFT * between, 5.0 * spread):
            continue
        spans = [(int(f.min()), int(f.max())) for f in (frames_a, frames_b)]
        stamps = problem.frame_stamps_ns
        findings.append(
            warning(
                LANDMARK_IN_TWO_PLACES,
                f"landmark {lid!r} is seen in two places {apart:.1f} m apart by the odometry:"
                f" {near_a.sum()} views (at {problem.when_frames(*spans[0])}) and"
                f" {(~near_a).sum()} views (at {problem.when_frames(*spans[1])}), with"
                f" {between:.1f} m driven between them: two labels printed with one id? Give"
                f" one of them another id, or list {lid!r} in the map's ignore_ids",
                lid,
                apart_m=apart,
                driven_between_m=between,
                views=[int(near_a.sum()), int((~near_a).sum())],
                stamps_ns=[[int(stamps[a]), int(stamps[b])] for a, b in spans],
            )
        )
    return findings


def _view_centres_odom(problem: Problem) -> npt.NDArray[np.float64]:
    """Each detection's code centre (D, 3) in the odometry frame, at a guessed size if unknown."""
    assert problem.T_odom_base is not None
    known = [problem.size_known(j) for j in range(problem.n_landmarks)]
    guess = problem.default_size_m or float(np.median([s for s in known if s] or [0.2]))
    sizes = np.array([guess if s is None else s for s in known])
    out = np.full((len(problem.detections), 3), np.nan)
    by_camera: dict[str, list[int]] = {}
    for k, det in enumerate(problem.detections):
        by_camera.setdefault(det.camera, []).append(k)
    for name, ks in by_camera.items():
        cam = problem.cameras[name]
        corners = np.stack([problem.detections[k].corners_px for k in ks])  # (n, 4, 2)
        xy = normalized_points(cam.calibration, corners.reshape(-1, 2)).reshape(-1, 4, 2)
        edge = np.mean(np.linalg.norm(xy - np.roll(xy, 1, axis=1), axis=2), axis=1)
        scale = sizes[problem.det_landmark[ks]] / np.maximum(edge, 1e-9)
        p_cam = np.concatenate([xy.mean(axis=1), np.ones((len(ks), 1))], axis=1) * scale[:, None]
        T = problem.T_odom_base[problem.det_frame[ks]] @ cam.T_base_cam
        out[ks] = np.einsum("nab,nb->na", T[:, :3, :3], p_cam) + T[:, :3, 3]
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class UnanchoredGroup:
    """Frames and landmarks linked to each other but to no landmark of known position.

    ``landmarks`` are their ids; ``detections`` counts their views; the stamps are the first
    and last of the group's frames (None for a group of landmarks alone).
    """

    frames: int
    landmarks: tuple[str, ...]
    detections: int
    first_stamp_ns: int | None
    last_stamp_ns: int | None

    def to_json(self) -> dict[str, object]:
        """An entry of summary.json's ``unanchored_groups``."""
        return {
            "frames": self.frames,
            "landmarks": list(self.landmarks),
            "detections": self.detections,
            "first_stamp_ns": self.first_stamp_ns,
            "last_stamp_ns": self.last_stamp_ns,
        }


UNANCHORED_GROUPS: Final = "unanchored_groups"
"""The kind of the finding of :func:`without_unanchored`: groups left out of the map frame."""
_LISTED_GROUPS: Final = 5


def without_unanchored(problem: Problem) -> Problem:
    """``problem`` without the groups that no landmark of known position anchors.

    A group is frames and landmarks linked by detections (but those initialization rejects
    as not the image of a square), odometry or the motion prior (:func:`diagnose`'s). When
    some group holds a landmark whose position a prior states, a group that holds none has no
    place in the map frame: it is left out (its frames get no pose, its landmarks none) rather
    than the whole session refused, and the warnings and ``Problem.unanchored`` name and
    count the groups. With no anchored group at all, the problem is returned as it is (it is
    solved in a landmark's local frame, or refused by :func:`diagnose` when it falls apart).
    """
    from qrgraph.graph.init import non_square_views  # noqa: PLC0415

    n_f = problem.n_frames
    active = np.ones(len(problem.detections), dtype=bool)
    active[list(non_square_views(problem))] = False  # initialization rejects them
    comps = _components(problem, active)
    positioned = _positioned(problem)
    anchored = [any(n - n_f in positioned for n in c if n >= n_f) for c in comps]
    if len(comps) < 2 or not any(anchored) or all(anchored):
        return problem
    keep_frame = np.zeros(n_f, dtype=bool)
    keep_landmark = np.zeros(problem.n_landmarks, dtype=bool)
    groups = []
    for comp, kept in zip(comps, anchored, strict=True):
        frames = np.array(sorted(n for n in comp if n < n_f), dtype=np.int64)
        lms = np.array(sorted(n - n_f for n in comp if n >= n_f), dtype=np.int64)
        if kept:
            keep_frame[frames] = True
            keep_landmark[lms] = True
            continue
        stamps = problem.frame_stamps_ns[frames]
        groups.append(
            UnanchoredGroup(
                frames=int(frames.size),
                landmarks=tuple(problem.landmark_ids[j] for j in lms.tolist()),
                detections=int(np.isin(problem.det_frame, frames).sum()),
                first_stamp_ns=int(stamps[0]) if stamps.size else None,
                last_stamp_ns=int(stamps[-1]) if stamps.size else None,
            )
        )
    groups.sort(key=lambda g: (-g.detections, g.first_stamp_ns or 0))
    return replace(
        _subproblem(problem, keep_frame, keep_landmark),
        findings=(*problem.findings, _unanchored_finding(groups, problem)),
        unanchored=tuple(groups),
    )


def _unanchored_finding(groups: list[UnanchoredGroup], problem: Problem) -> Finding:
    frames = sum(g.frames for g in groups)
    listed = "; ".join(
        f"{g.frames} frames ({_group_span(g, problem)}), landmarks"
        f" {list(g.landmarks)}, {g.detections} detections"
        for g in groups[:_LISTED_GROUPS]
    )
    more = f"; and {len(groups) - _LISTED_GROUPS} more" if len(groups) > _LISTED_GROUPS else ""
    ids = sorted({lid for g in groups for lid in g.landmarks})
    return warning(
        UNANCHORED_GROUPS,
        f"{len(groups)} groups of frames and landmarks ({frames} of {problem.n_frames} frames,"
        f" {len(ids)} of {problem.n_landmarks} landmarks) share no detection or odometry with a"
        " landmark of known position: no landmark of known position anchors them in the map"
        f" frame, so they are left out (no pose, no landmark estimate): {listed}{more}. To"
        " place them, give one of their landmarks a position in the map (--map), or record"
        " odometry across the gaps (--odom-topic)",
        groups=len(groups),
        frames=frames,
        landmarks=ids,
        stamps_ns=[[g.first_stamp_ns, g.last_stamp_ns] for g in groups[:_LISTED_GROUPS]],
    )


def _group_span(group: UnanchoredGroup, problem: Problem) -> str:
    """When a group's frames were, as a message says it; "no frames" for landmarks alone."""
    if group.first_stamp_ns is None or group.last_stamp_ns is None:
        return "no frames"
    return "at " + format_span(group.first_stamp_ns, group.last_stamp_ns, problem.session_start_ns)


def _subproblem(
    problem: Problem, keep_frame: npt.NDArray[np.bool_], keep_landmark: npt.NDArray[np.bool_]
) -> Problem:
    """``problem`` restricted to the kept frames and landmarks, and the detections between them.

    Odometry edges are kept where both their frames are; they were between frames of one group.
    """
    new_frame = np.cumsum(keep_frame) - 1
    new_landmark = np.cumsum(keep_landmark) - 1
    dets = np.flatnonzero(keep_frame[problem.det_frame] & keep_landmark[problem.det_landmark])
    edges = tuple(
        e._replace(i=int(new_frame[e.i]), j=int(new_frame[e.j]))
        for e in problem.odometry
        if keep_frame[e.i] and keep_frame[e.j]
    )
    return replace(
        problem,
        frame_stamps_ns=problem.frame_stamps_ns[keep_frame],
        landmark_ids=tuple(
            lid for lid, k in zip(problem.landmark_ids, keep_landmark, strict=True) if k
        ),
        detections=tuple(problem.detections[d] for d in dets.tolist()),
        det_frame=new_frame[problem.det_frame[dets]].astype(np.int64),
        det_landmark=new_landmark[problem.det_landmark[dets]].astype(np.int64),
        odometry=edges,
        T_odom_base=None if problem.T_odom_base is None else problem.T_odom_base[keep_frame],
    )
