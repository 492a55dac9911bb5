"""``refine`` on real TagSLAM sessions (recorded detections) and its outputs."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from qrgraph.errors import MapError, OutputError, RecordingError
from qrgraph.geometry import quat_xyzw_to_matrix
from qrgraph.graph.selfcal import SelfCalSettings
from qrgraph.io.recording import open_recording
from qrgraph.io.tum import read_tum
from qrgraph.refine import RefineOptions, detect_session, refine

if TYPE_CHECKING:
    from collections.abc import Callable

    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.types import Detection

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


@pytest.mark.parametrize("test", ["test_1", "test_16", "test_17"])
def test_tagslam_sessions_match_the_reference(test: str, tmp_path: Path) -> None:
    refine(DATA / test / "session.mcap", tmp_path, RefineOptions(map_path=DATA / test / "map.json"))
    pos_m, angle_deg, lm_m, matched = _compare(test, tmp_path)
    assert matched == len(read_tum(DATA / test / "reference" / "tagslam_trajectory.tum"))
    assert pos_m <= 0.01
    assert angle_deg <= 0.5
    assert lm_m <= 0.01


def test_a_map_orientation_without_a_position_turns_the_local_frame(tmp_path: Path) -> None:
    # before 2026-12-20 (second session) it was dropped without a word: the local frame was
    # 90 degrees off TagSLAM's orientation
    document = json.loads((DATA / "test_16" / "map.json").read_text())
    for key in ("position_m", "position_sigma_m"):
        del document["landmarks"][0][key]
    rotated = tmp_path / "orientation_only.json"
    rotated.write_text(json.dumps(document))
    options = RefineOptions(map_path=rotated, write_mcap=False, write_report=False)
    solution = refine(DATA / "test_16" / "session.mcap", tmp_path / "out", options).solution
    assert solution.anchor is not None
    assert "the local frame is turned to the stated orientations" in " ".join(solution.warnings)
    ref = read_tum(DATA / "test_16" / "reference" / "tagslam_trajectory.tum")
    R_ref = quat_xyzw_to_matrix(ref.orientations_quat_xyzw[0])
    R_est = solution.T_map_base[0][:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R_ref.T @ R_est) - 1) / 2, -1, 1)))
    assert angle < 0.5  # measured 0.16 deg (median over the frames)


def test_tagslam_22_with_odometry_matches_the_reference(tmp_path: Path) -> None:
    """test_22's odometry (T265) is synced one message per frame, with stamps that do not
    match the detections'. With the test's own TagSLAM configuration (approximate sync, so
    message k pairs with frame k; ``odom_translation_noise`` 0.02 m and
    ``odom_rotation_noise`` 0.02 rad per frame), every frame, detections or not, matches."""
    test = "test_22"
    options = RefineOptions(
        map_path=DATA / test / "map.json",
        odom_sigma_m=0.02,
        odom_sigma_rad=0.02,
        odom_association="paired",
    )
    result = refine(DATA / test / "session.mcap", tmp_path, options)
    pos_m, angle_deg, lm_m, matched = _compare(test, tmp_path)
    assert matched == len(read_tum(DATA / test / "reference" / "tagslam_trajectory.tum"))
    assert result.problem.n_frames > len(set(result.problem.det_frame.tolist()))
    assert pos_m <= 0.01
    assert angle_deg <= 0.5
    assert lm_m <= 0.01
    assert result.summary["planar"] is False  # a handheld T265 moves in 3D
    assert result.summary["odometry_misfit"]["flagged"] is False
    assert not [w for w in result.summary["warnings"] if "disagrees with the codes" in w]


def test_odometry_more_noisy_than_its_model_is_reported(tmp_path: Path) -> None:
    """test_22's T265 under the wheel-odometry default noise (10 times too confident) pulls
    the frames 12 cm off TagSLAM's; the run says so, naming the odometry and the flags."""
    test = "test_22"
    result = refine(
        DATA / test / "session.mcap", tmp_path, RefineOptions(map_path=DATA / test / "map.json")
    )
    misfit = result.summary["odometry_misfit"]
    assert misfit["flagged"] is True
    assert max(misfit["rotation_rms_sigmas"]) > 3.0
    (warning,) = [w for w in result.summary["warnings"] if "disagrees with the codes" in w]
    assert "(/odom)" in warning
    assert "--odom-sigma-rad" in warning
    assert warning in json.loads((tmp_path / "summary.json").read_text())["warnings"]


