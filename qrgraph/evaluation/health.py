"""What a deployment engineer asks of a session, as pure functions on records (numpy only).

- :func:`compare_online`: the robot's online pose stream against the refined trajectory
  (error over time, RMSE, heading, worst segments). The refined trajectory is sampled at the
  online stamps by :func:`refined_at`, bridging between refined frames with odometry.
- :func:`landmark_health`: per landmark, its payload or map facts against what the images
  alone say of it (a leave-one-out estimate without that landmark's prior), with flags.
- :func:`corner_residuals`, :func:`calibration_suspicion`: corner reprojection residuals,
  and whether they grow toward the image border.
- :func:`coverage_gaps`: where and how long no code was in view.
- :func:`odometry_jumps`: odometry steps faster than a robot drives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from qrgraph.errors import require_positive
from qrgraph.evaluation.evaluate import evaluate_trajectories
from qrgraph.geometry import (
    interpolate_T,
    invert_T,
    landmark_corners,
    matrix_to_quat_xyzw,
    project_points,
    quats_xyzw_to_matrices,
)
from qrgraph.types import Trajectory

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from qrgraph.graph.observations import Problem
    from qrgraph.graph.solve import Solution
    from qrgraph.types import CameraCalibration

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

NS_PER_S: Final = 1_000_000_000

FLAGS: Final = (
    "moved",
    "size_mismatch",
    "never_seen",
    "few_views",
    "one_side",
    "high_reprojection",
    "not_checked",
)
"""Landmark flags, in report order. ``not_checked``: the images alone could not place it."""


@dataclass(frozen=True, slots=True, kw_only=True)
class AuditSettings:
    """Thresholds of the audit.

    A label is ``moved`` when its payload/map position is off the images' leave-one-out
    estimate by more than ``moved_nsigma`` combined sigmas **and** more than ``moved_min_m``.
    ``size_mismatch`` likewise with ``size_nsigma`` and ``size_min_fraction`` of the size.
    ``few_views`` below ``few_views`` detections, ``one_side`` when all views come from
    within ``one_side_deg``; ``high_reprojection`` above ``high_residual_px`` RMS.
    """

    moved_min_m: float = 0.10
    moved_nsigma: float = 3.0
    size_min_fraction: float = 0.05
    size_nsigma: float = 3.0
    few_views: int = 3
    one_side_deg: float = 5.0
    high_residual_px: float = 2.0
    coverage_gap_s: float = 1.0
    segment_s: float = 2.0
    worst_segments: int = 3
    max_bridge_s: float = 5.0
    odometry_jump_m_s: float = 3.0

    def __post_init__(self) -> None:
        flags = {"moved_min_m": "--moved-min-m", "high_residual_px": "--high-residual-px"}
        for name in self.__dataclass_fields__:
            flag = f" ({flags[name]})" if name in flags else ""
            require_positive(f"audit threshold {name}{flag}", getattr(self, name))


# --------------------------------------------------------------------------- online poses


def _trajectory_T(trajectory: Trajectory) -> F64:
    """Poses (N, 4, 4) of a trajectory."""
    T = np.tile(np.eye(4), (len(trajectory), 1, 1))
    T[:, :3, :3] = quats_xyzw_to_matrices(trajectory.orientations_quat_xyzw)
    T[:, :3, 3] = trajectory.positions_xyz
    return T


def refined_at(
    refined: Trajectory,
    stamps_ns: npt.ArrayLike,
    *,
    odometry: Trajectory | None = None,
    max_bridge_ns: int = 5 * NS_PER_S,
) -> tuple[F64, npt.NDArray[np.bool_]]:
    """``T_map_base`` (N, 4, 4) of the refined trajectory at ``stamps_ns`` (N,), and validity.

    Between two refined frames the pose is the odometry's motion from each end, blended
    linearly in time (``T_map_base(t_i) @ T_odom_base(t_i)^-1 @ T_odom_base(t)``); without
    odometry it is interpolated. Stamps outside the refined span, in a gap longer than
    ``max_bridge_ns``, or outside the odometry are invalid (NaN poses).
    """
    query = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    out = np.full((query.size, 4, 4), np.nan)
    valid = np.zeros(query.size, dtype=bool)
    if len(refined) == 0:
        return out, valid
    ts = refined.stamps_ns
    T_r = _trajectory_T(refined)
    bridged = odometry is not None and len(odometry) >= 2
    if odometry is not None and bridged:  # the odometry at every stamp needed, in two calls
        T_o_query, T_o_refined = odometry.poses_at(query), odometry.poses_at(ts)
    for n, t in enumerate(query.tolist()):
        if t < ts[0] or t > ts[-1]:
            continue
        k = min(int(np.searchsorted(ts, t, side="right")) - 1, len(ts) - 1)
        if int(ts[k]) == t or k == len(ts) - 1:
            out[n], valid[n] = T_r[k], True
            continue
        t0, t1 = int(ts[k]), int(ts[k + 1])
        if t1 - t0 > max_bridge_ns:
            continue
        alpha = (t - t0) / (t1 - t0)
        if not bridged or odometry is None:
            out[n], valid[n] = interpolate_T(T_r[k], T_r[k + 1], alpha), True
            continue
        o, o0, o1 = T_o_query[n], T_o_refined[k], T_o_refined[k + 1]
        if np.isnan(o[0, 0] + o0[0, 0] + o1[0, 0]):
            continue
        Ta = T_r[k] @ invert_T(o0) @ o
        Tb = T_r[k + 1] @ invert_T(o1) @ o
        out[n], valid[n] = interpolate_T(Ta, Tb, alpha), True
    return out, valid


@dataclass(frozen=True, slots=True, kw_only=True)
class ErrorSegment:
    """A window of the online stream with its largest errors."""

    start_ns: int
    end_ns: int
    rms_m: float
    max_m: float
    heading_max_deg: float

    def to_json(self) -> dict[str, Any]:
        """JSON-ready data."""
        return {
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": (self.end_ns - self.start_ns) / NS_PER_S,
            "rms_m": self.rms_m,
            "max_m": self.max_m,
            "heading_max_deg": self.heading_max_deg,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class OnlineComparison:
    """One online pose topic against the refined trajectory.

    ``stamps_ns`` (N,) are the compared online stamps, ``errors_m`` (N,) the position errors
    and ``heading_errors_deg`` (N,) signed yaw errors (online minus refined);
    ``positions_xyz`` (N, 3) the online positions and ``refined_xyz`` (N, 3) the refined ones.
    """

    topic: str
    pose_count: int
    stamps_ns: I64
    errors_m: F64
    heading_errors_deg: F64
    positions_xyz: F64
    refined_xyz: F64
    position_rmse_m: float
    position_max_m: float
    heading_rmse_deg: float
    worst_segments: tuple[ErrorSegment, ...]
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The ``online`` entry of ``audit.json``."""
        return {
            "topic": self.topic,
            "pose_count": self.pose_count,
            "compared_count": int(self.stamps_ns.size),
            "position_rmse_m": _num(self.position_rmse_m),
            "position_mean_m": float(np.mean(self.errors_m)) if self.errors_m.size else None,
            "position_max_m": _num(self.position_max_m),
            "heading_rmse_deg": _num(self.heading_rmse_deg),
            "worst_segments": [s.to_json() for s in self.worst_segments],
            "notes": list(self.notes),
            "errors": {
                "stamps_ns": self.stamps_ns.tolist(),
                "position_m": [round(float(e), 6) for e in self.errors_m],
                "heading_deg": [round(float(e), 4) for e in self.heading_errors_deg],
            },
        }


