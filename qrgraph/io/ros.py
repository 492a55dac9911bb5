"""Converters from decoded ROS 2 messages to qrgraph records.

Each converter takes the object ``mcap_ros2`` decoded and the topic it came from, and raises
:class:`RecordingError` naming the topic and the field when the data is unusable.
"""

from __future__ import annotations

import itertools
import math
import struct
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

from qrgraph.errors import RecordingError
from qrgraph.geometry import T_from_xyz_quat_xyzw
from qrgraph.types import CameraCalibration, Detection, Trajectory, format_stamp, info, warning

if TYPE_CHECKING:
    from collections.abc import Iterator

    from qrgraph.io.recording import Recording

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

COMPRESSED_IMAGE: Final = "sensor_msgs/msg/CompressedImage"
IMAGE: Final = "sensor_msgs/msg/Image"
CAMERA_INFO: Final = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE: Final = "tf2_msgs/msg/TFMessage"
ODOMETRY: Final = "nav_msgs/msg/Odometry"
POSE_STAMPED: Final = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED: Final = "geometry_msgs/msg/PoseWithCovarianceStamped"
APRILTAG_DETECTIONS: Final = "apriltag_msgs/msg/AprilTagDetectionArray"
POSE_TYPES: Final = (ODOMETRY, POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED)
IMAGE_TYPES: Final = (COMPRESSED_IMAGE, IMAGE)

_MODEL_ALIASES: Final = {
    "plumb_bob": "plumb_bob",
    "radtan": "plumb_bob",
    "rational_polynomial": "rational_polynomial",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
}
_MODEL_SIZES: Final = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}


def _bayer_code(pattern: str) -> int:
    # OpenCV >= 4.x names codes after the pattern (COLOR_BayerRGGB2GRAY); its legacy names are
    # shifted by one row (legacy BG == RGGB), as in cv_bridge.
    legacy = {"RGGB": "BG", "BGGR": "RG", "GBRG": "GR", "GRBG": "GB"}[pattern]
    code = getattr(cv2, f"COLOR_Bayer{pattern}2GRAY", None)
    return int(code if code is not None else getattr(cv2, f"COLOR_Bayer{legacy}2GRAY"))


# encoding -> (bytes per pixel, conversion to grey: None, a cv2 code, or a special name)
_ENCODINGS: Final[dict[str, tuple[int, int | str | None]]] = {
    "mono8": (1, None),
    "8UC1": (1, None),
    "mono16": (2, "mono16"),
    "16UC1": (2, "mono16"),
    "bgr8": (3, cv2.COLOR_BGR2GRAY),
    "8UC3": (3, cv2.COLOR_BGR2GRAY),
    "rgb8": (3, cv2.COLOR_RGB2GRAY),
    "bgra8": (4, cv2.COLOR_BGRA2GRAY),
    "8UC4": (4, cv2.COLOR_BGRA2GRAY),
    "rgba8": (4, cv2.COLOR_RGBA2GRAY),
    "bayer_rggb8": (1, _bayer_code("RGGB")),
    "bayer_bggr8": (1, _bayer_code("BGGR")),
    "bayer_gbrg8": (1, _bayer_code("GBRG")),
    "bayer_grbg8": (1, _bayer_code("GRBG")),
    "yuv422": (2, cv2.COLOR_YUV2GRAY_UYVY),
    "uyvy": (2, cv2.COLOR_YUV2GRAY_UYVY),
    "yuv422_yuy2": (2, cv2.COLOR_YUV2GRAY_YUY2),
    "yuyv": (2, cv2.COLOR_YUV2GRAY_YUY2),
}
IMAGE_ENCODINGS: Final = tuple(_ENCODINGS)
"""``sensor_msgs/Image`` encodings that :func:`decode_image` converts to grey."""


class StampedTransform(NamedTuple):
    """One tf edge: ``T_parent_child`` (4, 4) at header stamp ``stamp_ns``."""

    stamp_ns: int
    parent_frame: str
    child_frame: str
    T_parent_child: F64


class PoseSample(NamedTuple):
    """One pose message: ``child_frame_id`` in ``frame_id`` at ``stamp_ns``.

    ``position_xyz`` (3,) metres; ``orientation_xyzw`` (4,) unit quaternion; ``covariance``
    (6, 6) in ROS order (x, y, z, rx, ry, rz), or None when the type has none (all NaN when
    the message's covariance holds a value that is not finite).
    """

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    position_xyz: F64
    orientation_xyzw: F64
    covariance: F64 | None


