"""TUM trajectory files to and from :class:`~qrgraph.types.Trajectory`.

One pose per line, ``timestamp tx ty tz qx qy qz qw``: the timestamp in seconds, the position
in metres and the orientation as a quaternion in xyzw order (as ROS). ``#`` starts a comment,
blank lines are skipped. Timestamps are parsed as decimals, so nanoseconds are exact; they are
written with 9 decimals. Frame names are not part of the format: :func:`read_tum` takes them as
arguments and :func:`write_tum` records them in a header comment only.
"""

from __future__ import annotations

import decimal
import math
from typing import TYPE_CHECKING, Final

import numpy as np

from qrgraph.errors import OutputError, RecordingError
from qrgraph.geometry import BASE_FRAME, MAP_FRAME
from qrgraph.io.atomic import atomic_write_text
from qrgraph.types import Trajectory, format_stamp

if TYPE_CHECKING:
    from pathlib import Path

_FIELDS: Final = "timestamp tx ty tz qx qy qz qw"
_NS_PER_S: Final = 1_000_000_000
_INT64_MAX: Final = 2**63 - 1
_EXACT: Final = decimal.Context(prec=60)
"""Enough digits to scale any int64-sized timestamp with many decimals without rounding."""


def read_tum(
    path: Path, *, frame_id: str = MAP_FRAME, child_frame_id: str = BASE_FRAME
) -> Trajectory:
    """Poses of ``child_frame_id`` in ``frame_id`` from the TUM file at ``path``.

    Raises :class:`~qrgraph.errors.RecordingError` naming the file and line for malformed
    lines, non-finite numbers, zero quaternions and timestamps that do not increase. A file
    without poses gives an empty trajectory. Quaternions are returned as written.
    """
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        msg = f"{path}: TUM file is not UTF-8 text ({err})"
        raise RecordingError(msg) from err
    stamps_ns: list[int] = []
    rows: list[list[float]] = []
    previous: tuple[int, str] | None = None  # line number and timestamp text
    for line_number, line in enumerate(text.split("\n"), start=1):
        fields = line.partition("#")[0].split()
        if not fields:
            continue
        where = f"{path}:{line_number}"
        if len(fields) != 8:
            msg = f"{where}: expected 8 fields '{_FIELDS}', found {len(fields)}: {line.strip()!r}"
            raise RecordingError(msg)
        stamp_ns = _parse_stamp_ns(fields[0], where)
        row = [
            _parse_float(field, name, where)
            for field, name in zip(fields[1:], _FIELDS.split()[1:], strict=True)
        ]
        if not any(row[3:]):
            msg = f"{where}: quaternion qx qy qz qw is zero, expected a rotation"
            raise RecordingError(msg)
        if previous is not None and stamp_ns <= stamps_ns[-1]:
            msg = (
                f"{where}: timestamp {fields[0]} s is not after {previous[1]} s on line"
                f" {previous[0]}; timestamps must increase"
            )
            raise RecordingError(msg)
        previous = (line_number, fields[0])
        stamps_ns.append(stamp_ns)
        rows.append(row)
    poses = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return Trajectory(
        frame_id=frame_id,
        child_frame_id=child_frame_id,
        stamps_ns=np.array(stamps_ns, dtype=np.int64),
        positions_xyz=poses[:, :3].copy(),
        orientations_quat_xyzw=poses[:, 3:].copy(),
    )


def write_tum(path: Path, trajectory: Trajectory) -> None:
    """Write ``trajectory`` to ``path`` in TUM format, atomically.

    Timestamps get 9 decimals and coordinates the shortest text that reads back exactly, so
    :func:`read_tum` recovers the trajectory (covariances are not part of the format). Raises
    :class:`~qrgraph.errors.OutputError` for non-finite values or non-increasing stamps.
    """
    stamps = [int(s) for s in trajectory.stamps_ns]
    values = np.concatenate(
        [trajectory.positions_xyz, trajectory.orientations_quat_xyzw], axis=1
    ).reshape(-1, 7)
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        msg = f"cannot write {path}: pose {bad} has non-finite values {values[bad].tolist()}"
        raise OutputError(msg)
    for i in range(1, len(stamps)):
        if stamps[i] <= stamps[i - 1]:
            msg = (
                f"cannot write {path}: stamp {format_stamp(stamps[i], None)} of pose {i} is not"
                f" after {format_stamp(stamps[i - 1], None)} of pose {i - 1}; TUM timestamps must"
                " increase"
            )
            raise OutputError(msg)
    lines = [
        f"# {_FIELDS}",
        f"# pose of {trajectory.child_frame_id!r} in {trajectory.frame_id!r}",
    ]
    lines.extend(
        " ".join([_format_stamp(stamp), *(repr(float(v)) for v in row)])
        for stamp, row in zip(stamps, values, strict=True)
    )
    atomic_write_text(path, "\n".join(lines) + "\n")


def _parse_stamp_ns(text: str, where: str) -> int:
    try:
        seconds = decimal.Decimal(text)
        finite = seconds.is_finite()
    except decimal.InvalidOperation:
        finite = False
    if not finite or not _is_plain_number(text):
        msg = f"{where}: timestamp must be a number of seconds, found {text!r}"
        raise RecordingError(msg)
    stamp_ns = None
    if seconds.copy_abs() < _NS_PER_S * 10:  # int64 ns is under 9.3e9 s; copy_abs is exact
        scaled = _EXACT.multiply(seconds, decimal.Decimal(_NS_PER_S))
        stamp_ns = int(scaled.to_integral_value(rounding=decimal.ROUND_HALF_EVEN))
    if stamp_ns is None or not -_INT64_MAX - 1 <= stamp_ns <= _INT64_MAX:
        msg = f"{where}: timestamp {text} s is out of range for int64 nanoseconds"
        raise RecordingError(msg)
    return stamp_ns


def _parse_float(text: str, name: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or not _is_plain_number(text):
        msg = f"{where}: {name} must be a finite number, found {text!r}"
        raise RecordingError(msg)
    return value


def _is_plain_number(text: str) -> bool:
    """Whether ``text`` is written with ASCII and no digit separators, as TUM tools expect."""
    return text.isascii() and "_" not in text


def _format_stamp(stamp_ns: int) -> str:
    sign = "-" if stamp_ns < 0 else ""
    seconds, nanoseconds = divmod(abs(stamp_ns), _NS_PER_S)
    return f"{sign}{seconds}.{nanoseconds:09d}"
