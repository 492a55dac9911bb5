"""Geometry: degenerate views never reach the graph, and planar flips never reach the solution.

Sessions are synthetic (:mod:`tests.synthetic`: exact projections of known poses
with pixel noise), written as recordings of AprilTag detections with odometry and refined
end to end, so that every detection goes through the same gate as the detector's.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.refine import refine
from qrgraph.detection.frame import CUT_BY_BORDER, QUAD_REASONS, TOO_OBLIQUE, TOO_SMALL
from qrgraph.geometry import (
    invert_T,
    landmark_corners,
    landmark_rotation,
    make_T,
    matrix_to_quat_xyzw,
    project_points,
    quat_xyzw_to_matrix,
    rot_z,
)
from qrgraph.graph.camera import normalized_points
from qrgraph.graph.ippe import ippe_hypotheses
from qrgraph.graph.observations import CameraModel, LandmarkPrior, make_problem
from qrgraph.io.tum import read_tum
from qrgraph.types import Detection, Trajectory, of_kind
from tests.helpers import refine_into
from tests.synthetic import (
    START_NS,
    SyntheticTruth,
    synthetic_calibration,
    synthetic_session,
)

if TYPE_CHECKING:
    from collections.abc import Callable

    import numpy.typing as npt

    from qrgraph.graph.observations import Problem
    from qrgraph.types import CameraCalibration

    F64 = npt.NDArray[np.float64]


def _view(
    cal: CameraCalibration, T_map_cam: F64, T_map_landmark: F64, size_m: float
) -> tuple[F64, float, float]:
    """Projected corners (4, 2), true view angle (deg) and distance (m) of one code."""
    T_cam_landmark = invert_T(T_map_cam) @ T_map_landmark
    p_cam = landmark_corners(size_m) @ T_cam_landmark[:3, :3].T + T_cam_landmark[:3, 3]
    uv = project_points(p_cam, cal.K, cal.distortion_model, cal.D)
    centre = T_cam_landmark[:3, 3]
    distance = float(np.linalg.norm(centre))
    facing = float(-T_cam_landmark[:3, 2] @ centre / distance)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, facing))))
    if np.any(p_cam[:, 2] <= 0.1):
        angle = 180.0
    return uv, angle, distance


def _detection(stamp_ns: int, landmark_id: str, uv: F64, rng: np.random.Generator) -> Detection:
    return Detection(
        stamp_ns=stamp_ns,
        camera="camera",
        family="qr",
        landmark_id=landmark_id,
        corners_px=uv + rng.normal(0.0, 0.5, uv.shape),
        sigma_px=0.5,
    )


def _position_error_m(out: Path, truth: F64) -> F64:
    estimate = read_tum(out / "trajectory.tum")
    return np.linalg.norm(estimate.positions_xyz - truth[:, :3, 3], axis=1)


@pytest.mark.slow
def test_degenerate_views_are_rejected_before_the_graph_and_counted(
    tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> None:
    problem, truth = synthetic_session(200, seed=5)
    cal = problem.cameras["camera"].calibration
    T_map_cam = truth.T_map_base @ problem.cameras["camera"].T_base_cam
    rng = np.random.default_rng(7)
    width, height = cal.width_px, cal.height_px
    # a 2 cm code beside landmark 0: 4-8 px at 2-4 m, too small everywhere
    T_tiny = truth.T_map_landmark[0] @ make_T(np.eye(3), [0.3, 0.0, 0.0])
    # a 0.5 m code whose face is turned 80 degrees from the ring's centre: seen edge-on
    a = 0.3
    T_edge = make_T(
        landmark_rotation("wall", a + math.pi + math.radians(80)),
        [3.0 * math.cos(a), 3.0 * math.sin(a), 0.5],
    )
    expected = {TOO_SMALL: 0, TOO_OBLIQUE: 0, CUT_BY_BORDER: 0}
    extra: list[Detection] = []
    seen = {(d.stamp_ns, d.landmark_id) for d in problem.detections}
    for i, stamp in enumerate(problem.frame_stamps_ns.tolist()):
        uv, angle, _ = _view(cal, T_map_cam[i], T_tiny, 0.02)
        inside = bool(np.all((uv >= 5) & (uv <= [width - 5, height - 5])))
        if angle < 60 and inside:
            extra.append(_detection(stamp, "90", uv, rng))
            expected[TOO_SMALL] += 1
        uv, angle, distance = _view(cal, T_map_cam[i], T_edge, 0.5)
        inside = bool(np.all((uv >= 5) & (uv <= [width - 5, height - 5])))
        if 77 <= angle <= 83 and distance < 3.5 and inside:
            extra.append(_detection(stamp, "91", uv, rng))
            expected[TOO_OBLIQUE] += 1
        for j, lid in enumerate(truth.landmark_ids):
            if (stamp, lid) in seen:
                continue
            uv, angle, _ = _view(cal, T_map_cam[i], truth.T_map_landmark[j], truth.size_m[j])
            outside = np.any((uv < -3) | (uv > [width + 2, height + 2]), axis=1)
            if angle < 70 and 1 <= outside.sum() <= 3:  # 3 px or more out: cut by the border
                extra.append(_detection(stamp, lid, uv, rng))
                expected[CUT_BY_BORDER] += 1
    assert min(expected.values()) >= 5, expected
    recording, map_path = tag_session(tmp_path, problem, truth, [*problem.detections, *extra])
    out = tmp_path / "out"
    refine_into(recording, out, map=map_path)

    summary = json.loads((out / "summary.json").read_text())
    assert summary["rejected_views"]["counts"] == expected
    assert summary["counts"]["detections"] == len(problem.detections)
    examples = summary["rejected_views"]["examples"]
    assert any("'91'" in e and "edge ratio" in e and "seen edge-on" in e for e in examples)
    assert any("'90'" in e and "shortest edge" in e for e in examples)
    ids = {lm["id"] for lm in json.loads((out / "landmarks.json").read_text())["landmarks"]}
    assert "90" not in ids
    assert "91" not in ids
    assert float(np.max(_position_error_m(out, truth.T_map_base))) < 0.02


def _far_code_session(
    n_frames: int, sigma_px: float, seed: int
) -> tuple[Problem, SyntheticTruth, list[Detection]]:
    """A forward camera drives towards two 0.3 m codes 11-13 m ahead that it sees head-on.

    The codes' poses are known (map), 2 m apart on one wall; the robot weaves gently (yaw
    +-3 deg) along x with odometry. At 20-25 px per edge and 0-10 deg off axis, IPPE's two
    poses of each view are nearly as good: each view alone is ambiguous.
    """
    rng = np.random.default_rng(seed)
    cal = synthetic_calibration()
    R_base_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_base_cam = make_T(R_base_cam, [0.1, 0.0, 0.5])
    T_map_landmark = np.stack(
        [make_T(landmark_rotation("wall", math.pi), [13.0, y, 0.6]) for y in (1.0, -1.0)]
    )
    size_m = np.array([0.3, 0.3])
    stamps = START_NS + np.arange(n_frames, dtype=np.int64) * 100_000_000
    T_map_base = np.stack(
        [
            make_T(
                rot_z(math.radians(3.0 * math.sin(0.2 * i))),
                [0.02 * i, 0.2 * math.sin(0.05 * i), 0.0],
            )
            for i in range(n_frames)
        ]
    )
    detections = []
    for i, j in itertools.product(range(n_frames), range(2)):
        uv, angle, _ = _view(cal, T_map_base[i] @ T_base_cam, T_map_landmark[j], 0.3)
        assert angle < 12
        detections.append(
            Detection(
                stamp_ns=int(stamps[i]),
                camera="camera",
                family="qr",
                landmark_id=str(j),
                corners_px=uv + rng.normal(0.0, sigma_px, uv.shape),
                sigma_px=sigma_px,
            )
        )
    odometry = Trajectory(
        frame_id="odom",
        child_frame_id="base_link",
        stamps_ns=stamps,
        positions_xyz=T_map_base[:, :3, 3].copy(),
        orientations_quat_xyzw=np.stack([matrix_to_quat_xyzw(T[:3, :3]) for T in T_map_base]),
    )
    priors = {
        str(j): LandmarkPrior(
            landmark_id=str(j),
            source="map",
            size_m=0.3,
            T_map_landmark=T_map_landmark[j],
            pose_sigmas=np.full(6, 1e-6),
        )
        for j in range(2)
    }
    problem = make_problem(
        detections,
        {"camera": CameraModel(name="camera", calibration=cal, T_base_cam=T_base_cam)},
        odometry=odometry,
        priors=priors,
    )
    truth = SyntheticTruth(
        T_map_base=T_map_base,
        T_map_landmark=T_map_landmark,
        size_m=size_m,
        landmark_ids=("0", "1"),
    )
    return problem, truth, detections


def _angle_deg(R_a: F64, R_b: F64) -> float:
    c = (float(np.trace(R_a.T @ R_b)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def flip_statistics(problem: Problem, truth: SyntheticTruth) -> tuple[float, float, float]:
    """How ambiguous the views are: the fraction whose better IPPE pose is the flipped one
    (further from the truth), and the median angle (deg) and displacement (m) of the camera
    between a view's two poses, which a frame would be off by if it took a flip."""
    camera = problem.cameras["camera"]
    wrong = 0
    flip_deg: list[float] = []
    flip_m: list[float] = []
    for k, det in enumerate(problem.detections):
        xy = normalized_points(camera.calibration, det.corners_px)
        hyp, _ = ippe_hypotheses(xy, 0.3)
        T_map_cam = truth.T_map_base[int(problem.det_frame[k])] @ camera.T_base_cam
        T_true = invert_T(T_map_cam) @ truth.T_map_landmark[int(problem.det_landmark[k])]
        errors = [_angle_deg(h[:3, :3], T_true[:3, :3]) for h in hyp]
        wrong += errors[0] > errors[1]
        flip_deg.append(_angle_deg(hyp[0][:3, :3], hyp[1][:3, :3]))
        t_landmark = [invert_T(h)[:3, 3] for h in hyp]  # the camera in the landmark frame
        flip_m.append(float(np.linalg.norm(t_landmark[0] - t_landmark[1])))
    return wrong / len(problem.detections), float(np.median(flip_deg)), float(np.median(flip_m))


