"""Never lose data: interrupted runs leave no half-written file, and outputs need ``--force``.

Interrupts are real signals sent to ``qrgraph`` subprocesses: SIGINT (Ctrl-C) must end the
command with one line on stderr and exit code 130, SIGKILL (a crash) must leave every file
under its final name either complete or as it was before the run.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from qrgraph.api.detect import detect_outputs
from qrgraph.api.outputs import REFINE_OUTPUTS
from qrgraph.cli import EXIT_INTERRUPTED, main
from qrgraph.detection.records import read_detection_rows
from qrgraph.io.recording import open_recording
from qrgraph.io.tum import read_tum
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

ROOT = Path(__file__).parents[2]
DEMO = ROOT / "recordings" / "demo" / "session.mcap"
TAGSLAM = ROOT / "tests" / "data" / "tagslam" / "test_16"
CHESSBOARD = ROOT / "tests" / "data" / "calibration" / "opencv_chessboard"
TALKER = (
    ROOT / "tests" / "data" / "rosbag2" / "rosbag2_py" / "test" / "resources" / "mcap" / "talker"
)
CLI = "import sys; from qrgraph.cli import main; sys.exit(main())"


@pytest.fixture(autouse=True)
def _ctrl_c_not_ignored() -> Iterator[None]:
    """SIGINT handled as at a terminal, for the commands these tests start and interrupt.

    A shell that starts the tests in the background (``pytest &``) starts them with SIGINT
    ignored, and the commands would inherit that (Python keeps an ignored SIGINT ignored).
    """
    previous = signal.getsignal(signal.SIGINT)
    if previous == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if previous == signal.SIG_IGN:
        signal.signal(signal.SIGINT, previous)


def start(*args: str | Path) -> subprocess.Popen[str]:
    """Start this checkout's ``qrgraph`` command line in a subprocess."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-c", CLI, *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def finish(proc: subprocess.Popen[str]) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of a started command."""
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


def assert_complete(out_dir: Path) -> list[str]:
    """Every refine output under its final name reads back whole; the names found."""
    found = [name for name in REFINE_OUTPUTS if (out_dir / name).exists()]
    if "trajectory.tum" in found:
        assert len(read_tum(out_dir / "trajectory.tum")) > 0
    for name in ("landmarks.json", "summary.json"):
        if name in found:
            json.loads((out_dir / name).read_text())
    if "refined.mcap" in found:
        recording = open_recording(out_dir / "refined.mcap", strict=True)
        assert recording.topics["/qrgraph/pose"].message_count > 0
    return found


def _digests(out_dir: Path) -> dict[str, str]:
    return {n: hashlib.sha256((out_dir / n).read_bytes()).hexdigest() for n in REFINE_OUTPUTS}


@pytest.fixture
def long_session(tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]) -> list[str]:
    """``refine`` arguments of a synthetic session that takes a few seconds to solve."""
    problem, truth = synthetic_session(300, seed=4)
    recording, map_path = tag_session(tmp_path, problem, truth, problem.detections)
    return [str(recording), "--map", str(map_path)]


def _interrupt_mid_solve(tmp_path: Path, long_session: list[str], mid_solve_s: float) -> None:
    """SIGINT (Ctrl-C) mid-solve: exit code 130, one line, no traceback, nothing half-written.

    A run the signal reached too late (the load fell) is retried earlier: it finished first
    (exit code 0), or the signal reached Python as it shut down, after the outputs (it then
    dies of the signal, exit code -2). One the signal reached before the command line had
    started (the load rose; -2 too, nothing written) is retried later.
    """
    delay_s = max(mid_solve_s, 1.0)
    for attempt in range(5):
        fresh = tmp_path / f"fresh{attempt}"
        proc = start("refine", *long_session, "--out", fresh)
        time.sleep(delay_s)
        proc.send_signal(signal.SIGINT)
        code, stdout, stderr = finish(proc)
        if code in {0, -signal.SIGINT}:
            written = assert_complete(fresh) if fresh.exists() else []
            assert written in ([], list(REFINE_OUTPUTS))
            assert code == -signal.SIGINT or written
            delay_s = max(delay_s / 2, 1.0) if written else delay_s * 2
            continue
        assert code == EXIT_INTERRUPTED, stderr
        assert stderr.strip().splitlines() == [
            "qrgraph refine: interrupted; outputs not yet complete were not written"
        ]
        assert "Traceback" not in stderr
        assert "wrote" not in stdout
        assert_complete(fresh)
        # the folder the run made is removed again when nothing was written into it
        assert not fresh.exists() or not [p.name for p in fresh.iterdir() if ".tmp" in p.name]
        break
    else:
        pytest.fail("every run finished before its SIGINT")


