"""Bundle adjustment of the placed part of a growing initialization (numpy Gauss-Newton).

Grown from one landmark without odometry, each wave of frames and landmarks is placed from
the last one: single-view rotations (weak for far or head-on codes) pass on to the next
wave through the lever arm, and the errors compound around a loop (0.77 m median on the
synthetic ring). A few Levenberg-Marquardt steps over all placed frames and landmarks after
each wave keep every wave at the noise level. Frames are eliminated first (Schur
complement), so that a step costs one dense solve over the landmarks' 7 parameters (pose
and size) whatever the number of frames.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import landmark_corners

if TYPE_CHECKING:
    from qrgraph.graph.growth import GrowthState

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

HUBER_K: Final = 2.0
"""Whitened corner error (sigmas) beyond which a corner's weight falls off (Huber)."""

UNIT_CORNERS: Final = landmark_corners(1.0)


def _skew(v: F64) -> F64:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    out = np.zeros((*v.shape, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _retract(T: F64, xi: F64) -> F64:
    """``T · [Exp(omega) | v]`` for poses (N, 4, 4) and steps (N, 6), rotation first."""
    theta = np.linalg.norm(xi[:, :3], axis=1)
    K = _skew(xi[:, :3] / np.maximum(theta, 1e-12)[:, None])
    s, c = np.sin(theta)[:, None, None], (1.0 - np.cos(theta))[:, None, None]
    step = np.tile(np.eye(4), (len(xi), 1, 1))
    step[:, :3, :3] += s * K + c * (K @ K)
    step[:, :3, 3] = xi[:, 3:]
    out: F64 = T @ step
    return out


class _Groups:
    """Sums of per-item arrays by an integer key (``np.add.reduceat``, faster than ``add.at``)."""

    def __init__(self, keys: I64, n: int) -> None:
        self.order = np.argsort(keys, kind="stable")
        sorted_keys = keys[self.order]
        first = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]][: len(keys)])
        self.starts, self.keys, self.n = first, sorted_keys[first], n

    def sum(self, values: F64) -> F64:
        """``out[key] = sum of values[items with that key]``, shape (n, *values.shape[1:])."""
        out = np.zeros((self.n, *values.shape[1:]))
        if len(self.order):
            out[self.keys] = np.add.reduceat(values[self.order], self.starts, axis=0)
        return out


class _Views:
    """The views a bundle adjustment fits, indexed into its frames and free landmarks."""

    def __init__(self, st: GrowthState, fixed: npt.NDArray[np.bool_]) -> None:
        p = st.p
        frame_ok = np.isfinite(st.T_map_base[:, 0, 0])
        lm_ok = np.isfinite(st.T_map_landmark[:, 0, 0])
        dets = np.flatnonzero(st.active & frame_ok[p.det_frame] & lm_ok[p.det_landmark])
        # A free landmark seen from one frame only just absorbs its views (and an unknown
        # size has no depth to it): it is left out, and placed again from its frame after.
        seen = np.unique(np.stack([p.det_landmark[dets], p.det_frame[dets]]), axis=1)[0]
        once = (np.bincount(seen, minlength=p.n_landmarks) == 1) & ~fixed
        self.once = np.flatnonzero(once)
        dets = dets[~once[p.det_landmark[dets]]]
        dets = dets[np.argsort(p.det_frame[dets], kind="stable")]
        self.dets = dets
        self.frames, self.f_idx = np.unique(p.det_frame[dets], return_inverse=True)
        self.lms = np.flatnonzero(lm_ok & ~fixed & ~once)
        l_of = np.full(p.n_landmarks, -1, dtype=np.int64)
        l_of[self.lms] = np.arange(len(self.lms))
        self.lm = np.asarray(p.det_landmark[dets], dtype=np.int64)
        self.l_idx = l_of[self.lm]
        self.size_free = np.array([p.size_known(int(j)) is None for j in self.lms], dtype=bool)
        self.xy = st.xy[dets]
        self.w = (st.f_px[dets] / st.sigma[dets])[:, None, None]
        self.T_base_cam = st.T_base_cam_det[dets]
        # Pairs of views (in this order) of free landmarks in the same frame, for the Schur
        # complement: every view with every view of its frame.
        counts = np.bincount(self.f_idx, minlength=len(self.frames))
        starts = np.cumsum(counts) - counts
        n_k = counts[self.f_idx]
        k1 = np.repeat(np.arange(len(dets)), n_k)
        within = np.arange(int(n_k.sum())) - np.repeat(np.cumsum(n_k) - n_k, n_k)
        k2 = starts[self.f_idx[k1]] + within
        both = (self.l_idx[k1] >= 0) & (self.l_idx[k2] >= 0)
        self.k1, self.k2 = k1[both], k2[both]
        n_l = len(self.lms)
        self.by_frame = _Groups(self.f_idx, len(self.frames))
        self.free = self.l_idx >= 0
        self.by_lm = _Groups(self.l_idx[self.free], n_l)
        self.by_pair = _Groups(self.l_idx[self.k1] * n_l + self.l_idx[self.k2], n_l * n_l)


