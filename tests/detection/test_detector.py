"""The detection front end: frames, rejections with reasons, recordings and outputs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from qrgraph.commands.detect import run_detect
from qrgraph.detection.frame import CUT_BY_BORDER, check_views, detect_frame
from qrgraph.detection.records import read_detections_jsonl
from qrgraph.detection.stream import detect_recording
from qrgraph.errors import OutputError, QrgraphError
from qrgraph.io.recording import open_recording
from qrgraph.io.ros import detections_from_apriltag
from qrgraph.io.session import discover
from qrgraph.io.writer import RecordingWriter
from qrgraph.sim.render import label_view, qr_label_texture
from qrgraph.types import Detection

from .conftest import Code, code_pose, render_frame, render_rays

DATA = Path(__file__).parents[1] / "data"
T0 = 1_700_000_000_000_000_000
GOOD_A = '{"id": 7, "x": 4.0, "y": 2.0, "z": 0.8, "yaw": 90, "size": 0.1}'
GOOD_B = "{id: 8; position x: 40; position y: 20; part: 1; size: 10 cm}"
CONFLICT_A = '{"id": 7, "x": 5.0, "size": 0.1}'  # id 7 again, another position
ABSURD = '{"id": 9, "size": 50}'


def _two_codes(a: str, b: str, seed: int):
    return render_frame(
        [
            Code(a, 0.1, code_pose(roll_deg=20, yaw_deg=20, t=(-0.065, 0.0, 0.27))),
            Code(b, 0.1, code_pose(roll_deg=-160, pitch_deg=25, t=(0.07, 0.005, 0.27))),
        ],
        seed=seed,
        width=480,
        height=320,
    )


def test_frame_gives_both_codes_with_ids_and_sigmas():
    frame = _two_codes(GOOD_A, GOOD_B, seed=1)
    result = detect_frame(frame.image, stamp_ns=5, camera="cam", calibration=frame.calibration)
    assert result.codes_found == 2
    assert result.rejections == ()
    by_id = {d.landmark_id: d for d in result.detections}
    assert sorted(by_id) == ["7", "8"]
    for det, view in ((by_id["7"], frame.views[0]), (by_id["8"], frame.views[1])):
        assert det.family == "qr"
        assert det.stamp_ns == 5
        assert det.camera == "cam"
        assert det.source == "zxing"
        assert 0.0 < det.sigma_px < 0.5
        assert np.linalg.norm(det.corners_px - view.corners_px, axis=1).max() < 0.25
    assert by_id["7"].payload == GOOD_A.encode()


def test_sigma_follows_the_corner_error_of_small_codes():
    # One code rendered at 2.3 and 4.4 px per module, turned and shifted: the corner error
    # grows toward 2 px per module (here 0.053 against 0.025 px RMS), and so must sigma_px,
    # or the graph weighs the small codes' corners as if they were as good as the large ones'.
    normalized: dict[str, list[float]] = {"small": [], "large": []}
    sigmas: dict[str, list[float]] = {"small": [], "large": []}
    for seed in range(12):
        for name, z_m in (("small", 0.46), ("large", 0.23)):
            t = (0.01 * (seed % 4 - 1.5), 0.008 * (seed % 3 - 1), z_m)
            pose = code_pose(roll_deg=30 * seed, yaw_deg=15 * (seed % 3 - 1), t=t)
            frame = render_frame([Code("LM-3", 0.1, pose)], seed=seed)
            found = detect_frame(
                frame.image, stamp_ns=0, camera="cam", calibration=frame.calibration
            )
            (det,) = found.detections
            error = det.corners_px - frame.views[0].corners_px
            normalized[name].append(float(np.sqrt(np.mean(error**2))) / det.sigma_px)
            sigmas[name].append(det.sigma_px)
    assert np.median(sigmas["small"]) > 2.0 * np.median(sigmas["large"])
    small, large = (float(np.sqrt(np.mean(np.square(normalized[k])))) for k in ("small", "large"))
    assert small < 1.5
    assert small < 2.0 * large


def test_bad_payload_is_counted_never_raised():
    frame = _two_codes(GOOD_A, ABSURD, seed=2)
    result = detect_frame(frame.image, stamp_ns=0, camera="cam")
    assert [d.landmark_id for d in result.detections] == ["7"]
    (rejection,) = result.rejections
    assert (rejection.kind, rejection.reason) == ("payload", "size out of range")
    assert rejection.payload == ABSURD.encode()
    assert "50" in rejection.detail


def test_code_cut_by_the_image_border_is_kept_only_for_its_payload():
    frame = render_frame([Code("LM-3", 0.1, code_pose(roll_deg=5, t=(0.0, 0.0, 0.3)))], seed=3)
    truth = frame.views[0].corners_px
    # crop so that the image ends just inside the code's right edge
    right = int(truth[:, 0].max()) - 1
    cropped = np.ascontiguousarray(frame.image[:, : right + 1])
    whole = detect_frame(frame.image, stamp_ns=0, camera="c")
    assert len(whole.detections) == 1
    cut = detect_frame(cropped, stamp_ns=0, camera="c", decoder="zbar")
    assert cut.rejections == ()
    for det in cut.detections:  # kept for its payload; its view fails the graph's gate
        assert det.landmark_id == "LM-3"
        assert det.sigma_px > 5.0
        assert check_views(det.corners_px[None], cropped.shape)[0] is not None


def _square(centre: tuple[float, float], roll_deg: float, edge_px: float = 60.0) -> np.ndarray:
    """Corners TL, TR, BR, BL (4, 2) of a square turned clockwise on screen by ``roll_deg``."""
    a = np.radians(roll_deg)
    axes = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # x right, y down
    unit = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * edge_px / 2
    return np.asarray(centre) + unit @ axes


def test_a_corner_near_the_border_is_kept_only_where_its_edges_cross_the_border_steeply():
    """Within a pixel of the image edge a corner stays usable when both edges meeting at it
    cross the image edge steeply; an edge running along the image edge, or a corner outside
    the image, cuts the view."""
    shape = (240, 320)
    step = np.array([1.0, 0.0])
    steep = _square((0.0, 0.0), 30.0)
    steep += (319.2 - steep[:, 0].max(), 120.0)  # 0.3 px inside the image, 30 deg edges
    along = _square((0.0, 0.0), 5.0)
    along += (319.2 - along[:, 0].max(), 120.0)  # the same, but an edge 5 deg off the edge
    outside = steep + 0.5 * step  # 0.2 px outside the image
    inner = steep - step  # 1.3 px inside: clear whatever its edges
    found = check_views(np.stack([steep, along, outside, inner, along - step]), shape)
    assert [None if r is None else r[0] for r in found] == [
        None,
        CUT_BY_BORDER,
        CUT_BY_BORDER,
        None,
        None,
    ]


def _at_right_edge(roll_deg: float, gap_px: float, width: int = 320) -> Code:
    """A 10 cm code at 0.3 m whose rightmost corner lies ``gap_px`` inside the image."""
    rays = render_rays(width, 240)
    modules = qr_label_texture("LM-3", 0.1).modules
    lo, hi = 0.0, 0.3
    for _ in range(50):
        tx = 0.5 * (lo + hi)
        view = label_view(
            rays.calibration, code_pose(roll_deg=roll_deg, t=(tx, 0.0, 0.3)), 0.1, modules,
            r_limit=rays.fov_limit,
        )
        assert view is not None
        lo, hi = (tx, hi) if view.corners_px[:, 0].max() < width - 0.5 - gap_px else (lo, tx)
    return Code("LM-3", 0.1, code_pose(roll_deg=roll_deg, t=(lo, 0.0, 0.3)))


def test_a_code_touching_the_border_keeps_exact_corners_or_is_rejected():
    """A rendered code 0.6 px from the image edge with 30 deg edges is detected with its
    corners at the truth; turned 6 deg, its right edge runs along the image edge, where the
    fit would be pulled inward by about 0.4 px with a small sigma, so it is kept only for its
    payload: with a large sigma and corners that the graph's gate drops."""
    steep = render_frame([_at_right_edge(30.0, 0.6)], seed=3)
    kept = detect_frame(steep.image, stamp_ns=0, camera="c", calibration=steep.calibration)
    assert len(kept.detections) == 1
    error = np.linalg.norm(kept.detections[0].corners_px - steep.views[0].corners_px, axis=1)
    assert error.max() < 0.1
    along = render_frame([_at_right_edge(6.0, 0.2)], seed=3)
    cut = detect_frame(along.image, stamp_ns=0, camera="c", calibration=along.calibration)
    assert cut.rejections == ()
    (det,) = cut.detections
    assert det.sigma_px > 5.0
    assert not cut.qualities[0].refined
    reason = check_views(det.corners_px[None], along.image.shape)[0]
    assert reason is not None
    assert reason[0] == CUT_BY_BORDER


