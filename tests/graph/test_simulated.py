"""Truth recovery on a rendered simulator session, with the truth corners as detections.

The detections are ``truth/corners.csv`` plus 0.5 px noise, so this test is independent of
the detection front end; odometry, tf, calibration and payloads come from the recording.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.refine import refine
from qrgraph.io.tum import read_tum
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.scene import make_landmark
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth
from qrgraph.types import of_kind

if TYPE_CHECKING:
    from qrgraph.api.records import RefinedTrajectory

pytestmark = pytest.mark.slow  # every test renders a session or uses one rendered here


def _ate_m(session: Path, est: RefinedTrajectory) -> float:
    """RMS position error (m) of a refined trajectory against the truth (no alignment)."""
    truth = read_tum(session / "truth" / "trajectory.tum")
    index = {int(s): n for n, s in enumerate(truth.stamps_ns)}
    rows = [index[int(s)] for s in est.stamps_ns]
    errors = np.linalg.norm(truth.positions_xyz[rows] - est.T_map_base[:, :3, 3], axis=1)
    return float(np.sqrt(np.mean(errors**2)))


@pytest.fixture(scope="module")
def demo_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    simulate(get_scenario("demo", duration_s=20.0), out, seed=1, force=True)
    return out


def test_demo_session_recovers_truth_without_alignment(demo_session: Path) -> None:
    dets = load_truth(demo_session).detections(sigma_px=0.5, seed=0)
    result = refine(demo_session / "session.mcap", detections=lambda _rec, _layout: dets)
    # no alignment: the map frame is fixed by the payloads' positions
    assert _ate_m(demo_session, result.trajectory) <= 0.01
    truth_lm = {
        lm["id"]: lm
        for lm in json.loads((demo_session / "truth" / "landmarks.json").read_text())["landmarks"]
    }
    est_lm = [lm.to_json() for lm in result.landmarks]
    assert {lm["id"] for lm in est_lm} == set(truth_lm)
    pos_err = [
        np.linalg.norm(np.subtract(lm["position_m"], truth_lm[lm["id"]]["position_m"]))
        for lm in est_lm
    ]
    assert np.median(pos_err) <= 0.01
    assert max(pos_err) <= 0.015  # LM-6 (text payload, 0.22 m, seen obliquely) is at ~1.2 cm
    for lm in est_lm:
        if lm["size_estimated"]:
            assert (
                abs(lm["size_m"] - truth_lm[lm["id"]]["size_m"])
                <= 0.01 * truth_lm[lm["id"]]["size_m"]
            )
    assert result.summary.counts["odometry_edges"] > 0
    assert result.summary.anchor_landmark is None
    # 2D wheel odometry and payload positions: the base is held level by default
    assert result.summary.planar is True
    (planar,) = of_kind(result.findings, "planar")
    assert planar.severity == "info"
    assert planar.data["held"] is True
    assert "odometry (odom -> base_link) is planar" in planar.message
    # the simulated wheels read 1.5 % long (OdometryModel.scale_error)
    fit = result.summary.odometry_calibration
    assert fit is not None
    assert "scale" in fit["applied"]
    assert abs(fit["scale_error"] - 0.015) <= 3 * fit["scale_error_sigma"]


@pytest.fixture(scope="module", params=["stereo", "lawnmower"])
def rig_session(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A stereo rig (forward pinhole + right-looking fisheye) and floor codes, 15 s each."""
    out = tmp_path_factory.mktemp(request.param)
    scenario = get_scenario(
        request.param, duration_s=15.0, width_px=640, height_px=400, supersampling=1
    )
    simulate(scenario, out, seed=1, force=True)
    return out


