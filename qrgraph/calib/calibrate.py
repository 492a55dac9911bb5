"""Camera intrinsics from views of a calibration board (Zhang's method, through OpenCV).

:func:`calibrate_views` fits ``plumb_bob`` or ``rational_polynomial`` with
``cv2.calibrateCamera`` and ``equidistant`` with ``cv2.fisheye.calibrate``. It reports the RMS
and per-view reprojection errors, the views it rejected and why, and how much of the image the
board corners covered. :func:`run_calibrate` reads a folder of images or a recording's camera
topic and writes a ROS camera_info YAML with a JSON report and a coverage picture beside it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from qrgraph.detection.board import BoardSpec, BoardView, ChessboardMethod, find_board
from qrgraph.errors import CalibrationError, OutputError, RecordingError
from qrgraph.io.atomic import atomic_output, atomic_write_text, prepare_output_file
from qrgraph.io.camera_info import write_camera_info_yaml
from qrgraph.types import CameraCalibration

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence
    from pathlib import Path

F64 = npt.NDArray[np.float64]

MIN_VIEWS = 3
COVERAGE_GRID = (8, 6)
"""Cells across and down the image in which board corners are counted."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationResult:
    """A calibration and how well the views support it.

    ``per_view_rms_px`` pairs each used view's name with its RMS reprojection error;
    ``rejected`` pairs each unused view with the reason; ``coverage`` is the fraction of the
    :data:`COVERAGE_GRID` cells that hold at least one board corner; ``view_points_px`` holds
    each used view's board corners (N, 2) in pixels.
    """

    calibration: CameraCalibration
    rms_px: float
    per_view_rms_px: tuple[tuple[str, float], ...]
    rejected: tuple[tuple[str, str], ...]
    coverage: float
    view_points_px: tuple[F64, ...]

    def to_json(self) -> dict[str, Any]:
        """The report as plain JSON types."""
        cal = self.calibration
        return {
            "distortion_model": cal.distortion_model,
            "width_px": cal.width_px,
            "height_px": cal.height_px,
            "fx": cal.fx,
            "fy": cal.fy,
            "cx": cal.cx,
            "cy": cal.cy,
            "D": [float(v) for v in cal.D],
            "rms_px": self.rms_px,
            "views_used": len(self.per_view_rms_px),
            "per_view_rms_px": dict(self.per_view_rms_px),
            "rejected": dict(self.rejected),
            "coverage": self.coverage,
        }


def _covered_cells(points_px: Iterable[F64], width: int, height: int) -> npt.NDArray[np.bool_]:
    """Which :data:`COVERAGE_GRID` cells (rows, cols) hold at least one board corner."""
    cols, rows = COVERAGE_GRID
    hit = np.zeros((rows, cols), dtype=bool)
    for points in points_px:
        u = np.clip((points[:, 0] / width * cols).astype(int), 0, cols - 1)
        v = np.clip((points[:, 1] / height * rows).astype(int), 0, rows - 1)
        hit[v, u] = True
    return hit


def _fit(
    views: list[BoardView],
    size: tuple[int, int],
    model: str,
    *,
    fix_aspect_ratio: bool,
    fix_k3: bool = False,
) -> tuple[F64, F64, Sequence[F64], Sequence[F64]]:
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    obj = [v.points_board.astype(np.float32) for v in views]
    img = [v.points_px.astype(np.float32) for v in views]
    if model == "equidistant":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            [o.reshape(-1, 1, 3) for o in obj],
            [i.reshape(-1, 1, 2) for i in img],
            size,
            np.eye(3),
            np.zeros(4),
            flags=flags,
            criteria=criteria,
        )
    else:
        flags = cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect_ratio else 0
        flags |= cv2.CALIB_FIX_K3 if fix_k3 else 0
        if model == "rational_polynomial":
            flags |= cv2.CALIB_RATIONAL_MODEL
        _, K, D, rvecs, tvecs = cv2.calibrateCamera(
            obj, img, size, np.eye(3), None, flags=flags, criteria=criteria
        )
    count = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}[model]
    rvecs_f = [np.asarray(r, np.float64) for r in rvecs]
    tvecs_f = [np.asarray(t, np.float64) for t in tvecs]
    return np.asarray(K, np.float64), np.asarray(D, np.float64).ravel()[:count], rvecs_f, tvecs_f


