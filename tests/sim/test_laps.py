"""A closed lap driven again and again, and the looped-lap session made of its frames."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import numpy as np
import pytest

from qrgraph.errors import SimulationError
from qrgraph.io.recording import open_recording
from qrgraph.io.tum import read_tum
from qrgraph.sim.motion import NS_PER_S, PathSpec, closed_lap, repeat_lap
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.session import simulate

START_NS = 1_700_000_000_000_000_000
IMAGES = "/camera/image_raw/compressed"


def _same_pose(a: tuple[float, float, float], b: tuple[float, float, float]) -> bool:
    turn = math.remainder(a[2] - b[2], 2 * math.pi)
    return math.hypot(a[0] - b[0], a[1] - b[1]) < 1e-9 and abs(turn) < 1e-9


@pytest.mark.parametrize("name", ["demo", "ceiling", "vio_gaps"])
def test_closed_lap_ends_as_it_starts_within_the_limits(name):
    path = get_scenario(name).path
    lap = closed_lap(path)
    dt = lap.step_ns / NS_PER_S
    start = (lap.x_m[0], lap.y_m[0], lap.yaw_rad[0])
    end = (lap.x_m[-1], lap.y_m[-1], lap.yaw_rad[-1])
    assert _same_pose(start, end)
    assert (end[2] - start[2]) == pytest.approx(2 * math.pi, abs=1e-9)  # one turn, not zero
    # the arcs of the steps join up: each state is the previous one driven for a step
    for i in (0, len(lap.v_m_s) // 3, len(lap.v_m_s) - 1):
        stamp = lap.start_stamp_ns + (i + 1) * lap.step_ns - 1
        assert lap.pose_at(stamp) == pytest.approx(
            (lap.x_m[i + 1], lap.y_m[i + 1], lap.yaw_rad[i + 1]), abs=1e-6
        )
    assert lap.v_m_s.max() <= path.speed_m_s + 1e-12
    assert lap.v_m_s.min() > 0.9 * path.speed_m_s
    assert np.abs(lap.omega_rad_s).max() <= path.max_yaw_rate_rad_s
    assert np.abs(np.diff(lap.omega_rad_s)).max() / dt <= 1.05 * path.max_yaw_accel_rad_s2
    # corners are cut inside the polygon (these paths are rectangles)
    low, high = path.waypoints_xy.min(axis=0), path.waypoints_xy.max(axis=0)
    assert lap.x_m.min() >= low[0] - 1e-9
    assert lap.x_m.max() <= high[0] + 1e-9
    assert lap.y_m.min() >= low[1] - 1e-9
    assert lap.y_m.max() <= high[1] + 1e-9


def test_repeated_lap_is_the_same_pose_one_period_on():
    lap = closed_lap(get_scenario("demo").path)
    period = lap.end_stamp_ns
    motion = repeat_lap(lap, start_stamp_ns=START_NS, duration_ns=5 * period + 123)
    assert motion.end_stamp_ns >= START_NS + 5 * period + 123
    rng = np.random.default_rng(0)
    for offset in rng.integers(0, period, 20):
        pose = motion.pose_at(START_NS + int(offset))
        for k in (1, 2, 4):
            assert _same_pose(motion.pose_at(START_NS + int(offset) + k * period), pose)
    # the heading keeps turning: four laps on, four more turns
    assert motion.yaw_rad[4 * len(lap.v_m_s)] - motion.yaw_rad[0] == pytest.approx(
        8 * math.pi, abs=1e-9
    )


def test_closed_lap_refuses_corners_that_do_not_fit():
    tight = PathSpec(waypoints_xy=np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.5], [0.0, 0.5]]))
    with pytest.raises(SimulationError, match=r"need .* m more between them"):
        closed_lap(tight)
    with pytest.raises(SimulationError, match="at least 3 waypoints"):
        closed_lap(PathSpec(waypoints_xy=np.array([[0.0, 0.0], [3.0, 0.0]])))
    hairpin = PathSpec(waypoints_xy=np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 0.01]]))
    with pytest.raises(SimulationError, match="at most 170 degrees"):
        closed_lap(hairpin)


def test_looped_lap_session_is_one_consistent_session(tmp_path):
    scenario = get_scenario(
        "demo", duration_s=40.0, camera_rate_hz=2.0, width_px=160, height_px=90, supersampling=1
    )
    odom_hz = 10.0  # fewer messages to write than the default 50 Hz
    scenario = replace(
        scenario, looped_lap=True, odometry=replace(scenario.odometry, rate_hz=odom_hz)
    )
    result = simulate(scenario, tmp_path, seed=5)
    assert result.laps == 3
    per_lap = result.rendered_frames
    assert result.frame_count == 3 * per_lap > 0

    recording = open_recording(tmp_path / "session.mcap")
    images, infos, odom, log_times = [], [], [], []
    for message in recording.messages():
        log_times.append(message.log_time_ns)
        header = getattr(message.message, "header", None)
        stamp = None if header is None else header.stamp.sec * NS_PER_S + header.stamp.nanosec
        if message.topic == IMAGES:
            images.append((stamp, bytes(message.message.data)))
        elif message.topic == "/camera/camera_info":
            infos.append(stamp)
        elif message.topic == "/odom":
            odom.append((stamp, message.message.pose.pose.position.x))
    assert log_times == sorted(log_times)
    stamps = np.array([s for s, _ in images])
    assert len(images) == result.frame_count
    assert np.all(np.diff(stamps) > 0)
    assert infos == stamps.tolist()
    # frame k + N is frame k again: the same bytes, one lap period later
    period = int(stamps[per_lap] - stamps[0])
    assert period > 0
    for k in range(len(images) - per_lap):
        assert images[k + per_lap][1] == images[k][1]
        assert stamps[k + per_lap] - stamps[k] == period
    assert len({data for _, data in images[:per_lap]}) == per_lap  # a lap's frames differ
    # the camera's rhythm carries on across the lap boundaries
    gaps = np.diff(stamps)
    assert gaps.max() - gaps.min() < 0.02 * NS_PER_S / 2.0

    # the truth closes: one lap on, the robot is where it was
    truth = read_tum(tmp_path / "truth" / "trajectory.tum")
    assert truth.stamps_ns.tolist() == stamps.tolist()
    for k in range(len(images) - per_lap):
        assert truth.positions_xyz[k + per_lap] == pytest.approx(truth.positions_xyz[k], abs=1e-9)
        q0, q1 = truth.orientations_quat_xyzw[k], truth.orientations_quat_xyzw[k + per_lap]
        assert abs(float(np.dot(q0, q1))) == pytest.approx(1.0, abs=1e-12)
    with (tmp_path / "truth" / "corners.csv").open() as f:
        rows = list(csv.DictReader(f))
    first = [(r["landmark_id"], r["corner"], r["u_px"], r["v_px"]) for r in rows
             if int(r["stamp_ns"]) < stamps[per_lap]]
    last = [(r["landmark_id"], r["corner"], r["u_px"], r["v_px"]) for r in rows
            if int(r["stamp_ns"]) >= stamps[2 * per_lap]]
    assert first == last
    assert first

    # odometry runs through the whole session with fresh noise, not a replayed lap
    odom_stamps = np.array([s for s, _ in odom])
    assert np.all(np.diff(odom_stamps) > 0)
    assert odom_stamps[0] <= stamps[0]
    assert odom_stamps[-1] >= stamps[-1]
    assert np.median(np.diff(odom_stamps)) == pytest.approx(NS_PER_S / odom_hz, rel=0.02)
    x = np.array([p for _, p in odom])
    lap_odom = int(np.searchsorted(odom_stamps, odom_stamps[0] + period))
    assert not np.allclose(x[lap_odom : 2 * lap_odom] - x[lap_odom], x[:lap_odom] - x[0])
