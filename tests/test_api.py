"""The public Python API: in memory until written, and the same files as the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import qrgraph
from qrgraph.cli import main
from qrgraph.io.mapfile import load_map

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
