"""Diagnosis before solving: connectivity, scale and gauge (numpy only).

Raises :class:`~qrgraph.errors.GraphError` saying exactly what to add when the problem
cannot be solved, and returns findings (warnings) for weak but solvable parts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError
from qrgraph.graph.motion import motion_pairs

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
    warnings: tuple[str, ...]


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


def diagnose(problem: Problem, rejected: tuple[int, ...] = ()) -> Diagnosis:
    """Check that ``problem`` (minus ``rejected`` detections) can be solved, before solving."""
    n_f, n_l = problem.n_frames, problem.n_landmarks
    uf = _UnionFind(n_f + n_l)
    active = np.ones(len(problem.detections), dtype=bool)
    active[list(rejected)] = False
    for d in np.flatnonzero(active):
        uf.union(int(problem.det_frame[d]), n_f + int(problem.det_landmark[d]))
    for edge in problem.odometry:
        uf.union(edge.i, edge.j)
    for i in motion_pairs(problem).tolist():
        uf.union(i, i + 1)
    warnings: list[str] = []
    roots: dict[int, list[int]] = {}
    for node in range(n_f + n_l):
        roots.setdefault(uf.find(node), []).append(node)
    positioned = {
        j
        for j, lid in enumerate(problem.landmark_ids)
        if (prior := problem.priors.get(lid)) is not None and prior.has_position
    }
    comps = sorted(roots.values(), key=len, reverse=True)
    absolute = [c for c in comps if any(n - n_f in positioned for n in c if n >= n_f)]
    anchor_needed = not absolute
    floating = [c for c in comps if c not in absolute] if absolute else comps[1:]
    if floating:
        c = floating[0]
        frames = [n for n in c if n < n_f]
        lms = [problem.landmark_ids[n - n_f] for n in c if n >= n_f]
        first = int(problem.frame_stamps_ns[frames[0]]) if frames else None
        msg = (
            f"the session is disconnected: {len(comps)} groups of frames and landmarks share no"
            f" detection or odometry; a group of {len(frames)} frames (first stamp {first}) and"
            f" landmarks {lms} has no known landmark position. Add odometry across the gap, a"
            f" detection linking it to the rest, or a map entry with the position of one of"
            f" {lms}"
        )
        raise GraphError(msg)
    frames_of: list[set[int]] = [set() for _ in range(n_l)]
    for d in np.flatnonzero(active):
        frames_of[int(problem.det_landmark[d])].add(int(problem.det_frame[d]))
    seen_once = tuple(lid for j, lid in enumerate(problem.landmark_ids) if len(frames_of[j]) == 1)
    warnings.extend(
        f"landmark {lid!r} is seen from one frame only; its pose rests on that single view"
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
        warnings=tuple(warnings),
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
            f" them (first stamp {int(problem.frame_stamps_ns[min(frames)])}): no frame sees"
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
SPLIT_WARNING: Final = "is seen in two places"
"""What the warning of :func:`split_landmarks` says of such a landmark."""


def split_landmarks(problem: Problem) -> list[str]:
    """Warnings for landmarks whose views the odometry puts in two places: one id, two labels.

    Each view is placed in the odometry frame by its code's centre, from the corners through
    the pinhole model (distortion ignored: what matters is metres, not millimetres) at the
    range its size gives. A landmark's views split in two groups (the two views farthest
    apart seed them) whose centres lie more than :data:`SPLIT_MIN_M` plus
    :data:`SPLIT_DRIFT` times the distance driven between the groups apart, and farther
    than five times either group's spread, were seen in two places. Its two labels then pull
    the solution apart, as two printings of one id do.
    """
    if problem.T_odom_base is None or not problem.detections:
        return []
    steps = np.linalg.norm(np.diff(problem.T_odom_base[:, :3, 3], axis=0), axis=1)
    driven = np.concatenate([[0.0], np.cumsum(np.nan_to_num(steps))])
    centres = _view_centres_odom(problem)
    placed = np.flatnonzero(np.isfinite(centres[:, 0]))
    placed = placed[np.argsort(problem.det_landmark[placed], kind="stable")]
    starts = np.searchsorted(problem.det_landmark[placed], np.arange(problem.n_landmarks + 1))
    warnings = []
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
        if apart <= max(SPLIT_MIN_M + SPLIT_DRIFT * between, 5.0 * spread):
            continue
        stamps = problem.frame_stamps_ns
        warnings.append(
            f"landmark {lid!r} {SPLIT_WARNING} {apart:.1f} m apart by the odometry:"
            f" {near_a.sum()} views (stamps {int(stamps[frames_a.min()])} to"
            f" {int(stamps[frames_a.max()])}) and {(~near_a).sum()} views (stamps"
            f" {int(stamps[frames_b.min()])} to {int(stamps[frames_b.max()])}), with"
            f" {between:.1f} m driven between them: two labels printed with one id? Give one"
            f" of them another id, or list {lid!r} in the map's ignore_ids"
        )
    return warnings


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
        K = cam.calibration.K
        corners = np.stack([problem.detections[k].corners_px for k in ks])  # (n, 4, 2)
        xy = (corners - K[:2, 2]) / np.diag(K)[:2]
        edge = np.mean(np.linalg.norm(xy - np.roll(xy, 1, axis=1), axis=2), axis=1)
        scale = sizes[problem.det_landmark[ks]] / np.maximum(edge, 1e-9)
        p_cam = np.concatenate([xy.mean(axis=1), np.ones((len(ks), 1))], axis=1) * scale[:, None]
        T = problem.T_odom_base[problem.det_frame[ks]] @ cam.T_base_cam
        out[ks] = np.einsum("nab,nb->na", T[:, :3, :3], p_cam) + T[:, :3, 3]
    return out
