"""A run's files appear in ``--out`` as one set or not at all, and one run writes there at a time.

Outputs are staged in ``--out/.qrgraph-staging-<pid>`` and renamed into place together,
``summary.json`` last (:func:`qrgraph.io.atomic.staged_outputs`); ``--out/.qrgraph.lock``
(:func:`qrgraph.io.atomic.output_lock`) refuses a second run while the first one lives.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

import qrgraph
import qrgraph.api.outputs
import qrgraph.io.atomic
from qrgraph.api.outputs import REFINE_OUTPUTS
from qrgraph.cli import main
from qrgraph.errors import OutputError
from qrgraph.io.atomic import LOCK_NAME, STAGING_PREFIX, output_lock, staged_outputs
from tests.synthetic import synthetic_session

if TYPE_CHECKING:
    from collections.abc import Callable

ROOT = Path(__file__).parents[2]


@pytest.fixture
def small_session(tmp_path: Path, tag_session: Callable[..., tuple[Path, Path]]) -> list[str]:
    """``refine`` arguments of a synthetic session that solves in about a second."""
    problem, truth = synthetic_session(40, seed=3)
    recording, map_path = tag_session(tmp_path, problem, truth, problem.detections)
    return [str(recording), "--map", str(map_path)]


def _digests(out_dir: Path) -> dict[str, str]:
    """SHA-256 of every file in ``out_dir`` (hidden ones too), by name."""
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out_dir.iterdir())
        if p.is_file()
    }


def _boom(*_: Any, **__: Any) -> None:
    msg = "injected failure"
    raise OSError(msg)


def test_a_refine_that_fails_while_writing_leaves_the_previous_set_whole(
    tmp_path: Path, small_session: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    recording, _, map_path = small_session
    result = qrgraph.refine(recording, map=map_path)
    out = tmp_path / "out"
    assert sorted(p.name for p in result.write(out)) == sorted(REFINE_OUTPUTS)
    before = _digests(out)
    assert sorted(before) == sorted(REFINE_OUTPUTS)
    # trajectory.tum and landmarks.json are staged, then refined.mcap fails
    monkeypatch.setattr(qrgraph.api.outputs, "_write_mcap", _boom)
    with pytest.raises(OSError, match="injected failure"):
        result.write(out, qrgraph.OutputOptions(force=True))
    assert _digests(out) == before  # the old set, whole; no staged file, no staging folder
    assert not list(out.glob(f"{STAGING_PREFIX}*"))


def test_an_audit_that_fails_while_writing_leaves_the_previous_set_whole(
    tmp_path: Path, small_session: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    recording, _, map_path = small_session
    result = qrgraph.audit(recording, map=map_path)
    out = tmp_path / "out"
    result.write(out)
    before = _digests(out)
    assert {"audit.json", "summary.json", "report.html"} <= set(before)
    written = qrgraph.io.atomic.atomic_write_text

    def fail_on_audit_json(path: Path, text: str, encoding: str = "utf-8") -> None:
        if path.name == "audit.json":  # after every refine file is staged
            _boom()
        written(path, text, encoding)

    monkeypatch.setattr(qrgraph.io.atomic, "atomic_write_text", fail_on_audit_json)
    with pytest.raises(OSError, match="injected failure"):
        result.write(out, qrgraph.OutputOptions(force=True))
    assert _digests(out) == before
    assert not list(out.glob(f"{STAGING_PREFIX}*"))


KILLED_WHILE_RENAMING = """
import os, signal, sys
from pathlib import Path
from qrgraph.io.atomic import staged_outputs

out, names = Path(sys.argv[1]), sys.argv[2].split(",")
renamed = []
replace = Path.replace

def replace_then_die(self, target):
    result = replace(self, target)
    renamed.append(target)
    if len(renamed) == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return result

Path.replace = replace_then_die
with staged_outputs(out, names, last="summary.json") as staging:
    for name in names:
        (staging / name).write_text("new " + name)
"""


def test_a_run_killed_while_renaming_leaves_no_mix_and_no_summary(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    names = ("trajectory.tum", "landmarks.json", "refined.mcap", "summary.json")
    for name in names:
        (out / name).write_text("old " + name)
    script = textwrap.dedent(KILLED_WHILE_RENAMING)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", script, str(out), ",".join(names)],
        env=env,
        check=False,
        capture_output=True,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    left = {p.name: p.read_text() for p in out.iterdir() if p.is_file()}
    # every old file was removed before the first rename; two new ones made it: no
    # summary.json, so a reader sees an incomplete set, and no file of the old run is mixed in
    assert left == {"trajectory.tum": "new trajectory.tum", "landmarks.json": "new landmarks.json"}
    assert len(list(out.glob(f"{STAGING_PREFIX}*"))) == 1  # the dead run's staging folder
    with staged_outputs(out, names, last="summary.json") as staging:
        for name in names:
            (staging / name).write_text("again " + name)
    assert {p.name for p in out.iterdir()} == set(names)  # the dead one's folder is gone too
    assert (out / "summary.json").stat().st_mtime_ns >= max(
        (out / n).stat().st_mtime_ns for n in names
    )


def test_a_folder_output_is_replaced_whole(tmp_path: Path) -> None:
    # the survey's trajectories/ holds one file per session: a re-run with fewer sessions
    # must not leave the earlier run's other sessions beside its own
    out = tmp_path / "out"
    (out / "trajectories").mkdir(parents=True)
    for name in ("a.tum", "b.tum"):
        (out / "trajectories" / name).write_text("old " + name)
    names = ("trajectories", "survey.json")
    with staged_outputs(out, names, last="survey.json") as staging:
        (staging / "trajectories").mkdir()
        (staging / "trajectories" / "a.tum").write_text("new a.tum")
        (staging / "survey.json").write_text("new")
    assert sorted(p.name for p in (out / "trajectories").iterdir()) == ["a.tum"]
    assert (out / "trajectories" / "a.tum").read_text() == "new a.tum"

    def fail() -> None:
        with staged_outputs(out, names, last="survey.json") as staging:
            (staging / "trajectories").mkdir()
            msg = "boom"
            raise RuntimeError(msg)

    with pytest.raises(RuntimeError, match="boom"):
        fail()
    assert (out / "trajectories" / "a.tum").read_text() == "new a.tum"  # left as it was


HOLD_LOCK = """
import sys, time
from pathlib import Path
from qrgraph.io.atomic import output_lock

with output_lock(Path(sys.argv[1]), "qrgraph refine first.mcap --out OUT"):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_second_run_into_a_folder_in_use_is_refused_naming_the_first(
    tmp_path: Path, small_session: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    first = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(HOLD_LOCK), str(out)],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert first.stdout is not None
        assert first.stdout.readline().strip() == "held"
        assert main(["refine", *small_session, "--out", str(out)]) == 1
        err = capsys.readouterr().err
        assert (
            f"is in use by another qrgraph run (pid {first.pid}: qrgraph refine first.mcap" in err
        )
        assert not (out / "summary.json").exists()
        with pytest.raises(OutputError, match=f"pid {first.pid}"), output_lock(out):
            pass
    finally:
        first.kill()  # a crash: the lock file stays, naming a dead process
        first.communicate()
    assert (out / LOCK_NAME).read_text().split("\n")[0] == str(first.pid)
    assert main(["refine", *small_session, "--out", str(out)]) == 0  # a stale lock: no block
    assert sorted(p.name for p in out.iterdir() if p.is_file()) == sorted(REFINE_OUTPUTS)