def frame_name(frame_id: str) -> str:
    """A tf frame id without the leading ``/`` that ROS 1 allowed."""
    return frame_id.lstrip("/")


def _get(msg: object, path: str, topic: str) -> Any:  # noqa: ANN401 - messages are dynamic
    value = msg
    for name in path.split("."):
        try:
            value = getattr(value, name)
        except AttributeError as err:
            msg_text = f"{topic}: message has no field {path!r} ({type(msg).__name__})"
            raise RecordingError(msg_text) from err
    return value


def stamp_ns_of(header: object, topic: str) -> int:
    """Integer nanoseconds of a ``std_msgs/Header``'s stamp."""
    sec = int(_get(header, "stamp.sec", topic))
    nanosec = int(_get(header, "stamp.nanosec", topic))
    if not 0 <= nanosec < 1_000_000_000:
        msg = f"{topic}: header.stamp.nanosec is {nanosec}, expected 0 <= nanosec < 1e9"
        raise RecordingError(msg)
    return sec * 1_000_000_000 + nanosec


def header_of(msg: object, topic: str) -> tuple[int, str]:
    """``(stamp_ns, frame_id)`` of a message's ``header``, the frame without a leading ``/``."""
    header = _get(msg, "header", topic)
    return stamp_ns_of(header, topic), frame_name(str(_get(header, "frame_id", topic)))


def _floats(
    msg: object, path: str, topic: str, size: int | None = None, *, unknown_as_nan: bool = False
) -> F64:
    """The numbers of field ``path``, ``size`` of them when given.

    A value that is not finite raises, or with ``unknown_as_nan`` makes every value NaN (a
    covariance that was not measured).
    """
    try:
        values = np.asarray(list(_get(msg, path, topic)), dtype=np.float64)
    except (TypeError, ValueError) as err:
        msg_text = f"{topic}: field {path!r} is not a list of numbers: {err}"
        raise RecordingError(msg_text) from err
    if size is not None and values.shape != (size,):
        msg_text = f"{topic}: field {path!r} has {values.size} values, expected {size}"
        raise RecordingError(msg_text)
    if not np.all(np.isfinite(values)):
        if unknown_as_nan:
            return np.full(values.shape, np.nan)
        msg_text = f"{topic}: field {path!r} holds non-finite values: {values.tolist()}"
        raise RecordingError(msg_text)
    return values


# --------------------------------------------------------------------------- CameraInfo


def _distortion(model_text: str, D: F64, topic: str) -> tuple[str, F64]:
    model_key = model_text.strip().lower()
    if model_key == "":
        if np.any(D != 0):
            msg = (
                f"{topic}: distortion_model is empty but d holds {D.tolist()}; expected a model"
                f" name, one of {sorted(_MODEL_ALIASES)}"
            )
            raise RecordingError(msg)
        return "plumb_bob", np.zeros(5)
    model = _MODEL_ALIASES.get(model_key)
    if model is None:
        msg = (
            f"{topic}: distortion_model {model_text!r} is not supported; expected one of"
            f" {sorted(_MODEL_ALIASES)}"
        )
        raise RecordingError(msg)
    size = _MODEL_SIZES[model]
    if D.size > size:
        if np.any(D[size:] != 0):
            msg = (
                f"{topic}: distortion model {model_text!r} takes {size} coefficients in d,"
                f" found {D.size}: {D.tolist()}"
            )
            raise RecordingError(msg)
        D = D[:size]
    padded = np.zeros(size)
    padded[: D.size] = D
    return model, padded


