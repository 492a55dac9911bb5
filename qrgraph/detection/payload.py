"""Parse untrusted QR payload bytes into :class:`~qrgraph.types.PayloadFacts`.

The bytes are decoded as UTF-8 (falling back to latin-1, which never fails), a UTF-8 byte
order mark and surrounding whitespace are stripped, and the text is read as one of three
formats:

``json``
    A JSON object such as ``{"id": 7, "x": 4.0, "y": 2.0, "z": 0.8, "yaw": 90, "size": 0.14}``.
    Lengths are metres unless ``"unit"`` is ``"m"``, ``"cm"`` or ``"mm"`` (it scales x, y, z and
    size); ``yaw`` is degrees; ``"mount"`` is ``"wall"``, ``"floor"`` or ``"ceiling"``. Keys are
    those of :data:`JSON_KEYS`, case-sensitive; other keys are ignored; a missing or ``null``
    field is unknown. Only text starting with ``{`` is tried as JSON.
``paper``
    The format of Li, Yu & Sheng (2023): ``{id: 1; position x: 40; position y: 20; part: 1;
    size: 14 cm}``. Keys are case-insensitive and whitespace inside them is ignored; unknown
    keys are ignored. Lengths are centimetres unless a unit (``cm``, ``m``, ``mm``) follows.
    ``part`` k in 1..4 is a wall code facing (k - 1) * 90 degrees. Height is unknown.
``text``
    Anything else, including JSON values that are not objects (``42``, ``[1, 2]``): the whole
    stripped text, unchanged, is the landmark id.

A payload starting with ``{`` that is not valid JSON is rejected as truncated JSON if it
contains ``"id"`` or its first key is quoted; otherwise it is read as the paper format if it
contains ``:``, and as a plain-text id if not.

Landmark ids are at most :data:`MAX_ID_CHARS` characters and contain no control, format or
surrogate characters (Unicode categories Cc, Cf, Cs); JSON and paper ids are stripped of
surrounding whitespace, and integer JSON ids become decimal text.

Every rejection raises :class:`~qrgraph.errors.PayloadError` whose message is
``"<reason>: <details>"``, where the reason is one of :data:`REJECTION_REASONS`, so that
callers can count rejections by ``str(err).partition(": ")[0]``.
"""

from __future__ import annotations

import json
import math
import re
import reprlib
import unicodedata
from typing import TYPE_CHECKING, Final

from qrgraph.errors import PayloadError, shorten
from qrgraph.geometry import MAX_ABS_COORDINATE_M as _MAX_ABS_COORDINATE_M
from qrgraph.types import Mount, PayloadFacts

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping

    from qrgraph.types import Detection

JSON_KEYS: Final = ("id", "x", "y", "z", "yaw", "size", "mount", "unit")
"""Keys read from a JSON payload; any other key is ignored."""

MAX_ID_CHARS: Final = 128
"""Longest accepted landmark id, in characters."""

SIZE_RANGE_M: Final = (0.01, 5.0)
"""Accepted symbol sizes (m), inclusive."""

MAX_ABS_COORDINATE_M: Final = _MAX_ABS_COORDINATE_M
"""Largest accepted absolute value of a payload coordinate (m); maps and tf share it."""

_EMPTY: Final = "empty payload"
_MALFORMED_JSON: Final = "truncated or malformed JSON"
_MALFORMED_PAPER: Final = "malformed paper payload"
_DUPLICATE_KEY: Final = "duplicate key"
_MISSING_ID: Final = "missing id"
_BAD_ID: Final = "bad id"
_EMPTY_ID: Final = "empty id"
_LONG_ID: Final = "id too long"
_CONTROL_CHAR: Final = "control character in id"
_WRONG_TYPE: Final = "wrong type"
_BAD_NUMBER: Final = "bad number"
_NON_FINITE: Final = "non-finite number"
_COORDINATE_RANGE: Final = "coordinate out of range"
_SIZE_RANGE: Final = "size out of range"
_UNKNOWN_UNIT: Final = "unknown unit"
_UNKNOWN_MOUNT: Final = "unknown mount"
_BAD_PART: Final = "bad part"

