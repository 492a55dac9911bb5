"""Initial values: IPPE_SQUARE hypotheses, ambiguity resolution, growth over co-visibility.

Each detection gives two pose hypotheses of the landmark in the camera
(``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE_SQUARE``); both are kept. Frames and landmarks
are then initialized alternately, best-constrained first, starting from the landmarks whose
pose is known (or one anchor landmark): a frame takes the candidate pose that best explains
all its detections of initialized landmarks plus the odometry to initialized neighbours, and
a landmark the candidate that best explains all its views from initialized frames. The
planar flip of a single view is thereby decided by the other views, never by chance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError
from qrgraph.geometry import make_T
from qrgraph.graph.growth import GrowthState, grow, init_chunks, is_ambiguous, sweep
from qrgraph.graph.motion import fill_uninitialized
from qrgraph.types import Finding, info, warning

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


FALLBACK_SIZE_M = 0.2

MAX_SEEDS_ADJUSTED = 2
"""Growth from at most this many known (or anchor) landmarks bundle-adjusts after each wave."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Initial:
    """Initial values and what initialization decided.

    ``T_map_base`` (F, 4, 4) and ``T_map_landmark`` (M, 4, 4) are NaN where not initialized;
    ``size_m`` (M,) holds known sizes and initial guesses of unknown ones. ``rejected`` lists
    detection indices dropped as gross outliers, with ``reasons``. ``anchor`` names the
    landmark that fixes the frame when no landmark pose was known.
    """

    T_map_base: F64
    T_map_landmark: F64
    size_m: F64
    rejected: tuple[int, ...] = ()
    reasons: tuple[str, ...] = ()
    anchor: str | None = None
    ambiguous: int = 0
    findings: tuple[Finding, ...] = field(default_factory=tuple)


def datum(problem: Problem) -> tuple[int, tuple[int, ...]] | None:
    """The frame whose base position holds the map axes that no landmark states, and those.

    When landmarks state positions, but none states some axis (0 x, 1 y, 2 z), as with the
    founding paper's payloads (no height), nothing else fixes the map along it: the base at
    the first frame that sees a code is held at 0 along those axes. None when every axis is
    stated, or none is (a local frame, anchored on a landmark).
    """
    stated = np.zeros(3, dtype=bool)
    for prior in problem.priors.values():
        if prior.T_map_landmark is not None:
            return None
        if prior.position_m is not None and prior.position_sigmas_m is not None:
            stated |= np.isfinite(prior.position_sigmas_m)
    if stated.all() or not stated.any() or not len(problem.det_frame):
        return None
    return int(np.min(problem.det_frame)), tuple(int(a) for a in np.flatnonzero(~stated))


def initial_sizes(problem: Problem) -> tuple[F64, list[Finding]]:
    """Known sizes, and guesses for unknown ones (map default, else median known, else 0.2 m)."""
    notes: list[Finding] = []
    known = [problem.size_known(j) for j in range(problem.n_landmarks)]
    known_values = [s for s in known if s is not None]
    if problem.default_size_m is not None:
        guess = problem.default_size_m
    elif known_values:
        guess = float(np.median(known_values))
    else:
        guess = FALLBACK_SIZE_M
        notes.append(
            warning(
                "no_size_known",
                f"no landmark size is known; unknown sizes start from {guess} m",
                guess_m=guess,
            )
        )
    return np.array([guess if s is None else s for s in known], dtype=np.float64), notes


def _known_pose(problem: Problem, j: int) -> F64 | None:
    prior = problem.priors.get(problem.landmark_ids[j])
    if prior is None:
        return None
    if prior.T_map_landmark is not None:
        return prior.T_map_landmark
    sig = prior.position_sigmas_m
    if (
        prior.position_m is not None
        and sig is not None
        and bool(np.all(np.isfinite(sig)))
        and prior.R_map_landmark is not None
    ):
        return make_T(prior.R_map_landmark, prior.position_m)
    return None


def non_square_views(problem: Problem, ippe_outlier_px: float = 8.0) -> tuple[int, ...]:
    """The detections that :func:`initialize` rejects: corners not the image of a square."""
    sizes, _ = initial_sizes(problem)
    return tuple(_reject_non_squares(GrowthState(problem, sizes), ippe_outlier_px)[0])