def _reprojection_sq(view: BoardView, K: F64, D: F64, model: str, *, rvec: F64, tvec: F64) -> F64:
    if model == "equidistant":
        projected, _ = cv2.fisheye.projectPoints(
            view.points_board.reshape(-1, 1, 3), rvec, tvec, K, D
        )
    else:
        projected, _ = cv2.projectPoints(view.points_board, rvec, tvec, K, D)
    return np.asarray(np.sum((projected.reshape(-1, 2) - view.points_px) ** 2, axis=1))


def calibrate_views(
    images: Iterable[tuple[str, npt.NDArray[np.uint8] | str]],
    board: BoardSpec,
    *,
    model: str = "plumb_bob",
    fix_aspect_ratio: bool = False,
    fix_k3: bool = False,
    method: ChessboardMethod = "classic",
    frame_id: str = "camera",
) -> CalibrationResult:
    """Calibrate from named grey images of ``board`` (``method``: see ``find_board``).

    An image given as a string (why it could not be read) is rejected with that reason.
    ``fix_k3`` holds plumb_bob's k3 at 0, the model ``refine --refine-intrinsics`` refines.
    """
    if model not in ("plumb_bob", "rational_polynomial", "equidistant"):
        msg = f"model {model!r} is not plumb_bob, rational_polynomial or equidistant"
        raise CalibrationError(msg)
    if fix_k3 and model != "plumb_bob":
        msg = f"--fix-k3 holds plumb_bob's k3 at 0; model {model!r} has no such k3 to hold"
        raise CalibrationError(msg)
    names: list[str] = []
    views: list[BoardView] = []
    rejected: list[tuple[str, str]] = []
    size: tuple[int, int] | None = None
    for name, gray in images:
        if isinstance(gray, str):
            rejected.append((name, gray))
            continue
        this_size = (int(gray.shape[1]), int(gray.shape[0]))
        size = size or this_size
        if this_size != size:
            reason = f"image is {this_size[0]}x{this_size[1]}, others are {size[0]}x{size[1]}"
            rejected.append((name, reason))
            continue
        found = find_board(gray, board, method=method)
        if isinstance(found, str):
            rejected.append((name, found))
            continue
        names.append(name)
        views.append(found)
    if size is None or len(views) < MIN_VIEWS:
        reasons = "; ".join(f"{n}: {r}" for n, r in rejected[:5]) or "no images"
        msg = f"the board was found in {len(views)} views, need {MIN_VIEWS} ({reasons})"
        raise CalibrationError(msg)
    K, D, rvecs, tvecs = _fit(views, size, model, fix_aspect_ratio=fix_aspect_ratio, fix_k3=fix_k3)
    squared = [
        _reprojection_sq(view, K, D, model, rvec=rvec, tvec=tvec)
        for view, rvec, tvec in zip(views, rvecs, tvecs, strict=True)
    ]
    per_view = tuple(
        (name, float(np.sqrt(sq.mean()))) for name, sq in zip(names, squared, strict=True)
    )
    rms = float(np.sqrt(np.concatenate(squared).mean()))
    calibration = CameraCalibration(
        frame_id=frame_id,
        width_px=size[0],
        height_px=size[1],
        K=K,
        distortion_model=model,
        D=D,
    )
    return CalibrationResult(
        calibration=calibration,
        rms_px=rms,
        per_view_rms_px=per_view,
        rejected=tuple(rejected),
        coverage=float(_covered_cells((v.points_px for v in views), *size).mean()),
        view_points_px=tuple(view.points_px for view in views),
    )


def images_in_folder(folder: Path) -> Iterator[tuple[str, npt.NDArray[np.uint8] | str]]:
    """Grey images of a folder, by file name; for a file OpenCV cannot read, the reason."""
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        msg = f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})"
        raise CalibrationError(msg)
    for path in paths:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            yield path.name, "OpenCV cannot read this image (corrupt, or not an image)"
            continue
        yield path.name, np.asarray(gray, np.uint8)


