"""Systematic odometry errors, estimated from a solved trajectory and taken out of the edges.

Wheel odometry is wrong in a systematic way: a wheel radius a little off scales every
distance, a track width a little off scales every turn, and a gyro or wheel imbalance adds a
yaw-rate bias. A per-step noise model treats these as independent from step to step, so
between two codes the odometry drags the frames along its own, consistently wrong, path.
:func:`estimate_odometry_calibration` fits the model of :class:`OdometryCalibration` to the
relative motions of a solution (where the codes have placed the frames), and
:func:`calibrated_problem` takes the fitted errors out of every odometry edge before the
next solve.

The turn terms are fitted about the axis the odometry turns about (:func:`turn_axis`), not
about the base's z axis: a base frame that is a camera's optical frame (z forward, as in a
handheld or visual-inertial session) turns about its y axis. Fitted about an axis the motion
hardly turns about, the solution's noise in the small angles biases the scale negative. Where
the rotations spread over the axes, no turn axis is defined and the turn terms are left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import yaws_of

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

SIGNIFICANCE: Final = 3.0
"""An error is taken out of the odometry when its estimate exceeds this many sigmas."""
MIN_DISTANCE_M: Final = 1.0
"""Less travel than this (summed over the edges) leaves the scale unestimated."""
MIN_EDGES: Final = 10
"""Fewer odometry edges between frames that see a code leave the fit and the misfit unmade."""
MIN_TURN_RAD: Final = math.pi / 2
"""Less turning than this (summed over the edges) leaves the turn scale unestimated."""
MIN_TURN_AXIS_SHARE: Final = 0.8
"""The dominant axis must carry at least this share of the summed squared rotation angles of
the odometry edges to be the turn axis (``docs/accuracy.md``, "Odometry calibration")."""


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryCalibration:
    """Systematic errors of the odometry, in the base frame.

    Measured translation = (1 + ``scale_error``) * true translation; measured turn increment
    about ``turn_axis`` (3,) = (1 + ``yaw_scale_error``) * true turn increment +
    ``yaw_rate_bias_rad_s`` * dt. Each has its 1-sigma; an error that is not significant
    (``applied`` false) is left in the edges. With ``turn_axis_defined`` false (the rotations
    spread over the axes, ``turn_axis_share`` below :data:`MIN_TURN_AXIS_SHARE`) the turn
    terms are not fitted: they are 0 with an infinite sigma.
    """

    scale_error: float
    scale_error_sigma: float
    yaw_scale_error: float
    yaw_scale_error_sigma: float
    yaw_rate_bias_rad_s: float
    yaw_rate_bias_sigma_rad_s: float
    edges: int
    applied: tuple[str, ...]
    turn_axis: F64 = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    turn_axis_share: float = 1.0
    turn_axis_defined: bool = True

    def to_json(self) -> dict[str, Any]:
        """The summary's ``odometry_calibration`` entry (the turn terms null without an axis)."""
        defined = self.turn_axis_defined

        def turn(value: float) -> float | None:
            return value if defined else None

        return {
            "scale_error": self.scale_error,
            "scale_error_sigma": self.scale_error_sigma,
            "yaw_scale_error": turn(self.yaw_scale_error),
            "yaw_scale_error_sigma": turn(self.yaw_scale_error_sigma),
            "yaw_rate_bias_deg_s": turn(math.degrees(self.yaw_rate_bias_rad_s)),
            "yaw_rate_bias_sigma_deg_s": turn(math.degrees(self.yaw_rate_bias_sigma_rad_s)),
            "turn_axis": self.turn_axis.tolist(),
            "turn_axis_share": self.turn_axis_share,
            "turn_axis_defined": defined,
            "edges": self.edges,
            "applied": list(self.applied),
        }


def _weighted_fit(A: F64, b: F64, w: F64) -> tuple[F64, F64]:
    """Weighted least squares ``A x = b``: ``x`` and its sigmas (scaled by the fit's residuals)."""
    Aw = A * w[:, None]
    N = Aw.T @ A
    x = np.asarray(np.linalg.solve(N, Aw.T @ b), dtype=np.float64)
    r = b - A @ x
    dof = max(1, A.shape[0] - A.shape[1])
    variance = float(np.sum(w * r * r)) / dof
    return x, np.sqrt(np.diag(np.linalg.inv(N)) * variance)