@pytest.mark.slow
def test_refine_interrupted_mid_solve_or_killed_leaves_no_half_written_file(
    tmp_path: Path, long_session: list[str]
) -> None:
    first = tmp_path / "first"
    started = time.perf_counter()
    code, _, _ = finish(start("refine", *long_session, "--out", first))
    wall_s = time.perf_counter() - started
    assert code == 0
    assert assert_complete(first) == list(REFINE_OUTPUTS)
    timings = json.loads((first / "summary.json").read_text())["timings_s"]
    # early in the solve, counted back from the end of a whole run (writing is short); the
    # machine's load moves it, so the checks below hold wherever the signal lands
    solve_s = sum(timings.get(k, 0.0) for k in ("graph_s", "payload_pass_s", "odometry_pass_s"))
    mid_solve_s = wall_s - 0.8 * solve_s
    before = _digests(first)

    _interrupt_mid_solve(tmp_path, long_session, mid_solve_s)

    # a crash (SIGKILL) of a --force re-run mid-solve: whatever has its final name is whole,
    # and a summary.json (written last, removed first) means a complete set: the previous
    # outputs untouched, or all replaced. A re-run that finished before the kill (warm caches
    # make it faster than the first) is tried again earlier.
    for attempt in range(4):
        before = _digests(first)
        proc = start("refine", *long_session, "--out", first, "--force")
        time.sleep(max(mid_solve_s / 2**attempt, 1.0))
        if proc.poll() is None:
            break
        finish(proc)
    else:
        pytest.fail("every --force re-run finished before its SIGKILL")
    proc.kill()
    finish(proc)
    found = assert_complete(first)
    if "summary.json" in found:
        assert found == list(REFINE_OUTPUTS)
    else:  # the kill reached the writing: rerun to have a complete set again
        assert finish(start("refine", *long_session, "--out", first, "--force"))[0] == 0
        assert assert_complete(first) == list(REFINE_OUTPUTS)
    before = _digests(first)

    # a crash while refined.mcap is being written (in the staging folder): the earlier set
    # is untouched, every file of it, since nothing is renamed before all are rendered
    proc = start("refine", *long_session, "--out", first, "--force")
    deadline = time.monotonic() + 60
    while not any(p.name.startswith(".refined.") for p in first.glob(".qrgraph-staging-*/*")):
        assert time.monotonic() < deadline
        time.sleep(0.002)
    proc.kill()
    finish(proc)
    assert assert_complete(first) == list(REFINE_OUTPUTS)
    assert _digests(first) == before