def images_in_recording(
    path: Path, image_topic: str | None, *, max_frames: int = 2000
) -> Iterator[tuple[str, npt.NDArray[np.uint8] | str]]:
    """Grey images of one camera topic of a recording, named by stamp (ns).

    For a message that cannot be decoded, the reason instead of the image.
    """
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.ros import decode_image  # noqa: PLC0415
    from qrgraph.io.session import TopicChoice, discover  # noqa: PLC0415

    recording = open_recording(path)
    layout = discover(recording, TopicChoice(image_topics=[image_topic] if image_topic else None))
    topics = [c.image_topic for c in layout.cameras if c.image_topic]
    if len(topics) != 1:
        msg = f"{path}: name one camera with --image-topic; image topics present: {topics}"
        raise CalibrationError(msg)
    info = recording.topics[topics[0]]
    step = max(1, info.message_count // max_frames)
    for index, message in enumerate(recording.messages([topics[0]])):
        if index % step == 0:
            try:
                gray = decode_image(message.message, message.msg_type, message.topic)
            except RecordingError as err:
                yield str(message.log_time_ns), str(err)
                continue
            yield str(message.log_time_ns), gray


def _coverage_picture(path: Path, result: CalibrationResult) -> None:
    cal = result.calibration
    canvas = np.full((cal.height_px, cal.width_px, 3), 255, np.uint8)
    cols, rows = COVERAGE_GRID
    hit = _covered_cells(result.view_points_px, cal.width_px, cal.height_px)
    for j, i in zip(*np.nonzero(~hit), strict=True):  # tint the cells no corner reached
        x0, x1 = round(i * cal.width_px / cols), round((i + 1) * cal.width_px / cols)
        y0, y1 = round(j * cal.height_px / rows), round((j + 1) * cal.height_px / rows)
        canvas[y0:y1, x0:x1] = (225, 225, 255)
    for i in range(1, cols):
        x = round(i * cal.width_px / cols)
        cv2.line(canvas, (x, 0), (x, cal.height_px - 1), (220, 220, 220), 1)
    for j in range(1, rows):
        y = round(j * cal.height_px / rows)
        cv2.line(canvas, (0, y), (cal.width_px - 1, y), (220, 220, 220), 1)
    rng = np.random.default_rng(0)
    for points in result.view_points_px:
        colour = tuple(int(c) for c in rng.integers(0, 200, 3))
        hull = cv2.convexHull(points.astype(np.float32)).astype(np.int32)
        cv2.polylines(canvas, [hull], isClosed=True, color=colour, thickness=1)
        for u, v in points:
            cv2.circle(canvas, (round(u), round(v)), 2, colour, -1)
    views = len(result.view_points_px)
    text = f"{views} views, RMS {result.rms_px:.3f} px, coverage {result.coverage:.0%}"
    cv2.putText(canvas, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
    ok, png = cv2.imencode(".png", canvas)
    if not ok:
        msg = f"{path}: OpenCV could not encode the coverage picture"
        raise OutputError(msg)
    with atomic_output(path) as tmp:
        tmp.write_bytes(png.tobytes())


def run_calibrate(
    source: Path,
    board: BoardSpec,
    out: Path,
    *,
    model: str = "plumb_bob",
    fix_aspect_ratio: bool = False,
    fix_k3: bool = False,
    method: ChessboardMethod = "classic",
    image_topic: str | None = None,
    force: bool = False,
) -> tuple[CalibrationResult, list[Path]]:
    """Calibrate from a folder or recording; write ``out`` (YAML), its report and picture."""
    report_path = out.with_suffix(".report.json")
    picture_path = out.with_suffix(".coverage.png")
    existing = [p for p in (out, report_path, picture_path) if p.exists()]
    if existing and not force:
        msg = f"{', '.join(map(str, existing))} exist; pass --force to overwrite"
        raise OutputError(msg)
    if not source.exists():
        raise FileNotFoundError(source)
    prepare_output_file(out)
    if (
        source.is_dir()
        and not (source / "metadata.yaml").exists()
        and not any(source.glob("*.mcap"))
    ):
        images = images_in_folder(source)
    else:
        images = images_in_recording(source, image_topic)
    result = calibrate_views(
        images,
        board,
        model=model,
        fix_aspect_ratio=fix_aspect_ratio,
        fix_k3=fix_k3,
        method=method,
        frame_id=out.stem,
    )
    write_camera_info_yaml(out, result.calibration, out.stem)
    atomic_write_text(report_path, json.dumps(result.to_json(), indent=2) + "\n")
    _coverage_picture(picture_path, result)
    return result, [out, report_path, picture_path]
