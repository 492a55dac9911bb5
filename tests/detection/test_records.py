"""The detections file: exact round trip, deliberate payload encodings, parsed fields, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qrgraph.detection.errors import DetectionsFileError
from qrgraph.detection.records import (
    DetectionRow,
    Quality,
    detection_json,
    detections_jsonl,
    payload_text,
    read_detection_rows,
    read_detections_jsonl,
)
from qrgraph.types import Detection

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
detections = st.builds(
    Detection,
    stamp_ns=st.integers(min_value=-(2**63), max_value=2**64),
    camera=st.text(max_size=8),
    family=st.sampled_from(["qr", "apriltag", "aruco"]),
    landmark_id=st.text(max_size=12),
    corners_px=st.lists(finite, min_size=8, max_size=8).map(
        lambda v: np.array(v, dtype=np.float64).reshape(4, 2)
    ),
    payload=st.none() | st.binary(max_size=40),
    sigma_px=finite,
    source=st.text(max_size=20),
)


def _same(a: Detection, b: Detection) -> bool:
    return (
        a.stamp_ns == b.stamp_ns
        and a.camera == b.camera
        and a.family == b.family
        and a.landmark_id == b.landmark_id
        and a.corners_px.dtype == b.corners_px.dtype
        and np.array_equal(a.corners_px, b.corners_px)
        and a.payload == b.payload
        and a.sigma_px == b.sigma_px
        and a.source == b.source
    )


@pytest.mark.slow
@settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(found=st.lists(detections, max_size=5))
def test_every_detection_field_reads_back_exactly(tmp_path, found):
    path = tmp_path / "d.jsonl"
    path.write_text(detections_jsonl(DetectionRow(d, Quality("zxing")) for d in found), "utf-8")
    back = read_detections_jsonl(path)
    assert len(back) == len(found)
    assert all(_same(a, b) for a, b in zip(found, back, strict=True))
    assert len(path.read_text("utf-8").splitlines()) == len(found)


def _det(payload: bytes | None, **kw) -> Detection:
    return Detection(
        stamp_ns=3,
        camera="cam0",
        family="qr",
        landmark_id="7",
        corners_px=np.array([[1.0, 2.0], [3.0, 2.0], [3.0, 4.0], [1.0, 4.0]]),
        payload=payload,
        **kw,
    )


def test_payloads_are_decoded_deliberately():
    assert payload_text("Grüße".encode()) == ("Grüße", "utf-8")
    assert payload_text(b"\xff\xfe7") == ("\xff\xfe7", "latin-1")
    row = detection_json(_det(b"\xff\xfe7"))
    assert (row["payload"], row["payload_encoding"]) == ("ÿþ7", "latin-1")
    assert detection_json(_det(None))["payload_encoding"] is None


def test_parsed_payload_fields_and_rejections_are_written():
    good = detection_json(
        _det(b'{"id": 7, "x": 4.0, "y": 2.0, "yaw": 90, "size": 0.14, "mount": "wall"}'),
        Quality("zxing", refined=True, px_per_module=3.123456, edge_rms_px=0.1),
    )
    assert {k: good[k] for k in ("kind", "size_m", "x_m", "y_m", "z_m", "mount")} == {
        "kind": "json",
        "size_m": 0.14,
        "x_m": 4.0,
        "y_m": 2.0,
        "z_m": None,
        "mount": "wall",
    }
    assert good["yaw_rad"] == pytest.approx(np.pi / 2)
    assert good["payload_error"] is None
    assert good["quality"] == {
        "sigma_px": 1.0,
        "refined": True,
        "px_per_module": 3.1235,
        "edge_rms_px": 0.1,
    }
    assert good["decoder"] == "zxing"
    bad = detection_json(_det(b'{"id": 9, "size": 50}'))
    assert bad["kind"] is None
    assert bad["size_m"] is None
    assert bad["payload_error"].startswith("size out of range: JSON field 'size' is 50")
    tag = detection_json(_det(None, source="apriltag_msgs:36h11"))
    assert (tag["kind"], tag["payload_error"], tag["decoder"]) == (
        None,
        None,
        "apriltag_msgs:36h11",
    )


def test_quality_reads_back_with_the_rows(tmp_path):
    path = tmp_path / "d.jsonl"
    quality = Quality("cv2.aruco:tag36h11", refined=True, px_per_module=12.5)
    path.write_text(detections_jsonl([DetectionRow(_det(None), quality)]), "utf-8")
    (row,) = read_detection_rows(path)
    assert row.quality == quality


def test_non_finite_corners_cannot_be_written():
    det = Detection(
        stamp_ns=0, camera="c", family="qr", landmark_id="1", corners_px=np.full((4, 2), np.nan)
    )
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        detections_jsonl([DetectionRow(det, Quality("zxing"))])


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("[1, 2]", r"d.jsonl:2: expected a JSON object, found list"),
        ("{not json", r"d.jsonl:2: not valid JSON \(Expecting property name"),
        ('{"stamp_ns": 1}', r"d.jsonl:2: missing \['camera', 'family', 'id', 'corners_px'"),
        ("STAMP", r"d.jsonl:2: 'stamp_ns' must be int, found '5'"),
        ("CORNERS", r"d.jsonl:2: 'corners_px' must be 4 \[x, y\] pairs of numbers"),
        ("ENCODING", r"d.jsonl:2: payload_encoding is 'utf-16', expected one of \['utf-8'"),
        ("LATIN", r"d.jsonl:2: payload is not latin-1 text"),
    ],
)
def test_malformed_lines_are_named(tmp_path, line, message):
    good = detection_json(_det(b"7"))
    variants = {
        "STAMP": {**good, "stamp_ns": "5"},
        "CORNERS": {**good, "corners_px": [[1, 2], [3, 4], [5, 6]]},
        "ENCODING": {**good, "payload_encoding": "utf-16"},
        "LATIN": {**good, "payload": "€", "payload_encoding": "latin-1"},
    }
    text = json.dumps(variants[line]) if line in variants else line
    path = tmp_path / "d.jsonl"
    path.write_text(json.dumps(good) + "\n" + text + "\n\n", "utf-8")
    with pytest.raises(DetectionsFileError, match=message):
        read_detections_jsonl(path)


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_detections_jsonl(tmp_path / "none.jsonl")
