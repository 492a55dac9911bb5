"""The console script: help, versions and one-line errors with exit code 1."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from qrgraph import __version__
from qrgraph.cli import main

DEMO = Path(__file__).parents[1] / "recordings" / "demo"
TAGSLAM_16 = Path(__file__).parent / "data" / "tagslam" / "test_16"


def test_help_lists_the_commands() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "qrgraph.cli", "--help"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    for command in ("inspect", "simulate"):
        assert command in out


@pytest.mark.parametrize(
    "command",
    ["inspect", "simulate", "detect", "calibrate", "evaluate", "refine", "baseline", "audit"],
)
def test_every_command_prints_its_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert f"usage: qrgraph {command}" in capsys.readouterr().out


def test_help_does_not_import_heavy_modules() -> None:
    code = (
        "import sys; from qrgraph.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('cv2', 'gtsam', 'mcap', 'pyzbar') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    ).stdout
    assert out.strip() == "[]"


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_missing_recording_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "nope.mcap"
    assert main(["inspect", str(missing)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "qrgraph inspect: error:" in err
    assert "nope.mcap" in err


def test_unknown_scenario_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["simulate", "--scenario", "no_such_scene", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "no_such_scene" in err
    assert "demo" in err  # the known names are listed
    assert not (tmp_path / "o").exists()


def test_a_negative_seed_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20: numpy's ValueError from its SeedSequence, as a traceback
    assert main(["simulate", "--seed", "-1", "--out", str(tmp_path / "o")]) == 1
    assert "the seed (--seed) must be a whole number of 0 or more, found -1" in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_a_closed_pipe_stops_the_printout_quietly() -> None:
    """``qrgraph inspect REC | head -1`` once head has gone: exit 141, no traceback."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the first line
    demo = DEMO / "session.mcap"
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "qrgraph.cli", "inspect", str(demo)],
            stdout=write_end,
            stderr=subprocess.PIPE,
            timeout=120,
            check=False,
        )
    finally:
        os.close(write_end)
    assert proc.returncode == 141
    assert b"Traceback" not in proc.stderr
    assert b"BrokenPipeError" not in proc.stderr