def calibration_from_camera_info(
    msg: object, topic: str, *, rectified: bool = False
) -> CameraCalibration:
    """The :class:`CameraCalibration` of a ``sensor_msgs/CameraInfo`` message.

    ``fisheye`` is read as ``equidistant`` and ``radtan`` as ``plumb_bob``; an empty model
    with an empty or all-zero ``d`` is ``plumb_bob`` without distortion. ``d`` is padded
    with zeros to the model's size (5, 8 or 4). With ``rectified``, the calibration is that
    of the rectified image (``image_rect``): ``K`` from ``P`` and no distortion.
    """
    field_name = "p" if rectified else "k"
    if rectified:
        K = _floats(msg, "p", topic, 12).reshape(3, 4)[:, :3].copy()
    else:
        K = _floats(msg, "k", topic, 9).reshape(3, 3)
    if not np.any(K):
        msg_text = (
            f"{topic}: the camera is uncalibrated: its CameraInfo {field_name} is all zeros;"
            " calibrate it or give a calibration file (--camera-info FILE)"
        )
        raise RecordingError(msg_text)
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        msg_text = f"{topic}: field {field_name!r} is not a camera matrix: {K.tolist()}"
        raise RecordingError(msg_text)
    width, height = int(_get(msg, "width", topic)), int(_get(msg, "height", topic))
    if width <= 0 or height <= 0:
        msg_text = f"{topic}: image size is {width}x{height} (width x height), expected > 0"
        raise RecordingError(msg_text)
    for name in ("binning_x", "binning_y"):
        binning = int(getattr(msg, name, 0) or 0)
        if binning > 1:
            msg_text = f"{topic}: field {name!r} is {binning}; binned images are not supported"
            raise RecordingError(msg_text)
    roi = getattr(msg, "roi", None)
    if roi is not None and (int(roi.width) or int(roi.height)):
        msg_text = (
            f"{topic}: field 'roi' selects {roi.width}x{roi.height} at ({roi.x_offset},"
            f" {roi.y_offset}); cropped images are not supported"
        )
        raise RecordingError(msg_text)
    model_text = str(_get(msg, "distortion_model", topic))
    model, D = _distortion(model_text, _floats(msg, "d", topic), topic)
    if rectified:
        model, D = "plumb_bob", np.zeros(5)
    frame_id = frame_name(str(_get(msg, "header.frame_id", topic)))
    try:
        return CameraCalibration(
            frame_id=frame_id, width_px=width, height_px=height, K=K, distortion_model=model, D=D
        )
    except ValueError as err:
        msg_text = f"{topic}: {err}"
        raise RecordingError(msg_text) from err


# --------------------------------------------------------------------------- images


MAX_IMAGE_PIXELS: Final = 100_000_000
"""Largest image (pixels) decoded when nothing says how large a frame should be."""
_PNG_SIGNATURE: Final = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF: Final = frozenset(
    {*range(0xC0, 0xC4), *range(0xC5, 0xC8), *range(0xC9, 0xCC)} | {*range(0xCD, 0xD0)}
)
_JPEG_STANDALONE: Final = frozenset({0x01, *range(0xD0, 0xDA)})


