"""The library call: :func:`qrgraph.api.detect.detect` writes nothing until asked, then the
same detections file as ``qrgraph detect``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from qrgraph.api.detect import DetectResult, detect, open_inputs
from qrgraph.commands.detect import run_detect
from qrgraph.errors import OutputError

DEMO = Path(__file__).parents[2] / "recordings" / "demo" / "session.mcap"
TIMING = ("elapsed_s",)


def _rows(path: Path) -> list[dict[str, object]]:
    rows = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
    return [{k: v for k, v in row.items() if k not in TIMING} for row in rows]


def _summary(path: Path) -> dict[str, object]:
    summary = json.loads(path.read_text(encoding="utf-8"))
    return {k: v for k, v in summary.items() if k not in (*TIMING, "cached")}


@pytest.mark.slow
def test_detect_writes_nothing_until_write_then_what_the_command_writes(tmp_path, monkeypatch):
    here = tmp_path / "api"
    here.mkdir()
    monkeypatch.chdir(here)
    result = detect(DEMO)
    assert isinstance(result, DetectResult)
    assert list(here.iterdir()) == []
    assert not result.report.cached
    assert len(result.rows) == result.report.detections > 0
    assert result.to_json() == result.report.to_json()

    written = result.write(Path("out"))
    assert sorted(p.name for p in (here / "out").iterdir()) == [
        "detections.jsonl",
        "detections.summary.json",
    ]
    assert written == (Path("out/detections.jsonl"), Path("out/detections.summary.json"))
    with pytest.raises(OutputError, match="already holds"):
        result.write(Path("out"))
    result.write(Path("out"), force=True)

    command = tmp_path / "command"
    report = run_detect(DEMO, command, progress=False)
    assert _rows(here / "out" / "detections.jsonl") == _rows(command / "detections.jsonl")
    assert (here / "out" / "detections.jsonl").read_text() == result.jsonl
    assert _summary(here / "out" / "detections.summary.json") == _summary(
        command / "detections.summary.json"
    )
    assert report.detections == result.report.detections


def test_detect_takes_opened_inputs_without_opening_options():
    opened = open_inputs(DEMO)
    assert opened.frames > 0
    with pytest.raises(TypeError, match="open_inputs"):
        detect(opened, image_topics=["/camera/image_raw"])
