"""Camera mounts on a rig of two cameras, estimated by default (``--refine-extrinsics auto``).

The rendered stereo scenario: a forward pinhole and a right-looking fisheye at other rates and
phases. Detections are the truth corners plus 0.5 px noise; the map is the truth map.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.records import RefineOptions
from qrgraph.api.session import make_session_problem
from qrgraph.geometry import invert_T, rot_z
from qrgraph.graph.estimate import estimate
from qrgraph.graph.observations import OdometryNoise
from qrgraph.io.mapfile import load_map
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth
from qrgraph.types import of_kind
from tests.helpers import refine_on_truth, truth_ate_m

if TYPE_CHECKING:
    from pathlib import Path

    from qrgraph.graph.estimate import Estimate

pytestmark = pytest.mark.slow  # renders a session


@pytest.fixture(scope="module")
def stereo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("stereo")
    simulate(get_scenario("stereo", duration_s=12.0), out, seed=2, force=True)
    return out


run = refine_on_truth
ate_m = truth_ate_m


def test_a_rig_estimates_its_mounts_and_holds_those_the_session_confirms(stereo: Path) -> None:
    result = run(stereo, RefineOptions())
    (chosen,) = of_kind(result.findings, "camera_mounts_refined")
    assert chosen.data["reference_camera"] == "front"  # the camera with the most detections
    # The rendered mounts are exact: the right camera's estimate confirms its tf, so it is held.
    (held,) = of_kind(result.findings, "mount_held")
    assert held.subject == "right"
    by_camera = {c["camera"]: c for c in result.summary.calibration}
    assert by_camera["right"]["extrinsics"]["held"] is True
    assert by_camera["front"]["extrinsics"]["change_m"] < 1e-6  # the reference stays at its tf
    held_all = run(stereo, RefineOptions(extrinsics="off"))
    assert held_all.summary.calibration == ()
    assert not of_kind(held_all.findings, "camera_mounts_refined")
    assert ate_m(stereo, result) == pytest.approx(ate_m(stereo, held_all), abs=2e-4)
    assert ate_m(stereo, result) < 0.01


def test_a_wrong_mount_on_a_rig_is_estimated_back(stereo: Path) -> None:
    truth = load_truth(stereo)
    session = run(stereo, RefineOptions(extrinsics="off")).session
    true_right = next(c for c in truth.cameras if c.name == "right").T_base_cam
    T_wrong = true_right.copy()
    T_wrong[:3, :3] = rot_z(math.radians(1.5)) @ T_wrong[:3, :3]
    T_wrong[0, 3] += 0.02
    cameras = {**session.cameras, "right": replace(session.cameras["right"], T_base_cam=T_wrong)}
    problem, _ = make_session_problem(
        replace(session, cameras=cameras),
        load_map(stereo / "truth" / "landmarks.json"),
        odometry_noise=OdometryNoise(),
    )
    auto = estimate(problem, RefineOptions().solve_settings(problem))
    held = estimate(problem, RefineOptions(extrinsics="off").solve_settings(problem))
    right = next(c for c in auto.solution.cameras if c.camera == "right")
    assert right.extrinsics_refined
    assert not right.mount_held
    T_err = invert_T(true_right) @ right.T_base_cam_estimated
    angle = math.degrees(math.acos(min(1.0, (float(np.trace(T_err[:3, :3])) - 1.0) / 2.0)))
    assert angle < 0.2
    assert float(np.linalg.norm(T_err[:3, 3])) < 0.005

    def ate(found: Estimate) -> float:
        T = found.solution.T_map_base
        true = truth.trajectory.poses_at(problem.frame_stamps_ns)
        return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - true[:, :3, 3]) ** 2, axis=1))))

    assert ate(auto) < 0.01
    assert ate(auto) < 0.5 * ate(held)
