"""A cache of detection runs, so that a re-run with the same inputs and settings skips detection.

An entry is keyed by a hash of everything that decides the detections:

- the inputs: every file of the recording (or every image), by resolved path, size and the
  SHA-256 of its bytes (a file's modification time can be restored, its content cannot);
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

:func:`detect_cached` and :func:`detect_images_cached` run a detection of a recording or of
image files (:mod:`qrgraph.detection.stream`) through this cache: a hit returns the stored
run, a miss detects (resuming from the journal) and stores it. :func:`cached_detections` is
the solver's entry point.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from dataclasses import replace
from importlib import metadata
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Final, NamedTuple

from qrgraph import __version__
from qrgraph.detection.errors import DetectionsFileError
from qrgraph.detection.records import (
    DetectionRow,
    detection_line,
    detection_row,
    detection_rows,
)
from qrgraph.detection.report import DetectReport, DetectTally
from qrgraph.detection.stream import (
    IMAGE_CAMERA,
    DetectSettings,
    detect_images,
    detect_recording_rows,
)
from qrgraph.detection.tags import tag_warnings
from qrgraph.errors import QrgraphError
from qrgraph.io.digest import sha256_file
from qrgraph.types import info

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence

    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import Camera, CameraCalibration, Detection

    RowSource = Callable[["DetectTally", int, Callable[[int], None] | None], Iterable[DetectionRow]]
    """``(tally, start, checkpoint) -> rows``: a detection run from its ``start``-th input on."""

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
    """``[path, size, sha256]`` of each file, paths resolved: the content, not its mtime."""
    out: list[list[object]] = []
    for path in paths:
        stat = Path(path).stat()
        out.append([str(Path(path).resolve()), stat.st_size, sha256_file(Path(path))])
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
        try:
            self._stream.write(json.dumps(obj, separators=(",", ":")) + "\n")
            self._stream.flush()
            os.fsync(self._stream.fileno())
        except OSError as err:  # a full disk, say: name the journal in the one-line error
            with contextlib.suppress(OSError):  # its buffer cannot be written either
                self._stream.close()
            self._stream = None
            raise OSError(err.errno, err.strerror, str(self.path)) from err

    def close(self, *, remove: bool) -> None:
        """Close the journal; ``remove`` deletes it (its entry is complete)."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if remove:
            self.path.unlink(missing_ok=True)


# --------------------------------------------------------------------------- cached runs


class DetectRun(NamedTuple):
    """The rows of a detection run, its report and the text of its detections file."""

    rows: list[DetectionRow]
    report: DetectReport
    jsonl: str


def _resumable(
    journal: Journal | None, tally: DetectTally, rows_of: RowSource
) -> tuple[list[DetectionRow], str, DetectTally]:
    """The rows, detections file text and counts of a run, resumed from ``journal``.

    Each row is written into its line once, as it comes; the journal's checkpoints and the
    detections file take those lines.
    """
    resumed = None if journal is None else journal.resume()
    rows: list[DetectionRow] = []
    lines: list[str] = []
    start = 0
    if resumed is not None:
        try:
            tally = DetectTally.from_state(resumed.state)
        except (KeyError, TypeError, ValueError, QrgraphError):
            resumed = None
            assert journal is not None
            journal.close(remove=True)
            journal.resume()
    if resumed is not None:
        rows, lines, start = resumed.rows, resumed.lines, resumed.done
        note = (
            f"resumed an interrupted run after {start} frames ({len(rows)} detections) from"
            f" the cache's journal"
        )
        if resumed.dropped_bytes:
            note += f"; dropped {resumed.dropped_bytes} bytes written after its last checkpoint"
        tally.findings.append(info("detection_resumed", note, frames=start))

    def checkpoint(done: int) -> None:
        assert journal is not None
        journal.checkpoint(start + done, lines, tally.state)

    try:
        for row in rows_of(tally, start, None if journal is None else checkpoint):
            rows.append(row)
            lines.append(detection_line(row))
    finally:
        if journal is not None:
            journal.close(remove=False)
    return rows, "".join(lines), tally