@pytest.mark.slow
def test_detect_interrupted_exits_130_and_the_rerun_resumes(tmp_path: Path) -> None:
    # Interrupt once some frames are checkpointed (at most every 0.5 s). The demo's 90 frames
    # take about that long with the default decoder, so every run here adds ZBar ('all',
    # 20-30 ms a frame); a run that finished before the signal reached it is tried again in
    # a fresh folder.
    settings = ("--decoder", "all")
    for attempt in range(3):
        out = tmp_path / f"out{attempt}"
        jsonl, summary = detect_outputs(out)
        proc = start("detect", DEMO, "--out", out, *settings)
        deadline = time.monotonic() + 60
        while proc.poll() is None:
            cache = out / ".qrgraph-cache"
            journals = list(cache.glob("*.journal.jsonl")) if cache.exists() else []
            if journals and "checkpoint" in journals[0].read_text():
                break
            assert time.monotonic() < deadline
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        code, _, stderr = finish(proc)
        if code != 0:
            break
    assert code == EXIT_INTERRUPTED, stderr
    assert stderr.strip().splitlines()[-1] == (
        "qrgraph detect: interrupted; outputs not yet complete were not written"
    )
    assert "Traceback" not in stderr
    assert not jsonl.exists()
    assert not summary.exists()

    code, stdout, _ = finish(start("detect", DEMO, "--out", out, *settings))
    assert code == 0
    assert "wrote" in stdout
    reference = tmp_path / "reference"
    assert finish(start("detect", DEMO, "--out", reference, "--no-cache", *settings))[0] == 0
    resumed_rows = read_detection_rows(jsonl)
    reference_rows = read_detection_rows(detect_outputs(reference)[0])
    assert [r.detection.stamp_ns for r in resumed_rows] == [
        r.detection.stamp_ns for r in reference_rows
    ]
    resumed_report = json.loads(summary.read_text())
    reference_report = json.loads(detect_outputs(reference)[1].read_text())
    (resumed,) = (f for f in resumed_report["findings"] if f["kind"] == "detection_resumed")
    assert resumed["message"].startswith("resumed an interrupted run after")
    assert not [f for f in reference_report["findings"] if f["kind"] == "detection_resumed"]
    for key in ("frames", "detections", "codes_found", "quad_rejections", "landmark_ids"):
        assert resumed_report[key] == reference_report[key]


def _placeholders(paths: list[Path]) -> dict[Path, bytes]:
    for path in paths:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"an earlier output\n")
    return {path: path.read_bytes() for path in paths}


def _commands(tmp_path: Path) -> dict[str, tuple[list[str], list[Path]]]:
    """Each writing command, and the outputs it would write."""
    out = tmp_path / "out"
    run = ["--out", str(out)]
    session = [str(TAGSLAM / "session.mcap"), *run, "--map", str(TAGSLAM / "map.json")]
    yaml = tmp_path / "cam.yaml"
    return {
        "simulate": (["simulate", "--scenario", "demo", *run], [out / "session.mcap"]),
        "detect": (["detect", str(DEMO), *run], list(detect_outputs(out))),
        "calibrate": (
            ["calibrate", str(CHESSBOARD), "--board", "chessboard:9x6:0.025", "--out", str(yaml)],
            [yaml, yaml.with_suffix(".report.json"), yaml.with_suffix(".coverage.png")],
        ),
        "refine": (["refine", *session], [out / name for name in REFINE_OUTPUTS]),
        "audit": (["audit", *session], [out / "audit.json", out / "report.html"]),
        "baseline": (["baseline", str(DEMO), *run], [out / "trajectory.tum"]),
        "inspect": (
            ["inspect", str(DEMO), "--json", str(out / "inspect.json")],
            [out / "inspect.json"],
        ),
    }


@pytest.mark.parametrize(
    "command", ["simulate", "detect", "calibrate", "refine", "audit", "baseline", "inspect"]
)
def test_every_command_refuses_to_overwrite_without_force(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, outputs = _commands(tmp_path)[command]
    for existing in outputs:  # any one existing output is enough to refuse
        before = _placeholders([existing])
        assert main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"qrgraph {command}: error: ")
        assert existing.name in err
        assert "--force" in err
        assert {p: p.read_bytes() for p in before} == before
        assert sorted(p.name for p in existing.parent.iterdir()) == [existing.name]
        existing.unlink()


