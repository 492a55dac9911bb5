"""Atomic output: the final name holds either the old file or the complete new one."""

from __future__ import annotations

import os
import stat
from typing import TYPE_CHECKING

import pytest

from qrgraph.io.atomic import atomic_output, atomic_write_bytes, atomic_write_text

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
