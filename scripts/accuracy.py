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
and the largest relative error of the sizes estimated (payloads without a size).
Prints a Markdown table.

``--audit`` instead renders the demo scenario with label ``1`` printed 20 cm off along its
wall, runs ``qrgraph audit`` on it, and compares what it reports with the truth: the labels
flagged ``moved``, and the online (``/amcl_pose``) position RMSE against the true one.

``--tagslam`` refines the real TagSLAM sessions in tests/data/tagslam with their map and
compares with TagSLAM's own solution (medians, stamps within 1 ms) with tests/test_refine.py's
own comparison.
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


TAGSLAM = Path(__file__).parents[1] / "tests" / "data" / "tagslam"
_TAGSLAM_RUNS: tuple[tuple[str, str, dict[str, object]], ...] = (
    ("test_1", "", {}),
    ("test_16", "", {}),
    ("test_17", "", {}),
    (
        "test_22",
        "paired, 0.02 m / 0.02 rad",
        {"odom_sigma_m": 0.02, "odom_sigma_rad": 0.02, "odom_association": "paired"},
    ),
    ("test_22", "interpolated, 0.02 m / 0.02 rad", {"odom_sigma_m": 0.02, "odom_sigma_rad": 0.02}),
    ("test_22", "default odometry noise", {}),
)


def _tagslam_table(work: Path) -> None:
    from qrgraph.api.records import OutputOptions, RefineOptions  # noqa: PLC0415
    from qrgraph.api.refine import refine  # noqa: PLC0415

    sys.path[:0] = [str(TAGSLAM.parents[1]), str(TAGSLAM.parents[2])]  # tests/ and its parent
    from test_refine import _compare  # noqa: PLC0415 - the comparison the tests assert on

    print("| test | odometry | frames | matched | trajectory | rotation | landmarks |")
    print("|---|---|---|---|---|---|---|")
    for test, label, extra in _TAGSLAM_RUNS:
        out = work / test
        options = RefineOptions(**extra)  # type: ignore[arg-type]
        session, landmark_map = TAGSLAM / test / "session.mcap", TAGSLAM / test / "map.json"
        result = refine(session, map=landmark_map, options=options)
        result.write(out, OutputOptions(force=True))
        position_m, angle_deg, landmark_m, matched = _compare(test, out)
        print(
            f"| {test} | {label or '-'} | {result.problem.n_frames} | {matched} |"
            f" {1e3 * position_m:.1f} mm | {angle_deg:.2f}° | {1e3 * landmark_m:.1f} mm |",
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
    parser.add_argument("--tagslam", action="store_true", help="the TagSLAM sessions instead")
    args = parser.parse_args()
    if args.tagslam:
        _tagslam_table(args.work / "tagslam")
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
