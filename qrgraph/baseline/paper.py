"""The founding paper's method: Li, Yu and Sheng (2023), frame by frame, with no graph.

"Robot Positioning Based on Multiple Quick Response Code Landmarks". For each camera frame:

1. Each code with a known position is solved on its own by PnP on its 4 corners, with the size
   from its payload or the map. The paper names EPnP, but OpenCV's EPnP is degenerate on one
   code's 4 coplanar corners, so the default is ``IPPE_SQUARE`` (a fair, strong baseline);
   ``pnp="epnp"`` is the literal reading.
2. A code of unknown size takes the paper's pixel-ratio estimate from a neighbouring code of
   known size in the same frame: ``s = s_known * edge_px / edge_px_known`` (both codes are
   taken to be at the same depth, as in the paper). A code with no such neighbour is skipped.
3. Each code's camera position goes into the map frame by the code's "partition": part k is
   a wall code facing yaw (k - 1) * 90 degrees. The paper writes one equation per part; its
   eq. 11 (part 4) has a sign that disagrees with the other three, which looks like a typo.
   Here every part uses the same rotation, ``p_map_cam = p_map_code + R_map_code p_code_cam``
   with R from the mount and yaw (``docs/conventions.md``): the consistent reading, which
   also serves payloads with any yaw.
4. Several codes are fused with weights inversely proportional to their depth.
5. The heading comes from adjacent positions: the direction of travel between consecutive
   fused positions (held while the robot moves less than ``min_step_m``).

Only the horizontal position and the heading are estimated, as in the paper; ``base_link`` is
put at z = 0 with level attitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np
import numpy.typing as npt

from qrgraph.errors import PayloadError
from qrgraph.geometry import (
    invert_T,
    landmark_corners,
    landmark_rotation,
    make_T,
    quat_xyzw_to_matrix,
    rot_z,
)
from qrgraph.types import Trajectory

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping

    from qrgraph.types import CameraCalibration, Detection, LandmarkMap, PayloadFacts

F64 = npt.NDArray[np.float64]
PnpMethod = Literal["ippe", "epnp"]


@dataclass(frozen=True, slots=True, kw_only=True)
class KnownLandmark:
    """What the baseline needs of a code: its centre (x, y) in map, its rotation, its size."""

    landmark_id: str
    xy_m: F64
    R_map_landmark: F64
    size_m: float | None


@dataclass(frozen=True, slots=True, kw_only=True)
class BaselineCamera:
    """A camera as the baseline sees it: calibration and mounting ``T_base_cam`` (4, 4)."""

    calibration: CameraCalibration
    T_base_cam: F64


@dataclass(slots=True)
class BaselineStats:
    """Counts of what the baseline used and skipped, with reasons."""

    frames: int = 0
    frames_solved: int = 0
    codes_used: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    estimated_sizes_m: dict[str, list[float]] = field(default_factory=dict)

    def skip(self, reason: str) -> None:
        """Count one code skipped for ``reason``."""
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


@dataclass(frozen=True, slots=True, kw_only=True)
class BaselineResult:
    """The baseline's ``base_link`` trajectory in map and its counts."""

    trajectory: Trajectory
    stats: BaselineStats


def known_landmarks(
    facts: Iterable[PayloadFacts], landmark_map: LandmarkMap | None = None
) -> dict[str, KnownLandmark]:
    """Landmarks whose position and heading are known, from payloads; the map overrides."""
    out: dict[str, KnownLandmark] = {}
    for fact in facts:
        if fact.x_m is None or fact.y_m is None or fact.yaw_rad is None:
            continue
        out[fact.landmark_id] = KnownLandmark(
            landmark_id=fact.landmark_id,
            xy_m=np.array([fact.x_m, fact.y_m]),
            R_map_landmark=landmark_rotation(fact.mount or "wall", fact.yaw_rad),
            size_m=fact.size_m,
        )
    if landmark_map is not None:
        for lm in landmark_map.landmarks:
            old = out.get(lm.landmark_id)
            size = lm.size_m or (old.size_m if old else None) or landmark_map.default_size_m
            if lm.position_m is not None and lm.orientation_xyzw is not None:
                out[lm.landmark_id] = KnownLandmark(
                    landmark_id=lm.landmark_id,
                    xy_m=np.asarray(lm.position_m[:2], dtype=np.float64),
                    R_map_landmark=quat_xyzw_to_matrix(lm.orientation_xyzw),
                    size_m=size,
                )
            elif old is not None:
                out[lm.landmark_id] = KnownLandmark(
                    landmark_id=old.landmark_id,
                    xy_m=old.xy_m,
                    R_map_landmark=old.R_map_landmark,
                    size_m=size,
                )
    return out


def solve_code(
    corners_px: F64, size_m: float, calibration: CameraCalibration, pnp: PnpMethod = "ippe"
) -> F64 | None:
    """``T_cam_landmark`` (4, 4) of one code from its corners by PnP, or None if it fails."""
    K, D = calibration.K, calibration.D
    if calibration.distortion_model == "equidistant":
        ideal = cv2.fisheye.undistortPoints(corners_px.reshape(-1, 1, 2), K, D, P=K)
    else:
        ideal = cv2.undistortPoints(corners_px.reshape(-1, 1, 2), K, D, P=K)
    # OpenCV's IPPE_SQUARE returns NaN for an exactly fronto-parallel view; generic IPPE
    # and SQPnP then solve the same four points.
    flags = (
        (cv2.SOLVEPNP_IPPE_SQUARE, cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP)
        if pnp == "ippe"
        else (cv2.SOLVEPNP_EPNP,)
    )
    for flag in flags:
        ok, rvec, tvec = cv2.solvePnP(
            landmark_corners(size_m), ideal.reshape(-1, 2), K, None, flags=flag
        )
        if ok and np.isfinite(tvec).all() and np.isfinite(rvec).all():
            break
    else:
        return None
    if float(tvec[2, 0]) <= 0:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return make_T(R, tvec.ravel())