@pytest.mark.slow
def test_refine_prints_counts_and_warnings_then_the_files_summary_json_last(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    given = TAGSLAM_16 / "map.json"
    args = ["refine", str(TAGSLAM_16 / "session.mcap"), "--map", str(given), "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    lines = printed.splitlines()
    assert lines[0].startswith("refined 297 frames and 5 landmarks in map: ")
    assert lines[1] == f"map {given}: 1 landmarks listed, 1 seen"
    findings = json.loads((out / "summary.json").read_text())["findings"]
    warned = [f"warning: {f['message']}" for f in findings if f["severity"] == "warning"]
    assert warned  # the trajectory is held weakly
    assert [line for line in lines if line.startswith("warning: ")] == warned
    # information (the map's default size, frames seen ambiguously) is in summary.json only
    informed = [f["message"] for f in findings if f["severity"] == "info"]
    assert informed
    assert not [m for m in informed if m in printed]
    names = ("trajectory.tum", "landmarks.json", "refined.mcap", "report.html", "summary.json")
    assert lines[-len(names) :] == [f"wrote {out / name}" for name in names]


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--sigma-px", "0"], "--sigma-px must be a positive number of pixels, found 0.0"),
        (
            ["--estimate-time-offset", "--time-offset-range-ms", "0"],
            "range_ms (--time-offset-range-ms) must be a positive number, found 0.0",
        ),
        (
            ["--refine-extrinsics", "--focal-sigma-pct", "-1"],
            "focal_sigma_rel (--focal-sigma-pct / 100) must be a positive number, found -0.01",
        ),
        (
            ["--refine-extrinsics", "--extrinsic-sigmas", "0", "0.02"],
            "(--extrinsic-sigmas DEG) must be a positive number, found 0.0",
        ),
    ],
)
def test_impossible_numbers_are_refused_before_any_work(
    flags: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20: a traceback from numpy (range 0), or a solve into NaN sigmas that
    # failed only when summary.json was written (sigma 0)
    demo = DEMO / "session.mcap"
    assert main(["refine", str(demo), "--out", str(tmp_path / "out"), *flags]) == 1
    err = capsys.readouterr().err
    assert expected in err
    assert "Traceback" not in err
    assert not (tmp_path / "out" / "summary.json").exists()


@pytest.mark.parametrize(
    ("command", "flags", "expected"),
    [
        ("audit", ["--moved-min-m", "0"], "moved_min_m (--moved-min-m) must be a positive"),
        ("detect", ["--workers", "0"], "--workers: expected a whole number of 1 or more"),
    ],
)
def test_impossible_thresholds_and_counts_are_refused(
    command: str,
    flags: list[str],
    expected: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # before 2026-12-20 both ran: every label could be "moved", and 0 workers meant one
    demo = DEMO / "session.mcap"
    with pytest.raises(SystemExit) if command == "detect" else contextlib.nullcontext():
        assert main([command, str(demo), "--out", str(tmp_path / "out"), *flags]) == 1
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("command", "out"),
    [
        ("refine", "a_file"),
        ("baseline", "a_file/out"),
        ("detect", "a_file/detections.jsonl"),
        ("inspect", None),
        ("simulate", "a_file/sim"),
    ],
)
def test_an_output_folder_that_is_a_file_is_refused_before_any_work(
    command: str, out: str | None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20: a FileExistsError or NotADirectoryError traceback, for detect and
    # calibrate only after the whole run
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder\n")
    demo = DEMO / "session.mcap"
    args = {
        "inspect": ["inspect", str(demo), "--json", str(a_file / "inspect.json")],
        "simulate": ["simulate", "--duration-s", "1", "--out", str(tmp_path / str(out))],
    }.get(command, [command, str(demo), "--out", str(tmp_path / str(out))])
    assert main(args) == 1
    err = capsys.readouterr().err
    assert f"output folder {a_file}" in err
    assert "is a file" in err
    assert "Traceback" not in err
    assert a_file.read_text() == "not a folder\n"


def test_an_evaluate_plot_path_that_is_a_folder_is_refused_and_new_folders_are_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20: IsADirectoryError, or a FileNotFoundError naming a temporary file
    truth = DEMO / "truth" / "trajectory.tum"
    args = ["evaluate", str(truth), "--reference", str(truth), "--plot"]
    (tmp_path / "plot.png").mkdir()
    assert main([*args, str(tmp_path / "plot.png")]) == 1
    assert f"output file {tmp_path / 'plot.png'} is a folder" in capsys.readouterr().err
    assert main([*args, str(tmp_path / "new" / "plot.png")]) == 0
    assert (tmp_path / "new" / "plot.png").read_bytes().startswith(b"\x89PNG")


@pytest.mark.parametrize("command", ["refine", "baseline", "audit"])
@pytest.mark.parametrize(
    ("document", "expected"),
    [
        # before 2026-12-20 '{}' (the wrong file, say) ran as if --map had been left out
        ("{}", "holds no landmarks, no default_size_m"),
        # before 2026-12-20 (second session) its poses were taken as poses in 'map' unsaid
        (
            '{"frame": "odom", "landmarks": [{"id": "1", "size_m": 0.15}]}',
            "frame is 'odom', but a run takes the map's poses",
        ),
    ],
)
def test_a_map_that_would_mislead_is_refused_before_any_work(
    command: str, document: str, expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    given = tmp_path / "map.json"
    given.write_text(document + "\n")
    out = tmp_path / "out"
    assert main([command, str(DEMO / "session.mcap"), "--map", str(given), "--out", str(out)]) == 1
    assert f"{given}: {expected}" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("given", ["--map", "--camera-info", "estimate", "reference"])
def test_an_input_file_that_is_a_folder_is_one_line_naming_it(
    given: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20 (second session): an IsADirectoryError traceback
    folder = tmp_path / ("input.tum" if given in {"estimate", "reference"} else "input.yaml")
    folder.mkdir()
    truth = str(DEMO / "truth" / "trajectory.tum")
    refine = ["refine", str(DEMO / "session.mcap"), "--out", str(tmp_path / "o")]
    args = {
        "estimate": ["evaluate", str(folder), "--reference", truth],
        "reference": ["evaluate", truth, "--reference", str(folder)],
    }.get(given, [*refine, given, str(folder)])
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.endswith(f"error: {folder}: Is a directory\n")
    assert err.count("\n") == 1


@pytest.mark.parametrize(
    ("flag", "value", "expected"),
    [
        ("--image-delay-ms", "nan", "--image-delay-ms must be a finite number, found nan"),
        ("--info-k1-error", "inf", "--info-k1-error must be a finite number, found inf"),
        (
            "--info-fx-error-pct",
            "-100",
            "--info-fx-error-pct must be a finite number above -100, found -100.0",
        ),
    ],
)
def test_impossible_simulated_errors_are_refused(
    flag: str, value: str, expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-20 (second session): a traceback for nan and -100, and a CameraInfo
    # with k1 = inf written for inf
    out = tmp_path / "o"
    assert main(["simulate", "--duration-s", "1", "--out", str(out), flag, value]) == 1
    assert expected in capsys.readouterr().err
    assert not out.exists()
