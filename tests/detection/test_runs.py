"""``qrgraph detect`` runs: outputs, image files in place of a recording, and the cache."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from qrgraph.api.detect import detect_outputs
from qrgraph.cli import main
from qrgraph.commands.detect import run_detect
from qrgraph.detection.cache import CACHE_DIR_NAME, cached_detections
from qrgraph.detection.images import find_images
from qrgraph.detection.records import read_detection_rows, read_detections_jsonl
from qrgraph.detection.stream import IMAGE_CAMERA, DetectSettings, detect_recording
from qrgraph.errors import OutputError, QrgraphError, RecordingError
from qrgraph.io.recording import open_recording
from qrgraph.io.session import discover
from qrgraph.io.writer import RecordingWriter
from qrgraph.sim.scene import make_calibration

from .conftest import Code, code_pose, render_frame

PHOTOS = Path(__file__).parents[1] / "data" / "qr_photos"
T0 = 1_700_000_000_000_000_000


def test_out_names_a_jsonl_file_or_a_folder(tmp_path):
    assert detect_outputs(tmp_path / "run.jsonl") == (
        tmp_path / "run.jsonl",
        tmp_path / "run.summary.json",
    )
    assert detect_outputs(tmp_path) == (
        tmp_path / "detections.jsonl",
        tmp_path / "detections.summary.json",
    )
    assert detect_outputs(tmp_path / "new")[0] == tmp_path / "new" / "detections.jsonl"
    with pytest.raises(
        OutputError, match=r"must be a .jsonl file or a folder, found suffix '.csv'"
    ):
        detect_outputs(tmp_path / "d.csv")


def test_a_folder_of_photos_gives_their_payloads(tmp_path):
    folder = PHOTOS / "qrcode-6"
    report = run_detect(folder, tmp_path / "d.jsonl", progress=False)
    images = find_images([folder])
    assert [p.name for p in images[:3]] == ["1.png", "2.png", "3.png"]  # natural order
    rows = read_detection_rows(tmp_path / "d.jsonl")
    assert len(rows) == report.detections == 15
    assert {row.detection.stamp_ns for row in rows} == set(range(15))
    for row in rows:
        det = row.detection
        assert det.camera == IMAGE_CAMERA
        assert det.source == str(images[det.stamp_ns])
        assert det.payload == Path(det.source).with_suffix(".txt").read_bytes()
        assert row.quality.decoder == "zxing"
    assert report.recording == str(folder)
    assert [f.kind for f in report.findings] == ["images_without_calibration"]
    summary = json.loads((tmp_path / "d.summary.json").read_text())
    assert summary["detections"] == 15
    assert summary["cached"] is False


def test_image_files_in_the_order_given_and_a_calibration_of_another_size(tmp_path):
    files = [PHOTOS / "qrcode-6" / "10.png", PHOTOS / "qrcode-6" / "2.png"]
    calibration = make_calibration("cam", width_px=1280, height_px=720, hfov_deg=60.0)
    report = run_detect(files, tmp_path, calibrations={"": calibration}, progress=False)
    found = read_detections_jsonl(tmp_path / "detections.jsonl")
    assert [(d.stamp_ns, Path(d.source).name) for d in found] == [(0, "10.png"), (1, "2.png")]
    (warning,) = report.findings
    assert (warning.kind, warning.data["images"]) == ("images_of_another_size", 2)
    assert warning.message.startswith("the calibration is 1280x720 but 2 images are not")


def test_unreadable_image_is_a_skipped_frame(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    (tmp_path / "in" / "sub").mkdir()
    shutil.copy(PHOTOS / "qrcode-6" / "1.png", tmp_path / "in" / "sub" / "1.png")
    (tmp_path / "in" / ".hidden").mkdir()
    shutil.copy(PHOTOS / "qrcode-6" / "2.png", tmp_path / "in" / ".hidden" / "2.png")
    report = run_detect(tmp_path / "in", tmp_path / "out", progress=False)
    assert report.frames == 1
    assert report.detections == 1
    assert report.frames_skipped == {"cannot decode its N bytes as PNG or JPEG": 1}


def test_bad_inputs_are_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(QrgraphError, match=r"folder .*empty holds no image \(.png, .jpg, .jpeg\)"):
        run_detect(tmp_path / "empty", tmp_path / "o", progress=False)
    with pytest.raises(FileNotFoundError, match=r"input .*nope.png does not exist"):
        run_detect([PHOTOS / "qrcode-6", tmp_path / "nope.png"], tmp_path / "o", progress=False)
    with pytest.raises(
        QrgraphError, match=r"input .*notes.txt is neither a recording nor an image"
    ):
        run_detect(tmp_path / "notes.txt", tmp_path / "o", progress=False)
    tagslam = PHOTOS.parent / "tagslam" / "test_1" / "session.mcap"
    with pytest.raises(QrgraphError, match=r"give one recording or only images, not both"):
        run_detect([tagslam, PHOTOS / "qrcode-6"], tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists()
    with pytest.raises(QrgraphError, match=r"unknown tag dictionaries \['tag99'\]"):
        run_detect(PHOTOS / "qrcode-6", tmp_path / "o", tags=["tag99"], progress=False)


def test_a_run_that_reads_nothing_is_an_error(tmp_path):
    # before 2026-12-20 (second session) both exited 0 with empty detections
    fake = tmp_path / "fake.png"
    fake.write_bytes(b"\x89PNG not really")
    with pytest.raises(RecordingError, match=r"no frame of .*fake.png could be read: all 1 were"):
        run_detect(fake, tmp_path / "o", progress=False)
    assert not (tmp_path / "o" / "detections.jsonl").exists()
    talker = PHOTOS.parent / "rosbag2" / "rosbag2_py" / "test" / "resources" / "mcap" / "talker"
    with pytest.raises(RecordingError, match=r"talker has no topic of images .* '/topic "):
        run_detect(talker, tmp_path / "bag", progress=False)
    assert not (tmp_path / "bag").exists()


def _session(path: Path) -> None:
    frame = render_frame(
        [Code('{"id": 7, "size": 0.1}', 0.1, code_pose(roll_deg=20, t=(0.0, 0.0, 0.3)))], seed=5
    )
    with RecordingWriter(path) as writer:
        writer.write_camera_info("/cam0/camera_info", T0, frame.calibration)
        for i in range(3):
            writer.write_compressed_image(
                "/cam0/image_raw/compressed", T0 + i * 100, "cam", frame.image
            )


def test_a_rerun_reads_the_cache_and_a_changed_setting_does_not(tmp_path):
    rec = tmp_path / "session.mcap"
    _session(rec)
    out = tmp_path / "out" / "d.jsonl"
    first = run_detect(rec, out, progress=False)
    first_text = out.read_text()
    assert not first.cached
    assert first.detections == 3
    (entry,) = (tmp_path / "out" / CACHE_DIR_NAME).glob("*.jsonl")

    second = run_detect(rec, out, force=True, progress=False)
    assert second.cached
    assert out.read_text() == first_text
    summary = json.loads((tmp_path / "out" / "d.summary.json").read_text())
    assert summary["cached"] is True
    expected = {k: v for k, v in first.to_json().items() if k not in {"cached", "elapsed_s"}}
    assert {k: v for k, v in summary.items() if k not in {"cached", "elapsed_s"}} == expected

    # proof that the second run did not detect: what the cache says is what comes out
    entry.write_text(entry.read_text().replace('"id":"7"', '"id":"from-cache"'))
    run_detect(rec, out, force=True, progress=False)
    assert {d.landmark_id for d in read_detections_jsonl(out)} == {"from-cache"}

    # a changed decoder, tag set or recording is a miss; so is --no-cache
    assert not run_detect(rec, out, force=True, decoder="zbar", progress=False).cached
    assert not run_detect(rec, out, force=True, tags=["tag36h11"], progress=False).cached
    assert run_detect(rec, out, force=True, tags=["tag36h11"], progress=False).cached
    os.utime(rec, ns=(rec.stat().st_atime_ns, rec.stat().st_mtime_ns + 1))
    assert run_detect(rec, out, force=True, progress=False).cached  # keyed on content, not time
    rec.write_bytes(rec.read_bytes())  # the same bytes: still the same recording
    assert run_detect(rec, out, force=True, progress=False).cached
    entry.unlink()  # the cache entry gone: detected again
    again = run_detect(rec, out, force=True, progress=False)
    assert not again.cached
    assert {d.landmark_id for d in read_detections_jsonl(out)} == {"7"}
    assert not run_detect(rec, out, force=True, cache=False, progress=False).cached


def test_a_damaged_cache_entry_is_detected_again(tmp_path):
    rec = tmp_path / "session.mcap"
    _session(rec)
    run_detect(rec, tmp_path, progress=False)
    (entry,) = (tmp_path / CACHE_DIR_NAME).glob("*.jsonl")
    entry.write_text('{"stamp_ns": "broken"\n')
    report = run_detect(rec, tmp_path, force=True, progress=False)
    assert not report.cached
    assert report.detections == 3
    assert run_detect(rec, tmp_path, force=True, progress=False).cached


def test_cached_detections_for_the_solver(tmp_path):
    rec = tmp_path / "session.mcap"
    _session(rec)
    recording = open_recording(rec)
    layout = discover(recording)
    direct = list(detect_recording(recording, layout))
    cache_dir = tmp_path / "cache"
    settings = DetectSettings(decoder="auto")
    first = cached_detections(recording, layout, settings, cache_dir)
    second = cached_detections(recording, layout, settings, cache_dir)
    assert len(list(cache_dir.glob("*.report.json"))) == 1
    for a, b, c in zip(direct, first, second, strict=True):
        assert a.landmark_id == b.landmark_id == c.landmark_id == "7"
        assert np.array_equal(a.corners_px, b.corners_px)
        assert np.array_equal(b.corners_px, c.corners_px)
        assert a.payload == c.payload
    with pytest.raises(QrgraphError, match=r"unknown decoder 'fast'"):
        DetectSettings(decoder="fast")  # type: ignore[arg-type]


def test_cli_detect_on_photos_with_tags(tmp_path, capsys):
    out = tmp_path / "d.jsonl"
    args = ["detect", str(PHOTOS / "qrcode-6"), "--out", str(out), "--tags", "tag36h11"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out} and {tmp_path / 'd.summary.json'}" in printed
    assert json.loads((tmp_path / "d.summary.json").read_text())["tags"] == ["tag36h11"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "qrgraph detect: error:" in err
    assert "already holds ['d.jsonl', 'd.summary.json']" in err
    assert main([*args, "--force"]) == 0
    assert "(from the cache)" in capsys.readouterr().out