REJECTION_REASONS: Final = (
    _EMPTY,
    _MALFORMED_JSON,
    _MALFORMED_PAPER,
    _DUPLICATE_KEY,
    _MISSING_ID,
    _BAD_ID,
    _EMPTY_ID,
    _LONG_ID,
    _CONTROL_CHAR,
    _WRONG_TYPE,
    _BAD_NUMBER,
    _NON_FINITE,
    _COORDINATE_RANGE,
    _SIZE_RANGE,
    _UNKNOWN_UNIT,
    _UNKNOWN_MOUNT,
    _BAD_PART,
)
"""Every reason a :class:`~qrgraph.errors.PayloadError` message can start with."""

_UTF8_BOM: Final = b"\xef\xbb\xbf"
_BOM_CHAR: Final = "\ufeff"
_UNIT_DIVISORS: Final = {"m": 1, "cm": 100, "mm": 1000}
"""Divisor turning a length in each unit into metres (division rounds correctly)."""
_MOUNTS: Final[dict[str, Mount]] = {"wall": "wall", "floor": "floor", "ceiling": "ceiling"}
_BAD_ID_CATEGORIES: Final = frozenset({"Cc", "Cf", "Cs"})
_PAPER_NUMBER: Final = re.compile(
    r"(?P<number>[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?)\s*(?P<unit>\S*)"
)
_PAPER_PART: Final = re.compile(r"[+-]?[0-9]{1,9}")

_repr = reprlib.Repr()
_repr.maxlevel = 2
_repr.maxstring = 40
_repr.maxother = 40
_repr.maxlong = 40


def parse_payload(data: bytes) -> PayloadFacts:
    """Facts about a landmark stated by the payload ``data`` of its QR code.

    Raises :class:`~qrgraph.errors.PayloadError` (message ``"<reason>: <details>"``) if the
    payload is rejected; see the module docstring for the formats.
    """
    text = _decode(data)
    if not text:
        msg = f"{_EMPTY}: {len(data)} bytes hold no text besides whitespace"
        raise PayloadError(msg)
    if text.startswith("{"):
        facts = _parse_braced(text)
        if facts is not None:
            return facts
    return PayloadFacts(landmark_id=_check_id(text, "payload text"), kind="text")


def _decode(data: bytes) -> str:
    raw = bytes(data).strip().removeprefix(_UTF8_BOM)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    while True:
        stripped = text.strip().strip(_BOM_CHAR)
        if stripped == text:
            return text
        text = stripped


def _parse_braced(text: str) -> PayloadFacts | None:
    """Facts of a payload starting with ``{``, or None if it is a plain-text id after all."""
    try:
        obj = json.loads(text, object_pairs_hook=_unique_pairs)
    except (ValueError, RecursionError) as err:
        if '"id"' in text or text[1:].lstrip().startswith('"'):
            msg = f"{_MALFORMED_JSON}: {err}"
            raise PayloadError(msg) from err
        if ":" in text:
            return _parse_paper(text)
        return None
    if not isinstance(obj, dict):  # pragma: no cover - JSON text starting with "{" is an object
        return None
    return _parse_json_object(obj)


def _unique_pairs(pairs: list[tuple[str, object]]) -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in pairs:
        if key in out:
            msg = f"{_DUPLICATE_KEY}: JSON key {_repr.repr(key)} appears more than once"
            raise PayloadError(msg)
        out[key] = value
    return out


def _parse_json_object(obj: Mapping[str, object]) -> PayloadFacts:
    landmark_id = _json_id(obj.get("id"))
    divisor = _json_unit_divisor(obj.get("unit"))
    x_m, y_m, z_m = (_json_coordinate(obj, key, divisor) for key in ("x", "y", "z"))
    size = _json_number(obj, "size")
    yaw_deg = _json_number(obj, "yaw")
    return PayloadFacts(
        landmark_id=landmark_id,
        kind="json",
        size_m=None if size is None else _check_size(size / divisor, "JSON field 'size'"),
        x_m=x_m,
        y_m=y_m,
        z_m=z_m,
        yaw_rad=None if yaw_deg is None else _wrap_deg_to_rad(yaw_deg),
        mount=_json_mount(obj.get("mount")),
    )


