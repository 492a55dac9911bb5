"""Ray-cast rendering of printed labels and a box room through a calibrated, distorted lens.

How a frame is made:

1. Once per camera (:func:`build_camera_rays`), every pixel of a supersampled grid is
   undistorted to its normalised ray ``(x/z, y/z)`` with OpenCV (``cv2.undistortPoints`` with
   tight criteria, or ``cv2.fisheye.undistortPoints``). Each ray is checked by projecting it
   again with :func:`qrgraph.geometry.project_points`; a pixel whose round trip misses by more
   than :data:`ROUND_TRIP_TOL_PX`, or whose ray lies outside the lens model's valid field of
   view (where the distortion polynomial folds back), is masked and stays black.
2. The background (:func:`render_background`): each pixel's ray, turned into the map frame,
   is intersected with the room box and shaded with procedural wall, floor and ceiling
   textures (low frequency, rendered at half resolution).
3. Each visible label (:func:`render_labels`), far to near: its super-pixels' rays go
   through the inverse of the plane homography ``[r1 r2 t]`` of ``T_cam_landmark`` to
   landmark-plane coordinates, which sample the label texture (QR modules, quiet zone, label
   paper and its printed border) with ``cv2.remap``. Super-pixel ``(a, b)`` of factor ``S``
   has its centre at ``((b + 0.5) / S - 0.5, (a + 0.5) / S - 0.5)`` in pixels (pixel (0, 0)
   is the centre of the top-left pixel), so averaging each ``S x S`` block gives the exact
   box-filtered pixel. Each super-pixel itself samples the texture with an exact box filter
   of its own footprint (the texel weights of a separable box, applied to the four
   neighbour texels fetched with ``cv2.remap``), at the finest mip level where that
   footprint is at most one texel. So edges are neither quantised to 1/S px nor biased;
   S = 3 was chosen by measurement (see ``tests/sim/test_render.py``).
4. Photometry (:func:`finish_image`): gain and offset, vignetting, defocus and motion blur,
   shot and read noise, 8-bit quantisation. JPEG encoding happens in the writer.

Nothing hands corners to a detector: they reach it only through these pixels. The corner
truth (:func:`label_view`) is computed separately with ``cv2.projectPoints`` /
``cv2.fisheye.projectPoints``, a different code path from :mod:`qrgraph.geometry`.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt
import segno

from qrgraph.errors import SimulationError
from qrgraph.geometry import landmark_corners, project_points

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.sim.scene import Room
    from qrgraph.types import CameraCalibration

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

ROUND_TRIP_TOL_PX: Final = 1e-3
"""Largest accepted pixel error of undistort-then-project for a precomputed ray."""

MAX_EQUIDISTANT_THETA_RAD: Final = math.radians(89.0)
"""Rays further than this from the optical axis are not rendered by equidistant lenses."""

PAPER_REFLECTANCE: Final = 0.88
INK_REFLECTANCE: Final = 0.06
BORDER_REFLECTANCE: Final = 0.55

_UNDISTORT_CRITERIA: Final = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-7)
_FISHEYE_CRITERIA: Final = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
_CHUNK_POINTS: Final = 1 << 18
_OUTLINE_SAMPLES: Final = 32
_BBOX_PAD_PX: Final = 2


# --------------------------------------------------------------------------------------------
# Lens: rays of every pixel


def fov_limit(calibration: CameraCalibration) -> float:
    """Largest normalised radius ``sqrt((x/z)^2 + (y/z)^2)`` where the lens model is valid.

    Beyond it the radial distortion stops increasing with the ray angle (the model folds
    back), so a pixel there has no unique ray. Tangential terms are left to the round-trip
    check of :func:`undistort_pixels`.
    """
    D = np.asarray(calibration.D, dtype=np.float64)
    if calibration.distortion_model == "equidistant":
        k = np.zeros(4)
        k[: min(4, D.size)] = D[:4]
        theta = np.linspace(0.0, MAX_EQUIDISTANT_THETA_RAD, 20001)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        bad = np.flatnonzero(np.diff(theta_d) <= 0)
        theta_max = theta[bad[0]] if bad.size else MAX_EQUIDISTANT_THETA_RAD
        return float(np.tan(theta_max))
    k = np.zeros(8)
    k[: min(8, D.size)] = D[:8]
    k1, k2, _, _, k3, k4, k5, k6 = k
    r = np.linspace(0.0, 20.0, 200001)
    r2 = r * r
    numerator = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    denominator = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radius_d = r * numerator / np.where(denominator > 0, denominator, np.nan)
    ok = np.isfinite(radius_d)
    ok[1:] &= np.diff(np.where(ok, radius_d, 0.0)) > 0
    bad = np.flatnonzero(~ok[1:])
    return float(r[bad[0]] if bad.size else r[-1])


def undistort_pixels(
    calibration: CameraCalibration, uv_px: npt.ArrayLike, *, r_limit: float | None = None
) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Normalised rays (N, 2) ``(x/z, y/z)`` of pixels ``uv_px`` (N, 2), and which are valid.

    A ray is valid when projecting it back with :func:`qrgraph.geometry.project_points` lands
    within :data:`ROUND_TRIP_TOL_PX` of its pixel and it lies inside :func:`fov_limit`.
    """
    uv = np.ascontiguousarray(np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2))
    K = np.asarray(calibration.K, dtype=np.float64)
    D = np.asarray(calibration.D, dtype=np.float64)
    if calibration.distortion_model == "equidistant":
        xy = cv2.fisheye.undistortPoints(uv, K, D[:4], criteria=_FISHEYE_CRITERIA)
    else:
        xy = cv2.undistortPoints(uv, K, D, criteria=_UNDISTORT_CRITERIA)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    limit = fov_limit(calibration) if r_limit is None else r_limit
    finite = np.isfinite(xy).all(axis=1)
    xy[~finite] = 0.0
    valid = finite & (np.hypot(xy[:, 0], xy[:, 1]) < limit)
    back = project_points(
        np.column_stack([xy, np.ones(len(xy))]), K, calibration.distortion_model, D
    )
    error = np.hypot(*(back - uv.reshape(-1, 2)).T)
    valid &= np.isfinite(error) & (error <= ROUND_TRIP_TOL_PX)
    return xy, valid


