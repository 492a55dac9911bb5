"""Resume: an interrupted detection run goes on from its journal instead of starting again.

The run is interrupted for real (KeyboardInterrupt raised from its progress callback, as
Ctrl-C would), on the demo recording; the resumed run must detect only the frames after the
last checkpoint and end with the same detections and counts as a run never interrupted.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from qrgraph.detection.cache import DetectRun, detect_cached, journal_path
from qrgraph.detection.stream import DetectSettings
from qrgraph.io.recording import open_recording
from qrgraph.io.session import discover
from qrgraph.types import of_kind

if TYPE_CHECKING:
    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout

pytestmark = pytest.mark.slow  # each test detects the demo recording once or twice

DEMO = Path(__file__).parents[2] / "recordings" / "demo" / "session.mcap"
FRAMES = 90


@pytest.fixture(scope="module")
def demo() -> tuple[Recording, SessionLayout, DetectRun]:
    """The demo recording, its layout, and its detections by a run without the cache."""
    recording = open_recording(DEMO)
    layout = discover(recording)
    return recording, layout, detect_cached(recording, layout, DetectSettings(), None)


def _checkpoints(cache_dir: Path) -> list[dict[str, object]]:
    journal = next(cache_dir.glob("*.journal.jsonl"))
    lines = [json.loads(line) for line in journal.read_text().splitlines()]
    return [line["checkpoint"] for line in lines if "checkpoint" in line]


def _interrupt(
    recording: Recording, layout: SessionLayout, cache_dir: Path, checkpoints: int
) -> None:
    """Run detection into ``cache_dir`` and interrupt it after ``checkpoints`` checkpoints."""

    def stop() -> None:
        time.sleep(0.02)  # a slower machine: at least 1.8 s for the 90 frames
        journals = list(cache_dir.glob("*.journal.jsonl"))
        if journals and journals[0].read_text().count('"checkpoint"') >= checkpoints:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        # one worker: frames are then read one at a time, between the checkpoints
        detect_cached(recording, layout, DetectSettings(), cache_dir, workers=1, on_frame=stop)
    assert not list(cache_dir.glob("*.report.json"))  # no entry: the run did not finish


def _resume(recording: Recording, layout: SessionLayout, cache_dir: Path) -> tuple[DetectRun, int]:
    """Run detection again; the run and the number of frames it read."""
    frames = 0

    def count() -> None:
        nonlocal frames
        frames += 1

    run = detect_cached(recording, layout, DetectSettings(), cache_dir, on_frame=count)
    return run, frames


def _same_as(run: DetectRun, reference: DetectRun) -> None:
    assert len(run.rows) == len(reference.rows)
    for a, b in zip(run.rows, reference.rows, strict=True):
        assert (a.detection.stamp_ns, a.detection.landmark_id) == (
            b.detection.stamp_ns,
            b.detection.landmark_id,
        )
        assert a.detection.corners_px == pytest.approx(b.detection.corners_px, abs=1e-3)
    for key in ("frames", "detections", "codes_found", "quad_rejections", "landmark_ids"):
        assert run.report.to_json()[key] == reference.report.to_json()[key]


def test_an_interrupted_run_resumes_after_its_last_checkpoint(
    tmp_path: Path, demo: tuple[Recording, SessionLayout, DetectRun]
) -> None:
    recording, layout, reference = demo
    _interrupt(recording, layout, tmp_path, checkpoints=1)
    done = int(_checkpoints(tmp_path)[-1]["done"])  # type: ignore[call-overload]
    assert 0 < done < FRAMES

    run, frames = _resume(recording, layout, tmp_path)
    assert frames == FRAMES - done  # the checkpointed frames are not detected again
    _same_as(run, reference)
    (resumed,) = of_kind(run.report.findings, "detection_resumed")
    assert resumed.data["frames"] == done
    assert not list(tmp_path.glob("*.journal.jsonl"))  # the entry is complete: journal gone
    cached, frames = _resume(recording, layout, tmp_path)
    assert cached.report.cached
    assert frames == 0


def test_a_cut_off_tail_is_dropped_counted_and_detected_again(
    tmp_path: Path, demo: tuple[Recording, SessionLayout, DetectRun]
) -> None:
    recording, layout, reference = demo
    _interrupt(recording, layout, tmp_path, checkpoints=2)
    marks = _checkpoints(tmp_path)
    journal = next(tmp_path.glob("*.journal.jsonl"))
    data = journal.read_bytes()
    last = data.rindex(b'{"checkpoint"')
    cut = last + 25  # mid-line, inside the last checkpoint, as a power cut would leave it
    journal.write_bytes(data[:cut])
    previous = data.rindex(b'{"checkpoint"', 0, last)
    kept_end = data.index(b"\n", previous) + 1

    run, frames = _resume(recording, layout, tmp_path)
    done = int(marks[-2]["done"])  # type: ignore[call-overload]
    assert frames == FRAMES - done
    _same_as(run, reference)
    note = of_kind(run.report.findings, "detection_resumed")[0].message
    assert f"after {done} frames" in note
    assert f"dropped {cut - kept_end} bytes written after its last checkpoint" in note


@pytest.mark.parametrize("damage", ["other key", "not json", "bad checkpoint"])
def test_a_journal_that_does_not_validate_is_started_afresh(
    damage: str, tmp_path: Path, demo: tuple[Recording, SessionLayout, DetectRun]
) -> None:
    recording, layout, reference = demo
    _interrupt(recording, layout, tmp_path, checkpoints=1)
    journal = next(tmp_path.glob("*.journal.jsonl"))
    lines = journal.read_text().splitlines(keepends=True)
    if damage == "other key":
        lines[0] = json.dumps({"journal": "0" * 32, "format": 1}) + "\n"
    elif damage == "not json":
        lines[0] = "\x00garbage\n"
    else:  # a checkpoint whose row count does not match the rows before it
        k = next(i for i, line in enumerate(lines) if line.startswith('{"checkpoint"'))
        mark = json.loads(lines[k])
        mark["checkpoint"]["rows"] += 1
        lines[k] = json.dumps(mark) + "\n"
    journal.write_text("".join(lines))
    assert journal_path(tmp_path, journal.name.split(".")[0]) == journal

    run, frames = _resume(recording, layout, tmp_path)
    assert frames == FRAMES
    _same_as(run, reference)
    assert not of_kind(run.report.findings, "detection_resumed")
