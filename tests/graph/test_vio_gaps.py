"""A session with long gaps between codes, under odometry that drifts more than it says.

The ``vio_gaps`` scenario's odometry reports a covariance about half as wide as its drift,
and the codes are in view for a few seconds every ~20 s. The session noise estimate
(:mod:`qrgraph.graph.odomnoise`) must loosen the odometry, and that must place the frames
that see a code closer to the truth than the wheel model's floors do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qrgraph.api.records import RefineOptions
from qrgraph.api.refine import refine
from qrgraph.graph.observations import OdometryNoise
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.session import simulate
from qrgraph.sim.truth import load_truth

pytestmark = pytest.mark.slow  # renders and detects a 110 s session

SEEN_RMS_BOUND_M = 0.012
"""Position RMS of the frames that see a code, seed 1: 8.3 mm loosened, 15.4 mm held to the
floors (on seed 3 the floors do better: ``docs/accuracy.md``, "Long gaps")."""


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("vio_gaps")
    simulate(get_scenario("vio_gaps"), out, seed=1, force=True)
    return out


def _seen_rms_m(
    session: Path, options: RefineOptions
) -> tuple[float, dict[str, object], list[str]]:
    truth = load_truth(session)
    seen = np.unique([row.stamp_ns for row in truth.corners if row.in_image])
    result = refine(session / "session.mcap", options=options)
    est = result.trajectory
    keep = np.isin(est.stamps_ns, seen)
    T = truth.trajectory.poses_at(est.stamps_ns[keep])
    errors = np.linalg.norm(T[:, :3, 3] - est.T_map_base[keep, :3, 3], axis=1)
    noise = result.summary.odometry_noise
    assert noise is not None
    return float(np.sqrt(np.mean(errors**2))), noise, [f.kind for f in result.findings]


def test_the_gaps_are_long(session: Path) -> None:
    truth = load_truth(session)
    seen = np.unique([row.stamp_ns for row in truth.corners if row.in_image])
    gaps_s = np.diff(seen) / 1e9
    assert np.count_nonzero(gaps_s >= 15.0) >= 3
    assert gaps_s.max() <= 30.0


def test_the_session_noise_is_loosened_and_places_the_seen_frames(session: Path) -> None:
    rms_m, noise, kinds = _seen_rms_m(session, RefineOptions())
    assert noise["loosened"] is True
    assert "odometry_noise_estimated" in kinds
    assert rms_m <= SEEN_RMS_BOUND_M
    floors = OdometryNoise()
    held_m, held, held_kinds = _seen_rms_m(
        session,
        RefineOptions(
            odom_sigma_m=floors.translation_floor_m, odom_sigma_rad=floors.rotation_floor_rad
        ),
    )
    assert held["loosened"] is False
    assert "odometry_noise_estimated" not in held_kinds
    assert held_m > SEEN_RMS_BOUND_M  # the bound is one the noise estimate is needed for


def test_frames_without_codes_are_composed_out_and_placed_again(
    session: Path, tmp_path: Path
) -> None:
    """Most frames see no code: the graph holds far fewer poses, the trajectory is the same."""
    truth = load_truth(session)
    composed = refine(session / "session.mcap", cache_dir=tmp_path)
    every = refine(
        session / "session.mcap",
        options=RefineOptions(compose_codeless=False),
        cache_dir=tmp_path,
    )
    est, all_frames = composed.trajectory, every.trajectory
    assert len(est.stamps_ns) == len(truth.trajectory)  # a pose at every camera frame
    np.testing.assert_array_equal(est.stamps_ns, all_frames.stamps_ns)
    assert every.summary.counts["frames_solved"] == len(est.stamps_ns)
    assert composed.summary.counts["frames_solved"] < len(est.stamps_ns) // 5
    T = truth.trajectory.poses_at(est.stamps_ns)
    ate = [
        float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - t.T_map_base[:, :3, 3]) ** 2, axis=1))))
        for t in (est, all_frames)
    ]
    assert abs(ate[0] - ate[1]) < 0.01 * ate[1]
    moved = np.linalg.norm(est.T_map_base[:, :3, 3] - all_frames.T_map_base[:, :3, 3], axis=1)
    assert float(np.max(moved)) < 0.05 * ate[1]
