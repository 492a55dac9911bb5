"""What a run tells about bad input: kept warnings on failure, bad stamps, odometry glitches.

Also the detection cache's key (the content of the files, not their mtime) and the
aggregation of repeated findings.
"""

from __future__ import annotations

import argparse
import os
import shutil
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from mcap.reader import make_reader

import qrgraph
from qrgraph.api.session import without_glitches
from qrgraph.cli import main
from qrgraph.commands.common import print_findings
from qrgraph.detection.cache import files_fingerprint
from qrgraph.errors import RecordingError
from qrgraph.io.writer import RecordingWriter, header_msg
from qrgraph.types import Trajectory, aggregate, of_kind, warning
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from collections.abc import Callable

ROOT = Path(__file__).parents[2]
DEMO = ROOT / "recordings" / "demo" / "session.mcap"


def _with_odometry_glitch(
    monkeypatch: pytest.MonkeyPatch, glitch: int, write: Callable[[], tuple[Path, Path]]
) -> tuple[Path, Path]:
    """What ``write()`` records, with the odometry message at ``glitch`` 1e9 m off in x."""
    write_odometry = RecordingWriter.write_odometry

    def with_glitch(self: RecordingWriter, topic: str, stamp_ns: int, *args: Any) -> None:
        frame_id, child, T = args
        if stamp_ns == glitch:
            T = np.array(T, dtype=np.float64)
            T[0, 3] = 1e9
        write_odometry(self, topic, stamp_ns, frame_id, child, T)

    with monkeypatch.context() as patch:
        patch.setattr(RecordingWriter, "write_odometry", with_glitch)
        return write()


def test_a_failed_refine_prints_the_damage_that_caused_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = bytearray(DEMO.read_bytes())
    with DEMO.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    first = min(c.chunk_start_offset for c in summary.chunk_indexes)
    struct.pack_into("<I", data, first + 9 + 24, 0x12345678)  # its CRC: /tf_static is lost
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(data)
    assert main(["refine", str(damaged), "--out", str(tmp_path / "out")]) == 1
    out, err = capsys.readouterr()
    assert "not in tf" in err
    assert "warning:" in out
    assert "chunk CRC is 0x" in out  # the damage, before the error it caused


def _swapping_writes(swapped: dict[int, int], monkeypatch: pytest.MonkeyPatch) -> None:
    """Recorded detections at log time ``t`` get the header stamp ``swapped.get(t, t)``."""
    write = RecordingWriter.write

    def write_swapped(
        self: RecordingWriter, topic: str, datatype: str, message: dict[str, Any], stamp_ns: int
    ) -> None:
        if topic == "/cam0/tags" and stamp_ns in swapped:
            frame_id = message["header"]["frame_id"]
            message = {**message, "header": header_msg(swapped[stamp_ns], frame_id)}
        write(self, topic, datatype, message, stamp_ns)

    monkeypatch.setattr(RecordingWriter, "write", write_swapped)