def compressed_image_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's IHDR or a JPEG's SOF header, without decoding.

    None when ``data`` is neither (or its header is cut short): the decoder then decides.
    """
    if data.startswith(_PNG_SIGNATURE) and data[12:16] == b"IHDR" and len(data) >= 24:
        width, height = struct.unpack(">II", data[16:24])
        return int(width), int(height)
    return _jpeg_size(data) if data.startswith(b"\xff\xd8") else None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """The size in the first SOF marker of JPEG ``data``, walking the markers before it."""
    pos = 2
    while pos + 9 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        if marker == 0xFF or marker in _JPEG_STANDALONE:  # a fill byte, or no length
            pos += 1 if marker == 0xFF else 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if marker in _JPEG_SOF:
            height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
            return int(width), int(height)
        if marker == 0xDA or length < 2:  # scan data before any frame header
            return None
        pos += 2 + length
    return None


def image_size(msg: object, msg_type: str, topic: str) -> tuple[int, int] | None:
    """``(width, height)`` of an image message, read from its fields or header bytes only."""
    if msg_type == IMAGE:
        return int(_get(msg, "width", topic)), int(_get(msg, "height", topic))
    if msg_type == COMPRESSED_IMAGE:
        return compressed_image_size(bytes(_get(msg, "data", topic)[:65536]))
    return None


def _decode_compressed(msg: object, topic: str, max_pixels: int) -> U8:
    image_format = str(_get(msg, "format", topic))
    data = _get(msg, "data", topic)
    if "compresseddepth" in image_format.lower():
        text = f"{topic}: format {image_format!r} (a depth image) is not supported"
        raise RecordingError(text)
    if len(data) == 0:
        text = f"{topic}: compressed image data is empty (format {image_format!r})"
        raise RecordingError(text)
    size = compressed_image_size(bytes(data[:65536]))
    if size is not None and size[0] * size[1] > max_pixels:
        text = (
            f"{topic}: the {image_format!r} image is {size[0]}x{size[1]} by its header, more"
            f" than {max_pixels} pixels; not decoded"
        )
        raise RecordingError(text)
    buffer = np.frombuffer(bytes(data), dtype=np.uint8)
    try:
        image = cv2.imdecode(buffer, cv2.IMREAD_GRAYSCALE)
    except cv2.error as err:
        text = f"{topic}: cannot decode the {image_format!r} image ({len(data)} bytes): {err}"
        raise RecordingError(text) from err
    if image is None or image.ndim != 2 or image.size == 0:
        text = (
            f"{topic}: cannot decode the {image_format!r} compressed image ({len(data)} bytes);"
            " expected JPEG or PNG data"
        )
        raise RecordingError(text)
    return np.ascontiguousarray(image, dtype=np.uint8)


def _raw_layout(msg: object, topic: str) -> tuple[str, int, int, int, bytes]:
    encoding = str(_get(msg, "encoding", topic))
    height, width = int(_get(msg, "height", topic)), int(_get(msg, "width", topic))
    step = int(_get(msg, "step", topic))
    data = bytes(_get(msg, "data", topic))
    if encoding not in _ENCODINGS:
        text = (
            f"{topic}: image encoding {encoding!r} is not supported; expected one of"
            f" {list(_ENCODINGS)}"
        )
        raise RecordingError(text)
    if height <= 0 or width <= 0:
        text = f"{topic}: image size is {width}x{height} (width x height), expected > 0"
        raise RecordingError(text)
    row_bytes = width * _ENCODINGS[encoding][0]
    if step < row_bytes:
        text = f"{topic}: step is {step} bytes, less than width*{row_bytes // width} = {row_bytes}"
        raise RecordingError(text)
    if len(data) != height * step:
        text = (
            f"{topic}: image data is {len(data)} bytes, expected {height}*{step} = {height * step}"
        )
        raise RecordingError(text)
    return encoding, height, width, step, data


def _decode_raw(msg: object, topic: str) -> U8:
    encoding, height, width, step, data = _raw_layout(msg, topic)
    channels_bytes, conversion = _ENCODINGS[encoding]
    rows = np.frombuffer(data, dtype=np.uint8).reshape(height, step)[:, : width * channels_bytes]
    if conversion is None:
        return rows.copy()
    if conversion == "mono16":
        big = bool(int(getattr(msg, "is_bigendian", 0) or 0))
        values = np.ascontiguousarray(rows).view(">u2" if big else "<u2")
        return np.asarray(values >> 8, dtype=np.uint8)
    pixels = np.ascontiguousarray(rows).reshape(height, width, channels_bytes)
    if channels_bytes == 1:
        pixels = pixels[:, :, 0]
    try:
        grey = cv2.cvtColor(pixels, int(conversion))
    except cv2.error as err:
        text = f"{topic}: cannot convert the {width}x{height} {encoding} image to grey: {err}"
        raise RecordingError(text) from err
    return np.ascontiguousarray(grey, dtype=np.uint8)


def decode_image(
    msg: object, msg_type: str, topic: str, *, max_pixels: int = MAX_IMAGE_PIXELS
) -> U8:
    """The (H, W) uint8 grey image of a ``CompressedImage`` or ``Image`` message.

    A compressed image whose PNG or JPEG header states more than ``max_pixels`` pixels is
    refused before it is decoded (a small file can hold a huge image).

    Compressed images may be JPEG or PNG, whatever their ``format`` string says beyond that
    (``"jpeg"``, ``"bgr8; jpeg compressed bgr8"``, ``"rgb8; png compressed"``). Raw images
    may have any encoding in :data:`IMAGE_ENCODINGS`; row padding (``step``) is honoured and
    16-bit images keep their high byte.
    """
    if msg_type == COMPRESSED_IMAGE:
        return _decode_compressed(msg, topic, max_pixels)
    if msg_type == IMAGE:
        return _decode_raw(msg, topic)
    text = f"{topic}: type {msg_type!r} is not an image; expected one of {list(IMAGE_TYPES)}"
    raise RecordingError(text)


# --------------------------------------------------------------------------- tf


def _pose_T(translation: F64, quat_xyzw: F64, topic: str, what: str) -> F64:
    try:
        return T_from_xyz_quat_xyzw(translation, quat_xyzw)
    except ValueError as err:
        text = f"{topic}: {what}: {err}"
        raise RecordingError(text) from err


def _xyz(msg: object, path: str, topic: str) -> F64:
    values = np.array([float(_get(msg, f"{path}.{axis}", topic)) for axis in "xyz"])
    if not np.all(np.isfinite(values)):
        text = f"{topic}: field {path!r} is not finite: {values.tolist()}"
        raise RecordingError(text)
    return values


def _xyzw(msg: object, path: str, topic: str) -> F64:
    values = np.array([float(_get(msg, f"{path}.{axis}", topic)) for axis in "xyzw"])
    norm = float(np.linalg.norm(values))
    if not np.isfinite(norm) or norm < 1e-9:
        text = f"{topic}: field {path!r} is not a rotation quaternion (xyzw {values.tolist()})"
        raise RecordingError(text)
    return np.asarray(values / norm, dtype=np.float64)


def transforms_from_tf(msg: object, topic: str = "/tf") -> list[StampedTransform]:
    """The edges of a ``tf2_msgs/TFMessage``, frame ids without a leading ``/``."""
    out: list[StampedTransform] = []
    for i, item in enumerate(_get(msg, "transforms", topic)):
        where = f"transforms[{i}]"
        t_xyz = _xyz(item, "transform.translation", f"{topic} {where}")
        q_xyzw = _xyzw(item, "transform.rotation", f"{topic} {where}")
        parent = frame_name(str(_get(item, "header.frame_id", topic)))
        child = frame_name(str(_get(item, "child_frame_id", topic)))
        if not parent or not child or parent == child:
            text = f"{topic}: {where} links {parent!r} to {child!r}; expected two frame names"
            raise RecordingError(text)
        out.append(
            StampedTransform(
                stamp_ns=stamp_ns_of(_get(item, "header", topic), topic),
                parent_frame=parent,
                child_frame=child,
                T_parent_child=_pose_T(t_xyz, q_xyzw, topic, where),
            )
        )
    return out


# --------------------------------------------------------------------------- poses


def pose_sample(msg: object, msg_type: str, topic: str) -> PoseSample:
    """One :class:`PoseSample` of an Odometry, PoseStamped or PoseWithCovarianceStamped.

    The child frame is ``""`` unless the type names one (Odometry).
    """
    if msg_type not in POSE_TYPES:
        text = f"{topic}: type {msg_type!r} is not a pose; expected one of {list(POSE_TYPES)}"
        raise RecordingError(text)
    header = _get(msg, "header", topic)
    covariance = None
    child = ""
    pose_path = "pose"
    if msg_type == ODOMETRY:
        child = frame_name(str(_get(msg, "child_frame_id", topic)))
    if msg_type != POSE_STAMPED:
        pose_path = "pose.pose"
        covariance = _floats(msg, "pose.covariance", topic, 36, unknown_as_nan=True).reshape(6, 6)
    return PoseSample(
        stamp_ns=stamp_ns_of(header, topic),
        frame_id=frame_name(str(_get(header, "frame_id", topic))),
        child_frame_id=child,
        position_xyz=_xyz(msg, f"{pose_path}.position", topic),
        orientation_xyzw=_xyzw(msg, f"{pose_path}.orientation", topic),
        covariance=covariance,
    )


# CDR encapsulation ids whose body is plain (not a parameter list): CDR and XCDR2, BE and LE.
_PLAIN_ENCAPSULATIONS: Final = {0x0000: ">", 0x0001: "<", 0x0006: ">", 0x0007: "<"}


def header_stamp_ns(data: bytes) -> int | None:
    """The ``header.stamp`` (ns) of a CDR message that starts with a ``std_msgs/Header``.

    CDR: a 4-byte encapsulation header (id big-endian, 2 option bytes), then ``int32 sec``
    and ``uint32 nanosec`` in the byte order the id gives. None when the bytes are too short,
    use another encapsulation, or hold a nanosecond count out of range.
    """
    if len(data) < 12:
        return None
    order = _PLAIN_ENCAPSULATIONS.get(int.from_bytes(data[:2], "big"))
    if order is None:
        return None
    sec, nanosec = struct.unpack_from(f"{order}iI", data, 4)
    if nanosec >= 1_000_000_000:
        return None
    return int(sec) * 1_000_000_000 + int(nanosec)


_XCDR1_BYTE_ORDER: Final = {0x0000: ">", 0x0001: "<"}
"""Plain CDR (XCDR1) encapsulation ids and their byte order; 8-byte values align to 8."""


def _aligned(pos: int, size: int) -> int:
    """``pos`` rounded up to a multiple of ``size`` from the end of the encapsulation header."""
    return 4 + -(-(pos - 4) // size) * size


def _cdr_string(data: bytes, pos: int, order: str) -> tuple[str, int] | None:
    """A CDR string at ``pos`` (uint32 length with the NUL, then the bytes) and the end."""
    pos = _aligned(pos, 4)
    if pos + 4 > len(data):
        return None
    (n,) = struct.unpack_from(f"{order}I", data, pos)
    pos += 4
    if n == 0 or pos + n > len(data):
        return None
    try:
        return data[pos : pos + n - 1].decode(), pos + n
    except UnicodeDecodeError:
        return None


def _cdr_header(data: bytes) -> tuple[str, int, str, int] | None:
    """Byte order, stamp (ns), frame_id and end of an XCDR1 message's ``std_msgs/Header``."""
    order = _XCDR1_BYTE_ORDER.get(int.from_bytes(data[:2], "big")) if len(data) >= 12 else None
    if order is None:
        return None
    stamp_ns, frame = header_stamp_ns(data), _cdr_string(data, 12, order)
    if stamp_ns is None or frame is None:
        return None
    return order, stamp_ns, frame[0], frame[1]


