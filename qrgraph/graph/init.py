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

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Final

import cv2
import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError
from qrgraph.geometry import invert_T, landmark_corners, make_T
from qrgraph.graph.camera import normalized_points
from qrgraph.graph.motion import fill_uninitialized
from qrgraph.types import Finding, info, warning

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

FALLBACK_SIZE_M = 0.2
_CHI2_CAP = 100.0  # a corner's squared whitened error is capped here when scoring candidates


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


def ippe_hypotheses(xy: F64, size_m: float) -> tuple[F64, F64]:
    """Both IPPE_SQUARE poses ``T_cam_landmark`` (2, 4, 4) and their RMS errors (2,).

    ``xy`` (4, 2) are undistorted normalized corners TL, TR, BR, BL; errors are normalized
    (multiply by the focal length for pixels). The better hypothesis comes first.
    """
    T, err = ippe_square(xy.reshape(1, 4, 2), np.array([size_m]))
    return T[0], err[0]


def _rotation_z_to(a: F64) -> F64:
    """Rotations (N, 3, 3) taking the z axis to the unit vectors ``a`` (N, 3), with ``a_z > 0``."""
    d = 1.0 / (1.0 + a[:, 2])
    ax, ay = a[:, 0], a[:, 1]
    R = np.empty((a.shape[0], 3, 3))
    R[:, 0, 0] = 1.0 - ax * ax * d
    R[:, 1, 0] = -ax * ay * d
    R[:, 2, 0] = -ax
    R[:, 0, 1] = -ax * ay * d
    R[:, 1, 1] = 1.0 - ay * ay * d
    R[:, 2, 1] = -ay
    R[:, :, 2] = a
    return R


