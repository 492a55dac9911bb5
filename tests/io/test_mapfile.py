"""Landmark map files: the real TagSLAM maps, every validation message, fuzzing, round trips."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.errors import MapError, OutputError
from qrgraph.geometry import MAX_ABS_COORDINATE_M
from qrgraph.io.mapfile import (
    LANDMARK_KEYS,
    MAX_MAP_BYTES,
    MAX_MAP_LANDMARKS,
    SIZE_RANGE_M,
    TOP_LEVEL_KEYS,
    load_map,
    load_run_map,
    write_map,
)
from qrgraph.types import LandmarkMap, MapLandmark

DATA = Path(__file__).resolve().parents[1] / "data" / "tagslam"
REAL_MAPS = sorted(DATA.glob("test_*/map.json")) + sorted(DATA.glob("test_*/reference/*.json"))

FUZZ = settings(derandomize=True, max_examples=200, deadline=None)


def write_json(path: Path, document: object) -> Path:
    path.write_text(json.dumps(document), encoding="utf-8")
    return path


def assert_maps_equal(a: LandmarkMap, b: LandmarkMap, *, atol: float = 0.0) -> None:
    assert (a.frame_id, a.default_size_m, a.ignore_ids) == (
        b.frame_id,
        b.default_size_m,
        b.ignore_ids,
    )
    assert len(a.landmarks) == len(b.landmarks)
    for la, lb in zip(a.landmarks, b.landmarks, strict=True):
        assert (la.landmark_id, la.family, la.size_m) == (lb.landmark_id, lb.family, lb.size_m)
        assert (la.position_sigma_m, la.orientation_sigma_rad) == (
            lb.position_sigma_m,
            lb.orientation_sigma_rad,
        )
        for va, vb in ((la.position_m, lb.position_m), (la.orientation_xyzw, lb.orientation_xyzw)):
            assert (va is None) == (vb is None)
            if va is not None and vb is not None:
                np.testing.assert_allclose(va, vb, rtol=0.0, atol=atol)


# --- the real files ------------------------------------------------------------------------


def test_real_maps_are_present() -> None:
    assert len(REAL_MAPS) == 12


@pytest.mark.parametrize("path", REAL_MAPS, ids=lambda p: str(p.relative_to(DATA)))
def test_real_maps_load_and_round_trip(path: Path, tmp_path: Path) -> None:
    landmark_map = load_map(path)
    raw = json.loads(path.read_text())
    assert [lm.landmark_id for lm in landmark_map.landmarks] == [
        str(entry["id"]) for entry in raw["landmarks"]
    ]
    for lm, entry in zip(landmark_map.landmarks, raw["landmarks"], strict=True):
        assert lm.family == entry["family"]
        assert lm.size_m == entry["size_m"]
        assert lm.position_m is not None
        assert lm.position_m.tolist() == entry["position_m"]
        assert lm.orientation_xyzw is not None
        assert np.linalg.norm(lm.orientation_xyzw) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(lm.orientation_xyzw, entry["orientation_xyzw"], atol=1e-7)
    copy = tmp_path / "copy.json"
    write_map(copy, landmark_map)
    assert_maps_equal(load_map(copy), landmark_map, atol=1e-15)


def test_real_survey_map_values() -> None:
    landmark_map = load_map(DATA / "test_1" / "map.json")
    assert landmark_map.frame_id == "map"
    assert landmark_map.default_size_m == 0.225
    assert landmark_map.ignore_ids == frozenset()
    (tag,) = landmark_map.landmarks
    assert (tag.landmark_id, tag.family, tag.size_m) == ("0", "apriltag", 0.225)
    assert (tag.position_sigma_m, tag.orientation_sigma_rad) == (1e-4, 1e-5)
    assert landmark_map.by_id()["0"] is tag


# --- accepted inputs -----------------------------------------------------------------------


def test_defaults_of_an_empty_map(tmp_path: Path) -> None:
    assert load_map(write_json(tmp_path / "m.json", {})) == LandmarkMap()
    nulls = {"frame": None, "default_size_m": None, "ignore_ids": None, "landmarks": None}
    assert load_map(write_json(tmp_path / "n.json", nulls)) == LandmarkMap()


def test_int_ids_become_text_and_optional_fields_are_none(tmp_path: Path) -> None:
    document = {"frame": "world", "ignore_ids": [13, "x"], "landmarks": [{"id": 7}, {"id": "b"}]}
    landmark_map = load_map(write_json(tmp_path / "m.json", document))
    assert landmark_map.frame_id == "world"
    assert landmark_map.ignore_ids == frozenset({"13", "x"})
    assert landmark_map.landmarks == (
        MapLandmark(landmark_id="7"),
        MapLandmark(landmark_id="b"),
    )


@pytest.mark.parametrize(
    ("raw", "unit"),
    [
        ([0, 0, 0, 2], [0, 0, 0, 1]),
        ([1e-300, 0, 0, 0], [1, 0, 0, 0]),
        ([1e308, 1e308, -1e308, 1e308], [0.5, 0.5, -0.5, 0.5]),
        ([0, 0, 0, -1], [0, 0, 0, -1]),
    ],
)
def test_quaternions_are_normalised_keeping_sign(
    tmp_path: Path, raw: list[float], unit: list[float]
) -> None:
    document = {"landmarks": [{"id": "q", "orientation_xyzw": raw}]}
    (lm,) = load_map(write_json(tmp_path / "m.json", document)).landmarks
    assert lm.orientation_xyzw is not None
    np.testing.assert_allclose(lm.orientation_xyzw, unit, atol=1e-15)


def test_yaml_input(tmp_path: Path) -> None:
    path = tmp_path / "map.yaml"
    path.write_text(
        "frame: map\n"
        "default_size_m: 0.15\n"
        "ignore_ids: ['13']\n"
        "landmarks:\n"
        "  - {id: 7, size_m: 0.14, position_m: [1, 2, 0.5], orientation_xyzw: [0, 0, 0, 1]}\n"
        "  - id: '007'\n"
        "    position_sigma_m: 0.002\n"
    )
    landmark_map = load_map(path)
    assert landmark_map.default_size_m == 0.15
    assert landmark_map.ignore_ids == frozenset({"13"})
    first, second = landmark_map.landmarks
    assert first.landmark_id == "7"
    assert first.position_m is not None
    assert first.position_m.tolist() == [1.0, 2.0, 0.5]
    assert (second.landmark_id, second.position_sigma_m) == ("007", 0.002)
    yml = tmp_path / "map.yml"
    yml.write_text("landmarks: []\n")
    assert load_map(yml) == LandmarkMap()


def test_missing_file_raises_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_map(tmp_path / "absent.json")


# --- rejections ----------------------------------------------------------------------------

LANDMARK_ERRORS: list[tuple[dict[str, object], str]] = [
    ({"size": 0.14}, r"unknown key 'size'; allowed keys: \['id', 'family', 'size_m'"),
    ({"position_m": [1, 2]}, r"position_m must be 3 finite numbers, found \[1, 2\]$"),
    ({"position_m": [1, 2, "3"]}, r"position_m must be 3 finite numbers, found \[1, 2, '3'\]"),
    ({"position_m": [1, 2, True]}, "position_m must be 3 finite numbers"),
    (
        {"position_m": [1, 2, float("nan")]},
        r"position_m must be 3 finite numbers, found \[1, 2, nan",
    ),
    ({"position_m": [1, 2, 10**400]}, "position_m must be 3 finite numbers"),
    ({"position_m": "1 2 3"}, "position_m must be 3 finite numbers, found '1 2 3'"),
    # before 2026-12-21 these loaded, and the solve ended in a LinAlgError or NaN outputs
    (
        {"position_m": [1, 2, 1e308]},
        r"position_m must be within 10000 m of the origin on each axis, found \[1, 2, 1e\+308\]",
    ),
    ({"position_m": [1e15, 2, 3]}, "position_m must be within 10000 m of the origin on each axis"),
    ({"position_m": [0, -10000.5, 0]}, "position_m must be within 10000 m of the origin"),
    ({"orientation_xyzw": [0, 0, 1]}, "orientation_xyzw must be 4 finite numbers"),
    ({"orientation_xyzw": [0, 0, 0, float("inf")]}, "orientation_xyzw must be 4 finite numbers"),
    ({"orientation_xyzw": [0, 0, 0, 0]}, r"orientation_xyzw must be a non-zero quaternion"),
    ({"size_m": 0}, r"size_m must be a number from 0.01 to 5.0 m, found 0$"),
    ({"size_m": 50}, "size_m must be a number from 0.01 to 5.0 m, found 50"),
    ({"size_m": True}, "size_m must be a number from 0.01 to 5.0 m, found True"),
    ({"size_m": "0.14"}, "size_m must be a number from 0.01 to 5.0 m, found '0.14'"),
    ({"position_sigma_m": 0}, r"position_sigma_m must be a finite number > 0, found 0$"),
    ({"position_sigma_m": -1e-3}, "position_sigma_m must be a finite number > 0"),
    ({"orientation_sigma_rad": float("inf")}, "orientation_sigma_rad must be a finite number > 0"),
    ({"orientation_sigma_rad": [0.1]}, "orientation_sigma_rad must be a finite number > 0"),
    ({"family": 3}, "family must be a non-empty string, found 3"),
    ({"family": ""}, "family must be a non-empty string"),
]


@pytest.mark.parametrize(("fields", "message"), LANDMARK_ERRORS)
def test_landmark_errors_name_file_entry_and_id(
    tmp_path: Path, fields: dict[str, object], message: str
) -> None:
    document = {"landmarks": [{"id": "1"}, {"id": 7, **fields}]}
    path = write_json(tmp_path / "m.json", document)
    prefix = f"^{re.escape(str(path))}: landmarks\\[1\\] \\(id '7'\\): "
    with pytest.raises(MapError, match=prefix + message):
        load_map(path)


@pytest.mark.parametrize(
    ("document", "message"),
    [
        ([], r"the top level must be an object with keys \['frame', .*, found \[\]"),
        ("map", "the top level must be an object"),
        ({"landmark": []}, r"unknown key 'landmark'; allowed keys: \['frame', 'default_size_m'"),
        ({"frame": ""}, "frame must be a non-empty string, found ''"),
        ({"frame": 5}, "frame must be a non-empty string, found 5"),
        ({"default_size_m": 50}, "default_size_m must be a number from 0.01 to 5.0 m, found 50"),
        ({"ignore_ids": "13"}, "ignore_ids must be a list of ids, found '13'"),
        (
            {"ignore_ids": ["1", True]},
            r"ignore_ids\[1\] must be a string or an integer, found True",
        ),
        ({"ignore_ids": [""]}, r"ignore_ids\[0\] must be non-empty"),
        (
            {"ignore_ids": [7], "landmarks": [{"id": "7"}]},
            r"landmarks\[0\] \(id '7'\) is also in ignore_ids; a landmark is either used or",
        ),
        ({"landmarks": {"id": 1}}, "landmarks must be a list of objects"),
        ({"landmarks": [7]}, r"landmarks\[0\]: must be an object with an 'id', found 7"),
        ({"landmarks": [{"size_m": 1}]}, r"landmarks\[0\]: missing required key 'id'; keys found"),
        ({"landmarks": [{"id": None}]}, r"landmarks\[0\]: missing required key 'id'"),
        ({"landmarks": [{"id": True}]}, r"landmarks\[0\]: id must be a string or an integer"),
        ({"landmarks": [{"id": 7.0}]}, r"landmarks\[0\]: id must be a string or an integer"),
        ({"landmarks": [{"id": [7]}]}, r"landmarks\[0\]: id must be a string or an integer"),
        ({"landmarks": [{"id": ""}]}, r"landmarks\[0\]: id must be non-empty"),
        (
            {"landmarks": [{"id": " 7"}]},
            r"landmarks\[0\]: id must be non-empty without surrounding whitespace, found ' 7'",
        ),
        (
            {"landmarks": [{"id": 7}, {"id": "x"}, {"id": "7"}]},
            r"landmarks\[0\] \(id 7\) and landmarks\[2\] \(id '7'\) have the same id '7'",
        ),
    ],
)
def test_document_errors(tmp_path: Path, document: object, message: str) -> None:
    path = write_json(tmp_path / "m.json", document)
    with pytest.raises(MapError, match=f"^{re.escape(str(path))}: {message}"):
        load_map(path)


@pytest.mark.parametrize(
    ("name", "data", "message"),
    [
        ("m.json", b'{"frame": "map", "landmarks": [', "not valid JSON"),
        ("m.json", b'{"frame": "map", "frame": "odom"}', "key 'frame' appears more than once"),
        ("m.json", b"\xff\xfe{}", "not UTF-8 text"),
        ("m.json", b"", "not valid JSON"),
        ("m.yaml", b"landmarks: [", "not valid YAML"),
        ("m.yaml", b"", r"the top level must be an object .*found null"),
        ("m.yml", b"{1: 2}", "unknown key 1; allowed keys"),
    ],
)
def test_unreadable_files(tmp_path: Path, name: str, data: bytes, message: str) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(MapError, match=message):
        load_map(path)


def test_a_map_too_large_or_with_too_many_entries_is_refused_before_its_entries_are_read(
    tmp_path: Path,
) -> None:
    # before 2026-12-21 a 250 MB map of 2.4 M landmarks took 3.8 GB and 3 minutes to refuse
    huge = tmp_path / "huge.json"
    with huge.open("wb") as stream:  # sparse: no disk space used
        stream.truncate(MAX_MAP_BYTES + 1)
    with pytest.raises(
        MapError,
        match=rf"huge\.json: the map file is {MAX_MAP_BYTES + 1} bytes; at most {MAX_MAP_BYTES}"
        r" bytes \(64 MiB\) are read",
    ):
        load_map(huge)
    many = write_json(
        tmp_path / "many.json", {"landmarks": [{"id": i} for i in range(MAX_MAP_LANDMARKS + 1)]}
    )
    with pytest.raises(
        MapError, match=r"many\.json: landmarks has 100001 entries; at most 100000 are accepted"
    ):
        load_map(many)
    ignored = write_json(tmp_path / "ignored.json", {"ignore_ids": list(range(100_001))})
    with pytest.raises(MapError, match=r"ignore_ids has 100001 entries; at most 100000"):
        load_map(ignored)
    assert len(load_map(write_json(tmp_path / "ok.json", {"ignore_ids": [1, 2]})).ignore_ids) == 2


def test_a_long_id_is_shortened_in_messages(tmp_path: Path) -> None:
    # before 2026-12-21 a 1 MB id was printed in full, in every message about its entry
    long_id = "x" * 1_000_000
    for document in (
        {"landmarks": [{"id": long_id, "size_m": 50}]},
        {"landmarks": [{"id": long_id + " "}]},
        {"landmarks": [{"id": long_id}, {"id": long_id}]},
        {"ignore_ids": [long_id], "landmarks": [{"id": long_id}]},
        {"frame": long_id, "landmarks": [{"id": "1"}]},
    ):
        path = write_json(tmp_path / "long.json", document)
        with pytest.raises(MapError) as raised:
            load_run_map(path)
        said = str(raised.value)
        assert len(said) < 600, said[:600]
        assert "x" * 79 + "…" in said


# --- writing -------------------------------------------------------------------------------


def test_write_map_omits_unknown_fields(tmp_path: Path) -> None:
    path = tmp_path / "out.json"
    write_map(path, LandmarkMap(landmarks=(MapLandmark(landmark_id="7"),)))
    assert json.loads(path.read_text()) == {
        "frame": "map",
        "landmarks": [{"id": "7", "family": "qr"}],
    }
    assert "null" not in path.read_text()
    assert list(tmp_path.iterdir()) == [path]


def test_write_map_refuses_non_finite_and_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "out.json"
    path.write_text("old")
    bad = MapLandmark(landmark_id="7", position_m=np.array([0.0, math.nan, 0.0]))
    with pytest.raises(
        OutputError, match=f"^cannot write landmark map {re.escape(str(path))}: Out of range float"
    ):
        write_map(path, LandmarkMap(landmarks=(bad,)))
    assert path.read_text() == "old"
    assert list(tmp_path.iterdir()) == [path]


# --- fuzzing and round trips ---------------------------------------------------------------


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mapfuzz")


def load_or_reject(path: Path) -> LandmarkMap | None:
    try:
        landmark_map = load_map(path)
    except MapError as err:
        message = str(err)
    else:
        ids = [lm.landmark_id for lm in landmark_map.landmarks]
        assert len(ids) == len(set(ids))
        for lm in landmark_map.landmarks:
            if lm.orientation_xyzw is not None:
                assert np.linalg.norm(lm.orientation_xyzw) == pytest.approx(1.0)
            if lm.size_m is not None:
                assert SIZE_RANGE_M[0] <= lm.size_m <= SIZE_RANGE_M[1]
        return landmark_map
    assert message.startswith(f"{path}: ")
    return None


json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5)
json_values = st.recursive(
    json_scalars,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=4), children, max_size=4)
    ),
    max_leaves=12,
)
near_values = (
    json_scalars
    | st.lists(st.floats(-10, 10) | st.integers(-3, 3), min_size=2, max_size=5)
    | st.lists(st.sampled_from(["1", 2, True, None]), max_size=3)
)
landmark_entries = st.dictionaries(
    st.sampled_from(LANDMARK_KEYS) | st.sampled_from(["size", "pos"]),
    st.integers(0, 5) | near_values,
    max_size=8,
)
near_documents = st.dictionaries(
    st.sampled_from(TOP_LEVEL_KEYS) | st.just("landmark"),
    st.lists(landmark_entries, max_size=4) | near_values,
    max_size=5,
)
finite_json = st.floats(-1e3, 1e3) | st.integers(-1000, 1000)
valid_entries = st.fixed_dictionaries(
    {"id": st.integers(0, 20) | st.sampled_from(["a", "7", "b c"])},
    optional={
        "family": st.sampled_from(["qr", "apriltag"]),
        "size_m": st.floats(*SIZE_RANGE_M),
        "position_m": st.lists(finite_json, min_size=3, max_size=3),
        "orientation_xyzw": st.lists(finite_json, min_size=4, max_size=4),
        "position_sigma_m": st.floats(1e-6, 1.0),
        "orientation_sigma_rad": st.floats(1e-6, 1.0),
    },
)
valid_documents = st.fixed_dictionaries(
    {},
    optional={
        "frame": st.just("map"),
        "default_size_m": st.floats(*SIZE_RANGE_M),
        "ignore_ids": st.lists(st.integers(0, 20) | st.sampled_from(["a", "7"]), max_size=3),
        "landmarks": st.lists(valid_entries, max_size=4),
    },
)


@st.composite
def mutated_documents(draw: st.DrawFn) -> object:
    """A valid-looking document with at most one field replaced by something else."""
    document: dict[str, object] = draw(valid_documents)
    entries = document.get("landmarks")
    choices = [document, *entries] if isinstance(entries, list) else [document]
    target: dict[str, object] = draw(st.sampled_from(choices))
    keys = TOP_LEVEL_KEYS if target is document else LANDMARK_KEYS
    key = draw(st.sampled_from([*keys, "size", "frame_id"]))
    if draw(st.booleans()):
        target[key] = draw(near_values)
    return document


@pytest.mark.slow
@FUZZ
@given(json_values | near_documents | mutated_documents(), st.sampled_from(["m.json", "m.yaml"]))
def test_fuzz_load_map(fuzz_dir: Path, document: object, name: str) -> None:
    path = fuzz_dir / name
    path.write_text(json.dumps(document), encoding="utf-8")  # JSON is also YAML (mostly)
    load_or_reject(path)


@pytest.mark.slow
@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_load_map_bytes(fuzz_dir: Path, data: bytes) -> None:
    path = fuzz_dir / "bytes.json"
    path.write_bytes(data)
    load_or_reject(path)


finite = st.floats(allow_nan=False, allow_infinity=False)
coordinate = st.floats(-MAX_ABS_COORDINATE_M, MAX_ABS_COORDINATE_M)
ids = st.integers(-(10**6), 10**6).map(str) | st.text(min_size=1, max_size=6).filter(
    lambda s: s == s.strip() and s != ""
)
landmarks = st.builds(
    MapLandmark,
    landmark_id=ids,
    family=st.sampled_from(["qr", "apriltag", "tag36h11"]),
    size_m=st.none() | st.floats(*SIZE_RANGE_M),
    position_m=st.none() | st.tuples(coordinate, coordinate, coordinate).map(np.array),
    orientation_xyzw=st.none()
    | st.tuples(finite, finite, finite, finite)
    .filter(any)
    .map(lambda q: np.array(q) / np.max(np.abs(q)))
    .map(lambda q: q / np.linalg.norm(q)),
    position_sigma_m=st.none() | st.floats(min_value=0.0, exclude_min=True, allow_infinity=False),
    orientation_sigma_rad=st.none() | st.floats(1e-9, 10.0),
)
landmark_maps = st.builds(
    LandmarkMap,
    frame_id=st.sampled_from(["map", "world", "site 3"]),
    default_size_m=st.none() | st.floats(*SIZE_RANGE_M),
    ignore_ids=st.frozensets(ids, max_size=3),
    landmarks=st.lists(landmarks, max_size=4, unique_by=lambda lm: lm.landmark_id).map(tuple),
).filter(lambda m: not m.ignore_ids & {lm.landmark_id for lm in m.landmarks})


@pytest.mark.slow
@FUZZ
@given(landmark_maps)
def test_fuzz_write_load_round_trip(fuzz_dir: Path, landmark_map: LandmarkMap) -> None:
    path = fuzz_dir / "round.json"
    write_map(path, landmark_map)
    assert_maps_equal(load_map(path), landmark_map, atol=1e-15)
