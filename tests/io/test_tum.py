"""TUM trajectory files: exact nanoseconds, the real TagSLAM references, errors, round trips."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.errors import OutputError, RecordingError
from qrgraph.io.tum import read_tum, write_tum
from qrgraph.types import Trajectory

DATA = Path(__file__).resolve().parents[1] / "data" / "tagslam"
REAL_TUMS = sorted(DATA.glob("test_*/reference/tagslam_trajectory.tum"))

FUZZ = settings(derandomize=True, max_examples=150, deadline=None)

POSE = "1 2 3 0 0 0 1"


def write_lines(path: Path, *lines: str) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


def trajectory(stamps_ns: list[int], rows: list[list[float]] | None = None) -> Trajectory:
    default = [[0, 0, 0, 0, 0, 0, 1]] * len(stamps_ns)
    values = np.array(rows if rows is not None else default, dtype=np.float64).reshape(-1, 7)
    return Trajectory(
        frame_id="map",
        child_frame_id="base_link",
        stamps_ns=np.array(stamps_ns, dtype=np.int64),
        positions_xyz=values[:, :3],
        orientations_quat_xyzw=values[:, 3:],
    )


def assert_same(a: Trajectory, b: Trajectory) -> None:
    assert (a.frame_id, a.child_frame_id) == (b.frame_id, b.child_frame_id)
    assert a.stamps_ns.dtype == np.int64
    np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns)
    np.testing.assert_array_equal(a.positions_xyz, b.positions_xyz)
    np.testing.assert_array_equal(a.orientations_quat_xyzw, b.orientations_quat_xyzw)


# --- the real files ------------------------------------------------------------------------


def test_real_files_are_present() -> None:
    assert len(REAL_TUMS) == 4


@pytest.mark.parametrize("path", REAL_TUMS, ids=lambda p: p.parent.parent.name)
def test_real_references_load_exactly_and_round_trip(path: Path, tmp_path: Path) -> None:
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    traj = read_tum(path)
    assert len(traj) == len(lines)
    assert (traj.frame_id, traj.child_frame_id) == ("map", "base_link")
    assert np.all(np.diff(traj.stamps_ns) > 0)
    seconds, fraction = lines[0][0].split(".")
    assert int(traj.stamps_ns[0]) == int(seconds) * 10**9 + int(fraction.ljust(9, "0"))
    assert traj.positions_xyz[-1].tolist() == [float(v) for v in lines[-1][1:4]]
    assert traj.orientations_quat_xyzw[-1].tolist() == [float(v) for v in lines[-1][4:]]
    copy = tmp_path / "copy.tum"
    write_tum(copy, traj)
    assert_same(read_tum(copy), traj)


def test_real_reference_first_stamp() -> None:
    traj = read_tum(DATA / "test_22" / "reference" / "tagslam_trajectory.tum")
    assert int(traj.stamps_ns[0]) == 1609357294418400764


# --- reading -------------------------------------------------------------------------------


def test_decimal_timestamps_are_exact(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "t.tum", f"1609357294.418400841 {POSE}")
    assert int(read_tum(path).stamps_ns[0]) == 1609357294418400841
    assert int(float("1609357294.418400841") * 1e9) != 1609357294418400841  # why Decimal


@pytest.mark.parametrize(
    ("text", "stamp_ns"),
    [
        ("0", 0),
        ("1", 10**9),
        ("1.5", 1_500_000_000),
        ("-1.5", -1_500_000_000),
        ("1e3", 10**12),
        ("0.000000001", 1),
        ("0.0000000005", 0),
        ("0.0000000015", 2),
        ("+2.25", 2_250_000_000),
        ("1609357294.4184008411234567891234567", 1609357294418400841),
        ("9223372036.854775807", 2**63 - 1),
    ],
)
def test_timestamp_text_to_nanoseconds(tmp_path: Path, text: str, stamp_ns: int) -> None:
    path = write_lines(tmp_path / "t.tum", f"{text} {POSE}")
    assert int(read_tum(path).stamps_ns[0]) == stamp_ns


def test_comments_blank_lines_crlf_and_bom(tmp_path: Path) -> None:
    path = tmp_path / "t.tum"
    path.write_bytes(
        b"\xef\xbb\xbf# timestamp tx ty tz qx qy qz qw\r\n\r\n"
        b"1.0 1 2 3 0 0 0 1  # first\r\n"
        b"   \t\n"
        b"2.0\t4 5 6 0 0 1 0\n"
    )
    traj = read_tum(path, frame_id="odom", child_frame_id="cam")
    assert (traj.frame_id, traj.child_frame_id) == ("odom", "cam")
    assert traj.stamps_ns.tolist() == [10**9, 2 * 10**9]
    assert traj.positions_xyz.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert traj.orientations_quat_xyzw.tolist() == [[0, 0, 0, 1], [0, 0, 1, 0]]
    assert traj.covariances is None


def test_file_without_poses_is_an_empty_trajectory(tmp_path: Path) -> None:
    traj = read_tum(write_lines(tmp_path / "t.tum", "# nothing yet", ""))
    assert len(traj) == 0
    assert traj.positions_xyz.shape == (0, 3)
    assert traj.orientations_quat_xyzw.shape == (0, 4)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        read_tum(tmp_path / "absent.tum")


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        (["1.0 1 2 3 0 0 1"], r":1: expected 8 fields 'timestamp tx ty tz qx qy qz qw', found 7"),
        (
            ["# c", "1.0 1 2 3 0 0 0 1 9"],
            r":2: expected 8 fields .*, found 9: '1.0 1 2 3 0 0 0 1 9'",
        ),
        (["1.0 1 abc 3 0 0 0 1"], r":1: ty must be a finite number, found 'abc'$"),
        (["1.0 1 2 3 0 0 0 nan"], r":1: qw must be a finite number, found 'nan'$"),
        (["1.0 inf 2 3 0 0 0 1"], r":1: tx must be a finite number, found 'inf'$"),
        (["1.0 1_0 2 3 0 0 0 1"], r":1: tx must be a finite number, found '1_0'$"),
        (["1.0 1 2 3 0 0 0 0"], r":1: quaternion qx qy qz qw is zero, expected a rotation$"),
        (["abc 1 2 3 0 0 0 1"], r":1: timestamp must be a number of seconds, found 'abc'$"),
        (["NaN 1 2 3 0 0 0 1"], r":1: timestamp must be a number of seconds, found 'NaN'$"),
        (["Infinity 1 2 3 0 0 0 1"], ":1: timestamp must be a number of seconds"),
        (["1_000 1 2 3 0 0 0 1"], ":1: timestamp must be a number of seconds, found '1_000'"),
        (["1e20 1 2 3 0 0 0 1"], r":1: timestamp 1e20 s is out of range for int64 nanoseconds$"),
        (["9223372036.854775808 1 2 3 0 0 0 1"], ":1: .* out of range for int64 nanoseconds"),
        (["1e999999999 1 2 3 0 0 0 1"], ":1: .* out of range for int64 nanoseconds"),
        (
            ["2.0 " + POSE, "# gap", "1.0 " + POSE],
            r":3: timestamp 1.0 s is not after 2.0 s on line 1; timestamps must increase$",
        ),
        (
            ["1.0 " + POSE, "2.0 " + POSE, "2.0000000000 " + POSE],
            r":3: timestamp 2.0000000000 s is not after 2.0 s on line 2",
        ),
    ],
)
def test_read_errors_name_file_and_line(tmp_path: Path, lines: list[str], message: str) -> None:
    path = write_lines(tmp_path / "t.tum", *lines)
    with pytest.raises(RecordingError, match=f"^{re.escape(str(path))}{message}"):
        read_tum(path)


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "t.tum"
    path.write_bytes(b"\xff\xfe1 2 3")
    with pytest.raises(RecordingError, match="TUM file is not UTF-8 text"):
        read_tum(path)


# --- writing -------------------------------------------------------------------------------


def test_write_uses_nine_decimals(tmp_path: Path) -> None:
    path = tmp_path / "t.tum"
    rows = [[1.5, -2.0, 1e-5, 0.0, 0.0, 0.0, 1.0]] * 4
    write_tum(path, trajectory([-1, 0, 1, 1609357294418400841], rows))
    lines = path.read_text().splitlines()
    assert lines[0] == "# timestamp tx ty tz qx qy qz qw"
    assert lines[1] == "# pose of 'base_link' in 'map'"
    assert [line.split()[0] for line in lines[2:]] == [
        "-0.000000001",
        "0.000000000",
        "0.000000001",
        "1609357294.418400841",
    ]
    assert lines[2].split()[1:] == ["1.5", "-2.0", "1e-05", "0.0", "0.0", "0.0", "1.0"]
    assert list(tmp_path.iterdir()) == [path]


def test_write_empty_trajectory(tmp_path: Path) -> None:
    path = tmp_path / "t.tum"
    write_tum(path, trajectory([]))
    assert len(read_tum(path)) == 0


def test_write_refuses_non_finite_and_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "t.tum"
    path.write_text("old")
    rows: list[list[float]] = [[0, 0, 0, 0, 0, 0, 1], [0, float("nan"), 0, 0, 0, 0, 1]]
    with pytest.raises(OutputError, match=r"pose 1 has non-finite values \[0.0, nan"):
        write_tum(path, trajectory([1, 2], rows))
    assert path.read_text() == "old"


def test_write_refuses_non_increasing_stamps(tmp_path: Path) -> None:
    path = tmp_path / "t.tum"
    with pytest.raises(
        OutputError, match=r"stamp 0\.000000005 s of pose 2 is not after 0\.000000005 s of pose 1"
    ):
        write_tum(path, trajectory([1, 5, 5]))
    # the stamps as the file would write them: exact, so a step back of 0.1 ms shows
    start = 1_700_000_000_000_000_000
    with pytest.raises(
        OutputError,
        match=r"stamp 1700000000\.000900000 s of pose 1 is not after 1700000000\.001000000 s of",
    ):
        write_tum(path, trajectory([start + 1_000_000, start + 900_000]))
    assert not path.exists()


finite = st.floats(allow_nan=False, allow_infinity=False)
int64 = st.integers(-(2**63), 2**63 - 1)


@pytest.mark.slow
@FUZZ
@given(
    st.lists(int64, max_size=20, unique=True).map(sorted),
    st.data(),
)
def test_fuzz_write_read_round_trip(
    fuzz_dir: Path, stamps_ns: list[int], data: st.DataObject
) -> None:
    rows = [
        data.draw(st.lists(finite, min_size=7, max_size=7).filter(lambda r: any(r[3:])))
        for _ in stamps_ns
    ]
    original = trajectory(stamps_ns, rows)
    path = fuzz_dir / "round.tum"
    write_tum(path, original)
    assert_same(read_tum(path), original)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("tumfuzz")
