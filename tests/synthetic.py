"""Synthetic sessions for tests and benchmarks, without rendering (numpy only).

A robot drives circles of radius ``1 m`` inside a ring of wall codes of radius 3 m, its
camera looking outwards, so 2-4 codes are in view at each frame. Corners are projected
exactly and get Gaussian pixel noise; odometry is the true motion with noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from qrgraph.geometry import (
    invert_T,
    landmark_corners,
    landmark_rotation,
    make_T,
    matrix_to_quat_xyzw,
    project_points,
    rot_z,
)
from qrgraph.graph.observations import (
    CameraModel,
    LandmarkPrior,
    OdometryNoise,
    Problem,
    make_problem,
)
from qrgraph.types import CameraCalibration, Detection, Trajectory

F64 = npt.NDArray[np.float64]

START_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True, slots=True, kw_only=True)
class SyntheticTruth:
    """True values: ``T_map_base`` (F, 4, 4), ``T_map_landmark`` (M, 4, 4), ``size_m`` (M,)."""

    T_map_base: F64
    T_map_landmark: F64
    size_m: F64
    landmark_ids: tuple[str, ...]


def synthetic_calibration(
    distortion_model: str = "plumb_bob", D: tuple[float, ...] = (-0.1, 0.03, 0.0005, -0.0003, 0.0)
) -> CameraCalibration:
    """A 960x540 camera with a 60 degree horizontal field of view."""
    f = 480 / math.tan(math.radians(30))
    K = np.array([[f, 0.0, 481.5], [0.0, f, 268.2], [0.0, 0.0, 1.0]])
    return CameraCalibration(
        frame_id="camera_optical_frame",
        width_px=960,
        height_px=540,
        K=K,
        distortion_model=distortion_model,
        D=np.asarray(D, dtype=np.float64),
    )


def T_base_cam_outward() -> F64:
    """Camera at (0, -0.1, 0.5) m in base_link looking along base -y (right), level."""
    # optical z = base -y, optical x = base -x, optical y = base -z
    R = np.stack([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]], axis=1)
    return make_T(R, [0.0, -0.1, 0.5])


def _detections(  # noqa: PLR0917 - a private helper of synthetic_session
    rng: np.random.Generator,
    cal: CameraCalibration,
    T_map_cam: F64,
    p_map: F64,
    z_map: F64,
    stamps: npt.NDArray[np.int64],
    ids: tuple[str, ...],
    sigma_px: float,
) -> list[Detection]:
    """Noisy detections of the codes that face each camera and lie inside its image.

    ``T_map_cam`` (F, 4, 4) camera poses; ``p_map`` (M, 4, 3) corners; ``z_map`` (M, 3) normals.
    """
    out: list[Detection] = []
    for i in range(T_map_cam.shape[0]):
        T_cam_map = invert_T(T_map_cam[i])
        p_cam = p_map @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]  # (M, 4, 3)
        facing = (z_map @ T_cam_map[2, :3]) < -0.3
        ahead = np.all(p_cam[:, :, 2] > 0.3, axis=1)
        for j in np.flatnonzero(facing & ahead):
            uv = project_points(p_cam[j], cal.K, cal.distortion_model, cal.D)
            inside = (
                np.all(uv >= 5)
                and np.all(uv[:, 0] <= cal.width_px - 5)
                and np.all(uv[:, 1] <= cal.height_px - 5)
            )
            if inside:
                out.append(
                    Detection(
                        stamp_ns=int(stamps[i]),
                        camera="camera",
                        family="qr",
                        landmark_id=ids[j],
                        corners_px=uv + rng.normal(0.0, sigma_px, uv.shape),
                        sigma_px=sigma_px,
                    )
                )
    return out


def _odometry(
    rng: np.random.Generator, T_map_base: F64, stamps: npt.NDArray[np.int64]
) -> Trajectory:
    """``T_odom_base``: the true relative motions with noise, integrated from the identity."""
    T_odom = np.empty_like(T_map_base)
    T_odom[0] = np.eye(4)
    for i in range(1, T_map_base.shape[0]):
        rel = invert_T(T_map_base[i - 1]) @ T_map_base[i]
        noise = make_T(rot_z(rng.normal(0, 0.002)), rng.normal(0, 0.001, 3) * [1, 1, 0.2])
        T_odom[i] = T_odom[i - 1] @ rel @ noise
    return Trajectory(
        frame_id="odom",
        child_frame_id="base_link",
        stamps_ns=stamps,
        positions_xyz=T_odom[:, :3, 3].copy(),
        orientations_quat_xyzw=np.stack([matrix_to_quat_xyzw(T[:3, :3]) for T in T_odom]),
    )


def synthetic_session(
    n_frames: int,
    *,
    seed: int,
    sigma_px: float = 0.5,
    n_landmarks: int = 36,
    frame_spacing_m: float = 0.05,
    known_pose_ids: tuple[int, ...] = (0, 9, 18, 27),
    unknown_size_every: int = 3,
    odometry: bool = True,
    calibration: CameraCalibration | None = None,
    blind: tuple[int, int] | None = None,
) -> tuple[Problem, SyntheticTruth]:
    """A Problem with ``n_frames`` frames and its truth.

    Landmarks listed in ``known_pose_ids`` get an exact map pose; every
    ``unknown_size_every``-th landmark has an unknown size (0 for none). ``blind`` ``(block,
    every)``: the camera sees nothing in the frames ``i`` with ``(i // block) % every`` not
    1, so the session starts and ends without codes, and those frames get poses from the
    odometry alone (with ``odometry``).
    """
    rng = np.random.default_rng(seed)
    cal = calibration or synthetic_calibration()
    T_base_cam = T_base_cam_outward()
    ring_m, path_m = 3.0, 1.0
    T_map_landmark = np.empty((n_landmarks, 4, 4))
    sizes = 0.16 + 0.04 * rng.random(n_landmarks)
    for j in range(n_landmarks):
        a = 2 * math.pi * j / n_landmarks
        yaw_face = a + math.pi  # faces the centre
        T_map_landmark[j] = make_T(
            landmark_rotation("wall", yaw_face),
            [ring_m * math.cos(a), ring_m * math.sin(a), 0.5 + 0.1 * math.sin(3 * a)],
        )
    # Counter-clockwise circle: heading = a + pi/2, right side (base -y) points outward.
    T_map_base = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        a = i * frame_spacing_m / path_m
        wobble = 0.05 * math.sin(0.37 * i)
        T_map_base[i] = make_T(
            rot_z(a + math.pi / 2 + wobble), [path_m * math.cos(a), path_m * math.sin(a), 0.0]
        )
    ids = tuple(str(j) for j in range(n_landmarks))
    stamps = START_NS + np.arange(n_frames, dtype=np.int64) * 100_000_000
    p_map = np.stack(
        [
            landmark_corners(float(sz)) @ T[:3, :3].T + T[:3, 3]
            for sz, T in zip(sizes, T_map_landmark, strict=True)
        ]
    )  # (M, 4, 3)
    detections = _detections(
        rng, cal, T_map_base @ T_base_cam, p_map, T_map_landmark[:, :3, 2], stamps, ids, sigma_px
    )
    if blind is not None:
        block, every = blind
        seeing = {int(stamps[i]) for i in range(n_frames) if (i // block) % every == 1}
        detections = [d for d in detections if d.stamp_ns in seeing]
    priors: dict[str, LandmarkPrior] = {}
    for j in range(n_landmarks):
        unknown = unknown_size_every > 0 and j % unknown_size_every == 1
        size = None if unknown else float(sizes[j])
        if j in known_pose_ids:
            priors[ids[j]] = LandmarkPrior(
                landmark_id=ids[j],
                source="map",
                size_m=size,
                T_map_landmark=T_map_landmark[j],
                pose_sigmas=np.full(6, 1e-6),
            )
        elif size is not None:
            priors[ids[j]] = LandmarkPrior(landmark_id=ids[j], source="map", size_m=size)
    trajectory = _odometry(rng, T_map_base, stamps) if odometry else None
    problem = make_problem(
        detections,
        {"camera": CameraModel(name="camera", calibration=cal, T_base_cam=T_base_cam)},
        odometry=trajectory,
        odometry_noise=OdometryNoise(translation_floor_m=0.002, rotation_floor_rad=0.003),
        priors=priors,
        default_size_m=0.18,
        camera_stamps_ns=() if blind is None else stamps.tolist(),
    )
    seen = set(problem.frame_stamps_ns.tolist())
    keep = np.array([int(s) in seen for s in stamps])
    truth = SyntheticTruth(
        T_map_base=T_map_base[keep],
        T_map_landmark=T_map_landmark,
        size_m=sizes,
        landmark_ids=ids,
    )
    return problem, truth
