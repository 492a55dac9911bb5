"""Rendered frames with known corner truth for the detection tests (small, seeded)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import cv2
import numpy as np
import pytest

from qrgraph.geometry import make_T, rot_x, rot_y, rot_z
from qrgraph.sim.render import (
    CameraRays,
    LabelView,
    Photometry,
    PlacedLabel,
    build_camera_rays,
    finish_image,
    label_view,
    qr_label_texture,
    render_labels,
)
from qrgraph.sim.scene import make_calibration
from qrgraph.types import CameraCalibration

# Facing the camera: landmark x -> camera x, landmark y -> camera up, landmark z -> camera.
FACING = np.diag([1.0, -1.0, -1.0])
LENS_D = (-0.2, 0.07, 0.001, -0.0007, -0.01)


class Code(NamedTuple):
    payload: str
    size_m: float
    T_cam_landmark: np.ndarray


class Frame(NamedTuple):
    image: np.ndarray
    views: list[LabelView]
    calibration: CameraCalibration


def code_pose(
    *, roll_deg: float = 0.0, yaw_deg: float = 0.0, pitch_deg: float = 0.0, t=(0.0, 0.0, 0.6)
) -> np.ndarray:
    """T_cam_landmark of a code facing the camera, turned about its normal by ``roll_deg``
    and tilted by ``yaw_deg`` / ``pitch_deg``."""
    R = rot_y(math.radians(yaw_deg)) @ rot_x(math.radians(pitch_deg)) @ FACING
    return make_T(R @ rot_z(math.radians(roll_deg)), t)


_RAYS: dict[tuple[int, int], CameraRays] = {}


def render_rays(width: int, height: int) -> CameraRays:
    """The test camera's rays at ``width`` x ``height`` (built once per size)."""
    if (width, height) not in _RAYS:
        cal = make_calibration(
            "cam",
            width_px=width,
            height_px=height,
            hfov_deg=70.0,
            D=LENS_D,
            principal_offset_px=(2.1, -1.4),
        )
        _RAYS[(width, height)] = build_camera_rays(cal, supersampling=2)
    return _RAYS[(width, height)]


def render_frame(
    codes: Sequence[Code], *, seed: int, width: int = 320, height: int = 240, jpeg: int = 85
) -> Frame:
    """A JPEG-compressed grey frame of ``codes`` with the renderer's corner truth."""
    rays = render_rays(width, height)
    cal = rays.calibration
    rng = np.random.default_rng(seed)
    radiance = (0.4 + 0.08 * rng.standard_normal((height, width))).astype(np.float32)
    radiance = np.asarray(cv2.GaussianBlur(radiance, (0, 0), 4), dtype=np.float32)
    placed, views = [], []
    for code in codes:
        texture = qr_label_texture(code.payload, code.size_m)
        placed.append(PlacedLabel(T_cam_landmark=code.T_cam_landmark, texture=texture, gain=0.95))
        view = label_view(
            cal, code.T_cam_landmark, code.size_m, texture.modules, r_limit=rays.fov_limit
        )
        assert view is not None
        views.append(view)
    render_labels(rays, radiance, placed)
    photometry = Photometry(
        gain=0.95, defocus_sigma_px=0.5, read_noise_dn=1.2, shot_noise_dn=0.04, vignetting=0.2
    )
    image = finish_image(rays, radiance, photometry, rng)
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
    assert ok
    return Frame(cv2.imdecode(buffer, cv2.IMREAD_GRAYSCALE), views, cal)


@pytest.fixture
def render() -> Callable[..., Frame]:
    return render_frame
