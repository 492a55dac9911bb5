"""Landmark map files: JSON (YAML accepted on input) to and from :class:`LandmarkMap`.

Schema (every key but ``landmarks[].id`` is optional; ``null`` means absent)::

    {"frame": "map", "default_size_m": 0.15, "ignore_ids": ["13"],
     "landmarks": [{"id": "7", "family": "qr", "size_m": 0.14,
                    "position_m": [x, y, z], "orientation_xyzw": [qx, qy, qz, qw],
                    "position_sigma_m": 0.002, "orientation_sigma_rad": 0.01}]}

Ids may be integers or strings in the file and become strings. ``orientation_xyzw`` (ROS
order) may be any non-zero finite quaternion and is normalised on load; its sign is kept.
Unknown keys are errors, so that typos such as ``size`` for ``size_m`` do not pass silently.
Files ending in ``.yaml`` or ``.yml`` are read with ``yaml.safe_load`` (quote ids there:
YAML reads ``007`` as the integer 7); anything else is read as JSON.
"""

from __future__ import annotations

import json
import math
import reprlib
from typing import TYPE_CHECKING, Final

import numpy as np
import yaml

from qrgraph.errors import MapError, OutputError, shorten
from qrgraph.geometry import MAP_FRAME, MAX_ABS_COORDINATE_M
from qrgraph.io.atomic import atomic_write_text
from qrgraph.types import LandmarkMap, MapLandmark

if TYPE_CHECKING:
    from collections.abc import Mapping
    from pathlib import Path

    import numpy.typing as npt

TOP_LEVEL_KEYS: Final = ("frame", "default_size_m", "ignore_ids", "landmarks")
"""Keys allowed at the top level of a map file."""

LANDMARK_KEYS: Final = (
    "id",
    "family",
    "size_m",
    "position_m",
    "orientation_xyzw",
    "position_sigma_m",
    "orientation_sigma_rad",
)
"""Keys allowed in each entry of ``landmarks``."""

OUTPUT_KEYS: Final = (
    "size_estimated",
    "size_sigma_m",
    "observations",
    "reprojection_rms_px",
    "flags",
)
"""Keys ``qrgraph refine`` writes beside the schema; accepted and ignored on input, so that
its ``landmarks.json`` is valid ``--map`` input for the next run."""

SIZE_RANGE_M: Final = (0.01, 5.0)
"""Accepted symbol sizes (m), inclusive."""

MAX_MAP_BYTES: Final = 64 * 1024 * 1024
"""Largest map file read (bytes); a site's map of 100k landmarks is about 20 MB of JSON."""

MAX_MAP_LANDMARKS: Final = 100_000
"""Most entries accepted in ``landmarks`` (and in ``ignore_ids``)."""

_YAML_SUFFIXES: Final = frozenset({".yaml", ".yml"})

_repr = reprlib.Repr()
_repr.maxlevel = 3
_repr.maxlist = 6
_repr.maxdict = 6
_repr.maxstring = 60
_repr.maxother = 60
_repr.maxlong = 40


def load_map(path: Path) -> LandmarkMap:
    """Read and validate the landmark map at ``path``.

    Raises :class:`~qrgraph.errors.MapError` naming the file, the entry and what was expected
    versus found; a missing file raises :class:`FileNotFoundError`. A file over
    :data:`MAX_MAP_BYTES` is refused before it is read.
    """
    size = path.stat().st_size
    if size > MAX_MAP_BYTES:
        msg = (
            f"{path}: the map file is {size} bytes; at most {MAX_MAP_BYTES} bytes"
            f" ({MAX_MAP_BYTES // 2**20} MiB) are read. Is it a landmark map?"
        )
        raise MapError(msg)
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        msg = f"{path}: not UTF-8 text ({err})"
        raise MapError(msg) from err
    if path.suffix.lower() in _YAML_SUFFIXES:
        try:
            document = yaml.safe_load(text)
        except (yaml.YAMLError, RecursionError) as err:
            msg = f"{path}: not valid YAML: {err}"
            raise MapError(msg) from err
    else:
        try:
            document = json.loads(text, object_pairs_hook=_JsonPairs)
        except _DuplicateKeyError as err:
            msg = f"{path}: key {err.key!r} appears more than once in one JSON object"
            raise MapError(msg) from err
        except (ValueError, RecursionError) as err:
            msg = f"{path}: not valid JSON: {err}"
            raise MapError(msg) from err
    return _parse_document(document, str(path))


