"""Audit health checks: pure functions on hand-made records, then a simulated deployment with a
known online-pose error and a label printed 20 cm off, audited end to end through the CLI."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import pytest

from qrgraph.api.audit import AuditOptions, audit
from qrgraph.api.records import RefineOptions
from qrgraph.cli import main
from qrgraph.errors import SimulationError
from qrgraph.evaluation.health import (
    AuditSettings,
    CornerResiduals,
    LandmarkEvidence,
    calibration_suspicion,
    compare_online,
    corner_residuals,
    coverage_gaps,
    landmark_health,
    odometry_jumps,
    refined_at,
    view_spread_deg,
)
from qrgraph.geometry import landmark_corners, make_T, matrix_to_quat_xyzw, rot_z
from qrgraph.io.recording import open_recording
from qrgraph.io.ros import read_pose_stream
from qrgraph.io.tum import read_tum
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.scene import shift_payload
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth
from qrgraph.types import CameraCalibration, Trajectory

if TYPE_CHECKING:
    from collections.abc import Callable

S = 1_000_000_000


def planar(stamps_ns: Any, xy_yaw: Any, frame: str = "map") -> Trajectory:
    a = np.asarray(xy_yaw, dtype=np.float64)
    return Trajectory(
        frame_id=frame,
        child_frame_id="base_link",
        stamps_ns=np.asarray(stamps_ns, dtype=np.int64),
        positions_xyz=np.stack([a[:, 0], a[:, 1], np.zeros(len(a))], axis=1),
        orientations_quat_xyzw=np.stack([matrix_to_quat_xyzw(rot_z(y)) for y in a[:, 2]]),
    )


# --------------------------------------------------------------------------- online


def test_online_error_of_a_known_offset() -> None:
    t = np.arange(0, 10 * S, S // 10)
    truth = np.stack([t / S * 0.5, np.zeros(t.size), np.full(t.size, 0.3)], axis=1)
    refined = planar(t, truth)
    # Online poses at other stamps, 5 cm off in y and 2 degrees off in yaw.
    t_online = t[:-1] + S // 20
    xs = t_online / S * 0.5
    online = planar(
        t_online,
        np.stack([xs, np.full(xs.size, 0.05), np.full(xs.size, 0.3 + math.radians(2))], axis=1),
    )
    c = compare_online("/amcl_pose", online, refined)
    assert c.position_rmse_m == pytest.approx(0.05, abs=1e-9)
    assert c.position_max_m == pytest.approx(0.05, abs=1e-9)
    assert c.heading_rmse_deg == pytest.approx(2.0, abs=1e-6)
    assert len(c.worst_segments) == 3
    assert c.to_json()["compared_count"] == t_online.size


def test_online_poses_outside_the_refined_span_are_not_compared() -> None:
    refined = planar([S, 2 * S, 3 * S], [[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    online = planar([0, S, 2 * S, 4 * S], [[0, 0, 0]] * 4)
    c = compare_online("/pose", online, refined)
    assert c.stamps_ns.tolist() == [S, 2 * S]
    assert len(c.notes) == 1
    assert "2 of 4 online poses fall outside" in c.notes[0]


def test_refined_at_bridges_gaps_with_odometry() -> None:
    # The robot drives an arc; refined poses only at the ends, odometry exact but in a
    # frame shifted and turned against map: the bridge must follow the arc, not the chord.
    t = np.arange(0, 2 * S + 1, S // 10)
    yaw = np.linspace(0, math.pi / 2, t.size)
    arc = np.stack([np.sin(yaw), 1 - np.cos(yaw), yaw], axis=1)
    R = rot_z(0.7)[:2, :2]
    odom_xy = arc[:, :2] @ R.T + [3.0, -1.0]
    odom = planar(t, np.column_stack([odom_xy, arc[:, 2] + 0.7]), frame="odom")
    refined = planar([t[0], t[-1]], arc[[0, -1]])
    T, valid = refined_at(refined, t, odometry=odom)
    assert valid.all()
    np.testing.assert_allclose(T[:, :2, 3], arc[:, :2], atol=1e-9)


# --------------------------------------------------------------------------- landmarks

SETTINGS = AuditSettings()
VIEWS = np.array([[0.0, 0.3, 1.0], [0.4, 0.0, 1.0], [-0.2, 0.0, 1.0]])


def evidence(**changes: Any) -> LandmarkEvidence:
    base: dict[str, Any] = {
        "landmark_id": "7",
        "source": "payload",
        "stated_position_m": np.array([1.0, 2.0, 0.5]),
        "stated_sigma_m": np.full(3, 0.02),
        "stated_size_m": 0.2,
        "refined_position_m": np.array([1.0, 2.0, 0.5]),
        "refined_sigma_m": 0.01,
        "refined_size_m": 0.2,
        "observations": 20,
        "reprojection_rms_px": 0.3,
        "free_position_m": np.array([1.0, 2.0, 0.5]),
        "free_sigma_m": 0.02,
        "free_size_m": 0.2,
        "free_size_sigma_m": 0.002,
        "view_dirs_landmark": VIEWS,
    }
    base.update(changes)
    return LandmarkEvidence(**base)


def test_moved_needs_both_three_sigma_and_the_distance() -> None:
    far = landmark_health(evidence(free_position_m=np.array([1.0, 2.2, 0.5])), SETTINGS)
    assert far.flags == ("moved",)
    assert far.numbers["moved_distance_m"] == pytest.approx(0.2)
    assert far.numbers["moved_nsigma"] == pytest.approx(0.2 / math.hypot(0.02, 0.02))
    uncertain = evidence(free_position_m=np.array([1.0, 2.2, 0.5]), free_sigma_m=0.1)
    assert "moved" not in landmark_health(uncertain, SETTINGS).flags
    near = evidence(free_position_m=np.array([1.0, 2.08, 0.5]), free_sigma_m=0.001)
    assert "moved" not in landmark_health(near, SETTINGS).flags  # 8 cm < 10 cm


def test_unstated_axes_do_not_count_as_moved() -> None:
    e = evidence(
        stated_position_m=np.array([1.0, 2.0, np.nan]),
        free_position_m=np.array([1.0, 2.0, 1.5]),
    )
    assert landmark_health(e, SETTINGS).flags == ()


def test_size_views_and_residual_flags() -> None:
    assert landmark_health(evidence(free_size_m=0.25), SETTINGS).flags == ("size_mismatch",)
    assert landmark_health(evidence(observations=2), SETTINGS).flags == ("few_views",)
    one_side = evidence(view_dirs_landmark=np.array([[0.0, 0.0, 1.0], [0.02, 0.0, 1.0]]))
    assert landmark_health(one_side, SETTINGS).flags == ("one_side",)
    high = evidence(reprojection_rms_px=4.0)
    assert landmark_health(high, SETTINGS).flags == ("high_reprojection",)
    never = evidence(observations=0, free_position_m=None, free_size_m=None)
    assert landmark_health(never, SETTINGS).flags == ("never_seen",)
    unchecked = evidence(free_position_m=None)
    assert landmark_health(unchecked, SETTINGS).flags == ("not_checked",)
    assert view_spread_deg(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])) == pytest.approx(90.0)


# --------------------------------------------------------------------------- residuals, coverage


def test_corner_residuals_are_measured_minus_opencv_projection() -> None:
    rng = np.random.default_rng(8)
    K = np.array([[600.0, 0.0, 330.0], [0.0, 590.0, 245.0], [0.0, 0.0, 1.0]])
    cams = {
        "left": CameraCalibration(
            frame_id="left",
            width_px=640,
            height_px=480,
            K=K,
            distortion_model="plumb_bob",
            D=np.array([-0.2, 0.05, 0.001, -0.001, 0.0]),
        ),
        "fish": CameraCalibration(
            frame_id="fish",
            width_px=640,
            height_px=480,
            K=K,
            distortion_model="equidistant",
            D=np.array([0.02, -0.01, 0.003, -0.001]),
        ),
    }
    T_map_landmark = {
        "a": make_T(rot_z(0.3), [0.1, -0.2, 2.5]),
        "b": make_T(rot_z(-0.5), [-0.3, 0.2, 3.0]),
    }
    size_m = {"a": 0.2, "b": 0.35}
    dets, T_map_cam, offsets = [], [], []
    for d in range(12):
        lid, cam = ("a", "b")[d % 2], ("left", "fish")[d // 6]
        T_c = make_T(rot_z(rng.uniform(-0.1, 0.1)), rng.uniform(-0.2, 0.2, 3))
        T_cl = np.linalg.inv(T_c) @ T_map_landmark[lid]
        rvec, _ = cv2.Rodrigues(T_cl[:3, :3])
        corners = landmark_corners(size_m[lid]).reshape(-1, 1, 3)
        cal = cams[cam]
        if cal.distortion_model == "equidistant":
            uv, _ = cv2.fisheye.projectPoints(corners, rvec, T_cl[:3, 3], K, cal.D)
        else:
            uv, _ = cv2.projectPoints(corners, rvec, T_cl[:3, 3], K, cal.D)
        offset = rng.normal(0, 0.5, (4, 2))
        dets.append((lid, cam, uv.reshape(4, 2) + offset))
        T_map_cam.append(T_c)
        offsets.append(offset)
    got = corner_residuals(dets, np.array(T_map_cam), T_map_landmark, size_m, cams)
    np.testing.assert_allclose(got.residual_px, np.array(offsets), atol=1e-6)
    assert got.cameras == tuple(d[1] for d in dets)
    assert np.all((got.radius_norm >= 0) & (got.radius_norm <= 1))


def test_calibration_suspicion_sees_residuals_growing_toward_the_border() -> None:
    rng = np.random.default_rng(5)
    r = rng.uniform(0, 1, (200, 4))
    direction = rng.normal(size=(200, 4, 2))
    direction /= np.linalg.norm(direction, axis=2, keepdims=True)

    def residuals(scale_px: np.ndarray) -> CornerResiduals:
        return CornerResiduals(
            landmark_ids=("1",) * 200,
            cameras=("camera",) * 200,
            measured_px=np.zeros((200, 4, 2)),
            residual_px=direction * scale_px[..., None],
            radius_norm=r,
        )

    growing = calibration_suspicion(residuals(0.2 + 4.0 * r**2))
    assert growing["suspect"] is True
    assert growing["slope_px_per_radius"] > 2.0
    flat = calibration_suspicion(residuals(np.full((200, 4), 0.3)))
    assert flat["suspect"] is False


def test_coverage_gaps_say_where_and_how_long() -> None:
    frames = np.arange(0, 10 * S, S // 5)
    seen = frames[(frames < 3 * S) | (frames > 6 * S)]
    where = {int(t): np.array([t / S, 0.0, 0.0]) for t in seen}
    cov = coverage_gaps(frames, seen, min_gap_s=1.0, positions_at=where)
    assert len(cov["gaps"]) == 1
    gap = cov["gaps"][0]
    assert gap["duration_s"] == pytest.approx(3.4)
    assert gap["frames_without_code"] == 16
    assert gap["from_position_m"] == pytest.approx([2.8, 0.0, 0.0])
    assert cov["longest_gap_s"] == pytest.approx(3.4)


def test_odometry_jumps() -> None:
    odom = planar([0, S // 10, 2 * S // 10], [[0, 0, 0], [0.05, 0, 0], [1.05, 0, 0]], "odom")
    jumps = odometry_jumps(odom, max_speed_m_s=3.0)
    assert [j["stamp_ns"] for j in jumps] == [2 * S // 10]


# --------------------------------------------------------------------------- simulator option


def test_shift_payload_moves_only_the_printed_position() -> None:
    plain = get_scenario("demo")
    moved = get_scenario("demo", moved_labels={"1": (0.0, 0.2, 0.0)})
    a = {lm.landmark_id: lm for lm in plain.landmarks}
    b = {lm.landmark_id: lm for lm in moved.landmarks}
    assert json.loads(b["1"].payload)["y"] == pytest.approx(json.loads(a["1"].payload)["y"] + 0.2)
    np.testing.assert_array_equal(a["1"].T_map_landmark, b["1"].T_map_landmark)
    assert b["1"].payload_offset_m == (0.0, 0.2, 0.0)
    assert all(a[k].payload == b[k].payload for k in a if k != "1")
    assert "position y: 72" in shift_payload(a["2"], (0.0, -0.83, 0.0)).payload


def test_shift_payload_refuses_text_payloads_and_unknown_ids() -> None:
    lm = {x.landmark_id: x for x in get_scenario("demo").landmarks}["LM-4"]
    with pytest.raises(SimulationError, match=r"landmark 'LM-4' has a text payload"):
        shift_payload(lm, (0.1, 0.0, 0.0))
    with pytest.raises(SimulationError, match=r"scenario 'demo' has no landmark\(s\) \['99'\]"):
        get_scenario("demo", moved_labels={"99": (0.1, 0.0, 0.0)})


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def audited(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A 10 s demo session with label '1' printed 20 cm off along its wall, audited by the CLI."""
    root = tmp_path_factory.mktemp("audit")
    scenario = get_scenario(
        "demo",
        duration_s=10,
        width_px=800,
        height_px=450,
        supersampling=1,
        moved_labels={"1": (0.0, 0.2, 0.0)},
    )
    simulate(scenario, root / "sim", seed=2)
    out = root / "out"
    assert main(["audit", str(root / "sim" / "session.mcap"), "--out", str(out), "--no-mcap"]) == 0
    return root, json.loads((out / "audit.json").read_text())