def _worst_segments(
    stamps_ns: I64, errors_m: F64, heading_deg: F64, window_ns: int, count: int
) -> tuple[ErrorSegment, ...]:
    """The ``count`` non-overlapping windows of ``window_ns`` with the highest RMS error."""
    if stamps_ns.size == 0:
        return ()
    candidates = []
    for i in range(stamps_ns.size):
        j = int(np.searchsorted(stamps_ns, stamps_ns[i] + window_ns, side="right"))
        e = errors_m[i:j]
        candidates.append((float(np.sqrt(np.mean(e * e))), i, j))
    candidates.sort(key=lambda c: -c[0])
    chosen: list[ErrorSegment] = []
    for rms, i, j in candidates:
        start, end = int(stamps_ns[i]), int(stamps_ns[j - 1])
        if any(not (end < s.start_ns or start > s.end_ns) for s in chosen):
            continue
        chosen.append(
            ErrorSegment(
                start_ns=start,
                end_ns=end,
                rms_m=rms,
                max_m=float(np.max(errors_m[i:j])),
                heading_max_deg=float(np.max(np.abs(heading_deg[i:j]))),
            )
        )
        if len(chosen) == count:
            break
    return tuple(chosen)


def compare_online(
    topic: str,
    online: Trajectory,
    refined: Trajectory,
    *,
    odometry: Trajectory | None = None,
    settings: AuditSettings | None = None,
) -> OnlineComparison:
    """Errors of ``online`` (map -> base) against the refined trajectory, at online stamps.

    Uses :func:`~qrgraph.evaluation.evaluate.evaluate_trajectories` (no alignment) on the online
    poses and the refined poses sampled at their stamps by :func:`refined_at`.
    """
    settings = settings or AuditSettings()
    T_ref, valid = refined_at(
        refined,
        online.stamps_ns,
        odometry=odometry,
        max_bridge_ns=int(settings.max_bridge_s * NS_PER_S),
    )
    notes = []
    outside = int(np.count_nonzero(~valid))
    if outside:
        notes.append(
            f"{outside} of {len(online)} online poses fall outside the refined trajectory (before"
            f" its first or after its last frame, or in a gap over {settings.max_bridge_s:g} s)"
        )
    empty = np.zeros(0)
    if not np.any(valid):
        return OnlineComparison(
            topic=topic,
            pose_count=len(online),
            stamps_ns=np.zeros(0, dtype=np.int64),
            errors_m=empty,
            heading_errors_deg=empty,
            positions_xyz=np.zeros((0, 3)),
            refined_xyz=np.zeros((0, 3)),
            position_rmse_m=math.nan,
            position_max_m=math.nan,
            heading_rmse_deg=math.nan,
            worst_segments=(),
            notes=(*notes, "no online pose could be compared"),
        )
    stamps = online.stamps_ns[valid]
    estimate = Trajectory(
        frame_id=online.frame_id,
        child_frame_id=online.child_frame_id,
        stamps_ns=stamps,
        positions_xyz=online.positions_xyz[valid],
        orientations_quat_xyzw=online.orientations_quat_xyzw[valid],
    )
    reference = Trajectory(
        frame_id=refined.frame_id,
        child_frame_id=refined.child_frame_id,
        stamps_ns=stamps,
        positions_xyz=T_ref[valid, :3, 3].copy(),
        orientations_quat_xyzw=np.stack([matrix_to_quat_xyzw(T[:3, :3]) for T in T_ref[valid]]),
    )
    ev = evaluate_trajectories(estimate, reference, align="none", max_diff_ns=0)
    errors = ev.ate_errors_m
    heading = ev.heading_errors_deg
    return OnlineComparison(
        topic=topic,
        pose_count=len(online),
        stamps_ns=stamps,
        errors_m=errors,
        heading_errors_deg=heading,
        positions_xyz=estimate.positions_xyz,
        refined_xyz=reference.positions_xyz,
        position_rmse_m=ev.ate_m.rmse,
        position_max_m=ev.ate_m.max,
        heading_rmse_deg=float(np.sqrt(np.mean(heading * heading))),
        worst_segments=_worst_segments(
            stamps,
            errors,
            heading,
            int(settings.segment_s * NS_PER_S),
            settings.worst_segments,
        ),
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------- landmarks


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkEvidence:
    """What is known of one landmark, gathered by the audit chain.

    ``stated_position_m`` (3,) is the payload or map position (NaN on axes it does not
    state) with ``stated_sigma_m`` (3,) its 1-sigma (rounding of the print); ``stated_size_m``
    the printed size. ``refined_*`` is the refine solution (which the stated facts pull);
    ``free_position_m`` / ``free_sigma_m`` the leave-one-out estimate without the landmark's
    position prior, ``free_size_m`` / ``free_size_sigma_m`` without its size (None when not
    computed, for example when the images alone cannot place it).
    ``view_dirs_landmark`` (V, 3) are unit vectors from the landmark to the camera of each
    view, in the landmark frame.
    """

    landmark_id: str
    source: str | None
    stated_position_m: F64 | None
    stated_sigma_m: F64 | None
    stated_size_m: float | None
    refined_position_m: F64 | None
    refined_sigma_m: float | None
    refined_size_m: float | None
    observations: int
    reprojection_rms_px: float | None
    free_position_m: F64 | None = None
    free_sigma_m: float | None = None
    free_size_m: float | None = None
    free_size_sigma_m: float | None = None
    view_dirs_landmark: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    solver_flags: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkHealth:
    """One landmark's flags and the numbers behind them (``to_json`` is its audit entry)."""

    landmark_id: str
    flags: tuple[str, ...]
    numbers: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        """The ``landmarks`` entry of ``audit.json``."""
        return {"id": self.landmark_id, "flags": list(self.flags), **self.numbers}


def _vec(v: F64 | None) -> list[float | None] | None:
    if v is None:
        return None
    return [None if not math.isfinite(float(x)) else float(x) for x in v]


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def view_spread_deg(view_dirs: F64) -> float:
    """Largest angle (deg) between two viewing directions (V, 3); 0 for fewer than two."""
    d = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
    if d.shape[0] < 2:
        return 0.0
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    cos = np.clip(d @ d.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(np.min(cos))))


