"""Growing initial values over co-visibility, best-constrained first.

Frames and landmarks are initialized alternately, starting from the landmarks whose pose is
known (or one anchor landmark): a frame takes the candidate pose that best explains all its
detections of initialized landmarks plus the odometry to initialized neighbours, and a
landmark the candidate that best explains all its views from initialized frames. The planar
flip of a single view is thereby decided by the other views, never by chance.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final

import cv2
import numpy as np
import numpy.typing as npt

from qrgraph.geometry import invert_T, landmark_corners, make_T
from qrgraph.graph.bundle import bundle_adjust
from qrgraph.graph.camera import normalized_points
from qrgraph.graph.ippe import fit_square, invert_many, ippe_square, pose_distance, triangulate

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


CHI2_CAP = 100.0  # a corner's squared whitened error is capped here when scoring candidates


TIE_CHI2: Final = 4.0
"""Candidate poses of a frame whose capped chi2 is within this of the best fit its views
as well (the two planar poses of a far or head-on code differ by less than the noise)."""


NEIGHBOUR_FRAMES: Final = 50
"""How many frames either side are searched for a placed neighbour to break such a tie."""


NEIGHBOUR_NS: Final = 1_000_000_000
"""And how close in time (ns) that neighbour must be."""


def normalized_corners(problem: Problem) -> tuple[F64, F64]:
    """Undistorted normalized corners (D, 4, 2) of every detection, and its camera's f (D,) px."""
    d = len(problem.detections)
    xy, f_px = np.empty((d, 4, 2)), np.empty(d)
    by_camera: dict[str, list[int]] = {}
    for k, det in enumerate(problem.detections):
        by_camera.setdefault(det.camera, []).append(k)
    for name, ks in by_camera.items():
        cal = problem.cameras[name].calibration
        uv = np.concatenate([problem.detections[k].corners_px for k in ks])
        xy[ks] = normalized_points(cal, uv).reshape(-1, 4, 2)
        f_px[ks] = 0.5 * (cal.fx + cal.fy)
    return xy, f_px


def is_ambiguous(hyp_err_px: F64) -> npt.NDArray[np.bool_]:
    """Views whose second IPPE pose fits about as well as the first (flip-prone)."""
    return hyp_err_px[:, 1] < 2.0 * hyp_err_px[:, 0] + 0.5


def frames_seen_only_ambiguously(problem: Problem, size_m: F64) -> npt.NDArray[np.int64]:
    """Frames whose every view is flip-prone (:func:`is_ambiguous`: far or head-on codes).

    Their own views leave the orientation, and through the lever arm the position, weakly
    determined: the odometry and the other frames hold them. ``size_m`` (M,) are the sizes
    of the landmarks.
    """
    xy, f_px = normalized_corners(problem)
    _, err = ippe_square(xy, size_m[problem.det_landmark])
    weak = is_ambiguous(err * f_px[:, None])
    seen = np.zeros(problem.n_frames, dtype=bool)
    strong = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    strong[problem.det_frame[~weak]] = True
    return np.flatnonzero(seen & ~strong).astype(np.int64)


