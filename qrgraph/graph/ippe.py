"""Per-view geometry of a square landmark: its two planar (IPPE) poses, rays and fits.

Each detection gives two pose hypotheses of the landmark in the camera
(``SOLVEPNP_IPPE_SQUARE``); :func:`ippe_square` returns both with their reprojection errors.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import landmark_corners, make_T

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def pose_distance(T_a: F64, T_b: F64) -> float:
    """Distance (m) between two poses, the rotation angle counted as metres at 1 m."""
    c = (float(np.trace(T_a[:3, :3].T @ T_b[:3, :3])) - 1.0) / 2.0
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])) + math.acos(min(1.0, max(-1.0, c)))


def ippe_hypotheses(xy: F64, size_m: float) -> tuple[F64, F64]:
    """Both IPPE_SQUARE poses ``T_cam_landmark`` (2, 4, 4) and their RMS errors (2,).

    ``xy`` (4, 2) are undistorted normalized corners TL, TR, BR, BL; errors are normalized
    (multiply by the focal length for pixels). The better hypothesis comes first.
    """
    T, err = ippe_square(xy.reshape(1, 4, 2), np.array([size_m]))
    return T[0], err[0]


def rotation_z_to(a: F64) -> F64:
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
    Rv = rotation_z_to(ray / np.linalg.norm(ray, axis=1, keepdims=True))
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


def invert_many(T_a_b: F64) -> F64:
    """Inverses (..., 4, 4) of rigid transforms (..., 4, 4)."""
    out = np.zeros_like(T_a_b)
    R_b_a = np.swapaxes(T_a_b[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_b_a
    out[..., :3, 3] = -(R_b_a @ T_a_b[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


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
