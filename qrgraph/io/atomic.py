"""Atomic file output: write under a temporary name, then rename onto the final name.

A reader never sees a half-written output, and a failed write leaves any previous file under
the final name untouched. The temporary file lives in the destination directory, so that
:func:`os.replace` is a rename within one file system. It is named
``.<stem>.<random>.tmp<suffix>``, keeping the suffix for writers that look at it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import stat
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Final

from qrgraph.errors import OutputError

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

WRITE_ERRNOS: Final = frozenset(
    {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.EFBIG, errno.EIO}
)
"""The errors of writing a file that the user's system causes: a full disk or quota, a
read-only file system, no permission, a file too large, an I/O error."""


def write_error(path: Path, err: OSError) -> OutputError:
    """The :class:`OutputError` of ``err``, raised while writing ``path``: the path and why."""
    name = errno.errorcode.get(err.errno or 0, "")
    reason = err.strerror or os.strerror(err.errno or 0)
    msg = f"cannot write {path}: {reason}{f' ({name})' if name else ''}"
    return OutputError(msg)


@contextlib.contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    The temporary file exists, empty, when the block starts; open it for writing (``"wb"``
    truncates) and close it before the block ends. On success its data is fsynced, it gets the
    mode of the file it replaces (or the default mode for new files, 0o666 less the umask),
    and it is renamed onto ``path``. If the block raises, the temporary file is deleted and
    ``path`` is left as it was. A missing directory raises :class:`FileNotFoundError`; a full
    disk, a read-only file system and the other :data:`WRITE_ERRNOS` raise an
    :class:`~qrgraph.errors.OutputError` naming ``path`` and the reason.
    """
    path = Path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent
        )
    except OSError as err:
        if err.errno in WRITE_ERRNOS:
            raise write_error(path, err) from err
        raise
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        _fsync_path(tmp)
        tmp.chmod(_mode_for(path))
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.errno in WRITE_ERRNOS:
            raise write_error(path, err) from err
        raise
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
        where = "" if folder == path else f" in {path}"
        if folder.exists() and not folder.is_dir():
            msg = f"output folder {folder}{where} is a file; give a folder path"
            raise OutputError(msg)
        if folder.is_symlink() and not folder.exists():
            msg = (
                f"output folder {folder}{where} is a symbolic link to {folder.readlink()},"
                " which does not exist; create that folder, or give another path"
            )
            raise OutputError(msg)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        msg = f"cannot create output folder {path}: {err.strerror} ({err.filename})"
        raise OutputError(msg) from err
    if not os.access(path, os.W_OK | os.X_OK):
        msg = f"cannot write in output folder {path}: permission denied"
        raise OutputError(msg)


@contextlib.contextmanager
def removed_if_unused(out_dir: Path) -> Iterator[None]:
    """Remove the output folder ``out_dir`` if the block creates it and then fails.

    A run that fails before writing anything leaves no empty ``--out`` behind. Only folders
    that did not exist when the block started are removed (``out_dir`` and the parents made
    for it), and only while empty of files: whatever the run did write, such as a detection
    cache's journal that a re-run resumes from, is kept.
    """
    out_dir = Path(out_dir)
    new = [f for f in (out_dir, *out_dir.parents) if not f.exists() and not f.is_symlink()]
    try:
        yield
    except BaseException:
        for folder in new:  # deepest first
            _remove_empty_folders(folder)
        raise


def _remove_empty_folders(folder: Path) -> None:
    """Remove ``folder`` and the folders below it that hold no file (symlinks are not entered)."""
    if folder.is_symlink() or not folder.is_dir():
        return
    for below, _, _ in sorted(os.walk(folder), key=lambda entry: -len(entry[0])):
        with contextlib.suppress(OSError):  # not empty: it holds something the run wrote
            Path(below).rmdir()


def refuse_inputs_as_outputs(
    out_dir: Path, names: Iterable[str], inputs: Iterable[tuple[str, Path | None]]
) -> None:
    """Refuse outputs that are one of the run's inputs, even with ``--force``.

    ``names`` are the files the run may write in ``out_dir``; ``inputs`` pairs each input
    path with what it is for the message (``"the recording"``, ``"--map"``). An output that
    is an input file (the same path once resolved, or the same file), or that lies inside an
    input folder (a rosbag2 folder, ``out_dir`` itself included), raises
    :class:`~qrgraph.errors.OutputError` naming both, before any work: ``--force`` is to
    replace earlier outputs, never to overwrite what the run reads.
    """
    out_dir = Path(out_dir)
    outputs = [out_dir / name for name in names]
    for what, given in inputs:
        if given is None:
            continue
        source = Path(given)
        if source.is_dir():
            inside = next((p for p in (*outputs, out_dir) if _within(p, source)), None)
            if inside is not None:
                msg = (
                    f"output {inside} would be written inside {what} {source}, an input of"
                    " this run; give an --out outside it (--force does not change that)"
                )
                raise OutputError(msg)
            continue
        same = next((p for p in outputs if _same_file(p, source)), None)
        if same is not None:
            msg = (
                f"output {same} is {what} {source}, an input of this run; it is never"
                " overwritten, even with --force: give another --out, or move the input"
            )
            raise OutputError(msg)


