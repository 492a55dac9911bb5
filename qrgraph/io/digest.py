"""SHA-256 digests of a recording's files: which input a result was made from."""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    from collections.abc import Iterable
    from pathlib import Path


class HashedFile(NamedTuple):
    """One input file: its ``name``, ``size_bytes`` and the hex ``sha256`` of its bytes.

    The name is relative to the recording's folder, or the file's own for a single file.
    """

    name: str
    size_bytes: int
    sha256: str


_DIGESTS: dict[tuple[str, int, int, int, int, int], str] = {}
"""Digests computed in this process, by file identity: path, device, inode, size, and the
modification and change times (a write changes the change time, which ``touch -r`` cannot
set back)."""


def sha256_file(path: Path) -> str:
    """The hex SHA-256 of the bytes of ``path``, read in chunks.

    A file hashed before in this process, and unchanged since (:data:`_DIGESTS`), is not read
    again: a run hashes its recording once for the detection cache's key and once for its
    provenance.
    """
    stat = path.stat()
    identity = (
        str(path.resolve()),
        stat.st_dev,
        stat.st_ino,
        stat.st_size,
        stat.st_mtime_ns,
        stat.st_ctime_ns,
    )
    known = _DIGESTS.get(identity)
    if known is None:
        with path.open("rb") as stream:
            known = hashlib.file_digest(stream, "sha256").hexdigest()
        _DIGESTS[identity] = known
    return known


def hash_recording(recording_path: Path, files: Iterable[Path]) -> tuple[HashedFile, ...]:
    """The digests of a recording's ``files`` (those read), in name order.

    A rosbag2 folder's ``metadata.yaml`` is one of them when it exists; names are relative to
    the folder. For a single file, its own name.
    """
    found = set(files)
    folder = recording_path if recording_path.is_dir() else None
    if folder is not None and (folder / "metadata.yaml").is_file():
        found.add(folder / "metadata.yaml")
    out = []
    for path in found:
        inside = folder is not None and path.is_relative_to(folder)
        name = str(path.relative_to(folder)) if inside and folder is not None else path.name
        out.append(HashedFile(name, path.stat().st_size, sha256_file(path)))
    return tuple(sorted(out))