def _square_homography(xy: F64, obj: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Homographies (N, 3, 3), ``H[2, 2] = 1``, from 4 plane points (N, 4, 2) to ``xy``."""
    n = xy.shape[0]
    X, Y = obj[..., 0], obj[..., 1]
    u, v = xy[..., 0], xy[..., 1]
    zero, one = np.zeros_like(X), np.ones_like(X)
    A = np.concatenate(
        [
            np.stack([X, Y, one, zero, zero, zero, -u * X, -u * Y], axis=-1),
            np.stack([zero, zero, zero, X, Y, one, -v * X, -v * Y], axis=-1),
        ],
        axis=1,
    )  # (N, 8, 8)
    b = np.concatenate([u, v], axis=1)
    with np.errstate(all="ignore"):
        det = np.linalg.det(A)
    ok = np.isfinite(det) & (np.abs(det) > 1e-300)
    A[~ok] = np.eye(8)
    b[~ok] = 0.0
    h = np.linalg.solve(A, b[..., None])[..., 0]
    return np.concatenate([h, np.ones((n, 1))], axis=1).reshape(n, 3, 3), ok


def ippe_square(xy: F64, size_m: F64) -> tuple[F64, F64]:
    """IPPE_SQUARE for N detections at once: poses (N, 2, 4, 4) and RMS errors (N, 2).

    The closed form of Collins and Bartoli (2014) as in OpenCV's ``SOLVEPNP_IPPE_SQUARE``
    (``xy`` (N, 4, 2) undistorted normalized corners, ``size_m`` (N,)): the homography of the
    square, the two rotations from its Jacobian at the centre, each with its least-squares
    translation. Errors are ``cv2.solvePnPGeneric``'s RMS (normalized units); the better
    hypothesis comes first. Degenerate corners give NaN poses and infinite errors.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 4, 2)
    n = xy.shape[0]
    obj = landmark_corners(1.0)[None, :, :2] * np.asarray(size_m, dtype=np.float64)[:, None, None]
    H, ok = _square_homography(xy, obj)
    J = H[:, :2, :2] - H[:, :2, 2:3] * H[:, 2:3, :2]  # Jacobian of H at the centre
    p = H[:, :2, 2]  # the image of the centre
    ray = np.concatenate([p, np.ones((n, 1))], axis=1)
    Rv = _rotation_z_to(ray / np.linalg.norm(ray, axis=1, keepdims=True))
    B = Rv[:, :2, :2] - p[:, :, None] * Rv[:, 2:3, :2]
    with np.errstate(all="ignore"):
        ok &= np.abs(np.linalg.det(B)) > 1e-12
    B[~ok] = np.eye(2)
    with np.errstate(all="ignore"):
        A = np.linalg.solve(B, J)
        Rt = A / np.linalg.svd(A, compute_uv=False)[:, :1, None]
    b0 = np.sqrt(np.maximum(0.0, 1.0 - Rt[:, 0, 0] ** 2 - Rt[:, 1, 0] ** 2))
    b1 = np.sqrt(np.maximum(0.0, 1.0 - Rt[:, 0, 1] ** 2 - Rt[:, 1, 1] ** 2))
    b1 = np.where(Rt[:, 0, 0] * Rt[:, 0, 1] + Rt[:, 1, 0] * Rt[:, 1, 1] > 0, -b1, b1)
    # Translation: least squares of (R q + t)_xy - xy (R q + t)_z = 0 over the 4 corners.
    M4 = np.zeros((n, 4, 2, 3))
    M4[:, :, 0, 0] = M4[:, :, 1, 1] = 1.0
    M4[:, :, :, 2] = -xy
    M = M4.reshape(n, 8, 3)
    Mt = np.swapaxes(M, 1, 2)
    MtM = Mt @ M
    with np.errstate(all="ignore"):
        ok &= np.abs(np.linalg.det(MtM)) > 1e-12  # False also for NaN corners
    MtM[~ok] = np.eye(3)
    T = np.zeros((n, 2, 4, 4))
    T[:, :, 3, 3] = 1.0
    for m, sign in enumerate((1.0, -1.0)):
        c0 = np.stack([Rt[:, 0, 0], Rt[:, 1, 0], sign * b0], axis=1)
        c1 = np.stack([Rt[:, 0, 1], Rt[:, 1, 1], sign * b1], axis=1)
        R = Rv @ np.stack([c0, c1, np.cross(c0, c1)], axis=2)
        rq = obj @ np.swapaxes(R[:, :, :2], 1, 2)  # (N, 4, 3)
        r = (xy * rq[..., 2:3] - rq[..., :2]).reshape(n, 8)
        T[:, m, :3, :3] = R
        T[:, m, :3, 3] = np.linalg.solve(MtM, Mt @ r[..., None])[..., 0]
    obj3 = np.concatenate([obj, np.zeros((n, 4, 1))], axis=2)
    p_cam = obj3[:, None] @ np.swapaxes(T[:, :, :3, :3], 2, 3) + T[:, :, None, :3, 3]
    with np.errstate(all="ignore"):
        e = p_cam[..., :2] / p_cam[..., 2:3] - xy[:, None]
    err = np.sqrt(np.sum(e * e, axis=(2, 3)) / 8)
    bad = ~ok | ~np.all(np.isfinite(err), axis=1)
    T[bad] = np.nan
    err[bad] = np.inf
    swap = err[:, 1] < err[:, 0]
    T[swap] = T[swap][:, ::-1]
    err[swap] = err[swap][:, ::-1]
    return T, err


def _normalized_corners(problem: Problem) -> tuple[F64, F64]:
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


def _ambiguous(hyp_err_px: F64) -> npt.NDArray[np.bool_]:
    """Views whose second IPPE pose fits about as well as the first (flip-prone)."""
    return hyp_err_px[:, 1] < 2.0 * hyp_err_px[:, 0] + 0.5