def test_rig_and_floor_sessions_recover_truth(rig_session: Path) -> None:
    """ATE within 1 cm; each landmark and unknown size within 1 cm / 1 %, or within three of
    its own sigmas where its views cannot do better (an unknown-size code seen from one side)."""
    dets = load_truth(rig_session).detections(sigma_px=0.5, seed=0)
    result = refine(rig_session / "session.mcap", detections=lambda _rec, _layout: dets)
    assert _ate_m(rig_session, result.trajectory) <= 0.01
    truth_lm = {
        lm["id"]: lm
        for lm in json.loads((rig_session / "truth" / "landmarks.json").read_text())["landmarks"]
    }
    for lm in (lm.to_json() for lm in result.landmarks):
        true = truth_lm[lm["id"]]
        err_m = float(np.linalg.norm(np.subtract(lm["position_m"], true["position_m"])))
        assert err_m <= max(0.01, 3 * lm["position_sigma_m"]), lm["id"]
        if lm["size_estimated"]:
            size_err = abs(lm["size_m"] - true["size_m"])
            assert size_err <= max(0.01 * true["size_m"], 3 * lm["size_sigma_m"]), lm["id"]
    # The stereo rig's cameras are not triggered together: each frame gets its own pose,
    # and both cameras' views are used.
    problem = result.problem
    assert {d.camera for d in problem.detections} == set(problem.cameras)
    assert int(np.sum(result.solution.observations)) == len(problem.detections)


def test_a_label_printed_25_cm_off_is_flagged_and_does_not_drag(tmp_path: Path) -> None:
    session = tmp_path / "sim"
    scenario = get_scenario(
        "demo",
        duration_s=12.0,
        width_px=640,
        height_px=360,
        supersampling=1,
        moved_labels={"1": (0.25, 0.0, 0.0)},
    )
    simulate(scenario, session, seed=1, force=True)
    dets = load_truth(session).detections(sigma_px=0.5, seed=0)
    result = refine(session / "session.mcap", detections=lambda _rec, _layout: dets)
    flagged = {
        lid
        for lid, flags in zip(result.solution.landmark_ids, result.solution.flags, strict=True)
        if "payload_conflict" in flags
    }
    assert flagged == {"1"}
    (set_aside,) = of_kind(result.solution.findings, "payload_set_aside")
    assert set_aside.subject == "1"
    # The wrong payload costs its information and drags nothing: the trajectory is as good as
    # when label 1 states no position at all (16.1 mm for both, measured 2026-12-14).
    silent = [
        replace(d, payload=b'{"id":1,"size":0.3}') if d.landmark_id == "1" else d for d in dets
    ]
    silent_result = refine(session / "session.mcap", detections=lambda _rec, _layout: silent)
    ate_m = _ate_m(session, result.trajectory)
    assert ate_m <= 1.1 * _ate_m(session, silent_result.trajectory)
    truth_lm = {
        lm["id"]: lm
        for lm in json.loads((session / "truth" / "landmarks.json").read_text())["landmarks"]
    }
    j = result.solution.landmark_ids.index("1")
    placed = result.solution.T_map_landmark[j][:3, 3]
    assert np.linalg.norm(placed - truth_lm["1"]["position_m"]) <= 0.01  # where it really is


def test_payloads_in_the_papers_format_alone_place_the_session_in_the_map(
    tmp_path: Path,
) -> None:
    # Every label as the founding paper prints it: x and y in centimetres, a wall part and
    # a size, no height, so no label states a full pose. Before 2026-12-20 (second session)
    # the solution stayed in a local frame anchored on one label, against the labels' map
    # positions: 200 iterations and 5 m ATE on the demo with truth corners.
    scenario = get_scenario("demo", duration_s=12.0, width_px=640, height_px=360, supersampling=1)
    simulate(scenario, tmp_path / "sim", seed=1, force=True)
    paper = {
        lm.landmark_id: make_landmark(
            int(lm.landmark_id.removeprefix("LM-")),
            "paper",
            mount="wall",
            position_m=lm.T_map_landmark[:3, 3],
            yaw_deg=math.degrees(lm.yaw_rad),
            size_m=lm.size_m,
        )
        for lm in scenario.landmarks
    }
    dets = [
        replace(d, payload=label.payload.encode(), landmark_id=label.landmark_id)
        for d in load_truth(tmp_path / "sim").detections(sigma_px=0.5, seed=0)
        for label in [paper[d.landmark_id]]
    ]
    result = refine(tmp_path / "sim" / "session.mcap", detections=lambda _rec, _layout: dets)
    assert result.solution.anchor is None
    assert _ate_m(tmp_path / "sim", result.trajectory) <= 0.01
    (held,) = of_kind(result.solution.findings, "map_axis_from_base")
    assert held.data["axes"] == "z"  # no label states its height
