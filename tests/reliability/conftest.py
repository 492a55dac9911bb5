"""Every test of the reliability suite proves that its input files are never modified.

The ``tag_session`` fixture writes synthetic sessions (:mod:`tests.synthetic`) as
recordings of AprilTag detections with odometry, for the end-to-end tests.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.geometry import matrix_to_quat_xyzw
from qrgraph.io.mapfile import write_map
from qrgraph.io.writer import RecordingWriter
from qrgraph.types import LandmarkMap, MapLandmark

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator, Sequence

    from qrgraph.graph.observations import Problem
    from qrgraph.types import Detection
    from tests.synthetic import SyntheticTruth

ROOT = Path(__file__).parents[2]
INPUTS = sorted(
    [
        ROOT / "recordings" / "demo" / "session.mcap",
        *(ROOT / "tests" / "data").rglob("*.mcap"),
        *(ROOT / "tests" / "data").rglob("metadata.yaml"),
    ]
)


def digest(paths: list[Path]) -> dict[Path, str]:
    """SHA-256 of each file."""
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths if p.is_file()}


@pytest.fixture(autouse=True)
def _inputs_are_never_modified() -> Iterator[None]:
    before = digest(INPUTS)
    assert len(before) > 20
    yield
    assert digest(INPUTS) == before


def write_tag_session(
    out: Path,
    problem: Problem,
    truth: SyntheticTruth,
    detections: Sequence[Detection],
    *,
    odometry_span_ns: tuple[int, int] | None = None,
    mount: Callable[[int], np.ndarray] | None = None,
) -> tuple[Path, Path]:
    """A recording of ``detections`` as AprilTag detections, with the odometry of ``problem``
    if it has any (only within ``odometry_span_ns``, first and last stamp, when given).

    ``mount(stamp_ns)``, when given, is ``T_base_cam`` at each frame, written on ``/tf``
    instead of the problem's static mount on ``/tf_static``.

    Also writes a map with every landmark's size and the poses of those ``problem`` fixes.
    Returns the recording and the map.
    """
    camera = problem.cameras["camera"]
    frame_id = camera.calibration.frame_id
    by_stamp: dict[int, list[Detection]] = {int(s): [] for s in problem.frame_stamps_ns}
    for det in detections:
        by_stamp.setdefault(det.stamp_ns, []).append(det)
    odom = {}
    if problem.T_odom_base is not None:
        odom = dict(zip(problem.frame_stamps_ns.tolist(), problem.T_odom_base, strict=True))
    if odometry_span_ns is not None:
        odom = {t: T for t, T in odom.items() if odometry_span_ns[0] <= t <= odometry_span_ns[1]}
    path = out / "session.mcap"
    t0 = int(problem.frame_stamps_ns[0])
    with RecordingWriter(path) as writer:
        if mount is None:
            writer.write_tf(t0, [("base_link", frame_id, camera.T_base_cam)], static=True)
        writer.write_camera_info("/cam0/camera_info", t0, camera.calibration)
        for stamp in sorted(by_stamp):
            if mount is not None:
                writer.write_tf(stamp, [("base_link", frame_id, mount(stamp))])
            if stamp in odom:
                writer.write_odometry("/odom", stamp, "odom", "base_link", odom[stamp])
            writer.write_apriltag_detections("/cam0/tags", stamp, frame_id, by_stamp[stamp])
    entries = []
    for j, lid in enumerate(truth.landmark_ids):
        prior = problem.priors.get(lid)
        fixed = prior is not None and prior.T_map_landmark is not None
        T = truth.T_map_landmark[j]
        entries.append(
            MapLandmark(
                landmark_id=lid,
                family="apriltag",
                size_m=float(truth.size_m[j]),
                position_m=T[:3, 3].copy() if fixed else None,
                orientation_xyzw=matrix_to_quat_xyzw(T[:3, :3]) if fixed else None,
            )
        )
    map_path = out / "map.json"
    write_map(map_path, LandmarkMap(landmarks=tuple(entries)))
    return path, map_path


@pytest.fixture
def tag_session() -> Callable[..., tuple[Path, Path]]:
    """:func:`write_tag_session`."""
    return write_tag_session
