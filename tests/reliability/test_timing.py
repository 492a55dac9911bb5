"""Time problems of sessions: late or early odometry, gaps, clock jumps, offsets, repeats."""

from __future__ import annotations

import io
import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.writer import Writer

from qrgraph.io.inspect import format_inspect, inspect_recording
from qrgraph.io.msgdefs import msgdef
from qrgraph.io.recording import Recording, open_recording
from qrgraph.io.ros import COMPRESSED_IMAGE, header_stamp_ns
from qrgraph.io.session import discover
from qrgraph.io.timing import TimingReport, check_timing
from qrgraph.io.writer import RecordingWriter, header_msg

ROOT = Path(__file__).parents[2]
DEMO = ROOT / "recordings" / "demo" / "session.mcap"
TAGSLAM_22 = ROOT / "tests" / "data" / "tagslam" / "test_22" / "session.mcap"
IMAGES = "/cam0/image_raw/compressed"
T0 = 1_700_000_000_000_000_000
MS = 1_000_000
PNG = cv2.imencode(".png", np.zeros((4, 4), dtype=np.uint8))[1].tobytes()


def _session(
    tmp_path: Path,
    image_stamps: list[int],
    odom_stamps: list[int],
    *,
    log_times: list[int] | None = None,
) -> Recording:
    """Images with these header stamps, logged at ``log_times`` (else at their stamps), and
    odometry logged at its stamps, with tf."""
    path = tmp_path / "s.mcap"
    logged = image_stamps if log_times is None else log_times
    with RecordingWriter(path) as w:
        w.write_tf(T0, [("base_link", "cam0", np.eye(4))], static=True)
        for stamp in odom_stamps:
            w.write_odometry("/odom", stamp, "odom", "base_link", np.eye(4))
        for stamp, log_time in zip(image_stamps, logged, strict=True):
            message = {"header": header_msg(stamp, "cam0"), "format": "png", "data": PNG}
            w.write(IMAGES, COMPRESSED_IMAGE, message, log_time)
    return open_recording(path)


def _found(report: TimingReport) -> list[tuple[str, str]]:
    """``(kind, subject)`` of each finding, which are all warnings."""
    assert all(f.severity == "warning" for f in report.findings)
    return [(f.kind, f.subject) for f in report.findings]


def _every(start_ms: int, end_ms: int, period_ms: int) -> list[int]:
    return [T0 + t * MS for t in range(start_ms, end_ms, period_ms)]


def test_the_demo_has_no_time_problems() -> None:
    recording = open_recording(DEMO)
    layout = discover(recording)
    start = time.perf_counter()
    report = check_timing(recording, layout)
    elapsed = time.perf_counter() - start
    assert report.ok, report.findings
    images = report.topic("/camera/image_raw/compressed")
    odom = report.topic("/odom")
    assert (images.role, images.message_count, images.unreadable) == ("images", 90, 0)
    assert (odom.role, odom.message_count) == ("odometry", 900)
    assert report.topic("/amcl_pose").role == "online poses"
    assert images.median_period_ns == pytest.approx(200 * MS, rel=0.01)
    assert odom.median_period_ns == pytest.approx(20 * MS, rel=0.01)
    assert images.log_offset_median_ns == 0
    (coverage,) = report.coverage
    assert (coverage.before, coverage.after, coverage.in_gaps, coverage.frame_count) == (
        0,
        0,
        0,
        90,
    )
    assert elapsed < 2.0  # header stamps only: no image is decoded
    assert json.loads(json.dumps(report.to_json()))["coverage"][0]["frame_count"] == 90


def test_tagslam_22_detections_against_its_odometry() -> None:
    recording = open_recording(TAGSLAM_22)
    report = check_timing(recording, discover(recording))
    tags, odom = report.topic("/cam0/tags"), report.topic("/odom")
    assert (tags.role, tags.message_count, odom.message_count) == ("detections", 115, 115)
    assert odom.gaps == ()
    assert tags.gaps == ((1609357296255149099, 1609357297495043191, 1239894092),)
    (coverage,) = report.coverage
    assert coverage.before_range_ns == (1609357294418400841, 1609357294418400841)
    assert coverage.after_range_ns == (1609357329731743097, 1609357329731743097)
    assert _found(report) == [
        ("stamp_gaps", "/cam0/tags"),
        ("odometry_starts_late", "/cam0/tags"),
        ("odometry_ends_early", "/cam0/tags"),
    ]
    gaps, late, early = report.findings
    assert gaps.data["gaps"] == 1
    assert gaps.data["longest_ns"] == 1239894092
    assert (late.data["odom_topic"], late.data["frames"], late.data["of"]) == ("/odom", 1, 115)
    assert (early.data["frames"], early.data["of"]) == (1, 115)