class MovedTest(NamedTuple):
    """A stated position against the images' estimate: offset (3,), distance, sigma, ratio."""

    offset_m: F64
    distance_m: float
    sigma_m: float
    nsigma: float

    def exceeds(self, settings: AuditSettings) -> bool:
        """Beyond ``moved_nsigma`` sigmas and beyond ``moved_min_m``."""
        return self.distance_m > settings.moved_min_m and self.nsigma > settings.moved_nsigma


def moved_test(
    stated_m: F64, stated_sigma_m: F64 | None, free_m: F64, free_sigma_m: float | None
) -> MovedTest:
    """Offset of the images' position ``free_m`` (3,) from the stated one (NaN: unstated axis).

    The sigma combines the estimate's (largest axis, so the ratio is conservative) and the
    stated one's (the print's rounding).
    """
    axes = np.isfinite(stated_m)
    offset = np.where(axes, free_m - np.nan_to_num(stated_m), 0.0)
    distance = float(np.linalg.norm(offset))
    stated_sig = 0.0
    if stated_sigma_m is not None:
        sig = np.where(axes, stated_sigma_m, 0.0)
        stated_sig = float(np.max(np.where(np.isfinite(sig), sig, 0.0)))
    sigma = math.hypot(free_sigma_m or 0.0, stated_sig)
    return MovedTest(
        offset_m=offset,
        distance_m=distance,
        sigma_m=sigma,
        nsigma=distance / sigma if sigma > 0 else math.inf,
    )


