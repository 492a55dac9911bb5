"""The renderer's pixel geometry, proved without the corner truth, and its decodability."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.detection.decoders import decode_zbar
from qrgraph.errors import SimulationError
from qrgraph.geometry import invert_T, landmark_corners, make_T, project_points, rot_x, rot_y, rot_z
from qrgraph.sim.render import (
    INK_REFLECTANCE,
    PAPER_REFLECTANCE,
    ROUND_TRIP_TOL_PX,
    Photometry,
    PlacedLabel,
    build_camera_rays,
    checkerboard_texture,
    finish_image,
    fov_limit,
    label_view,
    make_room_appearance,
    qr_label_texture,
    qr_modules,
    render_background,
    render_labels,
    undistort_pixels,
)
from qrgraph.sim.scene import R_BASE_OPTICAL, Room, make_calibration, make_landmark

LENSES = {
    "plumb_bob": {"hfov_deg": 70.0, "D": (-0.25, 0.08, 0.001, -0.0007, -0.01)},
    "rational_polynomial": {
        "hfov_deg": 75.0,
        "D": (0.52, -0.03, 0.0004, -0.0006, 0.001, 0.72, 0.015, 0.002),
    },
    "equidistant": {"hfov_deg": 110.0, "D": (0.03, -0.01, 0.002, -0.0005)},
}

# Facing the camera: landmark x -> camera x, landmark y -> camera up, landmark z -> camera.
FACING = np.diag([1.0, -1.0, -1.0])


def _calibration(model: str, width: int = 320, height: int = 240):
    lens = LENSES[model]
    return make_calibration(
        "cam",
        width_px=width,
        height_px=height,
        hfov_deg=lens["hfov_deg"],
        distortion_model=model,
        D=lens["D"],
        principal_offset_px=(3.1, -2.4),
    )


@pytest.fixture(scope="module")
def rays_by_model():
    return {model: build_camera_rays(_calibration(model), supersampling=3) for model in LENSES}


def _pose(angles, t) -> np.ndarray:
    ax, ay, az = angles
    return make_T(rot_x(ax) @ rot_y(ay) @ rot_z(az) @ FACING, t)


@pytest.mark.slow
@pytest.mark.parametrize("model", list(LENSES))
def test_rays_round_trip_through_geometry(rays_by_model, model):
    rays = rays_by_model[model]
    cal = rays.calibration
    assert rays.valid_fraction == 1.0
    S = rays.supersampling
    rng = np.random.default_rng(3)
    a = rng.integers(0, cal.height_px * S, 500)
    b = rng.integers(0, cal.width_px * S, 500)
    xy = rays.rays_super[a, b].astype(np.float64)
    uv = project_points(np.column_stack([xy, np.ones(len(xy))]), cal.K, cal.distortion_model, cal.D)
    want = np.column_stack([(b + 0.5) / S - 0.5, (a + 0.5) / S - 0.5])
    # float32 storage of the rays costs a little of the 1e-3 px round trip
    assert np.abs(uv - want).max() < ROUND_TRIP_TOL_PX + 1e-3


def test_rays_beyond_the_lens_fold_are_masked():
    # r_d = r (1 - 0.5 r^2) peaks at r = sqrt(2/3): the model folds back beyond it
    cal = make_calibration(
        "wide", width_px=160, height_px=120, hfov_deg=100.0, D=(-0.5, 0.0, 0.0, 0.0, 0.0)
    )
    limit = fov_limit(cal)
    assert limit == pytest.approx(math.sqrt(2 / 3), abs=1e-3)
    rays = build_camera_rays(cal, supersampling=1)
    assert 0.2 < rays.valid_fraction < 0.95
    uv = np.array([[cal.cx, cal.cy], [0.0, 0.0]])
    _, ok = undistort_pixels(cal, uv)
    assert ok.tolist() == [True, False]
    assert not rays.valid[0, 0]
    assert rays.valid[round(cal.cy), round(cal.cx)]
    assert np.hypot(*rays.rays_super[rays.valid_super].T).max() < limit


def test_supersampling_is_validated():
    with pytest.raises(SimulationError, match="supersampling must be 1 to 6, found 0"):
        build_camera_rays(_calibration("plumb_bob", 32, 24), supersampling=0)


CHECKER_POSES = [
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.6)),
    ((0.3, 0.2, 0.4), (0.1, -0.05, 0.7)),
    ((-0.5, 0.4, -0.2), (-0.15, 0.1, 0.8)),
    ((0.2, -0.6, 0.9), (0.2, 0.12, 0.9)),
    ((0.1, 0.1, -0.7), (0.013, 0.027, 0.55)),
]


@pytest.mark.slow
@pytest.mark.parametrize("model", list(LENSES))
@pytest.mark.parametrize(("angles", "t"), CHECKER_POSES)
def test_checkerboard_centre_lands_on_projected_origin(rays_by_model, model, angles, t):
    """The renderer's geometry, independent of the corner truth: the X-junction of a 2x2
    checkerboard filling the symbol square is found by cornerSubPix at the projection of the
    landmark origin (cornerSubPix alone is biased by ~0.05 px on ideal box-filtered corners)."""
    rays = rays_by_model[model]
    cal = rays.calibration
    T_cam_landmark = _pose(angles, t)
    radiance = np.full((cal.height_px, cal.width_px), 0.45, dtype=np.float32)
    drawn = render_labels(
        rays,
        radiance,
        [PlacedLabel(T_cam_landmark=T_cam_landmark, texture=checkerboard_texture(0.2))],
    )
    assert drawn == [True]
    image = finish_image(rays, radiance, Photometry(vignetting=0.0, offset=0.0), None)
    centre = project_points(T_cam_landmark[:3, 3], cal.K, cal.distortion_model, cal.D)[0]
    guess = np.array([[centre + np.array([0.8, -0.7])]], dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    found = cv2.cornerSubPix(image.astype(np.float32), guess, (5, 5), (-1, -1), criteria)
    assert np.hypot(*(found[0, 0] - centre)) < 0.1


@pytest.mark.parametrize("supersampling", [1, 3])
def test_frontal_checkerboard_is_the_exact_box_filter(supersampling):
    """Seen frontally through an ideal pinhole, each pixel is the exact area average of the
    checkerboard over the pixel's square (pixel (0, 0) centred on (0, 0))."""
    cal = make_calibration("ideal", width_px=96, height_px=72, hfov_deg=60.0, D=(0.0,) * 5)
    rays = build_camera_rays(cal, supersampling=supersampling)
    depth, offset = 0.5, (0.0123, -0.0071)
    radiance = np.zeros((72, 96), dtype=np.float32)
    T_cam_landmark = make_T(FACING, (*offset, depth))
    render_labels(
        rays,
        radiance,
        [PlacedLabel(T_cam_landmark=T_cam_landmark, texture=checkerboard_texture(0.2))],
    )
    u0 = cal.cx + cal.fx * offset[0] / depth
    v0 = cal.cy + cal.fy * offset[1] / depth
    cols, rows = np.arange(96.0), np.arange(72.0)
    left = np.clip(u0 - (cols - 0.5), 0.0, 1.0)[None, :]  # fraction of the pixel left of u0
    above = np.clip(v0 - (rows - 0.5), 0.0, 1.0)[:, None]
    dark = left * above + (1 - left) * (1 - above)  # TL and BR squares are dark
    ideal = PAPER_REFLECTANCE - (PAPER_REFLECTANCE - INK_REFLECTANCE) * dark
    half_px = cal.fx * 0.1 / depth - 2  # stay inside the symbol square
    window = (np.abs(cols - u0)[None, :] < half_px) & (np.abs(rows - v0)[:, None] < half_px)
    assert np.abs(radiance - ideal)[window].max() < 1e-4


