"""simulate(): the recording, the truth beside it, and their self-consistency."""

from __future__ import annotations

import collections
import csv
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from qrgraph.detection.decoders import decode_zbar
from qrgraph.detection.payload import parse_payload
from qrgraph.errors import OutputError, SimulationError
from qrgraph.geometry import (
    T_from_xyz_quat_xyzw,
    invert_T,
    landmark_corners,
    project_points,
    yaw_of,
)
from qrgraph.io.mapfile import load_map
from qrgraph.io.recording import open_recording
from qrgraph.io.session import discover
from qrgraph.io.tum import read_tum
from qrgraph.sim.scenarios import SCENARIOS, Scenario, get_scenario
from qrgraph.sim.scene import make_landmark
from qrgraph.sim.session import CORNER_COLUMNS, TRUTH_FILES, simulate

if TYPE_CHECKING:
    from collections.abc import Iterator

TINY = {"duration_s": 3.0, "camera_rate_hz": 2.0, "width_px": 320, "height_px": 180}


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = simulate(get_scenario("demo", **TINY), out, seed=11)
    return out, result


@pytest.fixture(scope="module")
def tiny_stereo(tmp_path_factory):
    out = tmp_path_factory.mktemp("stereo")
    result = simulate(get_scenario("stereo", **TINY), out, seed=12)
    return out, result


class _Msg(NamedTuple):
    topic: str
    schema: str
    log_time_ns: int
    ros_msg: Any


def _read(path: Path, topics: list[str] | None = None) -> Iterator[_Msg]:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=topics, log_time_order=False
        ):
            yield _Msg(channel.topic, schema.name if schema else "", message.log_time, decoded)


def _messages(path: Path) -> dict[str, list[_Msg]]:
    by_topic: dict[str, list[_Msg]] = collections.defaultdict(list)
    for msg in _read(path):
        by_topic[msg.topic].append(msg)
    return by_topic