def _reject_non_squares(st: GrowthState, ippe_outlier_px: float) -> tuple[list[int], list[str]]:
    """Deactivate detections whose corners are not the image of a square."""
    rejected: list[int] = []
    reasons: list[str] = []
    for k, det in enumerate(st.p.detections):
        allowance = ippe_outlier_px + 3.0 * det.sigma_px
        if not np.isfinite(st.hyp_err_px[k, 0]) or st.hyp_err_px[k, 0] > allowance:
            st.active[k] = False
            rejected.append(k)
            reasons.append(
                f"detection of {det.landmark_id!r} by {det.camera!r} at"
                f" {st.p.when(det.stamp_ns)}: corners"
                f" are not the image of a square (IPPE RMS {st.hyp_err_px[k, 0]:.1f} px >"
                f" {allowance:.1f} px)"
            )
    return rejected, reasons


def _seed_landmarks(st: GrowthState) -> tuple[set[int], str | None]:
    """Set the landmarks whose pose is known (or one anchor); return them and the anchor.

    Every landmark with a known pose (map, or payload position and yaw) seeds the growth
    together, so that each frame takes the pose most of its views agree on: one moved label
    is outvoted instead of placing everything from its wrong pose. With none, the most seen
    landmark becomes the anchor of a local frame (identity pose).
    """
    problem = st.p
    seeds = [j for j in range(problem.n_landmarks) if _known_pose(problem, j) is not None]
    anchor: str | None = None
    if not seeds:
        counts = [sum(st.active[k] for k in st.lm_dets[j]) for j in range(problem.n_landmarks)]
        seeds = [int(np.argmax(counts))]
        anchor = problem.landmark_ids[seeds[0]]
    for j in seeds:
        pose = _known_pose(problem, j)
        st.T_map_landmark[j] = np.eye(4) if pose is None else pose
    return set(seeds), anchor


def initialize(
    problem: Problem,
    *,
    ippe_outlier_px: float = 8.0,
    sweeps: int = 0,
    chunk_frames: int = 100,
) -> Initial:
    """Initial values for every frame and landmark reachable from a known or anchor landmark.

    A detection whose best IPPE hypothesis leaves more than ``ippe_outlier_px`` RMS (beyond
    its ``sigma_px``-scaled allowance), i.e. whose corners are not the image of a square, is
    rejected. With odometry, frames are aligned chunk by chunk (:func:`init_chunks`); the
    rest grows over the co-visibility graph (:func:`grow`). ``sweeps`` optional
    resection-intersection passes refine the result. With the motion prior, frames still
    left out are placed in time between their neighbours (:func:`fill_uninitialized`).
    """
    sizes, notes = initial_sizes(problem)
    st = GrowthState(problem, sizes)
    rejected, reasons = _reject_non_squares(st, ippe_outlier_px)
    seeds, anchor = _seed_landmarks(st)
    if problem.T_odom_base is not None:
        init_chunks(st, chunk_frames)
    # Grown from one or two landmarks, each wave is placed from the last and its errors
    # compound: a bundle adjustment after each wave holds them (see :func:`grow`).
    grow(st, seeds if len(seeds) <= MAX_SEEDS_ADJUSTED else None)
    for _ in range(sweeps):
        sweep(st, seeds)
    if anchor is not None:
        anchor = _align_to_priors(st, anchor, notes)
        if anchor is None and _reseed_at_positions(st):
            if problem.T_odom_base is not None:
                init_chunks(st, chunk_frames)
            grow(st)
    ambiguous = int(np.count_nonzero(st.active & is_ambiguous(st.hyp_err_px)))
    return Initial(
        T_map_base=fill_uninitialized(problem, st.T_map_base),
        T_map_landmark=st.T_map_landmark,
        size_m=st.sizes,
        rejected=tuple(rejected),
        reasons=tuple(reasons),
        anchor=anchor,
        ambiguous=ambiguous,
        findings=tuple(notes),
    )


