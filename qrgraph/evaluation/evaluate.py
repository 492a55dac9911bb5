"""Trajectory and landmark map errors, with evo's definitions (numpy only, no I/O).

Trajectories (an estimate against a reference, both in ``map``):

- **Association**: poses are paired by timestamp, one-to-one: an estimate pose and a reference
  pose are paired when each is the other's nearest in time and they are at most ``max_diff_ns``
  apart (evo's ``associate_trajectories`` with ``max_diff``, made symmetric).
- **Alignment** (Umeyama 1991): ``se3`` fits a rotation and translation, ``sim3`` also a scale,
  from the estimate's associated positions to the reference's; ``origin`` moves the estimate so
  that its first associated pose equals the reference's (evo's ``--align_origin``). The fitted
  ``S_ref_est`` maps ``p_ref = scale * R @ p_est + t`` and rotates orientations by ``R``.
- **ATE**: per associated pose, ``|p_est - p_ref|`` after alignment (evo's APE, translation
  part).
- **Rotation**: per associated pose, the angle of ``R_ref^T R_est`` after alignment, in degrees
  (evo's APE with ``--pose_relation angle_deg``).
- **RPE**: for a pose pair (i, j), ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q the reference and
  P the aligned estimate; the errors are ``|translation(E)|`` (evo's RPE, translation part) and
  the angle of ``rotation(E)`` in degrees (evo's RPE with ``--pose_relation angle_deg``). Pairs
  are all (i, i + delta) for a frame delta (evo's ``--all_pairs``; evo's default steps i by
  delta, fewer pairs); for a distance delta, for every i the j whose reference path length from
  i is nearest to delta, within 10 % of delta (evo's ``--delta_unit m --all_pairs
  --pairs_from_reference`` with its default ``rel_delta_tol``).
- **Heading**: per associated pose, the yaw of the estimate minus the yaw of the reference, after
  alignment, wrapped to [-180, 180) degrees; its statistics are of the absolute value. It is the
  yaw difference only: roll and pitch errors are in the rotation angle.

Landmark maps: per landmark id in both maps, the position error, the orientation error (the
angle of ``R_ref^T R_est``) and the size error (estimate minus reference), optionally after an
SE(3) alignment fitted on the common positions.

Statistics are evo's: RMSE, mean, median, standard deviation (population), min and max.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import numpy.typing as npt

from qrgraph.errors import MapError, QrgraphError, RecordingError
from qrgraph.geometry import (
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    quats_xyzw_to_matrices,
    yaws_of,
)

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from qrgraph.types import LandmarkMap, MapLandmark, Trajectory

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

AlignMode = Literal["none", "se3", "sim3"]
MapAlignMode = Literal["none", "se3"]
RpeUnit = Literal["frames", "m"]

ALIGN_MODES: Final = ("none", "se3", "sim3")
"""Values of ``align`` for trajectories."""
MAP_ALIGN_MODES: Final = ("none", "se3")
"""Values of ``align`` for landmark maps."""
RPE_UNITS: Final = ("frames", "m")
"""Units of the RPE delta: a number of associated poses, or metres of reference path."""
RPE_REL_TOL: Final = 0.1
"""Relative tolerance on the path length of a distance-delta RPE pair (evo's default)."""
_NS_PER_S: Final = 1_000_000_000


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True, kw_only=True)
class ErrorStats:
    """Summary of non-negative errors, in the unit its owner names (for example ``ate_m``)."""

    count: int
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float

    @classmethod
    def of(cls, errors: npt.ArrayLike) -> ErrorStats:
        """Statistics of ``errors`` (N,), N >= 1; ``std`` is the population deviation."""
        e = np.asarray(errors, dtype=np.float64).reshape(-1)
        if e.size == 0:
            msg = "statistics need at least one error value"
            raise ValueError(msg)
        return cls(
            count=int(e.size),
            rmse=float(np.sqrt(np.mean(e * e))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
        )

    def to_json(self) -> dict[str, Any]:
        """The statistics as JSON-ready data."""
        return {
            "count": self.count,
            "rmse": self.rmse,
            "mean": self.mean,
            "median": self.median,
            "std": self.std,
            "min": self.min,
            "max": self.max,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class SimilarityTransform:
    """A similarity ``p_a = scale * rotation @ p_b + translation_xyz`` from frame b to frame a.

    ``rotation`` (3, 3) is a proper rotation, ``translation_xyz`` (3,) is in metres of frame a and
    ``scale`` > 0 (1 for a rigid transform).
    """

    rotation: F64
    translation_xyz: F64
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.rotation.shape != (3, 3) or self.translation_xyz.shape != (3,):
            msg = (
                f"rotation must be (3, 3) and translation_xyz (3,), found"
                f" {self.rotation.shape} and {self.translation_xyz.shape}"
            )
            raise ValueError(msg)

    @classmethod
    def identity(cls) -> SimilarityTransform:
        """The transform that changes nothing."""
        return cls(rotation=np.eye(3), translation_xyz=np.zeros(3))

    def matrix(self) -> F64:
        """The 4x4 homogeneous matrix ``[[scale * R, t], [0, 1]]``."""
        S = np.eye(4)
        S[:3, :3] = self.scale * self.rotation
        S[:3, 3] = self.translation_xyz
        return S

    def apply_points(self, p_b: npt.ArrayLike) -> F64:
        """Points ``p_a`` (N, 3) from points ``p_b`` (N, 3)."""
        p = np.atleast_2d(np.asarray(p_b, dtype=np.float64))
        return np.asarray(self.scale * p @ self.rotation.T + self.translation_xyz)

    def apply_rotations(self, R_b_x: npt.ArrayLike) -> F64:
        """Rotations ``R_a_x`` (N, 3, 3) from rotations ``R_b_x`` (N, 3, 3)."""
        return np.asarray(np.einsum("ij,njk->nik", self.rotation, np.asarray(R_b_x)))

    def to_json(self) -> dict[str, Any]:
        """The transform as JSON-ready data."""
        return {
            "rotation": self.rotation.tolist(),
            "translation_xyz": self.translation_xyz.tolist(),
            "scale": self.scale,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class Association:
    """Pose pairs of an estimate and a reference, matched by timestamp.

    ``indices_estimate`` and ``indices_reference`` (M,) int64 index the poses of each trajectory,
    both increasing; ``stamps_ns`` (M,) are the reference stamps of the pairs and
    ``stamp_diffs_ns`` (M,) the estimate stamp minus the reference stamp.
    """

    indices_estimate: I64
    indices_reference: I64
    stamps_ns: I64
    stamp_diffs_ns: I64
    max_diff_ns: int

    def __len__(self) -> int:
        return int(self.indices_estimate.shape[0])


@dataclass(frozen=True, slots=True, kw_only=True)
class RelativeError:
    """RPE over ``delta`` ``unit`` (frames or metres of reference path).

    ``pairs`` (K, 2) int64 index the associated poses (rows of the association); ``errors_m``
    (K,) is the translation error of each pair, summarised in ``stats_m``, and
    ``rotation_errors_deg`` (K,) the angle of its rotation error, summarised in ``stats_deg``.
    """

    delta: float
    unit: RpeUnit
    pairs: I64
    errors_m: F64
    stats_m: ErrorStats
    rotation_errors_deg: F64
    stats_deg: ErrorStats

    def to_json(self, *, arrays: bool = False) -> dict[str, Any]:
        """The RPE as JSON-ready data; the per-pair arrays only with ``arrays``."""
        out: dict[str, Any] = {
            "delta": self.delta,
            "unit": self.unit,
            "stats_m": self.stats_m.to_json(),
            "stats_deg": self.stats_deg.to_json(),
        }
        if arrays:
            out["pairs"] = self.pairs.tolist()
            out["errors_m"] = self.errors_m.tolist()
            out["rotation_errors_deg"] = self.rotation_errors_deg.tolist()
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class TrajectoryEvaluation:
    """ATE, RPE and heading error of an estimate against a reference.

    ``estimate_pose_count`` and ``reference_pose_count`` count the input poses; the per-pose
    arrays (M,) follow ``association``. ``S_ref_est`` is the fitted alignment (``alignment`` is
    ``"none"``, ``"se3"``, ``"sim3"`` or ``"origin"``). ``ate_errors_m`` are position errors
    after alignment, ``rotation_errors_deg`` the angles of ``R_ref^T R_est`` (summarised in
    ``rotation_deg``), ``heading_errors_deg`` signed yaw differences (estimate minus reference),
    with ``heading_deg`` summarising their absolute values. ``rpe`` is None when no pose pair
    fits the delta; ``notes`` then says why.
    """

    estimate_pose_count: int
    reference_pose_count: int
    association: Association
    alignment: Literal["none", "se3", "sim3", "origin"]
    S_ref_est: SimilarityTransform
    ate_errors_m: F64
    ate_m: ErrorStats
    rpe: RelativeError | None
    rotation_errors_deg: F64
    rotation_deg: ErrorStats
    heading_errors_deg: F64
    heading_deg: ErrorStats
    notes: tuple[str, ...] = ()

    def to_json(self, *, arrays: bool = False) -> dict[str, Any]:
        """The evaluation as JSON-ready data: the statistics.

        With ``arrays``, the per-pose and per-pair errors too (``poses``, the RPE's ``pairs``
        and errors).
        """
        a = self.association
        out: dict[str, Any] = {
            "estimate_pose_count": self.estimate_pose_count,
            "reference_pose_count": self.reference_pose_count,
            "associated_pose_count": len(a),
            "max_diff_s": a.max_diff_ns / _NS_PER_S,
            "alignment": self.alignment,
            "S_ref_est": self.S_ref_est.to_json(),
            "ate_m": self.ate_m.to_json(),
            "rotation_deg": self.rotation_deg.to_json(),
            "rpe": None if self.rpe is None else self.rpe.to_json(arrays=arrays),
            "heading_deg": self.heading_deg.to_json(),
            "notes": list(self.notes),
        }
        if arrays:
            out["poses"] = {
                "stamps_ns": a.stamps_ns.tolist(),
                "stamp_diffs_ns": a.stamp_diffs_ns.tolist(),
                "index_estimate": a.indices_estimate.tolist(),
                "index_reference": a.indices_reference.tolist(),
                "ate_m": self.ate_errors_m.tolist(),
                "rotation_error_deg": self.rotation_errors_deg.tolist(),
                "heading_error_deg": self.heading_errors_deg.tolist(),
            }
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkError:
    """Errors of one landmark present in both maps; None where either map lacks the value.

    ``position_offset_xyz`` (3,) is the estimate minus the reference position (m, reference
    frame, after alignment) and ``position_error_m`` its length; ``orientation_error_deg`` is
    the angle of ``R_ref^T R_est``; ``size_error_m`` is the estimate minus the reference size
    (a map's ``default_size_m`` stands in for a missing ``size_m``).
    """

    landmark_id: str
    position_offset_xyz: F64 | None
    position_error_m: float | None
    orientation_error_deg: float | None
    size_error_m: float | None

    def to_json(self) -> dict[str, Any]:
        """The errors as JSON-ready data."""
        offset = self.position_offset_xyz
        return {
            "id": self.landmark_id,
            "position_offset_xyz": None if offset is None else offset.tolist(),
            "position_error_m": self.position_error_m,
            "orientation_error_deg": self.orientation_error_deg,
            "size_error_m": self.size_error_m,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class MapComparison:
    """A landmark map estimate against a reference map.

    ``landmarks`` holds the ids in both maps (sorted); the summaries are over the landmarks
    that have the value (None if none has it), ``size_m`` over absolute size errors.
    ``S_ref_est`` is the SE(3) alignment applied to the estimate (identity for ``"none"``).
    """

    alignment: MapAlignMode
    S_ref_est: SimilarityTransform
    landmarks: tuple[LandmarkError, ...]
    position_m: ErrorStats | None
    orientation_deg: ErrorStats | None
    size_m: ErrorStats | None
    only_in_estimate: tuple[str, ...]
    only_in_reference: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """The comparison as JSON-ready data."""

        def stats(s: ErrorStats | None) -> dict[str, Any] | None:
            return None if s is None else s.to_json()

        return {
            "alignment": self.alignment,
            "S_ref_est": self.S_ref_est.to_json(),
            "position_m": stats(self.position_m),
            "orientation_deg": stats(self.orientation_deg),
            "size_m": stats(self.size_m),
            "landmarks": [lm.to_json() for lm in self.landmarks],
            "only_in_estimate": list(self.only_in_estimate),
            "only_in_reference": list(self.only_in_reference),
        }


# --------------------------------------------------------------------------- association


def associate(
    stamps_estimate_ns: npt.ArrayLike, stamps_reference_ns: npt.ArrayLike, *, max_diff_ns: int
) -> Association:
    """Pair two increasing stamp arrays one-to-one by mutual nearest neighbour in time.

    A pair (i, j) is kept when reference stamp j is the nearest to estimate stamp i, estimate
    stamp i is the nearest to reference stamp j, and they differ by at most ``max_diff_ns``.
    Ties go to the earlier stamp. The result may be empty.
    """
    est = np.asarray(stamps_estimate_ns, dtype=np.int64).reshape(-1)
    ref = np.asarray(stamps_reference_ns, dtype=np.int64).reshape(-1)
    empty = np.zeros(0, dtype=np.int64)
    if est.size == 0 or ref.size == 0:
        return Association(
            indices_estimate=empty,
            indices_reference=empty,
            stamps_ns=empty,
            stamp_diffs_ns=empty,
            max_diff_ns=max_diff_ns,
        )
    nearest_ref = _nearest(ref, est)
    nearest_est = _nearest(est, ref)
    i = np.arange(est.size)
    diffs = est - ref[nearest_ref]
    keep = (nearest_est[nearest_ref] == i) & (np.abs(diffs) <= max_diff_ns)
    indices_ref = nearest_ref[keep].astype(np.int64)
    return Association(
        indices_estimate=i[keep].astype(np.int64),
        indices_reference=indices_ref,
        stamps_ns=ref[indices_ref],
        stamp_diffs_ns=diffs[keep].astype(np.int64),
        max_diff_ns=max_diff_ns,
    )


def _nearest(sorted_stamps: I64, queries: I64) -> npt.NDArray[np.intp]:
    """Index into ``sorted_stamps`` of the nearest stamp to each query (earlier on ties)."""
    right = np.clip(np.searchsorted(sorted_stamps, queries), 0, sorted_stamps.size - 1)
    left = np.clip(right - 1, 0, sorted_stamps.size - 1)
    # Python ints avoid int64 overflow of differences between far-apart stamps.
    d_left = np.abs(queries.astype(object) - sorted_stamps[left].astype(object))
    d_right = np.abs(queries.astype(object) - sorted_stamps[right].astype(object))
    return np.where(d_left <= d_right, left, right)


# --------------------------------------------------------------------------- alignment


def umeyama_alignment(
    source_xyz: npt.ArrayLike, target_xyz: npt.ArrayLike, *, with_scale: bool
) -> SimilarityTransform:
    """Least-squares similarity (or rigid transform) taking ``source_xyz`` onto ``target_xyz``.

    Umeyama (1991), eqs. 34-43: minimises ``sum |target - (scale R source + t)|^2`` over points
    (N, 3). Raises :class:`~qrgraph.errors.QrgraphError` for fewer than 3 pairs or points that
    are collinear (the rotation is then not determined).
    """
    x = np.asarray(source_xyz, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(target_xyz, dtype=np.float64).reshape(-1, 3)
    if x.shape != y.shape:
        msg = f"Umeyama alignment needs as many source as target points, found {len(x)}, {len(y)}"
        raise ValueError(msg)
    n = x.shape[0]
    if n < 3:
        msg = f"Umeyama alignment needs at least 3 point pairs, found {n}"
        raise QrgraphError(msg)
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    dx = x - mean_x
    dy = y - mean_y
    variance_x = float(np.sum(dx * dx)) / n  # eq. 36
    covariance = dy.T @ dx / n  # eq. 38
    U, d, Vt = np.linalg.svd(covariance)
    spread = max(np.linalg.norm(dx), np.linalg.norm(dy)) ** 2 / n
    if not spread > 0 or d[1] <= 1e-12 * spread:
        msg = (
            f"Umeyama alignment needs points that are not all on one line; the {n} point pairs"
            f" are degenerate (covariance singular values {d.tolist()})"
        )
        raise QrgraphError(msg)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # eq. 43: keep a proper rotation
        S[2, 2] = -1.0
    R = U @ S @ Vt  # eq. 40
    scale = float(np.sum(d * np.diag(S)) / variance_x) if with_scale else 1.0  # eq. 42
    t = mean_y - scale * R @ mean_x  # eq. 41
    return SimilarityTransform(rotation=R, translation_xyz=t, scale=scale)


# --------------------------------------------------------------------------- trajectories


def evaluate_trajectories(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    align: AlignMode = "none",
    align_origin: bool = False,
    max_diff_ns: int = 10_000_000,
    rpe_delta: float = 1,
    rpe_unit: RpeUnit = "frames",
) -> TrajectoryEvaluation:
    """ATE, RPE and heading error of ``estimate`` against ``reference`` (see the module doc).

    Raises :class:`~qrgraph.errors.RecordingError` when no poses associate or the alignment is
    impossible, and :class:`~qrgraph.errors.QrgraphError` for invalid options.
    """
    _check_options(align=align, align_origin=align_origin, max_diff_ns=max_diff_ns)
    frame_delta = _check_rpe_delta(rpe_delta, rpe_unit)
    for name, traj in (("estimate", estimate), ("reference", reference)):
        if len(traj) == 0:
            msg = f"{name} trajectory has no poses"
            raise RecordingError(msg)
    association = associate(estimate.stamps_ns, reference.stamps_ns, max_diff_ns=max_diff_ns)
    if len(association) == 0:
        msg = (
            f"estimate spans {_span(estimate)} s, reference {_span(reference)} s;"
            f" no pose pairs within {max_diff_ns / _NS_PER_S:g} s"
        )
        raise RecordingError(msg)
    p_est = estimate.positions_xyz[association.indices_estimate]
    R_est = quats_xyzw_to_matrices(estimate.orientations_quat_xyzw[association.indices_estimate])
    p_ref = reference.positions_xyz[association.indices_reference]
    R_ref = quats_xyzw_to_matrices(reference.orientations_quat_xyzw[association.indices_reference])

    method: Literal["none", "se3", "sim3", "origin"] = align
    if align != "none":
        try:
            S_ref_est = umeyama_alignment(p_est, p_ref, with_scale=align == "sim3")
        except QrgraphError as err:
            msg = f"{align} alignment of the estimate to the reference is not possible: {err}"
            raise RecordingError(msg) from err
    elif align_origin:
        method = "origin"
        R = R_ref[0] @ R_est[0].T
        S_ref_est = SimilarityTransform(rotation=R, translation_xyz=p_ref[0] - R @ p_est[0])
    else:
        S_ref_est = SimilarityTransform.identity()
    p_est = S_ref_est.apply_points(p_est)
    R_est = S_ref_est.apply_rotations(R_est)

    ate_errors = np.linalg.norm(p_est - p_ref, axis=1)
    rotation_errors = rotation_angles_deg(np.einsum("nji,njk->nik", R_ref, R_est))
    heading_errors = np.degrees(_wrap_angle(yaws_of(R_est) - yaws_of(R_ref)))
    notes: list[str] = []
    rpe = _relative_error(
        p_est, R_est, p_ref, R_ref, delta=rpe_delta, unit=rpe_unit, frame_delta=frame_delta
    )
    if rpe is None:
        if rpe_unit == "frames":
            notes.append(
                f"RPE over {frame_delta} frames needs more than {frame_delta} associated poses,"
                f" found {len(association)}"
            )
        else:
            length = float(np.sum(np.linalg.norm(np.diff(p_ref, axis=0), axis=1)))
            notes.append(
                f"RPE over {rpe_delta:g} m: no associated pose pair is {rpe_delta:g} m"
                f" (within {RPE_REL_TOL:.0%}) apart along the reference path of {length:.3f} m"
            )
    return TrajectoryEvaluation(
        estimate_pose_count=len(estimate),
        reference_pose_count=len(reference),
        association=association,
        alignment=method,
        S_ref_est=S_ref_est,
        ate_errors_m=ate_errors,
        ate_m=ErrorStats.of(ate_errors),
        rpe=rpe,
        rotation_errors_deg=rotation_errors,
        rotation_deg=ErrorStats.of(rotation_errors),
        heading_errors_deg=heading_errors,
        heading_deg=ErrorStats.of(np.abs(heading_errors)),
        notes=tuple(notes),
    )


def rpe_pairs(positions_xyz: npt.ArrayLike, *, delta: float, unit: RpeUnit) -> I64:
    """Index pairs (K, 2) for RPE over ``delta`` on a path of positions (N, 3).

    Frames: every (i, i + delta). Metres: for every i, the j > i whose path length from i is
    nearest to ``delta`` (the earlier on ties), kept if within ``RPE_REL_TOL * delta``.
    """
    p = np.asarray(positions_xyz, dtype=np.float64).reshape(-1, 3)
    n = p.shape[0]
    if unit == "frames":
        step = _check_rpe_delta(delta, unit)
        starts = np.arange(max(n - step, 0), dtype=np.int64)
        return np.stack([starts, starts + step], axis=1)
    _check_rpe_delta(delta, unit)
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    pairs: list[tuple[int, int]] = []
    for i in range(n - 1):
        target = path[i] + delta
        k = int(np.searchsorted(path, target))
        candidates = [c for c in (k - 1, k) if i < c < n]
        if not candidates:
            continue
        j = min(candidates, key=lambda c: (abs(path[c] - target), c))
        if abs(path[j] - target) <= RPE_REL_TOL * delta:
            pairs.append((i, j))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _relative_error(
    p_est: F64,
    R_est: F64,
    p_ref: F64,
    R_ref: F64,
    *,
    delta: float,
    unit: RpeUnit,
    frame_delta: int,
) -> RelativeError | None:
    pairs = rpe_pairs(p_ref, delta=frame_delta if unit == "frames" else delta, unit=unit)
    if pairs.shape[0] == 0:
        return None
    i, j = pairs[:, 0], pairs[:, 1]
    # translation(E) = R_Qrel^T (t_Prel - t_Qrel), so |translation(E)| = |t_Prel - t_Qrel|
    # with t_Prel = R_Pi^T (p_j - p_i) and t_Qrel = R_Qi^T (q_j - q_i).
    t_est = np.einsum("nji,nj->ni", R_est[i], p_est[j] - p_est[i])
    t_ref = np.einsum("nji,nj->ni", R_ref[i], p_ref[j] - p_ref[i])
    errors = np.linalg.norm(t_est - t_ref, axis=1)
    # rotation(E) = (R_Qi^T R_Qj)^T (R_Pi^T R_Pj)
    R_Q = np.einsum("nji,njk->nik", R_ref[i], R_ref[j])
    R_P = np.einsum("nji,njk->nik", R_est[i], R_est[j])
    angles = rotation_angles_deg(np.einsum("nji,njk->nik", R_Q, R_P))
    return RelativeError(
        delta=float(frame_delta if unit == "frames" else delta),
        unit=unit,
        pairs=pairs,
        errors_m=errors,
        stats_m=ErrorStats.of(errors),
        rotation_errors_deg=angles,
        stats_deg=ErrorStats.of(angles),
    )


def rotation_angles_deg(R: npt.ArrayLike) -> F64:
    """The angles (N,) in degrees, in [0, 180], of rotations (N, 3, 3): ``|log(R)|``.

    ``atan2(sin, cos)`` with ``2 sin = |R - R^T|`` (the axis part) and ``2 cos = trace - 1``,
    which stays accurate near 0 degrees, where ``acos((trace - 1) / 2)`` does not.
    """
    m = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    skew = np.stack(
        [m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], axis=1
    )
    cos2 = np.trace(m, axis1=1, axis2=2) - 1.0
    return np.asarray(np.degrees(np.arctan2(np.linalg.norm(skew, axis=1), cos2)))


def _check_options(*, align: str, align_origin: bool, max_diff_ns: int) -> None:
    if align not in ALIGN_MODES:
        msg = f"unknown alignment {align!r}; expected one of {list(ALIGN_MODES)}"
        raise QrgraphError(msg)
    if align_origin and align != "none":
        msg = f"align_origin replaces the {align} alignment; use one or the other"
        raise QrgraphError(msg)
    if max_diff_ns < 0:
        msg = f"the maximum time difference must be >= 0, found {max_diff_ns / _NS_PER_S:g} s"
        raise QrgraphError(msg)


def _check_rpe_delta(delta: float, unit: str) -> int:
    """The frame step for ``unit == "frames"`` (0 for metres); raises for an invalid delta."""
    if unit not in RPE_UNITS:
        msg = f"unknown RPE unit {unit!r}; expected one of {list(RPE_UNITS)}"
        raise QrgraphError(msg)
    if not (math.isfinite(delta) and delta > 0):
        msg = f"the RPE delta must be a positive number, found {delta!r}"
        raise QrgraphError(msg)
    if unit == "frames":
        if delta != int(delta):
            msg = f"the RPE delta must be a whole number of frames, found {delta!r}"
            raise QrgraphError(msg)
        return int(delta)
    return 0


def _span(trajectory: Trajectory) -> str:
    first, last = int(trajectory.stamps_ns[0]), int(trajectory.stamps_ns[-1])
    return f"[{first / _NS_PER_S:.3f}, {last / _NS_PER_S:.3f}]"


def _wrap_angle(angle_rad: F64) -> F64:
    """Angles wrapped to [-pi, pi)."""
    return np.asarray((angle_rad + np.pi) % (2 * np.pi) - np.pi)


# --------------------------------------------------------------------------- landmark maps


def compare_maps(
    estimate: LandmarkMap, reference: LandmarkMap, *, align: MapAlignMode = "none"
) -> MapComparison:
    """Per-landmark and summary errors of ``estimate`` against ``reference`` (module doc).

    With ``align="se3"`` a rigid transform fitted (Umeyama) on the positions of the landmarks in
    both maps is applied to the estimate first. Raises :class:`~qrgraph.errors.MapError` when
    the maps share no id or the alignment is impossible.
    """
    if align not in MAP_ALIGN_MODES:
        msg = f"landmark maps take alignment {list(MAP_ALIGN_MODES)}, found {align!r}"
        raise QrgraphError(msg)
    est_by_id = estimate.by_id()
    ref_by_id = reference.by_id()
    common = _sorted_ids(set(est_by_id) & set(ref_by_id))
    if not common:
        msg = (
            f"the maps share no landmark id; estimate ids {_sorted_ids(est_by_id)},"
            f" reference ids {_sorted_ids(ref_by_id)}"
        )
        raise MapError(msg)
    S_ref_est = SimilarityTransform.identity()
    if align == "se3":
        placed: list[str] = []
        p_est: list[F64] = []
        p_ref: list[F64] = []
        for i in common:
            est_m, ref_m = est_by_id[i].position_m, ref_by_id[i].position_m
            if est_m is not None and ref_m is not None:
                placed.append(i)
                p_est.append(est_m)
                p_ref.append(ref_m)
        try:
            S_ref_est = umeyama_alignment(p_est, p_ref, with_scale=False)
        except QrgraphError as err:
            msg = (
                f"se3 alignment of the maps is not possible: {err}; landmarks with a position"
                f" in both maps: {placed}"
            )
            raise MapError(msg) from err
    errors = tuple(
        _landmark_error(est_by_id[i], ref_by_id[i], estimate, reference, S_ref_est) for i in common
    )
    return MapComparison(
        alignment=align,
        S_ref_est=S_ref_est,
        landmarks=errors,
        position_m=_stats_or_none([e.position_error_m for e in errors]),
        orientation_deg=_stats_or_none([e.orientation_error_deg for e in errors]),
        size_m=_stats_or_none(
            [None if e.size_error_m is None else abs(e.size_error_m) for e in errors]
        ),
        only_in_estimate=tuple(_sorted_ids(set(est_by_id) - set(ref_by_id))),
        only_in_reference=tuple(_sorted_ids(set(ref_by_id) - set(est_by_id))),
    )


def _landmark_error(
    est: MapLandmark,
    ref: MapLandmark,
    estimate: LandmarkMap,
    reference: LandmarkMap,
    S_ref_est: SimilarityTransform,
) -> LandmarkError:
    offset: F64 | None = None
    if est.position_m is not None and ref.position_m is not None:
        offset = S_ref_est.apply_points(est.position_m)[0] - ref.position_m
    angle_deg: float | None = None
    if est.orientation_xyzw is not None and ref.orientation_xyzw is not None:
        R_est = S_ref_est.rotation @ quat_xyzw_to_matrix(est.orientation_xyzw)
        R_ref = quat_xyzw_to_matrix(ref.orientation_xyzw)
        q = matrix_to_quat_xyzw(R_ref.T @ R_est)  # w >= 0
        angle_deg = math.degrees(2.0 * math.atan2(float(np.linalg.norm(q[:3])), float(q[3])))
    size_est = est.size_m if est.size_m is not None else estimate.default_size_m
    size_ref = ref.size_m if ref.size_m is not None else reference.default_size_m
    return LandmarkError(
        landmark_id=est.landmark_id,
        position_offset_xyz=offset,
        position_error_m=None if offset is None else float(np.linalg.norm(offset)),
        orientation_error_deg=angle_deg,
        size_error_m=None if size_est is None or size_ref is None else size_est - size_ref,
    )


def _stats_or_none(values: Sequence[float | None]) -> ErrorStats | None:
    known = [v for v in values if v is not None]
    return ErrorStats.of(known) if known else None


def _sorted_ids(ids: Iterable[str]) -> list[str]:
    """Ids in natural order: numeric ids by value first, then the others alphabetically."""
    return sorted(ids, key=lambda i: (0, int(i), i) if i.isascii() and i.isdigit() else (1, 0, i))
