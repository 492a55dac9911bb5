"""SE(3) helpers, the landmark corner model and camera projection (numpy only).

Conventions (see ``docs/conventions.md``):

- ``T_a_b`` is a 4x4 homogeneous matrix, the pose of frame b in frame a, so that
  ``p_a = T_a_b @ p_b`` and ``T_a_c = T_a_b @ T_b_c``.
- Quaternions are named by their order; qrgraph uses ROS order ``xyzw`` throughout.
- Landmark frame: origin at the symbol centre, x right along the top edge, y up, z out of the
  printed face. Corners are ordered TL, TR, BR, BL.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

MAP_FRAME: Final = "map"
ODOM_FRAME: Final = "odom"
BASE_FRAME: Final = "base_link"

DISTORTION_MODELS: Final = ("plumb_bob", "rational_polynomial", "equidistant")
"""Distortion models understood by qrgraph, named as in ``sensor_msgs/CameraInfo``."""

MAX_ABS_COORDINATE_M: Final = 10_000.0
"""Largest accepted absolute value of a position coordinate read from input (m): a payload's
or a map's landmark position, a tf translation. Beyond it the solver's numbers break down."""

F64 = npt.NDArray[np.float64]


def quat_xyzw_to_matrix(q_xyzw: npt.ArrayLike) -> F64:
    """Rotation matrix (3, 3) of a quaternion in xyzw order; it need not be normalised."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64)
    n = x * x + y * y + z * z + w * w
    if not np.isfinite(n) or n < 1e-12:
        msg = f"quaternion xyzw {[x, y, z, w]} has no rotation (norm^2 = {n})"
        raise ValueError(msg)
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def quats_xyzw_to_matrices(quats_xyzw: npt.ArrayLike) -> F64:
    """Rotation matrices (N, 3, 3) of quaternions (N, 4) in xyzw order (need not be unit)."""
    q = np.asarray(quats_xyzw, dtype=np.float64).reshape(-1, 4)
    x, y, z, w = q.T
    s = 2.0 / np.sum(q * q, axis=1)
    return np.stack(
        [
            np.stack([1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)], -1),
            np.stack([s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)], -1),
            np.stack([s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def matrix_to_quat_xyzw(R: npt.ArrayLike) -> F64:
    """Unit quaternion (4,) in xyzw order with w >= 0 for a rotation matrix (3, 3)."""
    m = np.asarray(R, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    out = np.asarray(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0 else out


def make_T(R: npt.ArrayLike, t: npt.ArrayLike) -> F64:
    """Homogeneous 4x4 transform from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def T_from_xyz_quat_xyzw(t_xyz: npt.ArrayLike, q_xyzw: npt.ArrayLike) -> F64:
    """Homogeneous 4x4 transform from a translation (3,) and a quaternion in xyzw order."""
    return make_T(quat_xyzw_to_matrix(q_xyzw), t_xyz)


def invert_T(T_a_b: npt.ArrayLike) -> F64:
    """Inverse ``T_b_a`` of a rigid transform ``T_a_b`` (4, 4)."""
    T = np.asarray(T_a_b, dtype=np.float64)
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def skew(v: npt.ArrayLike) -> F64:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): ``skew(a) @ b = a x b``."""
    a = np.asarray(v, dtype=np.float64)
    out = np.zeros((*a.shape, 3))
    out[..., 0, 1], out[..., 0, 2] = -a[..., 2], a[..., 1]
    out[..., 1, 0], out[..., 1, 2] = a[..., 2], -a[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -a[..., 1], a[..., 0]
    return out


_SMALL_ANGLE_RAD: Final = 1e-5
"""Below this rotation angle the SE(3) exponential and logarithm use their Taylor series."""


def se3_exp(xi: npt.ArrayLike) -> F64:
    """``Exp(xi)`` (..., 4, 4) of twists ``xi`` (..., 6): rotation (rad), then translation.

    GTSAM's tangent order and its ``Pose3.Expmap``: ``R = exp(skew(w))``, ``t = V(w) v``.
    """
    x = np.asarray(xi, dtype=np.float64)
    w, v = x[..., :3], x[..., 3:]
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    small = theta < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, theta)
    W = skew(w)
    W2 = W @ W
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    eye = np.eye(3)
    out = np.zeros((*x.shape[:-1], 4, 4))
    out[..., :3, :3] = eye + a * W + b * W2
    out[..., :3, 3] = np.einsum("...ij,...j->...i", eye + b * W + c * W2, v)
    out[..., 3, 3] = 1.0
    return out


def _rotation_log(R: F64) -> F64:
    """Rotation vectors (..., 3) of rotations (..., 3, 3), also near a half turn."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)[..., None]
    s = 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )  # sin(theta) * axis
    sin = np.sin(theta)
    w = np.where(theta < _SMALL_ANGLE_RAD, s * (1.0 + theta**2 / 6.0), theta * s / np.where(
        sin > 0.0, sin, 1.0
    ))
    near_pi = (np.pi - theta[..., 0]) < 1e-3
    if np.any(near_pi):  # sin(theta) vanishes: the axis from R + R^T = 2 (I + (1 - c) [aa^T - I])
        B = 0.5 * (R[near_pi] + np.swapaxes(R[near_pi], -1, -2)) - cos[near_pi][:, None, None] * (
            np.eye(3)
        )
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(k)), :, k]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * s[near_pi], axis=-1) < 0.0, -1.0, 1.0)
        w[near_pi] = axis * (sign * theta[near_pi, 0])[:, None]
    return np.asarray(w, dtype=np.float64)


def se3_log(T: npt.ArrayLike) -> F64:
    """``Log(T)`` (..., 6) of rigid transforms (..., 4, 4): the inverse of :func:`se3_exp`."""
    M = np.asarray(T, dtype=np.float64)
    w = _rotation_log(M[..., :3, :3])
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    small = theta < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, theta)
    W = skew(w)
    half = 0.5 * safe
    d = np.where(
        small, 1.0 / 12.0 + theta**2 / 720.0, (1.0 - half * np.cos(half) / np.sin(half)) / safe**2
    )
    V_inv = np.eye(3) - 0.5 * W + d * (W @ W)
    v = np.einsum("...ij,...j->...i", V_inv, M[..., :3, 3])
    return np.concatenate([w, v], axis=-1)


def se3_adjoint(T: npt.ArrayLike) -> F64:
    """Adjoints (..., 6, 6) of rigid transforms (..., 4, 4), in GTSAM's tangent order.

    ``T @ Exp(xi) @ T^-1 = Exp(se3_adjoint(T) @ xi)``, as GTSAM's ``Pose3.AdjointMap``:
    ``[[R, 0], [skew(t) R, R]]``.
    """
    M = np.asarray(T, dtype=np.float64)
    R, t = M[..., :3, :3], M[..., :3, 3]
    out = np.zeros((*M.shape[:-2], 6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = skew(t) @ R
    return out


def rot_x(angle_rad: float) -> F64:
    """Rotation (3, 3) by ``angle_rad`` about x."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> F64:
    """Rotation (3, 3) by ``angle_rad`` about y."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> F64:
    """Rotation (3, 3) by ``angle_rad`` about z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(R: npt.ArrayLike) -> float:
    """Heading (rad) of a rotation: the angle of its x axis in the xy-plane."""
    m = np.asarray(R, dtype=np.float64)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def yaws_of(R: npt.ArrayLike) -> F64:
    """Headings (N,) of rotations (N, 3, 3), as :func:`yaw_of` of each."""
    m = np.asarray(R, dtype=np.float64)
    return np.asarray(np.arctan2(m[:, 1, 0], m[:, 0, 0]), dtype=np.float64)


def transform_points(T_a_b: npt.ArrayLike, p_b: npt.ArrayLike) -> F64:
    """Points ``p_a`` (N, 3) from points ``p_b`` (N, 3)."""
    T = np.asarray(T_a_b, dtype=np.float64)
    p = np.atleast_2d(np.asarray(p_b, dtype=np.float64))
    return p @ T[:3, :3].T + T[:3, 3]


def landmark_corners(size_m: float) -> F64:
    """Corners (4, 3) of a symbol of edge ``size_m`` in its landmark frame: TL, TR, BR, BL."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def landmark_rotation(mount: str, yaw_rad: float) -> F64:
    """Rotation (3, 3) of a landmark frame in map for a mount and a yaw (conventions.md).

    Wall: z horizontal towards ``yaw_rad``, y = map +z. Floor: z = map +z, y towards
    ``yaw_rad``. Ceiling: z = map -z, y towards ``yaw_rad``. In each case x = y cross z.
    """
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    if mount == "wall":
        z_axis, y_axis = np.array([c, s, 0.0]), np.array([0.0, 0.0, 1.0])
    elif mount == "floor":
        z_axis, y_axis = np.array([0.0, 0.0, 1.0]), np.array([c, s, 0.0])
    elif mount == "ceiling":
        z_axis, y_axis = np.array([0.0, 0.0, -1.0]), np.array([c, s, 0.0])
    else:
        msg = f"unknown mount {mount!r}; expected 'wall', 'floor' or 'ceiling'"
        raise ValueError(msg)
    return np.stack([np.cross(y_axis, z_axis), y_axis, z_axis], axis=1)


def slerp_xyzw(q0_xyzw: npt.ArrayLike, q1_xyzw: npt.ArrayLike, alpha: float) -> F64:
    """Spherical interpolation between two unit quaternions (xyzw), ``alpha`` in [0, 1]."""
    q0 = np.asarray(q0_xyzw, dtype=np.float64)
    q1 = np.asarray(q1_xyzw, dtype=np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return np.asarray(
        (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta),
        dtype=np.float64,
    )


def interpolate_T(T_a_b0: npt.ArrayLike, T_a_b1: npt.ArrayLike, alpha: float) -> F64:
    """Pose between two poses: linear in translation, slerp in rotation, ``alpha`` in [0, 1]."""
    T0 = np.asarray(T_a_b0, dtype=np.float64)
    T1 = np.asarray(T_a_b1, dtype=np.float64)
    q = slerp_xyzw(matrix_to_quat_xyzw(T0[:3, :3]), matrix_to_quat_xyzw(T1[:3, :3]), alpha)
    return T_from_xyz_quat_xyzw((1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3], q)


def interpolate_poses(t0_xyz: F64, q0_xyzw: F64, t1_xyz: F64, q1_xyzw: F64, alpha: F64) -> F64:
    """Poses (N, 4, 4) between N pairs of poses, as :func:`interpolate_T` does one pair.

    Translations (N, 3) are interpolated linearly and unit quaternions (N, 4, xyzw) by slerp
    (linear and renormalised where they are within about 2 degrees); ``alpha`` (N,) in [0, 1].
    """
    a = np.asarray(alpha, dtype=np.float64)[:, None]
    q0 = np.asarray(q0_xyzw, dtype=np.float64)
    q1 = np.asarray(q1_xyzw, dtype=np.float64)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0.0, -q1, q1)  # the shorter way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[:, None]
    near = dot[:, None] > 0.9995
    sin_theta = np.where(near, 1.0, np.sin(theta))
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / sin_theta)
    w1 = np.where(near, a, np.sin(a * theta) / sin_theta)
    out = np.zeros((a.shape[0], 4, 4))
    out[:, :3, :3] = quats_xyzw_to_matrices(w0 * q0 + w1 * q1)
    out[:, :3, 3] = (1.0 - a) * np.asarray(t0_xyz) + a * np.asarray(t1_xyz)
    out[:, 3, 3] = 1.0
    return out


def distort_normalized(xy: npt.ArrayLike, distortion_model: str, D: npt.ArrayLike) -> F64:
    """Apply lens distortion to normalised image coordinates (N, 2) ``x/z, y/z``.

    ``D`` follows ``sensor_msgs/CameraInfo``: plumb_bob ``k1 k2 p1 p2 k3``; rational_polynomial
    ``k1 k2 p1 p2 k3 k4 k5 k6``; equidistant ``k1 k2 k3 k4`` (OpenCV's fisheye model). Missing
    trailing coefficients are zero.
    """
    p = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    x, y = p[:, 0], p[:, 1]
    r2 = x * x + y * y
    if distortion_model == "equidistant":
        k = np.zeros(4)
        d = np.asarray(D, dtype=np.float64)[:4]
        k[: d.size] = d
        r = np.sqrt(r2)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
        return np.stack([x * scale, y * scale], axis=1)
    if distortion_model not in ("plumb_bob", "rational_polynomial"):
        msg = f"unknown distortion model {distortion_model!r}; expected one of {DISTORTION_MODELS}"
        raise ValueError(msg)
    k = np.zeros(8)
    d = np.asarray(D, dtype=np.float64)[:8]
    k[: d.size] = d
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def project_points(
    p_cam: npt.ArrayLike, K: npt.ArrayLike, distortion_model: str, D: npt.ArrayLike
) -> F64:
    """Pixel coordinates (N, 2) of points ``p_cam`` (N, 3) in a camera optical frame.

    Pixel (0, 0) is the centre of the top-left pixel, as in OpenCV and ROS. Points must have
    z > 0; the caller checks visibility.
    """
    p = np.atleast_2d(np.asarray(p_cam, dtype=np.float64))
    xy = p[:, :2] / p[:, 2:3]
    xyd = distort_normalized(xy, distortion_model, D)
    Km = np.asarray(K, dtype=np.float64)
    u = Km[0, 0] * xyd[:, 0] + Km[0, 1] * xyd[:, 1] + Km[0, 2]
    v = Km[1, 1] * xyd[:, 1] + Km[1, 2]
    return np.stack([u, v], axis=1)