def load_run_map(source: Path | LandmarkMap | None) -> LandmarkMap | None:
    """The map given to a run (``--map``, or a map in memory): None without one.

    A path is read with :func:`load_map`. ``{}`` is a valid document (an empty map), but given
    as a run's map it is a mistake, such as the wrong file, that the run would otherwise
    ignore without a word: a map with no landmarks, no ``default_size_m`` and no
    ``ignore_ids`` raises :class:`~qrgraph.errors.MapError`. So does a map in a frame other
    than ``map``: a run takes its poses as ``T_map_landmark``, and every output is in ``map``.
    """
    if source is None:
        return None
    landmark_map = source if isinstance(source, LandmarkMap) else load_map(source)
    name = map_name(source)
    if landmark_map.frame_id != MAP_FRAME:
        msg = (
            f"{name}: frame is {shorten(landmark_map.frame_id)!r}, but a run takes the map's"
            f" poses as poses in {MAP_FRAME!r} (T_map_landmark) and writes every output in"
            f' {MAP_FRAME!r}; give the poses in {MAP_FRAME!r} and set "frame": "{MAP_FRAME}"'
            " (or leave frame out)"
        )
        raise MapError(msg)
    if landmark_map.landmarks or landmark_map.default_size_m is not None or landmark_map.ignore_ids:
        return landmark_map
    msg = (
        f"{name}: holds no landmarks, no default_size_m and no ignore_ids, so it would change"
        " nothing; give the map of this site, or leave out --map"
    )
    raise MapError(msg)


def map_name(source: Path | LandmarkMap | None) -> str | None:
    """How messages name a run's map: its path, or 'the map given' for one in memory."""
    if source is None:
        return None
    return "the map given" if isinstance(source, LandmarkMap) else str(source)


def write_map(path: Path, landmark_map: LandmarkMap) -> None:
    """Write ``landmark_map`` to ``path`` as JSON, atomically; unknown (None) fields are omitted.

    The file round-trips through :func:`load_map`. Raises
    :class:`~qrgraph.errors.OutputError` if a value is not finite (JSON cannot hold it).
    """
    document: dict[str, object] = {"frame": landmark_map.frame_id}
    if landmark_map.default_size_m is not None:
        document["default_size_m"] = float(landmark_map.default_size_m)
    if landmark_map.ignore_ids:
        document["ignore_ids"] = sorted(landmark_map.ignore_ids)
    document["landmarks"] = [_landmark_document(lm) for lm in landmark_map.landmarks]
    try:
        text = json.dumps(document, indent=1, ensure_ascii=False, allow_nan=False)
    except ValueError as err:
        msg = f"cannot write landmark map {path}: {err}"
        raise OutputError(msg) from err
    atomic_write_text(path, text + "\n")


def _landmark_document(landmark: MapLandmark) -> dict[str, object]:
    entry: dict[str, object] = {"id": landmark.landmark_id, "family": landmark.family}
    if landmark.size_m is not None:
        entry["size_m"] = float(landmark.size_m)
    if landmark.position_m is not None:
        entry["position_m"] = [float(v) for v in landmark.position_m]
    if landmark.orientation_xyzw is not None:
        entry["orientation_xyzw"] = [float(v) for v in landmark.orientation_xyzw]
    if landmark.position_sigma_m is not None:
        entry["position_sigma_m"] = float(landmark.position_sigma_m)
    if landmark.orientation_sigma_rad is not None:
        entry["orientation_sigma_rad"] = float(landmark.orientation_sigma_rad)
    return entry


