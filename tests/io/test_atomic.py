"""Atomic output: the final name holds either the old file or the complete new one."""

from __future__ import annotations

import errno
import os
import stat
from typing import TYPE_CHECKING

import pytest

from qrgraph.errors import OutputError
from qrgraph.io.atomic import (
    atomic_output,
    atomic_write_bytes,
    atomic_write_text,
    make_output_dir,
    refuse_inputs_as_outputs,
    removed_if_unused,
)

if TYPE_CHECKING:
    from pathlib import Path


class BoomError(Exception):
    pass


def write_then_fail(target: Path, error: BaseException) -> None:
    with atomic_output(target) as tmp:
        tmp.write_bytes(b"partial")
        raise error


def test_atomic_write_bytes_creates_and_replaces(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    atomic_write_bytes(target, b"first")
    atomic_write_bytes(target, b"\x00second")
    assert target.read_bytes() == b"\x00second"
    assert list(tmp_path.iterdir()) == [target]


def test_atomic_write_text_keeps_newlines_and_encodes(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    atomic_write_text(target, "a\r\nb\nü")
    assert target.read_bytes() == "a\r\nb\nü".encode()
    atomic_write_text(target, "ü", encoding="latin-1")
    assert target.read_bytes() == b"\xfc"


def test_atomic_output_yields_a_sibling_temp_file(tmp_path: Path) -> None:
    target = tmp_path / "run.mcap"
    with atomic_output(target) as tmp:
        assert tmp.parent == tmp_path
        assert tmp != target
        assert tmp.suffix == ".mcap"
        assert tmp.exists()
        assert not target.exists()
        with tmp.open("wb") as stream:
            stream.write(b"data")
    assert target.read_bytes() == b"data"
    assert list(tmp_path.iterdir()) == [target]


@pytest.mark.parametrize("error", [BoomError("write failed"), KeyboardInterrupt()])
def test_atomic_output_leaves_nothing_when_the_block_raises(
    tmp_path: Path, error: BaseException
) -> None:
    target = tmp_path / "run.mcap"
    with pytest.raises(type(error)):
        write_then_fail(target, error)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_output_keeps_the_old_file_when_the_block_raises(tmp_path: Path) -> None:
    target = tmp_path / "map.json"
    target.write_bytes(b"old")
    with pytest.raises(BoomError, match="write failed"):
        write_then_fail(target, BoomError("write failed"))
    assert target.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [target]


def test_atomic_output_cleans_up_when_the_rename_fails(tmp_path: Path) -> None:
    target = tmp_path / "taken"
    target.mkdir()
    with pytest.raises(OSError), atomic_output(target) as tmp:
        tmp.write_bytes(b"x")
    assert target.is_dir()
    assert list(tmp_path.iterdir()) == [target]


def test_atomic_output_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError), atomic_output(tmp_path / "no" / "out.txt"):
        pass


@pytest.mark.skipif(os.name != "posix", reason="POSIX permission bits")
def test_modes_follow_the_replaced_file_or_the_umask(tmp_path: Path) -> None:
    fresh = tmp_path / "fresh.txt"
    atomic_write_text(fresh, "x")
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(fresh.stat().st_mode) == 0o666 & ~umask
    kept = tmp_path / "kept.txt"
    kept.write_text("old")
    kept.chmod(0o640)
    atomic_write_text(kept, "new")
    assert stat.S_IMODE(kept.stat().st_mode) == 0o640
    assert kept.read_text() == "new"


def test_a_full_disk_is_an_output_error_naming_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # before 2026-12-21 a raw OSError (errno 28), without the file it was writing
    def full(_fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    target = tmp_path / "out.txt"
    with pytest.raises(
        OutputError, match=rf"^cannot write {target}: No space left on device \(ENOSPC\)$"
    ):
        atomic_write_text(target, "data")
    assert list(tmp_path.iterdir()) == []


def test_a_dangling_symlink_output_folder_is_named(tmp_path: Path) -> None:
    # before 2026-12-21: "cannot create output folder ...: File exists"
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "gone")
    with pytest.raises(
        OutputError,
        match=rf"output folder {link} is a symbolic link to {tmp_path / 'gone'}, which does not"
        " exist; create that folder, or give another path",
    ):
        make_output_dir(link)
    with pytest.raises(OutputError, match=rf"output folder {link} in {link / 'sub'} is a symbolic"):
        make_output_dir(link / "sub")


def _make_then_fail(out: Path, written: str | None = None) -> None:
    with removed_if_unused(out):
        make_output_dir(out / ".qrgraph-cache")
        if written is not None:
            (out / written).write_text("{}\n")
        raise BoomError


def test_a_folder_made_for_a_failed_run_is_removed_unless_written_in(tmp_path: Path) -> None:
    out = tmp_path / "new" / "out"
    with pytest.raises(BoomError):
        _make_then_fail(out)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(BoomError):
        _make_then_fail(out, ".qrgraph-cache/run.journal.jsonl")
    assert (out / ".qrgraph-cache" / "run.journal.jsonl").exists()  # kept, to resume from
    (tmp_path / "kept").mkdir()
    with pytest.raises(BoomError), removed_if_unused(tmp_path / "kept"):
        raise BoomError
    assert (tmp_path / "kept").is_dir()  # it was there before


def test_an_input_is_never_an_output(tmp_path: Path) -> None:
    out = tmp_path / "X"
    out.mkdir()
    recording = out / "refined.mcap"
    recording.write_bytes(b"input")
    with pytest.raises(
        OutputError,
        match=rf"output {recording} is the recording {recording}, an input of this run; it is"
        " never overwritten, even with --force",
    ):
        refuse_inputs_as_outputs(out, ["refined.mcap"], [("the recording", recording)])
    other = tmp_path / "Y"
    with pytest.raises(OutputError, match=r"output .*refined\.mcap is --map"):
        refuse_inputs_as_outputs(other, ["refined.mcap"], [("--map", other / "." / "refined.mcap")])
    hard = tmp_path / "hard.mcap"
    os.link(recording, hard)
    with pytest.raises(OutputError, match="is the recording"):
        refuse_inputs_as_outputs(out, ["refined.mcap"], [("the recording", hard)])
    bag = tmp_path / "bag"
    bag.mkdir()
    with pytest.raises(
        OutputError,
        match=rf"output {bag / 'o' / 'a.json'} would be written inside the recording {bag}, an"
        " input of this run; give an --out outside it",
    ):
        refuse_inputs_as_outputs(bag / "o", ["a.json"], [("the recording", bag)])
    refuse_inputs_as_outputs(out, ["trajectory.tum"], [("the recording", recording), ("m", None)])
