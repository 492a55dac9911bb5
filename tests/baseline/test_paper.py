"""The founding paper's per-frame method on hand-made views and on the rendered demo's truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from qrgraph.baseline.paper import BaselineCamera, run_baseline, solve_code
from qrgraph.detection.payload import parse_payload
from qrgraph.geometry import (
    invert_T,
    landmark_corners,
    landmark_rotation,
    make_T,
    project_points,
    transform_points,
)
from qrgraph.sim.truth import load_truth
from qrgraph.types import CameraCalibration, Detection

DEMO = Path(__file__).parents[2] / "recordings" / "demo"
CAL = CameraCalibration(frame_id="cam", width_px=960, height_px=540,
                        K=np.array([[900.0, 0, 480], [0, 900.0, 270], [0, 0, 1]]),
                        distortion_model="plumb_bob", D=np.array([-0.1, 0.04, 0, 0, 0]))
# Camera optical frame on the robot: looking along base x, 0.4 m up.
R_BASE_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BASE_CAM = make_T(R_BASE_CAM, [0.0, 0.0, 0.4])
CAMERA = {"cam": BaselineCamera(calibration=CAL, T_base_cam=T_BASE_CAM)}


def _view(payload: str, T_map_base: np.ndarray, stamp_ns: int = 0) -> Detection:
    facts = parse_payload(payload.encode())
    assert facts.x_m is not None
    assert facts.y_m is not None
    assert facts.yaw_rad is not None
    R = landmark_rotation(facts.mount or "wall", facts.yaw_rad)
    T_map_lm = make_T(R, [facts.x_m, facts.y_m, 0.4])
    T_cam_lm = invert_T(T_map_base @ T_BASE_CAM) @ T_map_lm
    p_cam = transform_points(T_cam_lm, landmark_corners(facts.size_m or 0.2))
    corners = project_points(p_cam, CAL.K, CAL.distortion_model, CAL.D)
    return Detection(stamp_ns=stamp_ns, camera="cam", family="qr",
                     landmark_id=facts.landmark_id, corners_px=corners, payload=payload.encode())


@pytest.mark.parametrize("part", [1, 2, 3, 4])
def test_each_partition_puts_the_robot_in_front_of_the_code(part: int) -> None:
    # A code at (2, 3) m facing yaw (part - 1) * 90 deg; the robot 1.2 m in front, facing it.
    payload = f"{{id: 9; position x: 200; position y: 300; part: {part}; size: 20 cm}}"
    face = (part - 1) * math.pi / 2
    xy = np.array([2.0, 3.0]) + 1.2 * np.array([math.cos(face), math.sin(face)])
    yaw = face + math.pi
    T_map_base = make_T(np.array([[math.cos(yaw), -math.sin(yaw), 0],
                                  [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]), [*xy, 0.0])
    facts = {"9": parse_payload(payload.encode())}
    # Two frames, the second 5 cm further back, so the heading comes from travel.
    back = T_map_base @ make_T(np.eye(3), [-0.05, 0.0, 0.0])
    dets = [_view(payload, T_map_base, 0), _view(payload, back, 1)]
    result = run_baseline(dets, CAMERA, facts, min_step_m=0.01)
    assert result.stats.frames_solved == 2
    np.testing.assert_allclose(result.trajectory.positions_xyz[0, :2], xy, atol=1e-6)
    # Travel backwards: the paper's heading is the direction of travel, opposite the robot's.
    q = result.trajectory.orientations_quat_xyzw[1]
    heading = 2 * math.atan2(q[2], q[3])
    assert math.cos(heading - (yaw + math.pi)) == pytest.approx(1.0)


def test_unknown_size_comes_from_a_known_neighbour() -> None:
    known = '{"id": 1, "x": 3.0, "y": 0.0, "yaw": 180, "size": 0.2}'
    unknown = '{"id": 2, "x": 3.0, "y": 0.4, "yaw": 180}'
    facts = {k: parse_payload(p.encode()) for k, p in (("1", known), ("2", unknown))}
    T_map_base = make_T(np.diag([1.0, 1.0, 1.0]), [1.5, 0.2, 0.0])
    # Both codes printed 0.2 m; the payload of code 2 does not say so.
    det_unknown = _view(unknown.replace("}", ', "size": 0.2}'), T_map_base)
    dets = [_view(known, T_map_base), det_unknown]
    result = run_baseline(dets, CAMERA, facts)
    (estimate,) = result.stats.estimated_sizes_m["2"]
    assert estimate == pytest.approx(0.2, rel=0.02)
    assert result.stats.codes_used == 2
    lone = run_baseline([det_unknown], CAMERA, facts)
    assert lone.stats.skipped == {"size unknown and no neighbour of known size": 1}
    assert len(lone.trajectory) == 0


def test_epnp_is_degenerate_on_one_code_and_ippe_is_exact() -> None:
    T_map_base = make_T(np.eye(3), [1.0, 0.1, 0.0])
    det = _view('{"id": 1, "x": 3.0, "y": 0.0, "yaw": 180, "size": 0.2}', T_map_base)
    ippe = solve_code(det.corners_px, 0.2, CAL, "ippe")
    assert ippe is not None
    truth_depth = 2.0  # the code is 2 m ahead of the camera
    assert float(ippe[2, 3]) == pytest.approx(truth_depth, abs=1e-6)
    epnp = solve_code(det.corners_px, 0.2, CAL, "epnp")
    assert epnp is None or abs(float(epnp[2, 3]) - truth_depth) > 1e-3


def test_demo_truth_corners_give_centimetre_positions() -> None:
    truth = load_truth(DEMO)
    cameras = {c.name: BaselineCamera(calibration=c.calibration, T_base_cam=c.T_base_cam)
               for c in truth.cameras}
    facts = {k: parse_payload(v.encode()) for k, v in truth.payloads.items()}
    result = run_baseline(truth.detections(min_px_per_module=2.0), cameras, facts)
    estimate, reference = result.trajectory, truth.trajectory
    idx = np.searchsorted(reference.stamps_ns, estimate.stamps_ns)
    assert (reference.stamps_ns[idx] == estimate.stamps_ns).all()
    error = np.linalg.norm(estimate.positions_xyz[:, :2] - reference.positions_xyz[idx, :2],
                           axis=1)
    assert len(estimate) > 40
    assert float(np.median(error)) < 0.01  # exact corners: only heading lag remains
    assert result.stats.skipped["position unknown"] > 0  # id-only and no-position payloads
