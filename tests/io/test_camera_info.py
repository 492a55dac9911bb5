"""ROS camera_info YAML files: round trips and clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from qrgraph.errors import CalibrationError
from qrgraph.io.camera_info import load_camera_info_yaml, write_camera_info_yaml
from qrgraph.types import CameraCalibration

ROS_EXAMPLE = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [535.9, 0.0, 342.3, 0.0, 535.9, 235.6, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.266, -0.0386, 0.00178, -0.00028, 0.238]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [535.9, 0.0, 342.3, 0.0, 0.0, 535.9, 235.6, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def test_reads_the_ros_format(tmp_path: Path) -> None:
    path = tmp_path / "left.yaml"
    path.write_text(ROS_EXAMPLE)
    cal = load_camera_info_yaml(path)
    assert cal.frame_id == "narrow_stereo"
    assert (cal.width_px, cal.height_px, cal.distortion_model) == (640, 480, "plumb_bob")
    assert (cal.fx, cal.cx, cal.cy) == (535.9, 342.3, 235.6)
    assert cal.D[4] == 0.238
    assert load_camera_info_yaml(path, frame_id="cam0").frame_id == "cam0"


@pytest.mark.parametrize(
    ("model", "D"),
    [("plumb_bob", [0.1, -0.2, 0.001, 0.002, 0.03]),
     ("rational_polynomial", [0.1, -0.2, 0.001, 0.002, 0.03, 0.4, 0.05, 0.006]),
     ("equidistant", [0.01, -0.02, 0.003, -0.0004])],
)
def test_round_trip(tmp_path: Path, model: str, D: list[float]) -> None:
    cal = CameraCalibration(frame_id="cam", width_px=848, height_px=800,
                            K=np.array([[284.0, 0, 421.1], [0, 285.0, 400.5], [0, 0, 1]]),
                            distortion_model=model, D=np.array(D))
    path = tmp_path / "cam.yaml"
    write_camera_info_yaml(path, cal, "cam")
    back = load_camera_info_yaml(path)
    np.testing.assert_array_equal(back.K, cal.K)
    np.testing.assert_array_equal(back.D, cal.D)
    assert (back.width_px, back.height_px, back.distortion_model) == (848, 800, model)
    doc = yaml.safe_load(path.read_text())
    assert doc["projection_matrix"]["data"][:3] == [284.0, 0.0, 421.1]


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.pop("camera_matrix"), r"missing \['camera_matrix'\]"),
        (lambda d: d.update(distortion_model="kb8"), "distortion_model 'kb8' is not one of"),
        (lambda d: d["camera_matrix"].update(data=[1, 2]), "camera_matrix must hold 3x3"),
        (lambda d: d["camera_matrix"].update(data=["a"] * 9), "camera_matrix.data must be"),
        (lambda d: d.update(image_width=0), "image size 0x480"),
        (lambda d: d.update(image_height="480px"),
         "image_height must be a whole number of pixels, found '480px'"),
        (lambda d: d["distortion_coefficients"].update(data=[0.1] * 8),
         "plumb_bob takes 5 coefficients, found 8"),
    ],
)
def test_bad_files_are_named(tmp_path: Path, edit, match: str) -> None:
    doc = yaml.safe_load(ROS_EXAMPLE)
    edit(doc)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match=match):
        load_camera_info_yaml(path)


def test_not_a_mapping(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(CalibrationError, match="expected a camera_info mapping, found list"):
        load_camera_info_yaml(path)


def test_a_binary_file_is_named(tmp_path: Path) -> None:
    # before 2026-12-20 (second session): a UnicodeDecodeError traceback
    path = tmp_path / "image.yaml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(CalibrationError, match=r"image\.yaml: a camera_info YAML must be UTF-8"):
        load_camera_info_yaml(path)


def test_a_file_nested_too_deeply_is_named(tmp_path: Path) -> None:
    # before 2026-12-21: a RecursionError traceback
    path = tmp_path / "deep.yaml"
    path.write_text("[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(
        CalibrationError,
        match=r"deep\.yaml: nested too deeply to read; expected a ROS camera_info YAML mapping",
    ):
        load_camera_info_yaml(path)


def test_a_huge_matrix_is_quoted_shortened(tmp_path: Path) -> None:
    doc = yaml.safe_load(ROS_EXAMPLE)
    doc["camera_matrix"]["data"] = [1.0] * 100_000
    path = tmp_path / "huge.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match=r"camera_matrix must hold 3x3 finite numbers") as e:
        load_camera_info_yaml(path)
    assert len(str(e.value)) < 300