def landmark_health(evidence: LandmarkEvidence, settings: AuditSettings) -> LandmarkHealth:
    """Flags of one landmark from its :class:`LandmarkEvidence` (see :class:`AuditSettings`)."""
    e = evidence
    flags: list[str] = []
    numbers: dict[str, Any] = {
        "source": e.source,
        "observations": e.observations,
        "reprojection_rms_px": _num(e.reprojection_rms_px),
        "stated_position_m": _vec(e.stated_position_m),
        "stated_size_m": _num(e.stated_size_m),
        "refined_position_m": _vec(e.refined_position_m),
        "refined_sigma_m": _num(e.refined_sigma_m),
        "refined_size_m": _num(e.refined_size_m),
        "images_position_m": _vec(e.free_position_m),
        "images_sigma_m": _num(e.free_sigma_m),
        "images_size_m": _num(e.free_size_m),
        "images_size_sigma_m": _num(e.free_size_sigma_m),
        "solver_flags": list(e.solver_flags),
        "notes": list(e.notes),
    }
    if e.observations == 0:
        flags.append("never_seen")
    else:
        spread = view_spread_deg(e.view_dirs_landmark)
        numbers["view_spread_deg"] = spread
        if e.observations < settings.few_views:
            flags.append("few_views")
        if spread < settings.one_side_deg:
            flags.append("one_side")
    if e.stated_position_m is not None and e.free_position_m is not None:
        test = moved_test(e.stated_position_m, e.stated_sigma_m, e.free_position_m, e.free_sigma_m)
        numbers["moved_offset_m"] = _vec(test.offset_m)
        numbers["moved_distance_m"] = test.distance_m
        numbers["moved_sigma_m"] = test.sigma_m
        numbers["moved_nsigma"] = _num(test.nsigma)
        if test.exceeds(settings):
            flags.append("moved")
    elif e.stated_position_m is not None and e.observations > 0:
        flags.append("not_checked")
    if e.stated_size_m is not None and e.free_size_m is not None:
        diff = e.free_size_m - e.stated_size_m
        sigma = e.free_size_sigma_m or 0.0
        nsigma = abs(diff) / sigma if sigma > 0 else math.inf
        numbers["size_difference_m"] = diff
        numbers["size_nsigma"] = _num(nsigma)
        if abs(diff) > settings.size_min_fraction * e.stated_size_m and nsigma > (
            settings.size_nsigma
        ):
            flags.append("size_mismatch")
    rms = e.reprojection_rms_px
    if rms is not None and math.isfinite(rms) and rms > settings.high_residual_px:
        flags.append("high_reprojection")
    return LandmarkHealth(
        landmark_id=e.landmark_id,
        flags=tuple(f for f in FLAGS if f in flags),
        numbers=numbers,
    )