def _edge_px(corners_px: F64) -> float:
    return float(np.mean(np.linalg.norm(corners_px - np.roll(corners_px, 1, axis=0), axis=1)))


def _frame_position(
    detections: list[Detection],
    camera: BaselineCamera,
    *,
    landmarks: Mapping[str, KnownLandmark],
    sizes: Mapping[str, float],
    stats: BaselineStats,
    pnp: PnpMethod,
) -> F64 | None:
    """Depth-weighted camera position (x, y) in map from one frame's codes."""
    known_size = [d for d in detections if sizes.get(d.landmark_id) is not None]
    positions, weights = [], []
    for det in detections:
        landmark = landmarks.get(det.landmark_id)
        if landmark is None:
            stats.skip("position unknown")
            continue
        size = sizes.get(det.landmark_id)
        if size is None:
            if not known_size:
                stats.skip("size unknown and no neighbour of known size")
                continue
            ref = max(known_size, key=lambda d: _edge_px(d.corners_px))
            size = sizes[ref.landmark_id] * _edge_px(det.corners_px) / _edge_px(ref.corners_px)
            stats.estimated_sizes_m.setdefault(det.landmark_id, []).append(size)
        T_cam_landmark = solve_code(det.corners_px, size, camera.calibration, pnp)
        if T_cam_landmark is None:
            stats.skip("PnP failed")
            continue
        p_landmark_cam = invert_T(T_cam_landmark)[:3, 3]
        p_map_cam = landmark.R_map_landmark @ p_landmark_cam
        positions.append(landmark.xy_m + p_map_cam[:2])
        weights.append(1.0 / float(T_cam_landmark[2, 3]))
        stats.codes_used += 1
    if not positions:
        return None
    w = np.asarray(weights)
    return np.asarray(np.average(np.asarray(positions), axis=0, weights=w), dtype=np.float64)


def run_baseline(
    detections: Iterable[Detection],
    cameras: Mapping[str, BaselineCamera],
    facts: Mapping[str, PayloadFacts],
    *,
    landmark_map: LandmarkMap | None = None,
    pnp: PnpMethod = "ippe",
    min_step_m: float = 0.02,
) -> BaselineResult:
    """The paper's per-frame positions and headings for every frame with a usable code.

    ``detections`` must come grouped by frame, in time order (as a detector yields them);
    ``facts`` maps each landmark id to what its payload says.
    """
    landmarks = known_landmarks(facts.values(), landmark_map)
    sizes = {k: v.size_m for k, v in landmarks.items() if v.size_m is not None}
    for key, fact in facts.items():
        if fact.size_m is not None:
            sizes.setdefault(key, fact.size_m)
    stats = BaselineStats()
    frames: list[tuple[int, str, F64]] = []
    for (stamp_ns, camera_name), group in _frames(detections):
        stats.frames += 1
        camera = cameras.get(camera_name)
        if camera is None:
            msg = f"detections of camera {camera_name!r}, cameras known: {sorted(cameras)}"
            raise PayloadError(msg)
        p_xy = _frame_position(
            group, camera, landmarks=landmarks, sizes=sizes, stats=stats, pnp=pnp
        )
        if p_xy is not None:
            frames.append((stamp_ns, camera_name, p_xy))
    stats.frames_solved = len(frames)
    return BaselineResult(trajectory=_with_heading(frames, cameras, min_step_m), stats=stats)


def _frames(detections: Iterable[Detection]) -> Iterable[tuple[tuple[int, str], list[Detection]]]:
    key: tuple[int, str] | None = None
    group: list[Detection] = []
    for det in detections:
        this = (det.stamp_ns, det.camera)
        if this != key and group:
            yield key, group  # type: ignore[misc]
            group = []
        key = this
        group.append(det)
    if group and key is not None:
        yield key, group


def _with_heading(
    frames: list[tuple[int, str, F64]],
    cameras: Mapping[str, BaselineCamera],
    min_step_m: float,
) -> Trajectory:
    """Base poses from camera positions, with the heading of travel between them."""
    frames.sort(key=lambda f: f[0])
    n = len(frames)
    headings = np.full(n, np.nan)
    for i in range(1, n):
        step = frames[i][2] - frames[i - 1][2]
        if float(np.linalg.norm(step)) >= min_step_m:
            headings[i] = math.atan2(step[1], step[0])
    valid = np.flatnonzero(np.isfinite(headings))
    if valid.size:
        headings[: valid[0]] = headings[valid[0]]  # before the first move: the first heading
        for i in range(1, n):  # while standing: hold the last heading
            if not np.isfinite(headings[i]):
                headings[i] = headings[i - 1]
    else:
        headings[:] = 0.0
    positions = np.zeros((n, 3))
    quats = np.zeros((n, 4))
    for i, (_, camera_name, p_xy) in enumerate(frames):
        R_map_base = rot_z(float(headings[i]))
        t_base_cam = cameras[camera_name].T_base_cam[:3, 3]
        positions[i, :2] = p_xy - (R_map_base @ t_base_cam)[:2]
        half = 0.5 * float(headings[i])
        quats[i] = (0.0, 0.0, math.sin(half), math.cos(half))
    return Trajectory(
        frame_id="map",
        child_frame_id="base_link",
        stamps_ns=np.array([f[0] for f in frames], dtype=np.int64),
        positions_xyz=positions,
        orientations_quat_xyzw=quats,
    )
