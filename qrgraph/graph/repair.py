"""Landmarks and frames the solve left in a wrong pose, placed again before views are dropped.

Levenberg-Marquardt cannot leave a landmark locked in the mirrored planar (IPPE) pose of its
views, nor a frame initialized before most of the landmarks it sees (its corners then land
behind the camera or tens of pixels off): the outlier test would drop those views, the good
ones, and keep the wrong pose: whole tags end tens of degrees off, and frames metres off
with their good views dropped (TagSLAM's test_14 and test_10, ``docs/accuracy.md``).

:func:`repair` instead re-initializes each landmark with views the solution cannot explain
from every planar pose of its views, and keeps whichever explains more of its views from
frames that other landmarks hold; then each frame with such views, from the planar poses of
all its views, the same way. The caller solves again from there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import landmark_corners, project_points
from qrgraph.graph.growth import CHI2_CAP, NEIGHBOUR_NS, GrowthState
from qrgraph.graph.ippe import invert_many, pose_distance

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Mask = npt.NDArray[np.bool_]


def _view_errors(st: GrowthState, dets: I64, T_map_cam: F64, T_map_L: F64) -> tuple[F64, F64]:
    """RMS (px) and capped chi2 of views ``dets`` (V,) at camera and landmark poses (C, V, 4, 4).

    The RMS is in image pixels, through each camera's distortion (the outlier test's
    metric: undistorted errors grow towards a fisheye's rim); the chi2 is of the undistorted
    normalized corners, as initialization scores them.
    """
    sizes = st.sizes[st.p.det_landmark[dets]]
    corners = landmark_corners(1.0)[None] * sizes[:, None, None]  # (V, 4, 3)
    T_cam_L = invert_many(T_map_cam) @ T_map_L  # (C, V, 4, 4)
    p_cam = np.einsum("cvab,vkb->cvka", T_cam_L[..., :3, :3], corners) + T_cam_L[..., None, :3, 3]
    z = p_cam[..., 2]
    ahead = z > 1e-6
    xy = p_cam[..., :2] / np.where(ahead, z, 1e-6)[..., None]
    e2 = np.sum((xy - st.xy[dets][None]) ** 2, axis=-1) * (st.f_px[dets] ** 2)[None, :, None]
    w = np.where(ahead, np.minimum(e2 / (st.sigma[dets] ** 2)[None, :, None], CHI2_CAP), np.inf)
    uv_e2 = np.empty_like(e2)
    names = np.array([st.p.detections[int(d)].camera for d in dets], dtype=object)
    measured = np.stack([st.p.detections[int(d)].corners_px for d in dets])  # (V, 4, 2)
    for name in sorted(set(names.tolist())):
        sel = names == name
        cal = st.p.cameras[name].calibration
        p = np.where(ahead[:, sel, :, None], p_cam[:, sel], [0.0, 0.0, 1.0])
        uv = project_points(p.reshape(-1, 3), cal.K, cal.distortion_model, cal.D)
        uv_e2[:, sel] = np.sum((uv.reshape(*p.shape[:3], 2) - measured[sel][None]) ** 2, axis=-1)
    uv_e2 = np.where(ahead, uv_e2, np.inf)
    rms = np.sqrt(np.mean(uv_e2, axis=-1))  # (C, V)
    return rms, np.asarray(np.sum(np.where(ahead, w, 4 * CHI2_CAP), axis=-1), dtype=np.float64)


def _explained(st: GrowthState, limit_px: F64) -> Mask:
    """Active views (D,) that the current poses reproject within ``limit_px`` (D,)."""
    p = st.p
    dets = np.flatnonzero(st.active).astype(np.int64)
    T_map_cam = (st.T_map_base[p.det_frame[dets]] @ st.T_base_cam_det[dets])[None]
    rms, _ = _view_errors(st, dets, T_map_cam, st.T_map_landmark[p.det_landmark[dets]][None])
    out = np.zeros(len(p.detections), dtype=bool)
    out[dets] = rms[0] <= limit_px[dets]
    return out


def _repair_landmark(
    st: GrowthState, j: int, good: Mask, limit_px: F64, max_sources: int = 16
) -> bool:
    """Landmark j from the planar pose that explains most of its views held by other views."""
    p = st.p
    views = np.array(st.lm_dets[j], dtype=np.int64)
    views = views[st.active[views]]
    if views.size == 0:
        return False
    frames = p.det_frame[views]
    # a view votes when its frame has an explained view of another landmark
    others = np.zeros(p.n_frames, dtype=np.int64)
    np.add.at(others, p.det_frame[good & (p.det_landmark != j)], 1)
    voting = views[others[frames] > 0]
    if voting.size == 0:
        voting = views
    T_map_cam = st.T_map_base[p.det_frame[voting]] @ st.T_base_cam_det[voting]
    sources = np.argsort(-st.ratio[voting], kind="stable")[:max_sources]
    candidates = np.concatenate(
        [
            st.T_map_landmark[j][None],
            (T_map_cam[sources, None] @ st.hyp[voting[sources]]).reshape(-1, 4, 4),
        ]
    )
    candidates = candidates[np.all(np.isfinite(candidates), axis=(1, 2))]
    rms, chi2 = _view_errors(
        st,
        voting,
        np.broadcast_to(T_map_cam, (len(candidates), *T_map_cam.shape)),
        np.broadcast_to(candidates[:, None], (len(candidates), len(voting), 4, 4)),
    )
    count = np.sum(rms <= limit_px[voting][None], axis=1)
    best = int(np.lexsort((chi2.sum(axis=1), -count))[0])
    if count[best] <= count[0]:
        return False
    st.T_map_landmark[j] = candidates[best]
    return True


def _repair_frame(st: GrowthState, i: int, limit_px: F64, trusted: Mask) -> bool:
    """Frame i from the planar pose of its views that explains most of them."""
    p = st.p
    views = np.array(
        [k for k in st.frame_dets[i] if st.active[k] and st.lm_ok(int(p.det_landmark[k]))],
        dtype=np.int64,
    )
    candidates = st.frame_candidates(i)
    if views.size == 0 or len(candidates) < 2:
        return False
    T = np.stack(candidates)  # (C, 4, 4); the current pose first
    T_map_cam = T[:, None] @ st.T_base_cam_det[views][None]
    T_map_L = np.broadcast_to(st.T_map_landmark[p.det_landmark[views]][None], T_map_cam.shape)
    rms, _ = _view_errors(st, views, T_map_cam, T_map_L)
    count = np.sum(rms <= limit_px[views][None], axis=1)
    if int(count.max()) <= int(count[0]):
        return False
    best = np.flatnonzero(count == count.max()).tolist()
    scores = [st.frame_score(i, candidates[n]) for n in best]
    chosen = st.nearest_in_time(i, [candidates[n] for n in best], scores, trusted)
    st.T_map_base[i] = st.refine_frame(i, chosen)
    return True


JUMP_M: Final = 0.5
"""A frame farther than this (and than 4 times its neighbours' own spread) from the median
position of its neighbours jumped out of the trajectory."""


def _jumps(st: GrowthState, window: int = 3) -> list[int]:
    """Frames with views far from the median position of their neighbours in time.

    The neighbours are the ``window`` seen frames on each side within :data:`NEIGHBOUR_NS`;
    such a frame took a mirrored planar pose that fits its views as well.
    """
    seen = np.unique(st.p.det_frame[st.active])
    seen = seen[np.isfinite(st.T_map_base[seen, 0, 0])]
    pos = st.T_map_base[seen, :3, 3]
    stamps = st.p.frame_stamps_ns[seen]
    out = []
    for n, i in enumerate(seen.tolist()):
        around = np.r_[max(0, n - window) : n, n + 1 : min(len(seen), n + window + 1)]
        around = around[np.abs(stamps[around] - stamps[n]) <= NEIGHBOUR_NS]
        if around.size < 2:
            continue
        centre = np.median(pos[around], axis=0)
        spread = float(np.median(np.linalg.norm(pos[around] - centre, axis=1)))
        if float(np.linalg.norm(pos[n] - centre)) > max(JUMP_M, 4.0 * spread):
            out.append(i)
    return out


def _bracketed(st: GrowthState, i: int, trusted: Mask, per_side: int = 3) -> F64 | None:
    """Where frame i's neighbours put it: the median of the trusted placed frames around it.

    Up to ``per_side`` on each side within :data:`NEIGHBOUR_NS`, each moved to frame i's stamp
    along the line through the nearest ones of both sides; None unless both sides have one (a
    frame at the session's ends, or beside a gap, is not judged by its neighbours).
    """
    stamps = st.p.frame_stamps_ns
    sides: list[list[int]] = []
    for step in (-1, 1):
        found: list[int] = []
        n = i + step
        while 0 <= n < st.p.n_frames and abs(int(stamps[n]) - int(stamps[i])) <= NEIGHBOUR_NS:
            if trusted[n] and st.frame_ok(n):
                found.append(n)
                if len(found) == per_side:
                    break
            n += step
        sides.append(found)
    if not sides[0] or not sides[1]:
        return None
    a, b = sides[0][0], sides[1][0]
    velocity = (st.T_map_base[b, :3, 3] - st.T_map_base[a, :3, 3]) / max(
        int(stamps[b]) - int(stamps[a]), 1
    )
    around = [*sides[0], *sides[1]]
    at_i = [st.T_map_base[n, :3, 3] + velocity * (int(stamps[i]) - int(stamps[n])) for n in around]
    return np.asarray(np.median(np.array(at_i), axis=0), dtype=np.float64)


def _repair_jump(st: GrowthState, i: int, trusted: Mask) -> bool:
    """Frame i, among the poses that fit its views as well, at the one its neighbours predict.

    The prediction is the position interpolated between the trusted frames on either side
    (:func:`_bracketed`); a frame is moved only when it lies farther than :data:`JUMP_M` from
    it and another of its equally good poses lies within half of that.
    """
    predicted = _bracketed(st, i, trusted)
    if predicted is None:
        return False
    if float(np.linalg.norm(st.T_map_base[i, :3, 3] - predicted)) <= JUMP_M:
        return False
    candidates = st.frame_candidates(i)
    if len(candidates) < 2:
        return False
    scores = [st.frame_score(i, c) for c in candidates]
    chosen = st.nearest_in_time(i, candidates, scores, trusted)
    if chosen is candidates[0] or pose_distance(chosen, candidates[0]) < 1e-6:
        return False
    if float(np.linalg.norm(chosen[:3, 3] - predicted)) > JUMP_M:
        return False
    st.T_map_base[i] = st.refine_frame(i, chosen)
    return True


def repair(  # noqa: PLR0917 - the solution's arrays, as solve holds them
    problem: Problem,
    T_map_base: F64,
    T_map_landmark: F64,
    size_m: F64,
    active: Mask,
    limit_px: F64,
    rounds: int = 2,
) -> tuple[F64, F64, list[int], list[int], list[int]]:
    """Poses of the solution with its wrongly placed landmarks and frames placed again.

    ``active`` (D,) are the views in the graph and ``limit_px`` (D,) the reprojection RMS
    beyond which a view is not explained (the outlier test's). Landmarks with a full pose
    prior are left where they are. Returns ``T_map_base``, ``T_map_landmark``, the
    landmarks and frames that moved for views they did not explain, and the frames that
    moved back to their neighbours (:func:`_jumps`).
    """
    st = GrowthState(problem, size_m.copy())
    st.active = active.copy()
    st.T_map_base = T_map_base.copy()
    st.T_map_landmark = T_map_landmark.copy()
    held = {
        j
        for j, lid in enumerate(problem.landmark_ids)
        if (prior := problem.priors.get(lid)) is not None and prior.T_map_landmark is not None
    }
    landmarks: set[int] = set()
    frames: set[int] = set()
    for _ in range(rounds):
        good = _explained(st, limit_px)
        bad = st.active & ~good
        moved = False
        for j in sorted(set(problem.det_landmark[bad].tolist()) - held):
            if _repair_landmark(st, j, good, limit_px):
                landmarks.add(j)
                moved = True
        good = _explained(st, limit_px)
        bad = st.active & ~good
        trusted = np.ones(problem.n_frames, dtype=bool)
        trusted[problem.det_frame[bad]] = False
        for i in sorted(set(problem.det_frame[bad].tolist())):
            if _repair_frame(st, i, limit_px, trusted):
                frames.add(i)
                moved = True
        if not moved:
            break
    jumps = _jumps(st)
    trusted = np.ones(problem.n_frames, dtype=bool)
    trusted[jumps] = False
    jumped = [i for i in jumps if _repair_jump(st, i, trusted)]
    return st.T_map_base, st.T_map_landmark, sorted(landmarks), sorted(frames), jumped
