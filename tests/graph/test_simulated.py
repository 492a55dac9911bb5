"""Truth recovery on a rendered simulator session, with the truth corners as detections.

The detections are ``truth/corners.csv`` plus 0.5 px noise, so this test is independent of
the detection front end; odometry, tf, calibration and payloads come from the recording.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from qrgraph.io.tum import read_tum
from qrgraph.refine import RefineOptions, refine
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.scene import make_landmark
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth


def _ate_m(session: Path, out: Path) -> float:
    """RMS position error (m) of ``out/trajectory.tum`` against the truth (no alignment)."""
    truth = read_tum(session / "truth" / "trajectory.tum")
    est = read_tum(out / "trajectory.tum")
    index = {int(s): n for n, s in enumerate(truth.stamps_ns)}
    rows = [index[int(s)] for s in est.stamps_ns]
    errors = np.linalg.norm(truth.positions_xyz[rows] - est.positions_xyz, axis=1)
    return float(np.sqrt(np.mean(errors**2)))


@pytest.fixture(scope="module")
def demo_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    simulate(get_scenario("demo", duration_s=20.0), out, seed=1, force=True)
    return out


def test_demo_session_recovers_truth_without_alignment(demo_session: Path, tmp_path: Path) -> None:
    dets = load_truth(demo_session).detections(sigma_px=0.5, seed=0)
    result = refine(
        demo_session / "session.mcap",
        tmp_path,
        RefineOptions(),
        detection_source=lambda _rec, _layout: dets,
    )
    # no alignment: the map frame is fixed by the payloads' positions
    assert _ate_m(demo_session, tmp_path) <= 0.01
    truth_lm = {
        lm["id"]: lm
        for lm in json.loads((demo_session / "truth" / "landmarks.json").read_text())["landmarks"]
    }
    est_lm = json.loads((tmp_path / "landmarks.json").read_text())["landmarks"]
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
    assert result.summary["counts"]["odometry_edges"] > 0
    assert result.summary["anchor_landmark"] is None
    # 2D wheel odometry and payload positions: the base is held level by default
    assert result.summary["planar"] is True
    assert any("odometry (odom -> base_link) is planar" in w for w in result.summary["warnings"])
    # the simulated wheels read 1.5 % long (OdometryModel.scale_error)
    fit = result.summary["odometry_calibration"]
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


def test_rig_and_floor_sessions_recover_truth(rig_session: Path, tmp_path: Path) -> None:
    """ATE within 1 cm; each landmark and unknown size within 1 cm / 1 %, or within three of
    its own sigmas where its views cannot do better (an unknown-size code seen from one side)."""
    dets = load_truth(rig_session).detections(sigma_px=0.5, seed=0)
    result = refine(
        rig_session / "session.mcap",
        tmp_path,
        RefineOptions(write_mcap=False),
        detection_source=lambda _rec, _layout: dets,
    )
    assert _ate_m(rig_session, tmp_path) <= 0.01
    truth_lm = {
        lm["id"]: lm
        for lm in json.loads((rig_session / "truth" / "landmarks.json").read_text())["landmarks"]
    }
    for lm in json.loads((tmp_path / "landmarks.json").read_text())["landmarks"]:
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
    result = refine(
        session / "session.mcap",
        tmp_path / "out",
        RefineOptions(write_mcap=False),
        detection_source=lambda _rec, _layout: dets,
    )
    flagged = {
        lid
        for lid, flags in zip(result.solution.landmark_ids, result.solution.flags, strict=True)
        if "payload_conflict" in flags
    }
    assert flagged == {"1"}
    assert any(
        "landmark '1': its payload position disagrees" in w for w in result.solution.warnings
    )
    # The wrong payload costs its information and drags nothing: the trajectory is as good as
    # when label 1 states no position at all (16.1 mm for both, measured 2026-12-14).
    silent = [
        replace(d, payload=b'{"id":1,"size":0.3}') if d.landmark_id == "1" else d for d in dets
    ]
    refine(
        session / "session.mcap",
        tmp_path / "silent",
        RefineOptions(write_mcap=False),
        detection_source=lambda _rec, _layout: silent,
    )
    assert _ate_m(session, tmp_path / "out") <= 1.1 * _ate_m(session, tmp_path / "silent")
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
    result = refine(
        tmp_path / "sim" / "session.mcap",
        tmp_path / "out",
        RefineOptions(write_mcap=False),
        detection_source=lambda _rec, _layout: dets,
    )
    assert result.solution.anchor is None
    assert _ate_m(tmp_path / "sim", tmp_path / "out") <= 0.01
    assert any(
        w.startswith("no landmark states its z position: the map's z is that of the base at")
        for w in result.solution.warnings
    )
