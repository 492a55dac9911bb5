"""A cache of detection runs, so that a re-run with the same inputs and settings skips detection.

An entry is keyed by a hash of everything that decides the detections:

- the inputs: every file of the recording (or every image), by resolved path, size and
  modification time (nanoseconds);
- the cameras read (names, topics, calibrations) and the settings (decoder, tag dictionaries);
- the code: the qrgraph version, a hash of the sources of :mod:`qrgraph.detect` and of the
  image decoding in :mod:`qrgraph.io.ros`, and the versions of OpenCV, zxing-cpp and pyzbar.

An entry is two files in the cache folder: ``<key>.jsonl`` (a detections file) and
``<key>.report.json`` (the run's report), written in that order, each atomically; the report
is what marks the entry complete. Deleting the folder is always safe. An entry that cannot be
read is treated as missing and rewritten.
"""

from __future__ import annotations

import hashlib
import json
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from qrgraph import __version__
from qrgraph.detect.errors import DetectionsFileError
from qrgraph.detect.records import DetectionRow, detections_jsonl, read_detection_rows

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping, Sequence

    from qrgraph.types import Camera, CameraCalibration

CACHE_DIR_NAME: Final = ".qrgraph-cache"
CACHE_FORMAT: Final = 1
_PACKAGES: Final = ("opencv-python-headless", "opencv-python", "zxing-cpp", "pyzbar", "numpy")


def _package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def code_fingerprint() -> dict[str, Any]:
    """What identifies the detection code: versions and a hash of its sources."""
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for path in [*sorted(here.glob("*.py")), here.parent / "io" / "ros.py"]:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return {"qrgraph": __version__, "sources": digest.hexdigest(), **_package_versions()}


def files_fingerprint(paths: Iterable[Path]) -> list[list[object]]:
    """``[path, size, mtime_ns]`` of each file, paths resolved."""
    out: list[list[object]] = []
    for path in paths:
        stat = Path(path).stat()
        out.append([str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns])
    return out


def calibration_json(calibration: CameraCalibration | None) -> dict[str, Any] | None:
    """A calibration as plain data, exactly (floats as JSON numbers)."""
    if calibration is None:
        return None
    return {
        "frame_id": calibration.frame_id,
        "size_px": [calibration.width_px, calibration.height_px],
        "K": calibration.K.tolist(),
        "distortion_model": calibration.distortion_model,
        "D": calibration.D.tolist(),
    }


def cameras_json(cameras: Sequence[Camera]) -> list[dict[str, Any]]:
    """The cameras of a layout as plain data: what decides which images are read, and how."""
    return [
        {
            "name": c.name,
            "frame_id": c.frame_id,
            "image_topic": c.image_topic,
            "image_type": c.image_type,
            "detection_topic": c.detection_topic,
            "calibration": calibration_json(c.calibration),
        }
        for c in cameras
    ]


def cache_key(material: Mapping[str, Any]) -> str:
    """A hash (32 hex digits) of the key material, with the code's fingerprint added."""
    full = {"format": CACHE_FORMAT, "code": code_fingerprint(), **material}
    text = json.dumps(full, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def entry_paths(cache_dir: Path, key: str) -> tuple[Path, Path]:
    """The detections file and the report of one entry."""
    return cache_dir / f"{key}.jsonl", cache_dir / f"{key}.report.json"


def load_entry(cache_dir: Path, key: str) -> tuple[list[DetectionRow], dict[str, Any]] | None:
    """The rows and the report (JSON data) of a complete, readable entry, else None."""
    rows_path, report_path = entry_paths(Path(cache_dir), key)
    try:
        report = json.loads(report_path.read_text(encoding="utf-8"))
        rows = read_detection_rows(rows_path)
    except (OSError, ValueError, DetectionsFileError):
        return None
    if not isinstance(report, dict) or report.get("cache_key") != key:
        return None
    if report.get("detections") != len(rows):
        return None
    return rows, report


def store_entry(
    cache_dir: Path, key: str, rows: Sequence[DetectionRow], report: Mapping[str, Any]
) -> None:
    """Write one entry (detections first, then the report that completes it)."""
    from qrgraph.io.atomic import atomic_write_text  # noqa: PLC0415

    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    rows_path, report_path = entry_paths(cache_dir, key)
    atomic_write_text(rows_path, detections_jsonl(rows))
    body = {**report, "cache_key": key}
    atomic_write_text(report_path, json.dumps(body, indent=2) + "\n")
