"""``refine`` on real TagSLAM sessions (recorded detections) and its outputs."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.api.records import OutputOptions, RefineOptions
from qrgraph.api.refine import refine
from qrgraph.detection.cache import detect_cached
from qrgraph.detection.stream import DetectSettings
from qrgraph.errors import MapError, OutputError, RecordingError
from qrgraph.geometry import quat_xyzw_to_matrix
from qrgraph.graph.selfcal import SelfCalSettings
from qrgraph.io.recording import open_recording
from qrgraph.io.tf import TfTree
from qrgraph.io.tum import read_tum
from qrgraph.types import of_kind
from tests.helpers import refine_into

if TYPE_CHECKING:
    from collections.abc import Callable

    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import Detection, Finding

DATA = Path(__file__).parent / "data" / "tagslam"


def _compare(test: str, out: Path) -> tuple[float, float, float, int]:
    """Median position (m) and angle (deg) differences to TagSLAM, median landmark difference."""
    ref = read_tum(DATA / test / "reference" / "tagslam_trajectory.tum")
    est = read_tum(out / "trajectory.tum")
    # The reference's stamps went through float seconds: match within 1 ms.
    k = np.clip(np.searchsorted(est.stamps_ns, ref.stamps_ns), 1, len(est) - 1)
    k = np.where(
        np.abs(est.stamps_ns[k - 1] - ref.stamps_ns) < np.abs(est.stamps_ns[k] - ref.stamps_ns),
        k - 1,
        k,
    )
    ok = np.abs(est.stamps_ns[k] - ref.stamps_ns) < 1_000_000
    dp = np.linalg.norm(ref.positions_xyz[ok] - est.positions_xyz[k[ok]], axis=1)
    angles = []
    for a, b in zip(np.flatnonzero(ok), k[ok], strict=True):
        R = quat_xyzw_to_matrix(ref.orientations_quat_xyzw[a]).T @ quat_xyzw_to_matrix(
            est.orientations_quat_xyzw[b]
        )
        angles.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    ref_lm = {
        lm["id"]: lm
        for lm in json.loads((DATA / test / "reference" / "tagslam_landmarks.json").read_text())[
            "landmarks"
        ]
    }
    est_lm = json.loads((out / "landmarks.json").read_text())["landmarks"]
    lm_err = [
        np.linalg.norm(np.subtract(lm["position_m"], ref_lm[lm["id"]]["position_m"]))
        for lm in est_lm
    ]
    return float(np.median(dp)), float(np.median(angles)), float(np.median(lm_err)), int(ok.sum())


@pytest.mark.slow
@pytest.mark.parametrize("test", ["test_1", "test_16", "test_17"])
def test_tagslam_sessions_match_the_reference(test: str, tmp_path: Path) -> None:
    refine_into(DATA / test / "session.mcap", tmp_path, map=DATA / test / "map.json")
    pos_m, angle_deg, lm_m, matched = _compare(test, tmp_path)
    assert matched == len(read_tum(DATA / test / "reference" / "tagslam_trajectory.tum"))
    assert pos_m <= 0.01
    assert angle_deg <= 0.5
    assert lm_m <= 0.01


@pytest.mark.slow
def test_a_map_orientation_without_a_position_turns_the_local_frame(tmp_path: Path) -> None:
    # before 2026-12-20 (second session) it was dropped without a word: the local frame was
    # 90 degrees off TagSLAM's orientation
    document = json.loads((DATA / "test_16" / "map.json").read_text())
    for key in ("position_m", "position_sigma_m"):
        del document["landmarks"][0][key]
    rotated = tmp_path / "orientation_only.json"
    rotated.write_text(json.dumps(document))
    solution = refine(DATA / "test_16" / "session.mcap", map=rotated).solution
    assert solution.anchor is not None
    assert of_kind(solution.findings, "local_frame_turned")
    ref = read_tum(DATA / "test_16" / "reference" / "tagslam_trajectory.tum")
    R_ref = quat_xyzw_to_matrix(ref.orientations_quat_xyzw[0])
    R_est = solution.T_map_base[0][:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R_ref.T @ R_est) - 1) / 2, -1, 1)))
    assert angle < 0.5  # measured 0.16 deg (median over the frames)


@pytest.mark.slow
def test_tagslam_22_with_odometry_matches_the_reference(tmp_path: Path) -> None:
    """test_22's odometry (T265) is synced one message per frame, with stamps that do not
    match the detections'. With the test's own TagSLAM configuration (approximate sync, so
    message k pairs with frame k; ``odom_translation_noise`` 0.02 m and
    ``odom_rotation_noise`` 0.02 rad per frame), every frame, detections or not, matches."""
    test = "test_22"
    result = refine_into(
        DATA / test / "session.mcap",
        tmp_path,
        map=DATA / test / "map.json",
        odom_sigma_m=0.02,
        odom_sigma_rad=0.02,
        odom_association="paired",
    )
    pos_m, angle_deg, lm_m, matched = _compare(test, tmp_path)
    assert matched == len(read_tum(DATA / test / "reference" / "tagslam_trajectory.tum"))
    assert result.problem.n_frames > len(set(result.problem.det_frame.tolist()))
    assert pos_m <= 0.01
    assert angle_deg <= 0.5
    assert lm_m <= 0.01
    assert result.summary.planar is False  # a handheld T265 moves in 3D
    assert result.summary.odometry_misfit is not None
    assert result.summary.odometry_misfit["flagged"] is False
    assert not of_kind(result.findings, "odometry_misfit")


def test_tagslam_22_with_default_flags_estimates_the_odometry_noise(tmp_path: Path) -> None:
    """test_22's T265 under the wheel-odometry default noise: its noise per step is estimated
    from the session (about 21 mrad and 24 mm, against TagSLAM's configured 20 and 20). Only
    TagSLAM's noise exactly gives within 1 cm of its solution (docs/accuracy.md)."""
    test = "test_22"
    result = refine_into(
        DATA / test / "session.mcap",
        tmp_path,
        map=DATA / test / "map.json",
        outputs=OutputOptions(force=True, mcap=False, report=False),
    )
    ref = read_tum(DATA / test / "reference" / "tagslam_trajectory.tum")
    T_ref = ref.poses_at(result.problem.frame_stamps_ns)
    ok = np.isfinite(T_ref[:, 0, 0])
    error_m = np.linalg.norm(T_ref[ok, :3, 3] - result.solution.T_map_base[ok, :3, 3], axis=1)
    assert ok.sum() >= 110
    assert float(np.sqrt(np.mean(error_m**2))) <= 0.015
    assert not any(result.solution.flags)
    noise = result.summary.odometry_noise
    assert noise is not None
    assert (noise["by"], noise["loosened"]) == ("session", True)
    assert noise["rotation_scale"] > 3.0
    assert noise["translation_scale"] > 3.0
    assert noise["misfit_after_sigmas"]["rotation"] < 1.5
    assert json.loads((tmp_path / "summary.json").read_text())["odometry_noise"] == noise
    assert of_kind(result.findings, "odometry_noise_estimated")
    assert result.summary.odometry_misfit is not None
    assert result.summary.odometry_misfit["flagged"] is False


@pytest.mark.slow
def test_odometry_more_noisy_than_its_model_is_reported(tmp_path: Path) -> None:
    """test_22's T265 given the wheel-odometry default noise by flag (10 times too confident)
    pulls the frames 12 cm off TagSLAM's; the flags are not overridden, and the run says so,
    naming the odometry and the flags."""
    test = "test_22"
    result = refine_into(
        DATA / test / "session.mcap",
        tmp_path,
        map=DATA / test / "map.json",
        odom_sigma_m=0.002,
        odom_sigma_rad=0.002,
    )
    noise = result.summary.odometry_noise
    assert noise is not None
    assert (noise["by"], noise["loosened"]) == ("flag", False)
    misfit = result.summary.odometry_misfit
    assert misfit is not None
    assert misfit["flagged"] is True
    assert max(misfit["rotation_rms_sigmas"]) > 3.0
    (warning,) = of_kind(result.findings, "odometry_misfit")
    assert warning.severity == "warning"
    assert warning.subject == "/odom"
    assert "(/odom)" in warning.message
    assert "--odom-sigma-rad" in warning.message
    assert warning.to_json() in json.loads((tmp_path / "summary.json").read_text())["findings"]


def test_tagslam_22_interpolated_odometry_matches_where_tags_are_seen() -> None:
    """Interpolated by its own stamps instead, the odometry still gives every frame a pose,
    and the frames that see tags match TagSLAM within 1 cm."""
    test = "test_22"
    options = RefineOptions(odom_sigma_m=0.02, odom_sigma_rad=0.02)
    result = refine(DATA / test / "session.mcap", map=DATA / test / "map.json", options=options)
    problem = result.problem
    seen = np.unique(problem.det_frame)
    assert problem.n_frames >= 110
    ref = read_tum(DATA / test / "reference" / "tagslam_trajectory.tum")
    T_ref = ref.poses_at(problem.frame_stamps_ns[seen])
    ok = np.isfinite(T_ref[:, 0, 0])
    error_m = np.linalg.norm(T_ref[ok, :3, 3] - result.solution.T_map_base[seen][ok, :3, 3], axis=1)
    assert np.median(error_m) <= 0.01


def _count(findings: tuple[Finding, ...], kind: str) -> int:
    """The frames counted by the one finding of ``kind``."""
    (found,) = of_kind(findings, kind)
    return int(found.data["frames"])  # type: ignore[call-overload]


@pytest.mark.slow
def test_tagslam_1_with_the_motion_prior_places_nearby_frames_and_matches_as_well(
    tmp_path: Path,
) -> None:
    """test_1 has no odometry, and 41 of its 269 detection messages hold no tag (the first 19
    and the last 22, over 8-10 s): without the prior they get no pose; with it those within
    its 1 s reach of a tag view get one, and the frames that see tags match TagSLAM at least as
    well (measured: 1.76 mm median against 2.01 mm without the prior)."""
    test = "test_1"
    recording, lm_map = DATA / test / "session.mcap", DATA / test / "map.json"
    outputs = OutputOptions(force=True, mcap=False)
    off = refine_into(recording, tmp_path / "off", map=lm_map, outputs=outputs)
    pos_off, _, _, matched_off = _compare(test, tmp_path / "off")
    on = refine_into(
        recording, tmp_path / "on", map=lm_map, outputs=outputs, motion_prior_mode="on"
    )
    pos_on, angle_on, lm_on, matched_on = _compare(test, tmp_path / "on")
    unposed = _count(off.findings, "frames_without_pose")  # nothing constrains them
    placed = _count(on.findings, "frames_placed_by_motion_prior")
    beyond = _count(on.findings, "frames_without_pose")  # beyond the motion prior's reach
    assert "nothing constrains them" in of_kind(off.findings, "frames_without_pose")[0].message
    assert "the motion prior's reach" in of_kind(on.findings, "frames_without_pose")[0].message
    assert placed + beyond == unposed
    assert 0 < placed == on.problem.n_frames - off.problem.n_frames
    assert on.summary.counts["frames_by_motion_prior"] == placed
    assert on.summary.counts["motion_prior_edges"] == on.problem.n_frames - 1
    assert off.summary.counts["motion_prior_edges"] == 0
    assert len(read_tum(tmp_path / "on" / "trajectory.tum")) == on.problem.n_frames
    reference = read_tum(DATA / test / "reference" / "tagslam_trajectory.tum")
    assert matched_on == matched_off == len(reference)
    assert pos_on <= pos_off
    assert angle_on <= 0.5
    assert lm_on <= 0.01


def test_paired_odometry_needs_one_message_per_frame() -> None:
    test = "test_16"
    options = RefineOptions(odom_association="paired")
    with pytest.raises(RecordingError, match="paired odometry needs an odometry topic"):
        refine(DATA / test / "session.mcap", map=DATA / test / "map.json", options=options)


def test_odometry_on_another_clock_is_an_error_not_a_silent_run(tmp_path: Path) -> None:
    # test_22's detections 200 s late against its T265 odometry: no frame overlaps it
    test = "test_22"

    def late(recording: Recording, layout: SessionLayout) -> list[Detection]:
        run = detect_cached(recording, layout, DetectSettings(), None)
        found = [row.detection for row in run.rows]
        return [replace(d, stamp_ns=d.stamp_ns + 200 * 10**9) for d in found]

    with pytest.raises(RecordingError, match=r"none of the \d+ camera frames") as err:
        refine_into(
            DATA / test / "session.mcap", tmp_path, map=DATA / test / "map.json", detections=late
        )
    assert "'/odom'" in str(err.value)
    gap = re.search(r"ends ([\d.]+) s before the first frame", str(err.value))
    assert gap is not None
    assert 150 < float(gap.group(1)) < 200  # 200 s less the session's 35 s
    assert "--odom-topic ''" in str(err.value)
    assert not (tmp_path / "trajectory.tum").exists()


def test_a_map_none_of_whose_landmarks_is_seen_is_an_error(tmp_path: Path) -> None:
    # test_16's own map with every id renamed, as a map of another site would be
    document = json.loads((DATA / "test_16" / "map.json").read_text())
    for lm in document["landmarks"]:
        lm["id"] = f"site2-{lm['id']}"
    other = tmp_path / "other_site.json"
    other.write_text(json.dumps(document))
    with pytest.raises(MapError, match=r"other_site.json: none of its \d+ landmarks is seen") as e:
        refine(DATA / "test_16" / "session.mcap", map=other)
    assert "'site2-" in str(e.value)
    assert "the detections read [" in str(e.value)


@pytest.mark.slow
def test_map_landmarks_the_session_does_not_see_are_named(tmp_path: Path) -> None:
    # before 2026-12-20 (second session) a mistyped id among seen ones went unsaid
    document = json.loads((DATA / "test_16" / "map.json").read_text())
    document["landmarks"].append({"id": "2b", "size_m": 0.16})
    typo = tmp_path / "typo.json"
    typo.write_text(json.dumps(document))
    result = refine(DATA / "test_16" / "session.mcap", map=typo)
    (unseen,) = of_kind(result.solution.findings, "map_landmarks_unseen")
    assert unseen.data["unseen"] == ["2b"]
    assert f"{typo}: 1 of its 2 landmarks is not seen in the session: ['2b']" in unseen.message


@pytest.mark.parametrize("document", [{}, {"frame": "map", "landmarks": []}])
def test_a_map_that_holds_nothing_is_an_error(document: dict, tmp_path: Path) -> None:
    # before 2026-12-20 it was accepted without a word, as if --map had been left out
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps(document))
    with pytest.raises(MapError, match=r"empty.json: holds no landmarks, no default_size_m"):
        refine_into(DATA / "test_16" / "session.mcap", tmp_path / "out", map=empty)
    assert not (tmp_path / "out" / "summary.json").exists()


