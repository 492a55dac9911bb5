"""Self-calibration on a rendered session whose CameraInfo publishes fx and fy 2% too large.

Detections are the truth corners plus 0.5 px noise (as in ``test_simulated.py``); the map is
the surveyed truth map, the usual setting for calibrating against fixed codes. The lens is
plumb_bob with k3 = 0, which GTSAM's Cal3DS2 models.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.audit import AuditOptions, audit
from qrgraph.api.records import OutputOptions, RefineOptions
from qrgraph.api.refine import refine
from qrgraph.api.session import SessionInputs, make_session_problem
from qrgraph.errors import GraphError
from qrgraph.geometry import invert_T, rot_z
from qrgraph.graph.build import GraphSettings
from qrgraph.graph.observations import OdometryNoise
from qrgraph.graph.selfcal import SelfCalSettings, calibration_document
from qrgraph.graph.solve import SolveSettings, solve
from qrgraph.graph.timeoffset import TimeOffsetSettings
from qrgraph.io.mapfile import load_map
from qrgraph.sim.scenarios import CalibrationError, get_scenario
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth
from tests.helpers import refine_on_truth, truth_ate_m

if TYPE_CHECKING:
    from pathlib import Path

    from qrgraph.api.refine import RefineResult

pytestmark = pytest.mark.slow  # every test renders a session or uses one rendered here

K3_FREE_D = (-0.11, 0.045, 0.0006, -0.0004, 0.0)


@pytest.fixture(scope="module")
def fx_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fx2")
    scenario = get_scenario("demo", duration_s=15.0, distortion_D=K3_FREE_D)
    error = CalibrationError(fx_scale=1.02, fy_scale=1.02)
    simulate(replace(scenario, calibration_error=error), out, seed=3, force=True)
    return out


def run(session: Path, options: RefineOptions, *, true_calibration: bool = False) -> RefineResult:
    truth = load_truth(session).cameras[0].calibration
    return refine_on_truth(session, options, calibrations={"": truth} if true_calibration else None)


ate_m = truth_ate_m


def test_published_calibration_is_what_the_simulator_says(fx_session: Path) -> None:
    truth = load_truth(fx_session).cameras[0].calibration
    result = run(fx_session, RefineOptions())
    published = result.problem.cameras["camera"].calibration
    assert published.fx == pytest.approx(1.02 * truth.fx)
    assert published.fy == pytest.approx(1.02 * truth.fy)
    assert published.cx == pytest.approx(truth.cx)
    assert result.summary.calibration == ()
    assert "calibration" not in result.summary.to_json()
    assert result.solution.cameras == ()


def test_refine_intrinsics_recovers_fx_and_the_ate(fx_session: Path) -> None:
    truth = load_truth(fx_session).cameras[0].calibration
    # Without the level-plane default: with it, every run is better, but this 15 s session
    # leaves fx 0.3 % uncertain, which costs more against the better true-calibration run:
    # ratios 1.19, 1.12, 1.11 on seeds 3, 1, 2 (1.42, 1.35, 1.35 before the principal point
    # and distortion were held; without the plane 1.02, 1.05, 1.03; measured 2026-12-20).
    options = RefineOptions(planar=False)
    reference = run(fx_session, options, true_calibration=True)
    wrong = run(fx_session, options)
    fixed = run(fx_session, replace(options, selfcal=SelfCalSettings()))
    (entry,) = fixed.summary.calibration
    fx, fy = entry["intrinsics"]["fx"], entry["intrinsics"]["fy"]
    assert abs(fx["estimated"] - truth.fx) <= 0.003 * truth.fx
    assert abs(fy["estimated"] - truth.fy) <= 0.003 * truth.fy
    assert fx["published"] == pytest.approx(1.02 * truth.fx)
    assert fx["sigma"] > 0
    assert any(flag.startswith("published fx off by") for flag in entry["flags"])
    ate_true = ate_m(fx_session, reference)
    assert ate_m(fx_session, fixed) <= 1.2 * ate_true
    assert ate_m(fx_session, wrong) > 1.2 * ate_true  # the error mattered
    assert reference.solution.cameras == ()


@pytest.fixture(scope="module")
def rendered_fx_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """18 s of the demo, fx and fy published 2 % too large, odometry 10x quieter: the session
    of ``scripts/calib_accuracy.py``, for the detector's own corners."""
    out = tmp_path_factory.mktemp("fx2-rendered")
    scenario = get_scenario("demo", duration_s=18.0, distortion_D=K3_FREE_D)
    scenario = replace(
        scenario,
        odometry=scenario.odometry.quieter(10),
        calibration_error=CalibrationError(fx_scale=1.02, fy_scale=1.02),
    )
    simulate(scenario, out, seed=3, force=True)
    return out