def test_tagslam_22_interpolated_odometry_matches_where_tags_are_seen(tmp_path: Path) -> None:
    """Interpolated by its own stamps instead, the odometry still gives every frame a pose,
    and the frames that see tags match TagSLAM within 1 cm."""
    test = "test_22"
    options = RefineOptions(
        map_path=DATA / test / "map.json", odom_sigma_m=0.02, odom_sigma_rad=0.02
    )
    result = refine(DATA / test / "session.mcap", tmp_path, options)
    problem = result.problem
    seen = np.unique(problem.det_frame)
    assert problem.n_frames >= 110
    ref = read_tum(DATA / test / "reference" / "tagslam_trajectory.tum")
    T_ref = ref.poses_at(problem.frame_stamps_ns[seen])
    ok = np.isfinite(T_ref[:, 0, 0])
    error_m = np.linalg.norm(T_ref[ok, :3, 3] - result.solution.T_map_base[seen][ok, :3, 3], axis=1)
    assert np.median(error_m) <= 0.01


def _count(warnings: list[str], text: str) -> int:
    """The count that opens the one warning containing ``text``."""
    (found,) = [w for w in warnings if text in w]
    return int(found.split()[0])


def test_tagslam_1_with_the_motion_prior_places_nearby_frames_and_matches_as_well(
    tmp_path: Path,
) -> None:
    """test_1 has no odometry, and 41 of its 269 detection messages hold no tag (the first 19
    and the last 22, over 8-10 s): without the prior they get no pose; with it those within
    its 1 s reach of a tag view get one, and the frames that see tags match TagSLAM at least as
    well (measured: 1.76 mm median against 2.01 mm without the prior)."""
    test = "test_1"
    options = RefineOptions(map_path=DATA / test / "map.json", write_mcap=False)
    off = refine(DATA / test / "session.mcap", tmp_path / "off", options)
    pos_off, _, _, matched_off = _compare(test, tmp_path / "off")
    on = refine(
        DATA / test / "session.mcap", tmp_path / "on", replace(options, motion_prior_mode="on")
    )
    pos_on, angle_on, lm_on, matched_on = _compare(test, tmp_path / "on")
    unposed = _count(off.summary["warnings"], "nothing constrains them, so they get no pose")
    placed = _count(on.summary["warnings"], "the motion prior places them")
    beyond = _count(on.summary["warnings"], "(the motion prior's reach): they get no pose")
    assert placed + beyond == unposed
    assert 0 < placed == on.problem.n_frames - off.problem.n_frames
    assert on.summary["counts"]["frames_by_motion_prior"] == placed
    assert on.summary["counts"]["motion_prior_edges"] == on.problem.n_frames - 1
    assert off.summary["counts"]["motion_prior_edges"] == 0
    assert len(read_tum(tmp_path / "on" / "trajectory.tum")) == on.problem.n_frames
    reference = read_tum(DATA / test / "reference" / "tagslam_trajectory.tum")
    assert matched_on == matched_off == len(reference)
    assert pos_on <= pos_off
    assert angle_on <= 0.5
    assert lm_on <= 0.01


def test_paired_odometry_needs_one_message_per_frame(tmp_path: Path) -> None:
    test = "test_16"
    options = RefineOptions(map_path=DATA / test / "map.json", odom_association="paired")
    with pytest.raises(RecordingError, match="paired odometry needs an odometry topic"):
        refine(DATA / test / "session.mcap", tmp_path, options)


def test_odometry_on_another_clock_is_an_error_not_a_silent_run(tmp_path: Path) -> None:
    # test_22's detections 200 s late against its T265 odometry: no frame overlaps it
    test = "test_22"

    def late(recording: Recording, layout: SessionLayout) -> list[Detection]:
        found, _ = detect_session(recording, layout, tmp_path)
        return [replace(d, stamp_ns=d.stamp_ns + 200 * 10**9) for d in found]

    options = RefineOptions(map_path=DATA / test / "map.json", write_mcap=False)
    with pytest.raises(RecordingError, match=r"none of the \d+ camera frames") as err:
        refine(DATA / test / "session.mcap", tmp_path, options, detection_source=late)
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
        refine(DATA / "test_16" / "session.mcap", tmp_path / "out", RefineOptions(map_path=other))
    assert "'site2-" in str(e.value)
    assert "the detections read [" in str(e.value)