def _json_id(value: object) -> str:
    if value is None:
        msg = f"{_MISSING_ID}: JSON object has no 'id' (or it is null)"
        raise PayloadError(msg)
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        msg = (
            f"{_BAD_ID}: JSON field 'id' must be a string or an integer,"
            f" found {type(value).__name__} {_repr.repr(value)}"
        )
        raise PayloadError(msg)
    if isinstance(value, float):
        if not (math.isfinite(value) and value.is_integer()):
            msg = f"{_BAD_ID}: JSON field 'id' must be an integer, found {_repr.repr(value)}"
            raise PayloadError(msg)
        value = int(value)
    text = str(value).strip() if isinstance(value, str) else str(value)
    return _check_id(text, "JSON field 'id'")


def _json_unit_divisor(value: object) -> int:
    if value is None:
        return 1
    if not isinstance(value, str):
        msg = (
            f"{_WRONG_TYPE}: JSON field 'unit' must be a string,"
            f" found {type(value).__name__} {_repr.repr(value)}"
        )
        raise PayloadError(msg)
    return _unit_divisor(value, "JSON field 'unit'")


def _json_mount(value: object) -> Mount | None:
    if value is None:
        return None
    if not isinstance(value, str):
        msg = (
            f"{_WRONG_TYPE}: JSON field 'mount' must be a string,"
            f" found {type(value).__name__} {_repr.repr(value)}"
        )
        raise PayloadError(msg)
    mount = _MOUNTS.get(value.strip().lower())
    if mount is None:
        msg = (
            f"{_UNKNOWN_MOUNT}: JSON field 'mount' must be one of {list(_MOUNTS)},"
            f" found {_repr.repr(value)}"
        )
        raise PayloadError(msg)
    return mount


def _json_number(obj: Mapping[str, object], key: str) -> float | None:
    value = obj.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        msg = (
            f"{_WRONG_TYPE}: JSON field {key!r} must be a number,"
            f" found {type(value).__name__} {_repr.repr(value)}"
        )
        raise PayloadError(msg)
    try:
        number = float(value)
    except OverflowError as err:
        msg = f"{_NON_FINITE}: JSON field {key!r} = {_repr.repr(value)} does not fit a float"
        raise PayloadError(msg) from err
    if not math.isfinite(number):
        msg = f"{_NON_FINITE}: JSON field {key!r} must be finite, found {number}"
        raise PayloadError(msg)
    return number


def _json_coordinate(obj: Mapping[str, object], key: str, divisor: int) -> float | None:
    number = _json_number(obj, key)
    return None if number is None else _check_coordinate(number / divisor, f"JSON field {key!r}")


def _parse_paper(text: str) -> PayloadFacts:
    if not text.endswith("}"):
        msg = f"{_MALFORMED_PAPER}: {_repr.repr(text)} does not end with '}}'"
        raise PayloadError(msg)
    body = text[1:-1]
    if "{" in body or "}" in body:
        msg = f"{_MALFORMED_PAPER}: {_repr.repr(text)} has nested braces"
        raise PayloadError(msg)
    fields: dict[str, str] = {}
    for segment in body.split(";"):
        if not segment.strip():
            continue
        key, colon, value = segment.partition(":")
        norm_key = "".join(key.split()).lower()
        if not colon or not norm_key:
            msg = f"{_MALFORMED_PAPER}: part {_repr.repr(segment.strip())} is not 'key: value'"
            raise PayloadError(msg)
        if norm_key in fields:
            msg = f"{_DUPLICATE_KEY}: paper key {_repr.repr(key.strip())} appears more than once"
            raise PayloadError(msg)
        fields[norm_key] = value.strip()
    if "id" not in fields:
        found = shorten(str(sorted(fields)))
        msg = f"{_MISSING_ID}: paper payload has no 'id' key; keys found: {found}"
        raise PayloadError(msg)
    landmark_id = _check_id(fields["id"], "paper field 'id'")
    x_text, y_text = fields.get("positionx"), fields.get("positiony")
    size_text, part_text = fields.get("size"), fields.get("part")
    x_m = (
        None
        if x_text is None
        else _check_coordinate(_paper_length(x_text, "position x"), "paper field 'position x'")
    )
    y_m = (
        None
        if y_text is None
        else _check_coordinate(_paper_length(y_text, "position y"), "paper field 'position y'")
    )
    size_m = (
        None
        if size_text is None
        else _check_size(_paper_length(size_text, "size"), "paper field 'size'")
    )
    yaw_rad = None if part_text is None else _paper_part_yaw(part_text)
    return PayloadFacts(
        landmark_id=landmark_id,
        kind="paper",
        size_m=size_m,
        x_m=x_m,
        y_m=y_m,
        yaw_rad=yaw_rad,
        mount=None if yaw_rad is None else "wall",
    )