def odometry_from_cdr(data: bytes) -> PoseSample | None:
    """The :class:`PoseSample` of a ``nav_msgs/msg/Odometry`` read straight from its CDR bytes.

    A fast path (the generic decoder builds an object per field; ``docs/performance.md``,
    "Reading recordings") for the fixed layout: header (stamp, frame_id), child_frame_id,
    then ``pose.pose`` (7 float64) and ``pose.covariance`` (36 float64), little- or
    big-endian XCDR1. None for anything unexpected (other encapsulations, short data,
    strings that are not UTF-8, values that are not finite or a zero quaternion), so that
    the generic decoder reads, and reports, that message instead.
    """
    header = _cdr_header(data)
    if header is None:
        return None
    order, stamp_ns, frame_id, end = header
    child = _cdr_string(data, end, order)
    if child is None:
        return None
    pos = _aligned(child[1], 8)
    if pos + 43 * 8 > len(data):
        return None
    values = np.frombuffer(data, dtype=f"{order}f8", count=43, offset=pos).astype(np.float64)
    quat = values[3:7]
    if not np.all(np.isfinite(values)):
        return None
    with np.errstate(over="ignore"):
        norm = float(np.linalg.norm(quat))
    if not (math.isfinite(norm) and norm > 1e-9):
        return None
    return PoseSample(
        stamp_ns=stamp_ns,
        frame_id=frame_name(frame_id),
        child_frame_id=frame_name(child[0]),
        position_xyz=values[:3],
        orientation_xyzw=quat / norm,
        covariance=values[7:].reshape(6, 6),
    )