def test_from_the_images_a_wrong_focal_length_leaves_no_trace(rendered_fx_session: Path) -> None:
    """Corners from the detector, default options: fx comes back within 0.3 %, and the ATE
    within 20 % of the true calibration held fixed (0.97-1.12 over seeds 1-5, measured
    2026-12-20; seed 3: 0.99). That needs the principal point and the distortion, which the
    session finds consistent with the published values, held at them: estimated as well,
    they cost 10-26 % (docs/accuracy.md). Given the true CameraInfo, everything is held."""
    session = rendered_fx_session
    truth = load_truth(session).cameras[0].calibration
    options = RefineOptions()
    refined = replace(options, selfcal=SelfCalSettings())

    def ate_of(options: RefineOptions, *, true_calibration: bool) -> float:
        calibrations = {"": truth} if true_calibration else None
        inputs = SessionInputs(recording_path=session / "session.mcap", calibrations=calibrations)
        result = refine(inputs, map=session / "truth" / "landmarks.json", options=options)
        if result.solution.cameras:
            (entry,) = result.summary.calibration
            held = {n for n, row in entry["intrinsics"].items() if row["held"]}
            fx_held = "fx" in held
            assert fx_held == true_calibration
            assert held >= {"cx", "cy", "k1", "k2", "p1", "p2"}
            assert abs(entry["intrinsics"]["fx"]["estimated"] - truth.fx) <= 0.003 * truth.fx
        return ate_m(session, result)

    wrong = ate_of(refined, true_calibration=False)
    right = ate_of(refined, true_calibration=True)
    held = ate_of(options, true_calibration=True)
    assert wrong <= 1.2 * held
    assert right == pytest.approx(held, rel=0.02)
    assert ate_of(options, true_calibration=False) > 5 * held  # it mattered


def test_what_the_session_contradicts_is_estimated_and_the_rest_held(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """A principal point published 8 px and -6 px off, 1.6 and 2.2 sigma by itself (2.6 px
    and 2.3 px with the 0.5 px corner noise of this 15 s session): it is estimated, while the
    focal length and the distortion, published right, are held (one more solve). Against
    everything free the ATE goes from 8.7 to 7.0 mm (true calibration 6.1 mm; with a 3-sigma
    test the principal point was held too, 14.8 mm; measured 2026-12-20)."""
    out = tmp_path_factory.mktemp("pp")
    scenario = get_scenario("demo", duration_s=15.0, distortion_D=K3_FREE_D)
    error = CalibrationError(cx_px=8.0, cy_px=-6.0)
    simulate(replace(scenario, calibration_error=error), out, seed=3, force=True)
    truth = load_truth(out).cameras[0].calibration
    result = run(out, RefineOptions(selfcal=SelfCalSettings()))
    (entry,) = result.summary.calibration
    rows = entry["intrinsics"]
    assert {n for n, row in rows.items() if row["held"]} == {"fx", "fy", "k1", "k2", "p1", "p2"}
    for name, true in (("cx", truth.cx), ("cy", truth.cy)):
        assert abs(rows[name]["estimated"] - true) <= 3 * rows[name]["sigma"]
    (estimate,) = result.solution.cameras
    assert estimate.held == ("focal length", "distortion")
    assert estimate.free is not None
    assert estimate.estimated.fx == pytest.approx(estimate.published.fx, abs=1e-3)
    assert "calibration_pass_s" in result.summary.timings_s
    free = run(out, RefineOptions(selfcal=SelfCalSettings(hold_consistent=False)))
    assert free.solution.cameras[0].held == ()
    assert "calibration_pass_s" not in free.summary.timings_s
    assert ate_m(out, result) <= 1.05 * ate_m(out, free)


def test_held_selfcal_path_equals_the_default_graph(fx_session: Path) -> None:
    held = SelfCalSettings(intrinsics=False, extrinsics=False)
    default = run(fx_session, RefineOptions())
    same = run(fx_session, RefineOptions(selfcal=held))
    np.testing.assert_allclose(
        same.solution.T_map_base[:, :3, 3], default.solution.T_map_base[:, :3, 3], atol=1e-5
    )
    (entry,) = same.summary.calibration
    assert entry["intrinsics_estimated"] is False
    assert entry["flags"] == []


def test_refine_extrinsics_moves_a_wrong_mount_back(fx_session: Path) -> None:
    truth = load_truth(fx_session).cameras[0]
    session = run(fx_session, RefineOptions(), true_calibration=True).session
    T_wrong = truth.T_base_cam.copy()
    T_wrong[:3, :3] = rot_z(math.radians(2.0)) @ T_wrong[:3, :3]
    T_wrong[1, 3] += 0.03
    cameras = {"camera": replace(session.cameras["camera"], T_base_cam=T_wrong)}
    landmark_map = load_map(fx_session / "truth" / "landmarks.json")
    # The configured odometry noise, near the simulator's true noise: the covariance the
    # simulator reports is twice as wide, and with it the mount's yaw is 2.6 sigma off.
    problem, _ = make_session_problem(
        replace(session, cameras=cameras), landmark_map, odometry_noise=OdometryNoise()
    )
    selfcal = SelfCalSettings(intrinsics=False, extrinsics=True)
    solution = solve(problem, SolveSettings(graph=GraphSettings(selfcal=selfcal)))
    (estimate,) = solution.cameras
    assert estimate.extrinsic_sigmas is not None
    T_err = invert_T(truth.T_base_cam) @ estimate.T_base_cam_estimated
    # Planar motion observes the mount's rotation well and its translation weakly (hand-eye
    # calibration needs rotation about several axes): the rotation comes back from 2 deg,
    # the translation from 3 cm lies within 3 of its sigmas.
    assert rotation_deg(T_err[:3, :3]) <= 0.75
    assert np.all(np.abs(T_err[:3, 3]) <= 3 * estimate.extrinsic_sigmas[3:])
    assert float(np.max(estimate.extrinsic_sigmas[3:])) < 0.03
    flags = calibration_document(estimate)["flags"]
    assert any("T_base_cam" in flag for flag in flags)


def rotation_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, (float(np.trace(R)) - 1.0) / 2.0)))