def frames_seen_only_ambiguously(problem: Problem, size_m: F64) -> npt.NDArray[np.int64]:
    """Frames whose every view is flip-prone (:func:`_ambiguous`: far or head-on codes).

    Their own views leave the orientation, and through the lever arm the position, weakly
    determined: the odometry and the other frames hold them. ``size_m`` (M,) are the sizes
    of the landmarks.
    """
    xy, f_px = _normalized_corners(problem)
    _, err = ippe_square(xy, size_m[problem.det_landmark])
    weak = _ambiguous(err * f_px[:, None])
    seen = np.zeros(problem.n_frames, dtype=bool)
    strong = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    strong[problem.det_frame[~weak]] = True
    return np.flatnonzero(seen & ~strong).astype(np.int64)


class _State:
    def __init__(self, problem: Problem, sizes: F64) -> None:
        self.p = problem
        self.sizes = sizes
        d = len(problem.detections)
        self.sigma = np.array([det.sigma_px for det in problem.detections])
        self.T_base_cam = {n: c.T_base_cam for n, c in problem.cameras.items()}
        self.T_cam_base = {n: invert_T(c.T_base_cam) for n, c in problem.cameras.items()}
        self.xy, self.f_px = _normalized_corners(problem)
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
            _invert_many(np.stack([edge.T_bi_bj for edge in problem.odometry]))
            if problem.odometry
            else np.empty((0, 4, 4))
        )
        for edge, T_back in zip(problem.odometry, T_back_all, strict=True):
            self.odom_next[edge.i] = (edge.j, edge.T_bi_bj, edge.sigmas)
            self.odom_prev[edge.j] = (edge.i, T_back, edge.sigmas)

    def frame_ok(self, i: int) -> bool:
        return bool(np.isfinite(self.T_map_base[i, 0, 0]))

    def lm_ok(self, j: int) -> bool:
        return bool(np.isfinite(self.T_map_landmark[j, 0, 0]))

    def chi2(self, k: int, T_map_cam: F64, T_map_L: F64) -> float:
        """Capped squared whitened reprojection error of detection k."""
        T_cam_L = invert_T(T_map_cam) @ T_map_L
        c = landmark_corners(float(self.sizes[self.p.det_landmark[k]]))
        p_cam = c @ T_cam_L[:3, :3].T + T_cam_L[:3, 3]
        if np.any(p_cam[:, 2] <= 1e-6):
            return 4 * _CHI2_CAP
        e = (p_cam[:, :2] / p_cam[:, 2:3] - self.xy[k]) * self.f_px[k] / self.sigma[k]
        return float(np.sum(np.minimum(np.sum(e * e, axis=1), _CHI2_CAP)))

    def frame_score(self, i: int, T_map_base: F64) -> float:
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
            score += min((angle / sig[0]) ** 2 + (dist / sig[3]) ** 2, 4 * _CHI2_CAP)
        return score

    def init_frame(self, i: int) -> bool:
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
        e2 = np.where(z > 1e-6, np.minimum(e2, _CHI2_CAP), 4 * _CHI2_CAP)
        score = e2.sum(axis=(1, 2))
        self.T_map_landmark[j] = candidates[int(np.argmin(score))]
        return True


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
    return tuple(_reject_non_squares(_State(problem, sizes), ippe_outlier_px)[0])


def _reject_non_squares(st: _State, ippe_outlier_px: float) -> tuple[list[int], list[str]]:
    """Deactivate detections whose corners are not the image of a square."""
    rejected: list[int] = []
    reasons: list[str] = []
    for k, det in enumerate(st.p.detections):
        allowance = ippe_outlier_px + 3.0 * det.sigma_px
        if not np.isfinite(st.hyp_err_px[k, 0]) or st.hyp_err_px[k, 0] > allowance:
            st.active[k] = False
            rejected.append(k)
            reasons.append(
                f"detection of {det.landmark_id!r} by {det.camera!r} at {det.stamp_ns}: corners"
                f" are not the image of a square (IPPE RMS {st.hyp_err_px[k, 0]:.1f} px >"
                f" {allowance:.1f} px)"
            )
    return rejected, reasons