@pytest.mark.slow
def test_outputs_are_complete_and_not_overwritten_without_force(
    tmp_path: Path, report_plots: Callable[[str], list[str]]
) -> None:
    test = "test_16"
    result = refine(DATA / test / "session.mcap", map=DATA / test / "map.json")
    written = result.write(tmp_path)
    assert [p.name for p in written] == [
        "trajectory.tum",
        "landmarks.json",
        "refined.mcap",
        "report.html",
        "summary.json",  # last: a folder with a summary.json holds a complete set
    ]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["counts"]["frames"] == 297
    report = (tmp_path / "report.html").read_text()
    assert "297 frames placed" in report
    assert "Pose uncertainty of 5 sampled frames" in report
    assert len(summary["frame_sigmas"]["stamps_ns"]) == 5
    # one 0.16 m tag 3.4 m away under the 1 px recorded detections are given: held weakly,
    # but its corners fit within 0.1 px, which the warning says (with --sigma-px 0.1, 10 mm)
    (weak,) = (f for f in summary["findings"] if f["kind"] == "trajectory_held_weakly")
    assert weak["severity"] == "warning"
    assert "against the 1.00 px they are given" in weak["message"]
    assert "--sigma-px" in weak["message"]
    assert report_plots(report) == [  # the map is the interactive SVG; a handheld camera's
        "side-view",  # path is not planar
        "residuals-over-time",
        "landmark-residuals",
        "landmark-sigmas",
        "corner-histogram",
    ]
    assert report.count("<tr data-landmark=") == summary["counts"]["landmarks"]
    assert summary["counts"]["landmarks"] == 5
    assert summary["solver"]["final_error"] < summary["solver"]["initial_error"]
    assert {"initialize_s", "build_s", "solve_s", "read_s"} <= set(summary["timings_s"])
    landmarks = json.loads((tmp_path / "landmarks.json").read_text())["landmarks"]
    fixed = next(lm for lm in landmarks if lm["id"] == "2")
    assert fixed["size_estimated"] is False
    assert fixed["position_sigma_m"] < 1e-3
    assert all(lm["observations"] > 0 and lm["reprojection_rms_px"] < 2.0 for lm in landmarks)
    recording = open_recording(tmp_path / "refined.mcap")
    pose_type = "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert recording.topics["/qrgraph/pose"].msg_type == pose_type
    assert recording.topics["/qrgraph/path"].msg_type == "nav_msgs/msg/Path"
    assert recording.topics["/tf_static"].msg_type == "tf2_msgs/msg/TFMessage"
    tf = TfTree.from_recording(recording)  # no odometry: map -> base_link, as the TUM file
    assert sorted(tf.dynamic) == [("map", "base_link")]
    assert sorted(tf.static) == [("base_link", "cam0")]
    assert recording.topics["/qrgraph/landmarks"].msg_type == "visualization_msgs/msg/MarkerArray"
    assert sum(1 for _ in recording.messages(["/qrgraph/pose"])) == 297
    with pytest.raises(OutputError, match=r"already holds \['trajectory.tum'"):
        result.write(tmp_path)
    with pytest.raises(OutputError, match=r"already holds \['trajectory.tum'"):
        refine_into(
            DATA / test / "session.mcap",
            tmp_path,
            map=DATA / test / "map.json",
            outputs=OutputOptions(),
        )