def test_map_landmarks_the_session_does_not_see_are_named(tmp_path: Path) -> None:
    # before 2026-12-20 (second session) a mistyped id among seen ones went unsaid
    document = json.loads((DATA / "test_16" / "map.json").read_text())
    document["landmarks"].append({"id": "2b", "size_m": 0.16})
    typo = tmp_path / "typo.json"
    typo.write_text(json.dumps(document))
    options = RefineOptions(map_path=typo, write_mcap=False, write_report=False)
    result = refine(DATA / "test_16" / "session.mcap", tmp_path / "out", options)
    assert f"{typo}: 1 of its 2 landmarks is not seen in the session: ['2b']" in " ".join(
        result.solution.warnings
    )


@pytest.mark.parametrize("document", [{}, {"frame": "map", "landmarks": []}])
def test_a_map_that_holds_nothing_is_an_error(document: dict, tmp_path: Path) -> None:
    # before 2026-12-20 it was accepted without a word, as if --map had been left out
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps(document))
    with pytest.raises(MapError, match=r"empty.json: holds no landmarks, no default_size_m"):
        refine(DATA / "test_16" / "session.mcap", tmp_path / "out", RefineOptions(map_path=empty))
    assert not (tmp_path / "out" / "summary.json").exists()


def test_outputs_are_complete_and_not_overwritten_without_force(
    tmp_path: Path, report_plots: Callable[[str], list[str]]
) -> None:
    test = "test_16"
    result = refine(
        DATA / test / "session.mcap", tmp_path, RefineOptions(map_path=DATA / test / "map.json")
    )
    assert {p.name for p in result.written} == {
        "trajectory.tum",
        "landmarks.json",
        "summary.json",
        "refined.mcap",
        "report.html",
    }
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["counts"]["frames"] == 297
    report = (tmp_path / "report.html").read_text()
    assert "297 frames placed" in report
    assert "Pose uncertainty of 5 sampled frames" in report
    assert len(summary["frame_sigmas"]["stamps_ns"]) == 5
    # one 0.16 m tag 3.4 m away under the 1 px recorded detections are given: held weakly,
    # but its corners fit within 0.1 px, which the warning says (with --sigma-px 0.1, 10 mm)
    (weak,) = (w for w in summary["warnings"] if "the trajectory is held weakly" in w)
    assert "against the 1.00 px they are given" in weak
    assert "--sigma-px" in weak
    assert report_plots(report) == [
        "map",
        "residuals-over-time",
        "landmark-residuals",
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
    assert recording.topics["/qrgraph/pose"].msg_type == "geometry_msgs/msg/PoseStamped"
    assert recording.topics["/tf"].msg_type == "tf2_msgs/msg/TFMessage"
    assert recording.topics["/qrgraph/landmarks"].msg_type == "visualization_msgs/msg/MarkerArray"
    assert sum(1 for _ in recording.messages(["/qrgraph/pose"])) == 297
    with pytest.raises(OutputError, match=r"already holds \['trajectory.tum'"):
        refine(
            DATA / test / "session.mcap", tmp_path, RefineOptions(map_path=DATA / test / "map.json")
        )


def test_fisheye_intrinsics_are_refined_on_a_real_session(tmp_path: Path) -> None:
    """test_1's equidistant camera: --refine-intrinsics estimates fx, fy, cx, cy and k1..k4
    (before 2026-12-20 it crashed reading GTSAM's Cal3Fisheye back, whose vector() holds no
    distortion), then holds the focal length, which the estimate confirms, and the positions
    still match TagSLAM's (7.4 mm median; 8.5 mm with everything free). cx moves 5.5 px
    (5.1 sigma, flagged), so the orientations differ from TagSLAM's, solved with the
    published calibration, by 0.81 deg (median; 0.86 deg with everything free)."""
    test = "test_1"
    options = RefineOptions(map_path=DATA / test / "map.json", selfcal=SelfCalSettings())
    result = refine(DATA / test / "session.mcap", tmp_path, options)
    (entry,) = result.summary["calibration"]
    intrinsics = entry["intrinsics"]
    assert set(intrinsics) == {"fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"}
    assert {name for name, row in intrinsics.items() if row["held"]} == {"fx", "fy"}
    for row in intrinsics.values():
        assert row["sigma"] > 0
        assert abs(row["estimated"] - row["published"]) <= 6 * row["sigma"]
    assert [f.split(" off")[0] for f in entry["flags"]] == ["published cx"]
    assert intrinsics["k2"]["estimated"] != intrinsics["k2"]["published"]
    warning = "'cam0': the published focal length lies within 1 sigma"
    assert any(warning in w for w in result.summary["warnings"])
    pos_m, angle_deg, _, _ = _compare(test, tmp_path)
    assert pos_m <= 0.01
    assert angle_deg <= 1.5