def test_late_and_early_odometry_counts_the_frames_outside_it(tmp_path: Path) -> None:
    recording = _session(tmp_path, _every(0, 10_000, 100), _every(2_000, 8_001, 20))
    report = check_timing(recording, discover(recording))
    (c,) = report.coverage
    assert (c.frame_count, c.before, c.after, c.in_gaps) == (100, 20, 19, 0)
    assert c.before_range_ns == (T0, T0 + 1_900 * MS)
    assert c.after_range_ns == (T0 + 8_100 * MS, T0 + 9_900 * MS)
    late, early = report.findings
    assert (late.kind, late.subject) == ("odometry_starts_late", IMAGES)
    assert report.start_ns == T0  # the first camera frame
    assert late.data == {
        "odom_topic": "/odom",
        "frames": 20,
        "of": 100,
        "late_ns": 2_000 * MS,
        "odom_start_ns": T0 + 2_000 * MS,
        "frames_range_ns": [T0, T0 + 1_900 * MS],
    }
    assert (early.kind, early.subject) == ("odometry_ends_early", IMAGES)
    assert early.data == {
        "odom_topic": "/odom",
        "frames": 19,
        "of": 100,
        "early_ns": 1_900 * MS,
        "odom_end_ns": T0 + 8_000 * MS,
        "frames_range_ns": [T0 + 8_100 * MS, T0 + 9_900 * MS],
    }
    assert late.message == (  # what the user reads: the frames before it, and when
        f"odometry /odom starts 2.000 s after the first frame of {IMAGES}: 20 of 100 frames"
        " (at t=0.000\u20131.900 s) are before it"
    )


def test_gaps_in_images_and_odometry_and_the_frames_in_them(tmp_path: Path) -> None:
    images = _every(0, 3_000, 100) + _every(5_000, 8_000, 100)  # 2.1 s without a frame
    odom = _every(0, 4_000, 20) + _every(6_000, 8_000, 20)  # 2.02 s without odometry
    recording = _session(tmp_path, images, odom)
    report = check_timing(recording, discover(recording))
    assert report.topic(IMAGES).gaps == ((T0 + 2_900 * MS, T0 + 5_000 * MS, 2_100 * MS),)
    assert report.topic("/odom").gaps == ((T0 + 3_980 * MS, T0 + 6_000 * MS, 2_020 * MS),)
    (c,) = report.coverage
    assert c.in_gaps == 10  # frames at 5.0 .. 5.9 s
    assert _found(report) == [
        ("stamp_gaps", IMAGES),
        ("stamp_gaps", "/odom"),
        ("frames_in_odometry_gaps", IMAGES),
    ]
    image_gaps, odom_gaps, in_gaps = report.findings
    assert image_gaps.data == {
        "role": "images",
        "gaps": 1,
        "longest_ns": 2_100 * MS,
        "median_period_ns": 100 * MS,
        "gap_factor": 5.0,
        "listed": [
            {"start_ns": T0 + 2_900 * MS, "end_ns": T0 + 5_000 * MS, "length_ns": 2_100 * MS}
        ],
    }
    assert image_gaps.message.endswith(": 2.100 s from t=2.900 s")
    assert (odom_gaps.data["role"], odom_gaps.data["longest_ns"]) == ("odometry", 2_020 * MS)
    assert in_gaps.data == {"odom_topic": "/odom", "frames": 10, "of": 60}
    # A looser factor sees no gap in the images.
    assert check_timing(recording, discover(recording), gap_factor=25).topic(IMAGES).gaps == ()


def test_clock_jumps_repeats_and_backward_steps_of_image_stamps(tmp_path: Path) -> None:
    stamps = _every(0, 2_000, 100)  # logged every 100 ms from T0
    stamps[8] = stamps[7]  # repeated
    stamps[12], stamps[13] = stamps[13], stamps[12]  # out of order by 100 ms
    stamps[15:] = [s + 5_000 * MS for s in stamps[15:]]  # the camera clock jumps 5 s ahead
    steady = _every(0, 2_000, 100)
    recording = _session(tmp_path, stamps, _every(0, 8_000, 20), log_times=steady)
    t = check_timing(recording, discover(recording)).topic(IMAGES)
    assert (t.duplicate_stamps, t.backward_steps) == (1, 1)
    (jump,) = t.clock_jumps
    assert jump == (T0 + 1_500 * MS, stamps[14], stamps[15], 5_100 * MS, 100 * MS)
    report = check_timing(recording, discover(recording))
    found = {f.kind: f for f in report.findings if f.subject == IMAGES}
    assert found["clock_jumps"].data == {
        "role": "images",
        "jumps": 1,
        "largest_ns": 5_000 * MS,
        "listed": [jump._asdict()],
    }
    assert found["stamps_backwards"].data == {"role": "images", "steps": 1}
    assert found["stamps_repeated"].data == {"role": "images", "messages": 1}
    assert found["clock_jumps"].message == (  # the stamps, and when
        f"images {IMAGES}: 1 clock jumps: header stamp t=1.400 s -> t=6.500 s (+5.100 s)"
        f" while log time moved 0.100 s, at log time {T0 // 10**9 + 1}.500000000 s"
    )