@pytest.mark.slow
def test_fisheye_intrinsics_are_refined_on_a_real_session(tmp_path: Path) -> None:
    """test_1's equidistant camera: --refine-intrinsics estimates fx, fy, cx, cy and k1..k4
    (before 2026-12-20 it crashed reading GTSAM's Cal3Fisheye back, whose vector() holds no
    distortion), then holds the focal length, which the estimate confirms, and the positions
    still match TagSLAM's (7.4 mm median; 8.5 mm with everything free). cx moves 5.5 px
    (5.1 sigma, flagged), so the orientations differ from TagSLAM's, solved with the
    published calibration, by 0.81 deg (median; 0.86 deg with everything free)."""
    test = "test_1"
    result = refine_into(
        DATA / test / "session.mcap",
        tmp_path,
        map=DATA / test / "map.json",
        selfcal=SelfCalSettings(),
    )
    (entry,) = result.summary.calibration
    intrinsics = entry["intrinsics"]
    assert set(intrinsics) == {"fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"}
    assert {name for name, row in intrinsics.items() if row["held"]} == {"fx", "fy"}
    for row in intrinsics.values():
        assert row["sigma"] > 0
        assert abs(row["estimated"] - row["published"]) <= 6 * row["sigma"]
    assert [f.split(" off")[0] for f in entry["flags"]] == ["published cx"]
    assert intrinsics["k2"]["estimated"] != intrinsics["k2"]["published"]
    (held,) = of_kind(result.findings, "intrinsics_held")
    assert held.severity == "info"
    assert held.subject == "cam0"
    assert held.data["held"] == ["focal length"]
    pos_m, angle_deg, _, _ = _compare(test, tmp_path)
    assert pos_m <= 0.01
    assert angle_deg <= 1.5