def _rotation_vectors(R: F64) -> F64:
    """The rotation vectors (N, 3) of rotations ``R`` (N, 3, 3)."""
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack(
        [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1
    )
    scale = np.where(angle > 1e-9, angle / np.maximum(2.0 * np.sin(angle), 1e-300), 0.5)
    return np.asarray(skew * scale[:, None], dtype=np.float64)


def turn_axis(R: F64) -> tuple[F64, float]:
    """The axis (3,) rotations ``R`` (N, 3, 3) mostly turn about, and its share of the turning.

    The principal axis of the rotation vectors (the eigenvector of the largest eigenvalue of
    their scatter matrix), signed so that its largest component is positive (+z for a base
    with z up); the share is that eigenvalue over the trace, 1 for rotations about one axis
    and 1/3 for rotations spread evenly over the three.
    """
    r = _rotation_vectors(R)
    values, vectors = np.linalg.eigh(r.T @ r)
    total = float(np.sum(values))
    if not total > 0.0:
        return np.array([0.0, 0.0, 1.0]), 0.0
    axis = vectors[:, -1]
    axis = axis if axis[np.argmax(np.abs(axis))] > 0 else -axis
    return np.asarray(axis, dtype=np.float64), float(values[-1]) / total


def _axis_frame(axis: F64) -> F64:
    """A rotation (3, 3) whose third column is ``axis`` (the identity for +z)."""
    if np.array_equal(axis, [0.0, 0.0, 1.0]):
        return np.eye(3)
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    x = np.cross(helper, axis)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(axis, x), axis], axis=1)


def _turns_about(R: F64, Q: F64) -> F64:
    """The turn angles (N,) of rotations ``R`` (N, 3, 3) about the third column of ``Q``."""
    return yaws_of(np.einsum("ki,nkl,lj->nij", Q, R, Q))


def _seen_motions(problem: Problem, T_map_base: F64) -> tuple[I64, I64, F64, F64, F64, F64] | None:
    """The odometry edges whose two frames both see a code, against ``T_map_base`` (F, 4, 4).

    ``(i, j, T_meas, sigmas, R_rel, t_rel)``: frame indices (N,), the measured motions
    (N, 4, 4) and their sigmas (N, 6), and the solution's relative rotations ``R_i^T R_j``
    (N, 3, 3) and translations in frame i (N, 3). None with fewer than :data:`MIN_EDGES`.
    """
    seen = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    edges = [e for e in problem.odometry if seen[e.i] and seen[e.j]]
    if len(edges) < MIN_EDGES:
        return None
    i = np.array([e.i for e in edges], dtype=np.int64)
    j = np.array([e.j for e in edges], dtype=np.int64)
    T_meas = np.array([e.T_bi_bj for e in edges])
    sigmas = np.array([e.sigmas for e in edges])
    R_i, R_j = T_map_base[i, :3, :3], T_map_base[j, :3, :3]
    R_rel = np.einsum("nki,nkj->nij", R_i, R_j)
    t_rel = np.einsum("nki,nk->ni", R_i, T_map_base[j, :3, 3] - T_map_base[i, :3, 3])
    return i, j, T_meas, sigmas, R_rel, t_rel


def estimate_odometry_calibration(problem: Problem, T_map_base: F64) -> OdometryCalibration | None:
    """Fit the odometry's systematic errors to the relative motions of ``T_map_base`` (F, 4, 4).

    None with fewer than :data:`MIN_EDGES` odometry edges between frames that see a code.
    """
    motions = _seen_motions(problem, T_map_base)
    if motions is None:
        return None
    i, j, T_meas, sigmas, R_true, t = motions
    m = T_meas[:, :3, 3]
    w_t = (1.0 / sigmas[:, 3:] ** 2).reshape(-1)  # x, y, z of each edge
    scale, scale_sigma = _weighted_fit(t.reshape(-1, 1), (m - t).reshape(-1), w_t)
    applied = []
    if (
        float(np.sum(np.linalg.norm(t, axis=1))) >= MIN_DISTANCE_M
        and abs(scale[0]) > SIGNIFICANCE * scale_sigma[0]
    ):
        applied.append("scale")
    axis, share = turn_axis(T_meas[:, :3, :3])
    defined = share >= MIN_TURN_AXIS_SHARE
    turn, turn_sigma = np.zeros(2), np.full(2, math.inf)
    if defined:
        Q = _axis_frame(axis)
        angle = _turns_about(R_true, Q)
        dts = 1e-9 * (problem.frame_stamps_ns[j] - problem.frame_stamps_ns[i]).astype(np.float64)
        # the turn's own sigma: the rotation's (GTSAM's tangent order) along the axis
        w = 1.0 / ((sigmas[:, :3] * axis) ** 2).sum(axis=1)
        A = np.column_stack([angle, dts])
        turn, turn_sigma = _weighted_fit(A, _turns_about(T_meas[:, :3, :3], Q) - angle, w)
        if (
            float(np.sum(np.abs(angle))) >= MIN_TURN_RAD
            and abs(turn[0]) > SIGNIFICANCE * turn_sigma[0]
        ):
            applied.append("yaw_scale")
        if abs(turn[1]) > SIGNIFICANCE * turn_sigma[1]:
            applied.append("yaw_rate_bias")
    return OdometryCalibration(
        scale_error=float(scale[0]),
        scale_error_sigma=float(scale_sigma[0]),
        yaw_scale_error=float(turn[0]),
        yaw_scale_error_sigma=float(turn_sigma[0]),
        yaw_rate_bias_rad_s=float(turn[1]),
        yaw_rate_bias_sigma_rad_s=float(turn_sigma[1]),
        edges=len(i),
        applied=tuple(applied),
        turn_axis=axis,
        turn_axis_share=share,
        turn_axis_defined=defined,
    )


