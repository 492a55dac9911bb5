"""QR payload parsing: the three formats, every rejection reason, and fuzzing."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.detection.payload import (
    JSON_KEYS,
    MAX_ABS_COORDINATE_M,
    MAX_ID_CHARS,
    REJECTION_REASONS,
    SIZE_RANGE_M,
    parse_payload,
    payload_facts,
)
from qrgraph.errors import PayloadError
from qrgraph.types import Detection, PayloadFacts

FUZZ = settings(derandomize=True, max_examples=300, deadline=None)

JSON_EXAMPLE = b'{"id": 7, "x": 4.0, "y": 2.0, "z": 0.8, "yaw": 90, "size": 0.14}'
PAPER_EXAMPLE = b"{id: 1; position x: 40; position y: 20; part: 1; size: 14 cm}"


def reason_of(err: PayloadError) -> str:
    return str(err).partition(": ")[0]


def check_invariants(facts: PayloadFacts) -> None:
    """What every accepted payload guarantees, whatever its format."""
    assert facts.kind in {"json", "paper", "text"}
    assert 0 < len(facts.landmark_id) <= MAX_ID_CHARS
    assert facts.landmark_id == facts.landmark_id.strip()
    for value in (facts.x_m, facts.y_m, facts.z_m):
        assert value is None or (math.isfinite(value) and abs(value) <= MAX_ABS_COORDINATE_M)
    assert facts.size_m is None or SIZE_RANGE_M[0] <= facts.size_m <= SIZE_RANGE_M[1]
    assert facts.yaw_rad is None or -math.pi < facts.yaw_rad <= math.pi
    assert facts.mount in {None, "wall", "floor", "ceiling"}
    if facts.kind == "text":
        assert (facts.size_m, facts.x_m, facts.y_m, facts.z_m, facts.yaw_rad) == (None,) * 5


# --- format a: JSON ------------------------------------------------------------------------


def test_json_example() -> None:
    facts = parse_payload(JSON_EXAMPLE)
    assert facts == PayloadFacts(
        landmark_id="7",
        kind="json",
        size_m=0.14,
        x_m=4.0,
        y_m=2.0,
        z_m=0.8,
        yaw_rad=math.pi / 2,
        mount=None,
    )


def test_json_missing_and_null_fields_are_unknown() -> None:
    assert parse_payload(b'{"id": "dock"}') == PayloadFacts(landmark_id="dock", kind="json")
    facts = parse_payload(b'{"id": 3, "x": null, "yaw": null, "mount": null, "unit": null}')
    assert facts == PayloadFacts(landmark_id="3", kind="json")


def test_json_extra_keys_are_ignored() -> None:
    facts = parse_payload(b'{"id": 3, "x": 1, "note": [1, {"a": 2}], "ID": "other"}')
    assert facts == PayloadFacts(landmark_id="3", kind="json", x_m=1.0)


@pytest.mark.parametrize(
    ("raw_id", "landmark_id"),
    [
        (7, "7"),
        (-3, "-3"),
        (7.0, "7"),
        (12345678901234567890, "12345678901234567890"),
        ("007", "007"),
        ("  shelf A  ", "shelf A"),
        ("ü-7", "ü-7"),
    ],
)
def test_json_ids_become_text(raw_id: object, landmark_id: str) -> None:
    payload = json.dumps({"id": raw_id}, ensure_ascii=False).encode()
    assert parse_payload(payload).landmark_id == landmark_id


@pytest.mark.parametrize("mount", ["wall", "floor", "ceiling", "Wall", " CEILING "])
def test_json_mounts(mount: str) -> None:
    facts = parse_payload(json.dumps({"id": 1, "mount": mount}).encode())
    assert facts.mount == mount.strip().lower()


@pytest.mark.parametrize(
    ("unit", "divisor"), [("m", 1), ("cm", 100), ("mm", 1000), ("CM", 100), (None, 1)]
)
def test_json_unit_scales_lengths_not_yaw(unit: str | None, divisor: int) -> None:
    payload: dict[str, object] = {"id": 1, "x": 4e2, "y": -2e2, "z": 80, "yaw": 90}
    payload["size"] = 0.05 * divisor
    if unit is not None:
        payload["unit"] = unit
    facts = parse_payload(json.dumps(payload).encode())
    assert facts.x_m == 400 / divisor
    assert facts.y_m == -200 / divisor
    assert facts.z_m == 80 / divisor
    assert facts.size_m == pytest.approx(0.05)
    assert facts.yaw_rad == math.pi / 2


@pytest.mark.parametrize(
    ("yaw_deg", "yaw_rad"),
    [
        (0, 0.0),
        (90, math.pi / 2),
        (-90, -math.pi / 2),
        (180, math.pi),
        (-180, math.pi),
        (270, -math.pi / 2),
        (360, 0.0),
        (540, math.pi),
        (-540, math.pi),
        (450.5, math.radians(90.5)),
        (1e300, None),
    ],
)
def test_json_yaw_is_degrees_wrapped_to_half_open_pi(yaw_deg: float, yaw_rad: float | None) -> None:
    facts = parse_payload(json.dumps({"id": 1, "yaw": yaw_deg}).encode())
    assert facts.yaw_rad is not None
    assert -math.pi < facts.yaw_rad <= math.pi
    if yaw_rad is not None:
        assert facts.yaw_rad == pytest.approx(yaw_rad, abs=1e-15)


def test_json_boundaries_are_accepted() -> None:
    low, high = SIZE_RANGE_M
    for size in (low, high):
        assert parse_payload(json.dumps({"id": 1, "size": size}).encode()).size_m == size
    edge = MAX_ABS_COORDINATE_M
    facts = parse_payload(json.dumps({"id": 1, "x": edge, "y": -edge, "z": edge}).encode())
    assert (facts.x_m, facts.y_m, facts.z_m) == (edge, -edge, edge)
    facts = parse_payload(json.dumps({"id": 1, "x": edge * 1000, "unit": "mm"}).encode())
    assert facts.x_m == edge


def test_decoding_strips_bom_and_whitespace() -> None:
    facts = parse_payload(b"\xef\xbb\xbf \r\n" + JSON_EXAMPLE + b"\n\t ")
    assert facts == parse_payload(JSON_EXAMPLE)
    assert parse_payload("\ufeff  dock 3 \n".encode()).landmark_id == "dock 3"


def test_invalid_utf8_falls_back_to_latin1() -> None:
    facts = parse_payload(b"caf\xe9")
    assert facts == PayloadFacts(landmark_id="café", kind="text")


# --- format b: the paper's payload ---------------------------------------------------------


def test_paper_example() -> None:
    facts = parse_payload(PAPER_EXAMPLE)
    assert facts == PayloadFacts(
        landmark_id="1",
        kind="paper",
        size_m=0.14,
        x_m=0.4,
        y_m=0.2,
        z_m=None,
        yaw_rad=0.0,
        mount="wall",
    )


@pytest.mark.parametrize(
    ("part", "yaw_rad"), [(1, 0.0), (2, math.pi / 2), (3, math.pi), (4, -math.pi / 2)]
)
def test_paper_part_is_wall_facing(part: int, yaw_rad: float) -> None:
    facts = parse_payload(f"{{id: 9; part: {part}}}".encode())
    assert facts.yaw_rad == yaw_rad
    assert facts.mount == "wall"


@pytest.mark.parametrize("text", ["40", "40 cm", "40cm", "0.4 m", "0.4M", "400 mm", "4e1 cm"])
def test_paper_position_units(text: str) -> None:
    facts = parse_payload(f"{{id: 1; position x: {text}; position y: -{text}}}".encode())
    assert facts.x_m == pytest.approx(0.4)
    assert facts.y_m == pytest.approx(-0.4)


@pytest.mark.parametrize("text", ["14", "14 cm", "0.14 m", "140 mm", "14.0CM"])
def test_paper_size_units(text: str) -> None:
    assert parse_payload(f"{{id: 1; size: {text}}}".encode()).size_m == pytest.approx(0.14)


def test_paper_keys_are_case_and_whitespace_tolerant() -> None:
    facts = parse_payload(b"{ ID : 1 ;Position  X:40;  POSITIONY :20 ; Part:2 ; SIZE: 14 cm ; }")
    assert facts == PayloadFacts(
        landmark_id="1",
        kind="paper",
        size_m=0.14,
        x_m=0.4,
        y_m=0.2,
        yaw_rad=math.pi / 2,
        mount="wall",
    )


def test_paper_without_part_or_positions() -> None:
    facts = parse_payload(b"{id: door-3; colour: red}")
    assert facts == PayloadFacts(landmark_id="door-3", kind="paper")


# --- format c: plain text ------------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        "ROOM-12",
        "42",
        "[1,2]",
        '"x"',
        "null",
        "{foo}",
        "{",
        "https://example.com/a?b=c",
        "x" * MAX_ID_CHARS,
        "路标 7",
    ],
)
def test_plain_text_is_the_id(text: str) -> None:
    assert parse_payload(text.encode()) == PayloadFacts(landmark_id=text, kind="text")


# --- rejections ----------------------------------------------------------------------------

REJECTIONS: list[tuple[bytes, str]] = [
    (b"", "empty payload"),
    (b" \r\n\t", "empty payload"),
    (b"\xef\xbb\xbf  ", "empty payload"),
    (b'{"id": 7, "x": 4.0', "truncated or malformed JSON"),
    (b'{"x": 4.0, "id"', "truncated or malformed JSON"),
    (b'{"id": 7}}', "truncated or malformed JSON"),
    (b'{"id": 7, x: 4}', "truncated or malformed JSON"),
    (b'{"name": "a"', "truncated or malformed JSON"),
    (b'{"id": 1' + b"1" * 5000 + b"}", "truncated or malformed JSON"),
    (b'{"id": ' + b"[" * 5000, "truncated or malformed JSON"),
    (b"{id: 1; position x: 40", "malformed paper payload"),
    (b"{id: 1; position x 40}", "malformed paper payload"),
    (b"{id: 1; : 40}", "malformed paper payload"),
    (b"{id: {1}}", "malformed paper payload"),
    (b'{"id": 1, "id": 2}', "duplicate key"),
    (b'{"id": 1, "x": {"a": 1, "a": 2}}', "duplicate key"),
    (b"{id: 1; ID: 2}", "duplicate key"),
    (b"{position x: 40; part: 1}", "missing id"),
    (b'{"x": 1}', "missing id"),
    (b"{}", "missing id"),
    (b'{"id": null}', "missing id"),
    (b'{"id": true}', "bad id"),
    (b'{"id": 7.5}', "bad id"),
    (b'{"id": NaN}', "bad id"),
    (b'{"id": [7]}', "bad id"),
    (b'{"id": {"n": 7}}', "bad id"),
    (b'{"id": ""}', "empty id"),
    (b'{"id": "  "}', "empty id"),
    (b"{id: ; part: 1}", "empty id"),
    (b"x" * (MAX_ID_CHARS + 1), "id too long"),
    (json.dumps({"id": "y" * 129}).encode(), "id too long"),
    (json.dumps({"id": 10**200}).encode(), "id too long"),
    (b"{id: " + b"z" * 129 + b"}", "id too long"),
    (b"abc\x00def", "control character in id"),
    (b"line 1\nline 2", "control character in id"),
    (b"tab\there", "control character in id"),
    (b"\x9c\xff binary", "control character in id"),
    ("left\u202eright".encode(), "control character in id"),
    (b'{"id": "a\\u0007"}', "control character in id"),
    (b'{"id": "\\ud800"}', "control character in id"),
    (b'{"id": 7, "x": "abc"}', "wrong type"),
    (b'{"id": 7, "x": "4.0"}', "wrong type"),
    (b'{"id": 7, "y": [1, 2]}', "wrong type"),
    (b'{"id": 7, "z": {"v": 1}}', "wrong type"),
    (b'{"id": 7, "size": true}', "wrong type"),
    (b'{"id": 7, "yaw": "90"}', "wrong type"),
    (b'{"id": 7, "unit": 100}', "wrong type"),
    (b'{"id": 7, "mount": ["wall"]}', "wrong type"),
    (b"{id: 1; position x: abc}", "bad number"),
    (b"{id: 1; position y: }", "bad number"),
    (b"{id: 1; size: 14 c m}", "bad number"),
    (b"{id: 1; position x: nan}", "bad number"),
    (b'{"id": 7, "x": NaN}', "non-finite number"),
    (b'{"id": 7, "y": Infinity}', "non-finite number"),
    (b'{"id": 7, "z": -Infinity}', "non-finite number"),
    (b'{"id": 7, "yaw": 1e999}', "non-finite number"),
    (json.dumps({"id": 7, "x": 10**400}).encode(), "non-finite number"),
    (b"{id: 1; position x: 1e999}", "non-finite number"),
    (b'{"id": 7, "x": 10000.5}', "coordinate out of range"),
    (b'{"id": 7, "z": -1e5}', "coordinate out of range"),
    (b'{"id": 7, "y": 1000001, "unit": "cm"}', "coordinate out of range"),
    (b"{id: 1; position x: 1000001}", "coordinate out of range"),
    (b"{id: 1; position y: 10.5 km}", "unknown unit"),
    (b'{"id": 7, "size": 0}', "size out of range"),
    (b'{"id": 7, "size": 50}', "size out of range"),
    (b'{"id": 7, "size": -0.14}', "size out of range"),
    (b'{"id": 7, "size": 0.009}', "size out of range"),
    (b'{"id": 7, "size": 0.14, "unit": "mm"}', "size out of range"),
    (b"{id: 1; size: 0}", "size out of range"),
    (b"{id: 1; size: 600 cm}", "size out of range"),
    (b'{"id": 7, "unit": "km"}', "unknown unit"),
    (b'{"id": 7, "unit": ""}', "unknown unit"),
    (b'{"id": 7, "unit": "inch"}', "unknown unit"),
    (b"{id: 1; position x: 40 in}", "unknown unit"),
    (b"{id: 1; size: 14 px}", "unknown unit"),
    (b'{"id": 7, "mount": "roof"}', "unknown mount"),
    (b'{"id": 7, "mount": ""}', "unknown mount"),
    (b"{id: 1; part: 0}", "bad part"),
    (b"{id: 1; part: 5}", "bad part"),
    (b"{id: 1; part: -1}", "bad part"),
    (b"{id: 1; part: 1.5}", "bad part"),
    (b"{id: 1; part: one}", "bad part"),
    (b"{id: 1; part: }", "bad part"),
    (b"{id: 1; part: 99999999999}", "bad part"),
]


@pytest.mark.parametrize(("payload", "reason"), REJECTIONS)
def test_rejections_name_their_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(PayloadError, match=f"^{re.escape(reason)}: ") as info:
        parse_payload(payload)
    assert reason_of(info.value) == reason


def test_every_reason_is_pinned() -> None:
    assert {reason for _, reason in REJECTIONS} == set(REJECTION_REASONS)
    assert all(": " not in reason for reason in REJECTION_REASONS)


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b'{"id": 7, "x": "abc"}', "JSON field 'x' must be a number, found str 'abc'"),
        (b'{"id": 7, "y": [1, 2]}', r"JSON field 'y' must be a number, found list \[1, 2\]"),
        (b'{"id": true}', "JSON field 'id' must be a string or an integer, found bool True"),
        (b'{"id": 7, "size": 50}', "JSON field 'size' is 50.0 m, expected 0.01 m to 5.0 m"),
        (b'{"id": 7, "mount": "roof"}', r"must be one of \['wall', 'floor', 'ceiling'\]"),
        (b"{id: 1; part: 5}", "paper field 'part' must be 1, 2, 3 or 4, found '5'"),
        (b"{id: 1; size: 14 px}", r"paper field 'size' has unit 'px', expected one of \['m'"),
        (b"x" * 129, "payload text has 129 characters, at most 128 allowed"),
        (b"a\x00", r"contains U\+0000 \(Cc\)"),
    ],
)
def test_rejection_details(payload: bytes, message: str) -> None:
    with pytest.raises(PayloadError, match=message):
        parse_payload(payload)


def test_every_truncation_of_json_is_rejected_as_truncated() -> None:
    for end in range(2, len(JSON_EXAMPLE)):
        with pytest.raises(PayloadError, match=r"^truncated or malformed JSON: "):
            parse_payload(JSON_EXAMPLE[:end])


# --- fuzzing -------------------------------------------------------------------------------


def parse_or_reject(payload: bytes) -> PayloadFacts | None:
    """Parse ``payload``; a rejection must be a PayloadError with a known reason."""
    try:
        facts = parse_payload(payload)
    except PayloadError as err:
        reason = reason_of(err)
    else:
        check_invariants(facts)
        return facts
    assert reason in REJECTION_REASONS
    return None


@FUZZ
@given(st.binary(max_size=400))
def test_fuzz_arbitrary_bytes(payload: bytes) -> None:
    parse_or_reject(payload)


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_bytes_behind_json_and_paper_prefixes(tail: bytes) -> None:
    for prefix in (b'{"id": ', b'{"id": 7, "x": ', b"{id: 1; position x: ", b"{", b"\xef\xbb\xbf{"):
        parse_or_reject(prefix + tail)


json_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()
    | st.text(max_size=12)
    | st.sampled_from(["m", "cm", "mm", "km", "wall", "floor", "ceiling", "roof", "7", ""])
)
json_values = st.recursive(
    json_scalars,
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=3), children, max_size=3)
    ),
    max_leaves=6,
)


@pytest.mark.slow
@FUZZ
@given(
    st.dictionaries(st.sampled_from(JSON_KEYS) | st.text(max_size=4), json_values, max_size=9),
    st.integers(0, 2),
    st.integers(0, 400),
)
def test_fuzz_near_valid_json(obj: dict[str, object], mangle: int, cut: int) -> None:
    text = json.dumps(obj, ensure_ascii=bool(cut % 2))
    if mangle == 1:
        text = text[:cut]  # truncated
    elif mangle == 2:
        text = text.replace(": ", ":", cut % 3).replace('"', "", cut % 2)
    parse_or_reject(text.encode("utf-8", "surrogatepass"))


@FUZZ
@given(
    raw_id=st.integers(-(10**6), 10**6)
    | st.text(st.characters(exclude_categories=("Cc", "Cf", "Cs", "Z")), min_size=1, max_size=9),
    x=st.floats(-MAX_ABS_COORDINATE_M, MAX_ABS_COORDINATE_M),
    y=st.floats(-MAX_ABS_COORDINATE_M, MAX_ABS_COORDINATE_M),
    z=st.floats(-MAX_ABS_COORDINATE_M, MAX_ABS_COORDINATE_M),
    yaw_deg=st.floats(-1e6, 1e6),
    size=st.floats(*SIZE_RANGE_M),
    mount=st.sampled_from(["wall", "floor", "ceiling"]),
)
def test_fuzz_valid_json_is_read_back(
    *, raw_id: int | str, x: float, y: float, z: float, yaw_deg: float, size: float, mount: str
) -> None:
    obj = {"id": raw_id, "x": x, "y": y, "z": z, "yaw": yaw_deg, "size": size, "mount": mount}
    facts = parse_or_reject(json.dumps(obj).encode())
    assert facts is not None
    assert facts.landmark_id == str(raw_id)
    assert (facts.x_m, facts.y_m, facts.z_m, facts.size_m) == (x, y, z, size)
    assert facts.yaw_rad is not None
    assert math.cos(facts.yaw_rad) == pytest.approx(math.cos(math.radians(yaw_deg)), abs=1e-9)
    assert math.sin(facts.yaw_rad) == pytest.approx(math.sin(math.radians(yaw_deg)), abs=1e-9)
    assert facts.mount == mount


paper_keys = st.sampled_from(
    [
        "id",
        "ID",
        " Id ",
        "position x",
        "Position  X",
        "positiony",
        "part",
        "PART",
        "size",
        "height",
        "",
        "position z",
    ]
)
paper_values = st.sampled_from(
    [
        "1",
        "40",
        "40 cm",
        "0.4 m",
        "400mm",
        "14 cm",
        "1",
        "4",
        "5",
        "0",
        "-3",
        "abc",
        "1e999",
        "",
        "12 km",
        "nan",
        "3.5",
        "{",
        "}",
        ":",
        "7 ; 8",
    ]
) | st.text(max_size=6)


@pytest.mark.slow
@FUZZ
@given(
    st.lists(
        st.tuples(paper_keys, st.sampled_from([":", " : ", "", "::"]), paper_values), max_size=7
    ),
    st.booleans(),
)
def test_fuzz_near_valid_paper(pairs: list[tuple[str, str, str]], closed: bool) -> None:
    body = ";".join(key + sep + value for key, sep, value in pairs)
    parse_or_reject(("{" + body + ("}" if closed else "")).encode())


@FUZZ
@given(
    number=st.integers(0, 10**9),
    x_cm=st.integers(-(10**5), 10**5),
    y_cm=st.integers(-(10**5), 10**5),
    part=st.integers(1, 4),
    size_cm=st.integers(1, 500),
    unit=st.sampled_from(["", " cm", " m", " mm"]),
)
def test_fuzz_valid_paper_is_read_back(
    *, number: int, x_cm: int, y_cm: int, part: int, size_cm: int, unit: str
) -> None:
    scale = {"": 1.0, " cm": 1.0, " m": 0.01, " mm": 10.0}[unit]
    payload = (
        f"{{id: {number}; position x: {x_cm * scale!r}{unit}; position y: {y_cm * scale!r}{unit};"
        f" part: {part}; size: {size_cm * scale!r}{unit}}}"
    )
    facts = parse_or_reject(payload.encode())
    assert facts is not None
    assert facts.kind == "paper"
    assert facts.landmark_id == str(number)
    assert facts.x_m == pytest.approx(x_cm / 100, rel=1e-12, abs=1e-12)
    assert facts.y_m == pytest.approx(y_cm / 100, rel=1e-12, abs=1e-12)
    assert facts.size_m == pytest.approx(size_cm / 100, rel=1e-12)
    assert facts.yaw_rad == pytest.approx([0.0, math.pi / 2, math.pi, -math.pi / 2][part - 1])
    assert facts.mount == "wall"


def test_long_texts_are_shortened_in_rejections() -> None:
    # before 2026-12-21 a rejected payload's id, or the keys of a paper payload, were quoted
    # in full, however long
    long_text = "k" * 100_000
    with pytest.raises(PayloadError, match=r"^missing id: paper payload has no 'id' key") as e:
        parse_payload(f"{{{long_text}: 1}}".encode())
    assert len(str(e.value)) < 200
    det = Detection(
        stamp_ns=0,
        camera="cam",
        family="qr",
        landmark_id="x" * 1_000_000,
        corners_px=np.zeros((4, 2)),
        payload=b'{"id": 1, "x": 1e15}',
    )
    _, refused = payload_facts([det])
    (reason,) = refused
    assert reason.startswith(f"payload of '{'x' * 79}…': coordinate out of range")
    assert len(reason) < 250