def test_force_overwrites_and_evaluate_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, outputs = _commands(tmp_path)["baseline"]
    _placeholders(outputs)
    assert main([*argv, "--force"]) == 0
    assert len(read_tum(outputs[0])) > 0
    capsys.readouterr()
    folder = tmp_path / "evaluate"
    folder.mkdir()
    reference = folder / "truth.tum"
    reference.write_bytes((ROOT / "recordings" / "demo" / "truth" / "trajectory.tum").read_bytes())
    assert main(["evaluate", str(outputs[0]), "--reference", str(reference), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)
    assert sorted(p.name for p in folder.iterdir()) == ["truth.tum"]


@pytest.mark.slow
@pytest.mark.parametrize("when", ["workers starting", "workers busy"])
def test_ctrl_c_to_the_process_group_with_workers_is_one_line(when: str, tmp_path: Path) -> None:
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CLI, "detect", str(DEMO), "--out", str(out), "--workers", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,  # its own process group, as a terminal's foreground job
    )
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    deadline = time.monotonic() + 60
    while True:  # the workers exist (still importing), or have done a first batch
        journals = list((out / ".qrgraph-cache").glob("*.journal.jsonl")) if out.exists() else []
        # two workers and multiprocessing's resource tracker
        started = len(children.read_text().split()) >= 3 if children.exists() else False
        busy = bool(journals) and '"checkpoint"' in journals[0].read_text()
        if busy or (started and when == "workers starting"):
            break
        assert time.monotonic() < deadline
        time.sleep(0.005)
    if not busy:  # past the few ms in which the pool is made (SIGINT ignored), workers import
        time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the main process and its workers
    code, _, stderr = finish(proc)
    assert code == EXIT_INTERRUPTED
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1] == (
        "qrgraph detect: interrupted; outputs not yet complete were not written"
    )
    assert not detect_outputs(out)[0].exists()


def _input_cases(tmp_path: Path) -> dict[str, tuple[list[str], Path, str]]:
    """Runs whose outputs would overwrite an input: the arguments, that input, what it is."""
    out = tmp_path / "X"
    out.mkdir()
    recording = out / "refined.mcap"  # a refined recording, refined again into its own folder
    shutil.copy(TAGSLAM / "session.mcap", recording)
    user_map = out / "landmarks.json"  # the user's map, in the folder the outputs go to
    shutil.copy(TAGSLAM / "map.json", user_map)
    session = str(TAGSLAM / "session.mcap")
    bag = tmp_path / "bag"
    shutil.copytree(TALKER, bag)
    calibration = out / "trajectory.tum"
    calibration.write_text("a camera_info YAML under an output's name\n")
    return {
        "refine recording": (
            ["refine", str(recording), "--map", str(TAGSLAM / "map.json"), "--out", str(out)],
            recording,
            "the recording",
        ),
        "refine map": (
            ["refine", session, "--map", str(user_map), "--out", str(out)],
            user_map,
            "the --map file",
        ),
        "audit map": (
            ["audit", session, "--map", str(user_map), "--out", str(out)],
            user_map,
            "the --map file",
        ),
        "baseline camera info": (
            ["baseline", session, "--camera-info", f"cam0={calibration}", "--out", str(out)],
            calibration,
            "the --camera-info file",
        ),
        "detect into a bag folder": (
            ["detect", str(bag / "metadata.yaml"), "--out", str(bag / "dets.jsonl")],
            bag,
            "the recording",
        ),
    }


@pytest.mark.parametrize(
    "case",
    [
        "refine recording",
        "refine map",
        "audit map",
        "baseline camera info",
        "detect into a bag folder",
    ],
)
@pytest.mark.parametrize("force", [True, False])
def test_an_input_is_never_overwritten_even_with_force(
    case: str, force: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # before 2026-12-21 `refine X/refined.mcap --out X --force` replaced the recording with
    # the output, and `--map OUT/landmarks.json --out OUT --force` the user's map
    argv, given, what = _input_cases(tmp_path)[case]
    folders = (tmp_path / "X", tmp_path / "bag")
    before = {p: p.read_bytes() for f in folders for p in sorted(f.rglob("*")) if p.is_file()}
    assert main([*argv, "--force"] if force else argv) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"qrgraph {argv[0]}: error: output {given if given.is_file() else ''}")
    assert f" {what} {given}, an input of this run" in err
    assert err.count("\n") == 1
    after = {p: p.read_bytes() for f in folders for p in sorted(f.rglob("*")) if p.is_file()}
    assert after == before  # nothing written, nothing changed