class _DuplicateKeyError(Exception):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


class _JsonPairs(dict[str, object]):
    """A JSON object that refuses repeated keys (used as ``object_pairs_hook``)."""

    def __init__(self, pairs: list[tuple[str, object]]) -> None:
        super().__init__()
        for key, value in pairs:
            if key in self:
                raise _DuplicateKeyError(key)
            self[key] = value


def _parse_document(document: object, where: str) -> LandmarkMap:
    if not isinstance(document, dict):
        msg = (
            f"{where}: the top level must be an object with keys {list(TOP_LEVEL_KEYS)},"
            f" found {_describe(document)}"
        )
        raise MapError(msg)
    _check_keys(document, TOP_LEVEL_KEYS, where)
    frame = document.get("frame")
    if frame is None:
        frame = MAP_FRAME
    elif not isinstance(frame, str) or not frame.strip():
        msg = f"{where}: frame must be a non-empty string, found {_describe(frame)}"
        raise MapError(msg)
    default_size = _optional_size(document, "default_size_m", where)
    ignore_ids = _ignore_ids(document.get("ignore_ids"), where)
    raw_landmarks = document.get("landmarks")
    if raw_landmarks is None:
        raw_landmarks = []
    if not isinstance(raw_landmarks, list):
        msg = f"{where}: landmarks must be a list of objects, found {_describe(raw_landmarks)}"
        raise MapError(msg)
    _check_count(raw_landmarks, "landmarks", where)
    landmarks: list[MapLandmark] = []
    first_seen: dict[str, tuple[int, object]] = {}
    for index, raw in enumerate(raw_landmarks):
        landmark = _parse_landmark(raw, index, where)
        raw_id = raw["id"]  # _parse_landmark checked that raw is an object with an id
        seen_index, seen_id = first_seen.setdefault(landmark.landmark_id, (index, raw_id))
        if seen_index != index:
            msg = (
                f"{where}: landmarks[{seen_index}] (id {_describe(seen_id)}) and"
                f" landmarks[{index}] (id {_describe(raw_id)}) have the same id"
                f" {shorten(landmark.landmark_id)!r}; each landmark may appear once"
            )
            raise MapError(msg)
        if landmark.landmark_id in ignore_ids:
            msg = (
                f"{where}: landmarks[{index}] (id {shorten(landmark.landmark_id)!r}) is also in"
                " ignore_ids; a landmark is either used or ignored"
            )
            raise MapError(msg)
        landmarks.append(landmark)
    return LandmarkMap(
        frame_id=frame,
        default_size_m=default_size,
        ignore_ids=ignore_ids,
        landmarks=tuple(landmarks),
    )


def _parse_landmark(raw: object, index: int, where: str) -> MapLandmark:
    entry = f"{where}: landmarks[{index}]"
    if not isinstance(raw, dict):
        msg = f"{entry}: must be an object with an 'id', found {_describe(raw)}"
        raise MapError(msg)
    if raw.get("id") is None:
        msg = f"{entry}: missing required key 'id'; keys found: {_describe(list(raw))}"
        raise MapError(msg)
    landmark_id = _parse_id(raw["id"], f"{entry}: id")
    entry = f"{entry} (id {shorten(landmark_id)!r})"
    _check_keys(raw, LANDMARK_KEYS + OUTPUT_KEYS, entry)
    family = raw.get("family")
    if family is None:
        family = "qr"
    elif not isinstance(family, str) or not family.strip():
        msg = f"{entry}: family must be a non-empty string, found {_describe(family)}"
        raise MapError(msg)
    position = _optional_vector(raw, "position_m", 3, entry)
    if position is not None and not np.all(np.abs(position) <= MAX_ABS_COORDINATE_M):
        msg = (
            f"{entry}: position_m must be within {MAX_ABS_COORDINATE_M:g} m of the origin on"
            f" each axis, found {_describe(raw['position_m'])}"
        )
        raise MapError(msg)
    orientation = _optional_vector(raw, "orientation_xyzw", 4, entry)
    if orientation is not None:
        orientation = _normalised_quaternion(orientation, entry)
    return MapLandmark(
        landmark_id=landmark_id,
        family=family,
        size_m=_optional_size(raw, "size_m", entry),
        position_m=position,
        orientation_xyzw=orientation,
        position_sigma_m=_optional_sigma(raw, "position_sigma_m", entry),
        orientation_sigma_rad=_optional_sigma(raw, "orientation_sigma_rad", entry),
    )


