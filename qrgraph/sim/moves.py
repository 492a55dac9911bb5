"""Labels moved between sessions: the same scene recorded again after a label was re-hung.

:func:`relocated` moves labels for real (their truth, their image and their printed position
all move), unlike :func:`qrgraph.sim.scene.shift_payload`, which leaves the label where it is
and only misprints its payload. Two recordings of one scenario, the second one
:func:`relocated`, are what ``qrgraph survey`` must flag as ``moved_between_sessions``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from qrgraph.errors import SimulationError
from qrgraph.sim.scene import format_payload

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from qrgraph.sim.scenarios import Scenario
    from qrgraph.sim.scene import LandmarkSpec


def relocate_label(spec: LandmarkSpec, offset_m: Sequence[float]) -> LandmarkSpec:
    """``spec`` hung ``offset_m`` (3,) further in map, its payload reprinted for the new place."""
    offset = np.asarray(offset_m, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(offset)):
        msg = f"landmark {spec.landmark_id!r}: the move must be finite, found {offset.tolist()}"
        raise SimulationError(msg)
    T_map_landmark = spec.T_map_landmark.copy()
    T_map_landmark[:3, 3] += offset
    number = int(spec.landmark_id.removeprefix("LM-"))
    landmark_id, payload = format_payload(
        number,
        spec.payload_format,
        mount=spec.mount,
        position_m=T_map_landmark[:3, 3] + np.asarray(spec.payload_offset_m),
        yaw_rad=spec.yaw_rad,
        size_m=spec.size_m,
    )
    return replace(spec, landmark_id=landmark_id, payload=payload, T_map_landmark=T_map_landmark)


def relocated(scenario: Scenario, moves: Mapping[str, Sequence[float]]) -> Scenario:
    """``scenario`` with the labels of ``moves`` (landmark id -> offset (3,) m) moved."""
    if not moves:
        return scenario
    ids = [lm.landmark_id for lm in scenario.landmarks]
    unknown = sorted(set(moves) - set(ids))
    if unknown:
        msg = f"scenario {scenario.name!r} has no landmark(s) {unknown} to move; it has {ids}"
        raise SimulationError(msg)
    landmarks = tuple(
        relocate_label(lm, moves[lm.landmark_id]) if lm.landmark_id in moves else lm
        for lm in scenario.landmarks
    )
    return replace(scenario, landmarks=landmarks)


def without_labels(scenario: Scenario, removed: Sequence[str]) -> Scenario:
    """``scenario`` with the labels ``removed`` (landmark ids) taken down: not in the scene."""
    if not removed:
        return scenario
    ids = [lm.landmark_id for lm in scenario.landmarks]
    unknown = sorted(set(removed) - set(ids))
    if unknown:
        msg = f"scenario {scenario.name!r} has no landmark(s) {unknown} to remove; it has {ids}"
        raise SimulationError(msg)
    kept = tuple(lm for lm in scenario.landmarks if lm.landmark_id not in set(removed))
    if not kept:
        msg = f"--remove-label would take down every label of scenario {scenario.name!r}"
        raise SimulationError(msg)
    return replace(scenario, landmarks=kept)
