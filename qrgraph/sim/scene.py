"""The simulated world: a box room, QR landmarks with their payloads, and the camera rig.

Everything here is a frozen record with known truth; nothing is random. Landmarks are built
from a mount (wall, floor or ceiling), a centre position and a yaw following
``docs/conventions.md``; their payload text is derived from that truth, rounded as a person
would print it, in one of the formats of ``docs/formats.md``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from qrgraph import geometry
from qrgraph.errors import SimulationError
from qrgraph.geometry import invert_T, make_T, rot_y, rot_z
from qrgraph.types import CameraCalibration, Mount

F64 = npt.NDArray[np.float64]

PayloadFormat = Literal["json", "json_nosize", "text", "paper"]
"""How a label's payload is written: full JSON, JSON without ``size``, a plain-text id, or
the founding paper's ``{id: 1; position x: 40; ...}`` (centimetres, wall codes only)."""

PAYLOAD_FORMATS: Final = ("json", "json_nosize", "text", "paper")

SIZE_RANGE_M: Final = (0.10, 0.30)
"""Symbol edges the simulator prints (without quiet zone), inclusive."""

R_BASE_OPTICAL: Final = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Rotation of a camera optical frame (x right, y down, z forward) in ``base_link`` for a
camera looking along base +x with its image rows horizontal."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Room:
    """An axis-aligned box room in the map frame, floor at z = 0.

    The albedos (0..1) and the tile and panel pitches only shape the rendered background.
    """

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    height_m: float
    wall_albedo: float = 0.6
    floor_albedo: float = 0.38
    ceiling_albedo: float = 0.78
    floor_tile_m: float = 0.6
    ceiling_panel_m: float = 0.6
    lamp_every_panels: int = 4

    def __post_init__(self) -> None:
        if not (self.x_max_m > self.x_min_m and self.y_max_m > self.y_min_m):
            msg = (
                f"room x [{self.x_min_m}, {self.x_max_m}] m and y [{self.y_min_m},"
                f" {self.y_max_m}] m must each have max > min"
            )
            raise SimulationError(msg)
        if not self.height_m > 0:
            msg = f"room height must be positive, found {self.height_m} m"
            raise SimulationError(msg)

    @property
    def lower_m(self) -> F64:
        """Lower corner (3,) of the box in map."""
        return np.array([self.x_min_m, self.y_min_m, 0.0])

    @property
    def upper_m(self) -> F64:
        """Upper corner (3,) of the box in map."""
        return np.array([self.x_max_m, self.y_max_m, self.height_m])

    def contains(self, p_map: npt.ArrayLike, *, tol_m: float = 1e-6) -> bool:
        """Whether the point ``p_map`` (3,) is inside the box (or on its surface)."""
        p = np.asarray(p_map, dtype=np.float64)
        return bool(np.all(p >= self.lower_m - tol_m) and np.all(p <= self.upper_m + tol_m))


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkSpec:
    """One printed QR label with its truth.

    ``T_map_landmark`` (4, 4) is the landmark frame (origin at the symbol centre, z out of the
    face) in map; ``size_m`` the symbol edge without quiet zone; ``payload`` the encoded text,
    which the reader turns into ``landmark_id``. ``quiet_zone_modules`` of white surround the
    symbol, and the label paper extends ``margin_modules`` beyond that. ``payload_offset_m``
    (3,) is how far the printed position is off the true one (a moved or misprinted label,
    see :func:`shift_payload`); zero for a correct label.
    """

    landmark_id: str
    T_map_landmark: F64
    size_m: float
    mount: Mount
    yaw_rad: float
    payload: str
    payload_format: PayloadFormat
    quiet_zone_modules: int = 4
    margin_modules: float = 1.0
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.T_map_landmark.shape != (4, 4):
            msg = f"T_map_landmark must be (4, 4), found {self.T_map_landmark.shape}"
            raise SimulationError(msg)
        low, high = SIZE_RANGE_M
        if not low - 1e-9 <= self.size_m <= high + 1e-9:
            msg = (
                f"landmark {self.landmark_id!r} has size {self.size_m} m; the simulator prints"
                f" {low} m to {high} m"
            )
            raise SimulationError(msg)

    @property
    def position_m(self) -> F64:
        """Symbol centre (3,) in map."""
        return np.asarray(self.T_map_landmark[:3, 3], dtype=np.float64).copy()