@pytest.mark.slow
@pytest.mark.parametrize("sigma_px", [0.5, 1.0, 2.0])
def test_planar_flips_of_a_far_head_on_code_do_not_reach_the_solution(
    sigma_px: float, tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> None:
    problem, truth, detections = _far_code_session(120, sigma_px, seed=int(10 * sigma_px))
    flipped, flip_deg, flip_m = flip_statistics(problem, truth)
    assert flipped > 0.2, f"the session must provoke flips; first hypothesis wrong {flipped:.0%}"
    recording, map_path = tag_session(tmp_path, problem, truth, detections)
    out = tmp_path / "out"
    refine_into(recording, out, map=map_path)
    estimate = read_tum(out / "trajectory.tum")
    assert len(estimate) == len(truth.T_map_base)
    angles = [
        _angle_deg(quat_xyzw_to_matrix(q), T[:3, :3])
        for q, T in zip(estimate.orientations_quat_xyzw, truth.T_map_base, strict=True)
    ]
    position = _position_error_m(out, truth.T_map_base)
    # No frame took a flip: every one is well inside half a flip of the truth. What is left
    # is the weak observability of a camera's bearing around two codes 9 deg apart at 12 m,
    # a smooth bias shared by all frames through the odometry, not a per-frame jump.
    assert max(angles) < flip_deg / 2
    assert float(np.max(position)) < flip_m / 2
    steps = np.abs(np.diff(angles))
    assert float(np.max(steps)) < 0.2
    # and the run says that every frame rests on flip-prone views only (120 of 120)
    summary = json.loads((out / "summary.json").read_text())
    (weak,) = (f for f in summary["findings"] if f["kind"] == "frames_seen_ambiguously")
    assert weak["severity"] == "info"
    assert weak["data"]["frames"] == len(truth.T_map_base)
    assert "two planar-pose solutions (IPPE)" in weak["message"]
    # and that the trajectory is held weakly: 0.19-0.22 m (1 sigma, given the map) at every
    # noise level; the frames are up to 0.04, 0.09 and 0.85 m off (the ambiguity is not linear)
    (held,) = (f for f in summary["findings"] if f["kind"] == "trajectory_held_weakly")
    assert held["severity"] == "warning"
    sigma_m = max(summary["frame_sigmas"]["position_m"])
    assert held["data"]["position_sigma_m"] == pytest.approx(sigma_m)
    assert f"{sigma_m:.3f} m" in held["message"]
    assert sigma_m > 0.1


@pytest.mark.slow
def test_image_detection_counts_reach_summary_json_and_resume_from_the_cache(
    tmp_path: Path,
) -> None:
    demo = Path(__file__).parents[2] / "recordings" / "demo" / "session.mcap"
    refine_into(demo, tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    detection = summary["detection"]
    assert detection["frames"] == 90
    assert detection["cached"] is False
    assert detection["detections"] == summary["counts"]["detections"]
    assert set(detection["quad_rejections"]) <= set(QUAD_REASONS)
    assert summary["rejected_views"] == {"counts": {}, "examples": []}
    # the codes hold every sampled frame within a centimetre, given the map: no warning
    assert max(summary["frame_sigmas"]["position_m"]) < 0.015
    assert not [f for f in summary["findings"] if f["kind"] == "trajectory_held_weakly"]
    assert len(list((tmp_path / ".qrgraph-cache").glob("*.report.json"))) == 1
    refine_into(demo, tmp_path)  # a second run reads the cache
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["detection"]["cached"] is True
    assert again["counts"] == summary["counts"]


@pytest.mark.parametrize("turn_deg", [0.0, 3.0])
def test_a_camera_mount_that_tf_moves_is_warned_about(
    turn_deg: float, tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]
) -> None:
    # The mount on /tf instead of /tf_static: held still (no warning), or panned 3 degrees
    # over the session, which one T_base_cam per camera cannot follow.
    problem, truth = synthetic_session(60, seed=4)
    T_base_cam = problem.cameras["camera"].T_base_cam
    span = float(problem.frame_stamps_ns[-1] - problem.frame_stamps_ns[0])

    def mount(stamp_ns: int) -> np.ndarray:
        pan = math.radians(turn_deg) * (stamp_ns - int(problem.frame_stamps_ns[0])) / span
        return make_T(rot_z(pan), np.zeros(3)) @ T_base_cam

    recording, map_path = tag_session(tmp_path, problem, truth, problem.detections, mount=mount)
    result = refine(recording, map=map_path)
    warned = of_kind(result.findings, "moving_camera_mount")
    if turn_deg == 0.0:
        assert warned == []
        return
    (warning,) = warned
    assert (warning.severity, warning.subject) == ("warning", "cam0")
    assert warning.data["turned_deg"] == pytest.approx(3.0, abs=0.005)
    assert "its mount (tf 'base_link' ->" in warning.message
    assert "3.00 deg" in warning.message
