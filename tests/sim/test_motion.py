"""True motion, wheel odometry and online localization of the simulator."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.errors import SimulationError
from qrgraph.geometry import invert_T, quat_xyzw_to_matrix, yaw_of
from qrgraph.sim.motion import (
    NS_PER_S,
    LocalizationModel,
    OdometryModel,
    PathSpec,
    PlanarMotion,
    sensor_stamps,
    simulate_localization,
    simulate_motion,
    simulate_odometry,
)
from qrgraph.sim.scenarios import SCENARIOS, get_scenario

START_NS = 1_700_000_000_000_000_000
LOOP = np.array([[1.0, 1.0], [4.0, 1.0], [4.0, 3.0], [1.0, 3.0]])


@pytest.fixture(scope="module")
def loop_motion() -> PlanarMotion:
    return simulate_motion(PathSpec(waypoints_xy=LOOP), start_stamp_ns=START_NS, duration_s=60.0)


def test_motion_is_realistic(loop_motion):
    m = loop_motion
    dt = m.step_ns / NS_PER_S
    assert m.v_m_s.max() <= 0.5 + 1e-12
    assert np.median(m.v_m_s[m.v_m_s > 0.05]) > 0.3
    assert np.degrees(np.abs(m.omega_rad_s).max()) <= 60.0
    assert np.abs(np.diff(m.v_m_s)).max() / dt <= 0.4 + 1e-9
    assert np.abs(np.diff(m.omega_rad_s)).max() / dt <= 1.5 + 1e-9
    # smooth heading: never jumps between steps
    assert np.abs(np.diff(m.yaw_rad)).max() < math.radians(60) * dt + 1e-12
    # stays near the loop: inside its bounding box grown by the corner cutting slack
    assert m.x_m.min() > 0.7
    assert m.x_m.max() < 4.3
    assert m.y_m.min() > 0.7
    assert m.y_m.max() < 3.3
    # completes laps: turns through at least 2 full circles counter-clockwise in 60 s
    assert m.yaw_rad[-1] - m.yaw_rad[0] > 4 * math.pi


def test_pose_between_steps_is_the_exact_arc(loop_motion):
    m = loop_motion
    for i in (10, 1234, 5000, 9000):
        stamp = m.start_stamp_ns + i * m.step_ns
        assert m.pose_at(stamp) == pytest.approx((m.x_m[i], m.y_m[i], m.yaw_rad[i]), abs=1e-12)
        # the end of the step, reached from inside the step, is the next state
        end = m.pose_at(stamp + m.step_ns - 1)
        assert end == pytest.approx((m.x_m[i + 1], m.y_m[i + 1], m.yaw_rad[i + 1]), abs=1e-9)
    T = m.T_map_base(m.start_stamp_ns + 777 * m.step_ns + 1234)
    assert T[2, 3] == 0.0
    assert T[:3, 2].tolist() == [0.0, 0.0, 1.0]


def test_motion_rejects_stamps_outside_and_bad_paths(loop_motion):
    with pytest.raises(SimulationError, match="outside the simulated motion"):
        loop_motion.pose_at(START_NS - 1)
    with pytest.raises(SimulationError, match=r"waypoints_xy must have shape \(N >= 2, 2\)"):
        PathSpec(waypoints_xy=np.zeros((1, 2)))
    with pytest.raises(SimulationError, match="path speed must be in"):
        PathSpec(waypoints_xy=LOOP, speed_m_s=3.0)
    with pytest.raises(SimulationError, match="duration must be positive"):
        simulate_motion(PathSpec(waypoints_xy=LOOP), start_stamp_ns=0, duration_s=0.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_paths_respect_the_limits(name):
    scenario = get_scenario(name, duration_s=40.0)
    m = simulate_motion(scenario.path, start_stamp_ns=0, duration_s=scenario.duration_s)
    cruise = m.v_m_s[m.v_m_s > 0.05]
    assert 0.3 <= np.median(cruise) <= 1.0
    assert np.degrees(np.abs(m.omega_rad_s).max()) <= 60.0
    room = scenario.room
    assert room.x_min_m + 0.2 < m.x_m.min()
    assert m.x_m.max() < room.x_max_m - 0.2
    assert room.y_min_m + 0.2 < m.y_m.min()
    assert m.y_m.max() < room.y_max_m - 0.2


def test_sensor_stamps_rate_jitter_and_order():
    rng = np.random.default_rng(1)
    stamps = sensor_stamps(
        START_NS, START_NS + 10 * NS_PER_S, rate_hz=10.0, phase_s=0.013, jitter_s=0.002, rng=rng
    )
    assert len(stamps) == 100
    assert stamps.dtype == np.int64
    assert (np.diff(stamps) > 0).all()
    nominal = START_NS + 13_000_000 + np.arange(100) * 100_000_000
    offsets = stamps - nominal
    assert np.abs(offsets).max() <= 6_000_000
    assert offsets.std() > 1_000_000
    with pytest.raises(SimulationError, match="sensor rate must be positive, found 0"):
        sensor_stamps(0, 1, rate_hz=0, phase_s=0.0, jitter_s=0.0, rng=rng)


def _relative_truth(motion: PlanarMotion, stamps_ns: np.ndarray) -> np.ndarray:
    T_odom_map = invert_T(motion.T_map_base(int(stamps_ns[0])))
    return np.array([T_odom_map @ motion.T_map_base(int(s)) for s in stamps_ns])


def test_exact_odometry_integrates_to_the_truth(loop_motion):
    model = OdometryModel().exact()
    odom = simulate_odometry(loop_motion, model, np.random.default_rng(0))
    trajectory = odom.trajectory
    assert trajectory.frame_id == "odom"
    assert trajectory.child_frame_id == "base_link"
    truth = _relative_truth(loop_motion, trajectory.stamps_ns)
    assert np.abs(trajectory.positions_xyz[:, :2] - truth[:, :2, 3]).max() < 1e-6
    yaws = [yaw_of(quat_xyzw_to_matrix(q)) for q in trajectory.orientations_quat_xyzw]
    true_yaws = [yaw_of(T[:3, :3]) for T in truth]
    assert np.abs(np.angle(np.exp(1j * (np.array(yaws) - true_yaws)))).max() < 1e-9
    # the reported twist is the increment over the step
    moving = odom.v_m_s > 0.2
    assert np.median(odom.v_m_s[moving]) == pytest.approx(0.5, abs=0.02)


def test_odometry_drifts_like_wheels(loop_motion):
    model = OdometryModel(scale_error=0.02, yaw_rate_bias_rad_s=math.radians(0.5))
    odom = simulate_odometry(loop_motion, model, np.random.default_rng(4))
    exact = simulate_odometry(loop_motion, model.exact(), np.random.default_rng(4))
    p = odom.trajectory.positions_xyz[:, :2]
    q = exact.trajectory.positions_xyz[:, :2]
    length = np.hypot(*np.diff(p, axis=0).T).sum()
    true_length = np.hypot(*np.diff(q, axis=0).T).sum()
    assert length / true_length == pytest.approx(1.02, abs=0.003)
    error = np.hypot(*(p - q).T)
    assert error[-1] > 0.1  # drift accumulates over ~25 m ...
    assert error[: len(error) // 10].max() < 0.1  # ... from a small start
    # own rate, not aligned with a 10 Hz camera that starts at the session start
    stamps = odom.trajectory.stamps_ns
    assert np.median(np.diff(stamps)) == pytest.approx(NS_PER_S / 50, rel=0.01)
    assert not np.isin(stamps, START_NS + np.arange(600) * 100_000_000).any()
    # reported covariance grows and stays symmetric positive definite
    cov = odom.trajectory.covariances
    assert cov is not None
    assert cov[-1, 0, 0] > cov[10, 0, 0] > 0
    assert cov[-1, 5, 5] > cov[10, 5, 5] > 0
    assert np.all(np.linalg.eigvalsh(cov[-1]) > 0)


def test_odometry_is_deterministic_by_seed(loop_motion):
    a = simulate_odometry(loop_motion, OdometryModel(), np.random.default_rng(9))
    b = simulate_odometry(loop_motion, OdometryModel(), np.random.default_rng(9))
    c = simulate_odometry(loop_motion, OdometryModel(), np.random.default_rng(10))
    assert np.array_equal(a.trajectory.positions_xyz, b.trajectory.positions_xyz)
    assert np.array_equal(a.trajectory.stamps_ns, b.trajectory.stamps_ns)
    assert not np.array_equal(a.trajectory.positions_xyz, c.trajectory.positions_xyz)


def test_localization_errors_are_centimetres_with_rare_jumps(loop_motion):
    model = LocalizationModel(jump_rate_hz=0.0)
    loc = simulate_localization(loop_motion, model, np.random.default_rng(2)).trajectory
    truth = np.array([loop_motion.T_map_base(int(s))[:2, 3] for s in loc.stamps_ns])
    error = np.hypot(*(loc.positions_xyz[:, :2] - truth).T)
    assert 0.005 < np.median(error) < 0.08
    assert error.max() < 0.2
    assert loc.frame_id == "map"
    assert np.median(np.diff(loc.stamps_ns)) == pytest.approx(NS_PER_S / 5, rel=0.02)
    jumpy = replace(model, jump_rate_hz=0.2, jump_sigma_m=0.5)
    stream = simulate_localization(loop_motion, jumpy, np.random.default_rng(2))
    assert 4 <= len(stream.jump_stamps_ns) <= 25
    truth = np.array([loop_motion.T_map_base(int(s))[:2, 3] for s in stream.trajectory.stamps_ns])
    error = np.hypot(*(stream.trajectory.positions_xyz[:, :2] - truth).T)
    assert error.max() > 0.3


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(
    speed=st.floats(0.3, 1.0),
    dx=st.floats(1.0, 4.0),
    dy=st.floats(1.0, 4.0),
)
def test_any_rectangle_loop_is_driven_within_limits(speed, dx, dy):
    path = PathSpec(
        waypoints_xy=np.array([[0.0, 0.0], [dx, 0.0], [dx, dy], [0.0, dy]]), speed_m_s=speed
    )
    m = simulate_motion(path, start_stamp_ns=0, duration_s=8.0, step_s=0.01)
    assert m.v_m_s.max() <= speed + 1e-12
    assert np.degrees(np.abs(m.omega_rad_s).max()) <= 50.0 + 1e-9
    assert m.x_m.min() > -0.5
    assert m.x_m.max() < dx + 0.5
    assert m.y_m.min() > -0.5
    assert m.y_m.max() < dy + 0.5
