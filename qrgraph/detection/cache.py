"""A cache of detection runs, so that a re-run with the same inputs and settings skips detection.

An entry is keyed by a hash of everything that decides the detections:

- the inputs: every file of the recording (or every image), by resolved path, size and
  modification time (nanoseconds);
- the cameras read (names, topics, calibrations) and the settings (decoder, tag dictionaries);
- the code: the qrgraph version, a hash of the sources of :mod:`qrgraph.detection` and of the
  image decoding in :mod:`qrgraph.io.ros`, and the versions of OpenCV, zxing-cpp and pyzbar.

An entry is two files in the cache folder: ``<key>.jsonl`` (a detections file) and
``<key>.report.json`` (the run's report), written in that order, each atomically; the report
is what marks the entry complete. Deleting the folder is always safe. An entry that cannot be
read is treated as missing and rewritten.

While a run is going, its progress is appended to ``<key>.journal.jsonl`` (:class:`Journal`):
a header line naming the key, then chunks of detection lines, each closed by a checkpoint line
holding the number of input messages (or images) done, the number of rows so far and the run's
counts. Chunks are flushed and fsynced as frames complete (at most every
:data:`CHECKPOINT_INTERVAL_S`), so a
run that is interrupted or killed resumes after its last checkpoint instead of detecting those
frames again. On reading, every line is validated; whatever follows the last valid checkpoint
(rows without a checkpoint, a line cut off by the interruption) is dropped and counted in
bytes. The journal is deleted once the complete entry is stored.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from importlib import metadata
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Final, NamedTuple

from qrgraph import __version__
from qrgraph.detection.errors import DetectionsFileError
from qrgraph.detection.records import (
    DetectionRow,
    detection_row,
    detection_rows,
)

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Mapping, Sequence

    from qrgraph.types import Camera, CameraCalibration

CACHE_DIR_NAME: Final = ".qrgraph-cache"
CACHE_FORMAT: Final = 1
CHECKPOINT_INTERVAL_S: Final = 0.5
"""Least time between two checkpoints of a run's journal."""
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


class Entry(NamedTuple):
    """A complete cache entry: its rows, its report (JSON data) and its detections file's text."""

    rows: list[DetectionRow]
    report: dict[str, Any]
    jsonl: str


def load_entry(cache_dir: Path, key: str) -> Entry | None:
    """A complete, readable entry, else None."""
    rows_path, report_path = entry_paths(Path(cache_dir), key)
    try:
        report = json.loads(report_path.read_text(encoding="utf-8"))
        jsonl = rows_path.read_text(encoding="utf-8")
        rows = detection_rows(jsonl.split("\n"), str(rows_path))
    except (OSError, ValueError, DetectionsFileError):
        return None
    if not isinstance(report, dict) or report.get("cache_key") != key:
        return None
    if report.get("detections") != len(rows):
        return None
    return Entry(rows, report, jsonl)


def store_entry(cache_dir: Path, key: str, jsonl: str, report: Mapping[str, Any]) -> None:
    """Write one entry (the detections file's text first, then the report that completes it)."""
    from qrgraph.io.atomic import atomic_write_text  # noqa: PLC0415

    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    rows_path, report_path = entry_paths(cache_dir, key)
    atomic_write_text(rows_path, jsonl)
    body = {**report, "cache_key": key}
    atomic_write_text(report_path, json.dumps(body, indent=2) + "\n")


def journal_path(cache_dir: Path, key: str) -> Path:
    """The progress journal of one entry's run."""
    return Path(cache_dir) / f"{key}.journal.jsonl"


class Resumed(NamedTuple):
    """What a journal held: rows and counts of the first ``done`` inputs, and the dropped tail.

    ``lines`` holds each row's line as written (newline included).
    """

    rows: list[DetectionRow]
    lines: list[str]
    done: int
    state: dict[str, Any]
    dropped_bytes: int


def _checkpoint(obj: object, rows: int) -> tuple[int, dict[str, Any]] | None:
    """``(done, state)`` of a checkpoint line that closes ``rows`` rows, else None."""
    if not isinstance(obj, dict) or set(obj) != {"checkpoint"}:
        return None
    mark = obj["checkpoint"]
    ok = (
        isinstance(mark, dict)
        and isinstance(mark.get("done"), int)
        and mark.get("rows") == rows
        and isinstance(mark.get("state"), dict)
    )
    return (mark["done"], mark["state"]) if ok else None


class Journal:
    """The append-only progress of one run of a cache entry (see the module docstring)."""

    def __init__(
        self, cache_dir: Path, key: str, *, interval_s: float = CHECKPOINT_INTERVAL_S
    ) -> None:
        self.path = journal_path(cache_dir, key)
        self.key = key
        self.interval_s = interval_s
        self._stream: IO[str] | None = None
        self._written = 0
        self._last = time.monotonic()

    def resume(self) -> Resumed | None:
        """The progress of an interrupted run; opens the journal for appending after it.

        A journal that is missing, for another key, or without a valid checkpoint is started
        afresh (None). The file is cut back to its last valid checkpoint.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        resumed = self._read()
        if resumed is None:
            self._stream = self.path.open("w", encoding="utf-8")
            self._write_line({"journal": self.key, "format": CACHE_FORMAT})
            return None
        with self.path.open("r+b") as stream:
            stream.truncate(self.path.stat().st_size - resumed.dropped_bytes)
        self._stream = self.path.open("a", encoding="utf-8")
        self._written = len(resumed.rows)
        return resumed

    def _read(self) -> Resumed | None:
        try:
            data = self.path.read_bytes()
        except OSError:
            return None
        lines = data.split(b"\n")
        try:
            header = json.loads(lines[0])
        except ValueError:
            return None
        if header != {"journal": self.key, "format": CACHE_FORMAT}:
            return None
        rows: list[DetectionRow] = []
        texts: list[str] = []
        best: tuple[int, int, dict[str, Any], int] | None = None  # rows, done, state, end
        offset = len(lines[0]) + 1
        for number, line in enumerate(lines[1:-1], start=2):  # the last piece has no newline
            try:
                obj = json.loads(line)
                mark = _checkpoint(obj, len(rows))
                if mark is None:
                    rows.append(detection_row(obj, f"{self.path}:{number}"))
                    texts.append(line.decode("utf-8") + "\n")
            except (ValueError, DetectionsFileError):
                break
            offset += len(line) + 1
            if mark is not None:
                best = (len(rows), mark[0], mark[1], offset)
        if best is None:
            return None
        n, done, state, end = best
        return Resumed(rows[:n], texts[:n], done, state, len(data) - end)

    def checkpoint(
        self, done: int, lines: Sequence[str], state: Callable[[], dict[str, Any]]
    ) -> bool:
        """Append the rows' ``lines`` beyond those written, and a checkpoint after ``done`` inputs.

        Writes at most every ``interval_s`` (``interval_s`` 0 writes every time); returns
        whether it wrote.
        """
        now = time.monotonic()
        if self._stream is None or now - self._last < self.interval_s:
            return False
        self._last = now
        if len(lines) > self._written:
            self._stream.write("".join(lines[self._written :]))
        self._written = len(lines)
        self._write_line({"checkpoint": {"done": done, "rows": len(lines), "state": state()}})
        return True

    def _write_line(self, obj: Mapping[str, Any]) -> None:
        assert self._stream is not None
        self._stream.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._stream.flush()
        os.fsync(self._stream.fileno())

    def close(self, *, remove: bool) -> None:
        """Close the journal; ``remove`` deletes it (its entry is complete)."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if remove:
            self.path.unlink(missing_ok=True)