def _seed_landmarks(st: _State) -> tuple[set[int], str | None]:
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
    rejected. With odometry, frames are aligned chunk by chunk (:func:`_init_chunks`); the
    rest grows over the co-visibility graph (:func:`_grow`). ``sweeps`` optional
    resection-intersection passes refine the result. With the motion prior, frames still
    left out are placed in time between their neighbours (:func:`fill_uninitialized`).
    """
    sizes, notes = initial_sizes(problem)
    st = _State(problem, sizes)
    rejected, reasons = _reject_non_squares(st, ippe_outlier_px)
    seeds, anchor = _seed_landmarks(st)
    if problem.T_odom_base is not None:
        _init_chunks(st, chunk_frames)
    _grow(st)
    for _ in range(sweeps):
        _sweep(st, seeds)
    if anchor is not None:
        anchor = _align_to_priors(st, anchor, notes)
        if anchor is None and _reseed_at_positions(st):
            if problem.T_odom_base is not None:
                _init_chunks(st, chunk_frames)
            _grow(st)
    ambiguous = int(np.count_nonzero(st.active & _ambiguous(st.hyp_err_px)))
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


def _align_to_priors(st: _State, anchor: str, notes: list[Finding]) -> str | None:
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


def _reseed_at_positions(st: _State) -> bool:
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


def _known_views(st: _State, i: int) -> int:
    """Active detections in frame i of initialized landmarks."""
    return sum(1 for k in st.frame_dets[i] if st.active[k] and st.lm_ok(int(st.p.det_landmark[k])))


def _best_ratio(st: _State, i: int) -> float:
    """How unambiguous frame i's best view of an initialized landmark is (IPPE error ratio)."""
    r = [
        st.hyp_err_px[k, 1] / max(st.hyp_err_px[k, 0], 1e-9)
        for k in st.frame_dets[i]
        if st.active[k] and st.lm_ok(int(st.p.det_landmark[k]))
    ]
    return max(r, default=0.0)


def _grow_pass(st: _State) -> bool:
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


def _grow(st: _State) -> None:
    """Initialize from the best-constrained frame outwards, then alternate until stuck.

    The seed frame sees the most initialized landmarks (ties: the least ambiguous view);
    :func:`_grow_pass` then repeats until nothing more can be initialized.
    """
    while _grow_pass(st):
        pass
    while True:
        todo = [i for i in range(st.p.n_frames) if not st.frame_ok(i) and _known_views(st, i) > 0]
        if not todo:
            return
        st.init_frame(max(todo, key=lambda i: (_known_views(st, i), _best_ratio(st, i))))
        while _grow_pass(st):
            pass