def test_intrinsics_of_a_model_gtsam_lacks_are_refused(fx_session: Path) -> None:
    truth = load_truth(fx_session)
    with_k3 = replace(truth.cameras[0].calibration, D=np.array([-0.11, 0.045, 0.0, 0.0, -0.008]))
    dets = truth.detections(sigma_px=0.5)
    with pytest.raises(
        GraphError, match=r"camera 'camera' has distortion model 'plumb_bob'.*k3 = 0"
    ):
        refine(
            SessionInputs(recording_path=fx_session / "session.mcap", calibrations={"": with_k3}),
            options=RefineOptions(selfcal=SelfCalSettings()),
            detections=lambda _rec, _layout: dets,
        )
    held = SelfCalSettings(intrinsics=False, extrinsics=True)  # extrinsics work with any model
    result = refine(
        SessionInputs(recording_path=fx_session / "session.mcap", calibrations={"": with_k3}),
        options=RefineOptions(selfcal=held),
        detections=lambda _rec, _layout: dets,
    )
    assert result.summary.calibration[0]["extrinsics"]["sigmas_rad_m"] is not None


def test_time_offset_needs_odometry(fx_session: Path) -> None:
    dets = load_truth(fx_session).detections(sigma_px=0.5, seed=0)
    with pytest.raises(GraphError, match="--estimate-time-offset needs odometry"):
        refine(
            SessionInputs(recording_path=fx_session / "session.mcap", odom_topic=""),
            options=RefineOptions(time_offset=TimeOffsetSettings()),
            detections=lambda _rec, _layout: dets,
        )


def test_audit_reports_the_calibration_change(fx_session: Path, tmp_path: Path) -> None:
    dets = load_truth(fx_session).detections(sigma_px=0.5, seed=0)
    result = audit(
        fx_session / "session.mcap",
        map=fx_session / "truth" / "landmarks.json",
        options=AuditOptions(refine=RefineOptions(selfcal=SelfCalSettings())),
        detections=lambda _rec, _layout: dets,
    )
    result.write(tmp_path, OutputOptions(mcap=False))
    document = json.loads((tmp_path / "audit.json").read_text())
    (entry,) = document["calibration"]
    assert entry["intrinsics"]["fx"]["off_sigmas"] > 3
    assert any("published fx off by" in reason for reason in document["verdict"]["reasons"])
    html = (tmp_path / "report.html").read_text()
    assert 'id="calibration"' in html
    assert f"{entry['intrinsics']['fx']['estimated']:.4f}" in html
    held = [name for name, row in entry["intrinsics"].items() if row["held"]]
    assert "<th>solution uses</th>" in html
    assert html.count("<td>published</td>") == len(held)
    assert result.document["time_offset"] == []