# --------------------------------------------------------------------------- residuals


@dataclass(frozen=True, slots=True, kw_only=True)
class CornerResiduals:
    """Corner reprojection residuals of the used detections.

    ``landmark_ids`` and ``cameras`` (D,) per detection; ``measured_px`` and ``residual_px``
    (D, 4, 2), residual = measured - projected; ``radius_norm`` (D, 4) the measured corner's
    distance from the principal point over the largest such distance in its image (0..1).
    """

    landmark_ids: tuple[str, ...]
    cameras: tuple[str, ...]
    measured_px: F64
    residual_px: F64
    radius_norm: F64

    @property
    def magnitude_px(self) -> F64:
        """Residual lengths (D, 4) in pixels."""
        return np.asarray(np.linalg.norm(self.residual_px, axis=2))


def corner_residuals(
    detections: Sequence[tuple[str, str, F64]],
    T_map_cam: F64,
    T_map_landmark: Mapping[str, F64],
    size_m: Mapping[str, float],
    calibrations: Mapping[str, CameraCalibration],
) -> CornerResiduals:
    """Residuals of ``detections`` (landmark id, camera, corners (4, 2) px) at the solution.

    ``T_map_cam`` (D, 4, 4) is the camera pose of each detection.
    """
    D = len(detections)
    measured = np.array([d[2] for d in detections], dtype=np.float64).reshape(D, 4, 2)
    residual = np.zeros((D, 4, 2))
    radius = np.zeros((D, 4))
    T_l = np.array([T_map_landmark[d[0]] for d in detections], dtype=np.float64).reshape(D, 4, 4)
    T_c = np.asarray(T_map_cam, dtype=np.float64).reshape(D, 4, 4)
    R_cl = np.einsum("dki,dkj->dij", T_c[:, :3, :3], T_l[:, :3, :3])  # R_map_cam^T R_map_lm
    t_cl = np.einsum("dki,dk->di", T_c[:, :3, :3], T_l[:, :3, 3] - T_c[:, :3, 3])
    sizes = np.array([size_m[d[0]] for d in detections], dtype=np.float64)
    p_landmark = sizes[:, None, None] * landmark_corners(1.0)[None]
    p_cam = np.einsum("dij,dkj->dki", R_cl, p_landmark) + t_cl[:, None, :]
    cams = np.array([d[1] for d in detections], dtype=object)
    for name in sorted(set(cams.tolist())):
        sel = cams == name
        cal = calibrations[name]
        uv = project_points(p_cam[sel].reshape(-1, 3), cal.K, cal.distortion_model, cal.D)
        residual[sel] = measured[sel] - uv.reshape(-1, 4, 2)
        c = np.array([cal.cx, cal.cy])
        w, h = cal.width_px - 1, cal.height_px - 1
        image_corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
        r_max = float(np.max(np.linalg.norm(image_corners - c, axis=1)))
        radius[sel] = np.linalg.norm(measured[sel] - c, axis=2) / r_max
    return CornerResiduals(
        landmark_ids=tuple(d[0] for d in detections),
        cameras=tuple(d[1] for d in detections),
        measured_px=measured,
        residual_px=residual,
        radius_norm=radius,
    )


def calibration_suspicion(residuals: CornerResiduals) -> dict[str, Any]:
    """Whether corner residuals grow toward the image border (a distortion-model symptom).

    Compares the median residual of corners beyond 60 % of the image radius with that of
    corners within 35 %: ``suspect`` when the outer median is over 2x the inner one and over
    1 px. Needs 8 corners in each ring.
    """
    mag = residuals.magnitude_px.reshape(-1)
    r = residuals.radius_norm.reshape(-1)
    inner, outer = mag[r < 0.35], mag[r > 0.6]
    out: dict[str, Any] = {
        "inner_corners": int(inner.size),
        "outer_corners": int(outer.size),
        "inner_median_px": float(np.median(inner)) if inner.size else None,
        "outer_median_px": float(np.median(outer)) if outer.size else None,
        "suspect": False,
    }
    if inner.size >= 8 and outer.size >= 8:
        ratio = float(np.median(outer) / max(float(np.median(inner)), 1e-9))
        out["ratio"] = ratio
        out["suspect"] = bool(ratio > 2.0 and float(np.median(outer)) > 1.0)
        if inner.size > 1 and outer.size > 1:
            slope = np.polyfit(r, mag, 1)[0]
            out["slope_px_per_radius"] = float(slope)
    else:
        out["note"] = "too few corners near the centre or the border to judge"
    return out