@pytest.mark.slow
def test_supersampled_labels_converge():
    """S = 3 is within a few grey levels of an S = 6 reference on an oblique, rotated view."""
    cal = _calibration("plumb_bob", 160, 120)
    texture = qr_label_texture("LM-12", 0.2)
    label = PlacedLabel(T_cam_landmark=_pose((0.2, 0.9, 0.5), (0.02, 0.01, 0.55)), texture=texture)
    images = {}
    for S in (1, 3, 6):
        radiance = np.full((cal.height_px, cal.width_px), 0.4, dtype=np.float32)
        render_labels(build_camera_rays(cal, supersampling=S), radiance, [label])
        images[S] = radiance * 255
    painted = np.abs(images[6] - 0.4 * 255) > 1e-3
    rms = {S: float(np.sqrt(np.mean((images[S] - images[6])[painted] ** 2))) for S in (1, 3)}
    assert rms[3] < 4.0
    assert rms[3] < rms[1] / 3


def test_qr_texture_orientation_follows_the_landmark_frame():
    """Row 0 of the texture is the landmark +y edge and column 0 its -x edge, so the finder
    patterns sit at the TL, TR and BL corners; BR has none."""
    modules = qr_modules('{"id":7,"x":4.0,"y":2.0,"z":0.8,"yaw":90,"size":0.14}')
    n = modules.shape[0]
    finder = np.ones((7, 7), dtype=bool)
    finder[1:6, 1:6] = False
    finder[2:5, 2:5] = True
    assert (modules[:7, :7] == finder).all()
    assert (modules[:7, n - 7 :] == finder).all()
    assert (modules[n - 7 :, :7] == finder).all()
    assert not (modules[n - 7 :, n - 7 :] == finder).all()
    texture = qr_label_texture('{"id":7,"x":4.0,"y":2.0,"z":0.8,"yaw":90,"size":0.14}', 0.14)
    level0 = texture.levels[0][..., 0]
    k = level0.shape[0] // (n + 10)
    start = (4 + 1) * k  # quiet zone and label margin
    symbol = level0[start : start + n * k : k, start : start + n * k : k]
    assert ((symbol < 0.5) == modules).all()
    assert texture.half_width_m == pytest.approx(0.14 / n * (n + 10) / 2)