def _check_keys(mapping: Mapping[object, object], allowed: tuple[str, ...], where: str) -> None:
    for key in mapping:
        if key not in allowed:
            msg = f"{where}: unknown key {_describe(key)}; allowed keys: {list(allowed)}"
            raise MapError(msg)


def _parse_id(value: object, where: str) -> str:
    if isinstance(value, bool) or not isinstance(value, int | str):
        msg = f"{where} must be a string or an integer, found {_describe(value)}"
        raise MapError(msg)
    if isinstance(value, int):
        return str(value)
    if not value or value != value.strip():
        msg = f"{where} must be non-empty without surrounding whitespace, found {shorten(value)!r}"
        raise MapError(msg)
    return value


def _ignore_ids(value: object, where: str) -> frozenset[str]:
    if value is None:
        return frozenset()
    if not isinstance(value, list):
        msg = f"{where}: ignore_ids must be a list of ids, found {_describe(value)}"
        raise MapError(msg)
    _check_count(value, "ignore_ids", where)
    return frozenset(_parse_id(item, f"{where}: ignore_ids[{i}]") for i, item in enumerate(value))


def _check_count(items: list[object], key: str, where: str) -> None:
    if len(items) > MAX_MAP_LANDMARKS:
        msg = f"{where}: {key} has {len(items)} entries; at most {MAX_MAP_LANDMARKS} are accepted"
        raise MapError(msg)


def _number(value: object) -> float | None:
    """``value`` as a finite float, or None if it is not a finite (non-bool) number."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def _optional_size(mapping: Mapping[object, object], key: str, where: str) -> float | None:
    value = mapping.get(key)
    if value is None:
        return None
    number = _number(value)
    low, high = SIZE_RANGE_M
    if number is None or not low <= number <= high:
        msg = f"{where}: {key} must be a number from {low} to {high} m, found {_describe(value)}"
        raise MapError(msg)
    return number


def _optional_sigma(mapping: Mapping[object, object], key: str, where: str) -> float | None:
    value = mapping.get(key)
    if value is None:
        return None
    number = _number(value)
    if number is None or not number > 0.0:
        msg = f"{where}: {key} must be a finite number > 0, found {_describe(value)}"
        raise MapError(msg)
    return number


def _optional_vector(
    mapping: Mapping[object, object], key: str, length: int, where: str
) -> npt.NDArray[np.float64] | None:
    value = mapping.get(key)
    if value is None:
        return None
    numbers = [_number(v) for v in value] if isinstance(value, list) else []
    if len(numbers) != length or any(n is None for n in numbers):
        msg = f"{where}: {key} must be {length} finite numbers, found {_describe(value)}"
        raise MapError(msg)
    return np.array(numbers, dtype=np.float64)


def _normalised_quaternion(q_xyzw: npt.NDArray[np.float64], where: str) -> npt.NDArray[np.float64]:
    largest = float(np.max(np.abs(q_xyzw)))
    if largest == 0.0:
        msg = f"{where}: orientation_xyzw must be a non-zero quaternion, found {q_xyzw.tolist()}"
        raise MapError(msg)
    scaled = q_xyzw / largest  # avoids overflow and underflow in the norm
    return np.asarray(scaled / np.linalg.norm(scaled), dtype=np.float64)


def _describe(value: object) -> str:
    """Short text naming a found value, for error messages."""
    if value is None:
        return "null"
    return _repr.repr(value)