def _through_cache(
    material: Mapping[str, Any],
    cache_dir: Path | None,
    detect: Callable[[Journal | None], DetectRun],
) -> DetectRun:
    started = time.perf_counter()
    key = cache_key(material) if cache_dir is not None else ""
    if cache_dir is not None:
        entry = load_entry(cache_dir, key)
        if entry is not None:
            try:
                report = DetectReport.from_json(entry.report)
            except (KeyError, TypeError, ValueError, QrgraphError):
                pass
            else:
                elapsed = time.perf_counter() - started
                cached = replace(report, cached=True, elapsed_s=elapsed)
                return DetectRun(entry.rows, cached, entry.jsonl)
    journal = None if cache_dir is None else Journal(cache_dir, key)
    run = detect(journal)
    if cache_dir is not None and journal is not None:
        store_entry(cache_dir, key, run.jsonl, run.report.to_json())
        journal.close(remove=True)
    return run


def detect_cached(
    recording: Recording,
    layout: SessionLayout,
    settings: DetectSettings,
    cache_dir: Path | None,
    *,
    workers: int | None = None,
    on_frame: Callable[[], None] | None = None,
) -> DetectRun:
    """:func:`~qrgraph.detection.stream.detect_recording_rows` over a whole recording, cached.

    The cache in ``cache_dir`` is keyed (see the module docstring) by the recording's files
    (path, size and SHA-256), the cameras of ``layout`` (topics, calibrations),
    ``settings`` and the detection code; a hit returns the stored rows and report
    (``report.cached``). ``cache_dir`` None detects without the cache.
    """
    material = {
        "inputs": files_fingerprint(recording.files),
        "cameras": cameras_json(layout.cameras),
        "settings": settings.to_json(),
    }

    def rows_of(
        tally: DetectTally, start: int, checkpoint: Callable[[int], None] | None
    ) -> Iterator[DetectionRow]:
        return detect_recording_rows(
            recording,
            layout,
            decoder=settings.decoder,
            tally=tally,
            on_frame=on_frame,
            workers=workers,
            tags=settings.tags,
            start=start,
            checkpoint=checkpoint,
        )

    def detect(journal: Journal | None) -> DetectRun:
        started = time.perf_counter()
        tally = DetectTally(
            findings=[*recording.findings, *layout.findings, *tag_warnings(settings.tags)]
        )
        rows, jsonl, tally = _resumable(journal, tally, rows_of)
        elapsed = time.perf_counter() - started
        report = tally.report(str(recording.path), settings.decoder, elapsed, tags=settings.tags)
        return DetectRun(rows, report, jsonl)

    return _through_cache(material, cache_dir, detect)


def cached_detections(
    recording: Recording,
    layout: SessionLayout,
    settings: DetectSettings | None = None,
    cache_dir: Path | None = None,
    *,
    workers: int | None = None,
) -> list[Detection]:
    """The detections of a recording, from the cache in ``cache_dir`` when it has them.

    The solver's entry point: the same detections as
    :func:`~qrgraph.detection.stream.detect_recording`, detected once
    per recording, cameras and settings (see :func:`detect_cached`).
    """
    settings = DetectSettings() if settings is None else settings
    run = detect_cached(recording, layout, settings, cache_dir, workers=workers)
    return [row.detection for row in run.rows]


def detect_images_cached(
    label: str,
    paths: Sequence[Path],
    calibration: CameraCalibration | None,
    settings: DetectSettings,
    cache_dir: Path | None,
    *,
    workers: int | None = None,
    on_frame: Callable[[], None] | None = None,
) -> DetectRun:
    """:func:`~qrgraph.detection.stream.detect_images` over image files, cached.

    As :func:`detect_cached`, with ``label`` naming the inputs in the report. The key covers
    the files (path, size, SHA-256), ``calibration``, ``settings``
    and the detection code. ``cache_dir`` None detects without the cache.
    """
    material = {
        "inputs": files_fingerprint(paths),
        "cameras": [{"name": IMAGE_CAMERA, "calibration": calibration_json(calibration)}],
        "settings": settings.to_json(),
    }

    def rows_of(
        tally: DetectTally, start: int, checkpoint: Callable[[int], None] | None
    ) -> Iterator[DetectionRow]:
        return detect_images(
            paths,
            settings=settings,
            calibration=calibration,
            tally=tally,
            on_frame=on_frame,
            workers=workers,
            start=start,
            checkpoint=checkpoint,
        )

    def detect(journal: Journal | None) -> DetectRun:
        started = time.perf_counter()
        tally = DetectTally(findings=tag_warnings(settings.tags))
        rows, jsonl, tally = _resumable(journal, tally, rows_of)
        elapsed = time.perf_counter() - started
        report = tally.report(label, settings.decoder, elapsed, tags=settings.tags)
        return DetectRun(rows, report, jsonl)

    return _through_cache(material, cache_dir, detect)
