"""Accuracy of ``qrgraph refine`` and of the founding paper's baseline on rendered sessions.

    .venv/bin/python scripts/accuracy.py [--scenarios demo corridor ...] [--seeds 1 2 3]
                                         [--work DIR]
    .venv/bin/python scripts/accuracy.py --audit [--seeds 1 2 3 4 5]
    .venv/bin/python scripts/accuracy.py --tagslam

Each scenario and seed is rendered once into ``DIR/SCENARIO-SEED`` (kept, so a second run
only re-solves), then both methods run on it with their own detections from the images,
and both trajectories are scored against the simulator's ``truth/trajectory.tum`` with no
alignment (stamps within 10 ms):

- ``refine all``: every frame refine placed (it places every camera frame the odometry
  covers, also where no code is in view);
- ``refine seen``: refine's frames that see a code;
- ``common``: the frames both methods placed, scored for each (the fair comparison: the
  baseline only places frames that see a code whose payload gives position and heading).

Landmarks: the largest position error of the landmarks whose payload gives no position,
and the largest relative error of the sizes estimated (payloads without a size). ``solve_s``
is the estimator's time: every solve pass (``Estimate.timings_s``), no reading or detection.
Prints a Markdown table.

``--audit`` instead renders the demo scenario with label ``1`` printed 20 cm off along its
wall, runs ``qrgraph audit`` on it, and compares what it reports with the truth: the labels
flagged ``moved``, and the online (``/amcl_pose``) position RMSE against the true one.

``--tagslam [TEST ...]`` refines the real TagSLAM tests (all of ``../shared/data/tagslam``,
else those in ``tests/data/tagslam``) with their map and default flags, and compares with
TagSLAM's own solution over the frames both place (stamps within 1 ms, no alignment):
position distance over all frames and over those that see a tag, landmark distance, and the
corner reprojection of both solutions through the same detections and mounts (TagSLAM's
with its solved extrinsics where that explains the corners better).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np


def _rmse(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(errors**2))) if errors.size else math.nan


def _errors(estimate: object, truth: object) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and position errors (m) of the estimate's poses associated with the truth."""
    from qrgraph.evaluation.evaluate import evaluate_trajectories  # noqa: PLC0415

    result = evaluate_trajectories(estimate, truth)  # type: ignore[arg-type]
    return np.asarray(result.association.stamps_ns), np.asarray(result.ate_errors_m)


def _case(session: Path, work: Path) -> dict[str, object]:
    from qrgraph.api.baseline import baseline  # noqa: PLC0415
    from qrgraph.api.records import OutputOptions  # noqa: PLC0415
    from qrgraph.api.refine import refine  # noqa: PLC0415
    from qrgraph.api.session import SessionInputs  # noqa: PLC0415
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415
    from qrgraph.io.tum import read_tum  # noqa: PLC0415

    inputs = SessionInputs(recording_path=session / "session.mcap")
    result = refine(inputs, cache_dir=work / "refine" / CACHE_DIR_NAME)
    result.write(work / "refine", OutputOptions(force=True, mcap=False))
    baseline(inputs).write(work / "baseline", force=True)
    truth = read_tum(session / "truth" / "trajectory.tum")
    r_t, r_e = _errors(read_tum(work / "refine" / "trajectory.tum"), truth)
    b_t, b_e = _errors(read_tum(work / "baseline" / "trajectory.tum"), truth)
    problem = result.problem
    seen_t = problem.frame_stamps_ns[np.unique(problem.det_frame)]
    common = np.intersect1d(r_t, b_t)
    refine_common = _rmse(r_e[np.isin(r_t, common)])
    baseline_common = _rmse(b_e[np.isin(b_t, common)])
    true_lms = {
        lm["id"]: lm
        for lm in json.loads((session / "truth" / "landmarks.json").read_text())["landmarks"]
    }
    stated = result.estimate.stated_problem or problem
    position_err, size_err = [], []
    for j, lid in enumerate(result.solution.landmark_ids):
        prior = stated.priors.get(lid)
        truth_lm = true_lms[lid]
        if prior is None or not prior.has_position:
            off = result.solution.T_map_landmark[j][:3, 3] - np.array(truth_lm["position_m"])
            position_err.append(float(np.linalg.norm(off)))
        if result.solution.size_estimated[j]:
            size_err.append(abs(result.solution.size_m[j] / truth_lm["size_m"] - 1.0))
    return {
        "frames": len(truth),
        "refine_poses": len(r_t),
        "baseline_poses": len(b_t),
        "common": len(common),
        "refine_all_mm": 1e3 * _rmse(r_e),
        "refine_seen_mm": 1e3 * _rmse(r_e[np.isin(r_t, seen_t)]),
        "refine_common_mm": 1e3 * refine_common,
        "baseline_common_mm": 1e3 * baseline_common,
        "ratio": baseline_common / refine_common,
        "free_landmarks": len(position_err),
        "landmark_max_mm": 1e3 * max(position_err, default=math.nan),
        "sizes": len(size_err),
        "size_max_pct": 100 * max(size_err, default=math.nan),
        "solve_s": sum(result.estimate.timings_s.values()),
    }


