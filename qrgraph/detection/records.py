"""The detections file, ``detections.jsonl``: one JSON object per detection (docs/formats.md).

:func:`detection_json` turns a :class:`~qrgraph.types.Detection` and its :class:`Quality`
into one line; :func:`read_detections_jsonl` reads the file back into the same Detection
records, exactly: corners and sigmas are written as the shortest text that reads back to the
same float, and payload bytes are written as text in a named encoding (UTF-8 when they are
valid UTF-8, else Latin-1, which maps every byte to one character), so they come back
byte for byte.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal, NamedTuple

import numpy as np

from qrgraph.detection.errors import DetectionsFileError
from qrgraph.detection.payload import parse_payload
from qrgraph.errors import PayloadError
from qrgraph.types import Detection

if TYPE_CHECKING:
    from collections.abc import Iterable

PayloadEncoding = Literal["utf-8", "latin-1"]
PAYLOAD_ENCODINGS: Final = ("utf-8", "latin-1")
FACT_KEYS: Final = ("kind", "size_m", "x_m", "y_m", "z_m", "yaw_rad", "mount")
"""Parsed payload fields of a line (:class:`~qrgraph.types.PayloadFacts`), null if unknown."""
REQUIRED_KEYS: Final = ("stamp_ns", "camera", "family", "id", "corners_px", "quality")


class Quality(NamedTuple):
    """How a detection was measured, besides its ``sigma_px``.

    ``decoder`` names what found it (``zxing``, ``zbar``, ``opencv``, ``cv2.aruco:tag36h11``,
    ``apriltag_msgs:36h11``); ``refined`` says whether the corners were refined to sub-pixel
    (None: unknown, as for recorded detections); ``px_per_module`` is the shortest symbol edge
    over its module count; ``edge_rms_px`` the scatter of the edge points about the fitted
    border lines (QR codes whose edges were fitted).
    """

    decoder: str
    refined: bool | None = None
    px_per_module: float | None = None
    edge_rms_px: float | None = None


class DetectionRow(NamedTuple):
    """One line of a detections file: the detection and how it was measured."""

    detection: Detection
    quality: Quality


def payload_text(payload: bytes) -> tuple[str, PayloadEncoding]:
    """Payload bytes as text and the encoding that gives the same bytes back."""
    try:
        return payload.decode("utf-8"), "utf-8"
    except UnicodeDecodeError:
        return payload.decode("latin-1"), "latin-1"


def payload_bytes(text: str, encoding: str, where: str) -> bytes:
    """The bytes of a payload written by :func:`payload_text`."""
    if encoding not in PAYLOAD_ENCODINGS:
        msg = (
            f"{where}: payload_encoding is {encoding!r}, expected one of {list(PAYLOAD_ENCODINGS)}"
        )
        raise DetectionsFileError(msg)
    try:
        return text.encode(encoding)
    except UnicodeEncodeError as err:
        msg = f"{where}: payload is not {encoding} text ({err.reason} at {err.start})"
        raise DetectionsFileError(msg) from err


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None else round(float(value), digits)


@functools.lru_cache(maxsize=4096)
def _payload_facts(payload: bytes) -> tuple[tuple[tuple[str, Any], ...], str | None]:
    """The parsed fields of a payload as (key, value) pairs, or nulls and why it failed.

    Remembered per payload: a session's detections carry the same few payloads again and
    again, and parsing each anew cost more than writing its line.
    """
    try:
        parsed = parse_payload(payload)
    except PayloadError as err:
        return tuple(dict.fromkeys(FACT_KEYS).items()), str(err)
    return tuple((key, getattr(parsed, key)) for key in FACT_KEYS), None


def detection_json(det: Detection, quality: Quality | None = None) -> dict[str, Any]:
    """The JSON object of one detection (one line of ``detections.jsonl``).

    The payload is parsed again (:func:`~qrgraph.detection.payload.parse_payload`) for its
    fields; a rejected payload has them null and its reason in ``payload_error``.
    """
    quality = Quality(decoder=det.source) if quality is None else quality
    row: dict[str, Any] = {
        "stamp_ns": int(det.stamp_ns),
        "camera": det.camera,
        "family": det.family,
        "id": det.landmark_id,
        "corners_px": np.asarray(det.corners_px, dtype=np.float64).tolist(),
        "payload": None,
        "payload_encoding": None,
    }
    facts: tuple[tuple[str, Any], ...] = tuple(dict.fromkeys(FACT_KEYS).items())
    error = None
    if det.payload is not None:
        row["payload"], row["payload_encoding"] = payload_text(det.payload)
        facts, error = _payload_facts(det.payload)
    row.update(facts)
    row["payload_error"] = error
    row["quality"] = {
        "sigma_px": float(det.sigma_px),
        "refined": quality.refined,
        "px_per_module": _round(quality.px_per_module),
        "edge_rms_px": _round(quality.edge_rms_px),
    }
    row["decoder"] = quality.decoder
    row["source"] = det.source
    return row


def detection_line(row: DetectionRow) -> str:
    """One line of a detections file, its newline included (see :func:`detections_jsonl`)."""
    text = json.dumps(
        detection_json(row.detection, row.quality),
        ensure_ascii=False,
        allow_nan=False,
        separators=(",", ":"),
    )
    if any(char in text for char in _LINE_BREAK_CHARS):  # rare: str.translate is slow
        text = text.translate(_LINE_BREAKS)
    return text + "\n"


def detections_jsonl(rows: Iterable[DetectionRow]) -> str:
    """The text of a detections file: one compact JSON object per line, UTF-8.

    Text is written as it is, except characters that some readers take for line breaks.

    Raises :class:`ValueError` for a detection with non-finite corners or sigma, which JSON
    cannot hold (the detector never makes one).
    """
    return "".join(map(detection_line, rows))


_LINE_BREAKS: Final = {0x85: "\\u0085", 0x2028: "\\u2028", 0x2029: "\\u2029"}
"""Characters some readers take for line breaks, escaped (JSON escapes the others)."""
_LINE_BREAK_CHARS: Final = tuple(map(chr, _LINE_BREAKS))


def _field(obj: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:  # noqa: ANN401
    value = obj.get(key)
    if not isinstance(value, kind) or isinstance(value, bool):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        msg = f"{where}: {key!r} must be {names}, found {value!r}"
        raise DetectionsFileError(msg)
    return value


def _optional(obj: dict[str, Any], key: str, kind: type, where: str) -> Any:  # noqa: ANN401
    return None if obj.get(key) is None else _field(obj, key, kind, where)


def _corners(value: object, where: str) -> np.ndarray:
    ok = (
        isinstance(value, list)
        and len(value) == 4
        and all(
            isinstance(c, list)
            and len(c) == 2
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in c)
            for c in value
        )
    )
    if not ok:
        msg = f"{where}: 'corners_px' must be 4 [x, y] pairs of numbers, found {value!r}"
        raise DetectionsFileError(msg)
    corners = np.array(value, dtype=np.float64)
    if not np.isfinite(corners).all():  # pragma: no cover - JSON numbers are finite
        msg = f"{where}: 'corners_px' must be finite, found {value!r}"
        raise DetectionsFileError(msg)
    return corners


def detection_row(obj: object, where: str) -> DetectionRow:
    """One parsed line of a detections file as a row; DetectionsFileError names ``where``."""
    if not isinstance(obj, dict):
        msg = f"{where}: expected a JSON object, found {type(obj).__name__}"
        raise DetectionsFileError(msg)
    missing = [key for key in REQUIRED_KEYS if key not in obj]
    if missing:
        msg = f"{where}: missing {missing}; a detection line has {list(REQUIRED_KEYS)}"
        raise DetectionsFileError(msg)
    quality = _field(obj, "quality", dict, where)
    sigma_px = float(_field(quality, "sigma_px", (int, float), where + " quality"))
    payload = None
    text = _optional(obj, "payload", str, where)
    if text is not None:
        payload = payload_bytes(text, str(obj.get("payload_encoding")), where)
    source = _optional(obj, "source", str, where) or ""
    det = Detection(
        stamp_ns=_field(obj, "stamp_ns", int, where),
        camera=_field(obj, "camera", str, where),
        family=_field(obj, "family", str, where),
        landmark_id=_field(obj, "id", str, where),
        corners_px=_corners(obj["corners_px"], where),
        payload=payload,
        sigma_px=sigma_px,
        source=source,
    )
    refined = quality.get("refined")
    return DetectionRow(
        detection=det,
        quality=Quality(
            decoder=_optional(obj, "decoder", str, where) or source,
            refined=refined if isinstance(refined, bool) else None,
            px_per_module=_optional(quality, "px_per_module", (int, float), where),  # type: ignore[arg-type]
            edge_rms_px=_optional(quality, "edge_rms_px", (int, float), where),  # type: ignore[arg-type]
        ),
    )


def detection_rows(lines: Iterable[str], name: str) -> list[DetectionRow]:
    """The rows of the lines of a detections file named ``name``; blank lines are skipped."""
    rows: list[DetectionRow] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{name}:{number}"
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as err:
            msg = f"{where}: not valid JSON ({err.msg} at column {err.colno})"
            raise DetectionsFileError(msg) from err
        rows.append(detection_row(obj, where))
    return rows


def read_detection_rows(path: Path) -> list[DetectionRow]:
    """Every line of a detections file, with its quality; blank lines are skipped."""
    path = Path(path)
    with path.open(encoding="utf-8") as stream:
        return detection_rows(stream, str(path))


def read_detections_jsonl(path: Path) -> list[Detection]:
    """The detections of a ``detections.jsonl`` file, in file order, as the detector made them.

    Raises :class:`~qrgraph.detection.errors.DetectionsFileError` naming the line of the first
    malformed one, and :class:`FileNotFoundError` if the file is missing.
    """
    return [row.detection for row in read_detection_rows(path)]