def test_unknown_decoder_is_an_error():
    image = np.zeros((10, 10), dtype=np.uint8)
    with pytest.raises(QrgraphError, match=r"unknown decoder 'fast'; expected one of \['auto'"):
        detect_frame(image, stamp_ns=0, camera="c", decoder="fast")  # type: ignore[arg-type]


def _write_session(path: Path) -> dict[int, list[str]]:
    """Two image frames, a corrupt one, and a camera with only recorded detections."""
    frames = [_two_codes(GOOD_A, GOOD_B, seed=11), _two_codes(CONFLICT_A, ABSURD, seed=12)]
    tag = Detection(
        stamp_ns=T0 + 5,
        camera="cam1",
        family="36h11",
        landmark_id="42",
        corners_px=np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]]),
    )
    with RecordingWriter(path) as writer:
        writer.write_camera_info("/cam0/camera_info", T0, frames[0].calibration)
        for i, frame in enumerate(frames):
            writer.write_compressed_image(
                "/cam0/image_raw/compressed", T0 + i * 100, "cam", frame.image
            )
        writer.write(
            "/cam0/image_raw/compressed",
            "sensor_msgs/msg/CompressedImage",
            {
                "header": {"stamp": {"sec": T0 // 10**9, "nanosec": 300}, "frame_id": "cam"},
                "format": "jpeg",
                "data": b"\xff\xd8 not a jpeg",
            },
            T0 + 300,
        )
        writer.write_apriltag_detections("/cam1/tags", T0 + 5, "cam1", [tag])
    return {0: ["7", "8"], 1: ["7"]}


def test_recording_streams_detections_and_counts_everything(tmp_path):
    path = tmp_path / "session.mcap"
    _write_session(path)
    report = run_detect(path, tmp_path / "out", progress=False)
    assert report.frames == 3  # two images and one detection message
    assert report.frames_skipped == {
        "cannot decode the 'jpeg' compressed image (N bytes); expected JPEG or PNG data": 1
    }
    assert report.codes_found == 4
    assert report.detections == 4  # 7 and 8, then 7 again; and tag 42
    assert report.recorded_detections == 1
    assert report.payload_rejections == {"size out of range": 1}
    assert report.quad_rejections == {}
    (conflict,) = report.conflicts
    assert conflict.landmark_id == "7"
    assert {conflict.first_payload, conflict.second_payload} == {
        GOOD_A.encode(),
        CONFLICT_A.encode(),
    }
    assert report.landmark_ids == ("42", "7", "8")

    jsonl = tmp_path / "out" / "detections.jsonl"
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert len(lines) == 4
    assert sorted(line["stamp_ns"] for line in lines) == [T0, T0, T0 + 5, T0 + 100]
    assert {line["family"] for line in lines} == {"qr", "apriltag"}
    back = read_detections_jsonl(jsonl)
    tags = [d for d in back if d.family == "apriltag"]
    assert [(d.camera, d.landmark_id) for d in tags] == [("cam1", "42")]
    assert tags[0].corners_px.tolist() == [[10, 10], [30, 10], [30, 30], [10, 30]]
    summary = json.loads((tmp_path / "out" / "detections.summary.json").read_text())
    assert summary["payload_rejections"] == {"size out of range": 1}
    assert summary["conflicts"][0]["landmark_id"] == "7"
    assert summary["decoder"] == "auto"

    with pytest.raises(OutputError, match=r"already holds \['detections.jsonl', 'detections.summ"):
        run_detect(path, tmp_path / "out", progress=False)
    again = run_detect(path, tmp_path / "out", force=True, decoder="zbar", progress=False)
    assert again.detections == 4
    assert {d.source for d in read_detections_jsonl(jsonl)} == {
        "zbar",
        "apriltag_msgs:36h11",
    }


@pytest.mark.slow
def test_two_workers_give_the_same_output(tmp_path):
    path = tmp_path / "session.mcap"
    _write_session(path)
    one = run_detect(path, tmp_path / "one", progress=False)
    two = run_detect(path, tmp_path / "two", progress=False, workers=2)
    assert (tmp_path / "one" / "detections.jsonl").read_bytes() == (
        tmp_path / "two" / "detections.jsonl"
    ).read_bytes()
    assert one.frames_skipped == two.frames_skipped
    assert one.payload_rejections == two.payload_rejections


def test_session_without_images_yields_the_recorded_detections():
    path = DATA / "tagslam" / "test_1" / "session.mcap"
    recording = open_recording(path)
    layout = discover(recording)
    found = list(detect_recording(recording, layout))
    expected = [
        det
        for camera in layout.cameras
        for m in recording.messages([camera.detection_topic])
        for det in detections_from_apriltag(m.message, m.topic, camera.name)
    ]
    assert len(found) == len(expected) > 100
    assert {d.family for d in found} == {"apriltag"}
    key = {(d.stamp_ns, d.camera, d.landmark_id): d.corners_px for d in expected}
    for det in found:
        assert np.array_equal(det.corners_px, key[(det.stamp_ns, det.camera, det.landmark_id)])


@pytest.mark.slow
def test_real_photos_auto_beats_each_single_decoder_and_is_never_wrong():
    photos = sorted((DATA / "qr_photos").glob("qrcode-*/*.png"))
    hits = {"auto": 0, "zbar": 0, "opencv": 0}
    for path in photos:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        want = path.with_suffix(".txt").read_bytes()
        from qrgraph.detection.decoders import decode  # noqa: PLC0415

        for decoder in hits:
            payloads = [c.payload for c in decode(gray, decoder)]  # type: ignore[arg-type]
            assert all(p == want for p in payloads), (path, decoder, payloads)
            hits[decoder] += want in payloads
    assert hits["auto"] > hits["zbar"]
    assert hits["auto"] > hits["opencv"]
    assert hits["auto"] >= 95, hits


def test_detector_on_real_photos_never_raises_nor_misreads():
    """The whole front end on every real photo (large codes filling the frame included):
    detections carry the expected payload, and the rest are rejections with reasons."""
    reasons: dict[str, int] = {}
    detected = 0
    for path in sorted((DATA / "qr_photos").glob("*/*.png")):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        result = detect_frame(gray, stamp_ns=0, camera="c")
        expected = path.with_suffix(".txt")
        if expected.exists():
            assert all(d.payload == expected.read_bytes() for d in result.detections), path
        detected += len(result.detections)
        for rejection in result.rejections:
            reasons[rejection.reason] = reasons.get(rejection.reason, 0) + 1
    assert detected >= 80
    assert reasons.get("control character in id", 0) == 13  # multi-line vCard payloads