def _pose_samples(recording: Recording, topic: str, msg_type: str) -> list[PoseSample]:
    """Every message of a pose topic as a :class:`PoseSample`, in log-time order.

    Odometry goes through :func:`odometry_from_cdr` when every message allows it; otherwise,
    and for the other pose types, through the recording's generic decoder.
    """
    if msg_type == ODOMETRY:
        fast = [odometry_from_cdr(m.data) for m in recording.raw_messages([topic])]
        if all(sample is not None for sample in fast):
            return [sample for sample in fast if sample is not None]
    samples: list[PoseSample] = []
    damaged: list[str] = []
    for m in recording.messages([topic]):
        try:
            samples.append(pose_sample(m.message, m.msg_type, topic))
        except RecordingError as err:
            damaged.append(str(err))
    if damaged and not samples:
        text = f"{topic}: none of its {len(damaged)} messages is readable (the first: {damaged[0]})"
        raise RecordingError(text)
    if damaged:
        recording.findings.append(
            warning(
                "pose_messages_skipped",
                f"{topic}: {len(damaged)} of {len(damaged) + len(samples)} messages skipped,"
                f" unreadable (the first: {damaged[0]})",
                topic,
                skipped=len(damaged),
                messages=len(damaged) + len(samples),
            )
        )
    return samples


def _one_frame(samples: list[PoseSample], attribute: str, topic: str, start_ns: int | None) -> str:
    names = [getattr(s, attribute) for s in samples]
    first = names[0]
    for sample, name in zip(samples, names, strict=True):
        if name != first:
            text = (
                f"{topic}: {attribute} changes from {first!r} to {name!r} at"
                f" {format_stamp(sample.stamp_ns, start_ns)}; a pose stream must keep one frame"
            )
            raise RecordingError(text)
    return str(first)


