"""Image files in place of a recording: which inputs are images, and reading them grey.

``qrgraph detect`` takes either one recording (an ``.mcap`` file or a rosbag2 folder) or any
number of PNG / JPEG files and folders; a folder is searched recursively. Images are taken
in the order given, each folder's in natural order of their relative paths (``2.png`` before
``10.png``), and the index of an image in that list is its ``stamp_ns``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING, Final

import cv2
import numpy as np

from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

IMAGE_SUFFIXES: Final = (".png", ".jpg", ".jpeg")
RECORDING_MARKERS: Final = ("metadata.yaml",)
"""A folder holding one of these is a rosbag2 folder, not a folder of images."""


def _natural_key(path: Path) -> list[object]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", str(path))]


def is_image(path: Path) -> bool:
    """Whether ``path`` names a PNG or JPEG file (by its suffix, in any case)."""
    return path.suffix.lower() in IMAGE_SUFFIXES


def is_recording(path: Path) -> bool:
    """Whether ``path`` is a recording: an ``.mcap`` / ``.db3`` file or a rosbag2 folder.

    A folder is a rosbag2 folder if it holds ``metadata.yaml`` or an ``.mcap`` file at its top
    level (a split bag without its metadata), and no image at its top level.
    """
    if path.is_file():
        return path.suffix in {".mcap", ".db3"} or path.name in RECORDING_MARKERS
    if not path.is_dir():
        return False
    names = [p for p in path.iterdir() if p.is_file()]
    if any(p.name in RECORDING_MARKERS for p in names):
        return True
    return any(p.suffix in {".mcap", ".db3"} for p in names) and not any(map(is_image, names))


def find_images(paths: Sequence[Path]) -> list[Path]:
    """The image files named by ``paths`` (files, or folders searched recursively).

    Raises :class:`FileNotFoundError` for a missing path and
    :class:`~qrgraph.errors.QrgraphError` for a file that is not an image or a folder with
    none.
    """
    out: list[Path] = []
    for path in map(Path, paths):
        if not path.exists():
            msg = f"input {path} does not exist"
            raise FileNotFoundError(msg)
        if path.is_file():
            if not is_image(path):
                msg = (
                    f"input {path} is neither a recording nor an image; expected one .mcap file"
                    f" or rosbag2 folder, or image files ({', '.join(IMAGE_SUFFIXES)}) and folders"
                )
                raise QrgraphError(msg)
            out.append(path)
            continue
        found = sorted(
            (
                p
                for p in path.rglob("*")
                if p.is_file() and is_image(p) and not _hidden(p.relative_to(path))
            ),
            key=lambda p: _natural_key(p.relative_to(path)),
        )
        if not found:
            msg = (
                f"folder {path} holds no image ({', '.join(IMAGE_SUFFIXES)}), searched recursively"
            )
            raise QrgraphError(msg)
        out.extend(found)
    return out


def _hidden(relative: Path) -> bool:
    return any(part.startswith(".") for part in relative.parts)


def read_gray(path: Path) -> npt.NDArray[np.uint8]:
    """An image file as grey (H, W) uint8, EXIF orientation applied.

    Raises :class:`~qrgraph.errors.QrgraphError` if it cannot be read or decoded.
    """
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as err:
        msg = f"image {path}: cannot read it ({err.strerror})"
        raise QrgraphError(msg) from err
    gray = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
    if gray is None:
        msg = f"image {path}: cannot decode its {data.size} bytes as PNG or JPEG"
        raise QrgraphError(msg)
    return np.ascontiguousarray(gray, dtype=np.uint8)
