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

from qrgraph.geometry import invert_T, rot_z, yaw_of

if TYPE_CHECKING:
    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]

SIGNIFICANCE: Final = 3.0
"""An error is taken out of the odometry when its estimate exceeds this many sigmas."""
MIN_DISTANCE_M: Final = 1.0
"""Less travel than this (summed over the edges) leaves the scale unestimated."""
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


def estimate_odometry_calibration(problem: Problem, T_map_base: F64) -> OdometryCalibration | None:
    """Fit the odometry's systematic errors to the relative motions of ``T_map_base`` (F, 4, 4).

    None when the problem has fewer than 10 odometry edges.
    """
    seen = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    edges = [e for e in problem.odometry if seen[e.i] and seen[e.j]]
    if len(edges) < 10:
        return None
    stamps = problem.frame_stamps_ns
    true_t, meas_t, sig_t, true_yaw, meas_yaw, dt, sig_r = [], [], [], [], [], [], []
    for edge in edges:
        T_true = invert_T(T_map_base[edge.i]) @ T_map_base[edge.j]
        true_t.append(T_true[:3, 3])
        meas_t.append(edge.T_bi_bj[:3, 3])
        sig_t.append(edge.sigmas[3])
        true_yaw.append(yaw_of(T_true[:3, :3]))
        meas_yaw.append(yaw_of(edge.T_bi_bj[:3, :3]))
        sig_r.append(edge.sigmas[0])
        dt.append(1e-9 * float(stamps[edge.j] - stamps[edge.i]))
    t, m = np.asarray(true_t), np.asarray(meas_t)
    w_t = np.repeat(1.0 / np.asarray(sig_t) ** 2, 3)
    scale, scale_sigma = _weighted_fit(t.reshape(-1, 1), (m - t).reshape(-1), w_t)
    yaw, dts = np.asarray(true_yaw), np.asarray(dt)
    A = np.column_stack([yaw, dts])
    turn, turn_sigma = _weighted_fit(A, np.asarray(meas_yaw) - yaw, 1.0 / np.asarray(sig_r) ** 2)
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
        edges=len(edges),
        applied=tuple(applied),
    )


def calibrated_problem(problem: Problem, calibration: OdometryCalibration) -> Problem:
    """``problem`` with the applied errors of ``calibration`` taken out of its odometry edges."""
    scale = 1.0 + calibration.scale_error if "scale" in calibration.applied else 1.0
    turn = 1.0 + calibration.yaw_scale_error if "yaw_scale" in calibration.applied else 1.0
    bias = calibration.yaw_rate_bias_rad_s if "yaw_rate_bias" in calibration.applied else 0.0
    stamps = problem.frame_stamps_ns
    edges = []
    for edge in problem.odometry:
        dt = 1e-9 * float(stamps[edge.j] - stamps[edge.i])
        yaw = yaw_of(edge.T_bi_bj[:3, :3])
        T = edge.T_bi_bj.copy()
        T[:3, :3] = rot_z((yaw - bias * dt) / turn - yaw) @ T[:3, :3]
        T[:3, 3] = T[:3, 3] / scale
        edges.append(edge._replace(T_bi_bj=T))
    return replace(problem, odometry=tuple(edges))
