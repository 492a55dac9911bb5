"""The public Python API: in memory until written, and the same files as the CLI."""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

import qrgraph
from qrgraph.api.outputs import map_tf
from qrgraph.cli import main
from qrgraph.graph.motion import MotionPrior
from qrgraph.graph.selfcal import SelfCalSettings
from qrgraph.graph.timeoffset import TimeOffsetSettings
from qrgraph.io.mapfile import load_map
from qrgraph.io.recording import open_recording
from qrgraph.io.tf import TfTree
from qrgraph.types import Trajectory

ROOT = Path(__file__).parents[1]
DEMO = ROOT / "recordings" / "demo" / "session.mcap"
TRUTH_MAP = ROOT / "recordings" / "demo" / "truth" / "landmarks.json"


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture(scope="module")
def demo_result(tmp_path_factory: pytest.TempPathFactory) -> qrgraph.RefineResult:
    empty = tmp_path_factory.mktemp("empty")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(empty)
        result = qrgraph.refine(DEMO)
        assert _files(empty) == []  # nothing is written until write()
    return result


@pytest.mark.slow
def test_refine_in_memory_writes_what_the_cli_writes(
    demo_result: qrgraph.RefineResult, tmp_path: Path
) -> None:
    written = demo_result.write(tmp_path / "api")
    assert [p.name for p in written][-1] == "summary.json"  # the complete set's marker, last
    assert main(["refine", str(DEMO), "--out", str(tmp_path / "cli"), "-q"]) == 0
    for name in ("trajectory.tum", "landmarks.json"):
        assert (tmp_path / "api" / name).read_text() == (tmp_path / "cli" / name).read_text()
    assert {p.name for p in written} == {
        p.name for p in (tmp_path / "cli").iterdir() if not p.name.startswith(".")
    }
    summaries = [json.loads((tmp_path / f / "summary.json").read_text()) for f in ("api", "cli")]
    argv = ["qrgraph", "refine", str(DEMO), "--out", str(tmp_path / "cli"), "-q"]
    assert [s["provenance"]["command_line"] for s in summaries] == [None, argv]
    digest = hashlib.sha256(DEMO.read_bytes()).hexdigest()
    for folder in ("api", "cli"):
        report = (tmp_path / folder / "report.html").read_text()
        assert '<details id="provenance">' in report
        assert digest in report
    assert "qrgraph refine " in (tmp_path / "cli" / "report.html").read_text()


def test_the_result_is_typed_records(demo_result: qrgraph.RefineResult) -> None:
    trajectory = demo_result.trajectory
    assert trajectory.T_map_base.shape == (len(trajectory), 4, 4)
    assert np.all(np.diff(trajectory.stamps_ns) > 0)
    truth = {lm.landmark_id: lm for lm in load_map(TRUTH_MAP).landmarks}
    for lm in demo_result.landmarks:
        assert lm.T_map_landmark.shape == (4, 4)
        assert truth[lm.landmark_id].position_m is not None
        assert np.linalg.norm(lm.T_map_landmark[:3, 3] - truth[lm.landmark_id].position_m) < 0.02
    summary = demo_result.summary.to_json()
    assert json.loads(json.dumps(summary)) == summary
    assert summary["counts"]["frames"] == len(trajectory)
    kinds = {f.kind for f in demo_result.findings}
    assert "planar" in kinds  # the demo's wheel odometry is 2D: information, not a warning
    assert all(f.severity == "info" for f in demo_result.findings if f.kind == "planar")


@pytest.mark.slow
def test_a_map_in_memory_is_a_map(tmp_path: Path) -> None:
    given = load_map(TRUTH_MAP)
    result = qrgraph.refine(DEMO, map=given)
    assert result.summary.map == {
        "source": "the map given",
        "landmarks": len(given.landmarks),
        "seen": len(given.landmarks),
    }
    by_file = qrgraph.refine(DEMO, map=TRUTH_MAP)
    np.testing.assert_allclose(
        result.trajectory.T_map_base, by_file.trajectory.T_map_base, atol=1e-9
    )
    assert _files(tmp_path) == []


def test_evaluate_takes_records_or_files(demo_result: qrgraph.RefineResult, tmp_path: Path) -> None:
    reference = ROOT / "recordings" / "demo" / "truth" / "trajectory.tum"
    in_memory = qrgraph.evaluate(demo_result.trajectory, reference)
    demo_result.write(tmp_path)
    from_files = qrgraph.evaluate(tmp_path / "trajectory.tum", reference)
    assert in_memory.trajectory is not None
    assert from_files.trajectory is not None
    ate = in_memory.trajectory.ate_m.rmse
    assert ate == pytest.approx(from_files.trajectory.ate_m.rmse, abs=1e-6)
    assert ate < 0.01