def _render_close_frontal(
    payload: str, size_m: float, seed: int, model: str = "plumb_bob", roll_rad: float = 0.0
):
    cal = _calibration(model, 480, 360)
    rays = build_camera_rays(cal, supersampling=3)
    room = Room(x_min_m=0.0, x_max_m=4.0, y_min_m=0.0, y_max_m=3.0, height_m=2.5)
    landmark = make_landmark(
        7, "json", mount="wall", position_m=(4.0, 1.5, 0.8), yaw_deg=180.0, size_m=size_m
    )
    # camera 0.8 m in front of the code, looking at it along map +x, turned a little
    T_map_cam = make_T(rot_z(0.05) @ R_BASE_OPTICAL @ rot_z(roll_rad), (3.2, 1.52, 0.78))
    T_cam_landmark = invert_T(T_map_cam) @ landmark.T_map_landmark
    radiance = render_background(
        rays, make_room_appearance(room, np.random.default_rng(seed)), T_map_cam
    )
    texture = qr_label_texture(payload, size_m)
    render_labels(
        rays, radiance, [PlacedLabel(T_cam_landmark=T_cam_landmark, texture=texture, gain=0.95)]
    )
    photometry = Photometry(
        gain=0.95, defocus_sigma_px=0.5, read_noise_dn=1.5, shot_noise_dn=0.04, vignetting=0.2
    )
    image = finish_image(rays, radiance, photometry, np.random.default_rng(seed))
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    decoded = cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE)
    view = label_view(cal, T_cam_landmark, size_m, texture.modules, r_limit=rays.fov_limit)
    return decoded, view


PAYLOADS = [
    '{"id":7,"x":4.0,"y":1.5,"z":0.8,"yaw":180,"size":0.16}',
    '{"id":7,"x":4.0,"y":1.5,"z":0.8,"yaw":180}',
    "LM-12",
    "{id: 1; position x: 400; position y: 150; part: 3; size: 16 cm}",
]