def _invert_many(T_a_b: F64) -> F64:
    """Inverses (..., 4, 4) of rigid transforms (..., 4, 4)."""
    out = np.zeros_like(T_a_b)
    R_b_a = np.swapaxes(T_a_b[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_b_a
    out[..., :3, 3] = -(R_b_a @ T_a_b[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _chunk_candidates(st: _State, dets: I64, T_odom_cam: F64, max_sources: int = 12) -> F64:
    """Candidate ``T_map_odom`` (C, 4, 4) for one chunk.

    One per hypothesis of the least ambiguous views, and a rigid fit of the seen landmarks'
    positions (IPPE's translations are good even where its rotation is not).
    """
    lms = st.p.det_landmark[dets]
    src = np.argsort(-st.ratio[dets], kind="stable")[:max_sources]
    T_map_cam = st.T_map_landmark[lms[src], None] @ _invert_many(st.hyp[dets[src]])  # (S, 2)
    out = [(T_map_cam @ _invert_many(T_odom_cam[src])[:, None]).reshape(-1, 4, 4)]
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


def _score_chunk(st: _State, dets: I64, T_odom_cam: F64, candidates: F64) -> F64:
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
    e2 = np.where(z > 1e-6, np.minimum(e2, _CHI2_CAP), 4 * _CHI2_CAP)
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
    st: _State, dets: I64, T_odom: F64, max_score_dets: int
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
    st: _State,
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


def _init_chunks(st: _State, chunk_frames: int, max_score_dets: int = 60) -> None:
    """Frames from odometry, aligned to the map chunk by chunk, best-constrained chunk first.

    Each chunk of ``chunk_frames`` consecutive frames covered by odometry takes the
    ``T_map_odom`` that best explains its views of initialized landmarks; the landmarks it
    sees are then initialized from its frames, and the next chunk is the one with the most
    views of initialized landmarks: a spanning tree over chunks linked by shared landmarks.
    A chunk whose odometry cannot explain its views with one ``T_map_odom`` is halved until
    it can (or is one frame, left to :func:`_grow`).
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


def _ready_views(st: _State, frames: list[int]) -> I64:
    """Active detections in ``frames`` of initialized landmarks."""
    dets = np.array([k for i in frames for k in st.frame_dets[i]], dtype=np.int64)
    ready = st.active[dets] & np.isfinite(st.T_map_landmark[st.p.det_landmark[dets], 0, 0])
    return np.asarray(dets[ready], dtype=np.int64)


def triangulate(T_map_cam: F64, xy: F64) -> tuple[F64, float]:
    """Least-squares point (3,) in map from rays of V views, and the smallest eigenvalue.

    ``T_map_cam`` (V, 4, 4); ``xy`` (V, 2) normalized coordinates. The eigenvalue of the
    normal matrix (dimensionless, V at most) measures how well the rays intersect.
    """
    d = np.einsum("vab,vb->va", T_map_cam[:, :3, :3], np.column_stack([xy, np.ones(len(xy))]))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (V, 3, 3)
    A = proj.sum(axis=0)
    b = np.einsum("vab,vb->a", proj, T_map_cam[:, :3, 3])
    w = np.linalg.eigvalsh(A)
    return np.linalg.solve(A, b) if w[0] > 1e-9 else np.full(3, np.nan), float(w[0])


def fit_square(p_map: F64, size_m: float | None) -> tuple[F64, float]:
    """``T_map_landmark`` and size of the square best fitting 4 corners (4, 3) in map.

    With ``size_m`` None the size is fitted too (Umeyama with scale).
    """
    unit = landmark_corners(1.0)
    mu_p, mu_u = p_map.mean(axis=0), unit.mean(axis=0)
    P, U = p_map - mu_p, unit - mu_u
    H = U.T @ P
    Uh, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ Uh.T)))])
    R = Vt.T @ D @ Uh.T
    size = float(np.sum(P * (U @ R.T)) / np.sum(U * U)) if size_m is None else size_m
    return make_T(R, mu_p - size * (R @ mu_u)), size


def _intersect_landmark(st: _State, j: int, min_eig: float) -> None:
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


def _sweep(st: _State, fixed: set[int], min_eig: float = 0.02) -> None:
    """One resection-intersection pass: landmarks from all their views, then frames."""
    for j in range(st.p.n_landmarks):
        if j not in fixed and st.lm_ok(j):
            _intersect_landmark(st, j, min_eig)
    for i in range(st.p.n_frames):
        if st.frame_ok(i):
            st.T_map_base[i] = st.refine_frame(i, st.T_map_base[i])


def require_initialized(problem: Problem, initial: Initial) -> None:
    """Raise GraphError naming frames and landmarks that initialization could not reach."""
    frames = np.flatnonzero(~np.isfinite(initial.T_map_base[:, 0, 0]))
    lms = [
        problem.landmark_ids[j]
        for j in np.flatnonzero(~np.isfinite(initial.T_map_landmark[:, 0, 0]))
    ]
    if frames.size or lms:
        msg = (
            f"{frames.size} frames (first at stamp"
            f" {int(problem.frame_stamps_ns[frames[0]]) if frames.size else '-'}) and landmarks"
            f" {lms} are not connected to the known landmarks by detections or odometry"
        )
        raise GraphError(msg)