def calibrated_problem(problem: Problem, calibration: OdometryCalibration) -> Problem:
    """``problem`` with the applied errors of ``calibration`` taken out of its odometry edges."""
    scale = 1.0 + calibration.scale_error if "scale" in calibration.applied else 1.0
    turn = 1.0 + calibration.yaw_scale_error if "yaw_scale" in calibration.applied else 1.0
    bias = calibration.yaw_rate_bias_rad_s if "yaw_rate_bias" in calibration.applied else 0.0
    if not problem.odometry:
        return problem
    i = np.array([e.i for e in problem.odometry])
    j = np.array([e.j for e in problem.odometry])
    T = np.array([e.T_bi_bj for e in problem.odometry])
    dt = 1e-9 * (problem.frame_stamps_ns[j] - problem.frame_stamps_ns[i]).astype(np.float64)
    Q = _axis_frame(calibration.turn_axis)
    yaw = _turns_about(T[:, :3, :3], Q)
    turned = (yaw - bias * dt) / turn - yaw
    c, s = np.cos(turned), np.sin(turned)
    R_z = np.zeros((len(yaw), 3, 3))
    R_z[:, 0, 0], R_z[:, 0, 1], R_z[:, 1, 0], R_z[:, 1, 1], R_z[:, 2, 2] = c, -s, s, c, 1.0
    T[:, :3, :3] = Q @ R_z @ Q.T @ T[:, :3, :3]  # about the turn axis, in frame i
    T[:, :3, 3] /= scale
    edges = [e._replace(T_bi_bj=T_e) for e, T_e in zip(problem.odometry, T, strict=True)]
    return replace(problem, odometry=tuple(edges))


MISFIT_FACTOR: Final = 3.0
"""Odometry residuals this many times their sigmas (robust RMS) contradict its noise model."""


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryMisfit:
    """How far the odometry's relative motions are from a solved trajectory's, in sigmas.

    ``rotation`` and ``translation`` (3,) are robust RMS values of the whitened residuals per
    axis of the base frame (x, y, z): ``sqrt(median(e^2) / 0.455)``, about 1 where the noise
    model fits, over the ``edges`` edges whose two frames both see a code.
    """

    rotation: F64
    translation: F64
    edges: int

    @property
    def factor(self) -> float:
        """The largest of the six robust RMS values."""
        return float(max(np.max(self.rotation), np.max(self.translation)))

    def to_json(self) -> dict[str, Any]:
        """The summary's ``odometry_misfit`` entry (each ``*_rms_sigmas`` list: x, y, z)."""
        return {
            "rotation_rms_sigmas": self.rotation.tolist(),
            "translation_rms_sigmas": self.translation.tolist(),
            "edges": self.edges,
            "flagged": self.factor >= MISFIT_FACTOR,
        }


def odometry_misfit(problem: Problem, T_map_base: F64) -> OdometryMisfit | None:
    """The odometry's whitened residuals against ``T_map_base`` (F, 4, 4), robustly summed.

    Only edges between two frames that see a code count: there the codes, not the odometry,
    place both ends. None with fewer than :data:`MIN_EDGES` such edges.
    """
    motions = _seen_motions(problem, T_map_base)
    if motions is None:
        return None
    _, _, T_meas, sigmas, R_rel, t_rel = motions
    R_meas_t = np.transpose(T_meas[:, :3, :3], (0, 2, 1))
    rot = _rotation_vectors(R_meas_t @ R_rel)
    trans = np.einsum("nij,nj->ni", R_meas_t, t_rel - T_meas[:, :3, 3])
    whitened = np.concatenate([rot, trans], axis=1) / sigmas
    robust = np.sqrt(np.median(whitened**2, axis=0) / 0.455)
    return OdometryMisfit(rotation=robust[:3], translation=robust[3:], edges=len(sigmas))
