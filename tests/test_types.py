"""How messages say stamps: seconds from the session start, or the stamp itself in seconds."""

from __future__ import annotations

import decimal
import re

from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.types import NS_PER_S, format_span, format_stamp

START_NS = 1_700_000_000_000_000_000
stamps = st.integers(0, 2**63 - 1)
offsets = st.integers(-(10**12), 10**14)  # about -17 min to +28 h around the session start
RELATIVE = re.compile(r"^t=(-?\d+\.\d{3}) s$")


def test_a_stamp_in_a_session_is_seconds_from_its_start_to_the_millisecond() -> None:
    assert format_stamp(START_NS + 12_345_400_000, START_NS) == "t=12.345 s"
    assert format_stamp(START_NS + 12_345_500_000, START_NS) == "t=12.346 s"  # half up
    assert format_stamp(START_NS, START_NS) == "t=0.000 s"
    assert format_stamp(START_NS - 250_000_000, START_NS) == "t=-0.250 s"  # before the start
    assert format_stamp(START_NS - 400_000, START_NS) == "t=0.000 s"  # not "-0.000"


def test_a_stamp_outside_a_session_is_itself_in_seconds_with_nine_decimals() -> None:
    assert format_stamp(START_NS + 123_456_789, None) == "1700000000.123456789 s"
    assert format_stamp(7, None) == "0.000000007 s"
    assert format_stamp(-1_500_000_000, None) == "-1.500000000 s"


def test_a_span_names_its_unit_once() -> None:
    assert format_span(START_NS + 1_200_000_000, START_NS + 3_400_000_000, START_NS) == (
        "t=1.200\u20133.400 s"
    )
    assert format_span(START_NS, START_NS + 1, None) == (
        "1700000000.000000000\u20131700000000.000000001 s"
    )
    assert format_span(START_NS + 5, START_NS + 5, START_NS) == "t=0.000 s"


@settings(derandomize=True, max_examples=300)
@given(offsets)
def test_relative_seconds_are_within_half_a_millisecond(offset_ns: int) -> None:
    match = RELATIVE.match(format_stamp(START_NS + offset_ns, START_NS))
    assert match is not None
    said_ns = decimal.Decimal(match.group(1)) * NS_PER_S
    assert abs(said_ns - offset_ns) <= 500_000


@settings(derandomize=True, max_examples=300)
@given(stamps)
def test_absolute_seconds_read_back_exactly(stamp_ns: int) -> None:
    text = format_stamp(stamp_ns, None)
    assert text.endswith(" s")
    assert decimal.Decimal(text.removesuffix(" s")) * NS_PER_S == stamp_ns
