"""ROS camera_info YAML files: the ``camera_calibration`` format that ROS camera drivers load.

Such a file holds ``image_width``, ``image_height``, ``camera_name``, ``camera_matrix``,
``distortion_model``, ``distortion_coefficients``, ``rectification_matrix`` and
``projection_matrix``, each matrix as ``{rows, cols, data}``. The file names no tf frame, so
the caller says which ``frame_id`` the calibration belongs to.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from qrgraph.errors import CalibrationError, shorten
from qrgraph.geometry import DISTORTION_MODELS
from qrgraph.io.atomic import atomic_write_text
from qrgraph.types import CameraCalibration

if TYPE_CHECKING:
    from pathlib import Path

_COEFFICIENTS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}


def _matrix(doc: dict[str, Any], key: str, shape: tuple[int, int], path: Path) -> np.ndarray:
    entry = doc.get(key)
    data = entry.get("data") if isinstance(entry, dict) else None
    if not isinstance(data, list):
        msg = f"{path}: {key} must be a mapping with a 'data' list, found {shorten(repr(entry))}"
        raise CalibrationError(msg)
    try:
        values = np.array([float(v) for v in data], dtype=np.float64)
    except (TypeError, ValueError) as err:
        msg = f"{path}: {key}.data must be numbers, found {shorten(repr(data))}"
        raise CalibrationError(msg) from err
    if values.size != shape[0] * shape[1] or not np.isfinite(values).all():
        msg = (
            f"{path}: {key} must hold {shape[0]}x{shape[1]} finite numbers, found"
            f" {shorten(repr(data))}"
        )
        raise CalibrationError(msg)
    return values.reshape(shape)


def _read_yaml(path: Path) -> object:
    """The YAML document at ``path``, or a CalibrationError saying why it cannot be read."""
    try:
        return yaml.safe_load(path.read_bytes().decode("utf-8-sig"))
    except UnicodeDecodeError as err:
        msg = f"{path}: a camera_info YAML must be UTF-8 text ({err})"
        raise CalibrationError(msg) from err
    except yaml.YAMLError as err:
        msg = f"{path}: not valid YAML ({err})"
        raise CalibrationError(msg) from err
    except RecursionError as err:
        msg = f"{path}: nested too deeply to read; expected a ROS camera_info YAML mapping"
        raise CalibrationError(msg) from err


def load_camera_info_yaml(path: Path, *, frame_id: str = "") -> CameraCalibration:
    """Calibration from a ROS camera_info YAML; ``frame_id`` defaults to its camera_name."""
    doc = _read_yaml(path)
    if not isinstance(doc, dict):
        msg = f"{path}: expected a camera_info mapping, found {type(doc).__name__}"
        raise CalibrationError(msg)
    missing = [k for k in ("image_width", "image_height", "camera_matrix") if k not in doc]
    if missing:
        msg = f"{path}: missing {missing}; a ROS camera_info YAML has image_width, image_height,"
        msg += " camera_matrix, distortion_model and distortion_coefficients"
        raise CalibrationError(msg)
    model = str(doc.get("distortion_model", "plumb_bob"))
    if model not in DISTORTION_MODELS:
        msg = f"{path}: distortion_model {shorten(model)!r} is not one of {list(DISTORTION_MODELS)}"
        raise CalibrationError(msg)
    K = _matrix(doc, "camera_matrix", (3, 3), path)
    d_entry = doc.get("distortion_coefficients", {"data": []})
    count = len(d_entry.get("data", [])) if isinstance(d_entry, dict) else -1
    D = _matrix(doc, "distortion_coefficients", (1, max(count, 0)), path).ravel()
    if D.size > _COEFFICIENTS[model] and np.any(D[_COEFFICIENTS[model] :]):
        msg = f"{path}: {model} takes {_COEFFICIENTS[model]} coefficients, found {D.size}"
        raise CalibrationError(msg)
    D_full = np.zeros(_COEFFICIENTS[model])
    D_full[: min(D.size, D_full.size)] = D[: D_full.size]
    for key in ("image_width", "image_height"):
        if isinstance(doc[key], bool) or not isinstance(doc[key], int):
            msg = f"{path}: {key} must be a whole number of pixels, found {shorten(repr(doc[key]))}"
            raise CalibrationError(msg)
    try:
        width, height = int(doc["image_width"]), int(doc["image_height"])
        return CameraCalibration(
            frame_id=frame_id or str(doc.get("camera_name", "")),
            width_px=width,
            height_px=height,
            K=K,
            distortion_model=model,
            D=D_full,
        )
    except (TypeError, ValueError) as err:
        msg = f"{path}: {err}"
        raise CalibrationError(msg) from err


def _yaml_matrix(values: np.ndarray) -> dict[str, Any]:
    rows, cols = values.shape
    return {"rows": rows, "cols": cols, "data": [float(v) for v in values.ravel()]}


def camera_info_yaml(calibration: CameraCalibration, camera_name: str) -> str:
    """Text of a ROS camera_info YAML for an unrectified camera (R = I, P = [K | 0])."""
    P = np.zeros((3, 4))
    P[:, :3] = calibration.K
    doc = {
        "image_width": calibration.width_px,
        "image_height": calibration.height_px,
        "camera_name": camera_name,
        "camera_matrix": _yaml_matrix(calibration.K),
        "distortion_model": calibration.distortion_model,
        "distortion_coefficients": _yaml_matrix(calibration.D.reshape(1, -1)),
        "rectification_matrix": _yaml_matrix(np.eye(3)),
        "projection_matrix": _yaml_matrix(P),
    }
    if not np.isfinite(calibration.K).all() or not np.isfinite(calibration.D).all():
        msg = f"camera {camera_name!r}: the calibration is not finite"
        raise CalibrationError(msg)
    return str(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def write_camera_info_yaml(path: Path, calibration: CameraCalibration, camera_name: str) -> None:
    """Write a ROS camera_info YAML atomically."""
    atomic_write_text(path, camera_info_yaml(calibration, camera_name))