def _pixel_grid(width: int, height: int, step: float, offset: float) -> tuple[F64, F64]:
    cols = np.arange(width, dtype=np.float64) * step + offset
    rows = np.arange(height, dtype=np.float64) * step + offset
    return cols, rows


def _ray_map(
    calibration: CameraCalibration, cols: F64, rows: F64
) -> tuple[F32, npt.NDArray[np.bool_]]:
    """Rays (len(rows), len(cols), 2) float32 of a pixel grid, in parallel chunks of rows."""
    limit = fov_limit(calibration)
    rays = np.zeros((rows.size, cols.size, 2), dtype=np.float32)
    valid = np.zeros((rows.size, cols.size), dtype=bool)
    rows_per_chunk = max(1, _CHUNK_POINTS // max(cols.size, 1))

    def work(start: int) -> None:
        stop = min(start + rows_per_chunk, rows.size)
        uu, vv = np.meshgrid(cols, rows[start:stop])
        xy, ok = undistort_pixels(
            calibration, np.column_stack([uu.ravel(), vv.ravel()]), r_limit=limit
        )
        rays[start:stop] = xy.reshape(stop - start, cols.size, 2)
        valid[start:stop] = ok.reshape(stop - start, cols.size)

    starts = range(0, rows.size, rows_per_chunk)
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
        list(pool.map(work, starts))
    return rays, valid


@dataclass(frozen=True, slots=True, kw_only=True)
class CameraRays:
    """Precomputed rays of one camera.

    ``rays_super`` (H*S, W*S, 2) float32 are normalised rays at super-pixel centres,
    ``valid_super`` (H*S, W*S) their validity; ``valid`` (H, W) marks pixels whose every
    super-pixel is valid. ``rays_background`` (ceil(H/2), ceil(W/2), 2) are rays at the
    centres of 2x2 pixel blocks, for the low-frequency background. ``radius2`` (H, W) is the
    squared distance from the principal point over the squared half diagonal (vignetting).
    """

    calibration: CameraCalibration
    supersampling: int
    fov_limit: float
    rays_super: F32
    valid_super: npt.NDArray[np.bool_]
    valid: npt.NDArray[np.bool_]
    rays_background: F32
    valid_background: npt.NDArray[np.bool_]
    radius2: F32

    @property
    def width_px(self) -> int:
        """Image width."""
        return self.calibration.width_px

    @property
    def height_px(self) -> int:
        """Image height."""
        return self.calibration.height_px

    @property
    def valid_fraction(self) -> float:
        """Fraction of pixels with a valid ray."""
        return float(self.valid.mean())


def build_camera_rays(calibration: CameraCalibration, *, supersampling: int = 3) -> CameraRays:
    """Precompute the rays of every (super-)pixel of ``calibration`` (see module docstring)."""
    S = int(supersampling)
    if not 1 <= S <= 6:
        msg = f"supersampling must be 1 to 6, found {supersampling}"
        raise SimulationError(msg)
    W, H = calibration.width_px, calibration.height_px
    cols, rows = _pixel_grid(W * S, H * S, 1.0 / S, 0.5 / S - 0.5)
    rays_super, valid_super = _ray_map(calibration, cols, rows)
    valid = np.asarray(valid_super.reshape(H, S, W, S).all(axis=(1, 3)), dtype=bool)
    bw, bh = (W + 1) // 2, (H + 1) // 2
    cols_b, rows_b = _pixel_grid(bw, bh, 2.0, 0.5)
    rays_background, valid_background = _ray_map(calibration, cols_b, rows_b)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    half_diag2 = (W / 2) ** 2 + (H / 2) ** 2
    radius2 = (((uu - calibration.cx) ** 2 + (vv - calibration.cy) ** 2) / half_diag2).astype(
        np.float32
    )
    return CameraRays(
        calibration=calibration,
        supersampling=S,
        fov_limit=fov_limit(calibration),
        rays_super=rays_super,
        valid_super=valid_super,
        valid=valid,
        rays_background=rays_background,
        valid_background=valid_background,
        radius2=radius2,
    )


# --------------------------------------------------------------------------------------------
# Label textures


@dataclass(frozen=True, slots=True, kw_only=True)
class LabelTexture:
    """A printed label in its landmark plane, centred on the landmark origin.

    ``levels[0]`` (h, w, 2) float32 holds premultiplied reflectance and coverage (alpha) per
    texel; row 0 is the label's top edge (landmark +y), column 0 its left edge (landmark -x).
    The label spans x in [-half_width_m, half_width_m] and y in [-half_height_m,
    half_height_m]. Further levels halve the resolution by area averaging (mip levels).
    ``size_m`` is the symbol edge and ``modules`` its module count.
    """

    levels: tuple[F32, ...]
    half_width_m: float
    half_height_m: float
    size_m: float
    modules: int

    def texel_m(self, level: int) -> tuple[float, float]:
        """Texel edges (x, y) in metres at ``level``."""
        h, w = self.levels[level].shape[:2]
        return 2 * self.half_width_m / w, 2 * self.half_height_m / h

    @property
    def module_m(self) -> float:
        """Module edge (m)."""
        return self.size_m / self.modules


def _pyramid(reflectance: F32) -> tuple[F32, ...]:
    base = np.stack([reflectance, np.ones_like(reflectance)], axis=2).astype(np.float32)
    levels = [base]
    while min(levels[-1].shape[:2]) >= 8:
        h, w = levels[-1].shape[:2]
        size = ((w + 1) // 2, (h + 1) // 2)
        levels.append(np.asarray(cv2.resize(levels[-1], size, interpolation=cv2.INTER_AREA)))
    return tuple(levels)


def qr_modules(payload: str) -> npt.NDArray[np.bool_]:
    """Dark modules (n, n) of the QR symbol of ``payload`` (segno, error level M).

    Row 0 is the top; the finder patterns are at the top-left, top-right and bottom-left.
    """
    qr = segno.make_qr(payload, error="m")
    return np.asarray(qr.matrix, dtype=np.uint8) > 0


def qr_label_texture(
    payload: str,
    size_m: float,
    *,
    quiet_zone_modules: int = 4,
    margin_modules: float = 1.0,
    texels_per_module: int = 4,
) -> LabelTexture:
    """The printed label of ``payload``.

    A symbol of edge ``size_m``, its white quiet zone, the label margin and a thin grey
    printed border at the label's edge.
    """
    modules = qr_modules(payload)
    return _framed_texture(
        modules.astype(np.float32),
        size_m,
        quiet_zone_units=quiet_zone_modules,
        margin_units=margin_modules,
        texels_per_unit=texels_per_module,
        modules=modules.shape[0],
    )


def checkerboard_texture(size_m: float, *, quiet_zone_fraction: float = 0.25) -> LabelTexture:
    """A 2x2 checkerboard filling the symbol square (TL and BR dark) on white paper.

    Its centre X-junction is the landmark origin; used to verify the renderer's geometry.
    """
    dark = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    return _framed_texture(
        dark,
        size_m,
        quiet_zone_units=quiet_zone_fraction * 2,
        margin_units=0.0,
        texels_per_unit=8,
        modules=2,
    )


def _framed_texture(
    dark_units: F32,
    size_m: float,
    *,
    quiet_zone_units: float,
    margin_units: float,
    texels_per_unit: int,
    modules: int,
) -> LabelTexture:
    n = dark_units.shape[0]
    k = int(texels_per_unit)
    pad = round((quiet_zone_units + margin_units) * k)
    symbol = np.repeat(np.repeat(dark_units, k, axis=0), k, axis=1)
    total = n * k + 2 * pad
    reflectance = np.full((total, total), PAPER_REFLECTANCE, dtype=np.float32)
    if margin_units > 0:
        border = max(1, round(0.25 * k))
        reflectance[:border, :] = BORDER_REFLECTANCE
        reflectance[-border:, :] = BORDER_REFLECTANCE
        reflectance[:, :border] = BORDER_REFLECTANCE
        reflectance[:, -border:] = BORDER_REFLECTANCE
    inner = reflectance[pad : pad + n * k, pad : pad + n * k]
    inner[symbol > 0.5] = INK_REFLECTANCE
    half_m = 0.5 * total * size_m / (n * k)
    return LabelTexture(
        levels=_pyramid(reflectance),
        half_width_m=half_m,
        half_height_m=half_m,
        size_m=size_m,
        modules=modules,
    )


# --------------------------------------------------------------------------------------------
# Visibility and corner truth


class LabelView(NamedTuple):
    """Where a symbol is in one image, from the true pose (OpenCV's projection).

    ``corners_px`` (4, 2) TL, TR, BR, BL; ``in_image`` (4,) whether each lies inside the image
    and the lens' valid field of view; ``px_per_module`` the shortest projected symbol edge
    over the module count; ``view_angle_deg`` the angle between the code's normal and the
    direction to the camera; ``distance_m`` from the camera to the symbol centre.
    """

    corners_px: F64
    in_image: npt.NDArray[np.bool_]
    px_per_module: float
    view_angle_deg: float
    distance_m: float


def label_view(
    calibration: CameraCalibration,
    T_cam_landmark: npt.ArrayLike,
    size_m: float,
    modules: int,
    *,
    r_limit: float,
) -> LabelView | None:
    """The corner truth of a symbol seen from ``T_cam_landmark``.

    None if the camera is behind the code or a corner is behind the camera (then no detector
    can see the whole code).
    """
    T = np.asarray(T_cam_landmark, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    distance = float(np.linalg.norm(t))
    cos_view = float(R[:, 2] @ (-t)) / max(distance, 1e-12)
    if cos_view <= 1e-6:
        return None
    corners_landmark = landmark_corners(size_m)
    p_cam = corners_landmark @ R.T + t
    if np.any(p_cam[:, 2] <= 1e-3):
        return None
    rvec, _ = cv2.Rodrigues(R)
    obj = np.ascontiguousarray(corners_landmark.reshape(-1, 1, 3))
    tvec = np.ascontiguousarray(t.reshape(3, 1))
    K = np.asarray(calibration.K, dtype=np.float64)
    D = np.asarray(calibration.D, dtype=np.float64)
    if calibration.distortion_model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(obj, rvec, tvec, K, D[:4])
    else:
        uv, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    corners_px = np.asarray(uv, dtype=np.float64).reshape(4, 2)
    W, H = calibration.width_px, calibration.height_px
    radius = np.hypot(p_cam[:, 0] / p_cam[:, 2], p_cam[:, 1] / p_cam[:, 2])
    in_image = (
        (corners_px[:, 0] >= -0.5)
        & (corners_px[:, 0] <= W - 0.5)
        & (corners_px[:, 1] >= -0.5)
        & (corners_px[:, 1] <= H - 0.5)
        & (radius < r_limit)
    )
    edges = np.linalg.norm(corners_px - np.roll(corners_px, -1, axis=0), axis=1)
    return LabelView(
        corners_px=corners_px,
        in_image=in_image,
        px_per_module=float(edges.min() / modules),
        view_angle_deg=math.degrees(math.acos(min(1.0, cos_view))),
        distance_m=distance,
    )


# --------------------------------------------------------------------------------------------
# Rendering


@dataclass(frozen=True, slots=True, kw_only=True)
class PlacedLabel:
    """A label texture at ``T_cam_landmark`` (4, 4), and how it is lit.

    Its reflectance is multiplied by ``gain`` times the linear gradient
    ``1 + gradient_x * x / half_width + gradient_y * y / half_height`` across it.
    """

    T_cam_landmark: F64
    texture: LabelTexture
    gain: float = 1.0
    gradient_x: float = 0.0
    gradient_y: float = 0.0


def _label_bbox(
    rays: CameraRays, T_cam_landmark: F64, texture: LabelTexture
) -> tuple[int, int, int, int] | None:
    """Pixel rows/cols ``(r0, r1, c0, c1)`` (half-open) that may show the label, or None."""
    hw, hh = texture.half_width_m, texture.half_height_m
    s = np.linspace(-1.0, 1.0, _OUTLINE_SAMPLES)
    one = np.ones_like(s)
    outline = np.concatenate(
        [
            np.column_stack([s * hw, one * hh]),
            np.column_stack([s * hw, -one * hh]),
            np.column_stack([one * hw, s * hh]),
            np.column_stack([-one * hw, s * hh]),
        ]
    )
    R, t = T_cam_landmark[:3, :3], T_cam_landmark[:3, 3]
    p_cam = outline @ R[:, :2].T + t
    if np.all(p_cam[:, 2] <= 0):
        return None
    radius = np.hypot(p_cam[:, 0], p_cam[:, 1]) / np.maximum(p_cam[:, 2], 1e-12)
    if np.any(p_cam[:, 2] <= 1e-6) or np.any(radius >= rays.fov_limit):
        return _coarse_label_bbox(rays, T_cam_landmark, texture)
    W, H = rays.width_px, rays.height_px
    cal = rays.calibration
    uv = project_points(p_cam, cal.K, cal.distortion_model, cal.D)
    c0 = max(0, math.floor(uv[:, 0].min() - _BBOX_PAD_PX))
    c1 = min(W, math.ceil(uv[:, 0].max() + _BBOX_PAD_PX) + 1)
    r0 = max(0, math.floor(uv[:, 1].min() - _BBOX_PAD_PX))
    r1 = min(H, math.ceil(uv[:, 1].max() + _BBOX_PAD_PX) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def _coarse_label_bbox(
    rays: CameraRays, T_cam_landmark: F64, texture: LabelTexture
) -> tuple[int, int, int, int] | None:
    """Bounding box of a label from a hit test of the half-resolution rays.

    For labels partly behind the camera or beyond the lens' valid field of view, whose
    outline cannot be projected.
    """
    R, t = T_cam_landmark[:3, :3], T_cam_landmark[:3, 3]
    Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
    x = rays.rays_background[..., 0].astype(np.float64)
    y = rays.rays_background[..., 1].astype(np.float64)
    w = Hinv[2, 0] * x + Hinv[2, 1] * y + Hinv[2, 2]
    hit = rays.valid_background & (w > 1e-12)
    w_safe = np.where(hit, w, 1.0)
    X = (Hinv[0, 0] * x + Hinv[0, 1] * y + Hinv[0, 2]) / w_safe
    Y = (Hinv[1, 0] * x + Hinv[1, 1] * y + Hinv[1, 2]) / w_safe
    hit &= (np.abs(X) <= texture.half_width_m) & (np.abs(Y) <= texture.half_height_m)
    rows, cols = np.nonzero(hit)
    if rows.size == 0:
        return None
    pad = 3
    W, H = rays.width_px, rays.height_px
    r0, r1 = max(0, 2 * int(rows.min()) - pad), min(H, 2 * int(rows.max()) + 2 + pad)
    c0, c1 = max(0, 2 * int(cols.min()) - pad), min(W, 2 * int(cols.max()) + 2 + pad)
    return r0, r1, c0, c1


def _box_filter_weight(coord: F64, footprint: F64) -> tuple[F64, F64]:
    """Texel index ``i`` and the weight of texel ``i + 1`` of a box filter at ``coord``.

    The box is ``footprint`` texels (<= 1) wide and centred on ``coord`` (texel centres at
    integers, ``i = floor(coord)``); it covers a fraction
    ``clip((coord - i - 0.5) / footprint + 0.5, 0, 1)`` of texel ``i + 1`` and the rest of
    texel ``i``, exactly.
    """
    base = np.floor(coord)
    return base, np.clip((coord - base - 0.5) / footprint + 0.5, 0.0, 1.0)


def _box_filtered_lookup(image: F32, u: F64, v: F64, fu: F64, fv: F64) -> F32:
    """Separable box filter of ``image`` (h, w, c) at texel coordinates ``u``, ``v``.

    The four neighbour texels are fetched exactly with ``cv2.remap`` (nearest, integer
    coordinates; outside the image they are zero) and blended with float weights, which
    avoids the 1/32-texel weight quantisation of ``cv2.remap``'s bilinear mode.
    """
    iu, wu64 = _box_filter_weight(u, fu)
    iv, wv64 = _box_filter_weight(v, fv)
    iu32, iv32 = iu.astype(np.float32), iv.astype(np.float32)
    wu, wv = wu64.astype(np.float32), wv64.astype(np.float32)
    out = np.zeros((*u.shape, image.shape[2]), dtype=np.float32)
    for du, dv, weight in (
        (0, 0, (1 - wu) * (1 - wv)),
        (1, 0, wu * (1 - wv)),
        (0, 1, (1 - wu) * wv),
        (1, 1, wu * wv),
    ):
        texels = cv2.remap(
            image,
            iu32 + np.float32(du),
            iv32 + np.float32(dv),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0.0, 0.0, 0.0, 0.0),
        )
        out += weight[..., None] * texels
    return out


def _footprint(coord: F64, step: int) -> F64:
    """Extent ``|d/da| + |d/db|`` (texels) of each super-pixel of a texture coordinate map.

    Finite differences are taken on the centre super-pixel of every ``step`` x ``step`` block
    (the footprint varies slowly) and spread back over the block.
    """
    h, w = coord.shape
    coarse = coord[step // 2 :: step, step // 2 :: step]
    if min(coarse.shape) < 2:
        if min(coord.shape) < 2:
            return np.ones_like(coord)
        coarse, step = coord, 1
    grad_a, grad_b = np.gradient(coarse)
    extent = np.nan_to_num((np.abs(grad_a) + np.abs(grad_b)) / step, nan=1e6, posinf=1e6)
    return np.repeat(np.repeat(extent, step, axis=0), step, axis=1)[:h, :w]


def _sample_texture(
    texture: LabelTexture, X: F64, Y: F64, hit: npt.NDArray[np.bool_], step: int
) -> F32:
    """Box-filtered (premultiplied reflectance, alpha) (h, w, 2) of a label texture.

    ``X``, ``Y`` (h, w) are the landmark-plane points of a super-pixel grid; ``hit`` marks
    the super-pixels whose ray meets the plane; ``step`` is the supersampling factor.

    The footprint of a super-pixel is measured in texels from the grid's finite differences;
    each super-pixel uses the finest mip level where it spans at most one texel.
    """
    tx0, ty0 = texture.texel_m(0)
    u0 = (X + texture.half_width_m) / tx0 - 0.5
    v0 = (texture.half_height_m - Y) / ty0 - 0.5
    foot_u = _footprint(u0, step)
    foot_v = _footprint(v0, step)
    foot = np.maximum(np.maximum(foot_u, foot_v), 1e-9)
    top = len(texture.levels) - 1
    level = np.clip(np.ceil(np.log2(foot) - 1e-9), 0, top).astype(np.int64)
    present = level[hit]
    if present.size == 0:
        return np.zeros((*X.shape, 2), dtype=np.float32)
    first, last = int(present.min()), int(present.max())
    out = np.zeros((*X.shape, 2), dtype=np.float32) if last > first else None
    for lv in range(first, last + 1):
        chosen = hit & (level == lv)
        if out is not None and not chosen.any():
            continue
        tx, ty = texture.texel_m(lv)
        u = np.where(hit, u0 * (tx0 / tx) + 0.5 * (tx0 / tx - 1.0), -10.0)
        v = np.where(hit, v0 * (ty0 / ty) + 0.5 * (ty0 / ty - 1.0), -10.0)
        fu = np.clip(foot_u * (tx0 / tx), 1e-6, 1.0)
        fv = np.clip(foot_v * (ty0 / ty), 1e-6, 1.0)
        sample = _box_filtered_lookup(texture.levels[lv], u, v, fu, fv)
        if out is None:
            return sample
        out[chosen] = sample[chosen]
    return out if out is not None else np.zeros((*X.shape, 2), dtype=np.float32)


def render_labels(rays: CameraRays, radiance: F32, labels: Sequence[PlacedLabel]) -> list[bool]:
    """Paint ``labels`` into ``radiance`` (H, W) in place, far to near; which were drawn."""
    S = rays.supersampling
    order = sorted(
        range(len(labels)), key=lambda i: -float(np.linalg.norm(labels[i].T_cam_landmark[:3, 3]))
    )
    drawn = [False] * len(labels)
    for index in order:
        label = labels[index]
        T = np.asarray(label.T_cam_landmark, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        if float(R[:, 2] @ (-t)) <= 1e-9:
            continue  # camera behind or in the label's plane
        bbox = _label_bbox(rays, T, label.texture)
        if bbox is None:
            continue
        r0, r1, c0, c1 = bbox
        xy = rays.rays_super[r0 * S : r1 * S, c0 * S : c1 * S].astype(np.float64)
        ok = rays.valid_super[r0 * S : r1 * S, c0 * S : c1 * S]
        Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
        x, y = xy[..., 0], xy[..., 1]
        w = Hinv[2, 0] * x + Hinv[2, 1] * y + Hinv[2, 2]
        hit = ok & (w > 1e-12)
        w_safe = np.where(hit, w, 1.0)
        X = (Hinv[0, 0] * x + Hinv[0, 1] * y + Hinv[0, 2]) / w_safe
        Y = (Hinv[1, 0] * x + Hinv[1, 1] * y + Hinv[1, 2]) / w_safe
        tex = label.texture
        inside = (
            hit & (np.abs(X) <= tex.half_width_m * 1.5) & (np.abs(Y) <= tex.half_height_m * 1.5)
        )
        if not np.any(inside):
            continue
        sample = _sample_texture(tex, X, Y, hit, S)
        alpha = sample[..., 1]
        shade = label.gain * (
            1.0 + label.gradient_x * X / tex.half_width_m + label.gradient_y * Y / tex.half_height_m
        )
        shade = np.clip(shade, 0.05, None)
        crop = radiance[r0:r1, c0:c1]
        behind = np.repeat(np.repeat(crop, S, axis=0), S, axis=1)
        composed = sample[..., 0] * shade + (1.0 - alpha) * behind
        h, w_px = r1 - r0, c1 - c0
        crop[...] = composed.reshape(h, S, w_px, S).mean(axis=(1, 3))
        drawn[index] = True
    return drawn


@dataclass(frozen=True, slots=True, kw_only=True)
class RoomAppearance:
    """Procedural surface textures of a room.

    ``noise`` (n, n) float32 is periodic smooth noise of unit standard deviation, sampled
    with wrap-around.
    """

    room: Room
    noise: F32


def make_room_appearance(
    room: Room, rng: np.random.Generator, *, size: int = 128
) -> RoomAppearance:
    """Random but smooth (Gaussian-filtered in the Fourier domain, so periodic) textures."""
    white = rng.standard_normal((size, size))
    freq = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(freq, freq)
    filtered = np.real(np.fft.ifft2(np.fft.fft2(white) * np.exp(-((fx**2 + fy**2) / 0.004))))
    filtered /= filtered.std()
    return RoomAppearance(room=room, noise=filtered.astype(np.float32))


def _noise(appearance: RoomAppearance, a: F64, b: F64) -> F32:
    """Smooth noise at texture coordinates ``a``, ``b`` (texels; features ~10 texels)."""
    return np.asarray(
        cv2.remap(
            appearance.noise,
            a.astype(np.float32),
            b.astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_WRAP,
        ),
        dtype=np.float32,
    )


def render_background(
    rays: CameraRays, appearance: RoomAppearance, T_map_cam: npt.ArrayLike
) -> F32:
    """Radiance (H, W) float32 of the room's walls, floor and ceiling seen from ``T_map_cam``.

    Rendered at half resolution and interpolated up; invalid pixels are black.
    """
    room = appearance.room
    T = np.asarray(T_map_cam, dtype=np.float64)
    # float32 throughout: the background needs no sub-millimetre precision
    R, o = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    x = rays.rays_background[..., 0]
    y = rays.rays_background[..., 1]
    d = [R[i, 0] * x + R[i, 1] * y + R[i, 2] for i in range(3)]
    lower, upper = room.lower_m.astype(np.float32), room.upper_m.astype(np.float32)
    t_hit = np.full(x.shape, np.inf, dtype=np.float32)
    axis = np.full(x.shape, -1, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            bound = np.where(d[a] > 0, upper[a], lower[a])
            ta = (bound - o[a]) / d[a]
            ta = np.where(np.isfinite(ta) & (ta > 0), ta, np.float32(np.inf))
            closer = ta < t_hit
            t_hit = np.where(closer, ta, t_hit)
            axis = np.where(closer, a, axis)
    t_hit = np.where(np.isfinite(t_hit), t_hit, np.float32(0.0))
    px, py, pz = (o[i] + t_hit * d[i] for i in range(3))
    # walls: horizontal coordinate along the wall, and height
    along = np.where(axis == 0, py + 50.0 * np.sign(d[0]), px + 100.0 + 50.0 * np.sign(d[1]))
    wall = room.wall_albedo * (
        1.0
        + 0.10 * _noise(appearance, along * 12.0, pz * 12.0)
        + 0.04 * _noise(appearance, along * 90.0 + 37.0, pz * 90.0 + 11.0)
    )
    wall = np.where(pz < 0.08, 0.28, wall) * (0.75 + 0.25 * pz / room.height_m)
    floor = room.floor_albedo * (
        1.0
        + 0.18 * _noise(appearance, px * 30.0, py * 30.0)
        + 0.06 * _noise(appearance, px * 250.0 + 5.0, py * 250.0 + 3.0)
    )
    tile = room.floor_tile_m
    fx, fy = np.mod(px / tile, 1.0), np.mod(py / tile, 1.0)
    grout = np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) * tile < 0.004
    floor = np.where(grout, floor * 0.55, floor) * 0.85
    panel = room.ceiling_panel_m
    cx, cy = np.mod(px / panel, 1.0), np.mod(py / panel, 1.0)
    seam = np.minimum(np.minimum(cx, 1 - cx), np.minimum(cy, 1 - cy)) * panel < 0.012
    ceiling = room.ceiling_albedo * (1.0 + 0.03 * _noise(appearance, px * 40.0, py * 40.0))
    ceiling = np.where(seam, ceiling * 0.6, ceiling) * 0.8
    lamp_i, lamp_j = np.floor(px / panel), np.floor(py / panel)
    every = max(1, room.lamp_every_panels)
    lamp = (np.mod(lamp_i, every) == 1) & (np.mod(lamp_j, every) == 1) & ~seam
    ceiling = np.where(lamp, 1.6, ceiling)
    is_floor = (axis == 2) & (d[2] < 0)
    is_ceiling = (axis == 2) & (d[2] > 0)
    falloff = 1.0 / (1.0 + (t_hit / 12.0) ** 2)
    radiance = np.where(is_floor, floor, np.where(is_ceiling, ceiling, wall))
    radiance = np.where(is_ceiling & lamp, radiance, radiance * falloff)
    radiance = np.where(rays.valid_background & (axis >= 0), radiance, 0.0).astype(np.float32)
    W, H = rays.width_px, rays.height_px
    bh, bw = radiance.shape
    full = cv2.resize(radiance, (2 * bw, 2 * bh), interpolation=cv2.INTER_LINEAR)
    return np.where(rays.valid, full[:H, :W], 0.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Photometry


@dataclass(frozen=True, slots=True, kw_only=True)
class Photometry:
    """Image formation after the radiance.

    DN = 255 * (gain * vignette * radiance + offset), then blur, then noise of variance
    ``read_noise_dn**2 + shot_noise_dn * DN``.

    ``vignetting`` is the relative fall-off at the image corners (cos^4-like, quadratic in
    radius); ``defocus_sigma_px`` a Gaussian lens blur; ``motion_blur_px`` the (du, dv)
    image motion during the exposure, smeared along a line.
    """

    gain: float = 1.0
    offset: float = 0.02
    vignetting: float = 0.25
    defocus_sigma_px: float = 0.0
    motion_blur_px: tuple[float, float] = (0.0, 0.0)
    read_noise_dn: float = 0.0
    shot_noise_dn: float = 0.0


def _line_kernel(du: float, dv: float) -> F32:
    length = math.hypot(du, dv)
    half = math.ceil(length / 2) + 1
    size = 2 * half + 1
    kernel = np.zeros((size, size), dtype=np.float64)
    for s in np.linspace(-0.5, 0.5, max(2, math.ceil(4 * length))):
        u, v = half + s * du, half + s * dv
        i0, j0 = math.floor(v), math.floor(u)
        fv, fu = v - i0, u - j0
        kernel[i0, j0] += (1 - fv) * (1 - fu)
        kernel[i0, j0 + 1] += (1 - fv) * fu
        kernel[i0 + 1, j0] += fv * (1 - fu)
        kernel[i0 + 1, j0 + 1] += fv * fu
    return np.asarray(kernel / kernel.sum(), dtype=np.float32)


def finish_image(
    rays: CameraRays, radiance: F32, photometry: Photometry, rng: np.random.Generator | None
) -> U8:
    """8-bit grey image (H, W) of a radiance image (see :class:`Photometry`)."""
    p = photometry
    vignette = 1.0 - p.vignetting * rays.radius2
    dn: F32 = np.where(rays.valid, 255.0 * (p.gain * vignette * radiance + p.offset), 0.0).astype(
        np.float32
    )
    if p.defocus_sigma_px > 0.05:
        dn = np.asarray(
            cv2.GaussianBlur(dn, (0, 0), p.defocus_sigma_px, borderType=cv2.BORDER_REFLECT),
            dtype=np.float32,
        )
    du, dv = p.motion_blur_px
    if math.hypot(du, dv) > 0.3:
        dn = np.asarray(
            cv2.filter2D(dn, -1, _line_kernel(du, dv), borderType=cv2.BORDER_REFLECT),
            dtype=np.float32,
        )
    if rng is not None and (p.read_noise_dn > 0 or p.shot_noise_dn > 0):
        sigma = np.sqrt(p.read_noise_dn**2 + p.shot_noise_dn * np.clip(dn, 0.0, None))
        dn = np.asarray(dn + sigma * rng.standard_normal(dn.shape, dtype=np.float32), np.float32)
    return np.asarray(np.clip(np.rint(dn), 0, 255), dtype=np.uint8)


@dataclass(frozen=True, slots=True, kw_only=True)
class RenderSettings:
    """How a scenario's images are made (per-frame photometry is drawn from these).

    ``supersampling`` S (1..6) renders labels on an S x S grid per pixel. The global gain
    varies over time by up to ``gain_variation`` (relative) around ``gain``; each label gets a
    gain within ``label_gain_spread`` and a linear gradient up to ``label_gradient`` across it.
    ``exposure_s`` sets the motion blur (0 disables it). ``background`` False renders a flat
    grey instead of the room.
    """

    supersampling: int = 3
    jpeg_quality: int = 85
    gain: float = 0.95
    gain_variation: float = 0.12
    offset: float = 0.02
    vignetting: float = 0.25
    label_gain_spread: float = 0.12
    label_gradient: float = 0.15
    defocus_sigma_px: float = 0.5
    exposure_s: float = 0.004
    read_noise_dn: float = 1.2
    shot_noise_dn: float = 0.04
    max_view_angle_deg: float = 85.0
    background: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.supersampling <= 6:
            msg = f"supersampling must be 1 to 6, found {self.supersampling}"
            raise SimulationError(msg)
        if not 1 <= self.jpeg_quality <= 100:
            msg = f"jpeg_quality must be 1 to 100, found {self.jpeg_quality}"
            raise SimulationError(msg)