@pytest.mark.slow
@pytest.mark.parametrize("payload", PAYLOADS)
def test_close_frontal_code_decodes_with_zbar(payload):
    image, view = _render_close_frontal(payload, 0.16, seed=5)
    assert view is not None
    assert view.in_image.all()
    assert view.view_angle_deg < 10
    codes = decode_zbar(image)
    assert [c.payload.decode() for c in codes] == [payload]
    polygon = codes[0].polygon_px
    assert polygon.shape == (4, 2)
    # each truth corner has a ZBar polygon corner within 1.5 px (ZBar's order is its own)
    distances = np.hypot(*(polygon[None, :, :] - view.corners_px[:, None, :]).transpose(2, 0, 1))
    assert distances.min(axis=1).max() < 1.5


@pytest.mark.slow
@pytest.mark.parametrize("roll_deg", [0, 90, 180, 270])
def test_rendered_corners_keep_their_order_under_roll(roll_deg):
    """OpenCV's detector returns TL, TR, BR, BL; the rendered code must agree in order, so
    the texture is neither mirrored nor turned against the landmark frame."""
    image, view = _render_close_frontal(PAYLOADS[2], 0.16, seed=7, roll_rad=math.radians(roll_deg))
    assert view is not None
    ok, points = cv2.QRCodeDetector().detect(image)
    assert ok
    assert np.abs(points.reshape(4, 2) - view.corners_px).max() < 2.0


def test_fisheye_close_code_decodes():
    image, view = _render_close_frontal(PAYLOADS[0], 0.2, seed=6, model="equidistant")
    assert view is not None
    assert [c.payload.decode() for c in decode_zbar(image)] == [PAYLOADS[0]]


@settings(max_examples=60, deadline=None)
@given(
    angles=st.tuples(*(st.floats(-0.9, 0.9) for _ in range(3))),
    offset=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.2, 0.2)),
    depth=st.floats(0.4, 3.0),
    model=st.sampled_from(list(LENSES)),
)
def test_opencv_corner_truth_matches_geometry(angles, offset, depth, model):
    cal = _calibration(model, 64, 48)
    T_cam_landmark = _pose(angles, (offset[0], offset[1], depth))
    view = label_view(cal, T_cam_landmark, 0.15, 21, r_limit=fov_limit(cal))
    if view is None:
        return
    p_cam = landmark_corners(0.15) @ T_cam_landmark[:3, :3].T + T_cam_landmark[:3, 3]
    ours = project_points(p_cam, cal.K, cal.distortion_model, cal.D)
    assert np.abs(ours - view.corners_px).max() < 1e-6
    # seen from the front, TL -> TR -> BR -> BL runs clockwise on the screen (v down)
    c = view.corners_px
    area2 = sum(c[i, 0] * c[(i + 1) % 4, 1] - c[(i + 1) % 4, 0] * c[i, 1] for i in range(4))
    assert area2 > 0


def test_label_view_rejects_back_side_and_behind():
    cal = _calibration("plumb_bob", 64, 48)
    assert label_view(cal, make_T(np.eye(3), (0, 0, 1.0)), 0.15, 21, r_limit=2.0) is None
    assert label_view(cal, make_T(FACING, (0, 0, -1.0)), 0.15, 21, r_limit=2.0) is None


@pytest.mark.slow
def test_label_straddling_the_camera_plane_renders_only_in_front(rays_by_model):
    """A label reaching behind the camera takes the coarse bounding-box path."""
    rays = rays_by_model["plumb_bob"]
    cal = rays.calibration
    # a large floor label 0.25 m below the camera, face up, reaching from 0.1 m behind the
    # camera to 0.8 m ahead; its up edge points forward
    R_cam_landmark = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    T_cam_landmark = make_T(R_cam_landmark, (0.0, 0.25, 0.35))
    texture = checkerboard_texture(0.6)
    assert texture.half_height_m == pytest.approx(0.45)
    radiance = np.full((cal.height_px, cal.width_px), 0.45, dtype=np.float32)
    drawn = render_labels(
        rays, radiance, [PlacedLabel(T_cam_landmark=T_cam_landmark, texture=texture)]
    )
    assert drawn == [True]
    changed = np.abs(radiance - 0.45) > 1e-6
    assert changed[-1].any()  # reaches the bottom of the image
    assert not changed[0].any()  # but not the top: nothing above the horizon
