"""Trajectory and map evaluation: hand-computed numbers, Umeyama truth recovery, invariances,
the real TagSLAM references, and pinned error messages."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qrgraph.cli import main
from qrgraph.errors import MapError, QrgraphError, RecordingError
from qrgraph.evaluation.evaluate import (
    ErrorStats,
    SimilarityTransform,
    associate,
    compare_maps,
    evaluate_trajectories,
    rpe_pairs,
    umeyama_alignment,
)
from qrgraph.evaluation.evaluate_files import EvaluationResult, evaluate_files, format_evaluation
from qrgraph.geometry import matrix_to_quat_xyzw, quat_xyzw_to_matrix, rot_x, rot_z
from qrgraph.io.mapfile import load_map, write_map
from qrgraph.io.tum import read_tum, write_tum
from qrgraph.types import LandmarkMap, Trajectory

DATA = Path(__file__).resolve().parents[1] / "data" / "tagslam"
REFERENCES = sorted(DATA.glob("test_*/reference"))
S = 1_000_000_000
FEW = settings(max_examples=25)


def make_trajectory(
    stamps_ns: list[int], positions_xyz: object, rotations: object | None = None
) -> Trajectory:
    p = np.asarray(positions_xyz, dtype=np.float64).reshape(-1, 3)
    if rotations is None:
        q = np.tile([0.0, 0.0, 0.0, 1.0], (len(p), 1))
    else:
        q = np.array([matrix_to_quat_xyzw(R) for R in np.asarray(rotations)])
    return Trajectory(
        frame_id="map",
        child_frame_id="base_link",
        stamps_ns=np.array(stamps_ns, dtype=np.int64),
        positions_xyz=p,
        orientations_quat_xyzw=q,
    )


def rotations_of(trajectory: Trajectory) -> np.ndarray:
    return np.array([quat_xyzw_to_matrix(q) for q in trajectory.orientations_quat_xyzw])


def transformed(trajectory: Trajectory, S_a_b: SimilarityTransform) -> Trajectory:
    """The trajectory moved by the similarity (positions scaled, orientations rotated)."""
    return make_trajectory(
        trajectory.stamps_ns.tolist(),
        S_a_b.apply_points(trajectory.positions_xyz),
        S_a_b.apply_rotations(rotations_of(trajectory)),
    )


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return quat_xyzw_to_matrix(rng.normal(size=4))


def random_similarity(seed: int, *, with_scale: bool) -> SimilarityTransform:
    rng = np.random.default_rng(seed)
    return SimilarityTransform(
        rotation=random_rotation(rng),
        translation_xyz=rng.uniform(-10, 10, size=3),
        scale=float(rng.uniform(0.2, 5.0)) if with_scale else 1.0,
    )


@pytest.fixture(scope="module")
def real_trajectory() -> Trajectory:
    return read_tum(DATA / "test_1" / "reference" / "tagslam_trajectory.tum")


def noisy(trajectory: Trajectory, sigma_m: float, seed: int = 7) -> Trajectory:
    rng = np.random.default_rng(seed)
    return dataclasses.replace(
        trajectory,
        positions_xyz=trajectory.positions_xyz
        + rng.normal(scale=sigma_m, size=(len(trajectory), 3)),
    )


# --- a hand-computed case --------------------------------------------------------------------
#
# Reference: 4 poses at 0, 1, 2, 3 s on the x axis at x = 0, 1, 2, 3 m, identity orientation.
# Estimate: stamped 3 ms later, each position offset by
#   o0 = (0.1, 0, 0), o1 = (0, 0.2, 0), o2 = (0, 0, 0.2), o3 = (0.4, 0, 0).
# ATE (no alignment) = |o_i| = 0.1, 0.2, 0.2, 0.4:
#   rmse   = sqrt((0.01 + 0.04 + 0.04 + 0.16) / 4) = sqrt(0.0625) = 0.25
#   mean   = 0.9 / 4 = 0.225;  median = (0.2 + 0.2) / 2 = 0.2;  min 0.1;  max 0.4
#   std    = sqrt(0.0625 - 0.225^2) = sqrt(0.011875)
# RPE with identity rotations is |o_j - o_i|:
#   delta 1 frame: |o1-o0| = sqrt(0.01+0.04) = sqrt(0.05), |o2-o1| = sqrt(0.08),
#                  |o3-o2| = sqrt(0.16+0.04) = sqrt(0.2)
#   delta 2 frames (and 2 m of reference path): |o2-o0| = sqrt(0.05), |o3-o1| = sqrt(0.2)
HAND_REF = make_trajectory([0, S, 2 * S, 3 * S], [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
HAND_OFFSETS = np.array([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.2], [0.4, 0, 0]])
HAND_EST = make_trajectory(
    [3_000_000, S + 3_000_000, 2 * S + 3_000_000, 3 * S + 3_000_000],
    HAND_REF.positions_xyz + HAND_OFFSETS,
)


def test_hand_computed_ate() -> None:
    result = evaluate_trajectories(HAND_EST, HAND_REF)
    np.testing.assert_allclose(result.ate_errors_m, [0.1, 0.2, 0.2, 0.4], atol=1e-15)
    ate = result.ate_m
    assert ate.count == 4
    assert ate.rmse == pytest.approx(0.25, abs=1e-15)
    assert ate.mean == pytest.approx(0.225, abs=1e-15)
    assert ate.median == pytest.approx(0.2, abs=1e-15)
    assert ate.std == pytest.approx(math.sqrt(0.011875), abs=1e-15)
    assert (ate.min, ate.max) == pytest.approx((0.1, 0.4), abs=1e-15)
    np.testing.assert_array_equal(result.association.stamp_diffs_ns, [3_000_000] * 4)
    assert result.heading_deg.max == 0.0


def test_hand_computed_rpe_frames_and_metres() -> None:
    one = evaluate_trajectories(HAND_EST, HAND_REF, rpe_delta=1).rpe
    assert one is not None
    np.testing.assert_array_equal(one.pairs, [[0, 1], [1, 2], [2, 3]])
    np.testing.assert_allclose(one.errors_m, np.sqrt([0.05, 0.08, 0.2]), atol=1e-15)
    for rpe in (
        evaluate_trajectories(HAND_EST, HAND_REF, rpe_delta=2).rpe,
        evaluate_trajectories(HAND_EST, HAND_REF, rpe_delta=2.0, rpe_unit="m").rpe,
    ):
        assert rpe is not None
        np.testing.assert_array_equal(rpe.pairs, [[0, 2], [1, 3]])
        np.testing.assert_allclose(rpe.errors_m, np.sqrt([0.05, 0.2]), atol=1e-15)


def test_hand_computed_heading_is_wrapped() -> None:
    # Estimate yaws 10, -20, 190 (= -170) and 0 degrees against a reference at yaw 0.
    yaws = [10.0, -20.0, 190.0, 0.0]
    est = make_trajectory(
        HAND_REF.stamps_ns.tolist(), HAND_REF.positions_xyz, [rot_z(math.radians(y)) for y in yaws]
    )
    result = evaluate_trajectories(est, HAND_REF)
    np.testing.assert_allclose(result.heading_errors_deg, [10, -20, -170, 0], atol=1e-9)
    assert result.heading_deg.max == pytest.approx(170)
    assert result.heading_deg.mean == pytest.approx(50)
    assert result.ate_m.max == 0.0


def test_hand_computed_rotation_error_and_rotational_rpe() -> None:
    # Reference: identity orientations. Estimate: yaw 0, 10, 30 degrees, then yaw 30 with a
    # roll of 40 degrees. With Q = I, rotation(E) of a pair is R_i^T R_j:
    #   delta 1: Rz(10) -> 10;  Rz(10)^T Rz(30) = Rz(20) -> 20;  Rz(30)^T Rz(30) Rx(40) -> 40
    #   delta 2: Rz(30) -> 30;  Rz(10)^T Rz(30) Rx(40) = Rz(20) Rx(40), whose angle has
    #   cos = (trace - 1) / 2 = (cos 20 + cos 20 cos 40 + cos 40 - 1) / 2
    # The rotation error (APE angle) of each pose is its own angle: 0, 10, 30 and that of
    # Rz(30) Rx(40); the heading error is the yaw only: 0, 10, 30, 30.
    c20, c30, c40 = (math.cos(math.radians(a)) for a in (20, 30, 40))
    rz30_rx40 = math.degrees(math.acos((c30 + c30 * c40 + c40 - 1) / 2))
    rz20_rx40 = math.degrees(math.acos((c20 + c20 * c40 + c40 - 1) / 2))
    rotations = [
        rot_z(0.0),
        rot_z(math.radians(10)),
        rot_z(math.radians(30)),
        rot_z(math.radians(30)) @ rot_x(math.radians(40)),
    ]
    est = make_trajectory(HAND_REF.stamps_ns.tolist(), HAND_REF.positions_xyz, rotations)
    result = evaluate_trajectories(est, HAND_REF, rpe_delta=1)
    np.testing.assert_allclose(result.rotation_errors_deg, [0, 10, 30, rz30_rx40], atol=1e-9)
    np.testing.assert_allclose(result.heading_errors_deg, [0, 10, 30, 30], atol=1e-9)
    assert result.rpe is not None
    np.testing.assert_allclose(result.rpe.rotation_errors_deg, [10, 20, 40], atol=1e-9)
    assert result.rpe.stats_deg.rmse == pytest.approx(math.sqrt((100 + 400 + 1600) / 3))
    two = evaluate_trajectories(est, HAND_REF, rpe_delta=2).rpe
    assert two is not None
    np.testing.assert_allclose(two.rotation_errors_deg, [30, rz20_rx40], atol=1e-9)
    table = format_evaluation(
        EvaluationResult(estimate_path=Path("e"), reference_path=Path("r"), trajectory=result)
    )
    mean = (0 + 10 + 30 + rz30_rx40) / 4
    assert re.search(rf"^rotation \(deg\) +4 +[0-9.]+ +{mean:.3f} ", table, re.MULTILINE)
    assert re.search(r"^RPE 1 frames \(deg\) +3 +26\.458 ", table, re.MULTILINE)  # rmse


def test_rotational_rpe_of_a_relative_motion_with_a_moving_reference() -> None:
    # Reference turning 90 degrees per pose; the estimate's relative rotation from pose 0 to
    # pose 1 is off by a roll of 5 degrees, in pose 0's frame: E = (Q0^-1 Q1)^-1 (P0^-1 P1)
    # = Rz(90)^T Rz(90) Rx(5) = Rx(5), 5 degrees; the global pose error of pose 1 differs.
    q = [rot_z(0.0), rot_z(math.pi / 2)]
    p = [rot_z(0.3), rot_z(0.3) @ rot_z(math.pi / 2) @ rot_x(math.radians(5))]
    reference = make_trajectory([0, S], [[0, 0, 0], [1, 0, 0]], q)
    estimate = make_trajectory([0, S], [[0, 0, 0], [1, 0, 0]], p)
    rpe = evaluate_trajectories(estimate, reference).rpe
    assert rpe is not None
    np.testing.assert_allclose(rpe.rotation_errors_deg, [5.0], atol=1e-9)


def _evaluate_cli(capsys: pytest.CaptureFixture[str], *flags: str) -> str:
    estimate = DATA / "test_1" / "reference" / "tagslam_trajectory.tum"
    args = ["evaluate", str(estimate), "--reference", str(estimate), "--align", "se3", *flags]
    assert main(args) == 0
    return capsys.readouterr().out


def test_json_is_the_statistics_unless_the_arrays_are_asked_for(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # before: one line per value of every per-pose array (1,073 lines on a short session)
    compact = _evaluate_cli(capsys, "--json")
    document = json.loads(compact)["trajectory"]
    assert len(compact.splitlines()) < 80
    assert "poses" not in document
    assert set(document["rpe"]) == {"delta", "unit", "stats_m", "stats_deg"}
    assert document["rotation_deg"]["max"] < 1e-6
    full = _evaluate_cli(capsys, "--json-arrays")
    arrays = json.loads(full)["trajectory"]
    n = arrays["associated_pose_count"]
    assert n > 100
    assert len(full.splitlines()) < 80 + 20  # an array is one line
    for name in ("stamps_ns", "ate_m", "rotation_error_deg", "heading_error_deg"):
        assert len(arrays["poses"][name]) == n
    assert len(arrays["rpe"]["pairs"]) == len(arrays["rpe"]["rotation_errors_deg"]) == n - 1
    assert {k: v for k, v in arrays.items() if k != "poses"} | {"rpe": None} == document | {
        "rpe": None
    }


def test_distance_pairs_pick_the_nearest_path_length_within_tolerance() -> None:
    # Path lengths 0, 0.5, 0.95, 2.0, 2.1; delta 1 m, tolerance 0.1 m:
    # i=0 -> 0.95 (off by 0.05, kept); i=1 -> 2.0 (off by 0.5); i=2 -> 2.0 (off by 0.05, kept);
    # i=3 -> 2.1 (off by 0.9).
    x = [0.0, 0.5, 0.95, 2.0, 2.1]
    pairs = rpe_pairs([[v, 0, 0] for v in x], delta=1.0, unit="m")
    np.testing.assert_array_equal(pairs, [[0, 2], [2, 3]])


def test_association_is_one_to_one_nearest_neighbour() -> None:
    # Estimate stamps 0 and 4 ms both have the reference stamp 5 ms as nearest; only the
    # nearer one (4 ms) is paired. The reference stamp 100 ms is beyond 10 ms of anything.
    a = associate([0, 4_000_000], [5_000_000, 100_000_000], max_diff_ns=10_000_000)
    np.testing.assert_array_equal(a.indices_estimate, [1])
    np.testing.assert_array_equal(a.indices_reference, [0])
    np.testing.assert_array_equal(a.stamp_diffs_ns, [-1_000_000])


def test_error_stats_match_numpy() -> None:
    stats = ErrorStats.of([3.0, 4.0])
    assert (stats.rmse, stats.mean, stats.median, stats.std) == pytest.approx(
        (math.sqrt(12.5), 3.5, 3.5, 0.5)
    )


# --- Umeyama and invariances -----------------------------------------------------------------


@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 40), with_scale=st.booleans())
def test_umeyama_recovers_a_known_similarity(seed: int, n: int, with_scale: bool) -> None:
    truth = random_similarity(seed, with_scale=with_scale)
    source = np.random.default_rng(seed + 1).normal(scale=3.0, size=(n, 3))
    fitted = umeyama_alignment(source, truth.apply_points(source), with_scale=with_scale)
    np.testing.assert_allclose(fitted.rotation, truth.rotation, atol=1e-9)
    np.testing.assert_allclose(fitted.translation_xyz, truth.translation_xyz, atol=1e-8)
    assert fitted.scale == pytest.approx(truth.scale, rel=1e-10)
    assert np.linalg.det(fitted.rotation) == pytest.approx(1.0)


@FEW
@given(seed=st.integers(0, 2**32 - 1))
def test_aligned_ate_is_invariant_to_moving_the_estimate(
    real_trajectory: Trajectory, seed: int
) -> None:
    est = noisy(real_trajectory, 0.02)
    moved = transformed(est, random_similarity(seed, with_scale=False))
    for align in ("se3", "sim3"):
        before = evaluate_trajectories(est, real_trajectory, align=align)
        after = evaluate_trajectories(moved, real_trajectory, align=align)
        np.testing.assert_allclose(after.ate_errors_m, before.ate_errors_m, atol=1e-9)
        assert after.ate_m.rmse > 0.01


@FEW
@given(seed=st.integers(0, 2**32 - 1))
def test_rpe_ignores_a_global_rigid_motion_that_ate_sees(
    real_trajectory: Trajectory, seed: int
) -> None:
    moved = transformed(real_trajectory, random_similarity(seed, with_scale=False))
    for unit, delta in (("frames", 1), ("frames", 10), ("m", 0.5)):
        result = evaluate_trajectories(moved, real_trajectory, rpe_delta=delta, rpe_unit=unit)
        assert result.rpe is not None
        assert result.rpe.stats_m.max < 1e-9
        assert result.ate_m.rmse > 1e-3
    origin = evaluate_trajectories(moved, real_trajectory, align_origin=True)
    assert origin.alignment == "origin"
    assert origin.ate_m.max < 1e-8


def test_sim3_recovers_the_scale_of_a_scaled_estimate(real_trajectory: Trajectory) -> None:
    S_est_ref = SimilarityTransform(
        rotation=rot_z(0.3), translation_xyz=np.array([1.0, -2.0, 0.5]), scale=1.1
    )
    est = transformed(real_trajectory, S_est_ref)
    result = evaluate_trajectories(est, real_trajectory, align="sim3")
    assert result.S_ref_est.scale == pytest.approx(1 / 1.1, rel=1e-9)
    assert result.ate_m.max < 1e-9
    assert result.heading_deg.max < 1e-6
    assert evaluate_trajectories(est, real_trajectory, align="se3").ate_m.rmse > 0.01


# --- the real TagSLAM references -------------------------------------------------------------


@pytest.mark.parametrize("folder", REFERENCES, ids=lambda p: p.parent.name)
def test_real_trajectory_against_itself_is_zero(folder: Path) -> None:
    path = folder / "tagslam_trajectory.tum"
    for align in ("none", "se3", "sim3"):
        result = evaluate_files(
            path, path, align=align, max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
        )
        traj = result.trajectory
        assert traj is not None
        assert len(traj.association) == traj.reference_pose_count
        assert traj.ate_m.max < 1e-9
        assert traj.rpe is not None
        assert traj.rpe.stats_m.max < 1e-9
        assert traj.heading_deg.max < 1e-6


@pytest.mark.parametrize("folder", REFERENCES, ids=lambda p: p.parent.name)
def test_real_trajectory_against_a_shifted_copy(folder: Path, tmp_path: Path) -> None:
    # Every position moved by (0.03, -0.04, 0): the ATE is 0.05 m at every pose, the RPE and
    # the heading error are 0, and an se3 alignment removes the shift.
    reference = folder / "tagslam_trajectory.tum"
    traj = read_tum(reference)
    shifted = tmp_path / "shifted.tum"
    write_tum(
        shifted,
        dataclasses.replace(traj, positions_xyz=traj.positions_xyz + np.array([0.03, -0.04, 0.0])),
    )
    result = evaluate_files(
        shifted, reference, align="none", max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
    ).trajectory
    assert result is not None
    ate = result.ate_m
    assert (ate.rmse, ate.mean, ate.median, ate.min, ate.max) == pytest.approx((0.05,) * 5)
    assert ate.std < 1e-9
    assert result.rpe is not None
    assert result.rpe.stats_m.max < 1e-9
    assert result.heading_deg.max == 0.0
    aligned = evaluate_files(
        shifted, reference, align="se3", max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
    ).trajectory
    assert aligned is not None
    assert aligned.ate_m.max < 1e-9
    np.testing.assert_allclose(aligned.S_ref_est.translation_xyz, [-0.03, 0.04, 0.0], atol=1e-9)


@pytest.mark.parametrize("folder", REFERENCES, ids=lambda p: p.parent.name)
def test_real_maps_against_the_survey(folder: Path) -> None:
    estimate, reference = folder / "tagslam_landmarks.json", folder / "survey_landmarks.json"
    result = evaluate_files(
        estimate, reference, align="none", max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
    )
    maps = result.landmarks
    assert maps is not None
    est_ids = {lm.landmark_id for lm in load_map(estimate).landmarks}
    ref_ids = {lm.landmark_id for lm in load_map(reference).landmarks}
    assert {e.landmark_id for e in maps.landmarks} == est_ids & ref_ids
    assert set(maps.only_in_estimate) == est_ids - ref_ids
    assert set(maps.only_in_reference) == ref_ids - est_ids
    for error in maps.landmarks:
        values = (error.position_error_m, error.orientation_error_deg, error.size_error_m)
        assert all(v is not None and math.isfinite(v) for v in values)
    # The surveyed tags are the ones TagSLAM held fixed, so they agree (to the file's digits).
    assert maps.position_m is not None
    assert maps.position_m.max < 1e-6
    assert maps.orientation_deg is not None
    assert maps.orientation_deg.max < 1e-4
    json.dumps(result.to_json(), allow_nan=False)
    assert "only in estimate:" in format_evaluation(result)


def test_map_errors_of_known_perturbations(tmp_path: Path) -> None:
    # Landmark 1 moved by (0.02, 0, -0.01) m, landmark 3 turned by 5 degrees about its own z,
    # landmark 4 printed 1 cm larger; the others are untouched.
    reference = load_map(DATA / "test_16" / "reference" / "tagslam_landmarks.json")
    changed = []
    for original in reference.landmarks:
        lm = original
        if lm.landmark_id == "1":
            assert lm.position_m is not None
            lm = dataclasses.replace(lm, position_m=lm.position_m + np.array([0.02, 0.0, -0.01]))
        elif lm.landmark_id == "3":
            assert lm.orientation_xyzw is not None
            R = quat_xyzw_to_matrix(lm.orientation_xyzw) @ rot_z(math.radians(5.0))
            lm = dataclasses.replace(lm, orientation_xyzw=matrix_to_quat_xyzw(R))
        elif lm.landmark_id == "4":
            lm = dataclasses.replace(lm, size_m=0.17)
        changed.append(lm)
    path = tmp_path / "estimate.json"
    write_map(path, dataclasses.replace(reference, landmarks=tuple(changed)))
    result = compare_maps(load_map(path), reference)
    by_id = {e.landmark_id: e for e in result.landmarks}
    assert by_id["1"].position_error_m == pytest.approx(math.sqrt(0.0005), abs=1e-12)
    np.testing.assert_allclose(by_id["1"].position_offset_xyz, [0.02, 0, -0.01], atol=1e-12)
    assert by_id["3"].orientation_error_deg == pytest.approx(5.0, abs=1e-6)
    assert by_id["4"].size_error_m == pytest.approx(0.01, abs=1e-12)
    assert by_id["0"].position_error_m == 0.0
    assert by_id["0"].orientation_error_deg == pytest.approx(0.0, abs=1e-6)
    assert result.size_m is not None
    assert result.size_m.max == pytest.approx(0.01)
    assert result.only_in_estimate == result.only_in_reference == ()


@FEW
@given(seed=st.integers(0, 2**32 - 1))
def test_se3_map_alignment_removes_a_rigid_motion(seed: int) -> None:
    reference = load_map(DATA / "test_1" / "reference" / "tagslam_landmarks.json")
    S_est_ref = random_similarity(seed, with_scale=False)
    moved = []
    for lm in reference.landmarks:
        assert lm.position_m is not None
        assert lm.orientation_xyzw is not None
        R = S_est_ref.rotation @ quat_xyzw_to_matrix(lm.orientation_xyzw)
        moved.append(
            dataclasses.replace(
                lm,
                position_m=S_est_ref.apply_points(lm.position_m)[0],
                orientation_xyzw=matrix_to_quat_xyzw(R),
            )
        )
    estimate = dataclasses.replace(reference, landmarks=tuple(moved))
    aligned = compare_maps(estimate, reference, align="se3")
    assert aligned.position_m is not None
    assert aligned.position_m.max < 1e-9
    assert aligned.orientation_deg is not None
    assert aligned.orientation_deg.max < 1e-5
    np.testing.assert_allclose(aligned.S_ref_est.rotation, S_est_ref.rotation.T, atol=1e-9)


def test_json_and_table_of_a_trajectory() -> None:
    path = DATA / "test_22" / "reference" / "tagslam_trajectory.tum"
    result = evaluate_files(path, path, align="se3", max_diff_s=0.01, rpe_delta=0.5, rpe_unit="m")
    document = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert document["kind"] == "trajectory"
    assert document["trajectory"]["ate_m"]["rmse"] < 1e-9
    assert document["trajectory"]["rpe"]["unit"] == "m"
    table = format_evaluation(result)
    assert "ATE (m)" in table
    assert "RPE 0.5 m (m)" in table


def drifting_estimate(reference: Trajectory) -> Trajectory:
    """The reference with deterministic wobble and drift, then moved by a similarity."""
    i = np.arange(len(reference), dtype=np.float64)[:, None]
    wobble_m = 0.02 * np.sin(i * np.array([1.3, 2.1, 0.7]))
    drift_m = np.linspace(0.0, 0.1, len(reference))[:, None] * np.array([1.0, 0.5, 0.0])
    S_est_ref = SimilarityTransform(
        rotation=rot_z(0.4) @ rot_x(0.2), translation_xyz=np.array([1.0, 2.0, -0.5]), scale=1.07
    )
    turn = [rot_z(0.03 * math.sin(1.7 * k)) @ rot_x(0.02 * math.cos(0.9 * k)) for k in i[:, 0]]
    moved = transformed(
        dataclasses.replace(reference, positions_xyz=reference.positions_xyz + wobble_m + drift_m),
        S_est_ref,
    )
    rotations = np.einsum("nij,njk->nik", rotations_of(moved), np.array(turn))
    return make_trajectory(
        (reference.stamps_ns + 2_000_000).tolist(), moved.positions_xyz, rotations
    )


# evo 1.38.1 on the same files (evo_ape tum ref est [-a | -as], translation part; evo_rpe with
# --all_pairs --pairs_from_reference), computed outside the test suite.
EVO_RMSE = {
    # (align, rpe_unit, rpe_delta): (APE rmse, RPE rmse)
    ("none", "frames", 1): (2.932752557210, 0.034103297540),
    ("none", "frames", 5): (2.932752557210, 0.046909805818),
    ("none", "m", 0.5): (2.932752557210, 0.048171383833),
    ("se3", "frames", 1): (0.074544473216, 0.034103297540),
    ("se3", "frames", 5): (0.074544473216, 0.046909805818),
    ("se3", "m", 0.5): (0.074544473216, 0.048171383833),
    ("sim3", "frames", 1): (0.039435173874, 0.031193810754),
    ("sim3", "frames", 5): (0.039435173874, 0.037724863121),
    ("sim3", "m", 0.5): (0.039435173874, 0.035929367273),
}


@pytest.mark.parametrize(("align", "unit", "delta"), sorted(EVO_RMSE))
def test_matches_evo_on_a_drifting_real_trajectory(
    real_trajectory: Trajectory, tmp_path: Path, align: str, unit: str, delta: float
) -> None:
    path = tmp_path / "estimate.tum"
    write_tum(path, drifting_estimate(real_trajectory))
    reference = DATA / "test_1" / "reference" / "tagslam_trajectory.tum"
    result = evaluate_files(
        path, reference, align=align, max_diff_s=0.01, rpe_delta=delta, rpe_unit=unit
    ).trajectory
    assert result is not None
    assert result.rpe is not None
    ate_rmse, rpe_rmse = EVO_RMSE[align, unit, delta]
    assert result.ate_m.rmse == pytest.approx(ate_rmse, abs=1e-9)
    assert result.rpe.stats_m.rmse == pytest.approx(rpe_rmse, abs=1e-9)


# --- errors and reported weak data -----------------------------------------------------------


def test_no_association_names_both_spans() -> None:
    with pytest.raises(
        RecordingError,
        match=r"^estimate spans \[0\.003, 3\.003\] s, reference \[0\.000, 3\.000\] s;"
        r" no pose pairs within 0\.001 s$",
    ):
        evaluate_trajectories(HAND_EST, HAND_REF, max_diff_ns=1_000_000)


def test_alignment_needs_three_poses_off_one_line() -> None:
    two_ref = make_trajectory([0, S], [[0, 0, 0], [1, 0, 0]])
    two_est = make_trajectory([0, S], [[0, 0, 0], [1, 1, 0]])
    with pytest.raises(
        RecordingError,
        match=r"sim3 alignment of the estimate to the reference is not possible: Umeyama"
        r" alignment needs at least 3 point pairs, found 2",
    ):
        evaluate_trajectories(two_est, two_ref, align="sim3")
    with pytest.raises(RecordingError, match=r"se3 alignment .* not all on one line"):
        evaluate_trajectories(HAND_REF, HAND_REF, align="se3")


def test_invalid_options_are_refused() -> None:
    with pytest.raises(QrgraphError, match=r"delta must be a whole number of frames, found 1\.5"):
        evaluate_trajectories(HAND_EST, HAND_REF, rpe_delta=1.5)
    with pytest.raises(QrgraphError, match=r"RPE delta must be a positive number, found 0"):
        evaluate_trajectories(HAND_EST, HAND_REF, rpe_delta=0, rpe_unit="m")
    with pytest.raises(QrgraphError, match=r"align_origin replaces the se3 alignment"):
        evaluate_trajectories(HAND_EST, HAND_REF, align="se3", align_origin=True)
    empty = make_trajectory([], np.zeros((0, 3)))
    with pytest.raises(RecordingError, match=r"^estimate trajectory has no poses$"):
        evaluate_trajectories(empty, HAND_REF)


def test_rpe_without_pairs_is_reported_not_raised() -> None:
    result = evaluate_trajectories(HAND_EST, HAND_REF, rpe_delta=5)
    assert result.rpe is None
    assert result.notes == ("RPE over 5 frames needs more than 5 associated poses, found 4",)
    result = evaluate_trajectories(HAND_EST, HAND_REF, rpe_delta=10, rpe_unit="m")
    assert result.rpe is None
    assert "along the reference path of 3.000 m" in result.notes[0]
    assert "note: RPE over 10 m" in format_evaluation(
        dataclasses.replace(
            evaluate_files(
                DATA / "test_1" / "reference" / "tagslam_trajectory.tum",
                DATA / "test_1" / "reference" / "tagslam_trajectory.tum",
                align="none",
                max_diff_s=0.01,
                rpe_delta=1,
                rpe_unit="frames",
            ),
            trajectory=result,
        )
    )


def test_file_kinds_must_match(tmp_path: Path) -> None:
    folder = DATA / "test_1" / "reference"
    trajectory, landmarks = folder / "tagslam_trajectory.tum", folder / "tagslam_landmarks.json"
    with pytest.raises(
        QrgraphError,
        match=rf"^estimate {trajectory} is a trajectory \(TUM\) but reference {landmarks} is a"
        r" landmark map;",
    ):
        evaluate_files(
            trajectory, landmarks, align="none", max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
        )
    csv = tmp_path / "poses.csv"
    with pytest.raises(QrgraphError, match=r"cannot tell what .*poses\.csv holds from its suffix"):
        evaluate_files(
            csv, trajectory, align="none", max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
        )
    with pytest.raises(FileNotFoundError):
        evaluate_files(
            tmp_path / "missing.tum",
            trajectory,
            align="none",
            max_diff_s=0.01,
            rpe_delta=1,
            rpe_unit="frames",
        )
    with pytest.raises(QrgraphError, match=r"--max-diff-s must be a finite number >= 0"):
        evaluate_files(
            trajectory, trajectory, align="none", max_diff_s=-1, rpe_delta=1, rpe_unit="frames"
        )


def test_map_errors_are_pinned() -> None:
    folder = DATA / "test_1" / "reference"
    estimate, survey = folder / "tagslam_landmarks.json", folder / "survey_landmarks.json"
    with pytest.raises(
        MapError,
        match=r"^se3 alignment of the maps is not possible: Umeyama alignment needs at least 3"
        r" point pairs, found 1; landmarks with a position in both maps: \['0'\]$",
    ):
        evaluate_files(
            estimate, survey, align="se3", max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
        )
    with pytest.raises(QrgraphError, match=r"^--align sim3 applies to trajectories"):
        evaluate_files(
            estimate, survey, align="sim3", max_diff_s=0.01, rpe_delta=1, rpe_unit="frames"
        )
    other = LandmarkMap(
        landmarks=tuple(
            dataclasses.replace(lm, landmark_id=f"x{lm.landmark_id}")
            for lm in load_map(estimate).landmarks
        )
    )
    with pytest.raises(
        MapError,
        match=r"^the maps share no landmark id; estimate ids \['x0', 'x1', 'x2', 'x3'\],"
        r" reference ids \['0', '1', '2', '3'\]$",
    ):
        compare_maps(other, load_map(estimate))


@pytest.mark.slow
def test_plots_of_a_trajectory_and_a_map_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = REFERENCES[0]
    reference = folder / "tagslam_trajectory.tum"
    traj = read_tum(reference)
    shifted = tmp_path / "shifted.tum"
    write_tum(shifted, dataclasses.replace(traj, positions_xyz=traj.positions_xyz + 0.05))
    picture = tmp_path / "trajectory.png"
    assert (
        main(["evaluate", str(shifted), "--reference", str(reference), "--plot", str(picture)]) == 0
    )
    assert f"wrote {picture}" in capsys.readouterr().out
    image = cv2.imread(str(picture))
    assert image is not None
    assert image.shape[1] > 1.8 * image.shape[0]  # two panels side by side
    maps = tmp_path / "map.png"
    estimate, survey = folder / "tagslam_landmarks.json", folder / "survey_landmarks.json"
    assert main(["evaluate", str(estimate), "--reference", str(survey), "--plot", str(maps)]) == 0
    assert cv2.imread(str(maps)) is not None
    assert (
        main(
            [
                "evaluate",
                str(shifted),
                "--reference",
                str(reference),
                "--plot",
                str(tmp_path / "x.jpg"),
            ]
        )
        == 1
    )
    assert "expected a .png file name" in capsys.readouterr().err
    assert not (tmp_path / "x.jpg").exists()


def test_an_estimate_covering_under_half_of_the_reference_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # An estimate of the first 40 % of test_1's reference: its ATE would describe that part as
    # if it were the whole run; before 2026-12-22 it was printed without a word.
    reference = DATA / "test_1" / "reference" / "tagslam_trajectory.tum"
    traj = read_tum(reference)
    n = len(traj)
    keep = int(0.4 * n)
    part = tmp_path / "part.tum"
    write_tum(
        part,
        dataclasses.replace(
            traj,
            stamps_ns=traj.stamps_ns[:keep],
            positions_xyz=traj.positions_xyz[:keep],
            orientations_quat_xyzw=traj.orientations_quat_xyzw[:keep],
        ),
    )
    with pytest.raises(RecordingError, match=rf"only {keep} of the {n} stamps of the reference"):
        evaluate_files(part, reference)
    assert main(["evaluate", str(part), "--reference", str(reference)]) == 1
    err = capsys.readouterr().err
    assert f"only {keep} of the {n} stamps" in err
    assert "--allow-partial" in err
    partial = evaluate_files(part, reference, allow_partial=True).trajectory
    assert partial is not None
    assert len(partial.association) == keep
    assert any("--allow-partial" in note for note in partial.notes)
    args = ["evaluate", str(part), "--reference", str(reference), "--allow-partial"]
    assert main(args) == 0
    assert f"note: only {keep} of the {n} stamps" in capsys.readouterr().out
    # half of the reference is enough
    half = int(np.ceil(0.5 * n))
    write_tum(
        part,
        dataclasses.replace(
            traj,
            stamps_ns=traj.stamps_ns[:half],
            positions_xyz=traj.positions_xyz[:half],
            orientations_quat_xyzw=traj.orientations_quat_xyzw[:half],
        ),
    )
    assert evaluate_files(part, reference).trajectory is not None