def _audit_case(session: Path, out: Path) -> dict[str, object]:
    from qrgraph.api.audit import audit  # noqa: PLC0415
    from qrgraph.api.records import OutputOptions  # noqa: PLC0415
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.ros import read_pose_stream  # noqa: PLC0415
    from qrgraph.io.tum import read_tum  # noqa: PLC0415

    result = audit(session / "session.mcap", cache_dir=out / CACHE_DIR_NAME)
    result.write(out, OutputOptions(force=True, mcap=False))
    document = result.document
    (online,) = document["online"]
    amcl = read_pose_stream(open_recording(session / "session.mcap"), online["topic"])
    _, true_errors = _errors(amcl, read_tum(session / "truth" / "trajectory.tum"))
    true_rmse = _rmse(true_errors)
    moved = sorted(lm["id"] for lm in document["landmarks"] if "moved" in lm["flags"])
    return {
        "moved_flagged": " ".join(moved) or "-",
        "online_true_mm": 1e3 * true_rmse,
        "online_reported_mm": 1e3 * online["position_rmse_m"],
        "online_error_pct": 100 * abs(online["position_rmse_m"] / true_rmse - 1),
    }


def _audit_table(seeds: list[int], work: Path) -> None:
    from qrgraph.sim.scenarios import get_scenario  # noqa: PLC0415
    from qrgraph.sim.session import simulate  # noqa: PLC0415

    columns = ["moved_flagged", "online_true_mm", "online_reported_mm", "online_error_pct"]
    print("| session (label 1 moved 0.2 m) | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for seed in seeds:
        session = work / f"demo-moved-{seed}"
        if not (session / "truth" / "trajectory.tum").is_file():
            scenario = get_scenario("demo", moved_labels={"1": (0.0, 0.2, 0.0)})
            simulate(scenario, session, seed=seed, force=True)
        row = _audit_case(session, work / f"demo-moved-{seed}-out")
        cells = [f"{row[c]:.1f}" if isinstance(row[c], float) else str(row[c]) for c in columns]
        print(f"| demo seed {seed} | " + " | ".join(cells) + " |", flush=True)


SHARED_TAGSLAM = Path(__file__).parents[2] / "shared" / "data" / "tagslam"
"""Every TagSLAM test the team shares; ``tests/data/tagslam`` holds a few of them."""
TESTS_TAGSLAM = Path(__file__).parents[1] / "tests" / "data" / "tagslam"
MATCH_NS = 1_000_000
"""A qrgraph frame and a TagSLAM pose are the same frame within 1 ms."""


def _pose_of(doc: dict[str, object]) -> np.ndarray:
    from qrgraph.geometry import make_T, quat_xyzw_to_matrix  # noqa: PLC0415

    quat = np.asarray(doc["orientation_xyzw"], dtype=np.float64)
    return make_T(quat_xyzw_to_matrix(quat), np.asarray(doc["position_m"], dtype=np.float64))


def _reprojection_px(
    problem: object,
    dets: np.ndarray,
    T_map_base: np.ndarray,
    landmarks: dict[str, tuple[np.ndarray, float]],
    T_base_cam: dict[str, np.ndarray],
    *,
    calibrations: dict[str, object] | None = None,
) -> np.ndarray:
    """Corner reprojection errors (px) of detections ``dets`` of ``problem`` at a solution.

    ``calibrations`` by camera (default: the recorded ones).
    """
    from qrgraph.evaluation.health import corner_residuals  # noqa: PLC0415

    chosen = [d for d in dets if problem.detections[d].landmark_id in landmarks]  # type: ignore[attr-defined]
    if not chosen:
        return np.zeros(0)
    det = [problem.detections[d] for d in chosen]  # type: ignore[attr-defined]
    frames = problem.det_frame[chosen]  # type: ignore[attr-defined]
    residuals = corner_residuals(
        [(d.landmark_id, d.camera, d.corners_px) for d in det],
        np.stack([T_map_base[f] @ T_base_cam[d.camera] for f, d in zip(frames, det, strict=True)]),
        {lid: T for lid, (T, _) in landmarks.items()},
        {lid: size for lid, (_, size) in landmarks.items()},
        calibrations or {name: cam.calibration for name, cam in problem.cameras.items()},  # type: ignore[attr-defined]
    )
    return np.asarray(residuals.magnitude_px).ravel()


def _tagslam_row(test_dir: Path) -> dict[str, object]:
    """Refine one TagSLAM test with its map and default flags; score it against TagSLAM."""
    import time  # noqa: PLC0415

    from qrgraph.api.refine import refine  # noqa: PLC0415
    from qrgraph.io.tum import read_tum  # noqa: PLC0415

    started = time.perf_counter()
    result = refine(test_dir / "session.mcap", map=test_dir / "map.json")
    elapsed = time.perf_counter() - started
    problem, solution = result.problem, result.solution
    reference = read_tum(test_dir / "reference" / "tagslam_trajectory.tum")
    stamps = problem.frame_stamps_ns
    k = np.clip(np.searchsorted(reference.stamps_ns, stamps), 1, max(len(reference) - 1, 1))
    nearer = np.abs(reference.stamps_ns[k - 1] - stamps) < np.abs(reference.stamps_ns[k] - stamps)
    k = np.where(nearer, k - 1, k)
    matched = np.abs(reference.stamps_ns[k] - stamps) < MATCH_NS
    T_ref = np.tile(np.eye(4), (len(stamps), 1, 1))
    T_ref[matched] = reference.poses_at(reference.stamps_ns[k[matched]])
    seen = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    error_m = np.linalg.norm(solution.T_map_base[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    ours = {
        lid: (solution.T_map_landmark[j], float(solution.size_m[j]))
        for j, lid in enumerate(solution.landmark_ids)
    }
    theirs_doc = json.loads((test_dir / "reference" / "tagslam_landmarks.json").read_text())
    theirs = {str(lm["id"]): (_pose_of(lm), float(lm["size_m"])) for lm in theirs_doc["landmarks"]}
    shared = sorted(set(ours) & set(theirs))
    landmark_m = np.array([np.linalg.norm(ours[i][0][:3, 3] - theirs[i][0][:3, 3]) for i in shared])
    mounts = {name: cam.T_base_cam for name, cam in problem.cameras.items()}
    estimated = {c.camera: c for c in solution.cameras}  # what the solve estimated, if any
    dets = np.flatnonzero((seen & matched)[problem.det_frame])
    ours_px = _reprojection_px(
        problem,
        dets,
        solution.T_map_base,
        ours,
        {n: estimated[n].T_base_cam_estimated if n in estimated else T for n, T in mounts.items()},
        calibrations={
            n: estimated[n].estimated if n in estimated else cam.calibration
            for n, cam in problem.cameras.items()
        },
    )
    theirs_px = _reprojection_px(problem, dets, T_ref, theirs, mounts)
    solved_path = test_dir / "reference" / "tagslam_extrinsics.json"
    if solved_path.exists():  # TagSLAM solved the mounts too: its best explanation uses them
        solved = {c["camera"]: _pose_of(c) for c in json.loads(solved_path.read_text())["cameras"]}
        with_solved = _reprojection_px(
            problem, dets, T_ref, theirs, {n: solved.get(n, T) for n, T in mounts.items()}
        )
        if with_solved.size and np.median(with_solved) < np.median(theirs_px):
            theirs_px = with_solved
    flagged = sorted(
        lid
        for lid, flags in zip(solution.landmark_ids, solution.flags, strict=True)
        if set(flags) - {"seen_once"}
    )
    return {
        "test": test_dir.name,
        "placed": f"{int(matched.sum())} of {len(reference)}",
        "all": error_m[matched],
        "seen": error_m[matched & seen],
        "landmarks": landmark_m,
        "ours_px": ours_px,
        "theirs_px": theirs_px,
        "flagged": f"{len(flagged)} of {len(solution.landmark_ids)}",
        "time_s": elapsed,
    }


def _med_rms_mm(errors_m: object) -> str:
    e = np.asarray(errors_m, dtype=np.float64)
    return f"{1e3 * np.median(e):.1f} / {1e3 * _rmse(e):.1f}" if e.size else "-"


def _med_p95_px(errors_px: object) -> str:
    e = np.asarray(errors_px, dtype=np.float64)
    return f"{np.median(e):.2f} / {np.percentile(e, 95):.2f}" if e.size else "-"


def _tagslam_table(tests: list[str] | None) -> None:
    """Every TagSLAM test with its map and default flags against TagSLAM's own solution."""
    data = SHARED_TAGSLAM if SHARED_TAGSLAM.is_dir() else TESTS_TAGSLAM
    names = tests or sorted(
        (p.name for p in data.iterdir() if (p / "session.mcap").is_file()),
        key=lambda n: int(n.split("_")[1]),
    )
    print(
        "| test | frames matched | all frames: median / RMS | frames with a tag: median / RMS"
        " | landmarks: median / RMS | qrgraph corners: median / p95 | TagSLAM corners:"
        " median / p95 | flagged | s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name in names:
        row = _tagslam_row(data / name)
        print(
            f"| {row['test']} | {row['placed']} | {_med_rms_mm(row['all'])} mm"
            f" | {_med_rms_mm(row['seen'])} mm | {_med_rms_mm(row['landmarks'])} mm"
            f" | {_med_p95_px(row['ours_px'])} px | {_med_p95_px(row['theirs_px'])} px"
            f" | {row['flagged']} | {row['time_s']:.0f} |",
            flush=True,
        )


def main() -> None:
    """Render, solve and score each scenario and seed; print the table."""
    from qrgraph.sim.scenarios import get_scenario  # noqa: PLC0415
    from qrgraph.sim.session import simulate  # noqa: PLC0415

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=["demo", "corridor", "lawnmower"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "qrgraph-acc")
    parser.add_argument("--audit", action="store_true", help="the audit's checks instead")
    parser.add_argument(
        "--tagslam",
        nargs="*",
        metavar="TEST",
        help="the TagSLAM tests instead (all of them without a name)",
    )
    args = parser.parse_args()
    if args.tagslam is not None:
        _tagslam_table(args.tagslam)
        return
    if args.audit:
        _audit_table(args.seeds, args.work)
        return
    columns = [
        "frames",
        "refine_poses",
        "baseline_poses",
        "common",
        "refine_all_mm",
        "refine_seen_mm",
        "refine_common_mm",
        "baseline_common_mm",
        "ratio",
        "free_landmarks",
        "landmark_max_mm",
        "sizes",
        "size_max_pct",
        "solve_s",
    ]
    print("| session | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for name in args.scenarios:
        for seed in args.seeds:
            session = args.work / f"{name}-{seed}"
            if not (session / "truth" / "trajectory.tum").is_file():
                simulate(get_scenario(name), session, seed=seed, force=True)
            row = _case(session, args.work / f"{name}-{seed}-out")
            cells = [f"{row[c]:.1f}" if isinstance(row[c], float) else str(row[c]) for c in columns]
            print(f"| {name} seed {seed} | " + " | ".join(cells) + " |", flush=True)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