def test_a_backwards_clock_jump_and_a_dropout_seen_by_both_clocks(tmp_path: Path) -> None:
    stamps = _every(0, 1_000, 100) + _every(4_000, 5_000, 100)
    # Log time follows the stamps (a dropout: a gap, not a jump), except one message logged
    # 3 s late, whose stamp is therefore 3 s behind the log clock.
    late = stamps[3]
    logged = [s + (3_000 * MS if s == late else 0) for s in stamps]
    recording = _session(tmp_path, stamps, [], log_times=logged)
    t = check_timing(recording, discover(recording)).topic(IMAGES)
    assert t.gaps == ((T0 + 900 * MS, T0 + 4_000 * MS, 3_100 * MS),)
    # In log order the late stamp steps back 0.6 s while the log clock moves 2.4 s, then
    # forward 3.7 s while it moves 0.7 s: two jumps of the header clock against the log clock.
    assert [(j.step_ns, j.log_step_ns) for j in t.clock_jumps] == [
        (-600 * MS, 2_400 * MS),
        (3_700 * MS, 700 * MS),
    ]
    assert t.backward_steps == 1
    assert t.log_offset_median_ns == 0


def test_a_constant_clock_offset_is_reported(tmp_path: Path) -> None:
    stamps = _every(0, 2_000, 100)
    logged = [s + 2_500 * MS for s in stamps]
    recording = _session(tmp_path, stamps, _every(0, 2_000, 20), log_times=logged)
    report = check_timing(recording, discover(recording))
    t = report.topic(IMAGES)
    assert (t.log_offset_median_ns, t.log_offset_spread_ns) == (2_500 * MS, 0)
    assert t.clock_jumps == ()
    assert _found(report) == [("log_time_offset", IMAGES)]
    assert report.findings[0].data == {"role": "images", "median_ns": 2_500 * MS}


@settings(max_examples=100)
@given(sec=st.integers(0, 2**31 - 1), nanosec=st.integers(0, 999_999_999))
def test_header_stamps_read_from_cdr_match_the_decoder(sec: int, nanosec: int) -> None:
    stamp = sec * 1_000_000_000 + nanosec
    buffer = io.BytesIO()
    writer = Writer(buffer)
    schema = writer.register_msgdef(COMPRESSED_IMAGE, msgdef(COMPRESSED_IMAGE))
    message = {"header": header_msg(stamp, "cam0"), "format": "png", "data": b"\x01\x02"}
    writer.write_message("/c", schema, message, log_time=0, publish_time=0)
    writer.finish()
    buffer.seek(0)
    ((_, _, record),) = list(make_reader(buffer).iter_messages())
    assert header_stamp_ns(record.data) == stamp
    big = b"\x00\x00" + record.data[2:4] + record.data[4:8][::-1] + record.data[8:12][::-1]
    assert header_stamp_ns(big) == stamp


def test_unreadable_headers_are_none() -> None:
    assert header_stamp_ns(b"\x00\x01\x00\x00" + b"\x00" * 7) is None  # too short
    assert header_stamp_ns(b"\x00\x03\x00\x00" + b"\x00" * 8) is None  # parameter list
    assert header_stamp_ns(b"\x00\x01\x00\x00\x00\x00\x00\x00\x00\xca\x9a\x3b") is None  # 1e9 ns


# --------------------------------------------------------------------------- inspect


def test_inspect_shows_the_timing_and_the_damage(tmp_path: Path) -> None:
    path = tmp_path / "demo.mcap"
    shutil.copy(DEMO, path)
    data = bytearray(path.read_bytes())
    data[3_600_000:3_600_100] = bytes(100)  # the second chunk's zstd data
    path.write_bytes(bytes(data))
    report = inspect_recording(path)
    assert report.damage.chunks_skipped == 1
    assert report.damage.bytes_unreadable == 301_275
    assert report.timing is not None
    images = report.timing.topic("/camera/image_raw/compressed")
    assert images.message_count < 90
    text = format_inspect(report).splitlines()
    lost = report.damage.messages_lost
    assert f"damage: chunks skipped 1, messages lost {lost}, bytes unreadable 301275 (details" in (
        " ".join(text)
    )
    start = report.timing.start_ns
    assert start is not None
    assert start == images.first_stamp_ns  # the first camera frame
    assert (
        "time (header stamps; t= is seconds from the first camera frame,"
        f" {start // 10**9}.{start % 10**9:09d} s):"
    ) in text
    assert any(line.startswith("  /odom (odometry): ") for line in text)
    data_json = json.loads(json.dumps(report.to_json()))
    assert data_json["damage"]["chunks_skipped"] == 1
    assert data_json["damage"]["items"][0]["offset"] == 3_451_064
    assert data_json["timing"]["topics"][0]["role"] == "images"
    assert "warnings" not in data_json
    (chunk,) = [f for f in data_json["findings"] if f["kind"] == "damaged_chunk"]
    assert (chunk["severity"], chunk["subject"]) == ("warning", str(path))
    assert chunk["data"]["offset"] == 3_451_064
    assert "warnings:" in text
    assert f"  - {chunk['message']}" in text
    for finding in data_json["timing"]["findings"]:
        assert set(finding) >= {"kind", "severity", "message", "subject", "data"}
