"""Atomic file output: write under a temporary name, then rename onto the final name.

A reader never sees a half-written output, and a failed write leaves any previous file under
the final name untouched. The temporary file lives in the destination directory, so that
:func:`os.replace` is a rename within one file system. It is named
``.<stem>.<random>.tmp<suffix>``, keeping the suffix for writers that look at it.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

from qrgraph.errors import OutputError

if TYPE_CHECKING:
    from collections.abc import Iterator


@contextlib.contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    The temporary file exists, empty, when the block starts; open it for writing (``"wb"``
    truncates) and close it before the block ends. On success its data is fsynced, it gets the
    mode of the file it replaces (or the default mode for new files, 0o666 less the umask),
    and it is renamed onto ``path``. If the block raises, the temporary file is deleted and
    ``path`` is left as it was. A missing directory raises :class:`FileNotFoundError`.
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        _fsync_path(tmp)
        tmp.chmod(_mode_for(path))
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if os.name == "posix":
        _fsync_path(path.parent)


def make_output_dir(path: Path) -> None:
    """Create the output folder ``path`` and its parents, or raise an OutputError saying why.

    Called before any work, so that a ``--out`` that names a file, or a folder that cannot be
    written, fails at once rather than after the run.
    """
    path = Path(path)
    for folder in (path, *path.parents):
        if folder.exists() and not folder.is_dir():
            where = "" if folder == path else f" in {path}"
            msg = f"output folder {folder}{where} is a file; give a folder path"
            raise OutputError(msg)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        msg = f"cannot create output folder {path}: {err.strerror} ({err.filename})"
        raise OutputError(msg) from err
    if not os.access(path, os.W_OK | os.X_OK):
        msg = f"cannot write in output folder {path}: permission denied"
        raise OutputError(msg)


def prepare_output_file(path: Path) -> None:
    """Check that an output file can be written at ``path``, creating its folder.

    Raises :class:`~qrgraph.errors.OutputError` when ``path`` is a folder, or its folder
    cannot be made (see :func:`make_output_dir`).
    """
    path = Path(path)
    if path.is_dir():
        msg = f"output file {path} is a folder; give a file name"
        raise OutputError(msg)
    make_output_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically, encoded, without newline translation."""
    atomic_write_bytes(path, text.encode(encoding))


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _mode_for(path: Path) -> int:
    """Permission bits for a new file at ``path``: those of the file it replaces, if any."""
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        umask = os.umask(0o022)  # reading the umask means setting it; restore at once
        os.umask(umask)
        return 0o666 & ~umask