def read_pose_stream(
    recording: Recording,
    topic: str,
    *,
    child_frame_id: str | None = None,
    start_ns: int | None = None,
) -> Trajectory:
    """The :class:`Trajectory` of a pose topic, ordered by header stamp.

    Messages with a stamp already seen are dropped; the number dropped (a
    ``pose_stamps_repeated`` warning) and of messages out of stamp order (a
    ``pose_messages_unordered`` information) are added to ``recording.findings``.
    ``child_frame_id`` names the child frame for types without one (``PoseStamped``,
    ``PoseWithCovarianceStamped``), or overrides the odometry's. Covariances are kept when the
    type has them and any is nonzero. ``start_ns`` is the session start an error gives times
    from (None: outside a session, absolute stamps).
    """
    topic_info = recording.topics.get(topic)
    if topic_info is None or topic_info.msg_type not in POSE_TYPES:
        present = recording.topics_of_type(*POSE_TYPES)
        found = "missing" if topic_info is None else f"of type {topic_info.msg_type!r}"
        text = (
            f"pose topic {topic!r} is {found} in {recording.path}; pose topics present: {present}"
        )
        raise RecordingError(text)
    samples = _pose_samples(recording, topic, topic_info.msg_type)
    if not samples:
        text = f"pose topic {topic!r} in {recording.path} has no messages"
        raise RecordingError(text)
    stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
    unordered = int(np.count_nonzero(np.diff(stamps) < 0))
    order = np.argsort(stamps, kind="stable")
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = np.diff(stamps[order]) != 0
    ordered = [samples[i] for i in order[keep]]
    dropped = len(samples) - len(ordered)
    if unordered:
        recording.findings.append(
            info(
                "pose_messages_unordered",
                f"{topic}: {unordered} messages were out of header-stamp order; they were sorted",
                topic,
                messages=unordered,
            )
        )
    if dropped:
        recording.findings.append(
            warning(
                "pose_stamps_repeated",
                f"{topic}: {dropped} messages repeat an earlier header stamp and were dropped",
                topic,
                dropped=dropped,
            )
        )
    covariances = None
    if ordered[0].covariance is not None:
        stacked = np.stack([s.covariance for s in ordered if s.covariance is not None])
        covariances = stacked if np.any(stacked) else None
        unknown = int(np.count_nonzero(np.isnan(stacked[:, 0, 0])))
        if unknown:
            covariances = None
            recording.findings.append(
                info(
                    "pose_covariance_not_finite",
                    f"{topic}: {unknown} of {len(ordered)} messages give a covariance that is not"
                    " finite; the covariances are not used",
                    topic,
                    messages=unknown,
                    of=len(ordered),
                )
            )
    if child_frame_id is None:
        child_frame_id = _one_frame(ordered, "child_frame_id", topic, start_ns)
    return Trajectory(
        frame_id=_one_frame(ordered, "frame_id", topic, start_ns),
        child_frame_id=child_frame_id,
        stamps_ns=np.array([s.stamp_ns for s in ordered], dtype=np.int64),
        positions_xyz=np.stack([s.position_xyz for s in ordered]),
        orientations_quat_xyzw=np.stack([s.orientation_xyzw for s in ordered]),
        covariances=covariances,
    )


# --------------------------------------------------------------------------- detections


def _apriltag_detection(
    stamp_ns: int, camera: str, family: str, tag_id: int, corners_px: F64
) -> Detection:
    """A recorded tag's :class:`Detection`; ``corners_px`` (4, 2) already TL, TR, BR, BL."""
    return Detection(
        stamp_ns=stamp_ns,
        camera=camera,
        family="apriltag",
        landmark_id=str(tag_id),
        corners_px=corners_px,
        sigma_px=1.0,
        source=f"apriltag_msgs:{family}",
    )


