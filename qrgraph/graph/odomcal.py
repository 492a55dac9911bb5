"""Systematic odometry errors, estimated from a solved trajectory and taken out of the edges.

Wheel odometry is wrong in a systematic way: a wheel radius a little off scales every
distance, a track width a little off scales every turn, and a gyro or wheel imbalance adds a
yaw-rate bias. A per-step noise model treats these as independent from step to step, so
between two codes the odometry drags the frames along its own, consistently wrong, path.
:func:`estimate_odometry_calibration` fits the model of :class:`OdometryCalibration` to the
relative motions of a solution (where the codes have placed the frames), and
:func:`calibrated_problem` takes the fitted errors out of every odometry edge before the
next solve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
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


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryCalibration:
    """Systematic errors of the odometry, in the base frame.

    Measured translation = (1 + ``scale_error``) * true translation; measured yaw increment =
    (1 + ``yaw_scale_error``) * true yaw increment + ``yaw_rate_bias_rad_s`` * dt. Each has
    its 1-sigma; an error that is not significant (``applied`` false) is left in the edges.
    """

    scale_error: float
    scale_error_sigma: float
    yaw_scale_error: float
    yaw_scale_error_sigma: float
    yaw_rate_bias_rad_s: float
    yaw_rate_bias_sigma_rad_s: float
    edges: int
    applied: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """The summary's ``odometry_calibration`` entry."""
        return {
            "scale_error": self.scale_error,
            "scale_error_sigma": self.scale_error_sigma,
            "yaw_scale_error": self.yaw_scale_error,
            "yaw_scale_error_sigma": self.yaw_scale_error_sigma,
            "yaw_rate_bias_deg_s": math.degrees(self.yaw_rate_bias_rad_s),
            "yaw_rate_bias_sigma_deg_s": math.degrees(self.yaw_rate_bias_sigma_rad_s),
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
    yaw = yaws_of(R_true)
    dts = 1e-9 * (problem.frame_stamps_ns[j] - problem.frame_stamps_ns[i]).astype(np.float64)
    A = np.column_stack([yaw, dts])
    # the yaw's own sigma: the third of the rotation's (GTSAM's tangent order)
    turn, turn_sigma = _weighted_fit(A, yaws_of(T_meas[:, :3, :3]) - yaw, 1.0 / sigmas[:, 2] ** 2)
    applied = []
    if (
        float(np.sum(np.linalg.norm(t, axis=1))) >= MIN_DISTANCE_M
        and abs(scale[0]) > SIGNIFICANCE * scale_sigma[0]
    ):
        applied.append("scale")
    if float(np.sum(np.abs(yaw))) >= MIN_TURN_RAD and abs(turn[0]) > SIGNIFICANCE * turn_sigma[0]:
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
    yaw = yaws_of(T[:, :3, :3])
    turned = (yaw - bias * dt) / turn - yaw
    c, s = np.cos(turned), np.sin(turned)
    R_z = np.zeros((len(yaw), 3, 3))
    R_z[:, 0, 0], R_z[:, 0, 1], R_z[:, 1, 0], R_z[:, 1, 1], R_z[:, 2, 2] = c, -s, s, c, 1.0
    T[:, :3, :3] = R_z @ T[:, :3, :3]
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
    R_err = R_meas_t @ R_rel
    cos = np.clip((np.trace(R_err, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack(
        [
            R_err[:, 2, 1] - R_err[:, 1, 2],
            R_err[:, 0, 2] - R_err[:, 2, 0],
            R_err[:, 1, 0] - R_err[:, 0, 1],
        ],
        axis=1,
    )
    scale = np.where(angle > 1e-9, angle / np.maximum(2.0 * np.sin(angle), 1e-300), 0.5)
    rot = skew * scale[:, None]
    trans = np.einsum("nij,nj->ni", R_meas_t, t_rel - T_meas[:, :3, 3])
    whitened = np.concatenate([rot, trans], axis=1) / sigmas
    robust = np.sqrt(np.median(whitened**2, axis=0) / 0.455)
    return OdometryMisfit(rotation=robust[:3], translation=robust[3:], edges=len(sigmas))
