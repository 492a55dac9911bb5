"""Named simulation scenarios: a room, its labels, a rig, a path and sensor models.

A scenario is a pure description; :func:`qrgraph.sim.session.simulate` draws everything
random (sensor noise, stamp jitter, lighting, textures) from its ``seed``. Each factory in
:data:`SCENARIOS` takes keyword overrides (``duration_s``, ``camera_rate_hz``, ``width_px``,
``height_px``, ``jpeg_quality``, ``supersampling``, ``speed_m_s``, ``localization``);
:func:`get_scenario` builds one by name.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Final

import numpy as np

from qrgraph.errors import SimulationError
from qrgraph.sim.motion import LocalizationModel, OdometryModel, PathSpec
from qrgraph.sim.render import RenderSettings
from qrgraph.sim.scene import (
    CameraSpec,
    LandmarkSpec,
    PayloadFormat,
    Room,
    camera_mount,
    make_calibration,
    make_landmark,
    shift_payload,
)

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping, Sequence

    from qrgraph.types import CameraCalibration


DEFAULT_START_STAMP_NS: Final = 1_700_000_000_000_000_000
"""Session start (2023-11-14T22:13:20Z), so stamps look like a real robot's clock."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """Everything that defines a simulated session except the random seed.

    ``calibration_error`` makes every camera publish a wrong CameraInfo (the images follow
    the true calibration); ``image_delay_ns`` stamps every image (and its CameraInfo) that
    much after its true capture time, which is the odometry's clock. ``looped_lap`` drives one
    closed lap of ``path`` (:func:`qrgraph.sim.motion.closed_lap`) again and again for about
    ``duration_s`` (a whole number of laps): the cameras render the first lap only, and later
    laps carry the same JPEG bytes at stamps one lap period on, while odometry and
    localization run on with fresh noise, so a long session costs one lap of rendering.
    """

    name: str
    description: str
    room: Room
    landmarks: tuple[LandmarkSpec, ...]
    rig: tuple[CameraSpec, ...]
    path: PathSpec
    duration_s: float
    odometry: OdometryModel = field(default_factory=OdometryModel)
    localization: LocalizationModel | None = field(default_factory=LocalizationModel)
    render: RenderSettings = field(default_factory=RenderSettings)
    start_stamp_ns: int = DEFAULT_START_STAMP_NS
    calibration_error: CalibrationError | None = None
    image_delay_ns: int = 0
    looped_lap: bool = False

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            msg = f"scenario {self.name!r}: duration must be positive, found {self.duration_s} s"
            raise SimulationError(msg)
        if not self.rig:
            msg = f"scenario {self.name!r} has no camera"
            raise SimulationError(msg)
        _require_unique(self.name, "landmark id", [lm.landmark_id for lm in self.landmarks])
        _require_unique(self.name, "camera name", [cam.name for cam in self.rig])
        _require_unique(self.name, "camera frame_id", [cam.frame_id for cam in self.rig])
        for lm in self.landmarks:
            if not self.room.contains(lm.position_m):
                msg = (
                    f"scenario {self.name!r}: landmark {lm.landmark_id!r} at"
                    f" {lm.position_m.tolist()} m is outside the room"
                )
                raise SimulationError(msg)
        margin = 0.3
        for x, y in self.path.waypoints_xy:
            inside = (
                self.room.x_min_m + margin <= x <= self.room.x_max_m - margin
                and self.room.y_min_m + margin <= y <= self.room.y_max_m - margin
            )
            if not inside:
                msg = (
                    f"scenario {self.name!r}: waypoint ({x}, {y}) m is not at least {margin} m"
                    " inside the room"
                )
                raise SimulationError(msg)


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationError:
    """How a published CameraInfo differs from the true calibration.

    ``fx_scale``/``fy_scale`` multiply the focal lengths, ``cx_px``/``cy_px`` shift the
    principal point and ``k1`` is added to the first distortion coefficient.
    """

    fx_scale: float = 1.0
    fy_scale: float = 1.0
    cx_px: float = 0.0
    cy_px: float = 0.0
    k1: float = 0.0

    def published(self, calibration: CameraCalibration) -> CameraCalibration:
        """The calibration a camera with this error publishes instead of ``calibration``."""
        K = calibration.K.copy()
        K[0, 0] *= self.fx_scale
        K[1, 1] *= self.fy_scale
        K[0, 2] += self.cx_px
        K[1, 2] += self.cy_px
        D = calibration.D.copy()
        if D.size:
            D[0] += self.k1
        return replace(calibration, K=K, D=D)


def _require_unique(scenario: str, what: str, values: list[str]) -> None:
    seen: set[str] = set()
    for value in values:
        if value in seen:
            msg = f"scenario {scenario!r}: {what} {value!r} appears more than once"
            raise SimulationError(msg)
        seen.add(value)


def _moved(
    scenario: str,
    landmarks: Sequence[LandmarkSpec],
    moved_labels: Mapping[str, Sequence[float]] | None,
) -> tuple[LandmarkSpec, ...]:
    """``landmarks`` with the payloads of ``moved_labels`` (id -> offset (3,) m) shifted."""
    if not moved_labels:
        return tuple(landmarks)
    ids = [lm.landmark_id for lm in landmarks]
    unknown = sorted(set(moved_labels) - set(ids))
    if unknown:
        msg = f"scenario {scenario!r} has no landmark(s) {unknown} to move; it has {ids}"
        raise SimulationError(msg)
    return tuple(
        shift_payload(lm, moved_labels[lm.landmark_id]) if lm.landmark_id in moved_labels else lm
        for lm in landmarks
    )


def _render(jpeg_quality: int, supersampling: int) -> RenderSettings:
    return RenderSettings(jpeg_quality=jpeg_quality, supersampling=supersampling)


def _loop(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Counter-clockwise rectangle of waypoints (4, 2)."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _wall(
    number: int,
    payload_format: PayloadFormat,
    room: Room,
    side: str,
    *,
    at_m: tuple[float, float],
    size_m: float,
) -> LandmarkSpec:
    """A wall label on the ``side`` ('east', 'north', 'west', 'south') wall, facing in.

    ``at_m`` is (position along the wall's map axis, height).
    """
    along_m, height_m = at_m
    if side == "east":
        position, yaw = (room.x_max_m, along_m, height_m), 180.0
    elif side == "west":
        position, yaw = (room.x_min_m, along_m, height_m), 0.0
    elif side == "north":
        position, yaw = (along_m, room.y_max_m, height_m), -90.0
    elif side == "south":
        position, yaw = (along_m, room.y_min_m, height_m), 90.0
    else:
        msg = f"unknown wall side {side!r}; expected east, north, west or south"
        raise SimulationError(msg)
    return make_landmark(
        number, payload_format, mount="wall", position_m=position, yaw_deg=yaw, size_m=size_m
    )


_PLUMB_BOB_D: Final = (-0.11, 0.045, 0.0006, -0.0004, -0.008)
_RATIONAL_D: Final = (0.52, -0.03, 0.0004, -0.0006, 0.001, 0.72, 0.015, 0.002)
_FISHEYE_D: Final = (0.025, -0.008, 0.0015, -0.0004)


def _demo_room() -> Room:
    return Room(x_min_m=0.0, x_max_m=4.5, y_min_m=0.0, y_max_m=3.6, height_m=2.6)


def _demo_landmarks(room: Room) -> tuple[LandmarkSpec, ...]:
    """Two codes on each wall, where the loop's legs point; every payload format twice."""
    return (
        _wall(1, "json", room, "east", at_m=(0.72, 0.62), size_m=0.30),
        _wall(2, "paper", room, "east", at_m=(1.55, 0.81), size_m=0.30),
        _wall(3, "json_nosize", room, "north", at_m=(3.77, 0.57), size_m=0.30),
        _wall(4, "text", room, "north", at_m=(3.02, 0.74), size_m=0.22),
        _wall(5, "json", room, "west", at_m=(2.88, 0.66), size_m=0.29),
        _wall(6, "text", room, "west", at_m=(2.13, 0.55), size_m=0.22),
        _wall(7, "paper", room, "south", at_m=(0.70, 0.72), size_m=0.30),
        _wall(8, "json_nosize", room, "south", at_m=(1.51, 0.90), size_m=0.28),
    )


def _demo_path(speed_m_s: float) -> PathSpec:
    return PathSpec(waypoints_xy=_loop(1.1, 1.1, 3.4, 2.5), speed_m_s=speed_m_s)


def demo_scenario(
    *,
    duration_s: float = 18.0,
    camera_rate_hz: float = 5.0,
    width_px: int = 960,
    height_px: int = 540,
    jpeg_quality: int = 80,
    supersampling: int = 3,
    speed_m_s: float = 0.45,
    localization: bool = True,
    moved_labels: Mapping[str, Sequence[float]] | None = None,
    distortion_D: Sequence[float] = _PLUMB_BOB_D,
) -> Scenario:
    """A 4.5 m x 3.6 m room, one loop, one forward camera, eight wall codes.

    Every payload format appears twice; codes, lens and path are sized so that most frames
    hold a code at >= 3 px per module. ``distortion_D`` are the lens's plumb_bob
    coefficients (k3 = 0 gives a lens GTSAM's Cal3DS2 models natively). ``moved_labels``
    (id -> offset (3,) m) prints those labels' positions off by the offset (see
    :func:`qrgraph.sim.scene.shift_payload`).
    """
    room = _demo_room()
    camera = CameraSpec(
        name="camera",
        calibration=make_calibration(
            "camera_optical_frame",
            width_px=width_px,
            height_px=height_px,
            hfov_deg=56.0,
            distortion_model="plumb_bob",
            D=distortion_D,
            principal_offset_px=(4.3 * width_px / 960, -2.9 * height_px / 540),
        ),
        T_base_cam=camera_mount((0.18, 0.0, 0.42), pitch_deg=8.0),
        rate_hz=camera_rate_hz,
        phase_s=0.013,
    )
    return Scenario(
        name="demo",
        description="room loop, forward camera, eight wall codes of every payload format",
        room=room,
        landmarks=_moved("demo", _demo_landmarks(room), moved_labels),
        rig=(camera,),
        path=_demo_path(speed_m_s),
        duration_s=duration_s,
        localization=LocalizationModel() if localization else None,
        render=_render(jpeg_quality, supersampling),
    )


def corridor_scenario(
    *,
    duration_s: float = 40.0,
    camera_rate_hz: float = 10.0,
    width_px: int = 800,
    height_px: int = 600,
    jpeg_quality: int = 85,
    supersampling: int = 3,
    speed_m_s: float = 0.8,
    localization: bool = True,
    moved_labels: Mapping[str, Sequence[float]] | None = None,
) -> Scenario:
    """A 16 m x 2 m corridor driven out and back.

    The camera looks left (65 degrees off the heading), so it sees one wall going out and
    the other coming back. Rational-polynomial lens. ``moved_labels`` as in
    :func:`demo_scenario`.
    """
    room = Room(x_min_m=0.0, x_max_m=16.0, y_min_m=0.0, y_max_m=2.0, height_m=2.5)
    formats: tuple[PayloadFormat, ...] = ("json", "paper", "text", "json_nosize")
    landmarks = []
    number = 10
    for k, along in enumerate(np.arange(2.0, 15.0, 2.5)):
        landmarks.append(
            _wall(
                number,
                formats[k % 4],
                room,
                "north",
                at_m=(float(along), 0.6 + 0.1 * (k % 3)),
                size_m=0.3,
            )
        )
        landmarks.append(
            _wall(
                number + 1,
                formats[(k + 2) % 4],
                room,
                "south",
                at_m=(float(along) + 1.2, 0.7 + 0.1 * (k % 2)),
                size_m=0.3,
            )
        )
        number += 2
    landmarks.append(_wall(number, "json", room, "east", at_m=(1.0, 0.8), size_m=0.3))
    landmarks.append(_wall(number + 1, "paper", room, "west", at_m=(1.0, 0.8), size_m=0.3))
    waypoints = np.array(
        [[1.2, 0.75], [14.6, 0.75], [14.95, 1.0], [14.6, 1.25], [1.2, 1.25], [0.85, 1.0]]
    )
    camera = CameraSpec(
        name="camera",
        calibration=make_calibration(
            "camera_optical_frame",
            width_px=width_px,
            height_px=height_px,
            hfov_deg=70.0,
            distortion_model="rational_polynomial",
            D=_RATIONAL_D,
            principal_offset_px=(-3.0, 2.0),
        ),
        T_base_cam=camera_mount((0.2, 0.05, 0.5), yaw_deg=65.0, pitch_deg=8.0),
        rate_hz=camera_rate_hz,
        phase_s=0.021,
    )
    return Scenario(
        name="corridor",
        description="corridor out and back, left-looking camera, codes on both walls",
        room=room,
        landmarks=_moved("corridor", landmarks, moved_labels),
        rig=(camera,),
        path=PathSpec(waypoints_xy=waypoints, speed_m_s=speed_m_s, lookahead_m=0.5),
        duration_s=duration_s,
        localization=LocalizationModel() if localization else None,
        render=_render(jpeg_quality, supersampling),
    )


def lawnmower_scenario(
    *,
    duration_s: float = 45.0,
    camera_rate_hz: float = 10.0,
    width_px: int = 640,
    height_px: int = 480,
    jpeg_quality: int = 85,
    supersampling: int = 3,
    speed_m_s: float = 0.4,
    localization: bool = True,
) -> Scenario:
    """Rows over a 6 m x 5 m floor with a grid of floor codes; the camera is tilted down."""
    room = Room(x_min_m=0.0, x_max_m=6.0, y_min_m=0.0, y_max_m=5.0, height_m=2.6)
    formats: tuple[PayloadFormat, ...] = ("json", "text", "json_nosize")
    landmarks = []
    number = 30
    for i, x in enumerate((1.3, 2.8, 4.3)):
        for j, y in enumerate((1.0, 2.0, 3.0, 4.0)):
            yaw = (37.0 * (i * 4 + j) + 11.0) % 360.0 - 180.0
            landmarks.append(
                make_landmark(
                    number,
                    formats[(i + j) % 3],
                    mount="floor",
                    position_m=(x + 0.04 * j, y + 0.03 * i, 0.0),
                    yaw_deg=yaw,
                    size_m=0.18 + 0.02 * ((i + j) % 3),
                )
            )
            number += 1
    waypoints = []
    for row, y in enumerate((0.8, 1.8, 2.8, 3.8)):
        xs = (0.8, 5.2) if row % 2 == 0 else (5.2, 0.8)
        waypoints.extend([[xs[0], y], [xs[1], y]])
    waypoints.extend([[0.5, 4.2], [0.5, 0.8]])
    camera = CameraSpec(
        name="camera",
        calibration=make_calibration(
            "camera_optical_frame",
            width_px=width_px,
            height_px=height_px,
            hfov_deg=70.0,
            distortion_model="plumb_bob",
            D=_PLUMB_BOB_D,
            principal_offset_px=(2.0, 3.0),
        ),
        T_base_cam=camera_mount((0.25, 0.0, 0.5), pitch_deg=-55.0),
        rate_hz=camera_rate_hz,
        phase_s=0.007,
    )
    return Scenario(
        name="lawnmower",
        description="lawnmower rows over floor codes, downward-tilted camera",
        room=room,
        landmarks=tuple(landmarks),
        rig=(camera,),
        path=PathSpec(waypoints_xy=np.array(waypoints), speed_m_s=speed_m_s, lookahead_m=0.45),
        duration_s=duration_s,
        localization=LocalizationModel() if localization else None,
        render=_render(jpeg_quality, supersampling),
    )


def ceiling_scenario(
    *,
    duration_s: float = 30.0,
    camera_rate_hz: float = 10.0,
    width_px: int = 800,
    height_px: int = 600,
    jpeg_quality: int = 85,
    supersampling: int = 3,
    speed_m_s: float = 0.5,
    localization: bool = True,
) -> Scenario:
    """A loop under a grid of ceiling codes, seen by an upward camera (rational lens)."""
    room = Room(x_min_m=0.0, x_max_m=6.0, y_min_m=0.0, y_max_m=5.0, height_m=2.4)
    formats: tuple[PayloadFormat, ...] = ("text", "json", "json_nosize")
    landmarks = []
    number = 50
    for i, x in enumerate((1.2, 3.0, 4.8)):
        for j, y in enumerate((1.1, 2.5, 3.9)):
            yaw = (90.0 * ((i + 2 * j) % 4) + 7.0 * i - 180.0) % 360.0 - 180.0
            landmarks.append(
                make_landmark(
                    number,
                    formats[(i * 3 + j) % 3],
                    mount="ceiling",
                    position_m=(x, y, room.height_m),
                    yaw_deg=yaw,
                    size_m=0.30 if formats[(i * 3 + j) % 3] != "text" else 0.22,
                )
            )
            number += 1
    camera = CameraSpec(
        name="camera",
        calibration=make_calibration(
            "camera_optical_frame",
            width_px=width_px,
            height_px=height_px,
            hfov_deg=56.0,
            distortion_model="rational_polynomial",
            D=_RATIONAL_D,
            principal_offset_px=(1.5, -2.5),
        ),
        T_base_cam=camera_mount((0.0, 0.0, 0.45), pitch_deg=90.0),
        rate_hz=camera_rate_hz,
        phase_s=0.017,
    )
    return Scenario(
        name="ceiling",
        description="room loop under ceiling codes, upward camera",
        room=room,
        landmarks=tuple(landmarks),
        rig=(camera,),
        path=PathSpec(waypoints_xy=_loop(1.2, 1.1, 4.8, 3.9), speed_m_s=speed_m_s),
        duration_s=duration_s,
        localization=LocalizationModel() if localization else None,
        render=_render(jpeg_quality, supersampling),
    )


def stereo_scenario(
    *,
    duration_s: float = 25.0,
    camera_rate_hz: float = 10.0,
    width_px: int = 800,
    height_px: int = 600,
    jpeg_quality: int = 85,
    supersampling: int = 3,
    speed_m_s: float = 0.45,
    localization: bool = True,
) -> Scenario:
    """The demo room with two cameras, at different rates and phases.

    A forward pinhole, and a right-looking fisheye (equidistant) facing the walls the loop
    passes.
    """
    room = _demo_room()
    landmarks = (
        *_demo_landmarks(room),
        _wall(9, "json", room, "south", at_m=(3.41, 0.93), size_m=0.3),
        _wall(10, "text", room, "north", at_m=(1.02, 1.05), size_m=0.2),
    )
    front = CameraSpec(
        name="front",
        calibration=make_calibration(
            "front_optical_frame",
            width_px=width_px,
            height_px=height_px,
            hfov_deg=56.0,
            distortion_model="plumb_bob",
            D=_PLUMB_BOB_D,
            principal_offset_px=(3.0, -2.0),
        ),
        T_base_cam=camera_mount((0.18, 0.0, 0.42), pitch_deg=8.0),
        rate_hz=camera_rate_hz,
        phase_s=0.013,
    )
    right = CameraSpec(
        name="right",
        calibration=make_calibration(
            "right_optical_frame",
            width_px=width_px,
            height_px=height_px,
            hfov_deg=120.0,
            distortion_model="equidistant",
            D=_FISHEYE_D,
            principal_offset_px=(-1.5, 2.5),
        ),
        T_base_cam=camera_mount((0.0, -0.12, 0.5), yaw_deg=-90.0, pitch_deg=10.0),
        rate_hz=camera_rate_hz * 0.75,
        phase_s=0.041,
    )
    return Scenario(
        name="stereo",
        description="room loop, forward pinhole + right-looking fisheye camera",
        room=room,
        landmarks=landmarks,
        rig=(front, right),
        path=_demo_path(speed_m_s),
        duration_s=duration_s,
        localization=LocalizationModel() if localization else None,
        render=_render(jpeg_quality, supersampling),
    )


def vio_gaps_scenario(
    *,
    duration_s: float = 110.0,
    camera_rate_hz: float = 10.0,
    width_px: int = 640,
    height_px: int = 480,
    jpeg_quality: int = 80,
    supersampling: int = 1,
    speed_m_s: float = 0.5,
    localization: bool = False,
) -> Scenario:
    """An 18 m x 10 m hall, four wall codes, a right-looking narrow camera, drifting odometry.

    The loop runs 1.8 m from the walls and the camera (40 degree field of view) sees each
    mid-wall code for a few seconds, then none for about 19 s. The odometry comes at the
    camera's rate with a per-step noise about twice the wheel model's floors
    (:class:`~qrgraph.graph.observations.OdometryNoise`) and reports a covariance about half
    as wide as its drift (``covariance_factor`` 0.15), as a visual-inertial odometry might.
    """
    room = Room(x_min_m=0.0, x_max_m=18.0, y_min_m=0.0, y_max_m=10.0, height_m=3.0)
    landmarks = (
        _wall(1, "json", room, "south", at_m=(9.0, 0.8), size_m=0.30),
        _wall(2, "json", room, "east", at_m=(5.0, 0.7), size_m=0.30),
        _wall(3, "json", room, "north", at_m=(9.0, 0.9), size_m=0.30),
        _wall(4, "json", room, "west", at_m=(5.0, 0.75), size_m=0.30),
    )
    camera = CameraSpec(
        name="camera",
        calibration=make_calibration(
            "camera_optical_frame",
            width_px=width_px,
            height_px=height_px,
            hfov_deg=40.0,
            distortion_model="plumb_bob",
            D=_PLUMB_BOB_D,
            principal_offset_px=(2.0, -1.5),
        ),
        T_base_cam=camera_mount((0.0, -0.15, 0.6), yaw_deg=-90.0, pitch_deg=3.0),
        rate_hz=camera_rate_hz,
        phase_s=0.013,
    )
    odometry = OdometryModel(
        rate_hz=camera_rate_hz,
        phase_s=0.0037,
        scale_error=0.0,
        yaw_scale_error=0.0,
        yaw_rate_bias_rad_s=0.0,
        distance_noise_m2_per_m=7e-4,
        yaw_noise_rad2_per_rad=4e-4,
        yaw_noise_rad2_per_m=4e-4,
        lateral_noise_m2_per_m=7e-4,
        covariance_factor=0.15,
    )
    return Scenario(
        name="vio_gaps",
        description="hall loop, four codes seen now and then, odometry drifting 2x its covariance",
        room=room,
        landmarks=landmarks,
        rig=(camera,),
        path=PathSpec(waypoints_xy=_loop(1.8, 1.8, 16.2, 8.2), speed_m_s=speed_m_s),
        duration_s=duration_s,
        odometry=odometry,
        localization=LocalizationModel() if localization else None,
        render=_render(jpeg_quality, supersampling),
    )


SCENARIOS: Final[dict[str, Callable[..., Scenario]]] = {
    "demo": demo_scenario,
    "corridor": corridor_scenario,
    "lawnmower": lawnmower_scenario,
    "ceiling": ceiling_scenario,
    "stereo": stereo_scenario,
    "vio_gaps": vio_gaps_scenario,
}
"""Scenario factories by name; each takes keyword overrides only."""


def get_scenario(name: str, **overrides: object) -> Scenario:
    """The scenario ``name`` with keyword ``overrides`` (for example ``duration_s=5``)."""
    factory = SCENARIOS.get(name)
    if factory is None:
        msg = f"unknown scenario {name!r}; known scenarios: {sorted(SCENARIOS)}"
        raise SimulationError(msg)
    accepted = list(inspect.signature(factory).parameters)
    unknown = sorted(set(overrides) - set(accepted))
    if unknown:
        msg = f"scenario {name!r} has no parameter(s) {unknown}; it accepts {accepted}"
        raise SimulationError(msg)
    return factory(**overrides)


def describe_scenarios() -> dict[str, str]:
    """One-line descriptions by scenario name (built with the defaults)."""
    return {name: factory().description for name, factory in sorted(SCENARIOS.items())}
