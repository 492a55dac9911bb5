"""The input's digests: each file of a recording, in name order, with the folder's metadata."""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING

from qrgraph.io.digest import HashedFile, hash_recording

if TYPE_CHECKING:
    from pathlib import Path


def test_a_rosbag2_folder_is_hashed_file_by_file_in_name_order(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    contents = {"bag_1.mcap": b"second", "bag_0.mcap": b"first", "metadata.yaml": b"meta"}
    for name, data in contents.items():
        (bag / name).write_bytes(data)
    (bag / "notes.txt").write_bytes(b"not read")
    files = [bag / "bag_1.mcap", bag / "bag_0.mcap"]  # as read, not in name order
    assert hash_recording(bag, files) == tuple(
        HashedFile(name, len(contents[name]), hashlib.sha256(contents[name]).hexdigest())
        for name in ("bag_0.mcap", "bag_1.mcap", "metadata.yaml")
    )


def test_a_single_file_is_hashed_by_its_name(tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    (hashed,) = hash_recording(path, [path])
    assert hashed == HashedFile("session.mcap", 8, hashlib.sha256(b"\x89MCAP0\r\n").hexdigest())




def test_a_file_is_hashed_once_per_process_until_it_is_written(tmp_path: Path) -> None:
    import os  # noqa: PLC0415

    from qrgraph.io import digest  # noqa: PLC0415

    path = tmp_path / "session.mcap"
    path.write_bytes(b"first")
    assert digest.sha256_file(path) == hashlib.sha256(b"first").hexdigest()
    kept = digest._DIGESTS
    (identity,) = [k for k in kept if k[0] == str(path.resolve())]
    kept[identity] = "kept"  # a second call that hashed the file again would not see this
    assert digest.sha256_file(path) == "kept"
    stat = path.stat()
    with path.open("r+b") as stream:  # same inode and size, the old modification time set back
        stream.write(b"other")
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert digest.sha256_file(path) == hashlib.sha256(b"other").hexdigest()