def landmark_rotation(mount: Mount, yaw_rad: float) -> F64:
    """Rotation (3, 3) of the landmark frame in map (:func:`qrgraph.geometry.landmark_rotation`)."""
    try:
        return geometry.landmark_rotation(mount, yaw_rad)
    except ValueError as err:
        raise SimulationError(str(err)) from err


def _round_number(value: float, decimals: int) -> float | int:
    rounded = round(value, decimals)
    if decimals == 0:
        return int(rounded)
    return 0.0 if rounded == 0 else rounded


def _print_yaw_deg(yaw_rad: float) -> int:
    yaw_deg = round(math.degrees(yaw_rad)) % 360
    return yaw_deg - 360 if yaw_deg > 180 else yaw_deg


def format_payload(
    number: int,
    payload_format: PayloadFormat,
    *,
    mount: Mount,
    position_m: npt.ArrayLike,
    yaw_rad: float,
    size_m: float,
) -> tuple[str, str]:
    """``(landmark_id, payload)`` of a label, as the payload reader will read it.

    JSON prints metres with 2 decimals, size with 3 and yaw in whole degrees, and ``mount``
    for floor and ceiling codes; the paper's format prints whole centimetres and is for wall
    codes facing a multiple of 90 degrees. A text payload is ``LM-<number>``.
    """
    p = np.asarray(position_m, dtype=np.float64)
    if payload_format == "text":
        landmark_id = f"LM-{number}"
        return landmark_id, landmark_id
    if payload_format == "paper":
        part = round(math.degrees(yaw_rad) / 90.0) % 4 + 1
        if (
            mount != "wall"
            or abs(math.remainder(yaw_rad - (part - 1) * math.pi / 2, 2 * math.pi)) > 1e-6
        ):
            msg = (
                f"the paper's payload format holds wall codes facing a multiple of 90 degrees;"
                f" landmark {number} is a {mount} code with yaw {math.degrees(yaw_rad):.3f} deg"
            )
            raise SimulationError(msg)
        x_cm, y_cm = round(100 * p[0]), round(100 * p[1])
        size_cm = round(100 * size_m)
        payload = (
            f"{{id: {number}; position x: {x_cm}; position y: {y_cm}; part: {part};"
            f" size: {size_cm} cm}}"
        )
        return str(number), payload
    if payload_format not in ("json", "json_nosize"):
        msg = f"unknown payload format {payload_format!r}; expected one of {PAYLOAD_FORMATS}"
        raise SimulationError(msg)
    document: dict[str, object] = {
        "id": number,
        "x": _round_number(float(p[0]), 2),
        "y": _round_number(float(p[1]), 2),
        "z": _round_number(float(p[2]), 2),
        "yaw": _print_yaw_deg(yaw_rad),
    }
    if payload_format == "json":
        document["size"] = _round_number(size_m, 3)
    if mount != "wall":
        document["mount"] = mount
    return str(number), json.dumps(document, separators=(",", ":"))


def make_landmark(
    number: int,
    payload_format: PayloadFormat,
    *,
    mount: Mount,
    position_m: npt.ArrayLike,
    yaw_deg: float,
    size_m: float,
) -> LandmarkSpec:
    """A label numbered ``number`` at ``position_m`` (3,) in map, facing per ``mount``/yaw."""
    yaw_rad = math.radians(yaw_deg)
    p = np.asarray(position_m, dtype=np.float64)
    landmark_id, payload = format_payload(
        number, payload_format, mount=mount, position_m=p, yaw_rad=yaw_rad, size_m=size_m
    )
    return LandmarkSpec(
        landmark_id=landmark_id,
        T_map_landmark=make_T(landmark_rotation(mount, yaw_rad), p),
        size_m=size_m,
        mount=mount,
        yaw_rad=yaw_rad,
        payload=payload,
        payload_format=payload_format,
    )