@pytest.mark.slow
def test_tagslam_22_odometry_association_is_chosen_and_reported(tmp_path: Path) -> None:
    """test_22's T265 has one message per camera frame, its intervals following the frames':
    by default it is paired; the flag still wins, and the misfit warning then names the other
    association."""
    test = "test_22"
    wheel = {"odom_sigma_m": 0.002, "odom_sigma_rad": 0.002}  # the misfit is not estimated away
    auto = refine_into(
        DATA / test / "session.mcap", tmp_path / "auto", map=DATA / test / "map.json", **wheel
    ).summary
    association = auto.odometry_association
    assert association is not None
    assert (association["chosen"], association["by"]) == ("paired", "auto")
    assert association["interval_correlation"] > 0.5
    assert set(association["costs"]) == {"interpolate", "paired"}
    (chosen,) = of_kind(auto.findings, "odometry_association")
    assert (chosen.severity, chosen.data["chosen"]) == ("info", "paired")
    assert json.loads((tmp_path / "auto" / "summary.json").read_text())["odometry_association"]
    flag = refine(
        DATA / test / "session.mcap",
        map=DATA / test / "map.json",
        options=RefineOptions(odom_association="interpolate", **wheel),  # type: ignore[arg-type]
    ).summary
    assert flag.odometry_association is not None
    assert flag.odometry_association["by"] == "flag"
    assert flag.odometry_association["chosen"] == "interpolate"
    (warning,) = of_kind(flag.findings, "odometry_misfit")
    assert "--odom-association paired" in warning.message


def test_tagslam_22_without_a_map_does_not_see_a_tag_in_two_places() -> None:
    """Without a map, test_22's tag '2' is one label: its views seen from about one place,
    and their corners undistorted (fisheye) before they are placed."""
    result = refine(DATA / "test_22" / "session.mcap")
    assert not of_kind(result.findings, "landmark_in_two_places")