def _residuals(
    v: _Views, T_map_base: F64, T_map_landmark: F64, sizes: F64, *, jacobians: bool
) -> tuple[F64, F64, F64, F64]:
    """Whitened corner errors (D, 4, 2), their depths, and Jacobians (D, 8, 6) and (D, 8, 7).

    Frame steps and landmark steps act on the right (``T · Exp(xi)``), rotation first; the
    landmark's seventh parameter is its size.
    """
    Tb = T_map_base[v.frames][v.f_idx]
    TL = T_map_landmark[v.lm]
    su = sizes[v.lm, None, None] * UNIT_CORNERS[None]  # (D, 4, 3)
    X = su @ np.swapaxes(TL[:, :3, :3], 1, 2) + TL[:, None, :3, 3]
    q = (X - Tb[:, None, :3, 3]) @ Tb[:, :3, :3]  # base frame
    pc = (q - v.T_base_cam[:, None, :3, 3]) @ v.T_base_cam[:, :3, :3]  # camera frame
    z = pc[..., 2]
    zs = np.where(z > 1e-6, z, 1e-6)
    r = (pc[..., :2] / zs[..., None] - v.xy) * v.w
    if not jacobians:
        return r, z, np.empty(0), np.empty(0)
    d = len(v.dets)
    dpi = np.zeros((d, 4, 2, 3))
    dpi[..., 0, 0] = dpi[..., 1, 1] = 1.0 / zs
    dpi[..., 0, 2] = -pc[..., 0] / zs**2
    dpi[..., 1, 2] = -pc[..., 1] / zs**2
    dpi *= v.w[..., None]
    A = dpi @ np.swapaxes(v.T_base_cam[:, None, :3, :3], -1, -2)  # d r / d q
    J_f = np.concatenate([A @ _skew(q), -A], axis=-1)  # (D, 4, 2, 6)
    B = A @ np.swapaxes(Tb[:, None, :3, :3], -1, -2)  # d r / d X
    R_L = TL[:, None, :3, :3]
    J_l = np.concatenate(
        [
            -(B @ R_L @ _skew(su)),
            B @ R_L,
            B @ (R_L @ UNIT_CORNERS[None, :, :, None]),
        ],
        axis=-1,
    )  # (D, 4, 2, 7)
    return r, z, J_f.reshape(d, 8, 6), J_l.reshape(d, 8, 7)


def _cost(r: F64, z: F64) -> tuple[float, F64]:
    """Huber cost of the corner errors and each residual's weight (D, 8)."""
    e = np.linalg.norm(r, axis=-1)  # (D, 4)
    w = np.where(e <= HUBER_K, 1.0, HUBER_K / np.maximum(e, 1e-12))
    w = np.where(z > 1e-6, w, 0.0)
    rho = np.where(e <= HUBER_K, 0.5 * e**2, HUBER_K * e - 0.5 * HUBER_K**2)
    cost = float(np.sum(np.where(z > 1e-6, rho, 0.0)))
    return cost, np.repeat(w, 2, axis=1)