@pytest.mark.slow
def test_audit_online_rmse_matches_the_true_error(audited: tuple[Path, dict[str, Any]]) -> None:
    root, document = audited
    (entry,) = document["online"]
    assert entry["topic"] == "/amcl_pose"
    truth = read_tum(root / "sim" / "truth" / "trajectory.tum")
    amcl = read_pose_stream(open_recording(root / "sim" / "session.mcap"), "/amcl_pose")
    compared = np.isin(amcl.stamps_ns, entry["errors"]["stamps_ns"])
    T_true, valid = refined_at(truth, amcl.stamps_ns)
    assert valid[compared].all()
    errors = np.linalg.norm(amcl.positions_xyz[compared] - T_true[compared, :3, 3], axis=1)
    true_rmse = float(np.sqrt(np.mean(errors**2)))
    assert true_rmse > 0.02  # the simulated localizer has a real error to find
    assert abs(entry["position_rmse_m"] - true_rmse) <= max(0.15 * true_rmse, 0.005)


@pytest.mark.slow
def test_audit_flags_the_moved_label_and_only_it(audited: tuple[Path, dict[str, Any]]) -> None:
    _, document = audited
    moved = {lm["id"] for lm in document["landmarks"] if "moved" in lm["flags"]}
    assert moved == {"1"}
    (one,) = (lm for lm in document["landmarks"] if lm["id"] == "1")
    assert one["moved_distance_m"] == pytest.approx(0.2, abs=0.05)
    assert one["moved_nsigma"] > 3
    assert document["verdict"]["healthy"] is False
    assert "landmark 1: moved" in document["verdict"]["reasons"]
    for key in ("coverage", "data_problems"):
        assert key in document
    assert document["data_problems"]["damage"]["items"] == []
    assert document["data_problems"]["calibration"]["camera"]["suspect"] is False
    odometry = document["data_problems"]["odometry_calibration"]  # the wheels read 1.5 % long
    assert abs(odometry["scale_error"] - 0.015) <= 3 * odometry["scale_error_sigma"] + 0.002
    assert document["data_problems"]["odometry_misfit"]["flagged"] is False
    assert not [r for r in document["verdict"]["reasons"] if r.startswith("odometry:")]