def detections_from_apriltag(msg: object, topic: str, camera: str) -> list[Detection]:
    """The detections of an ``apriltag_msgs/AprilTagDetectionArray`` (apriltag_msgs 2.x).

    apriltag_msgs orders corners BL, BR, TR, TL (the images of (-s/2, -s/2), (s/2, -s/2),
    (s/2, s/2), (-s/2, s/2) in the tag frame); they are returned in :class:`Detection`'s
    order TL, TR, BR, BL. ``family`` is ``"apriltag"`` and ``source`` names the tag family.
    """
    stamp_ns = stamp_ns_of(_get(msg, "header", topic), topic)
    out: list[Detection] = []
    for i, det in enumerate(_get(msg, "detections", topic)):
        where = f"{topic} detections[{i}]"
        corners = list(_get(det, "corners", where))
        if len(corners) != 4:
            text = f"{where}: corners has {len(corners)} points, expected 4"
            raise RecordingError(text)
        recorded = np.array(
            [[float(_get(p, "x", where)), float(_get(p, "y", where))] for p in corners]
        )
        if not np.all(np.isfinite(recorded)):
            text = f"{where}: corners are not finite: {recorded.tolist()}"
            raise RecordingError(text)
        family = str(_get(det, "family", where))
        out.append(
            _apriltag_detection(
                stamp_ns, camera, family, int(_get(det, "id", where)), recorded[[3, 2, 1, 0]]
            )
        )
    return out


_APRILTAG_DOUBLES: Final = 2 + 8 + 9
"""float64 values per detection after its four 32-bit fields: centre, 4 corners, homography."""


_CORNERS: Final = {order: struct.Struct(f"{order}8d") for order in ("<", ">")}


def _apriltag_entry(data: bytes, pos: int, order: str) -> tuple[str, int, F64, int] | None:
    """Family, id and corners (4, 2, TL TR BR BL) of the detection at ``pos``, and its end."""
    family = _cdr_string(data, pos, order)
    if family is None:
        return None
    pos = _aligned(family[1], 4)
    end = _aligned(pos + 16, 8) + 8 * _APRILTAG_DOUBLES
    if end > len(data):
        return None
    (tag_id,) = struct.unpack_from(f"{order}i", data, pos)
    # x, y of BL, BR, TR, TL after the centre
    c = _CORNERS[order].unpack_from(data, end - 8 * (_APRILTAG_DOUBLES - 2))
    if not all(map(math.isfinite, c)):
        return None
    corners = np.array([[c[6], c[7]], [c[4], c[5]], [c[2], c[3]], [c[0], c[1]]])
    return family[0], int(tag_id), corners, end


def apriltag_detections_from_cdr(data: bytes, camera: str) -> list[Detection] | None:
    """:func:`detections_from_apriltag` read straight from a message's CDR bytes.

    A fast path, past the generic decoder (``docs/performance.md``, "Reading recordings"),
    for apriltag_msgs 2.x's fixed layout, little- or big-endian XCDR1: header, then per
    detection family (string), id, hamming (int32), goodness, decision_margin (float32),
    centre and corners (float64 x, y) and homography (9 float64). The message must end where
    that layout ends. None for anything else (other encapsulations or layouts, strings that
    are not UTF-8, corners that are not finite), so that the generic decoder reads, and
    reports, that message instead.
    """
    header = _cdr_header(data)
    if header is None:
        return None
    order, stamp_ns, _, end = header
    pos = _aligned(end, 4)
    if pos + 4 > len(data):
        return None
    (count,) = struct.unpack_from(f"{order}I", data, pos)
    pos += 4
    out: list[Detection] = []
    for _ in range(count):
        entry = _apriltag_entry(data, pos, order)
        if entry is None:
            return None
        family, tag_id, corners, pos = entry
        out.append(_apriltag_detection(stamp_ns, camera, family, tag_id, corners))
    return out if pos == len(data) else None


class RecordedFrame(NamedTuple):
    """The detections of one recorded detection message, or why it cannot be used."""

    topic: str
    detections: list[Detection] | RecordingError


def recorded_frames(
    recording: Recording,
    cameras: dict[str, str],
    *,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[RecordedFrame]:
    """The detection messages of the topics of ``cameras`` (topic -> camera), in log order.

    Messages are read through :func:`apriltag_detections_from_cdr`; from the first it cannot
    read on, through the generic decoder and :func:`detections_from_apriltag`, whose errors
    come back in place of the detections. Only log times in ``[start_ns, end_ns)`` are read.
    """
    topics = list(cameras)
    bounds = {"start_ns": start_ns, "end_ns": end_ns}
    for k, raw in enumerate(recording.raw_messages(topics, **bounds)):
        found = apriltag_detections_from_cdr(raw.data, cameras[raw.topic])
        if found is None:
            for m in itertools.islice(recording.messages(topics, **bounds), k, None):
                try:
                    yield RecordedFrame(
                        m.topic, detections_from_apriltag(m.message, m.topic, cameras[m.topic])
                    )
                except RecordingError as err:
                    yield RecordedFrame(m.topic, err)
            return
        yield RecordedFrame(raw.topic, found)