def _within(path: Path, folder: Path) -> bool:
    return path.resolve().is_relative_to(folder.resolve())


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.samefile(b)  # a hard link, or the same file under two names
    except OSError:  # one of them does not exist
        return False


STAGING_PREFIX: Final = ".qrgraph-staging-"
"""A run's outputs are rendered in ``<out>/.qrgraph-staging-<pid>`` before they are renamed."""
LOCK_NAME: Final = ".qrgraph.lock"
"""The lock file a run holds in its ``--out`` folder (:func:`output_lock`)."""


@contextlib.contextmanager
def staged_outputs(out_dir: Path, names: Iterable[str], *, last: str) -> Iterator[Path]:
    """Yield a staging folder in ``out_dir``; move its files into ``out_dir`` as one set.

    The block writes the run's files (a subset of ``names``) into the staging folder. Once it
    succeeds, every one of ``names`` left in ``out_dir`` by an earlier run is removed,
    ``last`` first, and the staged files are renamed into place, ``last`` at the end: a
    folder holding ``last`` holds one run's complete set, and one without it an incomplete
    set (a run killed while renaming). A name may be a folder (``trajectories``): the earlier
    one is removed whole and the staged one renamed in its place. If the block raises, the
    staging folder is deleted and ``out_dir`` is left as it was. Staging folders of processes
    that no longer run are deleted first.
    """
    out_dir = Path(out_dir)
    names = tuple(names)
    _remove_dead_staging(out_dir)
    staging = out_dir / f"{STAGING_PREFIX}{os.getpid()}"
    try:
        staging.mkdir()
    except OSError as err:
        if err.errno in WRITE_ERRNOS:
            raise write_error(staging, err) from err
        raise
    try:
        yield staging
        staged = [n for n in names if n != last and (staging / n).exists()]
        if (staging / last).exists():
            staged.append(last)
        for name in (last, *(n for n in names if n != last)):
            _remove_output(out_dir / name)
        for name in staged:
            (staging / name).replace(out_dir / name)
        if os.name == "posix":
            _fsync_path(out_dir)
    except OSError as err:
        if err.errno in WRITE_ERRNOS:
            raise write_error(out_dir, err) from err
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _remove_output(path: Path) -> None:
    """Remove an earlier output: a file or symlink, or a folder with what it holds."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _remove_dead_staging(out_dir: Path) -> None:
    """Delete the staging folders in ``out_dir`` of processes that no longer run."""
    for old in out_dir.glob(f"{STAGING_PREFIX}*"):
        pid = old.name.removeprefix(STAGING_PREFIX)
        alive = pid.isdigit() and int(pid) != os.getpid() and _running(int(pid))
        if not alive:
            shutil.rmtree(old, ignore_errors=True)


def _running(pid: int) -> bool:
    """Whether a process ``pid`` exists (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def output_lock(out_dir: Path, command: str = "") -> Iterator[None]:
    """Hold ``out_dir/.qrgraph.lock`` for the block, or refuse: another run writes there.

    The lock is an ``fcntl.flock`` on the file, which the system releases when the process
    ends, however it ends: a lock file left by a dead process does not block. The file holds
    the holder's pid and ``command``, which the refusal names; it is removed on release, so
    that a failed run's empty ``--out`` can be removed too. Creates ``out_dir`` (see
    :func:`make_output_dir`).
    """
    out_dir = Path(out_dir)
    make_output_dir(out_dir)
    path = out_dir / LOCK_NAME
    command = command or " ".join(["qrgraph", *sys.argv[1:]])
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            if err.errno in WRITE_ERRNOS:
                raise write_error(path, err) from err
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _lock_holder(fd)
            os.close(fd)
            msg = (
                f"output folder {out_dir} is in use by another qrgraph run ({holder}); wait"
                " for it to end, or give another --out"
            )
            raise OutputError(msg) from None
        try:  # the holder before may have removed the file after we opened it: lock again
            same = os.fstat(fd).st_ino == path.stat().st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n{command}\n".encode())
        yield
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)  # closing releases the lock


def _lock_holder(fd: int) -> str:
    """``pid N: COMMAND`` of the lock file open as ``fd``, as far as it says."""
    text = os.pread(fd, 4096, 0).decode(errors="replace")
    pid, _, command = text.partition("\n")
    if not pid.strip().isdigit():
        return "its pid is not known yet"
    command = command.strip()
    return f"pid {pid.strip()}" + (f": {command}" if command else "")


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
