"""The tf tree: chains of static and interpolated dynamic edges."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.errors import RecordingError
from qrgraph.geometry import (
    T_from_xyz_quat_xyzw,
    interpolate_T,
    invert_T,
    make_T,
    rot_z,
)
from qrgraph.io.recording import open_recording
from qrgraph.io.ros import StampedTransform
from qrgraph.io.tf import TfTree
from qrgraph.io.writer import RecordingWriter

TAGSLAM = Path(__file__).parents[1] / "data" / "tagslam"
F64 = npt.NDArray[np.float64]


def _random_T(rng: np.random.Generator) -> F64:
    q = rng.normal(size=4)
    return T_from_xyz_quat_xyzw(rng.normal(size=3), q / np.linalg.norm(q))


def _edge(parent: str, child: str, T: F64, stamp_ns: int = 0) -> StampedTransform:
    return StampedTransform(stamp_ns, parent, child, T)


RNG = np.random.default_rng(11)
T_MAP_ODOM = _random_T(RNG)
T_BASE_CAM = _random_T(RNG)
T_BASE_LIDAR = _random_T(RNG)
T_ODOM_BASE_0 = make_T(rot_z(0.0), [0.0, 0.0, 0.0])
T_ODOM_BASE_1 = make_T(rot_z(1.0), [2.0, 0.0, 0.0])


def _tree(tolerance_ns: int = 10) -> TfTree:
    return TfTree.from_transforms(
        static=[
            _edge("map", "odom", T_MAP_ODOM),
            _edge("base_link", "cam0", T_BASE_CAM),
            _edge("base_link", "lidar", T_BASE_LIDAR),
        ],
        dynamic=[
            _edge("odom", "base_link", T_ODOM_BASE_1, 2000),
            _edge("odom", "base_link", T_ODOM_BASE_0, 1000),
        ],
        tolerance_ns=tolerance_ns,
    )


def test_lookup_composes_static_chains_both_ways() -> None:
    tree = _tree()
    np.testing.assert_allclose(tree.lookup("base_link", "cam0"), T_BASE_CAM, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("cam0", "base_link"), invert_T(T_BASE_CAM), atol=1e-12)
    np.testing.assert_allclose(
        tree.lookup("cam0", "lidar"), invert_T(T_BASE_CAM) @ T_BASE_LIDAR, atol=1e-12
    )
    np.testing.assert_allclose(tree.lookup("/cam0", "cam0"), np.eye(4))
    assert tree.path("map", "cam0") == ["map", "odom", "base_link", "cam0"]
    assert tree.is_static("cam0", "lidar")
    assert not tree.is_static("map", "cam0")


def test_dynamic_edges_interpolate_in_time() -> None:
    tree = _tree()
    np.testing.assert_allclose(
        tree.lookup("map", "cam0", 1000), T_MAP_ODOM @ T_ODOM_BASE_0 @ T_BASE_CAM, atol=1e-12
    )
    mid = interpolate_T(T_ODOM_BASE_0, T_ODOM_BASE_1, 0.25)
    np.testing.assert_allclose(
        tree.lookup("map", "cam0", 1250), T_MAP_ODOM @ mid @ T_BASE_CAM, atol=1e-12
    )
    np.testing.assert_allclose(mid[:3, 3], [0.5, 0.0, 0.0])
    np.testing.assert_allclose(mid[:3, :3], rot_z(0.25), atol=1e-12)
    # Within the tolerance past the last sample, the last sample holds.
    np.testing.assert_allclose(tree.lookup("odom", "base_link", 2010), T_ODOM_BASE_1)
    edge = tree.dynamic["odom", "base_link"]
    assert edge.stamps_ns.dtype == np.int64
    assert edge.stamps_ns.tolist() == [1000, 2000]
    assert edge.positions_xyz.shape == (2, 3)
    assert edge.orientations_quat_xyzw.shape == (2, 4)


def test_stamps_outside_a_dynamic_edge_are_refused() -> None:
    tree = _tree()
    # outside a session, the stamps themselves in seconds
    with pytest.raises(
        RecordingError,
        match=r"^tf edge 'odom' -> 'base_link' is known over 0\.000001000\u20130\.000002000 s; the"
        r" lookup at 0\.000002011 s is 1\.1e-08 s after it \(tolerance 1e-08 s\)$",
    ):
        tree.lookup("map", "cam0", 2011)
    with pytest.raises(RecordingError, match=r"at 0\.000000989 s is 1\.1e-08 s before it"):
        tree.lookup("map", "cam0", 989)
    # in a session, seconds from its start
    start = 1_700_000_000_000_000_000
    session = TfTree.from_transforms(
        static=[],
        dynamic=[
            _edge("odom", "base_link", T_ODOM_BASE_0, start + 1_000_000_000),
            _edge("odom", "base_link", T_ODOM_BASE_1, start + 2_000_000_000),
        ],
        tolerance_ns=50_000_000,
    )
    with pytest.raises(
        RecordingError,
        match=r"known over t=1\.000\u20132\.000 s; the lookup at t=2\.500 s is 0\.5 s after it"
        r" \(tolerance 0\.05 s\)$",
    ):
        session.lookup("odom", "base_link", start + 2_500_000_000, start_ns=start)
    with pytest.raises(
        RecordingError, match=r"^tf edge 'odom' -> 'base_link' is dynamic; the lookup needs a stamp"
    ):
        tree.lookup("map", "cam0")
    tree.lookup("cam0", "lidar")  # a static chain needs no stamp


def test_unknown_and_disconnected_frames_are_named() -> None:
    tree = TfTree.from_transforms(
        static=[_edge("base_link", "cam0", T_BASE_CAM), _edge("map", "marker", np.eye(4))]
    )
    with pytest.raises(
        RecordingError,
        match=r"^frame 'cam1' is not in tf; frames present: \['base_link', 'cam0', 'map',"
        r" 'marker'\]$",
    ):
        tree.lookup("base_link", "cam1")
    with pytest.raises(
        RecordingError,
        match=r"^frames 'map' and 'cam0' are not connected in tf; 'map' connects to \['map',"
        r" 'marker'\], 'cam0' to \['base_link', 'cam0'\]$",
    ):
        tree.lookup("map", "cam0")
    assert not tree.connected("map", "cam0")
    assert not tree.connected("map", "nowhere")
    assert tree.connected("cam0", "/base_link")
    assert tree.frames() == {"base_link", "cam0", "map", "marker"}
    assert tree.has_frame("/cam0")
    assert not tree.has_frame("cam1")


def test_inconsistencies_are_reported() -> None:
    tree = TfTree.from_transforms(
        static=[_edge("a", "c", np.eye(4)), _edge("b", "c", np.eye(4)), _edge("x", "y", np.eye(4))],
        dynamic=[_edge("x", "y", np.eye(4), 5), _edge("x", "y", np.eye(4), 5)],
    )
    assert [(f.kind, f.severity, f.subject, f.data) for f in tree.findings] == [
        ("tf_edge_static_and_dynamic", "warning", "y", {"parent": "x", "child": "y"}),
        ("tf_frame_two_parents", "warning", "c", {"parents": ["a", "b"]}),
    ]
    assert tree.dynamic["x", "y"].stamps_ns.tolist() == [5]  # the repeated stamp dropped


def test_tree_from_a_recording_recovers_the_transforms(tmp_path: Path) -> None:
    path = tmp_path / "tf.mcap"
    with RecordingWriter(path) as w:
        w.write_tf(0, [("base_link", "cam0", T_BASE_CAM)], static=True)
        w.write_tf(0, [("map", "/odom", T_MAP_ODOM)], static=True)
        for stamp, T in ((1000, T_ODOM_BASE_0), (2000, T_ODOM_BASE_1)):
            w.write_tf(stamp, [("odom", "base_link", T)])
    tree = TfTree.from_recording(open_recording(path))
    assert set(tree.static) == {("base_link", "cam0"), ("map", "odom")}
    assert set(tree.dynamic) == {("odom", "base_link")}
    np.testing.assert_allclose(
        tree.lookup("map", "cam0", 1500),
        T_MAP_ODOM @ interpolate_T(T_ODOM_BASE_0, T_ODOM_BASE_1, 0.5) @ T_BASE_CAM,
        atol=1e-9,
    )
    np.testing.assert_allclose(tree.lookup("base_link", "cam0"), T_BASE_CAM, atol=1e-9)


def test_translations_out_of_range_are_skipped_and_counted_naming_topic_and_frames(
    tmp_path: Path,
) -> None:
    # before 2026-12-21 a tf_static translation of 1e308 or 1e15 m was taken: lookups through
    # it gave inf and NaN, and the solve ended in a LinAlgError or NaN outputs
    far = make_T(rot_z(0.0), [1e308, 0.0, 0.0])
    path = tmp_path / "tf.mcap"
    with RecordingWriter(path) as w:
        w.write_tf(0, [("base_link", "cam0", T_BASE_CAM), ("base_link", "lidar", far)], static=True)
        w.write_tf(0, [("base_link", "lidar", make_T(rot_z(0.0), [0.0, -1e15, 0.0]))], static=True)
        for stamp, T in ((1000, T_ODOM_BASE_0), (2000, far), (3000, T_ODOM_BASE_1)):
            w.write_tf(stamp, [("odom", "base_link", T)])
    tree = TfTree.from_recording(open_recording(path))
    assert set(tree.static) == {("base_link", "cam0")}
    assert tree.dynamic["odom", "base_link"].stamps_ns.tolist() == [1000, 3000]
    skipped = [f for f in tree.findings if f.kind == "tf_transform_out_of_range"]
    keys = ("source", "parent", "child", "skipped")
    assert [tuple(f.data[k] for k in keys) for f in skipped] == [
        ("/tf_static", "base_link", "lidar", 2),
        ("/tf", "odom", "base_link", 1),
    ]
    assert skipped[0].message.startswith(
        "/tf_static: skipped 2 transform(s) 'base_link' -> 'lidar' whose translation is beyond"
        " 10000 m (the first, at stamp 0.000000000 s: [1e+308, 0.0, 0.0])"
    )
    assert [f.data["stamp_ns"] for f in skipped] == [0, 2000]
    assert np.isfinite(tree.lookup("odom", "cam0", 2000)).all()
    direct = TfTree.from_transforms(static=[_edge("a", "b", far)])
    assert not direct.static
    assert [f.data["source"] for f in direct.findings] == ["static transforms"]


def test_tagslam_test_22_links_the_odometry_frame_and_the_camera_to_base_link() -> None:
    recording = open_recording(TAGSLAM / "test_22" / "session.mcap")
    tree = TfTree.from_recording(recording)
    assert tree.frames() == {"base_link", "cam0", "camera_pose_frame"}
    assert tree.connected("base_link", "camera_pose_frame")
    assert tree.connected("base_link", "cam0")
    T = tree.lookup("base_link", "camera_pose_frame")
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.032, 0.0])
    want = T_from_xyz_quat_xyzw(
        [0.0, 0.032, 0.0],
        [0.5032350166626843, -0.49723221160726633, 0.5012340816442116, 0.4982760692055543],
    )
    np.testing.assert_allclose(T, want, atol=1e-9)
    np.testing.assert_allclose(tree.lookup("cam0", "base_link"), np.eye(4), atol=1e-12)


@settings(max_examples=60)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 8),
    pick=st.tuples(st.integers(0, 7), st.integers(0, 7), st.integers(0, 7)),
)
def test_lookups_compose_and_invert(seed: int, n: int, pick: tuple[int, int, int]) -> None:
    rng = np.random.default_rng(seed)
    frames = [f"f{i}" for i in range(n)]
    edges = [_edge(frames[int(rng.integers(0, i))], frames[i], _random_T(rng)) for i in range(1, n)]
    tree = TfTree.from_transforms(static=edges)
    a, b, c = (frames[i % n] for i in pick)
    np.testing.assert_allclose(tree.lookup(a, b) @ tree.lookup(b, a), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(tree.lookup(a, c), tree.lookup(a, b) @ tree.lookup(b, c), atol=1e-9)