def _step(v: _Views, r: F64, w: F64, jacobians: tuple[F64, F64], lam: float) -> tuple[F64, F64]:
    """The damped Gauss-Newton steps of the frames (F, 6) and the free landmarks (L, 7)."""
    J_f, J_l = jacobians
    n_l = len(v.lms)
    free = v.free
    rw = r.reshape(len(v.dets), 8) * w
    sized = np.ones((max(n_l, 1), 7))
    sized[: len(v.size_free)][~v.size_free, 6] = 0.0  # a known size holds
    J_l = J_l * np.where(free[:, None], sized[np.maximum(v.l_idx, 0)], 0.0)[:, None, :]
    J = np.concatenate([J_f, J_l], axis=2)  # (D, 8, 13)
    Jt = np.swapaxes(J, 1, 2)
    H = (Jt * w[:, None, :]) @ J
    g = -(Jt @ rw[..., None])[..., 0]
    H_ff = v.by_frame.sum(H[:, :6, :6])
    g_f = v.by_frame.sum(g[:, :6])
    diag_f = np.einsum("fii->fi", H_ff)
    H_ff[:, range(6), range(6)] += lam * diag_f + 1e-6
    H_ff_inv = np.linalg.inv(H_ff)
    x_f = (H_ff_inv @ g_f[..., None])[..., 0]  # frames' steps with the landmarks held
    if n_l == 0:
        return x_f, np.zeros((0, 7))
    H_fl = H[:, :6, 6:]  # (D, 6, 7)
    H_ll = v.by_lm.sum(H[free, 6:, 6:])
    g_l = v.by_lm.sum(g[free, 6:])
    diag_l = np.einsum("lii->li", H_ll)
    H_ll[:, range(7), range(7)] += lam * diag_l + 1e-6
    Y = H_ff_inv[v.f_idx] @ H_fl  # (D, 6, 7)
    S = -v.by_pair.sum(np.swapaxes(H_fl[v.k1], 1, 2) @ Y[v.k2]).reshape(n_l, n_l, 7, 7)
    S[range(n_l), range(n_l)] += H_ll
    rhs = g_l - v.by_lm.sum((np.swapaxes(H_fl[free], 1, 2) @ x_f[v.f_idx[free], :, None])[..., 0])
    S2 = np.swapaxes(S, 1, 2).reshape(7 * n_l, 7 * n_l)
    x_l = np.zeros((n_l, 7))
    with contextlib.suppress(np.linalg.LinAlgError):  # singular: LM damps harder
        x_l[:] = np.linalg.solve(S2, rhs.reshape(-1)).reshape(n_l, 7)
    back = v.by_frame.sum((H_fl @ x_l[np.maximum(v.l_idx, 0), :, None])[..., 0])
    x_f -= (H_ff_inv @ back[..., None])[..., 0]
    return x_f, x_l


def bundle_adjust(st: GrowthState, fixed: set[int], iterations: int = 20) -> None:
    """Refine every placed frame and free landmark (pose and unknown size) of ``st``.

    Levenberg-Marquardt on the Huber cost of the whitened corner errors of all active views
    between placed frames and placed landmarks; the landmarks in ``fixed`` hold. Stops after
    ``iterations`` steps or when the cost no longer falls by 0.1 %.
    """
    mask = np.zeros(st.p.n_landmarks, dtype=bool)
    mask[list(fixed)] = True
    v = _Views(st, mask)
    if not len(v.dets):
        return
    Tb, TL, sizes = st.T_map_base, st.T_map_landmark, st.sizes
    r, z, J_f, J_l = _residuals(v, Tb, TL, sizes, jacobians=True)
    cost, w = _cost(r, z)
    lam = 1e-4
    for _ in range(iterations):
        x_f, x_l = _step(v, r, w, (J_f, J_l), lam)
        Tb_new = Tb.copy()
        Tb_new[v.frames] = _retract(Tb[v.frames], x_f)
        TL_new = TL.copy()
        sizes_new = sizes.copy()
        if len(v.lms):
            TL_new[v.lms] = _retract(TL[v.lms], x_l[:, :6])
            sizes_new[v.lms] = np.maximum(sizes[v.lms] + x_l[:, 6], 1e-3)
        r_new, z_new, _, _ = _residuals(v, Tb_new, TL_new, sizes_new, jacobians=False)
        cost_new, _ = _cost(r_new, z_new)
        if not np.isfinite(cost_new) or cost_new >= cost:
            lam *= 10.0
            if lam > 1e4:
                break
            continue
        done = cost - cost_new < 1e-3 * cost
        Tb, TL, sizes, cost, lam = Tb_new, TL_new, sizes_new, cost_new, max(lam / 10.0, 1e-7)
        if done:
            break
        r, z, J_f, J_l = _residuals(v, Tb, TL, sizes, jacobians=True)
        _, w = _cost(r, z)
    st.T_map_base[:] = Tb
    st.T_map_landmark[:] = TL
    st.sizes[:] = sizes
    for j in v.once:
        st.init_landmark(int(j))