def shift_payload(spec: LandmarkSpec, offset_m: npt.ArrayLike) -> LandmarkSpec:
    """``spec`` with its printed position off by ``offset_m`` (3,) in map: a moved label.

    The label stays where it is (its truth and its image do not change); only the payload
    text says it is at ``position_m + offset_m``. Text payloads carry no position and are
    refused.
    """
    offset = np.asarray(offset_m, dtype=np.float64).reshape(3)
    if spec.payload_format == "text":
        msg = f"landmark {spec.landmark_id!r} has a text payload, which holds no position to shift"
        raise SimulationError(msg)
    landmark_id, payload = format_payload(
        int(spec.landmark_id),
        spec.payload_format,
        mount=spec.mount,
        position_m=spec.position_m + offset,
        yaw_rad=spec.yaw_rad,
        size_m=spec.size_m,
    )
    return replace(
        spec,
        landmark_id=landmark_id,
        payload=payload,
        payload_offset_m=(float(offset[0]), float(offset[1]), float(offset[2])),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraSpec:
    """One camera of the rig: calibration, extrinsics ``T_base_cam`` (4, 4) and timing.

    Frames are taken at ``rate_hz``, offset by ``phase_s`` from the session start, each stamp
    jittered by a Gaussian of ``stamp_jitter_s`` (clipped at 3 sigma).
    """

    name: str
    calibration: CameraCalibration
    T_base_cam: F64
    rate_hz: float = 10.0
    phase_s: float = 0.0
    stamp_jitter_s: float = 0.001

    def __post_init__(self) -> None:
        if self.T_base_cam.shape != (4, 4):
            msg = (
                f"T_base_cam of camera {self.name!r} must be (4, 4), found {self.T_base_cam.shape}"
            )
            raise SimulationError(msg)
        if not self.rate_hz > 0:
            msg = f"camera {self.name!r} needs a positive rate, found {self.rate_hz} Hz"
            raise SimulationError(msg)

    @property
    def frame_id(self) -> str:
        """The camera optical frame's name in tf and in the image headers."""
        return self.calibration.frame_id

    @property
    def image_topic(self) -> str:
        """``/<name>/image_raw/compressed``."""
        return f"/{self.name}/image_raw/compressed"

    @property
    def info_topic(self) -> str:
        """``/<name>/camera_info``."""
        return f"/{self.name}/camera_info"

    @property
    def T_cam_base(self) -> F64:
        """Inverse of the extrinsics."""
        return invert_T(self.T_base_cam)


def camera_mount(position_m: npt.ArrayLike, *, yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> F64:
    """``T_base_cam`` (4, 4) of a camera at ``position_m`` in base_link.

    The camera looks along base +x, turned by ``yaw_deg`` (CCW about base z) and then
    pitched by ``pitch_deg`` (positive looks up).
    """
    R = rot_z(math.radians(yaw_deg)) @ rot_y(-math.radians(pitch_deg)) @ R_BASE_OPTICAL
    return make_T(R, position_m)


def make_calibration(
    frame_id: str,
    *,
    width_px: int,
    height_px: int,
    hfov_deg: float,
    distortion_model: str = "plumb_bob",
    D: npt.ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
    principal_offset_px: tuple[float, float] = (0.0, 0.0),
    aspect: float = 1.0,
) -> CameraCalibration:
    """A calibration with square-ish pixels and the given horizontal field of view.

    The focal length is that of an ideal pinhole (``W/2 / tan(hfov/2)``) or, for
    ``equidistant``, of an ideal equidistant lens (``W/2 / (hfov/2)``), before distortion.
    The principal point is the image centre plus ``principal_offset_px``.
    """
    half = math.radians(hfov_deg) / 2
    if not 0 < half < (math.pi / 2 if distortion_model != "equidistant" else math.pi * 0.49):
        msg = f"camera {frame_id!r}: horizontal field of view {hfov_deg} deg is out of range"
        raise SimulationError(msg)
    fx = (width_px / 2) / (half if distortion_model == "equidistant" else math.tan(half))
    cx = (width_px - 1) / 2 + principal_offset_px[0]
    cy = (height_px - 1) / 2 + principal_offset_px[1]
    K = np.array([[fx, 0.0, cx], [0.0, fx * aspect, cy], [0.0, 0.0, 1.0]])
    return CameraCalibration(
        frame_id=frame_id,
        width_px=int(width_px),
        height_px=int(height_px),
        K=K,
        distortion_model=distortion_model,
        D=np.asarray(D, dtype=np.float64),
    )