def test_the_api_is_exported() -> None:
    for name in qrgraph.__all__:
        assert getattr(qrgraph, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        _ = qrgraph.nothing  # type: ignore[attr-defined]


def test_the_summary_records_its_provenance(demo_result: qrgraph.RefineResult) -> None:
    provenance = demo_result.summary.to_json()["provenance"]
    assert provenance["qrgraph_version"] == qrgraph.__version__
    assert provenance["command_line"] is None  # a library call
    assert provenance["options"] == qrgraph.RefineOptions().to_json()
    digest = hashlib.sha256(DEMO.read_bytes()).hexdigest()
    assert provenance["input"] == {
        "recording": str(DEMO),
        "files": [{"name": DEMO.name, "size_bytes": DEMO.stat().st_size, "sha256": digest}],
    }
    started = datetime.fromisoformat(provenance["run_utc"])
    assert started.utcoffset() == timedelta(0)
    assert timedelta(0) <= datetime.now(UTC) - started < timedelta(hours=1)


def test_options_are_plain_json_with_the_settings_records_as_dicts() -> None:
    options = qrgraph.RefineOptions(
        selfcal=SelfCalSettings(held=frozenset({("cam0", "focal length")})),
        time_offset=TimeOffsetSettings(range_ms=50.0),
        motion_prior=MotionPrior(),
    )
    document = options.to_json()
    assert json.loads(json.dumps(document, allow_nan=False)) == document
    assert document["selfcal"]["held"] == [["cam0", "focal length"]]
    assert document["selfcal"]["focal_sigma_rel"] == SelfCalSettings().focal_sigma_rel
    assert document["time_offset"]["range_ms"] == 50.0
    assert document["motion_prior"]["accel_psd_m2_s3"] == MotionPrior().accel_psd_m2_s3


def _tf_edges(recording: Path) -> set[tuple[str, str]]:
    tree = TfTree.from_recording(open_recording(recording))
    return {*tree.static, *tree.dynamic}


def test_refined_mcap_plays_beside_the_recording(
    demo_result: qrgraph.RefineResult, tmp_path: Path
) -> None:
    written = demo_result.write(tmp_path, qrgraph.OutputOptions(report=False))
    refined = tmp_path / "refined.mcap"
    assert refined in written
    # one tf tree: every frame of the two recordings together has exactly one parent
    edges = _tf_edges(DEMO) | _tf_edges(refined)
    parents: dict[str, set[str]] = {}
    for parent, child in edges:
        parents.setdefault(child, set()).add(parent)
    camera_frame = "camera_optical_frame"
    assert parents == {"odom": {"map"}, "base_link": {"odom"}, camera_frame: {"base_link"}}
    recording, played = open_recording(DEMO), open_recording(refined)
    tree = TfTree.from_recording(recording)
    mine = TfTree.from_recording(played)
    merged = TfTree({**tree.static, **mine.static}, {**tree.dynamic, **mine.dynamic})
    assert merged.findings == []
    trajectory = demo_result.trajectory
    for k in range(0, len(trajectory), 7):  # map -> odom -> base_link is the refined pose
        stamp = int(trajectory.stamps_ns[k])
        np.testing.assert_allclose(
            merged.lookup("map", "base_link", stamp), trajectory.T_map_base[k], atol=1e-6
        )
    (camera,) = demo_result.session.cameras.values()
    np.testing.assert_allclose(
        mine.lookup("base_link", camera.calibration.frame_id), camera.T_base_cam, atol=1e-9
    )
    (path,) = played.messages(["/qrgraph/path"])
    assert path.msg_type == "nav_msgs/msg/Path"
    assert path.message.header.frame_id == "map"
    assert len(path.message.poses) == len(trajectory)
    poses = list(played.messages(["/qrgraph/pose"]))
    assert {m.msg_type for m in poses} == {"geometry_msgs/msg/PoseWithCovarianceStamped"}
    assert [m.message.header.stamp.sec for m in poses[:1]] == [
        int(trajectory.stamps_ns[0]) // 1_000_000_000
    ]
    solution = demo_result.solution
    covariances = np.array([m.message.pose.covariance for m in poses]).reshape(-1, 6, 6)
    assert set(np.flatnonzero(covariances.any(axis=(1, 2)))) == set(solution.sigma_frames)
    k = int(solution.sigma_frames[0])
    np.testing.assert_allclose(
        np.diag(covariances[k]),
        [solution.frame_position_sigma_m[0] ** 2] * 3
        + [solution.frame_orientation_sigma_rad[0] ** 2] * 3,
    )


def test_without_odometry_refined_mcap_places_base_link_in_map() -> None:
    T_map_base = np.tile(np.eye(4), (3, 1, 1))
    T_map_base[:, 0, 3] = [0.0, 1.0, 2.0]
    stamps = np.array([0, 10, 20], dtype=np.int64)
    parent, child, T = map_tf(T_map_base, stamps, None, "base_footprint")
    assert (parent, child) == ("map", "base_footprint")
    np.testing.assert_array_equal(T, T_map_base)
    # odometry that covers the middle frame only: map -> odom there, no tf elsewhere
    odometry = Trajectory(
        frame_id="odom",
        child_frame_id="base_footprint",
        stamps_ns=np.array([8, 12], dtype=np.int64),
        positions_xyz=np.array([[0.5, 0.0, 0.0], [0.5, 0.0, 0.0]]),
        orientations_quat_xyzw=np.array([[0.0, 0.0, 0.0, 1.0]] * 2),
    )
    parent, child, T = map_tf(T_map_base, stamps, odometry, "base_footprint")
    assert (parent, child) == ("map", "odom")
    assert np.isnan(T[0]).all()
    assert np.isnan(T[2]).all()
    np.testing.assert_allclose(T[1][:3, 3], [0.5, 0.0, 0.0])