def _paper_length(value: str, label: str) -> float:
    """Metres from a paper length such as ``40``, ``40 cm``, ``0.4 m`` or ``400 mm``."""
    match = _PAPER_NUMBER.fullmatch(value)
    if match is None:
        msg = (
            f"{_BAD_NUMBER}: paper field {label!r} must be a number with an optional unit"
            f" {list(_UNIT_DIVISORS)}, found {_repr.repr(value)}"
        )
        raise PayloadError(msg)
    number = float(match["number"])
    if not math.isfinite(number):
        msg = f"{_NON_FINITE}: paper field {label!r} = {_repr.repr(value)} does not fit a float"
        raise PayloadError(msg)
    unit = match["unit"] or "cm"
    return number / _unit_divisor(unit, f"paper field {label!r}")


def _paper_part_yaw(value: str) -> float:
    part = int(value) if _PAPER_PART.fullmatch(value) else None
    if part is None or not 1 <= part <= 4:
        msg = f"{_BAD_PART}: paper field 'part' must be 1, 2, 3 or 4, found {_repr.repr(value)}"
        raise PayloadError(msg)
    return _wrap_deg_to_rad(90.0 * (part - 1))


def _unit_divisor(unit: str, where: str) -> int:
    divisor = _UNIT_DIVISORS.get(unit.strip().lower())
    if divisor is None:
        msg = (
            f"{_UNKNOWN_UNIT}: {where} has unit {_repr.repr(unit)},"
            f" expected one of {list(_UNIT_DIVISORS)}"
        )
        raise PayloadError(msg)
    return divisor


def _check_id(text: str, where: str) -> str:
    if not text:
        msg = f"{_EMPTY_ID}: {where} is empty"
        raise PayloadError(msg)
    if len(text) > MAX_ID_CHARS:
        msg = f"{_LONG_ID}: {where} has {len(text)} characters, at most {MAX_ID_CHARS} allowed"
        raise PayloadError(msg)
    bad = next((c for c in text if unicodedata.category(c) in _BAD_ID_CATEGORIES), None)
    if bad is not None:
        msg = (
            f"{_CONTROL_CHAR}: {where} {_repr.repr(text)} contains"
            f" U+{ord(bad):04X} ({unicodedata.category(bad)})"
        )
        raise PayloadError(msg)
    return text


def _check_coordinate(value_m: float, where: str) -> float:
    if not abs(value_m) <= MAX_ABS_COORDINATE_M:
        msg = (
            f"{_COORDINATE_RANGE}: {where} is {value_m} m,"
            f" expected at most {MAX_ABS_COORDINATE_M} m in magnitude"
        )
        raise PayloadError(msg)
    return value_m


def _check_size(value_m: float, where: str) -> float:
    low, high = SIZE_RANGE_M
    if not low <= value_m <= high:
        msg = f"{_SIZE_RANGE}: {where} is {value_m} m, expected {low} m to {high} m"
        raise PayloadError(msg)
    return value_m


def _wrap_deg_to_rad(angle_deg: float) -> float:
    """Radians in (-pi, pi] of a finite angle in degrees (wrapped in degrees, exactly)."""
    wrapped = math.fmod(angle_deg, 360.0)
    if wrapped <= -180.0:
        wrapped += 360.0
    elif wrapped > 180.0:
        wrapped -= 360.0
    angle_rad = math.radians(wrapped)
    return math.pi if angle_rad <= -math.pi or angle_rad > math.pi else angle_rad


def payload_facts(detections: Iterable[Detection]) -> tuple[dict[str, PayloadFacts], list[str]]:
    """Facts of each landmark's first parsable payload, and the refused payloads with reasons."""
    facts: dict[str, PayloadFacts] = {}
    refused: list[str] = []
    tried: set[bytes] = set()
    for det in detections:
        if det.payload is None or det.payload in tried:
            continue
        tried.add(det.payload)
        try:
            parsed = parse_payload(det.payload)
        except PayloadError as err:
            refused.append(f"payload of {shorten(det.landmark_id)!r}: {err}")
            continue
        facts.setdefault(det.landmark_id, parsed)
    return facts, refused
