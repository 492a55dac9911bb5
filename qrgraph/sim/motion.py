"""Planar robot motion and the sensors that measure it: wheel odometry and online localization.

The true motion (:func:`simulate_motion`) is a unicycle following a closed waypoint path by
pure pursuit, with speed, yaw-rate and acceleration limits. Its twist is constant over each
step of ``step_ns``, so the pose between steps is an exact arc (:meth:`PlanarMotion.pose_at`):
the truth is defined at every nanosecond, not only at samples.

Wheel odometry (:func:`simulate_odometry`) measures the increment between its own stamps with
a scale error, a yaw-rate bias and random-walk noise, and integrates the increments in the
``odom`` frame. Online localization (:func:`simulate_localization`) reports the true pose in
``map`` plus a slowly varying bias, white noise and occasional jumps, like AMCL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import SimulationError
from qrgraph.geometry import BASE_FRAME, MAP_FRAME, ODOM_FRAME, matrix_to_quat_xyzw, rot_z
from qrgraph.types import Trajectory, format_span, format_stamp

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

NS_PER_S: Final = 1_000_000_000


def _ns(seconds: float) -> int:
    return round(seconds * NS_PER_S)


# --------------------------------------------------------------------------------------------
# Ground-truth motion


@dataclass(frozen=True, slots=True, kw_only=True)
class PathSpec:
    """A closed path through ``waypoints_xy`` (N, 2) in map, driven repeatedly.

    The robot starts at the first waypoint facing the second, accelerates to ``speed_m_s``
    and follows the polyline by pure pursuit with ``lookahead_m``; corners are cut smoothly.
    """

    waypoints_xy: F64
    speed_m_s: float = 0.5
    max_yaw_rate_rad_s: float = math.radians(50.0)
    max_accel_m_s2: float = 0.4
    max_yaw_accel_rad_s2: float = 1.5
    lookahead_m: float = 0.6

    def __post_init__(self) -> None:
        w = self.waypoints_xy
        if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 2:
            msg = f"waypoints_xy must have shape (N >= 2, 2), found {w.shape}"
            raise SimulationError(msg)
        if not 0 < self.speed_m_s <= 2.0:
            msg = f"path speed must be in (0, 2] m/s, found {self.speed_m_s}"
            raise SimulationError(msg)
        if not 0 < self.max_yaw_rate_rad_s <= math.radians(180):
            msg = f"max yaw rate must be in (0, 180] deg/s, found {self.max_yaw_rate_rad_s} rad/s"
            raise SimulationError(msg)
        if not self.lookahead_m > 0:
            msg = f"lookahead must be positive, found {self.lookahead_m} m"
            raise SimulationError(msg)


@dataclass(frozen=True, slots=True, kw_only=True)
class PlanarMotion:
    """True planar motion of ``base_link`` in ``map`` (z = 0, level).

    Step ``i`` starts at ``start_stamp_ns + i * step_ns`` in state ``x_m[i]``, ``y_m[i]``,
    ``yaw_rad[i]`` (unwrapped) and moves with forward speed ``v_m_s[i]`` and yaw rate
    ``omega_rad_s[i]``; the state arrays have one more entry than the twist arrays.
    """

    start_stamp_ns: int
    step_ns: int
    x_m: F64
    y_m: F64
    yaw_rad: F64
    v_m_s: F64
    omega_rad_s: F64

    def __post_init__(self) -> None:
        n = self.v_m_s.shape[0]
        for name in ("x_m", "y_m", "yaw_rad"):
            if getattr(self, name).shape != (n + 1,):
                msg = f"{name} must have shape ({n + 1},), found {getattr(self, name).shape}"
                raise ValueError(msg)
        if self.omega_rad_s.shape != (n,):
            msg = f"omega_rad_s must have shape ({n},), found {self.omega_rad_s.shape}"
            raise ValueError(msg)

    @property
    def end_stamp_ns(self) -> int:
        """Last stamp where the motion is defined."""
        return self.start_stamp_ns + self.step_ns * int(self.v_m_s.shape[0])

    def _locate(self, stamp_ns: int) -> tuple[int, float]:
        offset = int(stamp_ns) - self.start_stamp_ns
        if offset < 0 or int(stamp_ns) > self.end_stamp_ns:
            msg = (
                f"stamp {format_stamp(stamp_ns, None)} is outside the simulated motion"
                f" ({format_span(self.start_stamp_ns, self.end_stamp_ns, None)})"
            )
            raise SimulationError(msg)
        index = min(offset // self.step_ns, int(self.v_m_s.shape[0]) - 1)
        return index, (offset - index * self.step_ns) / NS_PER_S

    def pose_at(self, stamp_ns: int) -> tuple[float, float, float]:
        """``(x_m, y_m, yaw_rad)`` at ``stamp_ns``, exact along the step's arc."""
        i, dt = self._locate(stamp_ns)
        v, w = float(self.v_m_s[i]), float(self.omega_rad_s[i])
        start = (float(self.x_m[i]), float(self.y_m[i]), float(self.yaw_rad[i]))
        return _arc(start, v, w, dt)

    def twist_at(self, stamp_ns: int) -> tuple[float, float]:
        """``(v_m_s, omega_rad_s)`` at ``stamp_ns``."""
        i, _ = self._locate(stamp_ns)
        return float(self.v_m_s[i]), float(self.omega_rad_s[i])

    def T_map_base(self, stamp_ns: int) -> F64:
        """Pose (4, 4) of base_link in map at ``stamp_ns``."""
        x, y, yaw = self.pose_at(stamp_ns)
        return _planar_T(x, y, yaw)

    def trajectory(self, stamps_ns: npt.ArrayLike) -> Trajectory:
        """The true poses at ``stamps_ns`` (increasing) as a map -> base_link trajectory."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        poses = [self.pose_at(int(s)) for s in stamps]
        return _planar_trajectory(MAP_FRAME, stamps, poses, None)


def _arc(
    pose: tuple[float, float, float], v: float, w: float, dt: float
) -> tuple[float, float, float]:
    """Pose ``(x, y, yaw)`` after driving ``dt`` seconds at speed ``v`` and yaw rate ``w``."""
    x, y, yaw = pose
    dyaw = w * dt
    if abs(dyaw) < 1e-9:
        mid = yaw + 0.5 * dyaw
        return x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), yaw + dyaw
    radius = v / w
    return (
        x + radius * (math.sin(yaw + dyaw) - math.sin(yaw)),
        y - radius * (math.cos(yaw + dyaw) - math.cos(yaw)),
        yaw + dyaw,
    )


def _planar_T(x: float, y: float, yaw: float) -> F64:
    T = np.eye(4)
    T[:3, :3] = rot_z(yaw)
    T[0, 3], T[1, 3] = x, y
    return T


def _planar_trajectory(
    frame_id: str,
    stamps_ns: I64,
    poses: list[tuple[float, float, float]],
    covariances: F64 | None,
) -> Trajectory:
    xyz = np.array([[x, y, 0.0] for x, y, _ in poses], dtype=np.float64).reshape(-1, 3)
    quats = np.array(
        [matrix_to_quat_xyzw(rot_z(yaw)) for _, _, yaw in poses], dtype=np.float64
    ).reshape(-1, 4)
    return Trajectory(
        frame_id=frame_id,
        child_frame_id=BASE_FRAME,
        stamps_ns=stamps_ns,
        positions_xyz=xyz,
        orientations_quat_xyzw=quats,
        covariances=covariances,
    )


_PATH_SAMPLE_M: Final = 0.01


def _densify(waypoints_xy: F64) -> tuple[F64, float]:
    """Points (M, 2) every ~1 cm along the closed polyline, and its length."""
    points = np.vstack([waypoints_xy, waypoints_xy[:1]]).astype(np.float64)
    lengths = np.hypot(*np.diff(points, axis=0).T)
    total = float(lengths.sum())
    if total <= 0:
        msg = "the path's waypoints all coincide"
        raise SimulationError(msg)
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    s = np.arange(0.0, total, _PATH_SAMPLE_M)
    x = np.interp(s, cumulative, points[:, 0])
    y = np.interp(s, cumulative, points[:, 1])
    return np.column_stack([x, y]), total


def simulate_motion(
    path: PathSpec, *, start_stamp_ns: int, duration_s: float, step_s: float = 0.005
) -> PlanarMotion:
    """Drive ``path`` for ``duration_s`` from rest; the result covers the whole duration."""
    if not duration_s > 0:
        msg = f"duration must be positive, found {duration_s} s"
        raise SimulationError(msg)
    step_ns = _ns(step_s)
    n = math.ceil(duration_s / step_s)
    dense, _ = _densify(path.waypoints_xy)
    m = dense.shape[0]
    x, y = float(dense[0, 0]), float(dense[0, 1])
    heading = path.waypoints_xy[1] - path.waypoints_xy[0]
    yaw = math.atan2(float(heading[1]), float(heading[0]))
    v = w = 0.0
    index = 0
    dt = step_ns / NS_PER_S
    xs, ys, yaws = [x], [y], [yaw]
    vs, ws = [], []
    L = path.lookahead_m
    window = np.arange(-20, round((L + 0.5) / _PATH_SAMPLE_M))
    ahead = round(L / _PATH_SAMPLE_M)
    for _ in range(n):
        candidates = (index + window) % m
        d2 = (dense[candidates, 0] - x) ** 2 + (dense[candidates, 1] - y) ** 2
        index = int(candidates[int(np.argmin(d2))])
        target = dense[(index + ahead) % m]
        alpha = math.remainder(math.atan2(target[1] - y, target[0] - x) - yaw, 2 * math.pi)
        if abs(alpha) > math.radians(80):
            v_des, w_des = 0.0, math.copysign(path.max_yaw_rate_rad_s, alpha)
        else:
            w_des = 2.0 * max(v, 0.1) * math.sin(alpha) / L
            v_des = path.speed_m_s * max(0.2, math.cos(alpha) ** 2)
            if abs(w_des) > path.max_yaw_rate_rad_s:
                v_des = min(v_des, path.max_yaw_rate_rad_s * L / (2.0 * abs(math.sin(alpha))))
                w_des = math.copysign(path.max_yaw_rate_rad_s, w_des)
        dv = float(np.clip(v_des - v, -path.max_accel_m_s2 * dt, path.max_accel_m_s2 * dt))
        dw = float(
            np.clip(w_des - w, -path.max_yaw_accel_rad_s2 * dt, path.max_yaw_accel_rad_s2 * dt)
        )
        v += dv
        w = float(np.clip(w + dw, -path.max_yaw_rate_rad_s, path.max_yaw_rate_rad_s))
        x, y, yaw = _arc((x, y, yaw), v, w, dt)
        vs.append(v)
        ws.append(w)
        xs.append(x)
        ys.append(y)
        yaws.append(yaw)
    return PlanarMotion(
        start_stamp_ns=int(start_stamp_ns),
        step_ns=step_ns,
        x_m=np.array(xs),
        y_m=np.array(ys),
        yaw_rad=np.array(yaws),
        v_m_s=np.array(vs),
        omega_rad_s=np.array(ws),
    )


# --------------------------------------------------------------------------------------------
# A closed lap, driven again and again


def closed_lap(path: PathSpec, *, step_s: float = 0.005) -> PlanarMotion:
    """One lap of ``path`` that ends exactly where and as it starts (``start_stamp_ns`` 0).

    The lap runs straight legs between the waypoints and turns each corner with a yaw rate
    that ramps up at ``max_yaw_accel_rad_s2`` to at most ``max_yaw_rate_rad_s`` and back down,
    symmetric in time, so that every corner cuts its waypoint symmetrically and turns through
    exactly the polygon's angle there. Corners go at ``speed_m_s``; each leg keeps a whole
    number of steps, at that speed or a little below, so that the lap closes in position (to
    rounding) and in heading (a whole number of turns). It starts leaving the first
    waypoint's corner, heading to the second, already at speed. Raises
    :class:`~qrgraph.errors.SimulationError` where the corners do not fit between the waypoints.
    """
    waypoints = np.asarray(path.waypoints_xy, dtype=np.float64)
    n = waypoints.shape[0]
    if n < 3:
        msg = f"a closed lap needs at least 3 waypoints, found {n}"
        raise SimulationError(msg)
    edges = np.roll(waypoints, -1, axis=0) - waypoints
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    if np.any(lengths <= 0):
        msg = f"the lap's waypoints {waypoints.tolist()} repeat a point"
        raise SimulationError(msg)
    headings = np.arctan2(edges[:, 1], edges[:, 0])
    step_ns = _ns(step_s)
    dt = step_ns / NS_PER_S
    v = path.speed_m_s
    # corner k at waypoint k turns from edge k-1 to edge k; e_k is its tangent length
    corners = [_corner_rates(path, math.remainder(headings[k] - headings[k - 1], 2 * math.pi), dt)
               for k in range(n)]
    tangent = [_tangent_length(rates, v, dt) for rates in corners]
    vs: list[float] = []
    ws: list[float] = []
    for k in range(n):
        leg_m = float(lengths[k]) - tangent[k] - tangent[(k + 1) % n]
        if leg_m < 0:
            msg = (
                f"the lap's corners at waypoints {waypoints[k].tolist()} and"
                f" {waypoints[(k + 1) % n].tolist()} need {-leg_m:.3f} m more between them;"
                " move the waypoints apart or drive slower"
            )
            raise SimulationError(msg)
        steps = math.ceil(leg_m / (v * dt) - 1e-9)
        if steps > 0:
            vs.extend([leg_m / (steps * dt)] * steps)
            ws.extend([0.0] * steps)
        rates = corners[(k + 1) % n]
        vs.extend([v] * len(rates))
        ws.extend(rates)
    e0 = tangent[0]
    state = (
        float(waypoints[0, 0] + e0 * math.cos(headings[0])),
        float(waypoints[0, 1] + e0 * math.sin(headings[0])),
        float(headings[0]),
    )
    states = [state]
    for v_step, w_step in zip(vs, ws, strict=True):
        state = _arc(state, v_step, w_step, dt)
        states.append(state)
    xs, ys, yaws = (np.array(column) for column in zip(*states, strict=True))
    return PlanarMotion(
        start_stamp_ns=0,
        step_ns=step_ns,
        x_m=xs,
        y_m=ys,
        yaw_rad=yaws,
        v_m_s=np.array(vs),
        omega_rad_s=np.array(ws),
    )


def _corner_rates(path: PathSpec, turn_rad: float, dt: float) -> list[float]:
    """Yaw rates of a corner turning ``turn_rad``: ramp up, hold, ramp down, symmetric."""
    if abs(turn_rad) < 1e-12:
        return []
    if abs(turn_rad) > math.radians(170):
        msg = (
            f"a closed lap turns at most 170 degrees at a waypoint, found"
            f" {math.degrees(turn_rad):.1f}"
        )
        raise SimulationError(msg)
    accel = path.max_yaw_accel_rad_s2
    peak = min(0.95 * path.max_yaw_rate_rad_s, math.sqrt(abs(turn_rad) * accel))
    ramp = max(1, math.ceil(peak / accel / dt))
    hold = max(0, round((abs(turn_rad) - peak * ramp * dt) / (peak * dt)))
    up = [peak * (j + 0.5) / ramp for j in range(ramp)]
    profile = np.array([*up, *([peak] * hold), *up[::-1]])
    # scaled to turn exactly; the limits hold to the rounding of the step counts
    scale = math.copysign(abs(turn_rad) / (float(profile.sum()) * dt), turn_rad)
    return [float(w) for w in scale * profile]


def _tangent_length(rates: list[float], v: float, dt: float) -> float:
    """How far before (and after) its waypoint a corner of ``rates`` at speed ``v`` starts.

    A time-symmetric corner runs symmetric about the bisector of the two legs, so its chord
    is ``e`` times the sum of the two legs' unit directions.
    """
    if not rates:
        return 0.0
    state = (0.0, 0.0, 0.0)
    for w in rates:
        state = _arc(state, v, w, dt)
    x, y, turn = state
    bisector = (1.0 + math.cos(turn), math.sin(turn))
    return (x * bisector[0] + y * bisector[1]) / (bisector[0] ** 2 + bisector[1] ** 2)


def repeat_lap(lap: PlanarMotion, *, start_stamp_ns: int, duration_ns: int) -> PlanarMotion:
    """``lap`` (from :func:`closed_lap`) driven again and again from ``start_stamp_ns``.

    Every lap has the first lap's states, its heading a whole number of turns on, so that the
    pose at a stamp is the pose one lap period (``lap.end_stamp_ns``) later; the motion covers
    at least ``duration_ns``.
    """
    lap_steps = int(lap.v_m_s.shape[0])
    turns = (float(lap.yaw_rad[-1]) - float(lap.yaw_rad[0])) / (2 * math.pi)
    if lap_steps == 0 or abs(turns - round(turns)) > 1e-9:
        msg = f"the lap does not close in heading: it turns {turns} times"
        raise SimulationError(msg)
    closure_m = math.hypot(lap.x_m[-1] - lap.x_m[0], lap.y_m[-1] - lap.y_m[0])
    if closure_m > 1e-9:
        msg = f"the lap does not close in position: it ends {closure_m} m from its start"
        raise SimulationError(msg)
    steps = max(1, math.ceil(duration_ns / lap.step_ns))
    laps = math.ceil(steps / lap_steps)
    offsets = np.repeat(np.arange(laps + 1) * (2 * math.pi * round(turns)), lap_steps)

    def tiled(values: F64) -> F64:
        return np.concatenate([np.tile(values[:lap_steps], laps), values[:1]])[: steps + 1]
    return PlanarMotion(
        start_stamp_ns=int(start_stamp_ns),
        step_ns=lap.step_ns,
        x_m=tiled(lap.x_m),
        y_m=tiled(lap.y_m),
        yaw_rad=tiled(lap.yaw_rad) + offsets[: steps + 1],
        v_m_s=np.tile(lap.v_m_s, laps)[:steps],
        omega_rad_s=np.tile(lap.omega_rad_s, laps)[:steps],
    )


def sensor_stamps(
    start_ns: int,
    end_ns: int,
    *,
    rate_hz: float,
    phase_s: float,
    jitter_s: float,
    rng: np.random.Generator,
) -> I64:
    """Increasing stamps (N,) of a sensor running at ``rate_hz``.

    Nominal stamps start at ``start_ns + phase_s`` and run up to ``end_ns``; each is jittered
    by a Gaussian of ``jitter_s`` clipped at 3 sigma (and to [start, end]).
    """
    if not rate_hz > 0:
        msg = f"sensor rate must be positive, found {rate_hz} Hz"
        raise SimulationError(msg)
    period_ns = NS_PER_S / rate_hz
    first = start_ns + _ns(phase_s)
    count = max(0, math.floor((end_ns - first) / period_ns) + 1)
    nominal = first + np.round(np.arange(count) * period_ns).astype(np.int64)
    limit = min(3.0 * jitter_s, 0.45 / rate_hz)
    jitter = np.clip(
        rng.normal(0.0, jitter_s, count) if jitter_s > 0 else np.zeros(count), -limit, limit
    )
    stamps = nominal + np.round(jitter * NS_PER_S).astype(np.int64)
    stamps = np.clip(stamps, start_ns, end_ns)
    keep = np.concatenate([[True], np.diff(stamps) > 0]) if count else np.zeros(0, dtype=bool)
    return np.asarray(stamps[keep], dtype=np.int64)


# --------------------------------------------------------------------------------------------
# Wheel odometry


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryModel:
    """Errors of wheel odometry, applied to each increment between two odometry stamps.

    Measured distance = (1 + ``scale_error``) * true + noise of variance
    ``distance_noise_m2_per_m * |distance|``; measured turn = (1 + ``yaw_scale_error``) * true
    + ``yaw_rate_bias_rad_s`` * dt + noise of variance ``yaw_noise_rad2_per_rad * |turn| +
    yaw_noise_rad2_per_m * |distance|``; a lateral slip of variance
    ``lateral_noise_m2_per_m * |distance|``. So the pose error is a random walk in distance.
    The reported covariance grows by ``covariance_factor`` times each step's noise variance
    (4: twice as wide as the drift; below 1 the odometry drifts more than it says, as a
    visual-inertial odometry's often does).
    """

    rate_hz: float = 50.0
    phase_s: float = 0.0037
    stamp_jitter_s: float = 0.0005
    scale_error: float = 0.015
    yaw_scale_error: float = -0.01
    yaw_rate_bias_rad_s: float = math.radians(0.3)
    distance_noise_m2_per_m: float = 1e-4
    yaw_noise_rad2_per_rad: float = 4e-4
    yaw_noise_rad2_per_m: float = 2.5e-5
    lateral_noise_m2_per_m: float = 4e-6
    covariance_factor: float = 4.0

    def quieter(self, factor: float) -> OdometryModel:
        """The same odometry with every noise variance divided by ``factor`` (biases kept)."""
        return replace(
            self,
            distance_noise_m2_per_m=self.distance_noise_m2_per_m / factor,
            yaw_noise_rad2_per_rad=self.yaw_noise_rad2_per_rad / factor,
            yaw_noise_rad2_per_m=self.yaw_noise_rad2_per_m / factor,
            lateral_noise_m2_per_m=self.lateral_noise_m2_per_m / factor,
        )

    def exact(self) -> OdometryModel:
        """The same timing with every error set to zero."""
        return OdometryModel(
            rate_hz=self.rate_hz,
            phase_s=self.phase_s,
            stamp_jitter_s=self.stamp_jitter_s,
            scale_error=0.0,
            yaw_scale_error=0.0,
            yaw_rate_bias_rad_s=0.0,
            distance_noise_m2_per_m=0.0,
            yaw_noise_rad2_per_rad=0.0,
            yaw_noise_rad2_per_m=0.0,
            lateral_noise_m2_per_m=0.0,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryStream:
    """What the odometry publishes.

    ``trajectory`` is odom -> base_link with the reported covariances (ROS order);
    ``v_m_s`` (N,) and ``omega_rad_s`` (N,) are the measured body twist.
    """

    trajectory: Trajectory
    v_m_s: F64
    omega_rad_s: F64


def _relative(
    a: tuple[float, float, float], b: tuple[float, float, float]
) -> tuple[float, float, float]:
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return c * dx + s * dy, -s * dx + c * dy, b[2] - a[2]


def simulate_odometry(
    motion: PlanarMotion, model: OdometryModel, rng: np.random.Generator
) -> OdometryStream:
    """Integrate noisy increments at the odometry's own stamps; starts at identity in odom."""
    stamps = sensor_stamps(
        motion.start_stamp_ns,
        motion.end_stamp_ns,
        rate_hz=model.rate_hz,
        phase_s=model.phase_s,
        jitter_s=model.stamp_jitter_s,
        rng=rng,
    )
    truth = [motion.pose_at(int(s)) for s in stamps]
    x = y = yaw = 0.0
    var_xy = var_yaw = 0.0
    poses = [(x, y, yaw)]
    covs = [_odom_covariance(var_xy, var_yaw)]
    v_out = [0.0]
    w_out = [0.0]
    noise = rng.standard_normal((len(stamps), 3))
    for k in range(1, len(stamps)):
        dt = (int(stamps[k]) - int(stamps[k - 1])) / NS_PER_S
        dx, dy, dyaw = _relative(truth[k - 1], truth[k])
        dist = abs(dx)
        mx = (1 + model.scale_error) * dx + math.sqrt(model.distance_noise_m2_per_m * dist) * noise[
            k, 0
        ]
        my = dy + math.sqrt(model.lateral_noise_m2_per_m * dist) * noise[k, 1]
        yaw_var = model.yaw_noise_rad2_per_rad * abs(dyaw) + model.yaw_noise_rad2_per_m * dist
        myaw = (
            (1 + model.yaw_scale_error) * dyaw
            + model.yaw_rate_bias_rad_s * dt
            + math.sqrt(yaw_var) * noise[k, 2]
        )
        c, s = math.cos(yaw), math.sin(yaw)  # the increment is in the previous body frame
        x += c * mx - s * my
        y += s * mx + c * my
        yaw += myaw
        # reported covariance: the noise's random walk times covariance_factor, plus time
        factor = model.covariance_factor
        var_xy += factor * (model.distance_noise_m2_per_m + model.lateral_noise_m2_per_m) * dist
        var_yaw += factor * yaw_var + 1e-6 * dt
        poses.append((x, y, yaw))
        covs.append(_odom_covariance(var_xy, var_yaw))
        v_out.append(mx / dt if dt > 0 else 0.0)
        w_out.append(myaw / dt if dt > 0 else 0.0)
    trajectory = _planar_trajectory(ODOM_FRAME, stamps, poses, np.array(covs).reshape(-1, 6, 6))
    return OdometryStream(trajectory=trajectory, v_m_s=np.array(v_out), omega_rad_s=np.array(w_out))


def _odom_covariance(var_xy: float, var_yaw: float) -> F64:
    """ROS-order (x y z rx ry rz) covariance of a planar pose.

    z, roll and pitch are fixed by the floor, so they get a small constant variance.
    """
    return np.diag([var_xy, var_xy, 1e-6, 1e-6, 1e-6, var_yaw])


# --------------------------------------------------------------------------------------------
# Online localization (AMCL-like)


@dataclass(frozen=True, slots=True, kw_only=True)
class LocalizationModel:
    """Errors of an online localizer reporting base_link in map.

    The error is a bias (x, y, yaw) following an Ornstein-Uhlenbeck process of standard
    deviation ``bias_sigma_m`` / ``bias_sigma_rad`` and time constant ``bias_time_s``, plus
    white noise, plus jumps arriving at ``jump_rate_hz`` (Poisson) that add a Gaussian offset
    of ``jump_sigma_m`` / ``jump_sigma_rad`` to the bias, which then decays.
    """

    topic: str = "/amcl_pose"
    rate_hz: float = 5.0
    phase_s: float = 0.021
    stamp_jitter_s: float = 0.002
    bias_sigma_m: float = 0.03
    bias_sigma_rad: float = math.radians(1.0)
    bias_time_s: float = 8.0
    noise_sigma_m: float = 0.01
    noise_sigma_rad: float = math.radians(0.3)
    jump_rate_hz: float = 1.0 / 30.0
    jump_sigma_m: float = 0.25
    jump_sigma_rad: float = math.radians(4.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class LocalizationStream:
    """What the localizer publishes, and when it jumped.

    ``trajectory`` is map -> base_link with the reported covariances; ``jump_stamps_ns`` are
    the stamps of its jumps (truth, for tests).
    """

    trajectory: Trajectory
    jump_stamps_ns: I64


def simulate_localization(
    motion: PlanarMotion, model: LocalizationModel, rng: np.random.Generator
) -> LocalizationStream:
    """Poses at the localizer's stamps: truth composed with the bias and noise."""
    stamps = sensor_stamps(
        motion.start_stamp_ns,
        motion.end_stamp_ns,
        rate_hz=model.rate_hz,
        phase_s=model.phase_s,
        jitter_s=model.stamp_jitter_s,
        rng=rng,
    )
    sig = np.array([model.bias_sigma_m, model.bias_sigma_m, model.bias_sigma_rad])
    jump_sig = np.array([model.jump_sigma_m, model.jump_sigma_m, model.jump_sigma_rad])
    noise_sig = np.array([model.noise_sigma_m, model.noise_sigma_m, model.noise_sigma_rad])
    bias = rng.normal(0.0, 1.0, 3) * sig
    poses = []
    covs = []
    jumps = []
    last = int(stamps[0]) if len(stamps) else 0
    reported = np.array([0.05, 0.05, math.radians(2.0)])
    for stamp in stamps:
        dt = (int(stamp) - last) / NS_PER_S
        last = int(stamp)
        if dt > 0:
            decay = math.exp(-dt / model.bias_time_s)
            bias = bias * decay + math.sqrt(1 - decay * decay) * sig * rng.normal(0.0, 1.0, 3)
            if rng.random() < 1.0 - math.exp(-model.jump_rate_hz * dt):
                bias = bias + jump_sig * rng.normal(0.0, 1.0, 3)
                jumps.append(int(stamp))
        error = bias + noise_sig * rng.normal(0.0, 1.0, 3)
        x, y, yaw = motion.pose_at(int(stamp))
        poses.append((x + float(error[0]), y + float(error[1]), yaw + float(error[2])))
        covs.append(
            np.diag([reported[0] ** 2, reported[1] ** 2, 1e-6, 1e-6, 1e-6, reported[2] ** 2])
        )
    trajectory = _planar_trajectory(MAP_FRAME, stamps, poses, np.array(covs).reshape(-1, 6, 6))
    return LocalizationStream(trajectory=trajectory, jump_stamps_ns=np.array(jumps, dtype=np.int64))
