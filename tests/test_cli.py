"""The console script: help, versions and one-line errors with exit code 1."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from qrgraph import __version__
from qrgraph.api import audit, refine
from qrgraph.api.records import RefineOptions
from qrgraph.cli import build_parser, main
from qrgraph.commands.common import refine_options
from qrgraph.errors import QrgraphError
from qrgraph.evaluation.health import AuditSettings
from qrgraph.graph import motion, observations
from qrgraph.graph.motion import MotionPrior
from qrgraph.graph.observations import OdometryNoise
from qrgraph.graph.selfcal import SelfCalSettings
from qrgraph.graph.timeoffset import TimeOffsetSettings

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


def _help(command: str, capsys: pytest.CaptureFixture[str]) -> str:
    """``qrgraph COMMAND --help`` with its lines joined, as one paragraph."""
    with pytest.raises(SystemExit):
        main([command, "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_help_states_the_defaults_the_library_runs_with(
    capsys: pytest.CaptureFixture[str],
) -> None:
    noise, prior, selfcal = OdometryNoise(), MotionPrior(), SelfCalSettings()
    refine_help = _help("refine", capsys)
    for said in (
        (
            "Default: the growth of the odometry messages' covariance where it is sane, else"
            f" {noise.translation_floor_m:g} m + {100 * noise.translation_fraction:g} % of"
            " the step"
        ),
        (
            f"{noise.rotation_floor_rad:g} rad + {100 * noise.rotation_fraction:g} % of the"
            f" turn + {noise.rotation_per_m_rad:g} rad per metre of the step"
        ),
        "loosened where the codes show the odometry noisier",
        f"(m^2/s^3, default {prior.accel_psd_m2_s3:g})",
        f"(rad^2/s^3, default {prior.angular_accel_psd_rad2_s3:g})",
        f"fx, fy prior sigma (%, default {100 * selfcal.focal_sigma_rel:g})",
        f"cx, cy prior sigma (px, default {selfcal.principal_sigma_px:g})",
        f"distortion prior sigma (default {selfcal.distortion_sigma:g})",
        (
            f"(default {math.degrees(selfcal.extrinsic_rotation_sigma_rad):g}"
            f" {selfcal.extrinsic_translation_sigma_m:g})"
        ),
        f"(ms, default {TimeOffsetSettings().range_ms:g})",
        "robust loss (default huber)",
    ):
        assert said in refine_help
    thresholds = AuditSettings()
    audit_help = _help("audit", capsys)
    assert f"beyond {thresholds.moved_nsigma:g} sigma and this distance (default" in audit_help
    assert f"(default {thresholds.moved_min_m:g} m)" in audit_help
    assert f"exceeds this (default {thresholds.high_residual_px:g} px)" in audit_help
    assert "(default 0.01 s)" in _help("evaluate", capsys)  # qrgraph.evaluate's max_diff_s


def test_help_takes_its_numbers_from_the_records(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    wider = OdometryNoise(translation_floor_m=0.0037)
    monkeypatch.setattr(observations, "OdometryNoise", lambda: wider)
    looser = MotionPrior(accel_psd_m2_s3=0.25)
    monkeypatch.setattr(motion, "MotionPrior", lambda: looser)
    said = _help("refine", capsys)
    assert "else 0.0037 m + 2 % of the step" in said
    assert "(m^2/s^3, default 0.25)" in said


def test_flags_left_out_leave_the_records_defaults() -> None:
    flags = ["--refine-intrinsics", "--estimate-time-offset"]
    args = build_parser().parse_args(["refine", "x.mcap", "--out", "o", *flags])
    assert refine_options(args) == RefineOptions(
        selfcal=SelfCalSettings(intrinsics=True, extrinsics=False),
        time_offset=TimeOffsetSettings(),
    )
    args = build_parser().parse_args(["refine", "x.mcap", "--out", "o"])
    assert refine_options(args) == RefineOptions()


@pytest.mark.parametrize("command", ["refine", "audit"])
def test_the_command_line_reaches_the_provenance(
    command: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: dict[str, object] = {}

    def stop(*_: object, **kwargs: object) -> None:
        seen.update(kwargs)
        msg = "stopped"
        raise QrgraphError(msg)

    monkeypatch.setattr(refine, "refine", stop)
    monkeypatch.setattr(audit, "audit", stop)
    argv = [command, str(DEMO / "session.mcap"), "--out", str(tmp_path / "out"), "-q"]
    assert main(argv) == 1
    assert seen["command_line"] == ("qrgraph", *argv)


@pytest.mark.parametrize("command", ["refine", "audit"])
def test_a_run_that_fails_removes_the_out_folder_it_made(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-21 the failed run left an empty --out (and its parents) behind
    unseen = tmp_path / "unseen.json"
    unseen.write_text('{"landmarks": [{"id": "999", "size_m": 0.1}]}\n')
    out = tmp_path / "new" / "out"
    argv = [command, str(TAGSLAM_16 / "session.mcap"), "--map", str(unseen), "--out", str(out)]
    assert main(argv) == 1
    assert "none of its 1 landmarks is seen in the session" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["unseen.json"]


def test_a_dangling_symlink_out_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-21: "cannot create output folder OUT: File exists (OUT)"
    out = tmp_path / "out"
    out.symlink_to(tmp_path / "gone")
    assert main(["detect", str(TAGSLAM_16 / "session.mcap"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err == (
        f"qrgraph detect: error: output folder {out} is a symbolic link to {tmp_path / 'gone'},"
        " which does not exist; create that folder, or give another path\n"
    )


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS, errno.EDQUOT])
@pytest.mark.parametrize("cache", [False, True])
def test_a_full_disk_or_read_only_file_system_is_one_line(
    code: int,
    cache: bool,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # before 2026-12-21: an OSError traceback (errno 28, 30, 122), without the file's name
    def fail(*_: object) -> None:
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", fail)
    out = tmp_path / "out"
    argv = ["detect", str(TAGSLAM_16 / "session.mcap"), "--out", str(out)]
    assert main(argv if cache else [*argv, "--no-cache"]) == 1
    err = capsys.readouterr().err
    name = errno.errorcode[code]
    assert err.startswith(f"qrgraph detect: error: cannot write {out}")
    assert err.endswith(f": {os.strerror(code)} ({name})\n")
    assert err.count("\n") == 1
    if not cache:
        assert err.startswith(f"qrgraph detect: error: cannot write {out / 'detections.jsonl'}:")
        assert not out.exists()  # nothing was written, so the folder made for it is gone


def test_an_error_line_escapes_control_characters(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-21 the error line printed names as they were: ESC[2J cleared the terminal
    given = tmp_path / "map\x1b[2J.json"
    given.write_text("{}\n")
    argv = ["refine", str(TAGSLAM_16 / "session.mcap"), "--map", str(given), "--out", "o"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "map\\x1b[2J.json: holds no landmarks" in err
    assert "\x1b" not in err