def test_image_stamps_that_run_backwards_are_dropped_and_counted_or_refused(
    tmp_path: Path,
    tag_session: Callable[..., tuple[Path, Path]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    problem, truth = synthetic_session(120, seed=5)
    stamps = problem.frame_stamps_ns.tolist()
    pairs = [(stamps[k], stamps[k + 1]) for k in range(10, 110, 10)]  # 10 pairs swapped
    swapped = dict(pairs) | {b: a for a, b in pairs}
    with monkeypatch.context() as patch:
        _swapping_writes(swapped, patch)
        recording, map_path = tag_session(tmp_path, problem, truth, problem.detections)
    result = qrgraph.refine(recording, map=map_path)
    (found,) = of_kind(result.findings, "image_stamps_backwards")
    assert found.severity == "warning"
    assert found.data == {"steps": 10, "dropped": 20, "frames": 120}
    assert not set(swapped) & set(result.trajectory.stamps_ns.tolist())
    assert len(result.trajectory.stamps_ns) == 100
    # every pair swapped: the stamps are no capture times at all, and refine refuses
    every = {stamps[k]: stamps[k + 1] for k in range(0, 120, 2)}
    every |= {b: a for a, b in every.items()}
    (tmp_path / "all").mkdir()
    with monkeypatch.context() as patch:
        _swapping_writes(every, patch)
        recording, map_path = tag_session(tmp_path / "all", problem, truth, problem.detections)
    with pytest.raises(RecordingError, match=r"header stamps go backwards 60 times .* 120 frames"):
        qrgraph.refine(recording, map=map_path)


def test_one_odometry_glitch_is_dropped_and_counted_not_the_whole_run(
    tmp_path: Path,
    tag_session: Callable[..., tuple[Path, Path]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    problem, truth = synthetic_session(120, seed=6)
    glitch = int(problem.frame_stamps_ns[60])
    recording, map_path = _with_odometry_glitch(
        monkeypatch, glitch, lambda: tag_session(tmp_path, problem, truth, problem.detections)
    )
    result = qrgraph.refine(recording, map=map_path)
    (found,) = of_kind(result.findings, "odometry_messages_dropped")
    assert found.subject == "/odom"
    assert found.data == {"dropped": 1, "messages": 120, "first_stamp_ns": glitch}
    assert result.session.odometry is not None
    assert glitch not in result.session.odometry.stamps_ns.tolist()
    error_m = np.linalg.norm(
        result.solution.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3], axis=1
    )
    assert float(np.median(error_m)) < 0.05


def test_messages_give_seconds_from_the_session_start_and_data_the_raw_stamps(
    tmp_path: Path,
    tag_session: Callable[..., tuple[Path, Path]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A recording stamped ~1.7e18 ns with an odometry glitch and one detection recorded twice.
    problem, truth = synthetic_session(120, seed=6)
    stamps = problem.frame_stamps_ns
    glitch = int(stamps[60])
    repeat = next(d for d in problem.detections if d.stamp_ns == int(stamps[30]))
    recording, map_path = _with_odometry_glitch(
        monkeypatch,
        glitch,
        lambda: tag_session(tmp_path, problem, truth, [*problem.detections, repeat]),
    )
    result = qrgraph.refine(recording, map=map_path)
    start = int(stamps[0])  # the first camera frame: the report's time axis starts there too
    assert start > 10**18
    assert result.problem.session_start_ns == start
    assert result.summary.to_json()["session_start_ns"] == start

    def said(stamp_ns: int) -> str:
        return f"t={(stamp_ns - start) / 1e9:.3f} s"

    (dropped,) = of_kind(result.findings, "odometry_messages_dropped")
    assert dropped.data["first_stamp_ns"] == glitch  # the raw stamp, for machines
    assert f"the first at {said(glitch)}, position" in dropped.message
    (twice,) = of_kind(result.findings, "repeated_detection")
    assert twice.data["stamp_ns"] == repeat.stamp_ns
    assert f"at {said(repeat.stamp_ns)}; the repeat was dropped" in twice.message
    for message in (dropped.message, twice.message):  # no raw stamp, in ns or in seconds
        assert str(start // 10**9) not in message


def _stream(x_m: np.ndarray) -> Trajectory:
    n = x_m.shape[0]
    positions = np.zeros((n, 3))
    positions[:, 0] = x_m
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    stamps = np.arange(n, dtype=np.int64) * 20_000_000  # 50 Hz
    return Trajectory(
        frame_id="odom",
        child_frame_id="base_link",
        stamps_ns=stamps,
        positions_xyz=positions,
        orientations_quat_xyzw=quats,
    )


def test_a_glitch_is_dropped_but_a_reset_is_kept() -> None:
    x = np.arange(900) * 0.01  # 0.5 m/s
    x[[100, 400, 401]] = [1e9, -5e3, -5e3]  # one glitch, and one of two messages
    findings: list[Any] = []
    kept = without_glitches(_stream(x), "/odom", findings)
    assert len(kept) == 897
    assert findings[0].data["dropped"] == 3
    reset = np.arange(900) * 0.01
    reset[500:] -= 4.0  # the odometry restarts 4 m back, and stays there
    findings = []
    assert len(without_glitches(_stream(reset), "/odom", findings)) == 900
    assert findings == []


def test_the_detection_cache_key_changes_with_the_content_not_the_mtime(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    shutil.copy(DEMO, path)
    before = files_fingerprint([path])
    stat = path.stat()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # another file of the same size
    path.write_bytes(data)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # touch -r
    assert path.stat().st_size == stat.st_size
    assert path.stat().st_mtime_ns == stat.st_mtime_ns
    assert files_fingerprint([path]) != before


def test_repeated_findings_are_aggregated(capsys: pytest.CaptureFixture[str]) -> None:
    repeated = [
        warning("duplicate_message", f"message {k} repeated", "/cam0", k=k) for k in range(40)
    ]
    other = warning("other", "something else")
    found = aggregate([repeated[0], other, *repeated[1:]], keep=5)
    assert [f.kind for f in found] == ["duplicate_message", "other"]
    one = found[0]
    assert one.data["count"] == 40
    assert one.data["examples"] == [f.to_json() for f in repeated[:5]]
    assert one.subject == "/cam0"
    assert "and 39 more" in one.message
    assert aggregate(repeated[:5]) == repeated[:5]
    print_findings(argparse.Namespace(quiet=False, verbose=False), [*repeated, other])
    lines = capsys.readouterr().out.splitlines()
    assert lines == [f"warning: {one.message}", "warning: something else"]