@pytest.mark.slow
def test_recording_looks_like_a_robot(tiny_demo):
    out, result = tiny_demo
    assert result.recording_path == out / "session.mcap"
    assert sorted(p.name for p in (out / "truth").iterdir()) == sorted(TRUTH_FILES)
    by_topic = _messages(out / "session.mcap")
    assert sorted(by_topic) == [
        "/amcl_pose",
        "/camera/camera_info",
        "/camera/image_raw/compressed",
        "/odom",
        "/tf",
        "/tf_static",
    ]
    schemas = {topic: msgs[0].schema for topic, msgs in by_topic.items()}
    assert schemas["/camera/image_raw/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert schemas["/odom"] == "nav_msgs/msg/Odometry"
    assert schemas["/amcl_pose"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    images = by_topic["/camera/image_raw/compressed"]
    infos = by_topic["/camera/camera_info"]
    assert len(images) == result.frame_count == 6
    image_stamps = [_stamp(m.ros_msg.header) for m in images]
    assert image_stamps == [_stamp(m.ros_msg.header) for m in infos]
    assert {m.ros_msg.header.frame_id for m in images} == {"camera_optical_frame"}
    assert images[0].ros_msg.format == "jpeg"
    decoded = cv2.imdecode(np.frombuffer(images[0].ros_msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == (180, 320)
    assert infos[0].ros_msg.distortion_model == "plumb_bob"
    # odometry at its own ~50 Hz, never on a camera stamp; tf mirrors it
    odom = by_topic["/odom"]
    odom_stamps = np.array([_stamp(m.ros_msg.header) for m in odom])
    assert np.median(np.diff(odom_stamps)) == pytest.approx(20_000_000, rel=0.02)
    assert not set(odom_stamps) & set(image_stamps)
    assert odom[0].ros_msg.header.frame_id == "odom"
    assert odom[0].ros_msg.child_frame_id == "base_link"
    assert len(by_topic["/tf"]) == len(odom)
    static = by_topic["/tf_static"][0].ros_msg.transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in static] == [
        ("base_link", "camera_optical_frame")
    ]
    # messages are written in stamp order, as a recorder writes them
    in_file_order = [m.log_time_ns for m in _read(out / "session.mcap")]
    assert in_file_order == sorted(in_file_order)


@pytest.mark.slow
def test_qrgraph_discovers_the_simulated_topics(tiny_stereo):
    out, _ = tiny_stereo
    layout = discover(open_recording(out / "session.mcap"))
    assert sorted(c.image_topic for c in layout.cameras) == [
        "/front/image_raw/compressed",
        "/right/image_raw/compressed",
    ]
    assert layout.odom_topic == "/odom"
    assert layout.online_topics == ("/amcl_pose",)
    models = sorted(c.calibration.distortion_model for c in layout.cameras if c.calibration)
    assert models == ["equidistant", "plumb_bob"]


def _corner_errors(out: Path) -> tuple[float, int]:
    """Max distance (px) between corners.csv and geometry.project_points of the truth."""
    trajectory = read_tum(out / "truth" / "trajectory.tum")
    T_map_base = {
        int(s): T_from_xyz_quat_xyzw(p, q)
        for s, p, q in zip(
            trajectory.stamps_ns,
            trajectory.positions_xyz,
            trajectory.orientations_quat_xyzw,
            strict=True,
        )
    }
    landmarks = load_map(out / "truth" / "landmarks.json").by_id()
    rig = json.loads((out / "truth" / "rig.json").read_text())
    cameras = {}
    for cam in rig["cameras"]:
        T = cam["T_base_cam"]
        cameras[cam["name"]] = (
            T_from_xyz_quat_xyzw(T["position_m"], T["orientation_xyzw"]),
            np.array(cam["K"]),
            cam["distortion_model"],
            np.array(cam["D"]),
        )
    worst, count = 0.0, 0
    with (out / "truth" / "corners.csv").open() as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == CORNER_COLUMNS
        for row in reader:
            T_base_cam, K, model, D = cameras[row["camera"]]
            lm = landmarks[row["landmark_id"]]
            assert lm.position_m is not None
            assert lm.orientation_xyzw is not None
            assert lm.size_m is not None
            T_map_landmark = T_from_xyz_quat_xyzw(lm.position_m, lm.orientation_xyzw)
            T_cam_landmark = (
                invert_T(T_map_base[int(row["stamp_ns"])] @ T_base_cam) @ T_map_landmark
            )
            p_landmark = landmark_corners(lm.size_m)[int(row["corner"])]
            p_cam = T_cam_landmark[:3, :3] @ p_landmark + T_cam_landmark[:3, 3]
            uv = project_points(p_cam, K, model, D)[0]
            worst = max(
                worst, float(np.hypot(uv[0] - float(row["u_px"]), uv[1] - float(row["v_px"])))
            )
            count += 1
    return worst, count


@pytest.mark.slow
@pytest.mark.parametrize("fixture", ["tiny_demo", "tiny_stereo"])
def test_corner_truth_is_self_consistent(request, fixture):
    """The acceptance check: true corners through true poses and calibration, projected by
    qrgraph.geometry, land within 0.05 px of the written truth (made with cv2.projectPoints)."""
    out, result = request.getfixturevalue(fixture)
    worst, count = _corner_errors(out)
    assert count == 4 * result.code_views > 0
    assert worst < 0.05


@pytest.mark.slow
def test_stereo_truth_covers_both_cameras(tiny_stereo):
    out, result = tiny_stereo
    rows = list(csv.DictReader((out / "truth" / "corners.csv").read_text().splitlines()))
    assert {row["camera"] for row in rows} == {"front", "right"}
    trajectory = read_tum(out / "truth" / "trajectory.tum")
    assert len(trajectory) == result.frame_count  # one pose per camera stamp (none shared)
    rig = json.loads((out / "truth" / "rig.json").read_text())
    assert [c["image_topic"] for c in rig["cameras"]] == [
        "/front/image_raw/compressed",
        "/right/image_raw/compressed",
    ]


@pytest.mark.slow
def test_same_seed_gives_identical_files(tmp_path, tiny_demo):
    out, _ = tiny_demo
    again = tmp_path / "again"
    simulate(get_scenario("demo", **TINY), again, seed=11)
    for name in TRUTH_FILES:
        assert (again / "truth" / name).read_bytes() == (out / "truth" / name).read_bytes(), name
    assert (again / "session.mcap").read_bytes() == (out / "session.mcap").read_bytes()
    other = tmp_path / "other"
    simulate(get_scenario("demo", **TINY), other, seed=12)
    assert (other / "truth" / "corners.csv").read_bytes() != (
        out / "truth" / "corners.csv"
    ).read_bytes()


def test_outputs_are_not_overwritten_without_force(tmp_path):
    scenario = get_scenario("demo", duration_s=1.0, camera_rate_hz=1.0, width_px=64, height_px=36)
    simulate(scenario, tmp_path, seed=1)
    before = (tmp_path / "truth" / "corners.csv").read_bytes()
    with pytest.raises(OutputError, match=r"already holds simulator output \['session.mcap'"):
        simulate(scenario, tmp_path, seed=2)
    assert (tmp_path / "truth" / "corners.csv").read_bytes() == before
    result = simulate(scenario, tmp_path, seed=2, force=True)
    assert result.seed == 2
    assert "frames" in result.summary()


def test_unknown_scenario_and_parameter_are_reported():
    with pytest.raises(
        SimulationError, match=r"unknown scenario 'nope'; known scenarios: \['ceiling'"
    ):
        get_scenario("nope")
    with pytest.raises(SimulationError, match=r"scenario 'demo' has no parameter\(s\) \['fps'\]"):
        get_scenario("demo", fps=3)


def test_scenario_rejects_inconsistent_parts():
    demo = get_scenario("demo")
    with pytest.raises(SimulationError, match="landmark id '1' appears more than once"):
        Scenario(
            name="bad",
            description="",
            room=demo.room,
            landmarks=(demo.landmarks[0], demo.landmarks[0]),
            rig=demo.rig,
            path=demo.path,
            duration_s=1.0,
        )
    with pytest.raises(SimulationError, match="has no camera"):
        Scenario(
            name="bad",
            description="",
            room=demo.room,
            landmarks=(),
            rig=(),
            path=demo.path,
            duration_s=1.0,
        )


def _all_landmarks():
    for name in sorted(SCENARIOS):
        for lm in get_scenario(name).landmarks:
            yield pytest.param(lm, id=f"{name}-{lm.landmark_id}")


@pytest.mark.parametrize("lm", list(_all_landmarks()))
def test_payload_agrees_with_truth(lm):
    facts = parse_payload(lm.payload.encode())
    assert facts.landmark_id == lm.landmark_id
    assert (
        facts.kind
        == {"json": "json", "json_nosize": "json", "paper": "paper", "text": "text"}[
            lm.payload_format
        ]
    )
    p = lm.position_m
    if lm.payload_format == "text":
        assert (facts.x_m, facts.size_m, facts.yaw_rad) == (None, None, None)
        return
    tol_m = 0.005 if lm.payload_format != "paper" else 0.005 + 1e-9
    assert facts.x_m == pytest.approx(p[0], abs=tol_m)
    assert facts.y_m == pytest.approx(p[1], abs=tol_m)
    if lm.payload_format == "paper":
        assert facts.z_m is None
        assert facts.size_m == pytest.approx(lm.size_m, abs=0.005)
    else:
        assert facts.z_m == pytest.approx(p[2], abs=tol_m)
    if lm.payload_format == "json":
        assert facts.size_m == pytest.approx(lm.size_m, abs=0.0005)
    if lm.payload_format == "json_nosize":
        assert facts.size_m is None
    assert facts.yaw_rad is not None
    assert abs(math.remainder(facts.yaw_rad - lm.yaw_rad, 2 * math.pi)) <= math.radians(0.5)
    assert (facts.mount or "wall") == lm.mount
    # the payload's yaw is the face direction (wall) or the up edge (floor, ceiling)
    R = lm.T_map_landmark[:3, :3]
    axis = R[:, 2] if lm.mount == "wall" else R[:, 1]
    assert abs(math.remainder(math.atan2(axis[1], axis[0]) - facts.yaw_rad, 2 * math.pi)) < 0.01


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_codes_face_into_the_room(name):
    scenario = get_scenario(name)
    for lm in scenario.landmarks:
        inward = lm.position_m + 0.3 * lm.T_map_landmark[:3, 2]
        assert scenario.room.contains(inward, tol_m=-0.01), lm.landmark_id
        if lm.mount == "wall":
            assert lm.T_map_landmark[:3, 1].tolist() == pytest.approx([0.0, 0.0, 1.0])
        else:
            assert abs(lm.T_map_landmark[2, 2]) == pytest.approx(1.0)
        assert 0.10 <= lm.size_m <= 0.30


def test_demo_mixes_every_payload_format():
    demo = get_scenario("demo")
    formats = collections.Counter(lm.payload_format for lm in demo.landmarks)
    assert set(formats) == {"json", "json_nosize", "text", "paper"}
    assert {lm.mount for lm in demo.landmarks} == {"wall"}
    assert all(yaw_of(lm.T_map_landmark[:3, :3]) is not None for lm in demo.landmarks)


@pytest.mark.slow
def test_zbar_decodes_the_demo(tmp_path):
    """Over a whole demo loop (one frame a second), ZBar decodes >= 80% of the codes seen
    whole at >= 3 px per module, and never returns a payload that is not printed."""
    result = simulate(get_scenario("demo", camera_rate_hz=1.0), tmp_path, seed=3)
    payloads = {
        lid: entry["payload"]
        for lid, entry in json.loads((tmp_path / "truth" / "payloads.json").read_text()).items()
    }
    eligible: dict[int, set[str]] = collections.defaultdict(set)
    for row in csv.DictReader((tmp_path / "truth" / "corners.csv").read_text().splitlines()):
        if float(row["px_per_module"]) >= 3.0:
            eligible[int(row["stamp_ns"])].add(row["landmark_id"])
    incomplete = {
        (int(row["stamp_ns"]), row["landmark_id"])
        for row in csv.DictReader((tmp_path / "truth" / "corners.csv").read_text().splitlines())
        if row["in_image"] == "0"
    }
    wanted = decoded = 0
    for msg in _read(tmp_path / "session.mcap", topics=["/camera/image_raw/compressed"]):
        stamp = _stamp(msg.ros_msg.header)
        image = cv2.imdecode(np.frombuffer(msg.ros_msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        found = {code.payload.decode() for code in decode_zbar(image)}
        assert found <= set(payloads.values())
        for lid in eligible.get(stamp, set()):
            if (stamp, lid) in incomplete:
                continue
            wanted += 1
            decoded += payloads[lid] in found
    assert wanted == result.decodable_views >= 5
    assert decoded / wanted >= 0.8


def test_paper_payloads_are_wall_codes_facing_a_right_angle():
    with pytest.raises(SimulationError, match="payload format holds wall codes facing"):
        make_landmark(3, "paper", mount="floor", position_m=(1, 1, 0), yaw_deg=0.0, size_m=0.2)
    with pytest.raises(SimulationError, match=r"with yaw 45\.000 deg"):
        make_landmark(3, "paper", mount="wall", position_m=(1, 0, 1), yaw_deg=45.0, size_m=0.2)
    with pytest.raises(SimulationError, match=r"the simulator prints 0\.1 m to 0\.3 m"):
        make_landmark(3, "json", mount="wall", position_m=(1, 0, 1), yaw_deg=90.0, size_m=0.4)
    lm = make_landmark(3, "paper", mount="wall", position_m=(2.004, 0, 1), yaw_deg=-90, size_m=0.14)
    assert lm.payload == "{id: 3; position x: 200; position y: 0; part: 4; size: 14 cm}"