class GrowthState:
    """The views, hypotheses and poses placed so far of a problem being initialized."""

    def __init__(self, problem: Problem, sizes: F64) -> None:
        self.p = problem
        self.sizes = sizes
        d = len(problem.detections)
        self.sigma = np.array([det.sigma_px for det in problem.detections])
        self.T_base_cam = {n: c.T_base_cam for n, c in problem.cameras.items()}
        self.T_cam_base = {n: invert_T(c.T_base_cam) for n, c in problem.cameras.items()}
        self.xy, self.f_px = normalized_corners(problem)
        self.hyp, err = ippe_square(self.xy, sizes[problem.det_landmark])
        self.hyp_err_px = err * self.f_px[:, None]
        # How unambiguous each view is: the worse IPPE hypothesis' error over the better one's.
        self.ratio = self.hyp_err_px[:, 1] / np.maximum(self.hyp_err_px[:, 0], 1e-9)
        self.T_base_cam_det = np.array(
            [self.T_base_cam[det.camera] for det in problem.detections], dtype=np.float64
        ).reshape(d, 4, 4)
        self.frame_dets: list[list[int]] = [[] for _ in range(problem.n_frames)]
        self.lm_dets: list[list[int]] = [[] for _ in range(problem.n_landmarks)]
        self.active = np.ones(d, dtype=bool)
        for k in range(d):
            self.frame_dets[int(problem.det_frame[k])].append(k)
            self.lm_dets[int(problem.det_landmark[k])].append(k)
        self.T_map_base = np.full((problem.n_frames, 4, 4), np.nan)
        self.T_map_landmark = np.full((problem.n_landmarks, 4, 4), np.nan)
        self.odom_next: dict[int, tuple[int, F64, F64]] = {}
        self.odom_prev: dict[int, tuple[int, F64, F64]] = {}
        T_back_all = (
            invert_many(np.stack([edge.T_bi_bj for edge in problem.odometry]))
            if problem.odometry
            else np.empty((0, 4, 4))
        )
        for edge, T_back in zip(problem.odometry, T_back_all, strict=True):
            self.odom_next[edge.i] = (edge.j, edge.T_bi_bj, edge.sigmas)
            self.odom_prev[edge.j] = (edge.i, T_back, edge.sigmas)

    def frame_ok(self, i: int) -> bool:
        """Whether frame ``i`` is placed."""
        return bool(np.isfinite(self.T_map_base[i, 0, 0]))

    def lm_ok(self, j: int) -> bool:
        """Whether landmark ``j`` is placed."""
        return bool(np.isfinite(self.T_map_landmark[j, 0, 0]))

    def chi2(self, k: int, T_map_cam: F64, T_map_L: F64) -> float:
        """Capped squared whitened reprojection error of detection k."""
        T_cam_L = invert_T(T_map_cam) @ T_map_L
        c = landmark_corners(float(self.sizes[self.p.det_landmark[k]]))
        p_cam = c @ T_cam_L[:3, :3].T + T_cam_L[:3, 3]
        if np.any(p_cam[:, 2] <= 1e-6):
            return 4 * CHI2_CAP
        e = (p_cam[:, :2] / p_cam[:, 2:3] - self.xy[k]) * self.f_px[k] / self.sigma[k]
        return float(np.sum(np.minimum(np.sum(e * e, axis=1), CHI2_CAP)))

    def frame_score(self, i: int, T_map_base: F64) -> float:
        """How badly ``T_map_base`` explains frame ``i``'s views and odometry (capped chi2)."""
        score = 0.0
        for k in self.frame_dets[i]:
            j = int(self.p.det_landmark[k])
            if self.active[k] and self.lm_ok(j):
                cam = self.p.detections[k].camera
                score += self.chi2(k, T_map_base @ self.T_base_cam[cam], self.T_map_landmark[j])
        for link in (self.odom_next.get(i), self.odom_prev.get(i)):
            if link is None or not self.frame_ok(link[0]):
                continue
            n, T_bi_bn, sig = link
            T_pred_n = T_map_base @ T_bi_bn
            T_err = invert_T(T_pred_n) @ self.T_map_base[n]
            angle = math.acos(min(1.0, max(-1.0, (np.trace(T_err[:3, :3]) - 1) / 2)))
            dist = float(np.linalg.norm(T_err[:3, 3]))
            score += min((angle / sig[0]) ** 2 + (dist / sig[3]) ** 2, 4 * CHI2_CAP)
        return score

    def init_frame(self, i: int) -> bool:
        """Place frame ``i`` at the candidate that explains it best; whether it was placed."""
        candidates: list[F64] = []
        for k in self.frame_dets[i]:
            j = int(self.p.det_landmark[k])
            if not (self.active[k] and self.lm_ok(j)):
                continue
            cam = self.p.detections[k].camera
            for h in range(2):
                T_map_cam = self.T_map_landmark[j] @ invert_T(self.hyp[k, h])
                candidates.append(T_map_cam @ self.T_cam_base[cam])
        for link in (self.odom_next.get(i), self.odom_prev.get(i)):
            if link is not None and self.frame_ok(link[0]):
                n, T_bi_bn, _ = link
                predicted = self.T_map_base[n] @ invert_T(T_bi_bn)
                candidates.append(predicted)
                candidates.extend(self._hybrid(i, predicted))
        candidates = [c for c in candidates if np.all(np.isfinite(c))]
        if not candidates:
            return False
        scores = [self.frame_score(i, c) for c in candidates]
        best = candidates[int(np.argmin(scores))]
        self.T_map_base[i] = self.refine_frame(i, best)
        return True

    def frame_candidates(self, i: int) -> list[F64]:
        """Frame i's current pose and both planar poses of each view of a placed landmark."""
        out = [self.T_map_base[i]] if self.frame_ok(i) else []
        for k in self.frame_dets[i]:
            j = int(self.p.det_landmark[k])
            if self.active[k] and self.lm_ok(j):
                cam = self.p.detections[k].camera
                out.extend(
                    self.T_map_landmark[j] @ invert_T(self.hyp[k, h]) @ self.T_cam_base[cam]
                    for h in range(2)
                )
        return [c for c in out if np.all(np.isfinite(c))]

    def nearest_in_time(
        self, i: int, candidates: list[F64], scores: list[float], trusted: npt.NDArray[np.bool_]
    ) -> F64:
        """The best-scoring candidate pose of frame i; among ties, the nearest to a neighbour.

        Candidates that fit within :data:`TIE_CHI2` of the best are equally good for the views
        (a far or head-on code's two planar poses): the one closest to the ``trusted`` frame
        nearest in time wins, instead of whichever fits the corner noise better.
        """
        best = int(np.argmin(scores))
        tied = [n for n, s in enumerate(scores) if s <= scores[best] + TIE_CHI2]
        neighbour = self.neighbour_pose(i, trusted) if len(tied) > 1 else None
        if neighbour is None:
            return candidates[best]
        return candidates[min(tied, key=lambda n: pose_distance(candidates[n], neighbour))]

    def neighbour_pose(
        self, i: int, trusted: npt.NDArray[np.bool_], max_frames: int = NEIGHBOUR_FRAMES
    ) -> F64 | None:
        """The pose of the ``trusted`` placed frame nearest in time to frame i, if any near."""
        stamps = self.p.frame_stamps_ns
        found: list[int] = []
        for step in range(1, max_frames + 1):
            found = [n for n in (i - step, i + step) if 0 <= n < self.p.n_frames]
            found = [
                n
                for n in found
                if trusted[n]
                and self.frame_ok(n)
                and abs(int(stamps[n]) - int(stamps[i])) <= NEIGHBOUR_NS
            ]
            if found:
                break
        if not found:
            return None
        n = min(found, key=lambda n: abs(int(stamps[n]) - int(stamps[i])))
        return np.asarray(self.T_map_base[n], dtype=np.float64)

    def _hybrid(self, i: int, predicted: F64) -> list[F64]:
        """Odometry's rotation with the translation that puts each seen landmark in place.

        A single code's IPPE rotation is weak in frontal views while its translation is
        good; odometry's rotation over one step is good.
        """
        out: list[F64] = []
        for k in self.frame_dets[i]:
            j = int(self.p.det_landmark[k])
            if not (self.active[k] and self.lm_ok(j)):
                continue
            cam = self.p.detections[k].camera
            R_map_cam = predicted[:3, :3] @ self.T_base_cam[cam][:3, :3]
            t_cam_L = self.hyp[k, 0, :3, 3]
            t_map_cam = self.T_map_landmark[j][:3, 3] - R_map_cam @ t_cam_L
            out.append(make_T(R_map_cam, t_map_cam) @ self.T_cam_base[cam])
        return out

    def refine_frame(self, i: int, T_map_base: F64, min_dets: int = 2) -> F64:
        """Pose of frame i from all corners of initialized landmarks seen by one camera."""
        by_camera: dict[str, list[int]] = {}
        for k in self.frame_dets[i]:
            if self.active[k] and self.lm_ok(int(self.p.det_landmark[k])):
                by_camera.setdefault(self.p.detections[k].camera, []).append(k)
        if not by_camera:
            return T_map_base
        cam, dets = max(by_camera.items(), key=lambda item: len(item[1]))
        if len(dets) < min_dets:
            return T_map_base
        obj = []
        for k in dets:
            j = int(self.p.det_landmark[k])
            c = landmark_corners(float(self.sizes[j]))
            obj.append(c @ self.T_map_landmark[j][:3, :3].T + self.T_map_landmark[j][:3, 3])
        p_map = np.concatenate(obj)
        xy = np.concatenate([self.xy[k] for k in dets])
        T_cam_map = invert_T(T_map_base @ self.T_base_cam[cam])
        rvec, _ = cv2.Rodrigues(T_cam_map[:3, :3])
        ok, rvec, tvec = cv2.solvePnP(
            p_map,
            xy.reshape(-1, 1, 2),
            np.eye(3),
            None,
            rvec,
            T_cam_map[:3, 3].copy(),
            useExtrinsicGuess=True,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        if not ok:
            return T_map_base
        R, _ = cv2.Rodrigues(rvec)
        refined = invert_T(make_T(R, np.asarray(tvec).ravel())) @ self.T_cam_base[cam]
        if self.frame_score(i, refined) <= self.frame_score(i, T_map_base):
            return refined
        return T_map_base

    def init_landmark(self, j: int, max_views: int = 40, max_sources: int = 8) -> bool:
        """Landmark j from the candidate (2 per view) that best explains its views.

        Candidates come from the ``max_sources`` views least ambiguous between the two IPPE
        hypotheses; all candidates are scored at once on up to ``max_views`` views.
        """
        views = [
            k for k in self.lm_dets[j] if self.active[k] and self.frame_ok(int(self.p.det_frame[k]))
        ]
        if not views:
            return False
        if len(views) > max_views:
            views = [views[n] for n in np.linspace(0, len(views) - 1, max_views).astype(int)]
        T_map_cam = np.stack(
            [
                self.T_map_base[int(self.p.det_frame[k])]
                @ self.T_base_cam[self.p.detections[k].camera]
                for k in views
            ]
        )
        sources = np.argsort(-self.ratio[views])[:max_sources]
        candidates = np.concatenate(
            [T_map_cam[n] @ self.hyp[views[n]] for n in sources]
        )  # (C, 4, 4)
        candidates = candidates[np.all(np.isfinite(candidates), axis=(1, 2))]
        if candidates.shape[0] == 0:
            return False
        T_cam_map = np.stack([invert_T(T) for T in T_map_cam])  # (V, 4, 4)
        corners = landmark_corners(float(self.sizes[j]))
        p_map = (
            np.einsum("cab,kb->cka", candidates[:, :3, :3], corners) + candidates[:, None, :3, 3]
        )
        p_cam = (
            np.einsum("vab,ckb->cvka", T_cam_map[:, :3, :3], p_map)
            + T_cam_map[None, :, None, :3, 3]
        )
        z = p_cam[..., 2]
        xy_pred = p_cam[..., :2] / np.where(z > 1e-6, z, 1e-6)[..., None]
        scale = (self.f_px[views] / self.sigma[views])[None, :, None]
        e2 = np.sum((xy_pred - self.xy[views][None]) ** 2, axis=-1) * scale**2
        e2 = np.where(z > 1e-6, np.minimum(e2, CHI2_CAP), 4 * CHI2_CAP)
        score = e2.sum(axis=(1, 2))
        self.T_map_landmark[j] = candidates[int(np.argmin(score))]
        return True


def _known_views(st: GrowthState, i: int) -> int:
    """Active detections in frame i of initialized landmarks."""
    return sum(1 for k in st.frame_dets[i] if st.active[k] and st.lm_ok(int(st.p.det_landmark[k])))


def _best_ratio(st: GrowthState, i: int) -> float:
    """How unambiguous frame i's best view of an initialized landmark is (IPPE error ratio)."""
    r = [
        st.hyp_err_px[k, 1] / max(st.hyp_err_px[k, 0], 1e-9)
        for k in st.frame_dets[i]
        if st.active[k] and st.lm_ok(int(st.p.det_landmark[k]))
    ]
    return max(r, default=0.0)


def _grow_pass(st: GrowthState) -> bool:
    """Landmarks seen from initialized frames, then frames forwards and backwards in time."""
    p = st.p
    progress = False
    lm_todo = [
        (sum(1 for k in st.lm_dets[j] if st.active[k] and st.frame_ok(int(p.det_frame[k]))), j)
        for j in range(p.n_landmarks)
        if not st.lm_ok(j)
    ]
    for count, j in sorted(lm_todo, reverse=True):
        if count > 0:
            progress |= st.init_landmark(j)
    for order in (range(p.n_frames), range(p.n_frames - 1, -1, -1)):
        for i in order:
            if st.frame_ok(i):
                continue
            linked = any(
                link is not None and st.frame_ok(link[0])
                for link in (st.odom_next.get(i), st.odom_prev.get(i))
            )
            if linked or _known_views(st, i) > 0:
                progress |= st.init_frame(i)
    return progress


def grow(st: GrowthState, fixed: set[int] | None = None) -> None:
    """Initialize from the best-constrained frame outwards, then alternate until stuck.

    The seed frame sees the most initialized landmarks (ties: the least ambiguous view);
    :func:`_grow_pass` then repeats until nothing more can be initialized. With ``fixed``
    (the landmarks that hold), every pass ends with a bundle adjustment of the placed part
    (:func:`bundle_adjust`), so that one wave's errors do not compound in the next.
    """
    while _grow_pass(st):
        if fixed is not None:
            bundle_adjust(st, fixed)
    while True:
        todo = [i for i in range(st.p.n_frames) if not st.frame_ok(i) and _known_views(st, i) > 0]
        if not todo:
            return
        st.init_frame(max(todo, key=lambda i: (_known_views(st, i), _best_ratio(st, i))))
        while _grow_pass(st):
            if fixed is not None:
                bundle_adjust(st, fixed)


def _chunk_candidates(st: GrowthState, dets: I64, T_odom_cam: F64, max_sources: int = 12) -> F64:
    """Candidate ``T_map_odom`` (C, 4, 4) for one chunk.

    One per hypothesis of the least ambiguous views, and a rigid fit of the seen landmarks'
    positions (IPPE's translations are good even where its rotation is not).
    """
    lms = st.p.det_landmark[dets]
    src = np.argsort(-st.ratio[dets], kind="stable")[:max_sources]
    T_map_cam = st.T_map_landmark[lms[src], None] @ invert_many(st.hyp[dets[src]])  # (S, 2)
    out = [(T_map_cam @ invert_many(T_odom_cam[src])[:, None]).reshape(-1, 4, 4)]
    if len(set(lms.tolist())) >= 3:
        p_odom = (T_odom_cam[:, :3, :3] @ st.hyp[dets, 0, :3, 3:4])[..., 0] + T_odom_cam[:, :3, 3]
        p_map = st.T_map_landmark[lms, :3, 3]
        mu_o, mu_m = p_odom.mean(axis=0), p_map.mean(axis=0)
        H = (p_odom - mu_o).T @ (p_map - mu_m)
        U, _, Vt = np.linalg.svd(H)
        D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
        R = Vt.T @ D @ U.T
        out.append(make_T(R, mu_m - R @ mu_o)[None])
    candidates = np.concatenate(out)
    return np.asarray(candidates[np.all(np.isfinite(candidates), axis=(1, 2))], dtype=np.float64)


def _score_chunk(st: GrowthState, dets: I64, T_odom_cam: F64, candidates: F64) -> F64:
    """Capped chi2 (C,) of each candidate ``T_map_odom`` (C, 4, 4) over the views ``dets``."""
    T_map_cam = candidates[:, None] @ T_odom_cam[None]  # (C, V, 4, 4)
    R, t = T_map_cam[..., :3, :3], T_map_cam[..., :3, 3]
    lms = st.p.det_landmark[dets]
    corners = landmark_corners(1.0)[None] * st.sizes[lms, None, None]  # (V, 4, 3)
    T_map_L = st.T_map_landmark[lms]
    p_map = corners @ np.swapaxes(T_map_L[:, :3, :3], 1, 2) + T_map_L[:, None, :3, 3]
    # p_cam = R^T (p_map - t) for every candidate c and view v, as rows: (p_map - t) @ R
    p_cam = (p_map[None] - t[:, :, None, :]) @ R  # (C, V, 4, 3)
    z = p_cam[..., 2]
    xy = p_cam[..., :2] / np.where(z > 1e-6, z, 1e-6)[..., None]
    scale = (st.f_px[dets] / st.sigma[dets])[None, :, None]
    e2 = np.sum((xy - st.xy[dets][None]) ** 2, axis=-1) * scale**2
    e2 = np.where(z > 1e-6, np.minimum(e2, CHI2_CAP), 4 * CHI2_CAP)
    return np.asarray(e2.sum(axis=(1, 2)), dtype=np.float64)


def _odometry_chunks(covered: npt.NDArray[np.bool_], chunk_frames: int) -> list[list[int]]:
    """Runs of at most ``chunk_frames`` consecutive frames covered by odometry."""
    chunks: list[list[int]] = []
    current: list[int] = []
    for i, ok in enumerate(covered.tolist()):
        if ok and len(current) < chunk_frames:
            current.append(i)
            continue
        if current:
            chunks.append(current)
        current = [i] if ok else []
    if current:
        chunks.append(current)
    return chunks


def _align_chunk(
    st: GrowthState, dets: I64, T_odom: F64, max_score_dets: int
) -> tuple[F64, float] | None:
    """The candidate ``T_map_odom`` that best explains a chunk's views ``dets``, and its offset.

    The offset is how far the alignment puts the seen landmarks from where they are (80th
    percentile over the views, relative to the viewing distance): how well odometry and
    views agree over the whole chunk.
    """
    T_odom_cam = T_odom[st.p.det_frame[dets]] @ st.T_base_cam_det[dets]
    candidates = _chunk_candidates(st, dets, T_odom_cam)
    if candidates.shape[0] == 0:
        return None
    n = min(len(dets), max_score_dets)
    pick = np.linspace(0, len(dets) - 1, n).astype(int)
    scores = _score_chunk(st, dets[pick], T_odom_cam[pick], candidates)
    T_map_odom = np.asarray(candidates[int(np.argmin(scores))], dtype=np.float64)
    t_cam_L = st.hyp[dets, 0, :3, 3]  # (V, 3): IPPE's translations are good
    T_map_cam = T_map_odom @ T_odom_cam
    t_map_L = (T_map_cam[:, :3, :3] @ t_cam_L[:, :, None])[..., 0] + T_map_cam[:, :3, 3]
    known = st.T_map_landmark[st.p.det_landmark[dets], :3, 3]
    off = np.linalg.norm(t_map_L - known, axis=1) / np.maximum(
        np.linalg.norm(t_cam_L, axis=1), 1e-6
    )
    return T_map_odom, float(np.percentile(off, 80))


def _count_ready(
    st: GrowthState,
    chunk_of: npt.NDArray[np.int64],
    counted: npt.NDArray[np.bool_],
    ready: npt.NDArray[np.int64],
) -> None:
    """Add the views of newly initialized landmarks to each chunk's ``ready`` count."""
    for j in range(st.p.n_landmarks):
        if counted[j] or not st.lm_ok(j):
            continue
        counted[j] = True
        for k in st.lm_dets[j]:
            c = int(chunk_of[int(st.p.det_frame[k])])
            if c >= 0 and st.active[k]:
                ready[c] += 1


CHUNK_MAX_OFFSET: Final = 0.25
"""A chunk whose aligned odometry puts the landmarks it sees farther than this from where
they are (80th percentile, as a fraction of the viewing distance) is split in two: odometry
that slips, jumps or has bad stamps within the chunk."""


def init_chunks(st: GrowthState, chunk_frames: int, max_score_dets: int = 60) -> None:
    """Frames from odometry, aligned to the map chunk by chunk, best-constrained chunk first.

    Each chunk of ``chunk_frames`` consecutive frames covered by odometry takes the
    ``T_map_odom`` that best explains its views of initialized landmarks; the landmarks it
    sees are then initialized from its frames, and the next chunk is the one with the most
    views of initialized landmarks: a spanning tree over chunks linked by shared landmarks.
    A chunk whose odometry cannot explain its views with one ``T_map_odom`` is halved until
    it can (or is one frame, left to :func:`grow`).
    """
    p = st.p
    T_odom = p.T_odom_base
    assert T_odom is not None
    chunks = _odometry_chunks(np.isfinite(T_odom[:, 0, 0]), chunk_frames)
    chunk_of = np.full(p.n_frames, -1, dtype=np.int64)
    for c, frames in enumerate(chunks):
        chunk_of[frames] = c
    ready = np.zeros(len(chunks), dtype=np.int64)  # views of initialized landmarks per chunk
    counted = np.zeros(p.n_landmarks, dtype=bool)
    _count_ready(st, chunk_of, counted, ready)
    pending = np.ones(len(chunks), dtype=bool)
    while pending.any():
        score = np.where(pending, ready, -1)
        best = int(np.argmax(score))
        if score[best] <= 0:
            return
        pending[best] = False
        best_dets = _ready_views(st, chunks[best])
        aligned = _align_chunk(st, best_dets, T_odom, max_score_dets)
        if aligned is None:
            continue
        T_map_odom, offset = aligned
        if offset > CHUNK_MAX_OFFSET:
            if len(chunks[best]) > 1:
                half = len(chunks[best]) // 2
                chunks.append(chunks[best][half:])
                chunks[best] = chunks[best][:half]
                chunk_of[chunks[-1]] = len(chunks) - 1
                ready = np.append(ready, len(_ready_views(st, chunks[-1])))
                ready[best] = len(_ready_views(st, chunks[best]))
                pending = np.append(pending, values=True)
                pending[best] = True
            continue
        for i in chunks[best]:
            st.T_map_base[i] = T_map_odom @ T_odom[i]
        for j in sorted({int(p.det_landmark[k]) for i in chunks[best] for k in st.frame_dets[i]}):
            if not st.lm_ok(j):
                st.init_landmark(j)
        _count_ready(st, chunk_of, counted, ready)


def _ready_views(st: GrowthState, frames: list[int]) -> I64:
    """Active detections in ``frames`` of initialized landmarks."""
    dets = np.array([k for i in frames for k in st.frame_dets[i]], dtype=np.int64)
    ready = st.active[dets] & np.isfinite(st.T_map_landmark[st.p.det_landmark[dets], 0, 0])
    return np.asarray(dets[ready], dtype=np.int64)


def _intersect_landmark(st: GrowthState, j: int, min_eig: float) -> None:
    """Landmark j from its corners triangulated over all its views, when they intersect well."""
    p = st.p
    views = [k for k in st.lm_dets[j] if st.active[k] and st.frame_ok(int(p.det_frame[k]))]
    if len(views) < 2:
        return
    T_map_cam = np.stack(
        [st.T_map_base[int(p.det_frame[k])] @ st.T_base_cam[p.detections[k].camera] for k in views]
    )
    corners = [triangulate(T_map_cam, st.xy[views, c]) for c in range(4)]
    if min(eig for _, eig in corners) < min_eig:
        return
    known = p.size_known(j)
    T, size = fit_square(np.stack([point for point, _ in corners]), known)
    # The square must be finite, of positive size, and face the cameras that saw it.
    facing = float(np.mean((T_map_cam[:, :3, 3] - T[:3, 3]) @ T[:3, 2])) > 0
    if np.all(np.isfinite(T)) and size > 0 and facing:
        st.T_map_landmark[j] = T
        if known is None:
            st.sizes[j] = size


def sweep(st: GrowthState, fixed: set[int], min_eig: float = 0.02) -> None:
    """One resection-intersection pass: landmarks from all their views, then frames."""
    for j in range(st.p.n_landmarks):
        if j not in fixed and st.lm_ok(j):
            _intersect_landmark(st, j, min_eig)
    for i in range(st.p.n_frames):
        if st.frame_ok(i):
            st.T_map_base[i] = st.refine_frame(i, st.T_map_base[i])