def _align_to_priors(st: GrowthState, anchor: str, notes: list[Finding]) -> str | None:
    """Move a solution grown from ``anchor`` (identity pose) into the frame of the priors.

    Without a landmark of known pose the growth starts in a local frame, but the map may
    still state positions (some axes) and orientations, as the founding paper's payloads do
    (x, y and a wall part, no height). The local frame is turned by :func:`_stated_rotation`
    and each map axis shifted by the mean offset of the positions that state it; along an
    axis no position states, the :func:`datum` frame is put at 0. Returns the anchor, kept
    when no position is stated (a local frame, turned to the stated orientations).
    """
    problem = st.p
    rotations, local, mapped, stated = [], [], [], []
    for j, lid in enumerate(problem.landmark_ids):
        prior = problem.priors.get(lid)
        if prior is None or not st.lm_ok(j):
            continue
        if prior.R_map_landmark is not None:
            rotations.append(prior.R_map_landmark @ st.T_map_landmark[j][:3, :3].T)
        if prior.position_m is not None and prior.position_sigmas_m is not None:
            local.append(st.T_map_landmark[j][:3, 3])
            mapped.append(prior.position_m)
            stated.append(np.isfinite(prior.position_sigmas_m))
    R = _stated_rotation(rotations, np.array(local), np.array(mapped), np.array(stated))
    if R is None:
        return anchor
    mask = np.array(stated, dtype=bool).reshape(-1, 3)
    offsets = np.array(mapped).reshape(-1, 3) - np.array(local).reshape(-1, 3) @ R.T
    t = np.array([np.mean(offsets[mask[:, a], a]) if mask[:, a].any() else 0.0 for a in range(3)])
    T = make_T(R, t)
    posed = np.isfinite(st.T_map_base[:, 0, 0])
    st.T_map_base[posed] = T @ st.T_map_base[posed]
    placed = np.isfinite(st.T_map_landmark[:, 0, 0])
    st.T_map_landmark[placed] = T @ st.T_map_landmark[placed]
    if not local:
        notes.append(
            info(
                "local_frame_turned",
                "no landmark position is known, but orientations are: the local frame is"
                " turned to the stated orientations",
            )
        )
        return anchor
    held = datum(problem)
    if held is not None and st.frame_ok(held[0]):
        frame, axes = held[0], list(held[1])
        shift = st.T_map_base[frame, :3, 3][axes].copy()
        st.T_map_base[:, :3, 3][:, axes] -= shift
        st.T_map_landmark[:, :3, 3][:, axes] -= shift
    return None


def _stated_rotation(rotations: list[F64], local: F64, mapped: F64, stated: F64) -> F64 | None:
    """``R_map_local`` from the stated orientations, else from stated positions; None if none.

    The chordal mean of ``R_map · R_local^T`` over the stated orientations; without any, the
    Kabsch fit of three or more full positions (``local`` against ``mapped``, (N, 3)) that do
    not lie on one line. Raises :class:`GraphError` when positions are stated but fix no
    rotation.
    """
    full = np.flatnonzero(stated.reshape(-1, 3).all(axis=1)) if len(stated) else np.zeros(0, int)
    if rotations:
        M = np.sum(rotations, axis=0)
    elif full.size >= 3 and _spread_m(local[full]) > 0.02:
        a, b = local[full], mapped[full]
        M = (b - b.mean(axis=0)).T @ (a - a.mean(axis=0))
    elif len(local):
        msg = (
            "the landmark positions known do not fix the map's orientation: no landmark states"
            f" its orientation and {full.size} {'states' if full.size == 1 else 'state'} a full"
            " position (x, y and z), fewer than three off one line; add an orientation (map"
            " orientation_xyzw, payload yaw or part) for one landmark, or the positions of"
            " three landmarks"
        )
        raise GraphError(msg)
    else:
        return None
    U, _, Vt = np.linalg.svd(M)
    R: F64 = U @ np.diag([1.0, 1.0, float(np.linalg.det(U @ Vt))]) @ Vt
    return R


def _reseed_at_positions(st: GrowthState) -> bool:
    """Keep only the landmarks whose full position is stated, moved there; clear the rest.

    Grown from one anchor, the local frame drifts with the distance from it (no odometry:
    0.8 m median on the synthetic ring); grown again from every stated position, it does not.
    Returns whether any landmark was kept (the caller grows again).
    """
    problem = st.p
    keep = np.zeros(problem.n_landmarks, dtype=bool)
    for j, lid in enumerate(problem.landmark_ids):
        prior = problem.priors.get(lid)
        sig = None if prior is None else prior.position_sigmas_m
        if st.lm_ok(j) and prior is not None and prior.position_m is not None and sig is not None:
            keep[j] = bool(np.all(np.isfinite(sig)))
            if keep[j]:
                st.T_map_landmark[j][:3, 3] = prior.position_m
    if keep.any():
        st.T_map_landmark[~keep] = np.nan
        st.T_map_base[:] = np.nan
    return bool(keep.any())


def _spread_m(points: F64) -> float:
    """RMS distance (m) of ``points`` (N, 3) from the line through them that fits best."""
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(np.sqrt(np.sum(s[1:] ** 2) / len(points)))


def require_initialized(problem: Problem, initial: Initial) -> None:
    """Raise GraphError naming frames and landmarks that initialization could not reach."""
    frames = np.flatnonzero(~np.isfinite(initial.T_map_base[:, 0, 0]))
    lms = [
        problem.landmark_ids[j]
        for j in np.flatnonzero(~np.isfinite(initial.T_map_landmark[:, 0, 0]))
    ]
    if frames.size or lms:
        msg = (
            f"{frames.size} frames (the first at"
            f" {problem.when_frames(int(frames[0])) if frames.size else '-'}) and landmarks"
            f" {lms} are not connected to the known landmarks by detections or odometry"
        )
        raise GraphError(msg)