# --------------------------------------------------------------------------- coverage, odometry


def coverage_gaps(
    frame_stamps_ns: npt.ArrayLike,
    seen_stamps_ns: npt.ArrayLike,
    *,
    min_gap_s: float,
    positions_at: Mapping[int, F64] | None = None,
) -> dict[str, Any]:
    """Stretches of the session's frames where no code was in view, longer than ``min_gap_s``.

    ``frame_stamps_ns`` are all camera frames, ``seen_stamps_ns`` the frames with a used
    detection; ``positions_at`` gives refined positions (3,) at seen stamps, to say where.
    """
    frames = np.unique(np.asarray(frame_stamps_ns, dtype=np.int64))
    seen = np.unique(np.asarray(seen_stamps_ns, dtype=np.int64))
    gaps: list[dict[str, Any]] = []
    if frames.size == 0:
        return {"frames": 0, "frames_with_code": 0, "gaps": gaps, "longest_gap_s": 0.0}
    bounds = np.concatenate([[frames[0]], seen, [frames[-1]]])
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        duration = (b - a) / NS_PER_S
        if duration <= min_gap_s:
            continue
        inside = int(np.count_nonzero((frames > a) & (frames < b)))
        gap: dict[str, Any] = {
            "start_ns": a,
            "end_ns": b,
            "duration_s": duration,
            "frames_without_code": inside,
        }
        if positions_at is not None:
            pa, pb = positions_at.get(a), positions_at.get(b)
            gap["from_position_m"] = _vec(pa)
            gap["to_position_m"] = _vec(pb)
        gaps.append(gap)
    total = (frames[-1] - frames[0]) / NS_PER_S
    blind = sum(g["duration_s"] for g in gaps)
    return {
        "frames": int(frames.size),
        "frames_with_code": int(np.count_nonzero(np.isin(frames, seen))),
        "first_frame_ns": int(frames[0]),
        "session_s": float(total),
        "time_without_code_s": float(blind),
        "fraction_without_code": float(blind / total) if total > 0 else 0.0,
        "longest_gap_s": float(max((g["duration_s"] for g in gaps), default=0.0)),
        "min_gap_s": min_gap_s,
        "gaps": gaps,
    }


def odometry_jumps(odometry: Trajectory, *, max_speed_m_s: float) -> list[dict[str, Any]]:
    """Odometry steps implying a speed over ``max_speed_m_s`` (a jump or a reset)."""
    if len(odometry) < 2:
        return []
    dt = np.diff(odometry.stamps_ns) / NS_PER_S
    step = np.linalg.norm(np.diff(odometry.positions_xyz, axis=0), axis=1)
    speed = np.where(dt > 0, step / np.maximum(dt, 1e-12), np.inf)
    return [
        {
            "stamp_ns": int(odometry.stamps_ns[k + 1]),
            "step_m": float(step[k]),
            "dt_s": float(dt[k]),
            "speed_m_s": _num(float(speed[k])),
        }
        for k in np.flatnonzero(speed > max_speed_m_s)
    ]


def solution_residuals(problem: Problem, solution: Solution) -> CornerResiduals:
    """Corner residuals of every detection of ``problem`` at ``solution`` (outliers included)."""
    index = {lid: j for j, lid in enumerate(solution.landmark_ids)}
    T_base_cam = np.array(
        [problem.cameras[d.camera].T_base_cam for d in problem.detections], dtype=np.float64
    ).reshape(-1, 4, 4)
    return corner_residuals(
        [(d.landmark_id, d.camera, d.corners_px) for d in problem.detections],
        solution.T_map_base[problem.det_frame] @ T_base_cam,
        {lid: solution.T_map_landmark[j] for lid, j in index.items()},
        {lid: float(solution.size_m[j]) for lid, j in index.items()},
        {name: cam.calibration for name, cam in problem.cameras.items()},
    )