@pytest.mark.slow
def test_audit_and_summary_share_one_provenance(audited: tuple[Path, dict[str, Any]]) -> None:
    root, document = audited
    out = root / "out"
    summary = json.loads((out / "summary.json").read_text())
    assert document["provenance"] == summary["provenance"]
    argv = ["audit", str(root / "sim" / "session.mcap"), "--out", str(out), "--no-mcap"]
    assert document["provenance"]["command_line"] == ["qrgraph", *argv]
    (entry,) = document["provenance"]["input"]["files"]
    assert entry["name"] == "session.mcap"
    report = (out / "report.html").read_text()
    assert '<details id="provenance">' in report
    assert entry["sha256"] in report


@pytest.mark.slow
def test_audit_refuses_to_overwrite(
    audited: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    root, _ = audited
    out = root / "out"
    before = (out / "audit.json").read_bytes()
    assert main(["audit", str(root / "sim" / "session.mcap"), "--out", str(out)]) != 0
    assert re.search(r"already holds .*pass --force", capsys.readouterr().err)
    assert (out / "audit.json").read_bytes() == before


@pytest.mark.slow
def test_online_poses_on_another_clock_are_a_finding_not_a_healthy_verdict(
    tmp_path: Path,
) -> None:
    # Images (and so the refined trajectory) 100 s after the odometry and /amcl_pose clock;
    # solved without the odometry, the online poses overlap nothing and cannot be audited.
    scenario = get_scenario("demo", duration_s=3, width_px=640, height_px=360, supersampling=1)
    simulate(replace(scenario, image_delay_ns=100 * S), tmp_path / "sim", seed=1)
    out = tmp_path / "out"
    args = ["audit", str(tmp_path / "sim" / "session.mcap"), "--out", str(out), "--no-mcap"]
    assert main([*args, "--odom-topic", ""]) == 0
    document = json.loads((out / "audit.json").read_text())
    (entry,) = document["online"]
    assert (entry["compared_count"], entry["position_rmse_m"]) == (0, None)
    assert document["verdict"]["healthy"] is False
    assert any(
        r.startswith("online localization /amcl_pose: none of its") and "not audited" in r
        for r in document["verdict"]["reasons"]
    )


@pytest.mark.slow
def test_unreadable_online_poses_are_a_finding_not_a_healthy_verdict(
    tmp_path: Path, rewrite_recording: Callable[..., None]
) -> None:
    # before 2026-12-20 (second session) the verdict was "healthy", with a note
    scenario = get_scenario("demo", duration_s=3, width_px=640, height_px=360, supersampling=1)
    simulate(scenario, tmp_path / "sim", seed=1)

    def nan_orientation(topic: str, message: Any) -> None:
        if topic == "/amcl_pose":
            message.pose.pose.orientation.w = math.nan

    rewrite_recording(tmp_path / "sim" / "session.mcap", tmp_path / "nan.mcap", nan_orientation)
    out = tmp_path / "out"
    assert main(["audit", str(tmp_path / "nan.mcap"), "--out", str(out), "--no-mcap"]) == 0
    document = json.loads((out / "audit.json").read_text())
    assert document["online"] == []
    assert document["verdict"]["healthy"] is False
    (reason,) = [r for r in document["verdict"]["reasons"] if "/amcl_pose" in r]
    assert reason.startswith(
        "online localization /amcl_pose: not audited, unreadable (/amcl_pose: none of its"
    )


def test_odometry_more_noisy_than_its_model_is_a_finding() -> None:
    # TagSLAM's test_22: a T265 given the wheel-odometry noise by flag, 10 times too confident
    # (by default its noise is estimated from the session instead)
    data = Path(__file__).parents[1] / "data" / "tagslam" / "test_22"
    given = RefineOptions(odom_sigma_m=0.002, odom_sigma_rad=0.002)
    options = AuditOptions(refine=given)
    document = audit(data / "session.mcap", map=data / "map.json", options=options).document
    assert document["data_problems"]["odometry_misfit"]["flagged"] is True
    (reason,) = [r for r in document["verdict"]["reasons"] if r.startswith("odometry:")]
    assert "noise model is too confident" in reason
    assert document["verdict"]["healthy"] is False
    findings = document["data_problems"]["findings"]
    assert "warnings" not in document["data_problems"]
    assert [f["kind"] for f in findings].count("odometry_misfit") == 1


@pytest.mark.slow
def test_two_labels_with_one_id_are_a_finding() -> None:
    # Label '8' reprinted as '3' (4.4 m away on another wall): before 2026-12-20 (second
    # session) nothing said so
    demo = Path(__file__).parents[2] / "recordings" / "demo"
    dets = load_truth(demo).detections(sigma_px=0.5, seed=0)
    three = next(d.payload for d in dets if d.landmark_id == "3")
    twice = [
        replace(d, landmark_id="3", payload=three) if d.landmark_id == "8" else d for d in dets
    ]
    document = audit(demo / "session.mcap", detections=lambda _rec, _layout: twice).document
    (finding,) = document["labels_in_two_places"]
    assert finding.startswith("landmark '3' is seen in two places 4.")
    assert finding in document["verdict"]["reasons"]
    assert document["verdict"]["healthy"] is False
